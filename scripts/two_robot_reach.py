"""How far each arm of TwoRobotStackCube reaches towards the other (issue 13, bimanual demos).

The task's target region lies at y = -0.1 (the left arm's side), the green cube starts near the
right arm (y ~ 0.15) and the blue cube near the left arm (y ~ -0.15). A scripted expert needs a
place both arms reach to hand the green cube over. This drives each arm's TCP (top-down gripper,
``pd_ee_delta_pos``; and ``pd_ee_delta_pose`` with a pitched hand) towards the other arm's side
at a few heights for 80 control steps and prints where it stops.

Usage::

    nice .venv/bin/python scripts/two_robot_reach.py
"""

from __future__ import annotations

import gymnasium as gym
import mani_skill.envs  # noqa: F401 - registers the envs
import numpy as np
import torch
from transforms3d.quaternions import quat2mat


def reach(mode: str, arm: int, z: float, pitch: float, seed: int = 0) -> np.ndarray:
    env = gym.make(
        "TwoRobotStackCube-v1",
        obs_mode="state",
        control_mode=mode,
        sim_backend="physx_cpu",
        robot_uids=("panda_wristcam", "panda_wristcam"),
        max_episode_steps=10_000,
    )
    u = env.unwrapped
    env.reset(seed=seed)
    agent = u.agent.agents[arm]
    uids = list(u.agent.agents_dict)
    rotation = quat2mat(agent.robot.pose.q[0].numpy().astype(np.float64))
    goal_y = 0.2 if arm == 0 else -0.2  # the other arm's side
    for t in range(80):
        tcp = agent.tcp.pose.p[0].numpy()
        d = np.clip(rotation.T @ (np.r_[tcp[0], goal_y, z] - tcp) / 0.1 * 1.5, -1, 1)
        if mode.endswith("pose"):
            rot = [0.0, pitch if t < 8 else 0.0, 0.0]
            a = np.r_[d, rot, 1.0]
        else:
            a = np.r_[d, 1.0]
        still = np.zeros_like(a)
        still[-1] = 1.0
        acts = [still, still]
        acts[arm] = a
        env.step({uid: x.astype(np.float32) for uid, x in zip(uids, acts, strict=True)})
    out = agent.tcp.pose.p[0].numpy().copy()
    env.close()
    return out


def main() -> None:
    torch.set_num_threads(1)
    print("| arm | control mode | hand pitch command | height asked | TCP stops at (x, y, z) |")
    print("|---|---|---|---|---|")
    for arm, name in ((0, "left"), (1, "right")):
        for mode, pitches in (("pd_ee_delta_pos", (0.0,)), ("pd_ee_delta_pose", (0.3, -0.3))):
            for pitch in pitches:
                for z in (0.03, 0.08):
                    p = reach(mode, arm, z, pitch)
                    shown = "-" if mode == "pd_ee_delta_pos" else f"{pitch:+.1f}"
                    print(f"| {name} | {mode} | {shown} | {z} | {tuple(np.round(p, 3))} |")


if __name__ == "__main__":
    main()
