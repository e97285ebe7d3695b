"""Registry of the ManiSkill3 tasks that mpcot-rl supports.

Each task is one frozen :class:`TaskSpec`: the ManiSkill environment id, a natural-language
instruction, a natural-language success condition transcribed from the task's own
``evaluate()`` method in ManiSkill 3.0.1 (``mani_skill/envs/tasks/tabletop/*.py``; thresholds
included, nothing inferred from observed success), the action conventions of its default control
mode, the evaluation horizon, and which simulator actors give the privileged object and goal
poses. Everything else that is about one task lives here too: its task-relative state feature sets
(:class:`FeatureSet`, read by :mod:`mpcot_rl.features`), the scoring family of the privileged
progress evaluator (``progress_family``) and the name of its training recipe in
``configs/task/<config_name>.yaml``. Adding a task is one :func:`register_task` entry plus one
YAML.

Default control modes follow ManiSkill's own imitation-learning baselines (``pd_ee_delta_pos`` for
PickCube, PushCube, PullCube and StackCube; ``pd_ee_delta_pose`` for PegInsertionSide and
StackPyramid). Evaluation horizons are ManiSkill's baseline overrides where it has one (about twice
the mean motion-planning demonstration length), otherwise the registered ``max_episode_steps``
or a length measured from ManiSkill's motion-planning demonstrations; each spec says which in
``horizon_source``.

Examples:
    >>> from mpcot_rl.envs import get_task, list_tasks
    >>> spec = get_task("PickCube")
    >>> spec.env_id, spec.default_control_mode, spec.eval_horizon
    ('PickCube-v1', 'pd_ee_delta_pos', 100)
    >>> get_task("PickCube-v1") is spec
    True
    >>> "TwoRobotStackCube" in list_tasks()
    True
"""

from __future__ import annotations

import dataclasses
import functools
import typing
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

__all__ = [
    "CONTROL_CONVENTIONS",
    "PROGRESS_FAMILIES",
    "SUPPORTED_CONTROL_MODES",
    "ActionConvention",
    "FeatureSet",
    "RegistryView",
    "TaskSpec",
    "UnknownTaskError",
    "get_task",
    "list_tasks",
    "register_task",
    "task_config_names",
]

ProgressFamily = Literal["pick_place", "stack", "push"]
PROGRESS_FAMILIES: tuple[str, ...] = typing.get_args(ProgressFamily)
"""Scoring families of :class:`mpcot_rl.progress.PrivilegedProgressEvaluator`."""


class UnknownTaskError(KeyError):
    """Raised for a task name that is not in the registry; the message lists the known ones."""

    def __str__(self) -> str:  # KeyError would print the message quoted
        return str(self.args[0]) if self.args else ""


@dataclass(frozen=True)
class ActionConvention:
    """What one action vector means under a ManiSkill control mode (Panda arm + gripper).

    ManiSkill's action spaces are normalised to [-1, 1] per dimension (except absolute-joint
    modes); ``translation_scale`` and ``rotation_scale`` turn a normalised value into physical
    units (metres and radians per control step).

    Attributes:
        control_mode: ManiSkill control-mode name.
        layout: name of each action dimension, in order (per arm).
        description: the convention in words, as given to a progress evaluator's prompt.
        translation_scale: metres of end-effector target translation per unit action (None where
            the mode does not translate the end effector).
        rotation_scale: radians of end-effector rotation increment per unit action (None where
            the mode does not rotate it).
        relative: True when actions are increments relative to the current end effector/joints.
    """

    control_mode: str
    layout: tuple[str, ...]
    description: str
    translation_scale: float | None = None
    rotation_scale: float | None = None
    relative: bool = True

    @property
    def dim(self) -> int:
        """Number of action dimensions per arm."""
        return len(self.layout)

    @property
    def gripper_index(self) -> int | None:
        """Index of the gripper command in one arm's action (None without a gripper)."""
        return self.layout.index("gripper") if "gripper" in self.layout else None

    def physical_scale(self) -> tuple[float, ...] | None:
        """Per-dimension factors from normalised action units to metres / radians, 0 elsewhere.

        Translation dimensions get ``translation_scale`` (metres), rotation and joint increments
        ``rotation_scale`` (radians), the gripper 0 (it is scored apart). ``None`` for absolute
        modes, whose rewards compare normalised targets instead.

        Examples:
            >>> CONTROL_CONVENTIONS["pd_ee_delta_pos"].physical_scale()
            (0.1, 0.1, 0.1, 0.0)
        """
        if not self.relative:
            return None
        scale = []
        for name in self.layout:
            if name in ("dx", "dy", "dz"):
                scale.append(float(self.translation_scale or 0.0))
            elif name == "gripper":
                scale.append(0.0)
            else:
                scale.append(float(self.rotation_scale or 0.0))
        return tuple(scale)


_GRIPPER = (
    "gripper command in [-1, 1]: -1 closes the gripper (finger target -0.01 m), 1 opens it "
    "(finger target 0.04 m)"
)

#: Control modes demonstrations can be converted to (ManiSkill's conversion from ``pd_joint_pos``).
SUPPORTED_CONTROL_MODES = (
    "pd_ee_delta_pos",
    "pd_ee_delta_pose",
    "pd_ee_target_delta_pos",
    "pd_ee_target_delta_pose",
    "pd_joint_pos",
    "pd_joint_delta_pos",
    "pd_joint_target_delta_pos",
)

