"""Scripted two-arm experts for ManiSkill's TwoRobotPickCube and TwoRobotStackCube.

In both tasks each object starts in one arm's reach only and must end in the other's, and the two
reaches do not meet on the table (each Panda's top-down TCP gets to within about 3 cm of the
midline, see ``scripts/two_robot_reach.py``), so an object cannot change hands gripper to
gripper. It can be pushed: an arm closes its fingers, lowers them behind the cube and sweeps it
towards the other arm, and the cube slides on past the midline.

- **TwoRobotPickCube**: the left arm sweeps the red cube over at full speed (ManiSkill's dense
  reward has the same first stage: "push the cube past y = 0.05"); the right arm waits above the
  table, picks the cube where it stopped and brings it to the goal while the left arm goes home.
- **TwoRobotStackCube**: the left arm first picks the blue cube up and holds it clear of the
  table; the right arm then sweeps the green cube, at a speed that makes it stop on the red and
  white target (``STACK_PUSH_GAIN``; 15 of 16 seeds land within the target's 6 cm in a probe),
  and goes home; the left arm sets the blue cube on the green one and lets go.

ManiSkill ships no motion-planning solution for either task. The experts act in a private
``pd_ee_delta_pos`` copy of the env (each arm's TCP driven towards a waypoint, the hand kept
pointing down by ManiSkill's IK) and log, at every step, the joint targets that IK sent to each
arm's drives; replayed as ``pd_joint_pos`` actions (2 x (7 + 1)-D absolute joint targets, the
tasks' registered control mode) in the caller's env they give the same episode.
:data:`mpcot_rl.collectors.expert.PROJECT_SOLUTIONS` registers them, so ``mpcot demos --task
TwoRobotPickCube`` (or ``TwoRobotStackCube``) records them like any planned task.

Example:
    >>> from mpcot_rl.collectors.bimanual_expert import PUSH_UNTIL_Y, PUSH_GAIN, STACK_PUSH_GAIN
    >>> PUSH_UNTIL_Y < 0 < STACK_PUSH_GAIN < PUSH_GAIN
    True
"""

from __future__ import annotations

import logging
from typing import Any

import gymnasium as gym
import numpy as np
import torch
from transforms3d.quaternions import quat2mat

logger = logging.getLogger(__name__)

__all__ = [
    "HOLD_STEPS",
    "PUSH_GAIN",
    "PUSH_UNTIL_Y",
    "STACK_PUSH_GAIN",
    "STACK_PUSH_UNTIL_Y",
    "solve_two_robot_pick_cube",
    "solve_two_robot_stack_cube",
]

PUSH_UNTIL_Y = -0.06
"""TwoRobotPickCube: the left TCP's y (m, world frame) where the push stops; the cube slides on."""
PUSH_GAIN = 3.0
"""Gain of the push on the TCP's error (x 0.1 m per normalised action): full speed."""
STACK_PUSH_UNTIL_Y = 0.08
"""TwoRobotStackCube: the right TCP's y where its push stops (the cube slides to the target)."""
STACK_PUSH_GAIN = 1.5
"""TwoRobotStackCube's push gain: half of full speed, so that the green cube stops on the
target (y = -0.1) rather than past it."""
HOLD_STEPS = 10
"""Steps the expert keeps the episode solved after the first success, so that the demos show
staying there (ManiSkill's success also asks for a static right arm, or for released cubes)."""
_LOW_Z = 0.025  # the pushing fingers' height: below the cube's centre (0.02 m half size + 5 mm)
_MAX_STEPS = 100  # both tasks' registered episode length


def _up(height: float) -> np.ndarray:
    """A world-frame offset of ``height`` m straight up."""
    return np.array([0.0, 0.0, height])


