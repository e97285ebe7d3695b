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

import dataclasses
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from mpcot_rl.functional import branch_action_spread

logger = logging.getLogger(__name__)

__all__ = [
    "DEFAULT_CODE_SEEDS",
    "EXECUTE_MODES",
    "ClosedLoopResult",
    "branch_action_spread",
    "closed_loop_paths",
    "demo_path_statistics",
    "fit_scorer_to_ground_truth",
    "run_closed_loop",
    "scorer_ground_truth_agreement",
]

EXECUTE_MODES: tuple[str, ...] = ("aggregate", "oracle")
"""What :func:`closed_loop_paths` executes at each control step: the policy's aggregated chunk
(its deployed behaviour), or the branch chunk with the best ground-truth progress (a perfect
path scorer with simulator lookahead: an upper bound, not deployable)."""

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
    from mpcot_rl.data import DemoSequences, split_episodes
    from mpcot_rl.evaluation import batch_path_statistics
    from mpcot_rl.policy import MPCoTPolicy
    from mpcot_rl.training import build_loss

    run_dir = Path(run_dir)
    cfg = _run_config(run_dir)
    policy = MPCoTPolicy.from_pretrained(run_dir / policy_subdir).eval()
    storage, meta = load_demos(cfg.data.path)
    num = int(cfg.data.get("max_episodes") or meta.get("num_episodes"))
    train_eps, val_eps = split_episodes(num, float(cfg.data.val_fraction), int(cfg.seed))
    with torch.random.fork_rng(devices=[]):  # the caller's RNG stream is left as it was
        torch.manual_seed(seed)
        batch = DemoSequences(
            storage,
            seq_len=int(cfg.data.seq_len),
            stride=int(cfg.data.stride),
            horizon=policy.config.horizon,
            batch_size=sequences,
            episodes=val_eps or train_eps,
            instruction=meta.get("instruction"),
        ).sample()
    estimator = build_loss(cfg, policy).estimator
    return batch_path_statistics(policy, batch, grid, estimator=estimator, code_seeds=code_seeds)


@dataclasses.dataclass
class ClosedLoopResult:
    """What :func:`closed_loop_paths` measured on a list of seeds at one budget.

    Attributes:
        episodes: per episode (seed order) ``{"seed", "success_once", "success_at_end",
            "steps"}``.
        states: per control step, lists of ``"top1_agreement"`` (the scorer's top path attains
            the best ground-truth progress, ties count), ``"chance"`` (the same for a uniformly
            random pick), ``"best_progress"``, ``"picked_progress"``, ``"mean_progress"`` and
            ``"progress_spread"`` (best minus worst branch).
        z: with ``record=True``, the refined paths ``[N, M, d]`` of every control step.
        progress: with ``record=True``, every branch's ground-truth progress ``[N, M]``.
        state_seeds: with ``record=True``, the episode seed of every recorded state ``[N]``
            (to split held-out states by episode).
    """

    episodes: list[dict[str, Any]]
    states: dict[str, list[float]]
    z: torch.Tensor | None = None
    progress: torch.Tensor | None = None
    state_seeds: torch.Tensor | None = None

    def summary(self) -> dict[str, float]:
        """Success counts and the per-state means (the figures of the report)."""
        n = len(self.states.get("top1_agreement", []))
        out = {
            "episodes": float(len(self.episodes)),
            "successes_once": float(sum(e["success_once"] for e in self.episodes)),
            "successes_at_end": float(sum(e["success_at_end"] for e in self.episodes)),
            "states": float(n),
        }
        out.update({k: sum(v) / max(n, 1) for k, v in self.states.items()})
        return out

    @staticmethod
    def merge(parts: Sequence[ClosedLoopResult]) -> ClosedLoopResult:
        """Concatenate results over disjoint seed lists (episodes in seed order)."""
        states: dict[str, list[float]] = {}
        for part in parts:
            for k, v in part.states.items():
                states.setdefault(k, []).extend(v)
        zs = [p.z for p in parts if p.z is not None]
        ps = [p.progress for p in parts if p.progress is not None]
        ss = [p.state_seeds for p in parts if p.state_seeds is not None]
        return ClosedLoopResult(
            episodes=sorted((e for p in parts for e in p.episodes), key=lambda e: e["seed"]),
            states=states,
            z=torch.cat(zs) if zs else None,
            progress=torch.cat(ps) if ps else None,
            state_seeds=torch.cat(ss) if ss else None,
        )


