"""Simulator side of expert demonstrations: plan, convert, record one episode (one process).

ManiSkill's CPU simulator runs one env per process, so each worker process builds one
:class:`ExpertEpisodeMaker` (three small envs) and calls :meth:`ExpertEpisodeMaker.make` per seed:

1. **plan**: ManiSkill's motion-planning solution for the task (``MP_SOLUTIONS`` of
   ``mani_skill.examples.motionplanning.panda.run``) acts in ``pd_joint_pos``; the actions it
   sends to the env are logged.
2. **convert**: ManiSkill's replay conversion (``mani_skill.trajectory.utils.actions.conversion.
   from_pd_joint_pos``, the code behind ``replay_trajectory -c <mode>``) replays them in a
   ``pd_joint_pos`` env and drives a second env in the target control mode; the actions it
   sends to that env are logged. Both envs are reset with the demo's seed first, as
   ``replay_trajectory`` does with the episode's reset kwargs.
3. **record**: the converted actions are replayed open loop from a fresh reset with the same
   seed through :class:`mpcot_rl.envs.ManiSkillEnv` (the evaluation env, so stored observations
   are exactly what a policy sees at evaluation), and every step's observation, privileged
   state (including the flattened simulator state), reward and success are recorded.

The planner and the conversion need ManiSkill's gymnasium API, so they run in plain ManiSkill
envs built with the same task kwargs, robot and reward mode; the recorder checks that its reset
state equals the planner's for the seed.

An episode is kept only when the plan, the conversion and the recording replay all end in
success.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the ManiSkill tasks with gymnasium)
import numpy as np
import torch
from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS
from mani_skill.trajectory.utils.actions import conversion as action_conversion
from mani_skill.utils import common
from tensordict import NonTensorStack, TensorDict

from mpcot_rl.collectors.bimanual_expert import (
    solve_two_robot_pick_cube,
    solve_two_robot_stack_cube,
)
from mpcot_rl.envs import obstacle  # registers the project's task variants with ManiSkill
from mpcot_rl.envs.tasks import SUPPORTED_CONTROL_MODES

logger = logging.getLogger(__name__)

__all__ = [
    "GRASP_MODE_TASKS",
    "MODE_ASSIGNMENTS",
    "PROJECT_SOLUTIONS",
    "EpisodeOutcome",
    "ExpertEpisodeMaker",
    "grasp_mode_of_seed",
    "make_maniskill_env",
    "solve_pick_cube",
    "solve_pick_cube_obstacle",
    "solve_stack_cube_obstacle",
]

#: Large enough never to truncate a demo; demo episode ends are set from the demo itself.
_NO_TIME_LIMIT = 100_000


@dataclasses.dataclass
class EpisodeOutcome:
    """What happened to one seed (JSON-ready through :func:`dataclasses.asdict`)."""

    seed: int
    ok: bool
    #: plan_error | plan_failed | conversion_error | conversion_failed | replay_error |
    #: replay_failed | worker_crash
    reason: str | None = None
    message: str = ""
    plan_steps: int = 0
    num_steps: int = 0
    #: which grasp (PickCube) or route (PickCubeObstacle) the planner was told to take (demo
    #: sets made with ``grasp_modes > 1``)
    grasp_mode: int | None = None
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)


GRASP_MODE_TASKS = ("PickCube", "PickCubeObstacle", "StackCubeObstacle")
"""Tasks whose expert can be told which of two modes to take (``grasp_modes > 1``): PickCube's
grasp (:func:`solve_pick_cube`), the obstacle tasks' route (:func:`solve_pick_cube_obstacle`,
:func:`solve_stack_cube_obstacle`)."""


def check_grasp_modes(task: str, modes: int) -> None:
    """Raises ``ValueError`` unless ``modes`` is 1, or 2 on a task in :data:`GRASP_MODE_TASKS`."""
    if modes not in (1, 2):
        raise ValueError(f"grasp_modes must be 1 or 2, got {modes!r}")
    if modes > 1 and task not in GRASP_MODE_TASKS:
        raise ValueError(
            f"grasp_modes={modes} needs a task whose mode (grasp or route) can be chosen "
            f"({', '.join(GRASP_MODE_TASKS)}), got {task}"
        )


def check_arms_control_mode(task: str, num_arms: int, control_mode: str) -> None:
    """Raises ``ValueError`` unless a two-arm task's demos are asked in ``pd_joint_pos``.

    ManiSkill's control-mode conversion drives one arm, so two-arm demos are recorded in the
    joint targets the scripted pairs log (:mod:`mpcot_rl.collectors.bimanual_expert`).
    """
    if num_arms > 1 and control_mode != "pd_joint_pos":
        raise ValueError(
            f"{task} has two arms: its demos are recorded in pd_joint_pos only "
            f"(ManiSkill's control-mode conversion drives one arm), got {control_mode!r}"
        )


MODE_ASSIGNMENTS = ("coin", "alternate")
"""How a demo seed's mode is drawn (:func:`grasp_mode_of_seed`)."""


