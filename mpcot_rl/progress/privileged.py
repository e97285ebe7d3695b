"""Privileged-state progress evaluator for simulation (no VLM, no rollout)."""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping

import torch
from torch import Tensor

from mpcot_rl.envs.tasks import ProgressFamily, RegistryView

from .base import EvaluatorInputs, ProgressEvaluator, register_evaluator

__all__ = ["TASK_FAMILIES", "PrivilegedProgressEvaluator", "predicted_tcp_path"]

logger = logging.getLogger(__name__)

Family = ProgressFamily


#: Task (registry name) -> scoring family (declared in the task registry, ``progress_family``).
TASK_FAMILIES: Mapping[str, Family] = RegistryView(
    lambda spec: [(spec.name, spec.progress_family)] if spec.progress_family else []
)

_HALF = 0.02  # cube half size (m) in PickCube / PushCube / PullCube / StackCube
_GRASP_RADIUS = 0.015  # TCP-to-cube distance (m) at which a closing gripper is taken to grasp
_PLACE_TOL = {"pick_place": 0.025, "stack": 0.01, "push": 0.1}  # ManiSkill success thresholds


def _task_name(task: str) -> str:
    return re.sub(r"-v\d+$", "", task)


def predicted_tcp_path(
    candidates: Tensor,
    tcp_pos: Tensor,
    *,
    translation_scale: float | None,
    relative: bool = True,
    kinematics: object | None = None,
    qpos: Tensor | None = None,
    rotation_scale: float | None = None,
) -> Tensor:
    """The TCP positions a candidate chunk leads to, step by step (no physics).

    - End-effector delta modes (``translation_scale`` set): :math:`p_h = p_0 + s \\sum_{q \\le h}
      a_q[:3]` (ManiSkill's delta targets are in the robot base frame, which is axis-aligned with
      the world in the supported tasks, so base-frame deltas are world deltas).
    - Absolute joints (``relative=False``): forward kinematics of each step's 7 joint targets.
    - Joint deltas: forward kinematics of ``qpos + rotation_scale * cumsum(a[:7])``.

    The path is where the controller is asked to go, an upper bound on what a real step reaches.

    Args:
        candidates: ``[N, M, H, A]`` chunks in env action units.
        tcp_pos: ``[N, 3]`` current TCP position (world frame).
        translation_scale: metres per unit action, for end-effector delta modes.
        relative: whether joint actions are increments.
        kinematics: an :class:`~mpcot_rl.kinematics.ArmKinematics` for joint modes.
        qpos: ``[N, >=7]`` current joint positions, for joint-delta modes.
        rotation_scale: radians per unit action, for joint-delta modes.

    Returns:
        ``[N, M, H, 3]`` TCP positions after each step.
    """
    if translation_scale is not None:
        steps = candidates[..., :3] * translation_scale  # (N, M, H, 3)
        return tcp_pos[:, None, None, :] + steps.cumsum(-2)
    if kinematics is None:
        raise ValueError("joint control modes need a kinematics model")
    if relative:
        if qpos is None or rotation_scale is None:
            raise ValueError("joint-delta modes need the current qpos and the rotation scale")
        joints = qpos[:, None, None, :7] + rotation_scale * candidates[..., :7].cumsum(-2)
    else:
        joints = candidates[..., :7]
    return kinematics.forward_kinematics(joints)[0]  # type: ignore[attr-defined]


