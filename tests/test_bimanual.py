"""Bimanual demos: TwoRobotPickCube's scripted pair, recorded as 2 x (7 + 1)-D absolute joints.

The expert acts in a ``pd_ee_delta_pos`` twin of the env and its logged joint targets must solve
the episode when replayed as ``pd_joint_pos`` actions; ``mpcot demos`` stores them like any
planned task, in ``pd_joint_pos`` only. ``scripts/bimanual.py`` keeps committed rows of seeds
that are not on disk and names bad options.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tests._scripts import load_script


@pytest.mark.sim
@pytest.mark.parametrize("task", ["TwoRobotPickCube", "TwoRobotStackCube"])
def test_the_scripted_pair_solves_episodes_as_absolute_joint_targets(task, tmp_path) -> None:
    import torch

    from mpcot_rl.collectors import generate_demos, load_demos
    from mpcot_rl.collectors.bimanual_expert import HOLD_STEPS

    meta = generate_demos(task, 2, tmp_path / "demos", progress=False)
    assert meta["control_mode"] == "pd_joint_pos" and meta["action_dim"] == 16
    assert meta["counts"]["stored"] == 2
    storage, _ = load_demos(tmp_path / "demos")
    td = storage[:]
    for ep in (0, 1):
        rows = td[td["episode"] == ep]
        success = rows["next", "success"].reshape(-1)
        # solved, then held solved for HOLD_STEPS more steps, within the task's 100 steps
        assert success[-(HOLD_STEPS + 1) :].all() and len(rows) <= 100
        assert not success[:5].any()
        # the arm targets start near the arm's joints (absolute targets, not deltas) ...
        state, action = rows["observation", "state"], rows["action"]
        assert torch.allclose(action[0, :7], state[0, :7], atol=0.6)
        assert torch.allclose(action[0, 8:15], state[0, 18:25], atol=0.6)
        # ... and the grippers: the pushing arm's fingers stay closed, the other arm's close
        # on its cube (and, stacking, open again to let go)
        pusher, picker = (7, 15) if task == "TwoRobotPickCube" else (15, 7)
        assert (action[:, pusher] == -1).all()
        assert action[0, picker] == 1 and (action[:, picker] == -1).any()
        assert action[-1, picker] == (-1 if task == "TwoRobotPickCube" else 1)


def test_two_arm_demos_are_recorded_in_joint_targets_only(tmp_path) -> None:
    from mpcot_rl.collectors import generate_demos

    with pytest.raises(ValueError, match=r"pd_joint_pos only.*got 'pd_ee_delta_pos'"):
        generate_demos("TwoRobotPickCube", 1, tmp_path, control_mode="pd_ee_delta_pos")


def test_the_expert_has_one_mode() -> None:
    from mpcot_rl.collectors.bimanual_expert import solve_two_robot_pick_cube

    with pytest.raises(ValueError, match="mode must be 0, got 1"):
        solve_two_robot_pick_cube(None, 0, mode=1)


@pytest.fixture
def bimanual(tmp_path, monkeypatch):
    module = load_script("bimanual", "bimanual")
    monkeypatch.setattr(module, "ROOT", tmp_path / "out")
    monkeypatch.setattr(module, "DATA", tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    return module


def test_the_study_names_bad_options(bimanual) -> None:
    with pytest.raises(SystemExit, match="--val-every: 0 must be 1 or more"):
        bimanual.main(["--val-every", "0", "--report-only"])
    with pytest.raises(SystemExit, match="--seeds: 'a,b' is not a comma-separated list"):
        bimanual.main(["--seeds", "a,b", "--report-only"])


def test_the_report_keeps_committed_seeds_and_adds_seeds_on_disk(bimanual, tmp_path) -> None:
    from mpcot_rl.metrics import read_rows_csv, write_rows_csv

    settings = dict(demos=100, steps=8000, val_every=1000, val_episodes=30, episodes=100)
    p = bimanual.Plan(**settings)
    # a row from before the steps column (session 30's CSV): it was trained for 5000 steps
    legacy_columns = [c for c in bimanual.COLUMNS if c != "steps"]
    committed = dict.fromkeys(legacy_columns, 0)
    committed.update(task="TwoRobotPickCube", train_seed=1, episodes=100, successes_once=40)
    p.report_dir.mkdir(parents=True)
    write_rows_csv(p.report_dir / "bimanual.csv", [committed], legacy_columns)
    best = p.run_dir(0) / "policy_best"
    best.mkdir(parents=True)
    (best / "eval.json").write_text(json.dumps({"step": 6000, "success_once": 0.5, "episodes": 30}))
    cell = p.cell_dir(0)
    cell.mkdir(parents=True)
    summary = {"episodes": 100, "success_once": 0.62, "success_at_end": 0.55}
    (cell / "summary.json").write_text(json.dumps(summary))
    # phase counts are committed beside the report; the legacy run's are read at its own length
    phases = p.phases_file(1, steps=5000)
    phases.parent.mkdir(parents=True)
    phases.write_text(json.dumps({"episodes": 30, "counts": {"never pushed over": 2}}))
    # each run names the recording it trained on; two recordings of the same seeds differ
    for seed, steps, tried in ((1, 5000, 104), (0, 8000, 105)):
        record = {"counts": {"stored": 100, "attempted": tried}, "episode_length": {"mean": 50}}
        p.demos_file(seed, steps).parent.mkdir(parents=True, exist_ok=True)
        p.demos_file(seed, steps).write_text(json.dumps(record))
    text = bimanual.report([bimanual.Plan(task=t, **settings) for t in bimanual.TASKS], [0, 1])
    assert "Demos (the runs 5000 steps seed 1): 100 stored of 104 seeds tried" in text
    assert "Demos (the runs 8000 steps seed 0): 100 stored of 105 seeds tried" in text
    assert "- 5000 steps, seed 1, the chosen checkpoint on 30 validation seeds: never" in text
    rows = read_rows_csv(p.report_dir / "bimanual.csv")
    got = [(r["steps"], r["train_seed"], r["successes_once"]) for r in rows]
    assert got == [("5000", "1", "40"), ("8000", "0", "62")]  # a longer run never replaces one
    assert rows[1]["chosen_step"] == "6000" and rows[1]["val_successes"] == "15"
    assert "| 8000 | 0 | 6000 (15/30) | 62/100" in text
    assert "- 8000 steps, pooled over 1 training seed(s): success_once 62/100 (62.0 %" in text
    assert "- 5000 steps, pooled over 1 training seed(s): success_once 40/100" in text
    assert np.isclose(float(rows[1]["successes_at_end"]), 55)
    assert (p.report_dir / "bimanual.png").stat().st_size > 0 and "bimanual.png" in text


def test_the_phase_reader_follows_each_pairs_order(bimanual) -> None:
    t = 4
    s = np.zeros((t, 66))  # the cube at 50:53, its offset to the goal at 63:66
    s[:, 51], s[:, 52], s[:, 65] = -0.15, 0.02, 0.3
    pick = "TwoRobotPickCube"
    assert bimanual.phase_of(pick, s, False) == "never pushed over"
    s[2:, 51] = 0.15  # slid over
    assert bimanual.phase_of(pick, s, False) == "pushed over, never lifted"
    s[3, 52] = 0.1  # lifted 8 cm, 8 cm from the goal
    s[3, 65] = 0.08
    assert bimanual.phase_of(pick, s, False) == "lifted, not at the goal"
    s[3, 65] = 0.02  # within 2.5 cm
    assert bimanual.phase_of(pick, s, False) == "at the goal, not solved"
    assert bimanual.phase_of(pick, s, True) == "solved"
    stack = "TwoRobotStackCube"
    s = np.zeros((t, 76))  # target 50:53, blue cube 53:56, green cube 60:63
    s[:, 51], s[:, 54], s[:, 55], s[:, 61], s[:, 62] = -0.1, -0.15, 0.02, 0.15, 0.02
    assert bimanual.phase_of(stack, s, False) == "blue cube never lifted"
    s[1:, 55] = 0.15
    assert bimanual.phase_of(stack, s, False) == "green cube never on the target"
    s[2:, 61] = -0.06  # 4 cm from the target's centre
    assert bimanual.phase_of(stack, s, False) == "not stacked"
    s[3, 53:56] = [0.01, -0.06, 0.062]  # 1 cm off in x, 4.2 cm above the green cube
    assert bimanual.phase_of(stack, s, False) == "stacked, not solved"