@torch.no_grad()
def closed_loop_paths(
    policy_path: str | Path,
    task: str,
    budget: tuple[int, int],
    seeds: Sequence[int],
    *,
    execute: str = "aggregate",
    aggregation: str | None = None,
    record: bool = False,
    max_control_steps: int | None = None,
    lookahead: int = 1,
) -> ClosedLoopResult:
    """Whole episodes with every branch chunk scored by the ground truth at every control step.

    At each chunk boundary the simulator state is saved and each of the M branch chunks is
    executed from it in a second env reset with the same seed
    (:class:`~mpcot_rl.progress.GroundTruthProgressEvaluator`: success -> 1, else ManiSkill's
    normalised dense reward after the chunk). The episode then goes on with the policy's
    aggregated chunk (``execute="aggregate"``, what the checkpoint does when deployed) or with
    the branch of best ground-truth progress (``execute="oracle"``: a perfect scorer that can
    look ahead in the simulator, the upper bound of what choosing among these paths can give).
    The episodes follow the evaluation protocol of :func:`~mpcot_rl.evaluation.make_eval_env`
    (success not terminal), in the control mode and for the episode length the checkpoint's
    ``task.json`` records (the task's default and evaluation horizon otherwise), both in the
    episode's env and in the ground-truth env that executes the branches.

    Args:
        policy_path: an exported checkpoint folder.
        task: registry task name.
        budget: ``(K, M)``.
        seeds: one episode per seed.
        execute: one of :data:`EXECUTE_MODES`.
        aggregation: override the checkpoint's aggregation (``soft``, ``hard``, ``uniform``).
        record: keep every state's refined paths and branch progress (to fit a scorer to).
        max_control_steps: stop each episode after this many chunks (tests).
        lookahead: chunks each branch is judged over. 1: the branch chunk alone (one-chunk
            progress); L > 1: after the branch chunk the checkpoint itself goes on for L - 1
            more chunks (its aggregated chunk, from the branch's states) and the branch's
            ground truth is 1 if the task succeeded at any step of those L chunks, else the
            dense reward after the last: a Monte-Carlo estimate of the branch's value under the
            policy, the quantity an RL-trained scorer would learn.

    Returns:
        A :class:`ClosedLoopResult`.
    """
    from mpcot_rl.envs import ManiSkillEnv, get_task
    from mpcot_rl.evaluation import (
        _checkpoint_control_mode,
        _checkpoint_record,
        load_policy,
        make_eval_env,
        step_with_action,
    )
    from mpcot_rl.progress import GroundTruthProgressEvaluator

    if execute not in EXECUTE_MODES:
        raise ValueError(f"execute must be one of {EXECUTE_MODES}, got {execute!r}")
    if isinstance(lookahead, bool) or not isinstance(lookahead, int) or lookahead < 1:
        raise ValueError(f"lookahead must be a positive int (chunks), got {lookahead!r}")
    seeds = [int(s) for s in seeds]
    # the control mode and episode length the checkpoint was trained and validated with
    control_mode = _checkpoint_control_mode(Path(policy_path))
    max_episode_steps = _checkpoint_record(Path(policy_path), "max_episode_steps")
    horizon = int(max_episode_steps or get_task(task).eval_horizon)
    policy = load_policy(policy_path, budget=tuple(budget), aggregation=aggregation)
    policy.decode_paths = True
    env = make_eval_env(
        task,
        seeds,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        state_history=policy.config.observation_needs().state_history,
    )
    gt_env = ManiSkillEnv(
        task,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        reward_mode="normalized_dense",
        terminate_on_success=False,
        reconfiguration_freq=1,
        privileged=False,
    )
    gt = GroundTruthProgressEvaluator(env=gt_env)
    episodes: list[dict[str, Any]] = []
    states: dict[str, list[float]] = {}
    zs: list[torch.Tensor] = []
    progresses: list[torch.Tensor] = []
    state_seeds: list[int] = []
    limit = max_control_steps or -(-horizon // policy.config.horizon)
    try:
        for seed in seeds:
            td = env.reset()
            gt_env.set_seed(seed)
            gt_env.reset()
            steps, success_once, success, done = 0, False, False, False
            for _ in range(limit):
                sim_state = env.base_env.get_sim_state()
                out = policy(td.clone().unsqueeze(0))
                chunks = out["paths", "chunk"][0]  # (M, H, A), env units
                logits = out["paths", "logits"][0]  # (M,)
                if lookahead == 1:
                    progress = torch.tensor([gt.execute(sim_state, c)[0] for c in chunks])
                else:
                    progress = torch.tensor(
                        [_branch_value(gt_env, policy, sim_state, td, c, lookahead) for c in chunks]
                    )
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
                    states.setdefault(name, []).append(value)
                if record:
                    zs.append(out["paths", "z"][0].detach().clone())
                    progresses.append(progress)
                    state_seeds.append(seed)
                if execute == "oracle":
                    chunk = chunks[int(progress.argmax())]
                else:
                    chunk = out["vla_action", "chunk"][0]
                for h in range(chunk.shape[0]):
                    td, success, done = step_with_action(env, td, chunk[h])
                    success_once = success_once or success
                    steps += 1
                    if done or steps >= horizon:
                        break
                if done or steps >= horizon:
                    break
            episodes.append(
                {
                    "seed": seed,
                    "success_once": int(success_once),
                    "success_at_end": int(success),
                    "steps": steps,
                }
            )
    finally:
        env.close()
        gt.close()
    return ClosedLoopResult(
        episodes=episodes,
        states=states,
        z=torch.stack(zs) if zs else None,
        progress=torch.stack(progresses) if progresses else None,
        state_seeds=torch.tensor(state_seeds, dtype=torch.long) if record else None,
    )


@torch.no_grad()
def _branch_value(
    env: Any,
    policy: Any,
    sim_state: torch.Tensor,
    td: Any,
    chunk: torch.Tensor,
    lookahead: int,
) -> float:
    """A branch chunk, then ``lookahead - 1`` chunks of the policy's own aggregate, from
    ``sim_state`` in ``env``: 1.0 if the task succeeds at any step, else the final reward."""
    state_key = ("observation", "state")
    history = policy.config.observation_needs().state_history
    obs = env.set_sim_state(sim_state)
    prev = td.get(state_key)  # the state the branch starts from
    reward = 0.0
    for j in range(lookahead):
        if j > 0:
            query = obs.exclude(
                "action", "reward", "done", "terminated", "truncated", "success"
            ).clone()
            if history:
                query.set(("observation", "state_history"), torch.cat([prev, obs.get(state_key)]))
            chunk = policy(query.unsqueeze(0))["vla_action", "chunk"][0]
        for h in range(chunk.shape[0]):
            prev = obs.get(state_key)
            obs.set("action", chunk[h].to(torch.float32))
            nxt = env.step(obs)["next"]
            if bool(nxt.get("success").reshape(())):
                return 1.0
            reward = float(nxt.get("reward").reshape(()).clamp(0.0, 1.0))
            obs = nxt
    return reward


def _closed_loop_worker(args: tuple) -> ClosedLoopResult:
    torch.set_num_threads(1)
    policy_path, task, budget, seeds, kwargs = args
    return closed_loop_paths(policy_path, task, budget, seeds, **kwargs)


def run_closed_loop(
    policy_path: str | Path,
    task: str,
    budget: tuple[int, int],
    seeds: Sequence[int],
    *,
    workers: int = 2,
    **kwargs: Any,
) -> ClosedLoopResult:
    """:func:`closed_loop_paths` over ``workers`` processes (seeds split between them).

    Example:
        A two-episode oracle run (needs the simulator; a few seconds)::

            res = run_closed_loop("outputs/run/policy", "PickCube", (5, 4), [5000, 5001],
                                  execute="oracle")
            res.summary()["successes_once"]
    """
    import concurrent.futures
    import multiprocessing as mp

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seeds = [int(s) for s in seeds]
    workers = min(workers, len(seeds))
    if workers <= 1:
        return closed_loop_paths(policy_path, task, budget, seeds, **kwargs)
    jobs = [
        (str(policy_path), task, tuple(budget), seeds[w::workers], kwargs) for w in range(workers)
    ]
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=workers, mp_context=mp.get_context("spawn")
    ) as pool:
        parts = list(pool.map(_closed_loop_worker, jobs))
    return ClosedLoopResult.merge(parts)


