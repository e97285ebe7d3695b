"""Where do StackCube episodes fail? The phase each episode ends in (issue 9 diagnostics).

Runs a checkpoint in closed loop with the privileged state on (validation seeds 5000+, the
evaluation env's settings) and classifies every episode by its last state:

- ``success``: ManiSkill's success at some step;
- ``stuck_holding``: cube A rests on cube B (xy within 0.033 m, height 0.04 +/- 0.005 m above it)
  but is still grasped at the end: the release never came;
- ``dropped_or_misplaced``: cube A was grasped and lifted at some point but does not end on B;
- ``never_grasped``.

It also records the gripper command of the first and the last step of the chunk the policy
would execute from the final state (for ``stuck_holding`` episodes: its plan for the release),
how far cube A's centre ends from cube B's in the table plane (``a_off_b_mm``; the
motion planner's demos release at 3.8 mm, median of 100; at most 1 cm), and where cube A was at
its first release after a lift (``release_off_b_mm`` in the plane, ``release_height_mm`` above
its stacked place; empty when it was never let go).

Usage::

    .venv/bin/python scripts/stack_failures.py RUN_DIR[:K,M] ... --episodes 20 --out CSV
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

import torch

STACKED = 0.04  # cube A's centre above cube B's when stacked (two 0.02 m half sizes)


def classify(policy_dir: str, budget: tuple[int, int] | None, seeds: list[int]) -> list[dict]:
    from torchrl.envs import Compose, InitTracker, TransformedEnv
    from torchrl.envs.utils import step_mdp

    from mpcot_rl.envs import ManiSkillEnv, get_task
    from mpcot_rl.evaluation import EpisodeSeeds, _checkpoint_control_mode, history_transform
    from mpcot_rl.policy import load_policy

    policy = load_policy(policy_dir, budget=budget)
    budget = (policy.reasoner.depth, policy.reasoner.width)
    needs = policy.config.observation_needs()
    actor = policy.as_chunked_actor()
    horizon = get_task("StackCube").eval_horizon
    control_mode = _checkpoint_control_mode(Path(policy_dir))  # e.g. pd_joint_pos; None: default
    rows = []
    for seed in seeds:
        base = ManiSkillEnv(
            "StackCube",
            control_mode=control_mode,
            terminate_on_success=False,
            reconfiguration_freq=1,
            privileged=True,
        )
        transforms = [EpisodeSeeds([seed]), InitTracker()]
        if needs.state_history:
            transforms.append(history_transform())
        env = TransformedEnv(base, Compose(*transforms))
        td = env.reset()
        success = lifted = False
        release = None  # (xy offset from B, height above its stacked place) at the first release
        held = False
        with torch.no_grad():
            for _ in range(horizon):
                td = actor(td)
                td = env.step(td)
                nxt = td["next"]
                obj = nxt["privileged", "obj_pose"][:3]
                grasped = bool(nxt["privileged", "is_grasped"].any())
                lifted |= grasped and float(obj[2]) > 0.05
                if held and not grasped and lifted and release is None:
                    goal = nxt["privileged", "goal_pose"][:3]
                    release = (
                        float(torch.norm(obj[:2] - goal[:2])),
                        float(obj[2] - goal[2]) - STACKED,
                    )
                held = grasped
                success |= bool(nxt["success"].any())
                td = step_mdp(td)
            # the plan at the last state: the chunk the policy would execute next
            grip = policy(td.unsqueeze(0).clone())["vla_action", "chunk"][0, :, -1]
        env.close()
        obj, goal = td["privileged", "obj_pose"][:3], td["privileged", "goal_pose"][:3]
        off_b = float(torch.norm(obj[:2] - goal[:2]))  # A's centre from B's, table plane
        on_b = off_b <= 0.033 and abs(float(obj[2] - goal[2]) - STACKED) <= 0.005
        if success:
            phase = "success"
        elif on_b and grasped:
            phase = "stuck_holding"
        elif lifted:
            phase = "dropped_or_misplaced"
        else:
            phase = "never_grasped"
        rows.append(
            {
                "checkpoint": policy_dir,
                "K": budget[0],
                "M": budget[1],
                "seed": seed,
                "phase": phase,
                "grip_first": round(float(grip[0]), 3),
                "grip_last": round(float(grip[-1]), 3),
                "a_off_b_mm": round(1000 * off_b, 1),
                "release_off_b_mm": None if release is None else round(1000 * release[0], 1),
                "release_height_mm": None if release is None else round(1000 * release[1], 1),
            }
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="POLICY_DIR[:K,M] (default budget: the checkpoint's)")
    ap.add_argument("--episodes", type=int, default=20)
    ap.add_argument("--out", default=None)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from mpcot_rl.seeds import episode_seeds

    seeds = episode_seeds(args.episodes, split="validation")
    rows = []
    for item in args.runs:
        path, _, spec = item.partition(":")
        k, m = (int(x) for x in spec.split(",")) if spec else (None, None)
        got = classify(path, (k, m) if spec else None, seeds)
        counts = {
            p: sum(r["phase"] == p for r in got)
            for p in ("success", "stuck_holding", "dropped_or_misplaced", "never_grasped")
        }
        print(item, counts, flush=True)
        rows += got
    if args.out:
        Path(args.out).parent.mkdir(parents=True, exist_ok=True)
        with open(args.out, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
