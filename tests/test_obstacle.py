"""The obstacle tasks: a fixed box between the gripper and the cube, two routes round it.

PickCubeObstacle, and StackCubeObstacle (the same box, then a stack on a cube behind).

The task exists so that two demonstrated modes have a failing average (issue 9): these tests
check the scene (the box stands where the cube's pose says), that the expert passes the box on
the side it is told, that both routes succeed and that the mean of the two plans does not, and
``scripts/obstacle_routes.py``'s reading of a route from raw states.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpcot_rl.envs.obstacle import (
    OBSTACLE_HALF_SIZE,
    OBSTACLE_OFFSET,
    STACK_B_OFFSET_X,
    STACK_B_OFFSET_Y,
)
from mpcot_rl.envs.tasks import get_task, task_config_names
from tests._scripts import SCRIPTS, load_script


def _script(name: str = "obstacle_routes"):
    return load_script(name, name)


def test_the_task_is_one_registry_entry_and_one_yaml() -> None:
    spec = get_task("PickCubeObstacle")
    assert get_task("PickCubeObstacle-v1") is spec
    assert task_config_names()["PickCubeObstacle"] == "pickcubeobstacle"
    assert {f.name for f in spec.feature_sets} >= {"pickcube_relative", "pickcube_pose"}
    assert spec.progress_family == "pick_place"


@pytest.mark.sim
def test_the_box_stands_in_front_of_the_cube_and_the_state_is_pickcubes() -> None:
    from mpcot_rl.envs import ManiSkillEnv

    env = ManiSkillEnv("PickCubeObstacle", privileged=True)
    try:
        for seed in (0, 1):
            env.set_seed(seed)
            td = env.reset()
            assert td["observation", "state"].shape[-1] == 42
            base = env.maniskill_env.unwrapped
            cube = base.cube.pose.p.numpy()[0]
            box = base.obstacle.pose.p.numpy()[0]
            np.testing.assert_allclose(
                box, [cube[0] + OBSTACLE_OFFSET, cube[1], OBSTACLE_HALF_SIZE[2]], atol=1e-6
            )
            tcp = base.agent.tcp.pose.p.numpy()[0]
            assert tcp[0] > box[0] + OBSTACLE_HALF_SIZE[0]  # the box is between them
            assert cube[0] < box[0] - OBSTACLE_HALF_SIZE[0]
    finally:
        env.close()


@pytest.fixture(scope="module")
def maker():
    from mpcot_rl.collectors.expert import ExpertEpisodeMaker

    m = ExpertEpisodeMaker(
        "PickCubeObstacle", control_mode="pd_joint_pos", obs_mode="state", grasp_modes=2
    )
    yield m
    m.close()


def _assert_both_routes_succeed_and_their_mean_fails(maker, seed: int) -> None:
    plans = []
    for mode in (0, 1):
        actions, reason, message = maker.plan(seed, mode=mode)
        assert actions is not None, (reason, message)
        assert maker.replay_joint_actions(seed, actions)
        plans.append(actions)
    n = max(len(p) for p in plans)
    held = [np.concatenate([p, np.repeat(p[-1:], n - len(p), 0)]) for p in plans]
    assert not maker.replay_joint_actions(seed, (held[0] + held[1]) / 2)


@pytest.mark.sim
def test_each_route_succeeds_and_their_mean_runs_into_the_box(maker) -> None:
    seed = 0
    _assert_both_routes_succeed_and_their_mean_fails(maker, seed)
    with pytest.raises(ValueError, match=r"mode must be 0 or 1 \(the two grasps or routes\)"):
        maker.plan(seed, mode=2)


@pytest.mark.sim
def test_recorded_demos_go_the_seeds_way_and_the_diagnostic_reads_it(maker) -> None:
    from mpcot_rl.collectors.expert import grasp_mode_of_seed

    script = _script()
    seen = set()
    for seed in range(4):
        out, td = maker.make(seed)
        assert out.ok, (out.reason, out.message)
        mode = grasp_mode_of_seed(seed, 2)
        assert out.grasp_mode == mode
        route = script.route_of(td["observation", "state"].numpy())
        assert route["route"] == ("left", "right")[mode]
        assert route["closest_cm"] > 100 * (OBSTACLE_HALF_SIZE[1] + 0.05)  # clear of the box
        seen.add(mode)
    assert seen == {0, 1}  # seeds 0-3 hold both routes


def test_the_route_reading_and_the_study_arms() -> None:
    script = _script()
    state = np.zeros((4, 42))
    state[:, 29] = -0.17  # the cube, so the box's centre is at x = -0.08, y = 0
    state[:, 19] = [0.0, -0.06, -0.10, -0.15]
    state[:, 20] = [0.0, -0.16, -0.16, -0.16]
    got = script.route_of(state)
    assert got["route"] == "right" and got["passed_step"] == 2 and got["closest_cm"] == 16.0
    assert got["switches"] == 0 and got["grasped"] == 0 and got["lift_cm"] == 0.0
    state[:, 20] = [0.05, -0.05, 0.05, -0.16]  # wavers across the box's centre line, then right
    state[:, 19] = [0.0, -0.02, -0.04, -0.15]
    state[:, 18] = [1.0, 0.0, 1.0, 1.0]  # is_grasped reads true at the reset, rises at step 2
    state[3, 31] = 0.05  # the cube lifted 5 cm
    got = script.route_of(state)
    assert got["route"] == "right" and got["switches"] == 2
    assert got["grasped"] == 1 and got["lift_cm"] == 5.0
    state[:, 19] = [0.0, -0.03, -0.05, -0.06]  # pressed against the box's front face
    assert script.route_of(state)["route"] == "blocked"
    lay = script.Layout(quick=True)
    assert lay.cells("direct") == [(0, 1, None)]
    assert all(agg in (None, "hard", script.COHERENT) for _, _, agg in lay.cells("mcl"))
    assert next(iter(script.ARMS)) == "direct_one_route"  # the control runs first
    # each MPCoT arm is paired with the direct policy trained on the same demos
    assert script._direct_of("mcl") == ("direct", 0, 1, None)
    assert script._direct_of("mcl_balanced") == ("direct_balanced", 0, 1, None)
    assert script._direct_of("mcl_balanced_50") == ("direct_balanced_50", 0, 1, None)
    assert script._direct_of("wta_balanced_75") == ("direct_balanced_75", 0, 1, None)
    assert lay.cells("wta_balanced_75")[0] == (5, 4, None)  # its own (soft) aggregation
    assert (5, 4, "hard") in lay.diag_cells("mcl_balanced_60")
    full = script.Layout(quick=False)
    assert full.demos_of("mcl_balanced_50") == 50 and full.demos_of("mcl_balanced") == 100
    assert full.run("mcl_balanced_50", 1).parent.name == "PickCubeObstacle-50"


def test_the_shared_success_plot_checks_its_inputs(tmp_path: Path) -> None:
    from mpcot_rl.metrics import plot_success_bars

    with pytest.raises(ValueError, match="2 labels for 1 success counts"):
        plot_success_bars(tmp_path / "a.png", ["a", "b"], [1], 10, title="t", xlabel="x")
    plot_success_bars(tmp_path / "b.png", ["a", "b"], [1, 9], 10, title="t", xlabel="x")
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"
    from mpcot_rl.metrics import plot_success_lines

    with pytest.raises(ValueError, match=r"series \{'a': 1\} must have one value per x \(2\)"):
        plot_success_lines(tmp_path / "c.png", [50, 100], {"a": [1]}, 10, title="t", xlabel="x")
    plot_success_lines(tmp_path / "d.png", [50, 100], {"a": [None, 3]}, 10, title="t", xlabel="x")
    assert (tmp_path / "d.png").read_bytes()[:4] == b"\x89PNG"


def test_the_stack_variant_is_one_registry_entry_and_one_yaml() -> None:
    spec = get_task("StackCubeObstacle")
    assert get_task("StackCubeObstacle-v1") is spec
    assert task_config_names()["StackCubeObstacle"] == "stackcubeobstacle"
    assert {f.name for f in spec.feature_sets} >= {"stackcube_relative"}
    assert spec.progress_family == "stack" and spec.grasp_info_key == "is_cubeA_grasped"


@pytest.mark.sim
def test_the_stack_variants_box_and_cubes_stand_in_line() -> None:
    from mpcot_rl.envs import ManiSkillEnv

    env = ManiSkillEnv("StackCubeObstacle", privileged=True)
    try:
        for seed in (0, 1, 2):
            env.set_seed(seed)
            td = env.reset()
            assert td["observation", "state"].shape[-1] == 48  # StackCube's state
            base = env.maniskill_env.unwrapped
            a = base.cubeA.pose.p.numpy()[0]
            b = base.cubeB.pose.p.numpy()[0]
            box = base.obstacle.pose.p.numpy()[0]
            np.testing.assert_allclose(
                box, [a[0] + OBSTACLE_OFFSET, a[1], OBSTACLE_HALF_SIZE[2]], atol=1e-6
            )
            assert STACK_B_OFFSET_X[0] <= b[0] - a[0] <= STACK_B_OFFSET_X[1]
            assert STACK_B_OFFSET_Y[0] <= b[1] - a[1] <= STACK_B_OFFSET_Y[1]
            assert b[2] == pytest.approx(0.02, abs=1e-3) and a[2] == pytest.approx(0.02, abs=1e-3)
            tcp = base.agent.tcp.pose.p.numpy()[0]
            assert tcp[0] > box[0] + OBSTACLE_HALF_SIZE[0] > box[0] - OBSTACLE_HALF_SIZE[0] > a[0]
            assert not bool(base.evaluate()["success"][0])
    finally:
        env.close()


@pytest.mark.sim
def test_each_stack_route_succeeds_its_side_and_their_mean_runs_into_the_box() -> None:
    from mpcot_rl.collectors.expert import ExpertEpisodeMaker

    script = _script("stack_obstacle_routes")
    maker = ExpertEpisodeMaker(
        "StackCubeObstacle", control_mode="pd_joint_pos", obs_mode="state", grasp_modes=2
    )
    try:
        seed = 1
        _assert_both_routes_succeed_and_their_mean_fails(maker, seed)
        with pytest.raises(ValueError, match=r"mode must be 0 or 1"):
            maker.plan(seed, mode=2)
    finally:
        maker.close()
    # the recorded state of a planned route reads as that route, lifted and clear of the box
    recorder = ExpertEpisodeMaker(
        "StackCubeObstacle",
        control_mode="pd_ee_delta_pos",
        obs_mode="state",
        grasp_modes=2,
        mode_assignment="alternate",
    )
    try:
        for seed in (0, 1):
            out, td = recorder.make(seed)
            assert out.ok and out.grasp_mode == seed, (out.reason, out.message)
            got = script.route_of(td["observation", "state"].numpy())
            assert got["route"] == ("left", "right")[seed]
            assert got["grasped"] == 1 and got["lift_cm"] > 5.0
            assert got["closest_cm"] > 100 * (OBSTACLE_HALF_SIZE[1] + 0.05)
    finally:
        recorder.close()


def test_the_stack_study_reads_routes_and_pairs_its_arms() -> None:
    script = _script("stack_obstacle_routes")
    state = np.zeros((3, 48))
    state[:, 25] = -0.17  # cube A, so the box's centre is at x = -0.08, y = 0
    state[:, 27] = [0.02, 0.02, 0.09]  # lifted 7 cm
    state[:, 18] = [0.0, -0.08, -0.15]
    state[:, 19] = [0.0, 0.16, 0.16]
    got = script.route_of(state)
    assert got["route"] == "left" and got["grasped"] == 1 and got["lift_cm"] == 7.0
    assert script._direct_of("mcl") == ("direct", 0, 1, None)
    assert script._direct_of("mcl_50") == ("direct_50", 0, 1, None)
    lay = script.Layout(quick=False)
    assert lay.demos_of("mcl_50") == 50 and lay.run("mcl", 2).parent.name == "StackCubeObstacle-100"
    assert lay.cells("direct") == [(0, 1, None)] and (5, 4, "hard") in lay.cells("mcl")


@pytest.mark.parametrize("name", ["obstacle_routes", "stack_obstacle_routes"])
def test_both_studies_share_one_command_line_that_names_bad_input(name: str) -> None:
    import subprocess
    import sys

    script = SCRIPTS / f"{name}.py"
    bad = [
        (["--arms", "nope"], "unknown arms ['nope']; choose from "),
        (["--seeds", "7"], "training seeds [7] are not in the study's [0, 1, 2]"),
        (["--check-average", "0"], "--check-average needs at least 1 seed, got 0"),
    ]
    for argv, message in bad:
        got = subprocess.run(
            [sys.executable, str(script), *argv], capture_output=True, text=True, timeout=120
        )
        assert got.returncode == 2 and message in got.stderr, (argv, got.stderr[-500:])
