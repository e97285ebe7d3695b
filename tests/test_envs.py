"""Tests for mpcot_rl.envs: the task registry and ManiSkillEnv (TorchRL over ManiSkill3).

Registry and argument-validation tests run without the simulator; tests marked ``sim`` create
SAPIEN scenes (a Vulkan device is needed), ``slow`` ones create several envs or processes.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule

from mpcot_rl.envs import (
    CONTROL_CONVENTIONS,
    AssetsNotInstalledError,
    ManiSkillEnv,
    TaskSpec,
    UnknownTaskError,
    check_assets,
    chunked_actor,
    get_task,
    list_tasks,
    make_env,
)
from mpcot_rl.envs.tasks import replace

TASK = "PickCube"
REQUIRED = (
    "PickCube",
    "PushCube",
    "PullCube",
    "StackCube",
    "LiftPegUpright",
    "PegInsertionSide",
    "PlugCharger",
    "StackPyramid",
    "TwoRobotStackCube",
)


# ------------------------------------------------------------------ registry (no simulator)
def test_required_tasks_are_registered_under_both_names() -> None:
    for name in REQUIRED:
        spec = get_task(name)
        assert spec.name == name
        assert get_task(spec.env_id) is spec
        assert spec.env_id == f"{name}-v1"
    assert list_tasks()[: len(REQUIRED)] == list(REQUIRED)


@pytest.mark.parametrize("name", list_tasks())
def test_every_task_has_instruction_success_condition_and_conventions(name: str) -> None:
    import mani_skill.envs  # noqa: F401
    from mani_skill.utils.registration import REGISTERED_ENVS

    import mpcot_rl.envs.obstacle  # noqa: F401  (the project's own task variants)

    spec = get_task(name)
    assert spec.env_id in REGISTERED_ENVS
    assert len(spec.instruction.split()) >= 4
    assert len(spec.success_condition.split()) >= 8
    assert any(ch.isdigit() for ch in spec.success_condition)  # thresholds are stated
    assert spec.horizon_source and spec.obj_description and spec.goal_description
    conv = spec.action_convention()
    assert conv.control_mode == spec.default_control_mode
    assert "-1 closes" in conv.description and "1 opens" in conv.description
    assert spec.action_dim() == conv.dim * spec.num_arms
    assert spec.default_reward_mode in spec.reward_modes


def test_registry_values_from_the_issue() -> None:
    modes = {
        "PickCube": "pd_ee_delta_pos",
        "PushCube": "pd_ee_delta_pos",
        "PullCube": "pd_ee_delta_pos",
        "StackCube": "pd_ee_delta_pos",
        "PegInsertionSide": "pd_ee_delta_pose",
        "StackPyramid": "pd_ee_delta_pose",
        "TwoRobotStackCube": "pd_joint_pos",
    }
    for name, mode in modes.items():
        assert get_task(name).default_control_mode == mode
    horizons = {
        "PickCube": 100,
        "PushCube": 100,
        "StackCube": 200,
        "PegInsertionSide": 300,
        "PlugCharger": 200,
    }
    for name, steps in horizons.items():
        assert get_task(name).eval_horizon == steps
    assert "0.025 m" in get_task("PickCube").success_condition
    assert get_task("TwoRobotStackCube").num_arms == 2
    assert not get_task("TwoRobotStackCube").action_convention().relative
    assert CONTROL_CONVENTIONS["pd_ee_delta_pose"].rotation_scale == 0.1
    # sparse-only tasks default to a reward mode they support
    assert get_task("PlugCharger").default_reward_mode == "sparse"


def test_motion_planner_flags_match_maniskill() -> None:
    from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS

    from mpcot_rl.collectors.expert import PROJECT_SOLUTIONS

    assert not set(PROJECT_SOLUTIONS) & set(MP_SOLUTIONS)  # the project's own variants only
    for name in list_tasks():
        spec = get_task(name)
        planned = spec.env_id in MP_SOLUTIONS or spec.env_id in PROJECT_SOLUTIONS
        assert spec.has_motion_planner == planned, name


def test_unknown_task_error_lists_registered_tasks() -> None:
    with pytest.raises(UnknownTaskError) as err:
        get_task("PickBanana")
    msg = str(err.value)
    assert "PickBanana" in msg and "PickCube" in msg and "TwoRobotStackCube" in msg
    with pytest.raises(UnknownTaskError):
        ManiSkillEnv("PickBanana-v1")


def test_task_spec_validates_itself() -> None:
    with pytest.raises(ValueError, match="default control mode"):
        replace(get_task(TASK), default_control_mode="pd_ee_pose")
    with pytest.raises(ValueError, match="control mode 'pd_joint_vel' is not supported"):
        get_task(TASK).action_convention("pd_joint_vel")


def test_missing_assets_give_a_clear_error_not_a_prompt() -> None:
    from mpcot_rl.envs import missing_assets

    if not missing_assets("PickSingleYCB-v1"):
        pytest.skip("YCB assets are installed on this machine")
    with pytest.raises(AssetsNotInstalledError, match="download_asset PickSingleYCB-v1"):
        check_assets("PickSingleYCB-v1")
    ycb = TaskSpec(
        name="PickSingleYCB",
        env_id="PickSingleYCB-v1",
        instruction="pick up the object and move it to the goal",
        success_condition="the object is within 0.025 m of the goal and the robot is static",
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=100,
        horizon_source="test",
        obj_actor="obj",
        goal="goal_site",
        goal_kind="position",
        obj_description="the object",
        goal_description="the goal",
        has_motion_planner=False,
    )
    with pytest.raises(AssetsNotInstalledError, match="ycb"):
        ManiSkillEnv(ycb)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"obs_mode": "rgbd"}, r"obs_mode 'rgbd' is not supported; allowed: \['state', 'rgb'\]"),
        ({"control_mode": "pd_joint_vel"}, r"control mode 'pd_joint_vel' .*allowed: \["),
        ({"reward_mode": "dense"}, r"reward mode 'dense' is not supported for PlugCharger"),
        ({"num_envs": 2}, "physx_cuda"),
        ({"sim_backend": "mujoco"}, r"sim_backend 'mujoco' is not supported; allowed"),
        ({"image_size": 0}, "image_size must be a positive int"),
        ({"max_episode_steps": -1}, "max_episode_steps must be a positive int"),
    ],
)
def test_bad_arguments_are_rejected_before_the_simulator_starts(kwargs: dict, match: str) -> None:
    task = "PlugCharger" if "reward_mode" in kwargs else TASK
    with pytest.raises(ValueError, match=match):
        ManiSkillEnv(task, **kwargs)


@pytest.mark.skipif(torch.cuda.is_available(), reason="checks the no-GPU error")
def test_gpu_backend_without_gpu_is_a_clear_error() -> None:
    with pytest.raises(ValueError, match="needs a CUDA GPU"):
        ManiSkillEnv(TASK, sim_backend="physx_cuda", num_envs=4)


def test_chunked_actor_rejects_bad_input() -> None:
    with pytest.raises(TypeError, match="TensorDictModuleBase"):
        chunked_actor(torch.nn.Linear(2, 2), 8)
    module = TensorDictModule(lambda x: x, in_keys=["x"], out_keys=[("vla_action", "chunk")])
    with pytest.raises(ValueError, match="n_steps must be a positive int"):
        chunked_actor(module, 0)


def test_parallel_env_kwargs_avoid_spin_polling_without_a_spare_core(monkeypatch) -> None:
    import os

    from mpcot_rl.envs import parallel_env_kwargs

    monkeypatch.setattr(os, "cpu_count", lambda: 2)
    assert parallel_env_kwargs(2) == {"use_buffers": False}
    assert parallel_env_kwargs(2, use_buffers=True) == {"use_buffers": True}
    monkeypatch.setattr(os, "cpu_count", lambda: 16)
    assert parallel_env_kwargs(2) == {}
    with pytest.raises(ValueError, match="num_workers must be a positive int"):
        make_env(TASK, num_workers=0)


def test_freezing_long_lived_objects_frees_what_an_earlier_freeze_kept(monkeypatch) -> None:
    """What one call froze and is now cyclic garbage is collected by the next call."""
    import gc
    import weakref

    from mpcot_rl.envs import freeze_long_lived_objects

    class Node:
        pass

    monkeypatch.delenv("MPCOT_GC_FREEZE", raising=False)
    a, b = Node(), Node()
    a.other, b.other = b, a  # a reference cycle: only the cyclic collector frees it
    alive = weakref.ref(a)
    try:
        assert freeze_long_lived_objects() is True
        assert gc.get_freeze_count() > 0
        del a, b
        gc.collect()
        assert alive() is not None  # frozen: ordinary collections do not see it
        assert freeze_long_lived_objects() is True
        assert alive() is None  # unfrozen, collected, the survivors frozen again
        monkeypatch.setenv("MPCOT_GC_FREEZE", "0")
        gc.unfreeze()
        assert freeze_long_lived_objects() is False
        assert gc.get_freeze_count() == 0
    finally:
        gc.unfreeze()


# ------------------------------------------------------------------ simulator
@pytest.fixture(scope="module")
def state_env():
    env = ManiSkillEnv(TASK, max_episode_steps=50)
    yield env
    env.close()


@pytest.fixture(scope="module")
def rgb_env():
    env = ManiSkillEnv(TASK, obs_mode="rgb", image_size=64, max_episode_steps=10)
    yield env
    env.close()


def _rollout(env: ManiSkillEnv, seed: int, actions: torch.Tensor) -> TensorDict:
    """States [T+1] (reset, then after each action) and rewards [T] of a seeded rollout."""
    env.set_seed(seed)
    td = env.reset()
    steps, rewards = [td.select("observation", "privileged").clone()], []
    for action in actions:
        td.set("action", action)
        td = env.step(td)["next"]
        steps.append(td.select("observation", "privileged").clone())
        rewards.append(td["reward"].clone())
    out = torch.stack(steps)
    out.set_non_tensor("rewards", torch.stack(rewards))
    return out


@pytest.mark.sim
def test_state_specs_and_contract_keys(state_env: ManiSkillEnv) -> None:
    from torchrl.envs.utils import check_env_specs

    check_env_specs(state_env, seed=0)
    state_env.set_seed(0)
    td = state_env.reset()
    assert td.batch_size == torch.Size([])
    assert td["observation", "state"].shape == (42,)
    assert td["observation", "state"].dtype == torch.float32
    assert td["language_instruction"] == get_task(TASK).instruction
    for key in ("tcp_pose", "obj_pose", "goal_pose"):
        assert td["privileged", key].shape == (7,)
    assert td["privileged", "is_grasped"].dtype == torch.bool
    assert td["privileged", "sim_state"].shape == (70,)
    assert state_env.action_spec.shape == (4,)
    raw = state_env.maniskill_env
    # privileged poses are the simulator's: cube pose, goal position + identity quaternion
    assert torch.allclose(td["privileged", "obj_pose"], raw.cube.pose.raw_pose[0])
    assert torch.allclose(td["privileged", "goal_pose"][:3], raw.goal_site.pose.p[0])
    assert td["privileged", "goal_pose"][3:].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert torch.allclose(td["privileged", "tcp_pose"], raw.agent.tcp.pose.raw_pose[0])


@pytest.mark.sim
def test_privileged_entries_can_be_chosen_and_match_the_full_set(state_env) -> None:
    from torchrl.envs.utils import check_env_specs

    from mpcot_rl.envs import POSE_KEYS

    env = ManiSkillEnv(TASK, max_episode_steps=50, privileged=POSE_KEYS)
    try:
        check_env_specs(env, seed=0)
        assert set(env.observation_spec["privileged"].keys()) == set(POSE_KEYS)
        env.set_seed(3)
        state_env.set_seed(3)
        a, b = env.reset(), state_env.reset()
        assert "sim_state" not in a["privileged"]
        action = torch.full((4,), 0.3)
        for _ in range(3):  # the poses queried directly equal those read from the flat state
            for key in POSE_KEYS:
                assert torch.allclose(a["privileged", key].float(), b["privileged", key].float())
            a = env.step(a.set("action", action))["next"]
            b = state_env.step(b.set("action", action))["next"]
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"unknown entries \['qpos'\]; choose from"):
        ManiSkillEnv(TASK, privileged=["tcp_pose", "qpos"])


@pytest.mark.sim
@pytest.mark.parametrize(
    "task", ["LiftPegUpright", "StackCube", "TwoRobotStackCube", "PlugCharger", "PegInsertionSide"]
)
def test_pose_only_privileged_equals_the_full_set_on_other_goal_kinds(task: str) -> None:
    # a computed goal (LiftPegUpright's upright peg), an object goal, two arms, goals given
    # as poses or actors of the insertion tasks; the one-CPU-env read from SAPIEN (with and
    # without sim_state) against the general path (actor queries, poses from get_state())
    from mpcot_rl.envs import POSE_KEYS

    poses, full, general = (
        ManiSkillEnv(task, privileged=POSE_KEYS),
        ManiSkillEnv(task),
        ManiSkillEnv(task),
    )
    general._single_cpu_env = False  # what a batched or GPU-simulated env takes
    try:
        for env in (poses, full, general):
            env.set_seed(1)
        a, b, c = poses.reset(), full.reset(), general.reset()
        assert general._state_reader is None and full._state_reader is not None
        for _ in range(2):
            for key in POSE_KEYS:
                assert a["privileged", key].shape == c["privileged", key].shape
                assert torch.allclose(a["privileged", key].float(), c["privileged", key].float())
                assert torch.allclose(b["privileged", key].float(), c["privileged", key].float())
            assert torch.equal(b["privileged", "sim_state"], c["privileged", "sim_state"])
            action = torch.full((poses.action_dim,), 0.3)
            a, b, c = (
                e.step(x.set("action", action))["next"]
                for e, x in ((poses, a), (full, b), (general, c))
            )
    finally:
        poses.close()
        full.close()
        general.close()


@pytest.mark.sim
@pytest.mark.parametrize("task", ["PickCube", "StackCube"])
def test_privileged_poses_follow_the_scene_across_reconfiguring_resets(task: str) -> None:
    # ManiSkill builds new robot and actor objects at each reconfiguration: the privileged
    # entries must read the live scene, not the first scene's removed entities
    from mpcot_rl.envs import POSE_KEYS

    for privileged in (POSE_KEYS, True):
        env = ManiSkillEnv(task, privileged=privileged, reconfiguration_freq=1)
        try:
            raw = env.maniskill_env
            seen = []
            for seed in (1, 2, 3):
                env.set_seed(seed)
                td = env.reset()
                td = env.step(td.set("action", torch.zeros(env.action_dim)))["next"]
                obj = getattr(raw, env.task.obj_actor).pose.raw_pose[0]
                assert torch.allclose(td["privileged", "obj_pose"], obj, atol=1e-6)
                tcp = raw.agent.tcp.pose.raw_pose[0]
                assert torch.allclose(td["privileged", "tcp_pose"], tcp, atol=1e-6)
                seen.append(td["privileged", "obj_pose"][:2])
            assert not torch.allclose(seen[0], seen[1])  # the seeds place the object apart
        finally:
            env.close()


@pytest.mark.sim
def test_rgb_env_renders_only_the_cameras_asked_for_across_scene_rebuilds() -> None:
    from torchrl.envs.utils import check_env_specs

    env = ManiSkillEnv(
        TASK, obs_mode="rgb", image_size=32, cameras=["image"], reconfiguration_freq=1
    )
    try:
        check_env_specs(env, seed=0)
        for seed in (0, 1):  # every reset rebuilds the scene and its sensors
            env.set_seed(seed)
            td = env.reset()
            assert set(td["observation"].keys()) == {"state", "image"}
            assert td["observation", "image"].shape == (3, 32, 32)
            assert list(env.maniskill_env.unwrapped._sensors) == ["base_camera"]
            td = env.step(td.set("action", torch.zeros(4)))["next"]
            assert td["observation", "image"].float().std() > 1.0  # a rendered scene
    finally:
        env.close()
    with pytest.raises(ValueError, match=r"cameras: \['depth'\] is not a non-empty subset"):
        ManiSkillEnv(TASK, obs_mode="rgb", cameras=["depth"])


@pytest.mark.sim
def test_rgb_specs_and_images_are_not_blank(rgb_env: ManiSkillEnv) -> None:
    from torchrl.envs.utils import check_env_specs

    check_env_specs(rgb_env, seed=0)
    rgb_env.set_seed(0)
    td = rgb_env.reset()
    front, wrist = td["observation", "image"], td["observation", "wrist_image"]
    assert front.shape == wrist.shape == (3, 64, 64)
    assert front.dtype == wrist.dtype == torch.uint8
    for img in (front, wrist):
        assert img.float().std() > 10  # not a constant (blank) frame
    assert not torch.equal(front, wrist)  # two different cameras
    # proprioception + ManiSkill's non-visual extras: qpos 9, qvel 9, is_grasped, tcp 7, goal 3
    assert td["observation", "state"].shape == (29,)
    frame = rgb_env.render()
    assert frame.ndim == 3 and frame.shape[-1] == 3 and frame.float().std() > 10


def _leaves(td: TensorDict) -> dict:
    from tensordict.utils import is_non_tensor

    return {
        k: (v.data if is_non_tensor(v) else v)
        for k, v in td.items(
            True, True, is_leaf=lambda c: is_non_tensor(c) or not hasattr(c, "keys")
        )
    }


def _count_generic_step_mdp(env, monkeypatch) -> tuple[list, Any]:
    """A list that grows by one at each call of TorchRL's ``_StepMDP``, and one for ``env``."""
    from torchrl.envs.utils import _StepMDP

    calls: list = []
    call = _StepMDP.__call__
    monkeypatch.setattr(_StepMDP, "__call__", lambda s, td: calls.append(1) or call(s, td))
    return calls, _StepMDP(env, exclude_action=False)


