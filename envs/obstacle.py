"""Tasks with a fixed obstacle in the way: two equally good routes whose average fails.

``PickCubeObstacle-v1`` is ManiSkill's PickCube with three changes, so that a demonstrator can
go round a box on either side and the mean of the two routes runs into it:

- the cube spawns behind the start of the gripper, towards the robot (``x`` in
  ``[-0.19, -0.15]``, ``y`` in ``[-0.03, 0.03]``), without a yaw (the grasp is the same on
  every route);
- a static (kinematic) box, 3 x 8 x 16 cm, stands between the gripper's start and the cube,
  9 cm in front of the cube (its place is the cube's, so the cube pose in the observation says
  where it is and the 42-D state of PickCube is unchanged);
- the goal is above the cube (within 2 cm in ``x`` and ``y``, 10-25 cm above it), so the carry
  does not cross the box.

The expert (:func:`mpcot_rl.collectors.expert.solve_pick_cube_obstacle`) passes the box on the
left (``+y``) or on the right (``-y``); the straight route hits it. Success is PickCube's.

``StackCubeObstacle-v1`` is ManiSkill's StackCube with the same box in front of the red cube
(cube A, spawned and unturned as PickCubeObstacle's cube) and the green cube (cube B) behind it,
towards the robot (:data:`STACK_B_OFFSET_X`, :data:`STACK_B_OFFSET_Y`, its yaw random as in
StackCube): the gripper passes the box on either side, grasps cube A and carries it back onto
cube B, away from the box. Success and the 48-D state are StackCube's; the box's place follows
from cube A's start (and so from cube B's, to within the offsets).

Importing this module registers the envs with ManiSkill (``mani_skill.utils.registration``):
:class:`mpcot_rl.envs.ManiSkillEnv` and the expert import it before they build an env.

Examples:
    >>> from mpcot_rl.envs.tasks import get_task
    >>> get_task("PickCubeObstacle").env_id
    'PickCubeObstacle-v1'
    >>> OBSTACLE_HALF_SIZE, OBSTACLE_OFFSET
    ((0.015, 0.04, 0.08), 0.09)
    >>> get_task("StackCubeObstacle").env_id
    'StackCubeObstacle-v1'
"""

from __future__ import annotations

import numpy as np
import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.envs.tasks.tabletop.stack_cube import StackCubeEnv
from mani_skill.envs.utils import randomization
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

__all__ = [
    "CUBE_X_RANGE",
    "CUBE_Y_RANGE",
    "OBSTACLE_HALF_SIZE",
    "OBSTACLE_OFFSET",
    "STACK_B_OFFSET_X",
    "STACK_B_OFFSET_Y",
    "PickCubeObstacleEnv",
    "StackCubeObstacleEnv",
    "route_of",
]

CUBE_X_RANGE = (-0.19, -0.15)
"""Where the cube's centre spawns along ``x`` (m; the gripper starts near ``x = 0``)."""
CUBE_Y_RANGE = (-0.03, 0.03)
"""Where the cube's centre spawns along ``y`` (m)."""
OBSTACLE_HALF_SIZE = (0.015, 0.04, 0.08)
"""The box's half sizes (m): thin along the route, 8 cm wide, 16 cm tall (the gripper starts
16-18 cm above the table)."""
OBSTACLE_OFFSET = 0.09
"""How far in front of the cube (``+x``, towards the gripper's start) the box's centre stands."""
GOAL_HEIGHT = (0.10, 0.25)
"""The goal's height above the cube's centre (m)."""
GOAL_XY_HALF_RANGE = 0.02
"""The goal's offset from the cube in ``x`` and ``y`` (m, either way)."""
STACK_B_OFFSET_X = (-0.09, -0.07)
"""StackCubeObstacle: where cube B's centre spawns along ``x`` relative to cube A's (m)."""
STACK_B_OFFSET_Y = (-0.02, 0.02)
"""StackCubeObstacle: where cube B's centre spawns along ``y`` relative to cube A's (m)."""


def _uniform(b: int, bounds: tuple[float, float]) -> torch.Tensor:
    lo, hi = bounds
    return lo + torch.rand(b) * (hi - lo)


def _build_obstacle(scene) -> object:
    return actors.build_box(
        scene,
        half_sizes=list(OBSTACLE_HALF_SIZE),
        color=[0.3, 0.3, 0.8, 1.0],
        name="obstacle",
        body_type="kinematic",
        initial_pose=sapien.Pose(p=[0.3, 0.3, OBSTACLE_HALF_SIZE[2]]),
    )


def _place_cube_and_box(cube_actor, obstacle, b: int, half_size: float) -> torch.Tensor:
    """Put the cube (unturned) in :data:`CUBE_X_RANGE` x :data:`CUBE_Y_RANGE` and the box
    :data:`OBSTACLE_OFFSET` in front of it; the cube's centres ``[b, 3]``."""
    cube = torch.zeros((b, 3))
    cube[:, 0], cube[:, 1] = _uniform(b, CUBE_X_RANGE), _uniform(b, CUBE_Y_RANGE)
    cube[:, 2] = half_size
    upright = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(b, 4)
    cube_actor.set_pose(Pose.create_from_pq(cube, upright))
    box = cube.clone()
    box[:, 0] += OBSTACLE_OFFSET
    box[:, 2] = OBSTACLE_HALF_SIZE[2]
    obstacle.set_pose(Pose.create_from_pq(box))
    return cube


