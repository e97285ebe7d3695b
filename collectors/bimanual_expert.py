"""A scripted two-arm expert for ManiSkill's TwoRobotPickCube: the left arm pushes, the right picks.

TwoRobotPickCube puts the red cube in the left arm's reach only and the goal in the right arm's
reach only; the two reaches do not meet on the table (each Panda's top-down TCP gets to within
about 3 cm of the midline, see ``scripts/two_robot_reach.py``), so the cube cannot be handed from
gripper to gripper. It can be pushed: the left arm closes its fingers, lowers them behind the
cube and sweeps it towards the right arm at full speed, and the cube slides on past the midline
(ManiSkill's task gives the same first stage in its dense reward: "push the cube past
y = 0.05"). The right arm waits above the table, then picks the cube where it stopped and
carries it to the goal while the left arm goes home.

ManiSkill ships no motion-planning solution for the task. The expert acts in a private
``pd_ee_delta_pos`` copy of the env (each arm's TCP driven towards a waypoint, the hand kept
pointing down by ManiSkill's IK) and logs, at every step, the joint targets that IK sent to each
arm's drives; replayed as ``pd_joint_pos`` actions (2 x (7 + 1)-D absolute joint targets, the
task's registered control mode) in the caller's env they give the same episode.
:data:`mpcot_rl.collectors.expert.PROJECT_SOLUTIONS` registers it, so ``mpcot demos --task
TwoRobotPickCube`` records it like any planned task.

Example:
    >>> from mpcot_rl.collectors.bimanual_expert import PUSH_UNTIL_Y, PUSH_GAIN
    >>> PUSH_UNTIL_Y < 0 < PUSH_GAIN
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

__all__ = ["HOLD_STEPS", "PUSH_GAIN", "PUSH_UNTIL_Y", "solve_two_robot_pick_cube"]

PUSH_UNTIL_Y = -0.06
"""The left TCP's y (m, world frame) where the push stops; the cube slides on from there."""
PUSH_GAIN = 3.0
"""Gain of the push on the TCP's y error (x 0.1 m per normalised action): full speed."""
HOLD_STEPS = 10
"""Steps the expert keeps holding the cube at the goal after the first success, so that the
demos show staying there (ManiSkill's success also asks for a static right arm)."""
_LOW_Z = 0.025  # the pushing fingers' height: below the cube's centre (0.02 m half size + 5 mm)
_MAX_STEPS = 100  # TwoRobotPickCube's registered episode length


def _ee_env(env: gym.Env) -> gym.Env:
    """A ``pd_ee_delta_pos`` twin of ``env`` (same task kwargs), built once per env."""
    twin = getattr(env, "_mpcot_ee_twin", None)
    if twin is None:
        spec = env.spec
        kwargs = {**spec.kwargs, "control_mode": "pd_ee_delta_pos"}
        twin = gym.make(spec.id, max_episode_steps=10 * _MAX_STEPS, **kwargs)
        env._mpcot_ee_twin = twin
    return twin


