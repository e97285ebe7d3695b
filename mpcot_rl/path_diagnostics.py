"""Do the M paths differ, and does the scorer pick the right one? (issue 9, points 3 and 4)

Two measurements on a trained checkpoint, both per budget ``(K, M)``:

- :func:`demo_path_statistics`: on demonstration states, how far apart the refined paths are
  (:func:`~mpcot_rl.functional.path_spread`, :func:`~mpcot_rl.functional.refinement_similarity`),
  how different the actions they decode are (mean pairwise L1 between branch chunks in the
  policy's normalised units, beside the L1 of the aggregate to the expert), and how often the
  scorer's top path has the best return under the *training* rewards (the estimator the
  checkpoint was trained with, progress included when the demonstrations carry the privileged
  state). Everything is averaged over several inference code sets (``code_seeds``), so that the
  figures describe the mechanism rather than one lucky draw of codes.
- :func:`scorer_ground_truth_agreement`: in closed loop on validation seeds, at each control step
  every branch chunk is executed from the restored simulator state (the ground-truth evaluator)
  and the scorer's top path is compared with the branch that truly makes the most progress,
  against the chance level of a uniformly random pick (ties counted as agreement in both).

Example:
    >>> import torch
    >>> from mpcot_rl.path_diagnostics import branch_action_spread
    >>> chunks = torch.zeros(2, 3, 4, 2)  # [B, M, H, A]
    >>> chunks[:, 1] = 1.0
    >>> [round(x, 4) for x in branch_action_spread(chunks).tolist()]  # pairs: 1, 0, 1
    [0.6667, 0.6667]
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from mpcot_rl.functional import branch_action_spread

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CODE_SEEDS",
    "branch_action_spread",
    "demo_path_statistics",
    "scorer_ground_truth_agreement",
]

DEFAULT_CODE_SEEDS: tuple[int, ...] = (7, 11, 13, 17, 19)
"""Inference code seeds the diagnostics average over (7 is the deployed one)."""


def _run_config(run_dir: Path) -> Any:
    from omegaconf import OmegaConf

    cfg_file = Path(run_dir) / "config.yaml"
    if not cfg_file.is_file():
        raise ValueError(
            f"{cfg_file} not found: pass the training run folder (it holds config.yaml)"
        )
    return OmegaConf.load(cfg_file)


@torch.no_grad()
def demo_path_statistics(
    run_dir: str | Path,
    grid: Sequence[tuple[int, int]],
    *,
    policy_subdir: str = "policy",
    sequences: int = 128,
    code_seeds: Sequence[int] = DEFAULT_CODE_SEEDS,
    seed: int = 0,
) -> dict[tuple[int, int], dict[str, float]]:
    """Path diagnostics on demonstration sequences of a training run, per budget.

    Args:
        run_dir: a ``mpcot train`` output folder (its ``config.yaml`` names the data and the
            rewards; the policy is ``run_dir / policy_subdir``).
        grid: budgets to measure (the same states for every budget and code seed).
        policy_subdir: which exported policy to load.
        sequences: demonstration sequences (of the run's ``data.seq_len`` control steps).
        code_seeds: inference code seeds to average over.
        seed: sampling seed of the sequences (the validation episodes of the run).

    Returns:
        ``{(K, M): {"path_spread", "refinement_similarity", "branch_action_l1",
        "aggregate_l1", "path_consistency", "path_consistency_chance"}}``, each a mean over
        states and code seeds.
    """
    from mpcot_rl.collectors.storage import load_demos
    from mpcot_rl.evaluation import batch_path_statistics
    from mpcot_rl.policy import MPCoTPolicy
    from mpcot_rl.training import DemoSequences, build_loss, split_episodes

    run_dir = Path(run_dir)
    cfg = _run_config(run_dir)
    policy = MPCoTPolicy.from_pretrained(run_dir / policy_subdir).eval()
    storage, meta = load_demos(cfg.data.path)
    num = int(cfg.data.get("max_episodes") or meta.get("num_episodes"))
    train_eps, val_eps = split_episodes(num, float(cfg.data.val_fraction), int(cfg.seed))
    state = torch.get_rng_state()
    torch.manual_seed(seed)
    try:
        batch = DemoSequences(
            storage,
            seq_len=int(cfg.data.seq_len),
            stride=int(cfg.data.stride),
            horizon=policy.config.horizon,
            batch_size=sequences,
            episodes=val_eps or train_eps,
            instruction=meta.get("instruction"),
        ).sample()
    finally:
        torch.set_rng_state(state)
    estimator = build_loss(cfg, policy).estimator
    return batch_path_statistics(policy, batch, grid, estimator=estimator, code_seeds=code_seeds)


@torch.no_grad()
def scorer_ground_truth_agreement(
    policy_path: str | Path,
    task: str,
    budgets: Sequence[tuple[int, int]],
    *,
    episodes: int = 5,
    seed_start: int | None = None,
    max_control_steps: int | None = None,
) -> dict[tuple[int, int], dict[str, float]]:
    """Top-1 agreement of the scorer with the ground truth, in closed loop, per budget.

    For each budget the policy runs whole episodes on validation seeds (5000+ by default). At
    every control step each branch chunk is executed from the restored simulator state in a
    second env reset with the same seed (:class:`~mpcot_rl.progress.GroundTruthProgressEvaluator`:
    success -> 1, else ManiSkill's normalised dense reward after the chunk); the episode itself
    continues with the aggregated chunk.

    Returns:
        ``{(K, M): {"states", "top1_agreement", "chance", "best_progress", "picked_progress",
        "mean_progress", "progress_spread"}}``: agreement is the fraction of states whose
        top-scored path attains the best ground-truth progress (ties count), chance that of a
        uniformly random pick, ``*_progress`` the means over states of the best, the picked and
        the average branch's progress, and ``progress_spread`` the mean best-minus-worst gap.
    """
    from torchrl.envs.utils import step_mdp

    from mpcot_rl.envs import ManiSkillEnv, get_task
    from mpcot_rl.evaluation import VALIDATION_SEED_START, load_policy, make_eval_env
    from mpcot_rl.progress import GroundTruthProgressEvaluator

    seed_start = VALIDATION_SEED_START if seed_start is None else int(seed_start)
    seeds = [seed_start + i for i in range(episodes)]
    horizon = get_task(task).eval_horizon
    results: dict[tuple[int, int], dict[str, float]] = {}
    for k, m in budgets:
        policy = load_policy(policy_path, budget=(k, m))
        policy.decode_paths = True
        env = make_eval_env(task, seeds, state_history=policy.config.state_history)
        gt_env = ManiSkillEnv(
            task,
            reward_mode="normalized_dense",
            terminate_on_success=False,
            reconfiguration_freq=1,
            privileged=False,
        )
        gt = GroundTruthProgressEvaluator(env=gt_env)
        rows: dict[str, list[float]] = {}
        try:
            for seed in seeds:
                td = env.reset()
                gt_env.set_seed(seed)
                gt_env.reset()
                steps = 0
                limit = max_control_steps or -(-horizon // policy.config.horizon)
                for _ in range(limit):
                    sim_state = env.base_env.get_sim_state()
                    out = policy(td.clone().unsqueeze(0))
                    chunks = out["paths", "chunk"][0]  # (M, H, A)
                    logits = out["paths", "logits"][0]
                    progress = torch.tensor([gt.execute(sim_state, c)[0] for c in chunks])
                    best = progress >= progress.max() - 1e-9
                    pick = int(logits.argmax())
                    for name, value in (
                        ("top1_agreement", float(best[pick])),
                        ("chance", float(best.float().mean())),
                        ("best_progress", float(progress.max())),
                        ("picked_progress", float(progress[pick])),
                        ("mean_progress", float(progress.mean())),
                        ("progress_spread", float(progress.max() - progress.min())),
                    ):
                        rows.setdefault(name, []).append(value)
                    chunk = out["vla_action", "chunk"][0]
                    done = False
                    for h in range(chunk.shape[0]):
                        td.set("action", chunk[h])
                        td = env.step(td)
                        done = bool(td["next", "done"].any())
                        td = step_mdp(td)
                        steps += 1
                        if done or steps >= horizon:
                            break
                    if done or steps >= horizon:
                        break
        finally:
            env.close()
            gt.close()
        n = len(rows.get("top1_agreement", []))
        results[(k, m)] = {"states": float(n), **{a: sum(b) / max(n, 1) for a, b in rows.items()}}
        logger.info("scorer vs ground truth at (%d, %d): %s", k, m, results[(k, m)])
    return results