@pytest.mark.sim
def test_fast_step_mdp_equals_torchrl_step_mdp_on_real_steps(monkeypatch) -> None:
    env = ManiSkillEnv(TASK, max_episode_steps=6, privileged=["tcp_pose", "is_grasped"])
    try:
        generic_calls, reference = _count_generic_step_mdp(env, monkeypatch)
        env.set_seed(0)
        td = env.reset()
        for t in range(8):  # crosses the truncation at step 6 and the reset after it
            td.set("action", torch.full((4,), 0.2 * (-1) ** t))
            td.set("policy_out", TensorDict(logits=torch.ones(3), batch_size=[]))
            td = env.step(td)
            fast, calls = env._step_mdp(td), len(generic_calls)
            assert calls == 0  # this env's layout takes the fast path ...
            slow = reference(td)  # ... which gives what TorchRL's own gives
            a, b = _leaves(fast), _leaves(slow)
            assert a.keys() == b.keys() and "policy_out" in fast and "reward" not in fast
            for key, value in a.items():
                assert value == b[key] if isinstance(value, str) else torch.equal(value, b[key])
            # nested TensorDicts are new containers, not the ones of "next" or of the root
            assert fast["observation"] is not td["next", "observation"]
            assert fast["privileged"] is not td["next", "privileged"]
            assert fast["policy_out"] is not td["policy_out"]
            generic_calls.clear()
            td = env.maybe_reset(fast)
        assert td["privileged", "tcp_pose"].shape == (7,)
        # a root observation entry that "next" lacks: TorchRL merges the two, so it decides
        td.set("action", torch.zeros(4))
        td.set(("observation", "extra"), torch.ones(2))
        td = env.step(td)
        merged = env._step_mdp(td)
        assert len(generic_calls) == 1 and torch.equal(
            merged["observation", "extra"], torch.ones(2)
        )
        assert _leaves(merged).keys() == _leaves(reference(td)).keys()
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("kind", ["make_env", "eval_history"])
def test_transformed_env_fast_step_mdp_equals_torchrl_step_mdp(kind: str, monkeypatch) -> None:
    # make_env's InitTracker, and the evaluation env (episode seeds, InitTracker, CatFrames
    # history): the transformed env's one-pass step_mdp gives what TorchRL's own gives

    from mpcot_rl.envs import TransformedManiSkillEnv, make_env
    from mpcot_rl.evaluation import make_eval_env

    if kind == "make_env":
        env = make_env(TASK, max_episode_steps=5, privileged=["obj_pose"])
    else:
        env = make_eval_env(TASK, [3, 4], max_episode_steps=5, state_history=True)
    assert isinstance(env, TransformedManiSkillEnv)
    try:
        generic_calls, reference = _count_generic_step_mdp(env, monkeypatch)
        env.set_seed(0)
        td = env.reset()
        for t in range(7):  # crosses the truncation at step 5 and the reset after it
            td.set("action", torch.full((4,), 0.2 * (-1) ** t))
            td = env.step(td)
            fast = env._step_mdp(td)
            assert not generic_calls  # the fast path ...
            slow = reference(td)  # ... gives what TorchRL's own gives
            a, b = _leaves(fast), _leaves(slow)
            assert a.keys() == b.keys() and "is_init" in a
            for key, value in a.items():
                assert value == b[key] if isinstance(value, str) else torch.equal(value, b[key])
            assert fast["observation"] is not td["next", "observation"]
            generic_calls.clear()
            td = env.maybe_reset(fast)
            assert bool(td["is_init"]) == (t == 4)  # the new episode's first step is marked
        if kind == "eval_history":
            assert (
                td["observation", "state_history"].shape[-1]
                == 2 * td["observation", "state"].shape[-1]
            )
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("task", ["PickCube", "PegInsertionSide", "TwoRobotStackCube"])
def test_direct_sim_state_read_equals_maniskill_get_state(task: str, monkeypatch) -> None:
    # one arm / two arms, delta-EE / absolute joints, across reconfiguring resets
    env = ManiSkillEnv(task, max_episode_steps=4, reconfiguration_freq=1)
    try:
        raw = env.maniskill_env
        assert env._state_reader is not None
        env.set_seed(0)
        td = env.reset()
        for t in range(10):  # two resets, each a new scene
            assert torch.equal(td["privileged", "sim_state"], raw.get_state()[0])
            td.set("action", torch.full((env.action_dim,), 0.3 * (-1) ** t))
            _, td = env.step_and_maybe_reset(td)
        # a state the direct read does not reproduce (e.g. a controller's own entries): the
        # reader is not used, and ManiSkill's get_state() is what the env writes
        longer = torch.cat([raw.get_state(), torch.ones(1, 2)], dim=-1)
        monkeypatch.setattr(raw, "get_state", lambda: longer)
        td = env.reset()
        assert env._state_reader is None and torch.equal(td["privileged", "sim_state"], longer[0])
    finally:
        env.close()


