"""Forward kinematics for absolute-joint action chunks (pytorch-kinematics, robot URDF).

The progress evaluator describes a candidate as an end-effector trajectory. For absolute-joint
interfaces (the paper's 14-D bimanual robot; ManiSkill's ``pd_joint_pos``) the candidate's joint
targets are turned into per-arm end-effector positions and orientations here, with the gripper
command kept separately. This only converts targets: nothing is executed.

The default robot is the Franka Panda URDF that ManiSkill ships
(``mani_skill/assets/robots/panda/panda_v2.urdf``) with end link ``panda_hand_tcp``, which
matches SAPIEN's TCP pose; a bimanual set-up is two such chains, each with its own base pose.
"""

from __future__ import annotations

import contextlib
import io
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import Tensor

__all__ = [
    "ArmKinematics",
    "EETrajectory",
    "MultiArmKinematics",
    "bimanual_panda",
    "panda_urdf_path",
]

logger = logging.getLogger(__name__)


def panda_urdf_path() -> Path:
    """Path of the Panda URDF inside the installed ``mani_skill`` package."""
    import mani_skill

    path = Path(mani_skill.__file__).parent / "assets" / "robots" / "panda" / "panda_v2.urdf"
    if not path.is_file():
        raise FileNotFoundError(f"Panda URDF not found at {path}")
    return path


def _quat_to_matrix(q: Tensor) -> Tensor:
    """``[..., 4]`` wxyz -> ``[..., 3, 3]``."""
    q = q / q.norm(dim=-1, keepdim=True)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        -1,
    ).unflatten(-1, (3, 3))


def _matrix_to_quat(m: Tensor) -> Tensor:
    """``[..., 3, 3]`` -> ``[..., 4]`` wxyz with ``w >= 0``."""
    import pytorch_kinematics as pk

    q = pk.matrix_to_quaternion(m)
    return torch.where(q[..., :1] < 0, -q, q)


@dataclass
class EETrajectory:
    """One arm's end-effector trajectory.

    Attributes:
        position: ``[..., H, 3]`` metres (world frame when the arm has a base pose, else base).
        quaternion: ``[..., H, 4]`` orientation, wxyz, ``w >= 0``.
        gripper: ``[..., H]`` gripper command as given in the chunk, or ``None``.
    """

    position: Tensor
    quaternion: Tensor
    gripper: Tensor | None