def fit_scorer_to_ground_truth(
    policy_path: str | Path,
    z: torch.Tensor,
    progress: torch.Tensor,
    out_path: str | Path,
    *,
    groups: torch.Tensor | None = None,
    epochs: int = 200,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    val_fraction: float = 0.2,
    seed: int = 0,
) -> dict[str, float]:
    """Fit only the path scorer to ground-truth branch progress recorded in closed loop.

    The refiner, backbone and head are untouched, so the paths (and what each decodes) stay
    exactly those of the checkpoint; only which path the aggregation trusts changes. The target
    of each state is uniform over the branches of best ground-truth progress (within 1e-6);
    states where every branch does equally well carry no preference and are left out. The
    loss is the cross-entropy of the scorer's distribution at the checkpoint's temperature. The
    epoch kept is the one of best top-1 agreement on the held-out states (a random
    ``val_fraction`` of them, or of the ``groups``, e.g. whole episodes, when given), and the
    policy is saved to ``out_path`` with that scorer.

    Args:
        policy_path: the checkpoint whose paths were recorded.
        z: recorded paths ``[N, M, d]`` (:class:`ClosedLoopResult` ``.z``).
        progress: their ground-truth progress ``[N, M]``.
        out_path: where to save the checkpoint with the fitted scorer.
        groups: ``[N]`` group ids (episode seeds): held-out states are whole groups.
        epochs, lr, weight_decay: full-batch AdamW settings.
        val_fraction: held-out fraction of the informative states.
        seed: split and initialisation seed.

    Returns:
        ``{"states", "informative", "epoch", "train_agreement", "val_agreement",
        "val_agreement_before", "val_chance"}``.
    """
    from mpcot_rl.policy import MPCoTPolicy

    policy = MPCoTPolicy.from_pretrained(policy_path)
    scorer = policy.reasoner.scorer
    tau = float(policy.reasoner.tau)
    best = progress >= progress.max(-1, keepdim=True).values - 1e-6  # (N, M)
    informative = ~best.all(-1)
    z, best = z[informative].float(), best[informative].float()
    n = z.shape[0]
    if n < 10:
        raise ValueError(f"only {n} states where the branches differ in progress; record more")
    gen = torch.Generator().manual_seed(seed)
    if groups is None:
        perm = torch.randperm(n, generator=gen)
        n_val = max(1, round(val_fraction * n))
        val, train = perm[:n_val], perm[n_val:]
    else:
        groups = groups[informative]
        ids = groups.unique()
        if ids.numel() < 2:
            raise ValueError("need states from at least 2 groups to hold whole groups out")
        held = ids[
            torch.randperm(ids.numel(), generator=gen)[: max(1, round(val_fraction * ids.numel()))]
        ]
        is_val = torch.isin(groups, held)
        val, train = is_val.nonzero().squeeze(-1), (~is_val).nonzero().squeeze(-1)
    target = best / best.sum(-1, keepdim=True)

    def agreement(idx: torch.Tensor) -> float:
        with torch.no_grad():
            pick = scorer(z[idx]).argmax(-1)
        return float(best[idx].gather(-1, pick.unsqueeze(-1)).mean())

    before = agreement(val)
    chance = float(best[val].mean())
    opt = torch.optim.AdamW(scorer.parameters(), lr=lr, weight_decay=weight_decay)
    kept = {k: v.detach().clone() for k, v in scorer.state_dict().items()}
    kept_epoch, kept_val = 0, before
    scorer.train()
    for epoch in range(1, epochs + 1):
        logp = torch.log_softmax(scorer(z[train]) / tau, dim=-1)
        loss = -(target[train] * logp).sum(-1).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        val_agree = agreement(val)
        if val_agree > kept_val:
            kept_epoch, kept_val = epoch, val_agree
            kept = {k: v.detach().clone() for k, v in scorer.state_dict().items()}
    scorer.load_state_dict(kept)
    scorer.eval()
    policy.save_pretrained(out_path)
    return {
        "states": float(progress.shape[0]),
        "informative": float(n),
        "epoch": float(kept_epoch),
        "train_agreement": agreement(train),
        "val_agreement": kept_val,
        "val_agreement_before": before,
        "val_chance": chance,
    }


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

    For each budget the policy runs whole episodes on validation seeds (5000+ by default)
    through :func:`closed_loop_paths` with its aggregated chunk executed.

    Returns:
        ``{(K, M): {"states", "top1_agreement", "chance", "best_progress", "picked_progress",
        "mean_progress", "progress_spread", ...}}``: agreement is the fraction of states whose
        top-scored path attains the best ground-truth progress (ties count), chance that of a
        uniformly random pick, ``*_progress`` the means over states of the best, the picked and
        the average branch's progress, and ``progress_spread`` the mean best-minus-worst gap.
    """
    from mpcot_rl.seeds import VALIDATION_SEED_START

    seed_start = VALIDATION_SEED_START if seed_start is None else int(seed_start)
    seeds = [seed_start + i for i in range(episodes)]
    results: dict[tuple[int, int], dict[str, float]] = {}
    for k, m in budgets:
        res = closed_loop_paths(
            policy_path, task, (k, m), seeds, max_control_steps=max_control_steps
        )
        results[(k, m)] = res.summary()
        logger.info("scorer vs ground truth at (%d, %d): %s", k, m, results[(k, m)])
    return results