def grasp_mode_of_seed(seed: int, modes: int, assignment: str = "coin") -> int:
    """The grasp / route mode (``0 .. modes - 1``) of a demo seed, independent of the scene.

    The mode depends on the seed alone, so a demo set is reproducible and resumable, and the
    mode carries no information the observation has: given the initial state, the expert's
    actions are a mixture of ``modes`` behaviours (the multimodality of human demonstrations,
    which ManiSkill's motion planner, deterministic given the scene, lacks).

    Args:
        seed: the demo seed.
        modes: how many modes (1: always 0).
        assignment: ``"coin"``, a seeded coin per seed (a set's split is binomial: 56 / 44 of
            100 for PickCube's seeds); ``"alternate"``, ``seed % modes`` (even: a set of
            consecutive seeds is split as evenly as its dropped seeds allow). An L1-regression
            policy learns the per-state median of the modes, which lies in the larger mode when
            the split is uneven, so the split matters.

    Examples:
        >>> [grasp_mode_of_seed(s, 1) for s in range(4)]
        [0, 0, 0, 0]
        >>> sorted({grasp_mode_of_seed(s, 2) for s in range(20)})
        [0, 1]
        >>> [grasp_mode_of_seed(s, 2, "alternate") for s in range(4)]
        [0, 1, 0, 1]
    """
    if modes < 1:
        raise ValueError(f"grasp modes must be >= 1, got {modes}")
    if assignment not in MODE_ASSIGNMENTS:
        raise ValueError(f"mode assignment must be one of {MODE_ASSIGNMENTS}, got {assignment!r}")
    if modes == 1:
        return 0
    if assignment == "alternate":
        return seed % modes
    return int(np.random.default_rng([seed, 0x6D6F6465]).integers(modes))


