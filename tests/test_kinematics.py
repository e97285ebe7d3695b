"""Forward kinematics against SAPIEN's TCP pose (ManiSkill on physx_cpu)."""

from __future__ import annotations

import pytest
import torch

from mpcot_rl.kinematics import ArmKinematics, bimanual_panda


def _quat_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Rotation angle between two wxyz quaternions (sign-invariant)."""
    dot = (q1 * q2).sum(-1).abs().clamp(max=1.0)
    return 2 * torch.arccos(dot)


def test_base_pose_is_applied_and_shapes() -> None:
    joints = torch.randn(3, 5, 7) * 0.5  # (..., H, 7)
    local = ArmKinematics()
    moved = ArmKinematics(base_pose=[1.0, 2.0, 3.0, 0.0, 0.0, 0.0, 1.0])  # 180 deg about z
    p0, q0 = local.forward_kinematics(joints)
    p1, q1 = moved.forward_kinematics(joints)
    assert p0.shape == (3, 5, 3) and q0.shape == (3, 5, 4)
    expected = torch.stack([-p0[..., 0] + 1.0, -p0[..., 1] + 2.0, p0[..., 2] + 3.0], -1)
    torch.testing.assert_close(p1, expected, atol=1e-5, rtol=0)
    assert (_quat_angle(q0, q1) - torch.pi).abs().max() < 1e-3
    torch.testing.assert_close(q0.norm(dim=-1), torch.ones(3, 5))
    assert (q0[..., 0] >= 0).all()


def test_bimanual_split_and_gripper() -> None:
    kin = bimanual_panda([[0, -0.4, 0, 1, 0, 0, 0], [0.1, 0.4, 0, 1, 0, 0, 0]])
    chunk = torch.randn(25, 16) * 0.3
    left, right = kin.ee_trajectories(chunk)
    torch.testing.assert_close(left.gripper, chunk[:, 7])
    torch.testing.assert_close(right.gripper, chunk[:, 15])
    ref_r, _ = ArmKinematics().forward_kinematics(chunk[:, 8:15])
    torch.testing.assert_close(
        right.position, ref_r + torch.tensor([0.1, 0.4, 0.0]), atol=1e-5, rtol=0
    )
    with pytest.raises(ValueError):
        bimanual_panda([[0, 0, 0, 1, 0, 0, 0]])


@pytest.mark.sim
def test_fk_matches_sapien_tcp_pose() -> None:
    gym = pytest.importorskip("gymnasium")
    pytest.importorskip("mani_skill.envs")
    env = gym.make("PickCube-v1", obs_mode="state", sim_backend="physx_cpu")
    try:
        env.reset(seed=0)
        agent = env.unwrapped.agent
        kin = ArmKinematics(base_pose=agent.robot.pose.raw_pose[0])
        g = torch.Generator().manual_seed(0)
        for _ in range(5):
            qpos = agent.robot.get_qpos()[0].clone()
            qpos[:7] += 0.4 * torch.randn(7, generator=g)
            agent.robot.set_qpos(qpos.unsqueeze(0))
            tcp = agent.tcp.pose.raw_pose[0]
            pos, quat = kin.forward_kinematics(qpos[:7])
            assert (pos - tcp[:3]).norm() < 1e-4
            assert _quat_angle(quat, tcp[3:]) < 1e-3
    finally:
        env.close()


def test_joint_displacement_is_the_jacobian_inverse_and_batches_offsets() -> None:
    """dq moves the TCP by dx to first order (checked by forward kinematics); several offsets
    from the same joints give what each gives alone; a negative damping is refused."""
    arm = ArmKinematics()
    q = torch.tensor([[0.1, 0.4, -0.1, -2.1, 0.05, 2.4, 0.7], [0.0, 0.2, 0.0, -1.8, 0.0, 2.0, 0.9]])
    dx = torch.tensor([[[0.004, -0.002, 0.003], [0.0, 0.005, -0.001]]] * 2)  # (2, 2 offsets, 3)
    both = arm.joint_displacement(q, dx, damping=0.0)
    assert both.shape == (2, 2, 7)
    for k in range(2):
        alone = arm.joint_displacement(q, dx[:, k], damping=0.0)
        torch.testing.assert_close(both[:, k], alone)
        moved = arm.forward_kinematics(q + alone)[0] - arm.forward_kinematics(q)[0]
        torch.testing.assert_close(moved, dx[:, k], atol=1e-4, rtol=0)  # 0.1 mm of 5
    damped = arm.joint_displacement(q, dx, damping=0.05)
    assert bool((damped.norm(dim=-1) < both.norm(dim=-1)).all())  # damping shortens the step
    with pytest.raises(ValueError, match="damping must be >= 0"):
        arm.joint_displacement(q, dx, damping=-0.1)
