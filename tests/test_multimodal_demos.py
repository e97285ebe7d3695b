"""Two-grasp (multimodal) PickCube demonstrations and a recorded evaluation episode length.

ManiSkill's motion planner is deterministic given the scene; ``grasp_modes=2`` makes each demo
seed's grasp a coin flip between the planner's own grasp and the one across the other pair of
faces, so that a policy's demonstrations are a mixture of two behaviours (issue 9's test of
whether paths can pick between modes). The second grasp turns the wrist by 45-90 degrees and
takes longer, so a run can record a longer evaluation episode (``task.max_episode_steps``).
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from mpcot_rl.collectors import generate_demos
from mpcot_rl.collectors.demos import DemoConfig
from mpcot_rl.collectors.expert import grasp_mode_of_seed
from tests._scripts import load_script


def test_grasp_modes_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="grasp_modes must be 1 or 2, got 3"):
        generate_demos("PickCube", 1, tmp_path / "a", grasp_modes=3)
    chosen = r"can be chosen \(PickCube, PickCubeObstacle, StackCubeObstacle\), got StackCube"
    with pytest.raises(ValueError, match=chosen):
        generate_demos("StackCube", 1, tmp_path / "b", grasp_modes=2)
    with pytest.raises(ValueError, match="grasp modes must be >= 1"):
        grasp_mode_of_seed(0, 0)
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_the_mode_is_a_seeded_coin_and_old_sets_keep_their_config() -> None:
    modes = [grasp_mode_of_seed(s, 2) for s in range(200)]
    assert modes == [grasp_mode_of_seed(s, 2) for s in range(200)]  # reproducible, resumable
    assert 70 <= sum(modes) <= 130  # both grasps, about evenly
    base = dict(
        task="PickCube",
        env_id="PickCube-v1",
        obs_mode="state",
        control_mode="pd_ee_delta_pose",
        image_size=128,
        robot_uids="panda",
        reward_mode="normalized_dense",
    )
    # a set made before the option records no grasp_modes: it still resumes unchanged
    assert "grasp_modes" not in DemoConfig(**base).to_json()
    assert DemoConfig(**base, grasp_modes=2).to_json()["grasp_modes"] == 2


@pytest.fixture(scope="module")
def two_grasp_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Demo seeds 0-3 (grasp modes 0, 1, 0, 1) in delta-pose control, made in this process."""
    out = tmp_path_factory.mktemp("demos") / "PickCube"
    generate_demos(
        "PickCube",
        4,
        out,
        control_mode="pd_ee_delta_pose",
        grasp_modes=2,
        workers=0,
        progress=False,
    )
    return out


@pytest.mark.sim
def test_the_second_grasp_turns_the_wrist(two_grasp_demos: Path, tmp_path: Path) -> None:
    meta = json.loads((two_grasp_demos / "metadata.json").read_text())
    assert meta["grasp_modes"] == 2 and meta["seeds"] == [0, 1, 2, 3]
    assert meta["grasp_mode_counts"] == {"0": 2, "1": 2}
    turns = {0: [], 1: []}
    for seed in meta["seeds"]:
        ep = two_grasp_demos / "episodes" / f"ep_{seed}"
        outcome = json.loads((ep / "outcome.json").read_text())
        assert outcome["grasp_mode"] == grasp_mode_of_seed(seed, 2)
        actions = TensorDict.load_memmap(ep / "steps")["action"]
        turns[outcome["grasp_mode"]].append(float(actions[:, 5].sum().abs()))  # yaw increments
    # the planner's own grasp turns the wrist a little, the other one a lot
    assert max(turns[0]) < min(turns[1])
    with pytest.raises(ValueError, match="grasp_modes"):  # resuming with other settings
        generate_demos("PickCube", 4, two_grasp_demos, control_mode="pd_ee_delta_pose")


@pytest.mark.sim
def test_a_recorded_episode_length_is_the_evaluation_default(
    two_grasp_demos: Path, tmp_path: Path
) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.training import load_config, train

    overrides = [
        "experiment=tiny_cpu",
        "model=direct",
        f"data.path={two_grasp_demos}",
        "task.control_mode=pd_ee_delta_pose",
        "task.state_features=pickcube_pose",
        "data.val_fraction=0",
        "optim.steps=2",
        "optim.batch_size=4",
        "eval.episodes=0",
        f"out_dir={tmp_path / 'run'}",
    ]
    with pytest.raises(ValueError, match=r"task\.max_episode_steps must be a positive integer"):
        train(load_config([*overrides, "task.max_episode_steps=0"]), show_progress=False)
    result = train(load_config([*overrides, "task.max_episode_steps=7"]), show_progress=False)
    record = json.loads((result.policy_path / "task.json").read_text())
    assert record["max_episode_steps"] == 7 and record["control_mode"] == "pd_ee_delta_pose"
    torch.manual_seed(0)
    summary = evaluate_checkpoint(
        result.policy_path, episodes=1, workers=1, latency=False, show_progress=False
    )
    assert summary["max_episode_steps"] == 7
    assert summary["mean_steps"] == 7  # success is not terminal in evaluation: cut at 7
    longer = evaluate_checkpoint(
        result.policy_path,
        episodes=1,
        workers=1,
        latency=False,
        show_progress=False,
        max_episode_steps=9,
    )
    assert longer["max_episode_steps"] == 9 and longer["mean_steps"] == 9