@pytest.mark.sim
def test_done_flags_are_completed_only_where_missing(state_env: ManiSkillEnv) -> None:
    # _step writes all three flags, so TorchRL's completion is skipped; a TensorDict from
    # elsewhere missing some still gets TorchRL's rule (terminated from done, truncated False)
    spec = state_env.full_done_spec
    done = torch.ones(1, dtype=torch.bool)
    full = TensorDict(done=done, terminated=done, truncated=~done, batch_size=[])
    assert ManiSkillEnv._complete_done(spec, full) is full and len(full.keys()) == 3
    partial = ManiSkillEnv._complete_done(spec, TensorDict(done=done, batch_size=[]))
    assert partial["terminated"].item() is True and partial["truncated"].item() is False
    state_env.run_type_checks = True  # TorchRL's full per-step checks still run on request
    try:
        state_env.set_seed(0)
        td = state_env.reset().set("action", torch.zeros(4))
        assert state_env.step(td)["next", "reward"].dtype == torch.float32
    finally:
        state_env.run_type_checks = False


@pytest.mark.sim
def test_seeding_gives_same_scene_and_same_rollout(state_env: ManiSkillEnv) -> None:
    actions = torch.rand(15, 4, generator=torch.Generator().manual_seed(0)) * 2 - 1
    a = _rollout(state_env, 5, actions)
    b = _rollout(state_env, 5, actions)
    c = _rollout(state_env, 6, actions)
    assert torch.equal(a["observation", "state"], b["observation", "state"])
    assert torch.equal(a["privileged", "sim_state"], b["privileged", "sim_state"])
    assert torch.equal(a.get_non_tensor("rewards"), b.get_non_tensor("rewards"))
    assert not torch.equal(a["observation", "state"][0], c["observation", "state"][0])
    # a second env instance gives the same initial scene for the same seed
    other = ManiSkillEnv(TASK)
    try:
        other.set_seed(5)
        assert torch.equal(
            other.reset()["privileged", "sim_state"], a["privileged", "sim_state"][0]
        )
    finally:
        other.close()