class ArmKinematics:
    """A serial chain from a URDF; turns joint vectors into end-effector poses.

    Args:
        urdf_path: URDF file; ``None`` is ManiSkill's Panda (:func:`panda_urdf_path`).
        end_link: the end-effector link (``panda_hand_tcp``: SAPIEN's TCP).
        base_pose: ``[7]`` pose of the arm's base in the world (xyz, quaternion wxyz); ``None``
            gives poses in the base frame.
        joint_indices: which action dims are this chain's joints, in chain order; ``None`` is the
            first ``n_joints`` dims.
        gripper_index: action dim of the gripper command, or ``None``.

    Examples:
        >>> arm = ArmKinematics(base_pose=torch.tensor([-0.615, 0, 0, 1, 0, 0, 0]), gripper_index=7)
        >>> traj = arm.ee_trajectory(torch.zeros(4, 8))  # H=4 steps of 7 joints + gripper
        >>> traj.position.shape, traj.quaternion.shape, traj.gripper.shape
        (torch.Size([4, 3]), torch.Size([4, 4]), torch.Size([4]))
    """

    def __init__(
        self,
        urdf_path: str | Path | None = None,
        *,
        end_link: str = "panda_hand_tcp",
        base_pose: Tensor | Sequence[float] | None = None,
        joint_indices: Sequence[int] | None = None,
        gripper_index: int | None = None,
    ) -> None:
        import pytorch_kinematics as pk

        path = Path(urdf_path) if urdf_path is not None else panda_urdf_path()
        data = path.read_bytes()
        # the URDF parser prints a line per unknown attribute (friction extras in ManiSkill's URDF)
        with contextlib.redirect_stdout(io.StringIO()), contextlib.redirect_stderr(io.StringIO()):
            self.chain = pk.build_serial_chain_from_urdf(data, end_link_name=end_link)
        self.joint_names: list[str] = list(self.chain.get_joint_parameter_names())
        self.n_joints = len(self.joint_names)
        self.joint_indices = (
            list(joint_indices) if joint_indices is not None else list(range(self.n_joints))
        )
        if len(self.joint_indices) != self.n_joints:
            raise ValueError(
                f"{path.name} chain has {self.n_joints} joints, "
                f"got {len(self.joint_indices)} joint indices"
            )
        self.gripper_index = gripper_index
        self.end_link = end_link
        if base_pose is None:
            self.base_rot: Tensor | None = None
            self.base_pos: Tensor | None = None
        else:
            bp = torch.as_tensor(base_pose, dtype=torch.float64).reshape(7)
            self.base_pos, self.base_rot = bp[:3], _quat_to_matrix(bp[3:])

    def forward_kinematics(self, joints: Tensor) -> tuple[Tensor, Tensor]:
        """End-effector pose for joint vectors.

        Args:
            joints: ``[..., n_joints]`` joint angles (radians), in chain order.

        Returns:
            ``(position [..., 3], quaternion [..., 4] wxyz)`` in the world frame if a base pose
            was given, otherwise in the base frame. Same dtype as ``joints``.
        """
        lead = joints.shape[:-1]
        flat = joints.reshape(-1, self.n_joints).to(torch.float64)
        chain = self.chain.to(dtype=torch.float64, device=flat.device)
        mat = chain.forward_kinematics(flat).get_matrix()  # (N, 4, 4)
        rot, pos = mat[:, :3, :3], mat[:, :3, 3]
        if self.base_rot is not None:
            base_rot = self.base_rot.to(flat.device)
            pos = pos @ base_rot.T + self.base_pos.to(flat.device)
            rot = base_rot @ rot
        quat = _matrix_to_quat(rot)
        return (
            pos.reshape(*lead, 3).to(joints.dtype),
            quat.reshape(*lead, 4).to(joints.dtype),
        )

    def position_jacobian(self, joints: Tensor) -> Tensor:
        """How the end effector's position moves with each joint: ``[..., 3, n_joints]``.

        Args:
            joints: ``[..., n_joints]`` joint angles (radians), in chain order.

        Returns:
            The positional rows of the geometric Jacobian (metres per radian), in the world
            frame if a base pose was given, else the base frame; same dtype as ``joints``.

        Example:
            >>> arm = ArmKinematics()
            >>> arm.position_jacobian(torch.zeros(2, 7)).shape
            torch.Size([2, 3, 7])
        """
        lead = joints.shape[:-1]
        flat = joints.reshape(-1, self.n_joints).to(torch.float64)
        chain = self.chain.to(dtype=torch.float64, device=flat.device)
        jac = chain.jacobian(flat)[:, :3]  # (N, 3, n): pytorch-kinematics gives the base frame
        if self.base_rot is not None:
            jac = self.base_rot.to(flat.device) @ jac
        return jac.reshape(*lead, 3, self.n_joints).to(joints.dtype)

    def joint_displacement(
        self, joints: Tensor, displacement: Tensor, damping: float = 0.05
    ) -> Tensor:
        """The joint motion that moves the end effector by ``displacement`` (to first order).

        Damped least squares, ``J^T (J J^T + damping^2 I)^-1 dx``: the smallest joint change whose
        linearised end-effector motion is ``dx``, kept finite near singular poses.

        Args:
            joints: ``[..., n_joints]`` joint angles (radians).
            displacement: ``[..., 3]`` end-effector displacement (metres, same frame as
                :meth:`position_jacobian`), or ``[..., k, 3]``: ``k`` displacements from the
                same joints (one Jacobian for all of them).
            damping: the damping, metres (0 is the pseudo-inverse).

        Returns:
            ``[..., n_joints]`` (or ``[..., k, n_joints]``) radians, same dtype as ``joints``.

        Example:
            >>> arm = ArmKinematics()
            >>> q = torch.tensor([0.0, 0.3, 0.0, -2.0, 0.0, 2.3, 0.8])
            >>> dx = torch.tensor([0.0, 0.0, -0.01])                       # 1 cm down
            >>> dq = arm.joint_displacement(q, dx, damping=0.0)
            >>> moved = arm.forward_kinematics(q + dq)[0] - arm.forward_kinematics(q)[0]
            >>> bool((moved - dx).norm() < 2e-4)                          # within 0.2 mm
            True
        """
        if damping < 0:
            raise ValueError(f"damping must be >= 0 metres, got {damping!r}")
        several = displacement.dim() == joints.dim() + 1
        jac = self.position_jacobian(joints).to(torch.float64)  # (..., 3, n)
        dx = displacement.to(torch.float64)
        dx = dx.transpose(-1, -2) if several else dx.unsqueeze(-1)  # (..., 3, k)
        gram = jac @ jac.transpose(-1, -2) + damping**2 * torch.eye(3, dtype=torch.float64)
        dq = jac.transpose(-1, -2) @ torch.linalg.solve(gram, dx)  # (..., n, k)
        return (dq.transpose(-1, -2) if several else dq.squeeze(-1)).to(joints.dtype)

    def ee_trajectory(self, chunk: Tensor) -> EETrajectory:
        """Per-step end-effector poses of an absolute-joint chunk ``[..., H, A]``."""
        joints = chunk[..., self.joint_indices]  # (..., H, n_joints)
        pos, quat = self.forward_kinematics(joints)
        grip = chunk[..., self.gripper_index] if self.gripper_index is not None else None
        return EETrajectory(pos, quat, grip)