class _Arms:
    """Both arms of a ``pd_ee_delta_pos`` twin of the caller's env, and the joint-target log."""

    def __init__(self, env: gym.Env, seed: int) -> None:
        twin = getattr(env, "_mpcot_ee_twin", None)
        if twin is None:  # built once per env: same task kwargs, another control mode
            spec = env.spec
            kwargs = {**spec.kwargs, "control_mode": "pd_ee_delta_pos"}
            twin = gym.make(spec.id, max_episode_steps=10 * _MAX_STEPS, **kwargs)
            env._mpcot_ee_twin = twin
        self.twin, self.u = twin, twin.unwrapped
        twin.reset(seed=seed)
        self.uids = list(self.u.agent.agents_dict)
        self.agents = (self.u.left_agent, self.u.right_agent)
        self.frames = [quat2mat(a.robot.pose.q[0].numpy().astype(np.float64)) for a in self.agents]
        self.joint_actions: list[np.ndarray] = []
        self.held = -1  # steps held solved since the first success (-1: not yet)

    def tcp(self, i: int) -> np.ndarray:
        return self.agents[i].tcp.pose.p[0].numpy().astype(np.float64)

    def command(self, i: int, target: np.ndarray, gain: float = 1.0) -> np.ndarray:
        # the normalised delta action moves the TCP by up to 0.1 m, in the arm's base frame
        return np.clip(self.frames[i].T @ (target - self.tcp(i)) / 0.1 * gain, -1.0, 1.0)

    def step(self, moves: tuple[np.ndarray, np.ndarray], grips: tuple[float, float]) -> bool:
        """One control step of both arms; True once the episode has been held solved."""
        action = {
            uid: np.r_[m, g].astype(np.float32)
            for uid, m, g in zip(self.uids, moves, grips, strict=True)
        }
        *_, info = self.twin.step(action)
        parts = []
        for agent, g in zip(self.agents, grips, strict=True):
            q = agent.controller.controllers["arm"]._target_qpos
            parts.append(np.r_[torch.as_tensor(q).reshape(-1).numpy(), g])
        self.joint_actions.append(np.concatenate(parts).astype(np.float32))
        self.success = bool(info["success"][0])
        if self.held >= 0 or self.success:
            self.held += 1
        return self.held > HOLD_STEPS

    def replay(self, env: gym.Env, seed: int) -> Any:
        """The logged joint targets replayed in ``env`` from ``seed``'s reset (or ``-1``)."""
        if self.held <= HOLD_STEPS or not self.success:
            return -1  # never solved within the episode, or not solved at the end of the hold
        env.reset(seed=seed)
        out = None
        for flat in self.joint_actions:
            parts = np.split(flat, 2)
            out = env.step({uid: part for uid, part in zip(self.uids, parts, strict=True)})
        return out


class _Pick:
    """One arm's top-down pick of a cube: above it, down to it, fingers closed for 5 steps.

    :meth:`step` gives the arm's move and gripper command; once :attr:`done`, the caller's next
    phase takes over in the same control step (as each scripted phase does).
    """

    def __init__(self, arms: _Arms, arm: int) -> None:
        self.arms, self.arm, self.phase, self.closed_for = arms, arm, "above", 0

    @property
    def done(self) -> bool:
        return self.phase == "done"

    def step(self, cube: np.ndarray) -> tuple[np.ndarray, float]:
        arms, i = self.arms, self.arm
        if self.phase == "above":
            move = arms.command(i, cube + _up(0.06))
            if np.linalg.norm(arms.tcp(i)[:2] - cube[:2]) < 0.01:
                self.phase = "descend"
        if self.phase == "descend":
            move = arms.command(i, cube)
            if np.linalg.norm(arms.tcp(i) - cube) < 0.01:
                self.phase = "close"
        if self.phase == "close":
            self.closed_for += 1
            if self.closed_for >= 5:
                self.phase = "done"
            return np.zeros(3), -1.0
        return move, 1.0


def _check_mode(task: str, mode: int) -> None:
    if mode != 0:
        raise ValueError(f"{task} has one mode; mode must be 0, got {mode}")


def solve_two_robot_pick_cube(env: gym.Env, seed: int, *, mode: int = 0) -> Any:
    """Runs the scripted TwoRobotPickCube pair for ``seed``, replays its joint targets in ``env``.

    Args:
        env: a TwoRobotPickCube env in ``pd_joint_pos`` (gymnasium API; its actions may be
            logged by a wrapper, as :class:`mpcot_rl.collectors.expert.ExpertEpisodeMaker`
            does).
        seed: the episode's seed.
        mode: must be 0 (the task has one way to be solved here).

    Returns:
        The last ``env.step`` result of the replay (its ``info["success"]`` says whether the
        episode is solved), or ``-1`` if the scripted arms did not solve it and then hold it
        solved for ``HOLD_STEPS`` more steps within the task's 100 control steps.
    """
    _check_mode("TwoRobotPickCube", mode)
    arms = _Arms(env, seed)
    u = arms.u
    home_left = arms.tcp(0)
    goal = u.goal_site.pose.p[0].numpy().astype(np.float64)
    hover_right = np.array([0.0, 0.2, 0.15])

    def cube() -> np.ndarray:
        return u.cube.pose.p[0].numpy().astype(np.float64)

    left, right, pick = "approach", "wait", _Pick(arms, 1)
    behind = np.r_[cube()[:2] + np.array([0.0, -0.06]), _LOW_Z]
    last_cube = cube()
    for _ in range(_MAX_STEPS):
        c = cube()
        moving = np.linalg.norm(c - last_cube) > 1e-3
        last_cube = c
        # the left arm: behind the cube, down, the push, home
        if left == "approach":
            above = behind + _up(0.05)
            a_left = arms.command(0, above)
            if np.linalg.norm(arms.tcp(0)[:2] - above[:2]) < 0.01:
                left = "lower"
        if left == "lower":
            a_left = arms.command(0, behind)
            if abs(arms.tcp(0)[2] - _LOW_Z) < 0.008:
                left = "push"
        if left == "push":
            t = arms.tcp(0)
            a_left = arms.command(0, np.array([c[0], t[1] + 0.1, _LOW_Z]), PUSH_GAIN)
            if t[1] >= PUSH_UNTIL_Y:
                left = "home"
        if left == "home":
            a_left = arms.command(0, home_left)
        # the right arm: wait above the table, pick the cube where it stopped, carry it
        grip_right = 1.0
        if right == "wait":
            a_right = arms.command(1, hover_right)
            if left == "home" and not moving:
                right = "pick"
        if right == "pick":
            a_right, grip_right = pick.step(c)
            if pick.done:
                right = "carry"
        if right == "carry":
            a_right, grip_right = arms.command(1, goal), -1.0
            if np.linalg.norm(cube() - goal) < 0.01:
                right = "hold"
        if right == "hold":
            a_right, grip_right = arms.command(1, goal, 0.5), -1.0
        if arms.step((a_left, a_right), (-1.0, grip_right)):  # the left fingers stay closed
            break
    return arms.replay(env, seed)