@pytest.mark.sim
def test_sim_state_restore_replays_the_same_future(state_env: ManiSkillEnv) -> None:
    actions = torch.rand(12, 4, generator=torch.Generator().manual_seed(1)) * 2 - 1
    ref = _rollout(state_env, 3, actions)
    saved = ref["privileged", "sim_state"][6]
    td = state_env.set_sim_state(saved, elapsed_steps=6)
    assert torch.allclose(td["observation", "state"], ref["observation", "state"][6], atol=1e-5)
    for t in range(6, 12):
        td.set("action", actions[t])
        td = state_env.step(td)["next"]
        assert torch.allclose(
            td["observation", "state"], ref["observation", "state"][t + 1], atol=1e-4
        )
    with pytest.raises(ValueError, match=r"sim_state has shape \(5,\); expected \(70,\)"):
        state_env.set_sim_state(torch.zeros(5))


@pytest.mark.sim
def test_success_comes_from_maniskill_evaluate(state_env: ManiSkillEnv) -> None:
    from mani_skill.utils.structs.pose import Pose

    state_env.set_seed(0)
    td = state_env.reset()
    assert not td["success"].item()
    raw = state_env.maniskill_env
    # put the cube on the goal with the robot at rest: ManiSkill's success test holds
    raw.cube.set_pose(Pose.create_from_pq(p=raw.goal_site.pose.p, q=raw.cube.pose.q))
    raw.agent.robot.set_qvel(torch.zeros_like(raw.agent.robot.get_qvel()))
    moved = state_env.set_sim_state(raw.get_state()[0])
    assert moved["success"].item()
    assert torch.allclose(moved["privileged", "obj_pose"][:3], moved["privileged", "goal_pose"][:3])


