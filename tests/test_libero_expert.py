"""Tests for mpcot_rl.collectors.libero_expert: scripted LIBERO-Object / -Spatial demonstrations.

The goal parsing, rotation and argument tests run without LIBERO. The simulator tests solve
LIBERO-Object task 0 and LIBERO-Spatial task 0 from their first fixed initial states without
images (a few seconds per episode); they are skipped, naming what is missing, when the optional
LIBERO extra is not installed (``bash scripts/setup_libero.sh``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from mpcot_rl.cli import main as cli_main
from mpcot_rl.collectors import load_demos
from mpcot_rl.collectors.libero_expert import (
    CONTROL_MODE,
    ExpertConfig,
    LiberoGoal,
    Phase,
    ScriptedLiberoExpert,
    UnsupportedGoalError,
    generate_libero_demos,
    make_recording_env,
    parse_libero_goal,
    read_outcomes,
    rotation_error,
    run_scripted_episode,
)
from tests.test_libero import SUITE, TASK_ID, needs_libero  # one installation check


# ------------------------------------------------------------------ pure helpers (no LIBERO)
def test_goal_is_read_from_the_bddl_predicate() -> None:
    goal = parse_libero_goal([["In", "cream_cheese_1", "basket_1_contain_region"]])
    assert goal == LiberoGoal("in", "cream_cheese_1", "basket_1_contain_region")
    assert parse_libero_goal([("on", "akita_black_bowl_1", "plate_1")]).target == "plate_1"
    for bad in (
        [["open", "wooden_cabinet_1_top_region"]],
        [["in", "a_1", "b_region"], ["on", "c_1", "d_1"]],
        [["turnon", "flat_stove_1", "x"]],
    ):
        with pytest.raises(UnsupportedGoalError, match=r"one \('in' \| 'on'.*got \["):
            parse_libero_goal(bad)


def test_rotation_error_is_the_world_frame_axis_angle() -> None:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(0)
    for _ in range(16):
        current = Rotation.random(random_state=rng)
        delta = Rotation.from_rotvec(rng.uniform(-1.5, 1.5, size=3))
        target = delta * current  # robosuite's OSC: R_goal = R(delta) @ R_current
        err = rotation_error(target.as_matrix(), current.as_matrix())
        np.testing.assert_allclose(err, delta.as_rotvec(), atol=1e-7)
    half_turn = Rotation.from_rotvec([0.0, 0.0, np.pi]).as_matrix()
    np.testing.assert_allclose(np.abs(rotation_error(half_turn, np.eye(3))), [0, 0, np.pi])


@pytest.mark.parametrize(
    ("args", "kwargs", "match"),
    [
        (("libero_objects", 0, 1), {}, r"unknown LIBERO suite 'libero_objects'; allowed: \["),
        ((SUITE, 10, 1), {}, r"task_id 10 is out of range for libero_object \(10 tasks: 0\.\.9\)"),
        (("libero_90", 90, 1), {}, r"out of range for libero_90 \(90 tasks: 0\.\.89\)"),
        ((SUITE, "0", 1), {}, "task_id must be an int, got '0'"),
        ((SUITE, 0, 0), {}, "num_episodes must be an int >= 1, got 0"),
        ((SUITE, 0, 1), {"init_state_start": 50}, r"init_state_start 50 .* \(0\.\.49\)"),
        ((SUITE, 0, 1), {"image_size": 8}, "image_size must be an int >= 16, got 8"),
        ((SUITE, 0, 1), {"max_attempts": 0}, "max_attempts must be an int >= 1"),
    ],
)
def test_bad_arguments_fail_before_loading_libero(
    tmp_path: Path, args: tuple, kwargs: dict, match: str
) -> None:
    with pytest.raises(ValueError, match=match):
        generate_libero_demos(*args, tmp_path / "out", progress=False, **kwargs)
    assert not (tmp_path / "out").exists()  # nothing written


def test_cli_asks_for_the_libero_task(tmp_path: Path, capsys) -> None:
    assert cli_main(["demos", "--task", SUITE, "--out", str(tmp_path / "o")]) == 2
    assert "pass --libero-task N" in capsys.readouterr().err
    code = cli_main(["demos", "--task", SUITE, "--libero-task", "12", "--out", str(tmp_path)])
    assert code == 2
    assert "task_id 12 is out of range for libero_object" in capsys.readouterr().err


# ------------------------------------------------------------------ simulator (no images)
@needs_libero
@pytest.mark.slow
def test_scripted_set_solves_task_loads_like_liberoenv_data_and_resumes(
    tmp_path: Path, capsys
) -> None:
    out = tmp_path / "demos"
    args = ["demos", "--task", SUITE, "--libero-task", str(TASK_ID), "--obs-mode", "state"]
    args += ["--out", str(out), "--no-progress", "--num-episodes", "1", "--max-attempts", "1"]
    assert cli_main(args) == 0  # init state 0 solved end to end in the real simulator
    assert "stored 1/1 scripted episodes" in capsys.readouterr().out

    storage, meta = load_demos(out)
    data = storage[:]
    n = data.shape[0]
    assert meta["counts"]["attempted"] == 1 and meta["counts"]["stored"] == 1
    assert meta["success_rate"] == 1.0 and meta["init_state_ids"] == [0]
    assert meta["control_mode"] == CONTROL_MODE and meta["task"] == SUITE
    assert meta["obs_mode"] == "state" and meta["state_dim"] == 8 and meta["action_dim"] == 7
    assert 20 < n <= meta["eval_horizon"] == 280  # fits the protocol's episodes
    # LiberoEnv's keys (its images are not recorded in state mode) plus the bookkeeping
    assert set(meta["keys"]) == {
        "action",
        "episode",
        "frame",
        "seed",
        "is_init",
        "init_state_id",
        "observation/state",
        "privileged/sim_state",
        "next/done",
        "next/reward",
        "next/success",
        "next/terminated",
        "next/truncated",
    }
    state, action = data["observation", "state"], data["action"]
    assert state.shape == (n, 8) and state.dtype == torch.float32
    assert action.shape == (n, 7) and action.dtype == torch.float32
    assert action.abs().max() <= 1.0
    assert set(action[:, 6].tolist()) == {-1.0, 1.0}  # LIBERO's sign: opens, then closes
    assert action[0, 6] == -1.0 and (action[:, 6] == 1.0).any()
    assert data["init_state_id"].shape == (n, 1) and (data["init_state_id"] == 0).all()
    assert torch.equal(data["frame"], torch.arange(n)) and data["is_init"][:, 0].sum() == 1
    done = data["next", "done"][:, 0]
    assert done.nonzero().flatten().tolist() == [n - 1]  # ends at the first success
    assert data["next", "success"][-1].item() and data["next", "terminated"][-1].item()
    assert not data["next", "success"][:-1].any()
    assert torch.equal(data["next", "reward"], data["next", "success"].float())
    texts = data.get("language_instruction").tolist()
    assert texts[0] == meta["instruction"] == "pick up the alphabet soup and place it in the basket"
    assert len(texts) == n
    # the gripper closes around the object: the fingers stop short of fully closed
    closed = state[action[:, 6] == 1.0][-1]
    assert 0.005 < float(closed[6] - closed[7]) < 0.07

    # open-loop replay of the stored actions in a fresh LiberoEnv reproduces states and success
    env = make_recording_env(SUITE, TASK_ID, images=False)
    try:
        td = env.reset(init_state_id=0)
        assert torch.equal(td["observation", "state"], state[0])
        for t in range(n):
            td["action"] = action[t]
            td = env.step(td)["next"]
        assert td["success"].item()
    finally:
        env.close()

    # resume: one more episode runs only initial state 1; the first folder is kept as it was
    first = out / "episodes" / "ep_0"
    stamp = (first / "outcome.json").stat().st_mtime_ns
    meta2 = generate_libero_demos(SUITE, TASK_ID, 2, out, images=False, progress=False)
    assert meta2["init_state_ids"] == [0, 1] and meta2["counts"]["attempted"] == 2
    assert meta2["last_run"]["new_attempts"] == 1
    assert (first / "outcome.json").stat().st_mtime_ns == stamp
    assert [r["seed"] for r in read_outcomes(out)] == [0, 1]
    data2 = load_demos(out)[0][:]
    assert data2["episode"].unique().tolist() == [0, 1]
    assert torch.equal(data2["action"][:n], action)
    assert data2["seed"][n:].unique().tolist() == [1]
    # other settings on the same folder are refused before anything runs
    with pytest.raises(ValueError, match="different settings"):
        generate_libero_demos(SUITE, TASK_ID, 2, out, images=True, progress=False)
    assert json.loads((out / "config.json").read_text())["obs_mode"] == "state"


class _ClosingRecorder(ScriptedLiberoExpert):
    """The expert, noting the fingers' closing axis at every LIFT step it acts in."""

    def reset(self) -> None:
        super().reset()
        self.closing: list[np.ndarray] = []

    def act(self) -> np.ndarray:
        if self.phase is Phase.LIFT:
            self.closing.append(self._closing_axis())
        return super().act()