def _plan_pick_cube(
    env: gym.Env,
    seed: int,
    *,
    quarter_turns: int = 0,
    route: int | None = None,
    stack: bool = False,
) -> Any:
    """The plan the PickCube experts share: reach, grasp, close and carry as ManiSkill's
    PickCube solution does, with the grasp's reference axis turned ``quarter_turns`` x 90
    degrees and, with ``route`` (0: ``+y``, 1: ``-y``), the obstacle tasks' box in the collision
    scene and two waypoints round it first. ``stack`` (StackCubeObstacle) grasps cube A and,
    instead of the carry to a goal, lifts it 10 cm, moves it over cube B and lets go, as
    ManiSkill's StackCube solution does."""
    import sapien
    from mani_skill.examples.motionplanning.base_motionplanner.utils import (
        compute_grasp_info_by_obb,
        get_actor_obb,
    )
    from mani_skill.examples.motionplanning.panda.motionplanner import (
        PandaArmMotionPlanningSolver,
    )

    env.reset(seed=seed)
    base = env.unwrapped
    planner = PandaArmMotionPlanningSolver(
        env,
        debug=False,
        vis=False,
        base_pose=base.agent.robot.pose,
        visualize_target_grasp_pose=False,
        print_env_info=False,
    )
    try:
        if route is not None:
            box = base.obstacle.pose.sp.p
            planner.add_box_collision(2 * np.asarray(obstacle.OBSTACLE_HALF_SIZE), sapien.Pose(box))
        approaching = np.array([0.0, 0.0, -1.0])
        closing = base.agent.tcp.pose.to_transformation_matrix()[0, :3, 1].cpu().numpy()
        angle = quarter_turns * np.pi / 2
        turn = np.array(
            [[np.cos(angle), -np.sin(angle), 0.0], [np.sin(angle), np.cos(angle), 0.0], [0, 0, 1]]
        )
        cube_actor = base.cubeA if stack else base.cube
        grasp = compute_grasp_info_by_obb(
            get_actor_obb(cube_actor),
            approaching=approaching,
            target_closing=turn @ closing,
            depth=0.025,  # the Panda finger length ManiSkill's solution uses
        )
        # the two fingers are alike: of the two closing directions take the smaller wrist turn
        closing_to = grasp["closing"] * (1.0 if grasp["closing"] @ closing >= 0 else -1.0)
        cube = cube_actor.pose.sp.p
        grasp_pose = base.agent.build_grasp_pose(approaching, closing_to, cube)
        waypoints = []
        if route is not None:
            side = box[1] + (ROUTE_CLEARANCE if route == 0 else -ROUTE_CLEARANCE)
            start = base.agent.tcp.pose.sp.p
            waypoints = [
                sapien.Pose([start[0], side, 0.15], grasp_pose.q),  # beside the box
                sapien.Pose([cube[0] + 0.035, side, 0.10], grasp_pose.q),  # past it
            ]
        for pose in (*waypoints, grasp_pose * sapien.Pose([0, 0, -0.05]), grasp_pose):
            if planner.move_to_pose_with_screw(pose) == -1:  # ... reach, grasp
                return -1
        planner.close_gripper()
        if not stack:
            return planner.move_to_pose_with_screw(
                sapien.Pose(base.goal_site.pose.sp.p, grasp_pose.q)
            )
        lift = sapien.Pose([0, 0, 0.1]) * grasp_pose
        if planner.move_to_pose_with_screw(lift) == -1:
            return -1
        on_b = base.cubeB.pose.sp.p + np.array([0.0, 0.0, 2 * float(base.cube_half_size[2])])
        above = sapien.Pose(lift.p + (on_b - base.cubeA.pose.sp.p), lift.q)
        if planner.move_to_pose_with_screw(above) == -1:
            return -1
        return planner.open_gripper()
    finally:
        planner.close()


def solve_pick_cube(env: gym.Env, seed: int, *, quarter_turns: int = 0) -> Any:
    """ManiSkill's PickCube plan with the grasp chosen ``quarter_turns`` x 90 degrees around z.

    ManiSkill's solution grasps the cube across the pair of faces whose normal is closest to the
    gripper's current closing axis (the smallest wrist turn). Turning that reference axis by
    90 degrees makes the planner grasp across the other pair of side faces: an equally good
    grasp reached with a wrist turn of 45-90 degrees (either way round) instead of 0-45.
    Reach, grasp, close and carry to the goal are as in ManiSkill's solution.

    Args:
        env: a PickCube env in ``pd_joint_pos`` (ManiSkill's gymnasium API).
        seed: the episode's seed (the env is reset with it).
        quarter_turns: 0 is ManiSkill's own grasp; 1 the grasp across the other faces.

    Returns:
        What ManiSkill's planner returns for the last motion (``-1`` when it found no path).
    """
    return _plan_pick_cube(env, seed, quarter_turns=quarter_turns)


ROUTE_CLEARANCE = 0.16
"""How far to the side of the box's centre (m, along ``y``) PickCubeObstacle's expert passes."""


