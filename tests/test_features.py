"""Task-relative state features, the state-history input, and demo trimming after success."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from mpcot_rl.backbones import StateBackbone
from mpcot_rl.data import _training_view, _trim_after_success
from mpcot_rl.features import feature_matrix, feature_names


def _pickcube_state(n: int) -> torch.Tensor:
    s = torch.randn(n, 42)
    s[:, 36:39] = s[:, 29:32] - s[:, 19:22]  # tcp_to_obj = obj - tcp
    s[:, 39:42] = s[:, 26:29] - s[:, 29:32]  # obj_to_goal = goal - obj
    return s


def test_pickcube_relative_features_are_relative() -> None:
    w = feature_matrix("pickcube_relative", 42)
    s = _pickcube_state(5)
    f = s @ w.T
    names = feature_names("pickcube_relative")
    assert len(names) == f.shape[-1] == 14
    tcp_to_goal = f[:, [names.index(f"tcp_to_goal_{a}") for a in "xyz"]]
    torch.testing.assert_close(tcp_to_goal, s[:, 26:29] - s[:, 19:22])
    # moving the whole scene in xy (TCP, goal and object alike) leaves the features unchanged
    shifted = s.clone()
    for sl in (slice(19, 21), slice(26, 28), slice(29, 31)):
        shifted[:, sl] += 0.3
    torch.testing.assert_close(shifted @ w.T, f)
    # the arm's joint angles (absolute position in disguise) are not used
    assert not bool(w[:, :7].any())


def test_stackcube_relative_features_use_only_relative_positions() -> None:
    w = feature_matrix("stackcube_relative", 48)
    assert w.shape == (14, 48)
    assert not bool(w[:, :7].any())  # no arm joint angles
    assert not bool(w[:, [18, 19, 25, 26, 32, 33]].any())  # no absolute x/y of TCP or cubes


def test_feature_errors() -> None:
    with pytest.raises(ValueError, match="unknown state feature set 'nope'"):
        feature_matrix("nope", 42)
    with pytest.raises(ValueError, match="needs a 42-D state, got 48-D"):
        feature_matrix("pickcube_relative", 48)


def test_state_backbone_with_features_and_history() -> None:
    backbone = StateBackbone(42, 16, hidden=16, features="pickcube_relative", history=True)
    assert backbone.in_keys[0] == ("observation", "state_history")
    prev, cur = _pickcube_state(3), _pickcube_state(3)
    x = backbone.inputs(torch.cat([prev, cur], -1))
    w = backbone.feature_matrix
    torch.testing.assert_close(x, torch.cat([cur @ w.T, (cur - prev) @ w.T], -1))
    backbone.fit_input_statistics(torch.cat([prev, cur], -1))
    z = backbone.state_norm(x)
    torch.testing.assert_close(z.mean(0), torch.zeros(28), atol=1e-5, rtol=0)
    td = TensorDict(
        {"observation": {"state_history": torch.cat([prev, cur], -1)}, "language_instruction": "x"},
        batch_size=[3],
    )
    assert backbone.eval()(td)["context"].shape == (3, 16)
    with pytest.raises(ValueError, match="last dim 84"):
        backbone.inputs(cur)


def test_input_noise_only_in_training() -> None:
    backbone = StateBackbone(4, 8, hidden=8, use_instruction=False, input_noise=0.5)
    s = torch.randn(2, 4)
    backbone.eval()
    torch.testing.assert_close(backbone.encode(s), backbone.encode(s))
    backbone.train()
    assert not torch.allclose(backbone.encode(s), backbone.encode(s))
    with pytest.raises(ValueError, match="input_noise"):
        StateBackbone(4, 8, input_noise=-1.0)


def _episodes() -> TensorDict:
    # two episodes of 6 steps; the first succeeds from frame 2 on, the second never
    n = 12
    frame = torch.arange(6).repeat(2)
    success = torch.zeros(n, 1, dtype=torch.bool)
    success[2:6] = True
    done = (frame == 5).unsqueeze(-1)
    return TensorDict(
        {
            "episode": torch.arange(2).repeat_interleave(6),
            "frame": frame,
            ("observation", "state"): torch.arange(n, dtype=torch.float32).unsqueeze(-1),
            "action": torch.zeros(n, 1),
            ("next", "success"): success,
            ("next", "done"): done,
            ("next", "terminated"): done.clone(),
        },
        batch_size=[n],
    )


def test_trim_after_success() -> None:
    data = _trim_after_success(_episodes(), 1)
    assert data["frame"].tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 4, 5]
    assert data["next", "done"].squeeze(-1).tolist() == [0, 0, 0, 1, 0, 0, 0, 0, 0, 1]
    with pytest.raises(ValueError, match="trim_after_success"):
        _trim_after_success(_episodes(), -1)


def test_training_view_adds_the_state_history() -> None:
    view = _training_view(_episodes(), None)[:]
    hist = view["observation", "state_history"]
    # [s_{t-1}; s_t], with s_{-1} = s_0 at each episode start (as CatFrames pads at a reset)
    assert hist[0].tolist() == [0.0, 0.0] and hist[1].tolist() == [0.0, 1.0]
    assert hist[6].tolist() == [6.0, 6.0] and hist[7].tolist() == [6.0, 7.0]


def test_training_view_drops_noop_steps_before_the_history() -> None:
    data = _episodes()
    action = torch.zeros(12, 2)  # [arm, gripper]
    action[:, 0] = 0.5
    action[1:4, 0] = 0.0  # episode 0: steps 1-3 still; 2 and 3 keep step 1's gripper command
    action[1:4, 1] = 1.0
    action[6:12, 0] = 0.0  # episode 1: still and constant throughout, last step kept
    data["action"] = action
    view = _training_view(data, None, drop_noops=True)[:]
    assert view["frame"].tolist() == [0, 1, 4, 5, 0, 5]
    hist = view["observation", "state_history"]
    assert hist[2].tolist() == [1.0, 4.0]  # s_{t-1} is the previous kept step
    assert view["next", "done"].squeeze(-1).tolist() == [0, 0, 0, 1, 0, 1]
    assert _training_view(data, None)[:].shape == (12,)  # off by default


@pytest.mark.sim
def test_training_and_evaluation_build_the_same_state_history() -> None:
    """One real episode: the training view's ``[s_{t-1}; s_t]`` equals what ``CatFrames`` gives
    the policy in evaluation (``make_eval_env(state_history=True)``), step by step."""
    from mpcot_rl.evaluation import make_eval_env

    env = make_eval_env("PickCube", [5000], max_episode_steps=12, state_history=True)
    try:
        torch.manual_seed(0)
        rollout = env.rollout(12, break_when_any_done=False)  # random actions
    finally:
        env.close()
    states = rollout["observation", "state"]  # (T, S)
    n = states.shape[0]
    episode = TensorDict(
        {
            "episode": torch.zeros(n, dtype=torch.long),
            "frame": torch.arange(n),
            "observation": {"state": states},
            "action": rollout["action"],
            ("next", "success"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )
    view = _training_view(episode, None)[:]
    torch.testing.assert_close(
        view["observation", "state_history"], rollout["observation", "state_history"]
    )


def test_peginsertion_relative_features_read_the_real_state_layout() -> None:
    """The 43-D flat state's slices are the ones the set's comments name (one real reset)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    env = gym.make("PegInsertionSide-v1", obs_mode="state_dict", control_mode="pd_ee_delta_pose")
    flat_env = gym.make("PegInsertionSide-v1", obs_mode="state", control_mode="pd_ee_delta_pose")
    try:
        d, _ = env.reset(seed=3)
        s, _ = flat_env.reset(seed=3)
        u = env.unwrapped
        head = (u.box_hole_pose.inv() * u.peg_head_pose).p[0].float()  # ManiSkill's own
    finally:
        env.close()
        flat_env.close()
    w = feature_matrix("peginsertion_relative", 43)
    backbone = StateBackbone(43, 8, hidden=8, features="peginsertion_hole")
    names = feature_names("peginsertion_hole")
    assert names[: w.shape[0]] == feature_names("peginsertion_relative")
    f = dict(zip(names, backbone.inputs(s)[0], strict=True))
    ex = d["extra"]
    # the derived features: the peg head in the hole's frame, as ManiSkill's success test reads it
    torch.testing.assert_close(torch.stack([f[f"head_in_hole_{a}"] for a in "xyz"]), head)
    torch.testing.assert_close(
        float(torch.stack([f[f"peg_axis_in_hole_{a}"] for a in "xyz"]).norm()), 1.0
    )
    got = torch.stack([f[f"peg_to_hole_{a}"] for a in "xyz"])
    torch.testing.assert_close(got, (ex["box_hole_pose"][0, :3] - ex["peg_pose"][0, :3]).float())
    got = torch.stack([f[f"tcp_to_peg_{a}"] for a in "xyz"])
    torch.testing.assert_close(got, (ex["peg_pose"][0, :3] - ex["tcp_pose"][0, :3]).float())
    torch.testing.assert_close(f["hole_qw"], ex["box_hole_pose"][0, 3].float())
    torch.testing.assert_close(f["peg_half_length"], ex["peg_half_size"][0, 0].float())
    torch.testing.assert_close(f["hole_radius"], ex["box_hole_radius"][0].float())
    assert not bool(w[:, :7].any())  # no arm joint angles
    # moving the whole scene in xy (TCP, peg and hole alike) leaves the features unchanged
    shifted = s.float().clone()
    for start in (18, 25, 35):
        shifted[:, start : start + 2] += 0.3
    torch.testing.assert_close(backbone.inputs(shifted), backbone.inputs(s))