@pytest.mark.sim
def test_computed_upright_goal_satisfies_lift_peg_success() -> None:
    from mani_skill.utils.structs.pose import Pose

    env = ManiSkillEnv("LiftPegUpright")
    try:
        env.set_seed(0)
        td = env.reset()
        assert not td["success"].item()
        goal = td["privileged", "goal_pose"]
        raw = env.maniskill_env
        raw.peg.set_pose(Pose.create_from_pq(p=goal[:3].unsqueeze(0), q=goal[3:].unsqueeze(0)))
        assert env.set_sim_state(raw.get_state()[0])["success"].item()
    finally:
        env.close()


@pytest.mark.sim
def test_truncation_at_max_episode_steps() -> None:
    env = ManiSkillEnv(TASK, max_episode_steps=4, terminate_on_success=False)
    try:
        env.set_seed(0)
        out = env.rollout(4, break_when_any_done=False)
        assert out["next", "truncated"].squeeze(-1).tolist() == [False, False, False, True]
        assert out["next", "done"].squeeze(-1).tolist() == [False, False, False, True]
        assert not out["next", "terminated"].any()
    finally:
        env.close()


@pytest.mark.sim
def test_bad_actions_raise_value_error(state_env: ManiSkillEnv) -> None:
    state_env.set_seed(0)
    td = state_env.reset()
    td.set("action", torch.zeros(7))
    with pytest.raises(ValueError, match=r"action has shape \(7,\); .*expects \(4,\)"):
        state_env.step(td)
    td.set("action", torch.tensor([0.0, float("nan"), 0.0, 0.0]))
    with pytest.raises(ValueError, match="non-finite values"):
        state_env.step(td)