@pytest.mark.sim
def test_the_grasp_diagnostic_recovers_each_demo_mode(two_grasp_demos: Path) -> None:
    """``scripts/multimodal_grasp.py``'s reading of a grasp from raw states, on the demos."""
    module = load_script("multimodal_grasp", "multimodal_grasp")
    for seed in range(4):
        ep = two_grasp_demos / "episodes" / f"ep_{seed}"
        state = TensorDict.load_memmap(ep / "steps")["observation", "state"].numpy()
        got = module.grasp_of(state)
        assert got["grasped"] == 1
        assert got["mode"] == ("own", "other")[grasp_mode_of_seed(seed, 2)]
        assert got["offset_deg"] < 5  # the planner grasps across two faces
    never = state.copy()
    never[1:, 18] = 0.0  # grasped at the reset only: no grasp
    assert module.grasp_of(never)["mode"] == "none"


def _study_script():
    return load_script("multimodal_grasp", "multimodal_grasp_jumps")


def test_action_jumps_separate_chunk_starts_from_the_steps_within() -> None:
    module = _study_script()
    horizon = 4
    # a policy that flips its whole action at every chunk start and holds it within the chunk
    actions = np.repeat(np.array([[1.0, -1.0], [-1.0, 1.0]] * 3), horizon, axis=0)  # [24, 2]
    got = module.action_jumps(actions, horizon)
    assert got == {"boundary_jump": 2.0, "within_jump": 0.0}
    smooth = np.linspace(0, 1, 24)[:, None].repeat(2, axis=1)
    got = module.action_jumps(smooth, horizon)
    assert got["boundary_jump"] == pytest.approx(got["within_jump"], abs=1e-4)
    assert module.action_jumps(actions[:3], horizon)["boundary_jump"] == ""  # no chunk start
    # every cell of the long tag names a known aggregation or the coherent selection
    for arm in module.TAGS["coherent"]["arms"]:
        for _, _, agg in module.Layout(quick=True, tag="coherent").cells(arm):
            assert agg in (None, "soft", "hard", module.COHERENT)


@pytest.mark.parametrize(
    ("seeds", "message"), [("7", "training seeds [7]"), ("0,x", "comma-separated integers")]
)
def test_study_refuses_seeds_it_does_not_have(seeds: str, message: str) -> None:
    script = Path(__file__).resolve().parents[1] / "scripts" / "multimodal_grasp.py"
    out = subprocess.run(
        [sys.executable, str(script), "--quick", "--report-only", "--seeds", seeds],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 2
    assert message in out.stderr


def test_oracle_section_pairs_each_unit_with_its_own_and_the_direct_cell(tmp_path) -> None:
    from mpcot_rl.metrics import EpisodeRecord, write_records_csv, write_rows_csv

    module = _study_script()
    lay = module.Layout(quick=True, tag="coherent")
    lay.root, lay.report = tmp_path, tmp_path / "report"
    seeds = [10000, 10001, 10002]

    def cell(arm: str, k: int, m: int, agg: str | None, wins: list[int]) -> None:
        records = [
            EpisodeRecord("PickCube", i, s, bool(w), False, 10)
            for i, (s, w) in enumerate(zip(seeds, wins, strict=True))
        ]
        write_records_csv(lay.cell(arm, 0, k, m, agg) / "episodes.csv", records)

    cell("mcl", 5, 4, "hard", [0, 0, 1])
    cell("direct", 0, 1, None, [1, 0, 0])
    path = "outputs/multimodal/runs/PickCube-100/design-mm-mcl-s0/policy_best"
    rows = [
        dict(
            checkpoint=path,
            K=5,
            M=4,
            lookahead=1,
            seed=s,
            success_once=w,
            top1_agreement=0.5,
            chance=0.25,
            progress_spread=0.01,
        )
        for s, w in zip(seeds, [1, 1, 1], strict=True)
    ]
    name = next(iter(module.ORACLE_RUNS))
    write_rows_csv(lay.report / name, rows, list(rows[0]))
    text = "\n".join(module._oracle_section(lay))
    # oracle 3 of 3; its own hard cell 1 (the oracle alone solves 2, p = 0.5); direct 1
    assert "| (5, 4) | 1 | 3 / 3 | 1 | 1 | 2 / 0, p = 0.5 | 2 / 0, p = 0.5 | 0.50 (0.25) |" in text
    lay.report = tmp_path / "no_oracle_here"  # no oracle rows: no section
    assert module._oracle_section(lay) == []


def test_the_alternate_assignment_splits_evenly_and_is_recorded(tmp_path: Path) -> None:
    alternate = [grasp_mode_of_seed(s, 2, "alternate") for s in range(100)]
    assert alternate[:4] == [0, 1, 0, 1] and sum(alternate) == 50
    with pytest.raises(ValueError, match=r"one of \('coin', 'alternate'\), got 'even'"):
        grasp_mode_of_seed(0, 2, "even")
    with pytest.raises(ValueError, match="got 'even'"):
        generate_demos("PickCube", 1, tmp_path / "c", grasp_modes=2, mode_assignment="even")
    assert not (tmp_path / "c").exists()
    base = dict(
        task="PickCubeObstacle",
        env_id="PickCubeObstacle-v1",
        obs_mode="state",
        control_mode="pd_ee_delta_pos",
        image_size=128,
        robot_uids="panda",
        reward_mode="normalized_dense",
        grasp_modes=2,
    )
    assert "mode_assignment" not in DemoConfig(**base).to_json()  # coin sets resume unchanged
    assert DemoConfig(**base, mode_assignment="alternate").to_json()["mode_assignment"] == (
        "alternate"
    )