def solve_pick_cube_obstacle(env: gym.Env, seed: int, *, mode: int = 0) -> Any:
    """A plan for PickCubeObstacle that passes the box on the left (``mode=0``) or right (``1``).

    The box is added to the planner's collision scene. The gripper moves sideways to
    :data:`ROUTE_CLEARANCE` beside the box at 15 cm, past the box at 10 cm (3.5 cm in front of the
    cube's centre), then reaches, grasps, closes and carries to the goal as ManiSkill's PickCube
    solution does (:func:`solve_pick_cube`'s plan, the planner's own grasp), all with screw
    motions. The mean of the two routes runs into the box (``tests/test_obstacle.py``).

    Args:
        env: a PickCubeObstacle env in ``pd_joint_pos`` (ManiSkill's gymnasium API).
        seed: the episode's seed (the env is reset with it).
        mode: 0 passes the box on the ``+y`` side, 1 on the ``-y`` side.

    Returns:
        What ManiSkill's planner returns for the last motion (``-1`` when it found no path).
    """
    if mode not in (0, 1):
        raise ValueError(f"PickCubeObstacle's route mode must be 0 (left) or 1 (right), got {mode}")
    return _plan_pick_cube(env, seed, route=mode)


def solve_stack_cube_obstacle(env: gym.Env, seed: int, *, mode: int = 0) -> Any:
    """A plan for StackCubeObstacle: round the box on the left (``mode=0``) or right (``1``).

    The approach is :func:`solve_pick_cube_obstacle`'s (the box in the collision scene, the same
    two waypoints beside and past it), the grasp of cube A ManiSkill's; then, as ManiSkill's
    StackCube solution does, a 10 cm lift, a move that puts cube A over cube B (behind it,
    away from the box) and the release.

    Args:
        env: a StackCubeObstacle env in ``pd_joint_pos`` (ManiSkill's gymnasium API).
        seed: the episode's seed (the env is reset with it).
        mode: 0 passes the box on the ``+y`` side, 1 on the ``-y`` side.

    Returns:
        What ManiSkill's planner returns for the release (``-1`` when it found no path).
    """
    if mode not in (0, 1):
        raise ValueError(
            f"StackCubeObstacle's route mode must be 0 (left) or 1 (right), got {mode}"
        )
    return _plan_pick_cube(env, seed, route=mode, stack=True)


PROJECT_SOLUTIONS = {
    "PickCubeObstacle-v1": solve_pick_cube_obstacle,
    "StackCubeObstacle-v1": solve_stack_cube_obstacle,
    "TwoRobotPickCube-v1": solve_two_robot_pick_cube,
    "TwoRobotStackCube-v1": solve_two_robot_stack_cube,
}
"""Solutions of the tasks ManiSkill ships none for: the project's own task variants (motion
planned) and the two-arm tasks (scripted, :mod:`mpcot_rl.collectors.bimanual_expert`):
``env_id -> solve(env, seed, *, mode)``."""


