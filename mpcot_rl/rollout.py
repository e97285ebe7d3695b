"""``mpcot rollout``: one headless episode of the scripted expert, a random policy or a checkpoint.

Prints the episode's success and writes an image strip (PNG, evenly spaced frames of ManiSkill's
render camera) and, with ``--video``, an MP4 of every frame. Checkpoints act with chunked
execution (predict H, execute H) through TorchRL's ``MultiStepActorWrapper``.

Example:
    >>> from mpcot_rl.rollout import image_strip
    >>> import torch
    >>> frames = torch.zeros(10, 32, 48, 3, dtype=torch.uint8)
    >>> image_strip(frames, num=4).shape
    torch.Size([32, 192, 3])
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path
from typing import Any

import torch

logger = logging.getLogger(__name__)


def image_strip(frames: torch.Tensor, *, num: int = 6) -> torch.Tensor:
    """``num`` evenly spaced frames of ``[T, H, W, 3]`` side by side: ``[H, num * W, 3]``."""
    if frames.ndim != 4 or frames.shape[-1] != 3:
        raise ValueError(f"frames must be [T, H, W, 3], got {tuple(frames.shape)}")
    idx = torch.linspace(0, frames.shape[0] - 1, min(num, frames.shape[0])).round().long()
    return torch.cat(list(frames[idx]), dim=1)


def _expert_actions(task: str, seed: int) -> torch.Tensor:
    from mpcot_rl.collectors.expert import ExpertEpisodeMaker
    from mpcot_rl.envs import get_task

    maker = ExpertEpisodeMaker(
        task, control_mode=get_task(task).default_control_mode, obs_mode="state"
    )
    try:
        joint, reason, message = maker.plan(seed)
        if joint is None:
            raise RuntimeError(f"the motion planner failed on seed {seed}: {reason} {message}")
        actions = maker.convert(seed, joint)
        if actions is None:
            raise RuntimeError(f"converting the plan of seed {seed} failed")
        return torch.as_tensor(actions, dtype=torch.float32)
    finally:
        maker.close()


def rollout(
    task: str,
    policy: str,
    *,
    seed: int = 10_000,
    max_steps: int | None = None,
    render_size: int = 256,
) -> dict[str, Any]:
    """Runs one episode and returns ``{"success_once", "success_at_end", "steps", "frames"}``.

    Args:
        task: registry task name.
        policy: ``"expert"``, ``"random"`` or a checkpoint folder.
        seed: reset seed (evaluation seeds start at 10_000).
        max_steps: episode length (default: the task's evaluation horizon).
        render_size: side of the rendered frames.
    """
    from mpcot_rl.envs import ManiSkillEnv, TransformedManiSkillEnv, get_task

    spec = get_task(task)
    actor = None
    actions = None
    obs_mode, history = "state", False
    if policy == "expert":
        actions = _expert_actions(spec.name, seed)
    elif policy != "random":
        from mpcot_rl.evaluation import load_policy

        loaded = load_policy(policy)
        needs = loaded.config.observation_needs()
        obs_mode, history = needs.obs_mode, needs.state_history
        actor = loaded.as_chunked_actor()
    env = ManiSkillEnv(
        spec.name,
        obs_mode=obs_mode,
        max_episode_steps=max_steps,
        render_size=render_size,
        terminate_on_success=False,
        privileged=False,
    )
    from torchrl.envs import Compose, InitTracker
    from torchrl.envs.utils import step_mdp

    from mpcot_rl.evaluation import history_transform

    transforms = [InitTracker()]
    if history:
        transforms.append(history_transform())
    env = TransformedManiSkillEnv(env, Compose(*transforms))
    frames, successes = [], []
    try:
        env.set_seed(seed)
        td = env.reset()
        frames.append(env.base_env.render())
        horizon = env.base_env.max_episode_steps
        for t in range(horizon):
            if actions is not None:
                if t >= actions.shape[0]:
                    break  # the expert's plan is over
                td["action"] = actions[t]
            elif actor is not None:
                td = actor(td)
            else:
                td["action"] = env.action_spec.rand()
            td = env.step(td)
            successes.append(bool(td["next", "success"].item()))
            frames.append(env.base_env.render())
            if bool(td["next", "done"].item()):
                break
            # carry the observation over and keep the chunk cache of the actor (as env.rollout)
            td = step_mdp(td, keep_other=True)
    finally:
        env.close()
    return {
        "success_once": any(successes),
        "success_at_end": bool(successes and successes[-1]),
        "steps": len(successes),
        "frames": torch.stack(frames),
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot rollout``."""
    parser.add_argument("--task", default="PickCube")
    parser.add_argument(
        "--policy", default="expert", help="'expert' (motion planner), 'random' or a checkpoint"
    )
    parser.add_argument("--seed", type=int, default=10_000)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--out", default="outputs/rollout.png", help="image strip (PNG)")
    parser.add_argument("--video", default=None, help="also write every frame as an MP4 here")
    parser.add_argument("--frames", type=int, default=6, help="frames in the strip")


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot rollout``."""
    import imageio.v2 as imageio

    result = rollout(args.task, args.policy, seed=args.seed, max_steps=args.max_steps)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    imageio.imwrite(out, image_strip(result["frames"], num=args.frames).numpy())
    if args.video:
        Path(args.video).parent.mkdir(parents=True, exist_ok=True)
        imageio.mimsave(args.video, list(result["frames"].numpy()), fps=20)
    print(
        f"{args.task} seed {args.seed} with {args.policy}: success_once={result['success_once']} "
        f"success_at_end={result['success_at_end']} after {result['steps']} steps; strip -> {out}"
    )
    return 0