def solve_two_robot_stack_cube(env: gym.Env, seed: int, *, mode: int = 0) -> Any:
    """Runs the scripted TwoRobotStackCube pair for ``seed``, replays its joint targets in ``env``.

    Args:
        env: a TwoRobotStackCube env in ``pd_joint_pos`` (gymnasium API; its actions may be
            logged by a wrapper, as :class:`mpcot_rl.collectors.expert.ExpertEpisodeMaker`
            does).
        seed: the episode's seed.
        mode: must be 0 (the task has one way to be solved here).

    Returns:
        The last ``env.step`` result of the replay (its ``info["success"]`` says whether the
        episode is solved), or ``-1`` if the scripted arms did not solve it and then hold it
        solved for ``HOLD_STEPS`` more steps within the task's 100 control steps.
    """
    _check_mode("TwoRobotStackCube", mode)
    arms = _Arms(env, seed)
    u = arms.u
    home_right = np.array([0.0, 0.4, 0.15])

    def pos(actor: Any) -> np.ndarray:
        return actor.pose.p[0].numpy().astype(np.float64)

    target = pos(u.goal_region)
    b0 = pos(u.cubeB)
    towards = (target[:2] - b0[:2]) / np.linalg.norm(target[:2] - b0[:2])
    behind = np.r_[b0[:2] - 0.06 * towards, _LOW_Z]
    left, right, pick, opened_for = "pick", "approach", _Pick(arms, 0), 0
    last_b = b0
    for _ in range(_MAX_STEPS):
        a, b = pos(u.cubeA), pos(u.cubeB)
        moving = np.linalg.norm(b - last_b) > 1e-3
        last_b = b
        # the left arm: pick the blue cube, hold it up, set it on the green one, let go
        grip_left = 1.0
        if left == "pick":
            a_left, grip_left = pick.step(a)
            if pick.done:
                left = "lift"
        if left == "lift":
            a_left, grip_left = arms.command(0, np.r_[a[:2], 0.15]), -1.0
            if right == "home" and not moving:
                left = "over"
        # the held cube sits off the TCP by the grasp: move the cube, not the TCP, over the other
        offset = arms.tcp(0) - a
        if left == "over":
            a_left, grip_left = arms.command(0, np.r_[b[:2], 0.15] + offset), -1.0
            if np.linalg.norm(a[:2] - b[:2]) < 0.006:
                left = "lower"
        if left == "lower":
            a_left, grip_left = arms.command(0, b + _up(0.045) + offset), -1.0
            if abs(a[2] - b[2] - 0.045) < 0.004:
                left = "release"
        if left == "release":
            a_left = np.zeros(3)
            opened_for += 1
            if opened_for >= 4:
                left = "away"
        if left == "away":
            a_left = arms.command(0, np.r_[arms.tcp(0)[:2], 0.2])
        # the right arm: behind the green cube, down, a half-speed push, home
        if right == "approach":
            above = behind + _up(0.05)
            a_right = arms.command(1, above)
            if np.linalg.norm(arms.tcp(1)[:2] - above[:2]) < 0.01 and left == "lift":
                right = "lower"
        if right == "lower":
            a_right = arms.command(1, behind)
            if abs(arms.tcp(1)[2] - _LOW_Z) < 0.008:
                right = "push"
        if right == "push":
            t = arms.tcp(1)
            a_right = arms.command(1, np.r_[t[:2] + 0.1 * towards, _LOW_Z], STACK_PUSH_GAIN)
            if t[1] <= STACK_PUSH_UNTIL_Y:
                right = "home"
        if right == "home":
            a_right = arms.command(1, home_right)
        if arms.step((a_left, a_right), (grip_left, -1.0)):  # the right fingers stay closed
            break
    return arms.replay(env, seed)