class _ActionLog(gym.Wrapper):
    """Logs every action passed to ``step`` since the last ``reset`` (and the reset state)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.reset_state: np.ndarray | None = None

    def reset(self, **kwargs: Any) -> Any:
        out = self.env.reset(**kwargs)
        self.actions = []
        self.reset_state = _flat_state(self.env)
        return out

    def step(self, action: Any) -> Any:
        # a two-arm env takes one action per arm (a dict, left arm first): logged flat
        parts = action.values() if isinstance(action, dict) else (action,)
        self.actions.append(
            np.concatenate(
                [np.asarray(common.to_numpy(a), dtype=np.float32).reshape(-1) for a in parts]
            )
        )
        return self.env.step(action)


def _flat_state(env: gym.Env) -> np.ndarray:
    return common.to_numpy(env.unwrapped.get_state())[0].astype(np.float32)


def _flag(x: Any) -> bool:
    return bool(np.asarray(common.to_numpy(x)).reshape(-1)[0])


def make_maniskill_env(
    env_id: str,
    *,
    control_mode: str,
    obs_mode: str,
    image_size: int,
    robot_uids: str | None,
    reward_mode: str | None = None,
    extra: dict[str, Any] | None = None,
) -> gym.Env:
    """A single ManiSkill CPU env without time limit (raw gymnasium API, for the planner)."""
    kwargs: dict[str, Any] = dict(
        **(extra or {}),
        obs_mode=obs_mode,
        control_mode=control_mode,
        reward_mode=reward_mode,
        sim_backend="physx_cpu",
        render_mode=None,
        max_episode_steps=_NO_TIME_LIMIT,
    )
    if obs_mode != "none":
        kwargs["sensor_configs"] = dict(width=image_size, height=image_size)
    if robot_uids is not None:
        kwargs["robot_uids"] = robot_uids
    try:
        return gym.make(env_id, **kwargs)
    except EOFError as err:  # ManiSkill asks on stdin to download missing assets
        raise RuntimeError(
            f"{env_id} needs assets that are not installed (ManiSkill asked to download them)"
        ) from err


class _EnvRecorder:
    """Records by replaying actions through :class:`mpcot_rl.envs.ManiSkillEnv`.

    The env is built exactly as for evaluation (same task spec, modes, robot, reward mode and
    observation keys), except that it never truncates or terminates: demo ends are set from
    the demo itself.
    """

    name = "mpcot_rl.envs.ManiSkillEnv"

    def __init__(
        self,
        task: str,
        *,
        control_mode: str,
        obs_mode: str,
        image_size: int,
        robot_uids: str | None,
        reward_mode: str | None,
    ) -> None:
        from mpcot_rl.envs import ManiSkillEnv

        self.env = ManiSkillEnv(
            task,
            obs_mode=obs_mode,
            control_mode=control_mode,
            image_size=image_size,
            max_episode_steps=_NO_TIME_LIMIT,
            reward_mode=reward_mode,
            robot_uids=robot_uids,
            terminate_on_success=False,
            privileged=True,
        )

    def replay(self, seed: int, actions: np.ndarray) -> tuple[list[TensorDict], np.ndarray]:
        """Reset with ``seed`` and step through ``actions``.

        Returns:
            One TensorDict per step (``observation``, ``privileged`` before the action, and
            ``reward`` / ``success`` after it) and the simulator state after the reset.
        """
        self.env.set_seed(seed)
        td = self.env.reset()
        reset_state = td.get(("privileged", "sim_state")).numpy().copy()
        rows = []
        for action in torch.as_tensor(actions, dtype=torch.float32):
            td.set("action", action)
            nxt = self.env.step(td).get("next")
            rows.append(
                TensorDict(
                    {
                        "observation": td.get("observation"),
                        "privileged": td.get("privileged"),
                        "reward": nxt.get("reward"),
                        "success": nxt.get("success"),
                    },
                    batch_size=[],
                )
            )
            td = nxt.select("observation", "privileged", "language_instruction")
        return rows, reset_state

    def close(self) -> None:
        self.env.close()


class ExpertEpisodeMaker:
    """Plans, converts and records one expert episode per seed in the current process.

    Args:
        task: registry task name (:mod:`mpcot_rl.envs.tasks`); it must have a motion-planning
            solution.
        control_mode: target control mode of the recorded actions.
        obs_mode: ``"state"`` or ``"rgb"``.
        image_size: camera width = height in rgb mode.
        robot_uids: ManiSkill robot; ``None`` takes the registry's (``panda_wristcam`` in rgb
            mode, for the wrist camera). Planning, conversion and recording share it.
        reward_mode: ManiSkill reward mode of the recorded rewards (``None``: the task's).
        grasp_modes: 1 plans with ManiSkill's solution (PickCubeObstacle: its left route); 2
            (tasks in :data:`GRASP_MODE_TASKS`) makes each seed's mode a coin flip
            (:func:`grasp_mode_of_seed`): PickCube's grasp between ManiSkill's and the one
            across the other faces (:func:`solve_pick_cube`), PickCubeObstacle's route between
            the left and the right of the box (:func:`solve_pick_cube_obstacle`): multimodal
            demonstrations.
        mode_assignment: how a seed's mode is drawn with ``grasp_modes > 1``
            (:data:`MODE_ASSIGNMENTS`, :func:`grasp_mode_of_seed`).
    """

    def __init__(
        self,
        task: str,
        *,
        control_mode: str,
        obs_mode: str,
        image_size: int = 128,
        robot_uids: str | None = None,
        reward_mode: str | None = None,
        grasp_modes: int = 1,
        mode_assignment: str = "coin",
    ) -> None:
        from mpcot_rl.envs.tasks import get_task

        spec = get_task(task)
        check_grasp_modes(spec.name, grasp_modes)
        grasp_mode_of_seed(0, grasp_modes, mode_assignment)  # checks the assignment
        self.grasp_modes = grasp_modes
        self.mode_assignment = mode_assignment
        if spec.env_id not in MP_SOLUTIONS and spec.env_id not in PROJECT_SOLUTIONS:
            raise ValueError(f"{spec.env_id} has no motion-planning solution")
        if control_mode not in SUPPORTED_CONTROL_MODES:
            raise ValueError(
                f"control mode {control_mode!r} is not reachable by ManiSkill's conversion; "
                f"choose from {SUPPORTED_CONTROL_MODES}"
            )
        check_arms_control_mode(spec.name, spec.num_arms, control_mode)
        if robot_uids is None:
            robot_uids = spec.rgb_robot_uids if obs_mode == "rgb" else spec.robot_uids
        reward_mode = reward_mode or spec.default_reward_mode
        self.task, self.env_id = spec.name, spec.env_id
        self.control_mode = control_mode
        self.solve = MP_SOLUTIONS.get(spec.env_id)
        self.solve_mode = PROJECT_SOLUTIONS.get(spec.env_id)
        make = dict(
            obs_mode="none",
            image_size=image_size,
            robot_uids=robot_uids,
            reward_mode=reward_mode,
            extra=dict(spec.eval_kwargs),
        )
        # pd_joint_pos env: the planner acts in it, then it is the conversion's source env.
        self.joint_env = _ActionLog(
            make_maniskill_env(spec.env_id, control_mode="pd_joint_pos", **make)
        )
        self.target_env = None
        if control_mode != "pd_joint_pos":
            self.target_env = _ActionLog(
                make_maniskill_env(spec.env_id, control_mode=control_mode, **make)
            )
        self.recorder = _EnvRecorder(
            spec.name,
            control_mode=control_mode,
            obs_mode=obs_mode,
            image_size=image_size,
            robot_uids=robot_uids,
            reward_mode=reward_mode,
        )
        self.instruction = self.recorder.env.instruction

    def plan(self, seed: int, mode: int | None = None) -> tuple[np.ndarray | None, str | None, str]:
        """Joint-position actions of the motion plan, or ``(None, reason, message)``.

        Args:
            seed: the episode's seed.
            mode: the grasp / route mode to plan (``None``: the seed's,
                :func:`grasp_mode_of_seed`); for tasks in :data:`GRASP_MODE_TASKS` only.
        """
        if mode is None:
            mode = grasp_mode_of_seed(seed, self.grasp_modes, self.mode_assignment)
        elif self.task not in GRASP_MODE_TASKS:
            raise ValueError(f"{self.env_id} has one mode; mode must be None, got {mode}")
        elif mode not in (0, 1):
            raise ValueError(f"mode must be 0 or 1 (the two grasps or routes), got {mode}")
        try:
            if self.solve_mode is not None:
                res = self.solve_mode(self.joint_env, seed, mode=mode)
            elif self.grasp_modes > 1 or mode:
                res = solve_pick_cube(self.joint_env, seed, quarter_turns=mode)
            else:
                res = self.solve(self.joint_env, seed=seed, debug=False, vis=False)
        except Exception as err:  # mplib and the solutions raise bare exceptions
            return None, "plan_error", f"{type(err).__name__}: {err}"
        if isinstance(res, int) and res == -1:
            return None, "plan_failed", "the planner found no path"
        if not _flag(res[-1]["success"]):
            return None, "plan_failed", "the plan ends without success"
        return np.stack(self.joint_env.actions), None, ""

    def convert(self, seed: int, joint_actions: np.ndarray) -> np.ndarray | None:
        """Actions in the target control mode from ManiSkill's conversion, ``None`` on failure."""
        if self.target_env is None:
            return joint_actions
        self.joint_env.reset(seed=seed)
        self.target_env.reset(seed=seed)
        info = action_conversion.from_pd_joint_pos(
            self.control_mode, joint_actions, self.joint_env, self.target_env
        )
        if not info or not _flag(info.get("success", False)):
            return None
        return np.stack(self.target_env.actions)

    def replay_joint_actions(self, seed: int, actions: np.ndarray) -> bool:
        """Whether ``pd_joint_pos`` ``actions`` from a reset with ``seed`` ever reach success.

        For checks of plans the expert never made, e.g. the mean of two modes' plans.
        """
        self.joint_env.reset(seed=seed)
        success = False
        for action in np.asarray(actions, dtype=np.float32):
            success = _flag(self.joint_env.step(action)[-1]["success"]) or success
        return success

    def make(self, seed: int) -> tuple[EpisodeOutcome, TensorDict | None]:
        """Plan, convert and record the episode of ``seed``.

        Returns:
            The outcome and, when it is ok, the episode's steps as a ``[T]`` TensorDict (keys of
            :mod:`mpcot_rl.collectors.storage`, without ``"episode"``).
        """
        out = EpisodeOutcome(seed=seed, ok=False)
        if self.grasp_modes > 1:
            out.grasp_mode = grasp_mode_of_seed(seed, self.grasp_modes, self.mode_assignment)
        t0 = time.perf_counter()
        joint_actions, reason, message = self.plan(seed)
        out.seconds["plan"] = time.perf_counter() - t0
        if joint_actions is None:
            out.reason, out.message = reason, message
            return out, None
        out.plan_steps = len(joint_actions)
        plan_reset_state = self.joint_env.reset_state

        t0 = time.perf_counter()
        try:
            actions = self.convert(seed, joint_actions)
        except Exception as err:  # ManiSkill's conversion asserts on unexpected controllers
            out.reason, out.message = "conversion_error", f"{type(err).__name__}: {err}"
            return out, None
        out.seconds["convert"] = time.perf_counter() - t0
        if actions is None:
            out.reason, out.message = "conversion_failed", "converted actions end without success"
            return out, None

        t0 = time.perf_counter()
        try:
            rows, reset_state = self.recorder.replay(seed, actions)
        except Exception as err:
            out.reason, out.message = "replay_error", f"{type(err).__name__}: {err}"
            return out, None
        out.seconds["record"] = time.perf_counter() - t0
        if plan_reset_state is not None and not np.allclose(
            reset_state, plan_reset_state, atol=1e-5
        ):
            out.reason = "replay_failed"
            out.message = "the recording env's reset state differs from the planning env's"
            return out, None
        if not bool(rows[-1].get("success").item()):
            out.reason = "replay_failed"
            out.message = "open-loop replay of the converted actions ends without success"
            return out, None
        out.ok = True
        out.num_steps = len(rows)
        return out, self._to_tensordict(seed, actions, rows)

    def _to_tensordict(self, seed: int, actions: np.ndarray, rows: list[TensorDict]) -> TensorDict:
        n = len(rows)
        steps = torch.stack(rows)  # (T,)
        last = torch.zeros(n, 1, dtype=torch.bool)
        last[-1] = True
        td = TensorDict(
            {
                "frame": torch.arange(n, dtype=torch.int64),
                "seed": torch.full((n,), seed, dtype=torch.int64),
                "action": torch.as_tensor(actions, dtype=torch.float32),
                "is_init": torch.arange(n)[:, None] == 0,
                "observation": steps.get("observation"),
                "privileged": steps.get("privileged"),
                "next": {
                    "reward": steps.get("reward").to(torch.float32),
                    "success": steps.get("success"),
                    "terminated": last.clone(),
                    "truncated": torch.zeros(n, 1, dtype=torch.bool),
                    "done": last.clone(),
                },
            },
            batch_size=[n],
        )
        td.set("language_instruction", NonTensorStack.from_list([self.instruction] * n))
        return td

    def close(self) -> None:
        """Close the envs."""
        self.joint_env.close()
        if self.target_env is not None:
            self.target_env.close()
        self.recorder.close()