# Values from ManiSkill 3.0.1's Panda controller configs (mani_skill/agents/robots/panda/panda.py);
# tests/test_envs.py checks them against the live controller.
CONTROL_CONVENTIONS: dict[str, ActionConvention] = {
    "pd_ee_delta_pos": ActionConvention(
        control_mode="pd_ee_delta_pos",
        layout=("dx", "dy", "dz", "gripper"),
        description=(
            "relative end-effector translation in the robot base frame, normalised: a value of 1 "
            "moves the TCP target 0.1 m along that axis in one control step; orientation is "
            f"held; then the {_GRIPPER}"
        ),
        translation_scale=0.1,
    ),
    "pd_ee_delta_pose": ActionConvention(
        control_mode="pd_ee_delta_pose",
        layout=("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
        description=(
            "relative end-effector translation in the robot base frame (1 = 0.1 m per control "
            "step) and rotation increments as axis-angle roll/pitch/yaw about base-aligned axes "
            f"through the TCP (1 = 0.1 rad per control step); then the {_GRIPPER}"
        ),
        translation_scale=0.1,
        rotation_scale=0.1,
    ),
    "pd_joint_delta_pos": ActionConvention(
        control_mode="pd_joint_delta_pos",
        layout=("dq1", "dq2", "dq3", "dq4", "dq5", "dq6", "dq7", "gripper"),
        description=(
            "relative joint-position targets for the 7 arm joints (1 = 0.1 rad per control "
            f"step); then the {_GRIPPER}"
        ),
        rotation_scale=0.1,
    ),
    "pd_joint_pos": ActionConvention(
        control_mode="pd_joint_pos",
        layout=("q1", "q2", "q3", "q4", "q5", "q6", "q7", "gripper"),
        description=(
            "absolute joint-position targets for the 7 arm joints in radians (not normalised, "
            f"bounded by the joint limits); then the {_GRIPPER}"
        ),
        relative=False,
    ),
}


@dataclass(frozen=True)
class FeatureSet:
    """A task-relative state feature set of the task's flat ManiSkill state.

    Each row is ``(feature name, {state index: coefficient})``, so the linear part is a fixed
    matrix ``W`` [F, S] with ``f = W s`` (:func:`mpcot_rl.features.feature_matrix`). Where a
    task needs what no linear map gives (a point in a rotated frame: PegInsertionSide's peg head
    in the hole's frame), ``derived`` computes more features from the state ([*B, S] ->
    [*B, len(derived_names)], a module-level function so that checkpoints and worker processes
    rebuild it by the set's name); they follow the linear ones.

    Example:
        >>> fs = FeatureSet("toy_relative", 4, (("a_minus_b", {0: 1.0, 2: -1.0}),))
        >>> fs.names
        ('a_minus_b',)
    """

    name: str
    state_dim: int
    rows: tuple[tuple[str, dict[int, float]], ...]
    derived_names: tuple[str, ...] = ()
    derived: Callable[[Any], Any] | None = None

    def __post_init__(self) -> None:
        if bool(self.derived_names) != (self.derived is not None):
            raise ValueError(
                f"feature set {self.name!r}: derived_names and derived come together (got "
                f"{len(self.derived_names)} names and derived={self.derived!r})"
            )
        for row, coefs in self.rows:
            bad = [i for i in coefs if not 0 <= i < self.state_dim]
            if bad:
                raise ValueError(
                    f"feature set {self.name!r}: row {row!r} reads state indices {bad}, outside "
                    f"the {self.state_dim}-D state"
                )

    @property
    def names(self) -> tuple[str, ...]:
        """The features' names: the linear rows, then the derived ones."""
        return (*(row for row, _ in self.rows), *self.derived_names)


@dataclass(frozen=True)
class TaskSpec:
    """One supported ManiSkill3 task.

    Attributes:
        name: short name, e.g. ``"PickCube"``.
        env_id: ManiSkill environment id, e.g. ``"PickCube-v1"``.
        instruction: the language instruction given to the policy.
        success_condition: ManiSkill's success test in words, with its thresholds.
        default_control_mode: control mode used when ``ManiSkillEnv(control_mode=None)``.
        eval_horizon: evaluation episode length in control steps.
        horizon_source: where ``eval_horizon`` comes from.
        obj_actor: attribute of the unwrapped ManiSkill env holding the manipulated object
            (``("privileged", "obj_pose")``).
        goal: attribute of the unwrapped env whose pose gives ``("privileged", "goal_pose")``
            (an actor, or a ``Pose`` attribute/property), or one of the computed goals
            ``"@upright_peg"`` (the object upright above its current xy, LiftPegUpright) and
            ``"@robot_base"`` (the robot base position, PullCubeTool).
        goal_kind: ``"position"`` when the task only constrains the goal position (the goal
            quaternion is then reported as identity), ``"pose"`` otherwise.
        obj_description: which object ``obj_pose`` is, in words.
        goal_description: what ``goal_pose`` is, in words.
        has_motion_planner: whether ManiSkill 3.0.1 ships a motion-planning solution
            (``mani_skill.examples.motionplanning.panda``) for the task, or the project does
            (:data:`mpcot_rl.collectors.expert.PROJECT_SOLUTIONS`, for its own task variants).
        num_arms: 1, or 2 for bimanual tasks (actions of both arms flattened to one vector,
            left arm first).
        robot_uids: ManiSkill robot for ``obs_mode="state"`` (the task's registered default).
        grasp_info_key: key of ManiSkill's ``evaluate()`` output that already says whether the
            object is grasped (reused instead of a second contact query), or None.
        rgb_robot_uids: robot for ``obs_mode="rgb"``; ``"panda_wristcam"`` (the Panda with a
            RealSense hand camera on the wrist) so that a wrist image exists. For tasks whose
            registered robot is plain ``"panda"`` this changes more than the camera: ManiSkill's
            table scene starts ``panda_wristcam`` with joint 7 at -pi/4 instead of pi/4 (hand
            turned 90 degrees), the camera adds a 0.56 kg link with a collision box, and
            PickCube's dense reward then counts finger velocities in its "static" term. State
            and rgb episodes of such tasks are therefore not interchangeable (sim states of one
            do not replay in the other); record demonstrations in the mode you evaluate in.
        reward_modes: reward modes the task supports (ManiSkill's ``SUPPORTED_REWARD_MODES``);
            the first is the default.
        supported_control_modes: control modes the registry vouches for.
        eval_kwargs: extra keyword arguments passed to ManiSkill's constructor.
        feature_sets: the task's task-relative state feature sets (``policy.state_features``
            names one of them).
        progress_family: how the privileged progress evaluator scores the task (one of
            :data:`PROGRESS_FAMILIES`), or None when it cannot.
    """

    name: str
    env_id: str
    instruction: str
    success_condition: str
    default_control_mode: str
    eval_horizon: int
    horizon_source: str
    obj_actor: str
    goal: str
    goal_kind: Literal["position", "pose"]
    obj_description: str
    goal_description: str
    has_motion_planner: bool
    num_arms: int = 1
    grasp_info_key: str | None = None
    robot_uids: str | tuple[str, ...] = "panda"
    rgb_robot_uids: str | tuple[str, ...] = "panda_wristcam"
    reward_modes: tuple[str, ...] = ("normalized_dense", "dense", "sparse", "none")
    supported_control_modes: tuple[str, ...] = (
        "pd_ee_delta_pos",
        "pd_ee_delta_pose",
        "pd_joint_delta_pos",
        "pd_joint_pos",
    )
    eval_kwargs: dict = field(default_factory=dict)
    feature_sets: tuple[FeatureSet, ...] = ()
    progress_family: ProgressFamily | None = None

    def __post_init__(self) -> None:
        if self.progress_family is not None and self.progress_family not in PROGRESS_FAMILIES:
            raise ValueError(
                f"{self.name}: progress_family must be one of {PROGRESS_FAMILIES} or None, "
                f"got {self.progress_family!r}"
            )
        if self.default_control_mode not in self.supported_control_modes:
            raise ValueError(
                f"{self.name}: default control mode {self.default_control_mode!r} is not in "
                f"its supported modes {self.supported_control_modes}"
            )
        if self.eval_horizon <= 0:
            raise ValueError(f"{self.name}: eval_horizon must be positive, got {self.eval_horizon}")
        if self.num_arms not in (1, 2):
            raise ValueError(f"{self.name}: num_arms must be 1 or 2, got {self.num_arms}")

    @property
    def config_name(self) -> str:
        """The task's recipe: ``configs/task/<config_name>.yaml`` (``task=<config_name>``)."""
        return self.name.lower()

    @property
    def default_reward_mode(self) -> str:
        """The first reward mode the task supports (``normalized_dense`` where available)."""
        return self.reward_modes[0]

    def action_convention(self, control_mode: str | None = None) -> ActionConvention:
        """The action convention of ``control_mode`` (default: the task's default mode).

        Raises:
            ValueError: if the control mode is not one the task supports.
        """
        mode = control_mode or self.default_control_mode
        if mode not in self.supported_control_modes or mode not in CONTROL_CONVENTIONS:
            raise ValueError(
                f"control mode {mode!r} is not supported for {self.name}; "
                f"allowed: {list(self.supported_control_modes)}"
            )
        return CONTROL_CONVENTIONS[mode]

    def action_dim(self, control_mode: str | None = None) -> int:
        """Length of the flattened action vector (all arms) under ``control_mode``."""
        return self.action_convention(control_mode).dim * self.num_arms


_STATIC_ROBOT = "the robot is static (every arm joint speed at most 0.2 rad/s)"
_CUBE_STATIC = "is static (linear speed at most 0.01 m/s, angular speed at most 0.5 rad/s)"

_TASKS: dict[str, TaskSpec] = {}


def register_task(spec: TaskSpec, *, overwrite: bool = False) -> TaskSpec:
    """Add a task to the registry.

    Args:
        spec: the task.
        overwrite: replace an existing task of the same name instead of raising.

    Returns:
        The registered spec.

    Raises:
        ValueError: if a task with that name is registered and ``overwrite`` is False.
    """
    if spec.name in _TASKS and not overwrite:
        raise ValueError(f"task {spec.name!r} is already registered")
    _TASKS[spec.name] = spec
    return spec


def list_tasks() -> list[str]:
    """Names of the registered tasks, in registration order."""
    return list(_TASKS)


def get_task(name: str | TaskSpec) -> TaskSpec:
    """Look a task up by short name (``"PickCube"``) or ManiSkill id (``"PickCube-v1"``).

    Args:
        name: task name, environment id, or a ``TaskSpec`` (returned as is).

    Returns:
        The task's spec.

    Raises:
        UnknownTaskError: if the task is not registered; the message lists the known tasks.
    """
    if isinstance(name, TaskSpec):
        return name
    if name in _TASKS:
        return _TASKS[name]
    for spec in _TASKS.values():
        if spec.env_id == name:
            return spec
    raise UnknownTaskError(
        f"unknown task {name!r}; registered tasks: {', '.join(list_tasks())} "
        "(short names or their ManiSkill ids with '-v1')"
    )


class RegistryView(Mapping):
    """A read-only mapping computed from the registered tasks on every access.

    ``select(spec)`` yields the ``(key, value)`` pairs one task contributes, so a view built once
    at import time (e.g. :data:`mpcot_rl.features.FEATURE_SETS`) also sees tasks registered later.

    Example:
        >>> arms = RegistryView(lambda spec: [(spec.name, spec.num_arms)])
        >>> arms["TwoRobotStackCube"], arms["PickCube"]
        (2, 1)
    """

    def __init__(self, select: Callable[[TaskSpec], Any]) -> None:
        self._select = select

    def _items(self) -> dict[Any, Any]:
        return {k: v for spec in _TASKS.values() for k, v in self._select(spec)}

    def __getitem__(self, key: Any) -> Any:
        return self._items()[key]

    def __iter__(self) -> Iterator[Any]:
        return iter(self._items())

    def __len__(self) -> int:
        return len(self._items())


def task_config_names() -> dict[str, str]:
    """Registered task -> the name of its ``configs/task`` YAML, for tasks that ship one.

    Example:
        >>> task_config_names()["StackCube"]
        'stackcube'
    """
    from importlib import resources

    shipped = {
        p.name[: -len(".yaml")]
        for p in resources.files("mpcot_rl.configs.task").iterdir()
        if p.name.endswith(".yaml")
    }
    return {name: spec.config_name for name, spec in _TASKS.items() if spec.config_name in shipped}


def replace(spec: TaskSpec, **changes: object) -> TaskSpec:
    """A copy of ``spec`` with some fields changed (``dataclasses.replace``)."""
    return dataclasses.replace(spec, **changes)


_PANDA_WRIST = "panda_wristcam"

# PickCube-v1 state (42-D): qpos 0:9 (7 arm joints, 2 fingers), qvel 9:18, is_grasped 18,
# tcp_pose 19:26 (pos 19:22), goal_pos 26:29, obj_pose 29:36 (pos 29:32), tcp_to_obj 36:39,
# obj_to_goal 39:42. Differences between TCP, cube and goal (see mpcot_rl.features for why).
_PICKCUBE_RELATIVE = FeatureSet(
    "pickcube_relative",
    42,
    (
        ("finger_1", {7: 1.0}),
        ("finger_2", {8: 1.0}),
        ("is_grasped", {18: 1.0}),
        ("tcp_z", {21: 1.0}),
        ("obj_z", {31: 1.0}),
        *[(f"tcp_to_obj_{a}", {36 + i: 1.0}) for i, a in enumerate("xyz")],
        *[(f"obj_to_goal_{a}", {39 + i: 1.0}) for i, a in enumerate("xyz")],
        *[(f"tcp_to_goal_{a}", {36 + i: 1.0, 39 + i: 1.0}) for i, a in enumerate("xyz")],
    ),
)

# Absolute joint targets (pd_joint_pos) are positions, not increments: the policy has to know
# where the arm is, so the joint sets add the 7 arm joint angles (qpos 0:7) to the relative ones.
_ARM_JOINTS = tuple((f"q{i + 1}", {i: 1.0}) for i in range(7))
_PICKCUBE_JOINT = FeatureSet("pickcube_joint", 42, (*_PICKCUBE_RELATIVE.rows, *_ARM_JOINTS))


@functools.lru_cache(maxsize=1)
def _panda_arm() -> Any:
    """ManiSkill's Panda chain (:class:`mpcot_rl.kinematics.ArmKinematics`), built once."""
    from mpcot_rl.kinematics import ArmKinematics

    return ArmKinematics()


def pickcube_joint_offsets(state: Any) -> Any:
    """PickCube's derived features for absolute joint targets: its offsets in joint space.

    An absolute-joint policy must turn "the cube is 3 cm short of the goal" into seven joint
    offsets, through a Jacobian that changes with the arm's pose; from 100 demonstrations that
    map is learnt to a few centimetres (session 14: the residual joint policy carries the cube
    to 3-6 cm of the goal and stops). These features give it to first order: the joint motion
    (damped least squares through the Panda's position Jacobian at the current joints,
    :meth:`mpcot_rl.kinematics.ArmKinematics.joint_displacement`) that moves the TCP onto the
    cube, and the one that moves it onto the goal. The robot's base is not rotated in PickCube,
    so world-frame offsets are base-frame offsets.

    Args:
        state: the raw 42-D state ``[*B, 42]`` (a torch tensor).

    Returns:
        ``[*B, 14]``: ``dq_to_obj_{1..7}``, ``dq_to_goal_{1..7}`` (radians).

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 42); s[0, :7] = torch.tensor([0, 0.3, 0, -2.0, 0, 2.3, 0.8])
        >>> pickcube_joint_offsets(s).shape                  # TCP on the cube and the goal
        torch.Size([1, 14])
        >>> float(pickcube_joint_offsets(s).abs().max())
        0.0
    """
    s = state.float()
    tcp_to_obj = s[..., 36:39]
    return _in_joint_space(s, tcp_to_obj, tcp_to_obj + s[..., 39:42])  # obj, goal


def _joint_offset_names(*targets: str) -> tuple[str, ...]:
    """``dq_to_<target>_{1..7}`` for each target, in the order of :func:`_in_joint_space`."""
    return tuple(f"dq_to_{what}_{i + 1}" for what in targets for i in range(7))


def _in_joint_space(state: Any, *offsets: Any) -> Any:
    """TCP offsets ``[*B, 3]`` each -> the Panda's joint motions, ``[*B, 7 * len(offsets)]``.

    One Jacobian at the state's arm joints (qpos 0:7) for all of them.
    """
    import torch

    moves = _panda_arm().joint_displacement(state[..., 0:7], torch.stack(offsets, dim=-2))
    return moves.flatten(-2)


# ... and the same with those offsets mapped into joint space (the residual joint policy's
# remaining error is the last centimetres at the goal).
_PICKCUBE_JOINT_IK = FeatureSet(
    "pickcube_joint_ik",
    42,
    _PICKCUBE_JOINT.rows,
    derived_names=_joint_offset_names("obj", "goal"),
    derived=pickcube_joint_offsets,
)
# Delta-pose control (pd_ee_delta_pose) turns the wrist, so the policy also needs the gripper's
# and the cube's orientations (quaternions, wxyz: tcp 22:26, cube 32:36) and the arm joints
# (the wrist's room to turn): for the two-grasp demonstrations (`mpcot demos --grasp-modes 2`).
_PICKCUBE_POSE = FeatureSet(
    "pickcube_pose",
    42,
    (
        *_PICKCUBE_RELATIVE.rows,
        *[(f"tcp_q{a}", {22 + i: 1.0}) for i, a in enumerate("wxyz")],
        *[(f"obj_q{a}", {32 + i: 1.0}) for i, a in enumerate("wxyz")],
        *_ARM_JOINTS,
    ),
)

# StackCube-v1 state (48-D): qpos 0:9, qvel 9:18, tcp_pose 18:25 (pos 18:21), cubeA_pose 25:32
# (pos 25:28), cubeB_pose 32:39 (pos 32:35), tcp_to_cubeA 39:42, tcp_to_cubeB 42:45,
# cubeA_to_cubeB 45:48. The same construction as PickCube's, with cube B as the goal.
_STACKCUBE_RELATIVE = FeatureSet(
    "stackcube_relative",
    48,
    (
        ("finger_1", {7: 1.0}),
        ("finger_2", {8: 1.0}),
        ("tcp_z", {20: 1.0}),
        ("cubeA_z", {27: 1.0}),
        ("cubeB_z", {34: 1.0}),
        *[(f"tcp_to_cubeA_{a}", {39 + i: 1.0}) for i, a in enumerate("xyz")],
        *[(f"tcp_to_cubeB_{a}", {42 + i: 1.0}) for i, a in enumerate("xyz")],
        *[(f"cubeA_to_cubeB_{a}", {45 + i: 1.0}) for i, a in enumerate("xyz")],
    ),
)
_STACKCUBE_JOINT = FeatureSet("stackcube_joint", 48, (*_STACKCUBE_RELATIVE.rows, *_ARM_JOINTS))

_STACK_HEIGHT = 0.04  # cube A's centre above cube B's when stacked (two 0.02 m half sizes)


def stackcube_joint_offsets(state: Any) -> Any:
    """StackCube's derived features for absolute joint targets: its offsets in joint space.

    :func:`pickcube_joint_offsets` for StackCube: the joint motion that moves the TCP onto the
    red cube (A), and the one that moves it to where A's centre must be when stacked (0.04 m
    above the green cube B's centre). Without them the residual joint policy places A 1.5-3.4 cm
    off B's centre and then holds it there without releasing (session 32's probe of the
    ``stuck_holding`` episodes; the demos release 3.8 mm off, median of 100). They did not
    mend it (0 of 100 with the angles beside them, 22 of 200 without: the angles were the
    cause, README "absolute joints"). The base is not rotated in StackCube, so world-frame
    offsets are base-frame offsets.

    Args:
        state: the raw 48-D state ``[*B, 48]`` (a torch tensor).

    Returns:
        ``[*B, 14]``: ``dq_to_cubeA_{1..7}``, ``dq_to_stack_{1..7}`` (radians).

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 48); s[0, :7] = torch.tensor([0, 0.3, 0, -2.0, 0, 2.3, 0.8])
        >>> s[0, 47] = -0.04                                # A already 0.04 m above B
        >>> stackcube_joint_offsets(s).shape                # TCP on A, A at its place
        torch.Size([1, 14])
        >>> float(stackcube_joint_offsets(s).abs().max())
        0.0
    """
    import torch

    s = state.float()
    tcp_to_a = s[..., 39:42]
    to_stack = tcp_to_a + s[..., 45:48]  # TCP -> B
    to_stack = torch.cat([to_stack[..., :2], to_stack[..., 2:] + _STACK_HEIGHT], dim=-1)
    return _in_joint_space(s, tcp_to_a, to_stack)


_STACKCUBE_JOINT_IK = FeatureSet(
    "stackcube_joint_ik",
    48,
    _STACKCUBE_JOINT.rows,
    derived_names=_joint_offset_names("cubeA", "stack"),
    derived=stackcube_joint_offsets,
)
# ... and the offsets without the joint angles themselves: with the angles in the input the
# residual joint policy solves 0-2 of 50 validation episodes on StackCube, without them 14-17
# (session 32); the offsets still depend on the angles, through the Jacobian. (At 3000 steps
# this set solved 22 of 200, the angle-free set without offsets 44: README, absolute joints.)
_STACKCUBE_RELATIVE_IK = FeatureSet(
    "stackcube_relative_ik",
    48,
    _STACKCUBE_RELATIVE.rows,
    derived_names=_STACKCUBE_JOINT_IK.derived_names,
    derived=stackcube_joint_offsets,
)


def grasp_yaw(tcp_quat: Any, cube_quat: Any) -> Any:
    """How far the gripper must still turn about the vertical to grasp a cube square-on.

    The yaw of the cube's x axis minus the yaw of the TCP's, wrapped to ``[-pi/4, pi/4)`` (a
    cube looks the same every quarter turn): ManiSkill's motion planner grasps along the cube
    face nearest the fingers' current closing direction, so this is the turn its joint targets
    make before the grasp (it is within 0.006 rad of 0 at every grasp of the 100 StackCube
    demos), and 0 once the cube is held square.

    Args:
        tcp_quat: ``[*B, 4]`` the TCP's orientation (wxyz).
        cube_quat: ``[*B, 4]`` the cube's (wxyz).

    Returns:
        ``[*B, 1]`` radians.

    Example:
        >>> import math, torch
        >>> down = torch.tensor([[0.0, 1.0, 0.0, 0.0]])          # TCP pointing down
        >>> turned = torch.tensor([[math.cos(0.15), 0.0, 0.0, math.sin(0.15)]])  # 0.3 rad
        >>> round(float(grasp_yaw(down, turned)), 3), round(float(grasp_yaw(turned, turned)), 3)
        (0.3, 0.0)
    """
    import math

    import torch
    from mani_skill.utils.geometry.rotation_conversions import quaternion_apply

    x = tcp_quat.new_tensor([1.0, 0.0, 0.0]).expand(*tcp_quat.shape[:-1], 3)
    cube, tcp = quaternion_apply(cube_quat, x), quaternion_apply(tcp_quat, x)
    turn = torch.atan2(cube[..., 1], cube[..., 0]) - torch.atan2(tcp[..., 1], tcp[..., 0])
    return (torch.remainder(turn + math.pi / 4, math.pi / 2) - math.pi / 4).unsqueeze(-1)


def stackcube_grasp_yaw(state: Any) -> Any:
    """StackCube's :func:`grasp_yaw` for the red cube, from the raw 48-D state ``[*B, 48]``.

    The planner's ``pd_joint_pos`` demos turn the wrist to the red cube's yaw before the grasp
    (its joint 7 turns by -0.92 times this angle, correlation -0.89 over 100 demos); the
    task-relative features hold positions only, so without it an absolute-joint policy cannot
    know that turn. (The delta-EE demos hardly turn: ``pd_ee_delta_pos`` holds the orientation.)

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 48); s[0, 22] = s[0, 28] = 1.0    # TCP down, cube A unturned
        >>> round(float(stackcube_grasp_yaw(s)), 3)
        0.0
    """
    s = state.float()
    return grasp_yaw(s[..., 21:25], s[..., 28:32])


# ... and the relative features with that turn (session 32).
_STACKCUBE_RELATIVE_YAW = FeatureSet(
    "stackcube_relative_yaw",
    48,
    _STACKCUBE_RELATIVE.rows,
    derived_names=("grasp_yaw",),
    derived=stackcube_grasp_yaw,
)


def stackcube_joint_offsets_yaw(state: Any) -> Any:
    """StackCube's :func:`stackcube_joint_offsets` and :func:`stackcube_grasp_yaw`, ``[*B, 15]``.

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 48); s[0, :7] = torch.tensor([0, 0.3, 0, -2.0, 0, 2.3, 0.8])
        >>> s[0, 47], s[0, 22], s[0, 28] = -0.04, 1.0, 1.0  # A stacked, TCP down, A unturned
        >>> float(stackcube_joint_offsets_yaw(s).abs().max())
        0.0
    """
    import torch

    return torch.cat([stackcube_joint_offsets(state), stackcube_grasp_yaw(state)], -1)


# ... and both: the angle-free policy with the turn fails 13 of 20 validation episodes, 10 of
# them releasing cube A 2.6-12 cm off B (session 32): the placement the offsets address.
_STACKCUBE_RELATIVE_IK_YAW = FeatureSet(
    "stackcube_relative_ik_yaw",
    48,
    _STACKCUBE_RELATIVE.rows,
    derived_names=(*_STACKCUBE_JOINT_IK.derived_names, "grasp_yaw"),
    derived=stackcube_joint_offsets_yaw,
)


def pickcube_joint_offsets_yaw(state: Any) -> Any:
    """PickCube's :func:`pickcube_joint_offsets` and the cube's :func:`grasp_yaw`, ``[*B, 15]``.

    PickCube's ``pd_joint_pos`` demos turn the wrist as StackCube's do (joint 7 against this
    angle: correlation -0.96 over 100 demos; within 0.008 rad of 0 at every grasp), and
    ``pickcube_joint_ik`` holds no orientation either.

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 42); s[0, :7] = torch.tensor([0, 0.3, 0, -2.0, 0, 2.3, 0.8])
        >>> s[0, 23] = s[0, 32] = 1.0                       # TCP down, the cube unturned
        >>> pickcube_joint_offsets_yaw(s).shape, float(pickcube_joint_offsets_yaw(s).abs().max())
        (torch.Size([1, 15]), 0.0)
    """
    import torch

    s = state.float()
    return torch.cat([pickcube_joint_offsets(s), grasp_yaw(s[..., 22:26], s[..., 32:36])], -1)


_PICKCUBE_JOINT_IK_YAW = FeatureSet(
    "pickcube_joint_ik_yaw",
    42,
    _PICKCUBE_JOINT.rows,
    derived_names=(*_PICKCUBE_JOINT_IK.derived_names, "grasp_yaw"),
    derived=pickcube_joint_offsets_yaw,
)

# PegInsertionSide-v1 state (43-D): qpos 0:9, qvel 9:18, tcp_pose 18:25 (pos 18:21, quat
# 21:25), peg_pose 25:32 (pos 25:28, quat 28:32), peg_half_size 32:35 (half length, radius,
# radius), box_hole_pose 35:42 (pos 35:38, quat 38:42), box_hole_radius 42. The same
# differences as PickCube's (TCP -> peg -> hole), plus what insertion needs beside positions:
# the three orientations (quaternions, wxyz: the peg and the box are yawed at random), the
# peg's size and the hole's radius. No joint angles (they encode where the arm is).
_PEG, _PEG_Q, _HOLE, _HOLE_Q, _TCP_P = (
    slice(25, 28),
    slice(28, 32),
    slice(35, 38),
    slice(38, 42),
    slice(18, 21),
)


def peg_in_hole_frame(state: Any) -> Any:
    """PegInsertionSide's derived features: where the peg is, seen from the hole.

    In the box hole's frame (x along the hole's axis, pointing in): the peg head's position
    (ManiSkill's success test reads exactly this point: x >= -0.015 m, ``|y|, |z|`` within the
    hole radius), the peg's axis, and the TCP's position. The clearance is 3 mm, so alignment is
    a millimetre error in this frame, which a policy given world-frame differences and
    quaternions would have to learn to rotate from 100 demonstrations.

    Args:
        state: the raw 43-D state [*B, 43] (a torch tensor).

    Returns:
        [*B, 9]: ``head_in_hole_{x,y,z}``, ``peg_axis_in_hole_{x,y,z}``, ``tcp_in_hole_{x,y,z}``.

    Example:
        >>> import torch
        >>> s = torch.zeros(1, 43); s[0, 28] = s[0, 38] = 1.0     # identity orientations
        >>> s[0, 32] = 0.1; s[0, 35] = 0.3                          # half length; hole at x=0.3
        >>> [round(v, 3) for v in peg_in_hole_frame(s)[0, :4].tolist()]  # head 0.2 short
        [-0.2, 0.0, 0.0, 1.0]
    """
    import torch
    from mani_skill.utils.geometry.rotation_conversions import (
        quaternion_apply,
        quaternion_invert,
    )

    s = state.float()
    axis = quaternion_apply(s[..., _PEG_Q], s.new_tensor([1.0, 0.0, 0.0]).expand_as(s[..., _PEG]))
    head = s[..., _PEG] + s[..., 32:33] * axis
    to_hole = quaternion_invert(s[..., _HOLE_Q])
    return torch.cat(
        [
            quaternion_apply(to_hole, head - s[..., _HOLE]),
            quaternion_apply(to_hole, axis),
            quaternion_apply(to_hole, s[..., _TCP_P] - s[..., _HOLE]),
        ],
        dim=-1,
    )


_PEG_RELATIVE = FeatureSet(
    "peginsertion_relative",
    43,
    (
        ("finger_1", {7: 1.0}),
        ("finger_2", {8: 1.0}),
        ("tcp_z", {20: 1.0}),
        ("peg_z", {27: 1.0}),
        *[(f"tcp_to_peg_{a}", {25 + i: 1.0, 18 + i: -1.0}) for i, a in enumerate("xyz")],
        *[(f"peg_to_hole_{a}", {35 + i: 1.0, 25 + i: -1.0}) for i, a in enumerate("xyz")],
        *[(f"tcp_to_hole_{a}", {35 + i: 1.0, 18 + i: -1.0}) for i, a in enumerate("xyz")],
        *[(f"tcp_q{a}", {21 + i: 1.0}) for i, a in enumerate("wxyz")],
        *[(f"peg_q{a}", {28 + i: 1.0}) for i, a in enumerate("wxyz")],
        *[(f"hole_q{a}", {38 + i: 1.0}) for i, a in enumerate("wxyz")],
        ("peg_half_length", {32: 1.0}),
        ("peg_radius", {33: 1.0}),
        ("hole_radius", {42: 1.0}),
    ),
)
# ... and the same with the peg seen from the hole (session 26: from the linear set the policy
# carries the peg to the hole's mouth and stays outside the 3 mm clearance of its axis in most
# episodes; the demos align to about a millimetre before they push).
_PEG_HOLE = FeatureSet(
    "peginsertion_hole",
    43,
    _PEG_RELATIVE.rows,
    derived_names=tuple(
        f"{what}_in_hole_{a}" for what in ("head", "peg_axis", "tcp") for a in "xyz"
    ),
    derived=peg_in_hole_frame,
)

for _spec in (
    TaskSpec(
        name="PickCube",
        env_id="PickCube-v1",
        instruction="pick up the red cube and move it to the goal position",
        success_condition=(
            "the red cube's centre is within 0.025 m (Euclidean) of the goal position and "
            f"{_STATIC_ROBOT}"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=100,
        horizon_source="ManiSkill baseline override (registered default 50)",
        obj_actor="cube",
        goal="goal_site",
        goal_kind="position",
        obj_description="the red cube (0.02 m half size)",
        goal_description=(
            "the goal position (a point up to 0.3 m above the table, hidden from the cameras; "
            "given in the rgb-mode state vector)"
        ),
        has_motion_planner=True,
        grasp_info_key="is_grasped",
        feature_sets=(
            _PICKCUBE_RELATIVE,
            _PICKCUBE_JOINT,
            _PICKCUBE_JOINT_IK,
            _PICKCUBE_JOINT_IK_YAW,
            _PICKCUBE_POSE,
        ),
        progress_family="pick_place",
    ),
    TaskSpec(
        name="PushCube",
        env_id="PushCube-v1",
        instruction="push the blue cube onto the red and white target on the table",
        success_condition=(
            "the blue cube's centre is within 0.1 m of the target's centre in the table plane "
            "(xy) and the cube is still on the table (centre height below 0.025 m)"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=100,
        horizon_source="ManiSkill baseline override (registered default 50)",
        obj_actor="obj",
        goal="goal_region",
        goal_kind="position",
        obj_description="the blue cube (0.02 m half size)",
        goal_description="the centre of the red and white target disc on the table",
        has_motion_planner=True,
        progress_family="push",
    ),
    TaskSpec(
        name="PullCube",
        env_id="PullCube-v1",
        instruction="pull the blue cube back onto the red and white target behind it",
        success_condition=(
            "the blue cube's centre is within 0.1 m of the target's centre in the table plane (xy)"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=100,
        horizon_source=(
            "PushCube's baseline override (ManiSkill has none for PullCube; motion-planning "
            "demos average 70 steps; registered default 50)"
        ),
        obj_actor="obj",
        goal="goal_region",
        goal_kind="position",
        obj_description="the blue cube (0.02 m half size)",
        goal_description="the centre of the red and white target disc on the table",
        has_motion_planner=True,
        # pulling toward a goal behind the cube is pushing it from its far side
        progress_family="push",
    ),
    TaskSpec(
        name="StackCube",
        env_id="StackCube-v1",
        instruction="pick up the red cube and stack it on top of the green cube",
        success_condition=(
            "the red cube rests on the green cube: their centres are within 0.033 m in the "
            "table plane (cube xy half-diagonal 0.028 m + 0.005 m) and the red cube's centre "
            "is 0.04 m (+/- 0.005 m) above the green cube's; the red cube "
            f"{_CUBE_STATIC}; and the gripper is not grasping it"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=200,
        horizon_source="ManiSkill baseline override (registered default 50)",
        obj_actor="cubeA",
        goal="cubeB",
        goal_kind="pose",
        obj_description="the red cube (cubeA)",
        goal_description="the green cube (cubeB) it must be stacked on",
        has_motion_planner=True,
        grasp_info_key="is_cubeA_grasped",
        feature_sets=(
            _STACKCUBE_RELATIVE,
            _STACKCUBE_JOINT,
            _STACKCUBE_JOINT_IK,
            _STACKCUBE_RELATIVE_IK,
            _STACKCUBE_RELATIVE_YAW,
            _STACKCUBE_RELATIVE_IK_YAW,
        ),
        progress_family="stack",
    ),
    TaskSpec(
        name="LiftPegUpright",
        env_id="LiftPegUpright-v1",
        instruction="lift the peg lying on the table and stand it upright on the table",
        success_condition=(
            "the peg stands upright: its orientation's third XYZ Euler angle is within 0.08 rad "
            "of +/- pi/2, and it rests on the table (centre height within 0.005 m of the "
            "peg's 0.12 m half length)"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=350,
        horizon_source=(
            "2x the mean motion-planning demo length (175 steps over 4 seeds, measured with "
            "ManiSkill 3.0.1's planner); the registered default of 50 is far shorter than "
            "the planner's demonstrations"
        ),
        obj_actor="peg",
        goal="@upright_peg",
        goal_kind="pose",
        obj_description="the peg (0.24 m long, 0.05 m wide)",
        goal_description=(
            "the upright peg pose above the peg's current xy: centre at 0.12 m height, long "
            "axis vertical"
        ),
        has_motion_planner=True,
    ),
    TaskSpec(
        name="PegInsertionSide",
        env_id="PegInsertionSide-v1",
        instruction="pick up the peg and insert its orange end sideways into the hole in the box",
        success_condition=(
            "the peg's head is in the box's hole: in the hole's frame its two lateral "
            "coordinates are within the hole radius (the peg radius plus 0.003 m clearance) and "
            "along the hole axis it has reached at least -0.015 m (about 1.5 cm short of the "
            "hole centre, i.e. inserted)"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=300,
        horizon_source="ManiSkill baseline override (registered default 100)",
        obj_actor="peg",
        goal="goal_pose",
        goal_kind="pose",
        obj_description="the peg (centre pose)",
        goal_description="the peg centre pose at which the peg is fully inserted in the hole",
        has_motion_planner=True,
        robot_uids=_PANDA_WRIST,
        feature_sets=(_PEG_RELATIVE, _PEG_HOLE),
    ),
    TaskSpec(
        name="PlugCharger",
        env_id="PlugCharger-v1",
        instruction="pick up the charger and plug it into the receptacle",
        success_condition=(
            "the charger is plugged in: its position is within 0.005 m of the plugged-in goal "
            "pose and its orientation within 0.2 rad of the goal orientation"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=200,
        horizon_source=(
            "registered default (ManiSkill's baselines keep it; motion-planning demos average "
            "153 steps)"
        ),
        obj_actor="charger",
        goal="goal_pose",
        goal_kind="pose",
        obj_description="the charger",
        goal_description="the charger pose when fully plugged into the receptacle",
        has_motion_planner=True,
        robot_uids=_PANDA_WRIST,
        reward_modes=("sparse", "none"),
    ),
    TaskSpec(
        name="StackPyramid",
        env_id="StackPyramid-v1",
        instruction=(
            "build a pyramid: place the red cube next to the green cube, then stack the blue "
            "cube on top of both"
        ),
        success_condition=(
            "the red and green cubes are side by side (centres within 0.062 m in the table "
            "plane), the blue cube is on top of both (centre within 0.062 m in xy and more "
            "than 0.02 m above each), and each of the red and blue cubes "
            f"{_CUBE_STATIC} and is not grasped"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=250,
        horizon_source=(
            "registered default (no ManiSkill baseline override; motion-planning demos average "
            "160 steps)"
        ),
        obj_actor="cubeA",
        goal="cubeB",
        goal_kind="pose",
        obj_description="the red cube (cubeA, the first one moved)",
        goal_description="the green cube (cubeB) the red cube must be placed next to",
        has_motion_planner=True,
        robot_uids=_PANDA_WRIST,
        reward_modes=("sparse", "none"),
    ),
    TaskSpec(
        name="TwoRobotStackCube",
        env_id="TwoRobotStackCube-v1",
        instruction=(
            "with two arms: place the green cube on the red and white target and stack the "
            "blue cube on top of it"
        ),
        success_condition=(
            "the blue cube rests on the green cube (centres within 0.033 m in xy, blue 0.04 m "
            "+/- 0.005 m above green), the green cube's centre is within 0.06 m of the target's "
            "centre in xy, the left arm is not grasping the blue cube and the right arm is not "
            "grasping the green cube"
        ),
        default_control_mode="pd_joint_pos",
        eval_horizon=100,
        horizon_source="registered default (no ManiSkill baseline override)",
        obj_actor="cubeA",
        goal="cubeB",
        goal_kind="pose",
        obj_description="the blue cube (cubeA, handled by the left arm)",
        goal_description="the green cube (cubeB, handled by the right arm) to stack onto",
        # no ManiSkill solution: the project's scripted pair (collectors.bimanual_expert)
        has_motion_planner=True,
        grasp_info_key="is_cubeA_grasped",
        num_arms=2,
        robot_uids=(_PANDA_WRIST, _PANDA_WRIST),
        rgb_robot_uids=(_PANDA_WRIST, _PANDA_WRIST),
    ),
    TaskSpec(
        name="TwoRobotPickCube",
        env_id="TwoRobotPickCube-v1",
        instruction=(
            "with two arms: push the red cube over to the right arm, then pick it up with the "
            "right arm and bring it to the goal"
        ),
        success_condition=(
            "the red cube's centre is within 0.025 m of the goal and the right arm is static "
            "(every right-arm joint speed at most 0.2 rad/s)"
        ),
        default_control_mode="pd_joint_pos",
        eval_horizon=100,
        horizon_source="registered default (no ManiSkill baseline override)",
        obj_actor="cube",
        goal="goal_site",
        goal_kind="position",
        obj_description="the red cube (pushed by the left arm, picked by the right)",
        goal_description="the goal position (the green sphere) in the right arm's reach",
        # no ManiSkill solution: the project's scripted pair (collectors.bimanual_expert)
        has_motion_planner=True,
        num_arms=2,
        robot_uids=(_PANDA_WRIST, _PANDA_WRIST),
        rgb_robot_uids=(_PANDA_WRIST, _PANDA_WRIST),
    ),
    TaskSpec(
        name="PokeCube",
        env_id="PokeCube-v1",
        instruction="grab the peg and use it to poke the red cube onto the red and white target",
        success_condition=(
            "the red cube's centre is within 0.05 m of the target's centre in the table plane "
            f"and {_STATIC_ROBOT}"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=50,
        horizon_source="registered default (no baseline override, no motion planner)",
        obj_actor="cube",
        goal="goal_region",
        goal_kind="position",
        obj_description="the red cube",
        goal_description="the centre of the red and white target disc",
        has_motion_planner=False,
    ),
    TaskSpec(
        name="PullCubeTool",
        env_id="PullCubeTool-v1",
        instruction="grab the L-shaped tool and use it to pull the blue cube toward the robot",
        success_condition=(
            "the blue cube's centre is less than 0.6 m from the robot base in the table plane"
        ),
        default_control_mode="pd_ee_delta_pose",
        eval_horizon=500,
        horizon_source=(
            "2x the mean motion-planning demo length (240 steps over 4 seeds); the registered "
            "default of 100 is shorter than the planner's demonstrations"
        ),
        obj_actor="cube",
        goal="@robot_base",
        goal_kind="position",
        obj_description="the blue cube",
        goal_description="the robot base position (the cube must come within 0.6 m of it)",
        has_motion_planner=True,
    ),
    TaskSpec(
        name="PlaceSphere",
        env_id="PlaceSphere-v1",
        instruction="pick up the blue sphere and place it in the bin",
        success_condition=(
            "the sphere rests in the bin: its centre is within 0.005 m of the bin's centre in "
            "the table plane and at the bin-floor resting height (within 0.005 m); the sphere "
            f"{_CUBE_STATIC}; and it is not grasped"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=250,
        horizon_source=(
            "2x the mean motion-planning demo length (121 steps over 4 seeds); the registered "
            "default of 50 is shorter than the planner's demonstrations"
        ),
        obj_actor="obj",
        goal="bin",
        goal_kind="position",
        obj_description="the blue sphere (0.02 m radius)",
        goal_description="the bin's centre",
        has_motion_planner=True,
        grasp_info_key="is_obj_grasped",
    ),
    # the project's own variant (mpcot_rl.envs.obstacle registers it with ManiSkill)
    TaskSpec(
        name="PickCubeObstacle",
        env_id="PickCubeObstacle-v1",
        instruction="pick up the red cube behind the blue box and move it to the goal position",
        success_condition=(
            "the red cube's centre is within 0.025 m (Euclidean) of the goal position and "
            f"{_STATIC_ROBOT}"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=200,
        horizon_source=(
            "the project's variant (mpcot_rl.envs.obstacle; registered default 200): about "
            "1.4 x the longest demo of the two-route expert"
        ),
        obj_actor="cube",
        goal="goal_site",
        goal_kind="position",
        obj_description="the red cube (0.02 m half size), spawned behind a fixed box",
        goal_description="the goal position, 0.10-0.25 m above the cube's start",
        has_motion_planner=True,
        grasp_info_key="is_grasped",
        feature_sets=(_PICKCUBE_RELATIVE, _PICKCUBE_JOINT, _PICKCUBE_POSE),
        progress_family="pick_place",
    ),
    TaskSpec(
        name="StackCubeObstacle",
        env_id="StackCubeObstacle-v1",
        instruction=(
            "pick up the red cube behind the blue box and stack it on top of the green cube"
        ),
        success_condition=(
            "StackCube's: the red cube rests on the green cube (centres within 0.033 m in the "
            "table plane, the red cube's 0.04 m (+/- 0.005 m) above the green one's), the red "
            f"cube {_CUBE_STATIC}, and the gripper is not grasping it"
        ),
        default_control_mode="pd_ee_delta_pos",
        eval_horizon=300,
        horizon_source=(
            "the project's variant (mpcot_rl.envs.obstacle; registered default 300): about "
            "1.4 x the longest demo of the two-route expert"
        ),
        obj_actor="cubeA",
        goal="cubeB",
        goal_kind="pose",
        obj_description="the red cube (cubeA), spawned behind a fixed box",
        goal_description="the green cube (cubeB), 7-9 cm behind the red cube's start",
        has_motion_planner=True,
        grasp_info_key="is_cubeA_grasped",
        feature_sets=(
            _STACKCUBE_RELATIVE,
            _STACKCUBE_JOINT,
            _STACKCUBE_JOINT_IK,
            _STACKCUBE_RELATIVE_IK,
            _STACKCUBE_RELATIVE_YAW,
            _STACKCUBE_RELATIVE_IK_YAW,
        ),
        progress_family="stack",
    ),
):
    register_task(_spec)
del _spec
