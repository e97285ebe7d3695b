"""PickCube with a fixed obstacle in the way: two equally good routes whose average fails.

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

Importing this module registers the env with ManiSkill (``mani_skill.utils.registration``):
:class:`mpcot_rl.envs.ManiSkillEnv` and the expert import it before they build an env.

Examples:
    >>> from mpcot_rl.envs.tasks import get_task
    >>> get_task("PickCubeObstacle").env_id
    'PickCubeObstacle-v1'
    >>> OBSTACLE_HALF_SIZE, OBSTACLE_OFFSET
    ((0.015, 0.04, 0.08), 0.09)
"""

from __future__ import annotations

import sapien
import torch
from mani_skill.envs.tasks.tabletop.pick_cube import PickCubeEnv
from mani_skill.utils.building import actors
from mani_skill.utils.registration import register_env
from mani_skill.utils.structs.pose import Pose

__all__ = [
    "CUBE_X_RANGE",
    "CUBE_Y_RANGE",
    "OBSTACLE_HALF_SIZE",
    "OBSTACLE_OFFSET",
    "PickCubeObstacleEnv",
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


@register_env("PickCubeObstacle-v1", max_episode_steps=200)
class PickCubeObstacleEnv(PickCubeEnv):
    """PickCube with a box between the gripper's start and the cube (module docstring)."""

    def _load_scene(self, options: dict) -> None:
        super()._load_scene(options)
        self.obstacle = actors.build_box(
            self.scene,
            half_sizes=list(OBSTACLE_HALF_SIZE),
            color=[0.3, 0.3, 0.8, 1.0],
            name="obstacle",
            body_type="kinematic",
            initial_pose=sapien.Pose(p=[0.3, 0.3, OBSTACLE_HALF_SIZE[2]]),
        )

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        super()._initialize_episode(env_idx, options)  # robot, and PickCube's draws
        with torch.device(self.device):
            b = len(env_idx)
            cube = torch.zeros((b, 3))
            for axis, (lo, hi) in enumerate((CUBE_X_RANGE, CUBE_Y_RANGE)):
                cube[:, axis] = lo + torch.rand(b) * (hi - lo)
            cube[:, 2] = self.cube_half_size
            upright = torch.tensor([[1.0, 0.0, 0.0, 0.0]]).expand(b, 4)
            self.cube.set_pose(Pose.create_from_pq(cube, upright))
            goal = cube.clone()
            goal[:, :2] += (torch.rand((b, 2)) * 2 - 1) * GOAL_XY_HALF_RANGE
            lo, hi = GOAL_HEIGHT
            goal[:, 2] = self.cube_half_size + lo + torch.rand(b) * (hi - lo)
            self.goal_site.set_pose(Pose.create_from_pq(goal))
            box = cube.clone()
            box[:, 0] += OBSTACLE_OFFSET
            box[:, 2] = OBSTACLE_HALF_SIZE[2]
            self.obstacle.set_pose(Pose.create_from_pq(box))