class _ChunkPolicy(torch.nn.Module):
    """Emits chunk[h] = (query index, h) so the executed actions reveal the cadence."""

    def __init__(self, horizon: int, action_dim: int) -> None:
        super().__init__()
        self.horizon, self.action_dim, self.calls = horizon, action_dim, 0

    def forward(self, state: torch.Tensor) -> torch.Tensor:
        self.calls += 1
        chunk = torch.zeros(*state.shape[:-1], self.horizon, self.action_dim)
        chunk[..., 0] = 0.01 * self.calls
        chunk[..., 1] = 0.1 * torch.arange(self.horizon, dtype=torch.float32)
        return chunk


@pytest.mark.sim
def test_chunked_execution_queries_once_per_chunk() -> None:
    horizon, steps = 8, 20
    env = make_env(TASK, max_episode_steps=50, terminate_on_success=False)
    try:
        inner = _ChunkPolicy(horizon, 4)
        policy = chunked_actor(
            TensorDictModule(
                inner, in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")]
            ),
            horizon,
        )
        env.set_seed(0)
        out = env.rollout(steps, policy, break_when_any_done=False)
        assert inner.calls == math.ceil(steps / horizon)  # 3 queries for 20 steps
        actions = out["action"]
        assert actions.shape == (steps, 4)
        expected_query = torch.arange(steps) // horizon + 1
        assert torch.allclose(actions[:, 0], 0.01 * expected_query.float())
        assert torch.allclose(actions[:, 1], 0.1 * (torch.arange(steps) % horizon).float())
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_parallel_env_two_workers_with_chunked_policy() -> None:
    horizon = 4
    env = make_env(TASK, num_workers=2, max_episode_steps=50)
    try:
        inner = _ChunkPolicy(horizon, 4)
        policy = chunked_actor(
            TensorDictModule(
                inner, in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")]
            ),
            horizon,
        )
        env.set_seed(0)
        out = env.rollout(8, policy, break_when_any_done=False)
        assert out.batch_size == (2, 8)
        assert inner.calls == 2
        assert out["language_instruction"][0][0] == get_task(TASK).instruction
        state = out["observation", "state"]
        assert not torch.equal(state[0, 0], state[1, 0])  # workers got different seeds
        assert out["privileged", "sim_state"].shape == (2, 8, 70)
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("name", list_tasks())
def test_every_registered_task_constructs_and_steps(name: str) -> None:
    spec = get_task(name)
    env = ManiSkillEnv(name, max_episode_steps=3)
    try:
        assert env.control_mode == spec.default_control_mode
        assert env.action_spec.shape == (spec.action_dim(),)
        env.set_seed(0)
        td = env.reset()
        assert td["privileged", "tcp_poses"].shape == (spec.num_arms, 7)
        quat = td["privileged", "goal_pose"][3:]
        assert torch.isclose(quat.norm(), torch.tensor(1.0), atol=1e-4)
        # the env's action must be mid-range: zeros for relative modes, current qpos otherwise
        if spec.action_convention().relative:
            action = torch.zeros(spec.action_dim())
        else:
            qpos = [a.robot.get_qpos()[0, :7] for a in env._agents]
            action = torch.cat([torch.cat([q, torch.ones(1)]) for q in qpos])
        td.set("action", action)
        nxt = env.step(td)["next"]
        assert nxt["reward"].shape == (1,) and torch.isfinite(nxt["reward"]).all()
        assert nxt["success"].dtype == torch.bool
        # the registry's action scale is the live controller's
        conv = spec.action_convention()
        arm = env._agents[0].controller.configs["arm"]
        if conv.translation_scale is not None:
            assert arm.pos_upper == pytest.approx(conv.translation_scale)
        if conv.rotation_scale is not None and hasattr(arm, "rot_upper"):
            assert arm.rot_upper == pytest.approx(conv.rotation_scale)
    finally:
        env.close()


@pytest.mark.sim
def test_benchmark_command_runs(capsys: pytest.CaptureFixture[str]) -> None:
    from mpcot_rl.envs import benchmark

    parser = argparse.ArgumentParser()
    benchmark.add_arguments(parser)
    args = parser.parse_args(
        ["--modes", "state", "--processes", "1", "--steps", "20", "--also-wrapped"]
    )
    assert benchmark.run(args) == 0
    out = capsys.readouterr().out
    assert "PickCube" in out and "overhead" in out and "%" in out
    rows = [line.split() for line in out.splitlines() if line.startswith("PickCube")]
    assert [row[5] for row in rows] == ["bare", "make_env"]  # one row each, in that order