@register_env("PickCubeObstacle-v1", max_episode_steps=200)
class PickCubeObstacleEnv(PickCubeEnv):
    """PickCube with a box between the gripper's start and the cube (module docstring)."""

    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        self.obstacle = _build_obstacle(self.scene)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)  # robot, and PickCube's draws
        with torch.device(self.device):
            b = len(env_idx)
            cube = _place_cube_and_box(self.cube, self.obstacle, b, self.cube_half_size)
            goal = cube.clone()
            goal[:, :2] += (torch.rand((b, 2)) * 2 - 1) * GOAL_XY_HALF_RANGE
            goal[:, 2] = self.cube_half_size + _uniform(b, GOAL_HEIGHT)
            self.goal_site.set_pose(Pose.create_from_pq(goal))


@register_env("StackCubeObstacle-v1", max_episode_steps=300)
class StackCubeObstacleEnv(StackCubeEnv):
    """StackCube with a box in front of cube A and cube B behind it (module docstring)."""

    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        self.obstacle = _build_obstacle(self.scene)

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)  # the table, the robot, StackCube's draws
        with torch.device(self.device):
            b = len(env_idx)
            half = float(self.cube_half_size[2])
            a = _place_cube_and_box(self.cubeA, self.obstacle, b, half)
            cube_b = a.clone()
            cube_b[:, 0] += _uniform(b, STACK_B_OFFSET_X)
            cube_b[:, 1] += _uniform(b, STACK_B_OFFSET_Y)
            yaw = randomization.random_quaternions(b, lock_x=True, lock_y=True, lock_z=False)
            self.cubeB.set_pose(Pose.create_from_pq(cube_b, yaw))


def route_of(tcp: np.ndarray, cube: np.ndarray, grasp: np.ndarray | None = None) -> dict:
    """Which side of the box an episode's gripper passes, from its TCP and cube positions.

    ``tcp`` and ``cube`` are ``[T, 3]`` positions over an episode of either obstacle task; the
    box stands :data:`OBSTACLE_OFFSET` in front of the cube's start (``+x``). The gripper has
    passed it when the TCP is behind the box's back face (towards the cube); the side is the
    sign of the TCP's ``y`` relative to the box then (``left``: ``+y``), ``blocked`` when it
    never gets past. ``closest_cm`` is the TCP's closest approach to the box's centre line in
    ``y`` while level with the box. ``switches`` counts how often, before it has passed, the
    gripper crosses from one side of that line to the other (sides read only more than 2 cm
    out; the gripper starts up to 3 cm to either side, so one crossing is often just the way
    out). ``lift_cm`` is the cube's highest rise above its start; ``grasped`` whether the grasp
    flag ``grasp`` (``[T]``, booleans) rises after the reset (it can read true there), or,
    without a flag, whether the cube was lifted at least 1 cm.

    Examples:
        >>> tcp = np.array([[0.0, 0.0, 0.16], [-0.08, 0.16, 0.15], [-0.15, 0.16, 0.1]])
        >>> cube = np.tile([-0.17, 0.0, 0.02], (3, 1))     # the box's centre at x = -0.08
        >>> got = route_of(tcp, cube)
        >>> got["route"], got["passed_step"], got["closest_cm"], got["grasped"]
        ('left', 2, 16.0, 0)
        >>> front = np.array([[0.0, 0.0, 0.1], [-0.03, 0.0, 0.1], [-0.06, 0.0, 0.1]])
        >>> route_of(front, cube)["route"]                  # pressed against the box's face
        'blocked'
    """
    cube0 = cube[0]
    box_x, box_y = cube0[0] + OBSTACLE_OFFSET, cube0[1]
    behind = np.nonzero(tcp[:, 0] < box_x - OBSTACLE_HALF_SIZE[0])[0]
    level = np.abs(tcp[:, 0] - box_x) <= OBSTACLE_HALF_SIZE[0] + 0.03
    closest = float(np.abs(tcp[level, 1] - box_y).min()) if level.any() else float("nan")
    lift = float(cube[:, 2].max() - cube0[2])
    if grasp is None:
        grasped = lift >= 0.01
    else:
        grasp = np.asarray(grasp, dtype=bool)
        grasped = bool((grasp[1:] & ~grasp[:-1]).any())
    outcome = dict(grasped=int(grasped), lift_cm=round(100 * lift, 1))
    t = int(behind[0]) if len(behind) else len(tcp)
    offset = tcp[:t, 1] - box_y
    sides = np.sign(offset[np.abs(offset) > 0.02])
    outcome["switches"] = int((sides[1:] != sides[:-1]).sum())
    if len(behind) == 0:
        return dict(route="blocked", closest_cm=round(100 * closest, 1), **outcome)
    return dict(
        route="left" if tcp[t, 1] > box_y else "right",
        passed_step=t,
        closest_cm=round(100 * closest, 1),
        **outcome,
    )