@pytest.mark.parametrize(
    ("env_id", "features", "joint_set", "state_dim"),
    [
        ("PickCube-v1", "pickcube_joint_ik", "pickcube_joint", 42),
        ("StackCube-v1", "stackcube_joint_ik", "stackcube_joint", 48),
    ],
)
def test_joint_offsets_move_the_real_arm_onto_their_targets(
    env_id: str, features: str, joint_set: str, state_dim: int
) -> None:
    """The ``*_joint_ik`` sets' derived features, added to the real arm's joints, bring SAPIEN's
    TCP most of the way to each target (first order, from 15-21 cm away): PickCube's cube and
    goal; StackCube's red cube and its stacked place, 0.04 m above the green cube (not the
    green cube itself)."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    env = gym.make(env_id, obs_mode="state", control_mode="pd_joint_pos")
    try:
        s, _ = env.reset(seed=4)
        u = env.unwrapped
        backbone = StateBackbone(state_dim, 8, hidden=8, features=features)
        names = feature_names(features)
        assert names[:-14] == feature_names(joint_set)
        f = dict(zip(names, backbone.inputs(s)[0], strict=True))
        if env_id == "PickCube-v1":
            targets = {"obj": u.cube.pose.p[0], "goal": u.goal_site.pose.p[0]}
        else:
            place = u.cubeB.pose.p[0] + torch.tensor([0.0, 0.0, 0.04])
            targets = {"cubeA": u.cubeA.pose.p[0], "stack": place}
        q0 = u.agent.robot.get_qpos().clone()
        tcp0 = u.agent.tcp.pose.p[0].clone()
        for what, target in targets.items():
            qpos = q0.clone()
            qpos[0, :7] += torch.stack([f[f"dq_to_{what}_{i + 1}"] for i in range(7)])
            u.agent.robot.set_qpos(qpos)
            before, after = (target - tcp0).norm(), (target - u.agent.tcp.pose.p[0]).norm()
            assert before > 0.1 and after < 0.25 * before, (what, float(before), float(after))
            if what == "stack":  # the place above B, not B itself (2.7 cm nearer at seed 4)
                to_b = (u.cubeB.pose.p[0] - u.agent.tcp.pose.p[0]).norm()
                assert after < to_b - 0.02, (float(after), float(to_b))
            u.agent.robot.set_qpos(q0)
    finally:
        env.close()


def test_grasp_yaw_is_the_turn_to_the_motion_planners_grasp() -> None:
    """``stackcube_relative_yaw``'s derived feature is the yaw from the TCP to the grasp pose
    ManiSkill's StackCube planner computes (the cube's face nearest the fingers' closing
    direction), to float precision, at seeds whose turns reach both signs and the wrap."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    import numpy as np
    from mani_skill.examples.motionplanning.base_motionplanner.utils import (
        compute_grasp_info_by_obb,
        get_actor_obb,
    )

    from mpcot_rl.envs.tasks import grasp_yaw

    env = gym.make("StackCube-v1", obs_mode="state", control_mode="pd_joint_pos")
    down = np.array([0.0, 0.0, -1.0])
    try:
        turns = []
        for seed in range(6):
            s, _ = env.reset(seed=seed)
            u = env.unwrapped
            closing = u.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
            info = compute_grasp_info_by_obb(
                get_actor_obb(u.cubeA), approaching=down, target_closing=closing, depth=0.025
            )
            grasp = u.agent.build_grasp_pose(down, info["closing"], u.cubeA.pose.sp.p)
            planner = grasp_yaw(
                u.agent.tcp.pose.q, torch.tensor(grasp.q, dtype=torch.float32)[None]
            )
            backbone = StateBackbone(48, 8, hidden=8, features="stackcube_relative_yaw")
            assert feature_names("stackcube_relative_yaw")[-1] == "grasp_yaw"
            turns.append(float(backbone.inputs(s)[0, -1]))
            assert abs(turns[-1] - float(planner)) < 1e-4, (seed, turns[-1], float(planner))
            both = StateBackbone(48, 8, hidden=8, features="stackcube_relative_ik_yaw").inputs(s)
            ik = StateBackbone(48, 8, hidden=8, features="stackcube_relative_ik").inputs(s)
            torch.testing.assert_close(both[0, :-1], ik[0])
            assert float(both[0, -1]) == turns[-1]
        assert min(turns) < -0.2 and max(turns) > 0.7  # both ways, up to the wrap at pi / 4
    finally:
        env.close()


def test_pickcube_grasp_yaw_reads_the_tcp_and_cube_orientations() -> None:
    """``pickcube_joint_ik_yaw``: ``pickcube_joint_ik`` and the turn from the TCP to the cube."""
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)

    from mpcot_rl.envs.tasks import grasp_yaw

    env = gym.make("PickCube-v1", obs_mode="state", control_mode="pd_joint_pos")
    try:
        turns = []
        for seed in range(4):
            s, _ = env.reset(seed=seed)
            u = env.unwrapped
            f = StateBackbone(42, 8, hidden=8, features="pickcube_joint_ik_yaw").inputs(s)[0]
            ik = StateBackbone(42, 8, hidden=8, features="pickcube_joint_ik").inputs(s)[0]
            torch.testing.assert_close(f[:-1], ik)
            turns.append(float(f[-1]))
            assert abs(turns[-1] - float(grasp_yaw(u.agent.tcp.pose.q, u.cube.pose.q))) < 1e-5
        assert max(abs(t) for t in turns) > 0.1  # the cubes are turned
    finally:
        env.close()