class PrivilegedProgressEvaluator(ProgressEvaluator):
    """Scores candidates from the simulator's object, goal and TCP poses; no rollout.

    The candidate's TCP path (:func:`predicted_tcp_path`) and its gripper commands predict the
    state at the end of the chunk, which is scored by task phase, mirroring the structure of
    ManiSkill's dense rewards (:math:`1 - \\tanh(5 d)` shaping per phase):

    - ``pick_place`` (PickCube): reach the cube, grasp it (TCP within 1.5 cm of the cube with the
      gripper closed at the end), carry it (a held cube moves with the TCP while the gripper
      stays closed) to the goal: ``(reach + grasp + place + placed) / 4``, 1 when the cube ends
      within ManiSkill's 0.025 m of the goal.
    - ``stack`` (StackCube): the same with the goal 0.04 m above the green cube, and the
      success condition's release: success (1) needs the cube placed within 1 cm and the gripper
      opened at the end, else ``(reach + grasp + place + placed) / 4`` capped at 0.9.
    - ``push`` (PushCube, PullCube): reach the contact point behind the cube (seen from the
      goal), push it along the goal direction (a TCP that is laterally aligned and low enough
      drives the cube ahead of it by half a cube): ``(reach + 2 place) / 3``, 1 when the cube's xy
      ends within 0.1 m of the goal.

    It is a heuristic teacher for CPU training and tests, not the paper's VLM: it knows nothing
    of orientations and collisions. Its ranking quality against the ground-truth evaluator is what
    :mod:`mpcot_rl.progress.ranking` measures.

    Keys read (``[*B]`` states): ``("paths", "chunk")`` ``[*B, M, H, A]``, ``("privileged",
    "tcp_pose" | "obj_pose" | "goal_pose")`` ``[*B, 7]``, ``("privileged", "is_grasped")``
    ``[*B, 1]``; joint-delta modes also ``("observation", "state")`` (qpos first).

    Args:
        task: registry task name (``"PickCube"`` or ``"PickCube-v1"``).
        control_mode: the candidates' control mode; ``None`` is the task's default.
        family: override the scoring family (e.g. ``"pick_place"`` for a similar task).
        base_pose: robot base pose ``[7]`` for joint modes (PickCube's Panda by default).

    Examples:
        >>> from tensordict import TensorDict
        >>> ev = PrivilegedProgressEvaluator("PickCube")  # pd_ee_delta_pos: dx, dy, dz, gripper
        >>> tcp = torch.tensor([0.0, 0.0, 0.10, 0, 1, 0, 0])
        >>> cube = torch.tensor([0.0, 0.0, 0.02, 1, 0, 0, 0])
        >>> goal = torch.tensor([0.0, 0.0, 0.20, 1, 0, 0, 0])
        >>> toward, away = torch.zeros(8, 4), torch.zeros(8, 4)
        >>> toward[:, 2], away[:, 2] = -0.1, 0.1  # 1 cm down (up) per step
        >>> td = TensorDict({
        ...     "privileged": {"tcp_pose": tcp, "obj_pose": cube, "goal_pose": goal,
        ...                    "is_grasped": torch.tensor([False])},
        ...     "paths": TensorDict({"chunk": torch.stack([toward, away])}, [2]),
        ... }, [])
        >>> p = ev(td)["paths", "progress"]
        >>> bool(p[0] > p[1])
        True
    """

    state_keys = (
        ("privileged", "tcp_pose"),
        ("privileged", "obj_pose"),
        ("privileged", "goal_pose"),
        ("privileged", "is_grasped"),
    )

    def __init__(
        self,
        task: str,
        *,
        control_mode: str | None = None,
        family: Family | None = None,
        base_pose: Tensor | None = None,
    ) -> None:
        from mpcot_rl.envs import get_task

        spec = get_task(task)
        if spec.num_arms != 1:
            raise ValueError(f"{spec.name} is bimanual; the privileged evaluator scores one arm")
        name = _task_name(spec.name)
        if family is None:
            if name not in TASK_FAMILIES:
                raise ValueError(
                    f"no privileged scoring for {name!r}; supported: {sorted(TASK_FAMILIES)} "
                    "(or pass family= to reuse one)"
                )
            family = TASK_FAMILIES[name]
        if family not in _PLACE_TOL:
            raise ValueError(f"unknown family {family!r}; known: {sorted(_PLACE_TOL)}")
        self.convention = spec.action_convention(control_mode)
        if self.convention.translation_scale is None and self.convention.relative:
            self.state_keys = (*self.state_keys, ("observation", "state"))
        super().__init__()
        self.task = spec.name
        self.family: Family = family
        self.gripper_index = self.convention.layout.index("gripper")
        self.kinematics = None
        if self.convention.translation_scale is None:
            from mpcot_rl.kinematics import ArmKinematics

            if base_pose is None:
                base_pose = torch.tensor([-0.615, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
            self.kinematics = ArmKinematics(base_pose=base_pose)

    def score(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        cand = inputs[self.candidates_key].float()  # (N, M, H, A)
        tcp = inputs[("privileged", "tcp_pose")][..., :3].float()  # (N, 3)
        obj = inputs[("privileged", "obj_pose")][..., :3].float()
        goal = inputs[("privileged", "goal_pose")][..., :3].float()
        grasped = inputs[("privileged", "is_grasped")].reshape(-1).bool()  # (N,)
        qpos = inputs.get(("observation", "state"))
        path = predicted_tcp_path(
            cand,
            tcp,
            translation_scale=self.convention.translation_scale,
            relative=self.convention.relative,
            kinematics=self.kinematics,
            qpos=None if qpos is None else qpos.float(),
            rotation_scale=self.convention.rotation_scale,
        )  # (N, M, H, 3)
        grip = cand[..., self.gripper_index]  # (N, M, H): -1 close, 1 open
        if self.family == "push":
            progress = self._push(path, tcp, obj, goal)
        else:
            progress = self._pick(path, grip, tcp, obj, goal, grasped)
        return progress, torch.ones_like(progress, dtype=torch.bool)

    def _pick(
        self, path: Tensor, grip: Tensor, tcp: Tensor, obj: Tensor, goal: Tensor, grasped: Tensor
    ) -> Tensor:
        if self.family == "stack":
            goal = goal + torch.tensor([0.0, 0.0, 2 * _HALF], device=goal.device)
        end = path[..., -1, :]  # (N, M, 3)
        held = grasped[:, None] & (grip < 0).all(-1)  # kept closed throughout: still holding
        closes = grip[..., -1] < 0
        d_obj = (end - obj[:, None]).norm(dim=-1)  # (N, M)
        new_grasp = ~grasped[:, None] & closes & (d_obj < _GRASP_RADIUS)
        has = held | new_grasp
        # a held cube moves with the TCP; a newly grasped one is where it was
        obj_end = torch.where(
            held[..., None], obj[:, None] + (end - tcp[:, None]), obj[:, None].expand_as(end)
        )
        reach = torch.where(has, torch.ones_like(d_obj), 1 - torch.tanh(5 * d_obj))
        d_goal = (obj_end - goal[:, None]).norm(dim=-1)
        place = torch.where(has, 1 - torch.tanh(5 * d_goal), torch.zeros_like(d_goal))
        placed = has & (d_goal < _PLACE_TOL[self.family])
        progress = (reach + has.float() + place + placed.float()) / 4
        if self.family == "stack":
            # carried there while closed, then opened on the last step: released on the stack
            # (the opening gripper lets go where the last step's motion ends)
            carried_then_open = grasped[:, None] & (grip[..., :-1] < 0).all(-1) & ~closes
            obj_rel = obj[:, None] + (end - tcp[:, None])
            d_rel = (obj_rel - goal[:, None]).norm(dim=-1)
            released = carried_then_open & (d_rel < _PLACE_TOL["stack"])
            return torch.where(released, torch.ones_like(progress), progress.clamp(max=0.9))
        return torch.where(placed, torch.ones_like(progress), progress)

    def _push(self, path: Tensor, tcp: Tensor, obj: Tensor, goal: Tensor) -> Tensor:
        to_goal = goal[:, :2] - obj[:, :2]  # (N, 2)
        direction = to_goal / to_goal.norm(dim=-1, keepdim=True).clamp_min(1e-6)
        offset = _HALF + 0.005
        contact = obj[:, :2] - direction * offset  # (N, 2)
        xy = path[..., :2]  # (N, M, H, 2)
        rel = xy - obj[:, None, None, :2]
        along = (rel * direction[:, None, None]).sum(-1)  # (N, M, H)
        lateral = (rel - along[..., None] * direction[:, None, None]).norm(dim=-1)
        low = path[..., 2] < obj[:, None, None, 2] + _HALF
        pushing = (lateral < _HALF) & low & (along > -offset - 0.01)
        # the cube's leading distance along the push direction after the chunk
        ahead = torch.where(pushing, along + offset, torch.zeros_like(along)).amax(-1).clamp_min(0)
        obj_end = obj[:, None, :2] + ahead[..., None] * direction[:, None]  # (N, M, 2)
        end = path[..., -1, :]
        contact3 = torch.cat([contact, obj[:, 2:3]], -1)
        d_reach = (end - contact3[:, None]).norm(dim=-1)
        reached = ahead > 0
        reach = torch.where(reached, torch.ones_like(d_reach), 1 - torch.tanh(5 * d_reach))
        d_goal = (obj_end - goal[:, None, :2]).norm(dim=-1)
        place = torch.where(reached, 1 - torch.tanh(5 * d_goal), torch.zeros_like(d_goal))
        progress = (reach + 2 * place) / 3
        return torch.where(d_goal < _PLACE_TOL["push"], torch.ones_like(progress), progress)


@register_evaluator("privileged")
def _build_privileged(task: str, control_mode: str | None, path: str | None) -> ProgressEvaluator:
    return PrivilegedProgressEvaluator(task, control_mode=control_mode)