class MultiArmKinematics:
    """Several arms sharing one action vector (e.g. 2 x (7 joints + gripper)).

    Args:
        arms: one :class:`ArmKinematics` per arm, each knowing its action dims and base pose.
    """

    def __init__(self, arms: Sequence[ArmKinematics]) -> None:
        if not arms:
            raise ValueError("need at least one arm")
        self.arms = list(arms)

    def ee_trajectories(self, chunk: Tensor) -> list[EETrajectory]:
        """One :class:`EETrajectory` per arm for an absolute-joint chunk ``[..., H, A]``."""
        return [arm.ee_trajectory(chunk) for arm in self.arms]


def bimanual_panda(
    base_poses: Sequence[Tensor | Sequence[float]], *, dims_per_arm: int = 8
) -> MultiArmKinematics:
    """Two Panda chains on a ``2 * dims_per_arm`` action (per arm: 7 joints, then the gripper).

    Args:
        base_poses: the two arms' base poses ``[7]`` (xyz, wxyz) in the world frame.
        dims_per_arm: action dims per arm (8 for ManiSkill's ``pd_joint_pos`` Panda).

    Examples:
        >>> kin = bimanual_panda([[0, -0.5, 0, 1, 0, 0, 0], [0, 0.5, 0, 1, 0, 0, 0]])
        >>> left, right = kin.ee_trajectories(torch.zeros(25, 16))
        >>> torch.allclose(right.position - left.position, torch.tensor([0.0, 1.0, 0.0]), atol=1e-6)
        True
    """
    if len(base_poses) != 2:
        raise ValueError(f"bimanual_panda takes two base poses, got {len(base_poses)}")
    arms = [
        ArmKinematics(
            base_pose=pose,
            joint_indices=range(i * dims_per_arm, i * dims_per_arm + 7),
            gripper_index=i * dims_per_arm + 7 if dims_per_arm > 7 else None,
        )
        for i, pose in enumerate(base_poses)
    ]
    return MultiArmKinematics(arms)