def solve_two_robot_pick_cube(env: gym.Env, seed: int, *, mode: int = 0) -> Any:
    """Runs the scripted expert for ``seed`` and replays its joint targets in ``env``.

    Args:
        env: a TwoRobotPickCube env in ``pd_joint_pos`` (gymnasium API; its actions may be logged
            by a wrapper, as :class:`mpcot_rl.collectors.expert.ExpertEpisodeMaker` does).
        seed: the episode's seed.
        mode: must be 0 (the task has one way to be solved here).

    Returns:
        The last ``env.step`` result of the replay (its ``info["success"]`` says whether the
        episode is solved), or ``-1`` if the scripted arms did not solve it and then hold it
        solved for ``HOLD_STEPS`` more steps within the task's 100 control steps.
    """
    if mode != 0:
        raise ValueError(f"TwoRobotPickCube has one mode; mode must be 0, got {mode}")
    twin = _ee_env(env)
    u = twin.unwrapped
    twin.reset(seed=seed)
    uids = list(u.agent.agents_dict)
    arms = (u.left_agent, u.right_agent)
    frames = [quat2mat(a.robot.pose.q[0].numpy().astype(np.float64)) for a in arms]
    home_left = arms[0].tcp.pose.p[0].numpy().copy()
    goal = u.goal_site.pose.p[0].numpy().astype(np.float64)
    hover_right = np.array([0.0, 0.2, 0.15])

    def tcp(i: int) -> np.ndarray:
        return arms[i].tcp.pose.p[0].numpy().astype(np.float64)

    def cube() -> np.ndarray:
        return u.cube.pose.p[0].numpy().astype(np.float64)

    def command(i: int, target: np.ndarray, gain: float = 1.0) -> np.ndarray:
        # the normalised delta action moves the TCP by up to 0.1 m, in the arm's base frame
        return np.clip(frames[i].T @ (target - tcp(i)) / 0.1 * gain, -1.0, 1.0)

    left, right, closed_for = "approach", "wait", 0
    behind = cube() + np.array([0.0, -0.06, 0.0])
    behind[2] = _LOW_Z
    joint_actions: list[np.ndarray] = []
    last_cube = cube()
    held = -1  # steps held since the first success (-1: not yet)
    for _ in range(_MAX_STEPS):
        c = cube()
        moving = np.linalg.norm(c - last_cube) > 1e-3
        last_cube = c
        # the left arm: behind the cube, down, the push, home
        if left == "approach":
            above = behind + np.array([0.0, 0.0, 0.05])
            a_left = command(0, above)
            if np.linalg.norm(tcp(0)[:2] - above[:2]) < 0.01:
                left = "lower"
        if left == "lower":
            a_left = command(0, behind)
            if abs(tcp(0)[2] - _LOW_Z) < 0.008:
                left = "push"
        if left == "push":
            t = tcp(0)
            a_left = command(0, np.array([c[0], t[1] + 0.1, _LOW_Z]), PUSH_GAIN)
            if t[1] >= PUSH_UNTIL_Y:
                left = "home"
        if left == "home":
            a_left = command(0, home_left)
        # the right arm: wait above the table, pick the cube where it stopped, carry it
        grip_right = 1.0
        if right == "wait":
            a_right = command(1, hover_right)
            if left == "home" and not moving:
                right = "above"
        if right == "above":
            a_right = command(1, c + np.array([0.0, 0.0, 0.06]))
            if np.linalg.norm(tcp(1)[:2] - c[:2]) < 0.01:
                right = "descend"
        if right == "descend":
            a_right = command(1, c)
            if np.linalg.norm(tcp(1) - c) < 0.01:
                right = "close"
        if right == "close":
            a_right, grip_right = np.zeros(3), -1.0
            closed_for += 1
            if closed_for >= 5:
                right = "carry"
        if right == "carry":
            a_right, grip_right = command(1, goal), -1.0
            if np.linalg.norm(cube() - goal) < 0.01:
                right = "hold"
        if right == "hold":
            a_right, grip_right = command(1, goal, 0.5), -1.0
        action = {
            uids[0]: np.r_[a_left, -1.0].astype(np.float32),  # the left fingers stay closed
            uids[1]: np.r_[a_right, grip_right].astype(np.float32),
        }
        *_, info = twin.step(action)
        joint_actions.append(_joint_targets(u, grip=(-1.0, grip_right)))
        if held >= 0 or bool(info["success"][0]):
            held += 1
            if held > HOLD_STEPS:
                break
    if held <= HOLD_STEPS or not bool(info["success"][0]):
        return -1  # never solved within the episode, or not solved at the end of the hold
    env.reset(seed=seed)
    out = None
    for flat in joint_actions:
        out = env.step({uid: part for uid, part in zip(uids, np.split(flat, 2), strict=True)})
    return out


def _joint_targets(u: Any, grip: tuple[float, float]) -> np.ndarray:
    """Both arms' current drive targets as one flat ``pd_joint_pos`` action (2 x (7 + 1))."""
    parts = []
    for agent, g in zip((u.left_agent, u.right_agent), grip, strict=True):
        q = agent.controller.controllers["arm"]._target_qpos
        parts.append(np.r_[torch.as_tensor(q).reshape(-1).numpy(), g])
    return np.concatenate(parts).astype(np.float32)