@needs_libero
@pytest.mark.slow
def test_spatial_bowl_is_grasped_by_its_rim_and_placed_on_the_plate() -> None:
    env = make_recording_env("libero_spatial", 0, images=False)
    try:
        expert = _ClosingRecorder(env)
        env.reset(init_state_id=0)
        expert.reset()
        assert expert.goal == LiberoGoal("on", "akita_black_bowl_1", "plate_1")
        assert expert.rim_grasp  # 0.107 m across: wider than the fingers open
        lo, hi = expert._object_box(expert.goal.obj)
        offset = expert._grasp_xy - (lo[:2] + hi[:2]) / 2.0
        radius = float(hi[0] - lo[0]) / 2.0  # the bowl is round: 0.053 m
        assert np.linalg.norm(offset) == pytest.approx(radius - expert.config.rim_inset, abs=1e-3)
        assert expert._grasp_z == pytest.approx(float(hi[2]) - expert.config.rim_depth)
        # the grasp point goes to the plate's centre plus the same offset (bowl centred on it)
        plate_center, _, _ = expert._target_region()
        np.testing.assert_allclose(expert._target_xy - plate_center, offset, atol=1e-9)

        outcome, _ = run_scripted_episode(env, expert, 0)
        assert outcome.ok and outcome.regrasps == 0
        # the fingers closed along the radius: across the bowl's wall
        radial = offset / np.linalg.norm(offset)
        assert abs(float(expert.closing[0] @ radial)) > 0.95

        # the centre grasp (LIBERO-Object's rule, forced by a wide finger limit) holds nothing
        centre = ScriptedLiberoExpert(env, ExpertConfig(max_grasp_width=1.0))
        outcome, _ = run_scripted_episode(env, centre, 0)
        assert not centre.rim_grasp and not outcome.ok and outcome.regrasps >= 1
    finally:
        env.close()
