"""How well a progress evaluator ranks candidates against the ground truth.

The ``mpcot rank-evaluators`` command (:func:`add_arguments`, :func:`run`).

The paper uses a single evaluator and leaves its ranking quality untested. Here candidates of the
same state are scored by an evaluator under test and by :class:`GroundTruthProgressEvaluator`
(which executes them), and the agreement is summarised by

- the per-state Spearman rank correlation, averaged over states whose two score vectors are not
  constant (``spearman_mean``), and pooled over all (state, candidate) pairs
  (``spearman_pooled``);
- top-1 agreement: the fraction of states where the evaluator's best candidate is a best
  candidate under the ground truth (ties count as agreement; see
  :func:`mpcot_rl.functional.path_consistency`).
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from typing import Any

import torch
from tensordict import TensorDict
from torch import Tensor

from mpcot_rl.functional import path_consistency

__all__ = [
    "add_arguments",
    "collect_states",
    "rank_report",
    "rankdata",
    "run",
    "spearman",
    "top1_agreement",
]

logger = logging.getLogger(__name__)


def rankdata(x: Tensor) -> Tensor:
    """Ranks ``1..n`` of a 1-D tensor; ties get their average rank (``scipy.stats.rankdata``)."""
    x = x.double().reshape(-1)
    order = torch.argsort(x, stable=True)
    ranks = torch.empty_like(x)
    ranks[order] = torch.arange(1, x.numel() + 1, dtype=torch.float64)
    for value in torch.unique(x):
        tie = x == value
        if tie.sum() > 1:
            ranks[tie] = ranks[tie].mean()
    return ranks


def spearman(x: Tensor, y: Tensor) -> float:
    """Spearman rank correlation of two 1-D tensors (NaN if either is constant).

    Examples:
        >>> spearman(torch.tensor([0.1, 0.5, 0.3]), torch.tensor([1.0, 3.0, 2.0]))
        1.0
        >>> spearman(torch.tensor([1.0, 2.0, 3.0]), torch.tensor([3.0, 2.0, 1.0]))
        -1.0
    """
    rx, ry = rankdata(x), rankdata(y)
    rx, ry = rx - rx.mean(), ry - ry.mean()
    denom = math.sqrt(float((rx * rx).sum() * (ry * ry).sum()))
    if denom == 0.0:
        return float("nan")
    return round(float((rx * ry).sum()) / denom, 12)


def top1_agreement(scores: Tensor, reference: Tensor) -> float:
    """Share of states (rows, ``[N, M]``) whose top-scored candidate is best for ``reference``."""
    return float(path_consistency(scores, reference).mean())


def rank_report(scores: Tensor, reference: Tensor, valid: Tensor | None = None) -> dict[str, float]:
    """Agreement of ``scores`` with ``reference`` over ``[N, M]`` candidate sets.

    Args:
        scores: ``[N, M]`` scores of the evaluator under test.
        reference: ``[N, M]`` ground-truth progress.
        valid: ``[N, M]`` validity of ``scores``; states with an invalid entry are left out.

    Returns:
        ``{"states", "spearman_mean", "spearman_states", "spearman_pooled", "top1_agreement",
        "reference_constant_fraction"}`` (NaN where undefined).

    Examples:
        >>> ref = torch.tensor([[0.0, 0.5, 1.0], [0.2, 0.1, 0.0]])
        >>> rep = rank_report(torch.tensor([[0.1, 0.2, 0.3], [0.0, 0.5, 1.0]]), ref)
        >>> rep["spearman_mean"], rep["top1_agreement"]
        (0.0, 0.5)
    """
    if valid is not None:
        keep = valid.all(-1)
        scores, reference = scores[keep], reference[keep]
    n = scores.shape[0]
    per_state = [spearman(scores[i], reference[i]) for i in range(n)]
    defined = [r for r in per_state if not math.isnan(r)]
    constant = sum(bool((reference[i] == reference[i, 0]).all()) for i in range(n))
    return {
        "states": float(n),
        "spearman_mean": sum(defined) / len(defined) if defined else float("nan"),
        "spearman_states": float(len(defined)),
        "spearman_pooled": spearman(scores.reshape(-1), reference.reshape(-1))
        if n
        else float("nan"),
        "top1_agreement": top1_agreement(scores, reference) if n else float("nan"),
        "reference_constant_fraction": constant / n if n else float("nan"),
    }


def _scripted_action(td: TensorDict, rng: torch.Generator, dim: int, noise: float) -> Tensor:
    """A noisy move toward the object (a cheap way to reach varied, relevant states)."""
    priv = td.get("privileged")
    delta = priv.get("obj_pose")[:3] - priv.get("tcp_pose")[:3]
    act = torch.zeros(dim)
    act[:3] = (delta / 0.1).clamp(-1, 1)
    act = act + noise * torch.randn(dim, generator=rng)
    act[-1] = 1.0 if torch.rand((), generator=rng) < 0.7 else -1.0
    return act.clamp(-1, 1)


def collect_states(
    env: Any,
    *,
    states: int,
    candidates: int,
    horizon: int,
    seed: int = 0,
    max_warmup: int = 20,
    noise: float = 0.3,
    warmups: list[int] | None = None,
) -> TensorDict:
    """Sample states and candidate chunks from a single ``ManiSkillEnv`` (EE-delta control modes).

    Each state is a reset with seed ``seed + i`` followed by up to ``max_warmup`` noisy scripted
    steps toward the object; its candidates mix moves toward the object, moves toward the goal
    and random chunks, with random gripper commands, so that their ground-truth progress differs.

    Args:
        env: a single-arm ``ManiSkillEnv`` with an end-effector delta control mode.
        states: number of states.
        candidates: candidates per state (M).
        horizon: chunk length (H).
        seed: episode seed of the first state.
        max_warmup: most scripted steps before a state is taken.
        noise: action noise of the scripted steps.
        warmups: explicit warm-up step counts per state (overrides the random draw).

    Returns:
        A TensorDict ``[states]`` with the env's observation keys and
        ``("paths", "chunk")`` ``[states, candidates, horizon, A]``.
    """
    convention = env.task.action_convention(env.control_mode)
    if convention.translation_scale is None or env.task.num_arms != 1:
        raise ValueError(
            f"candidate sampling needs a single-arm end-effector delta control mode, got "
            f"{env.control_mode} on {env.task.name}"
        )
    rng = torch.Generator().manual_seed(seed)
    dim = env.action_spec.shape[-1]
    rows = []
    for i in range(states):
        env.set_seed(seed + i)
        td = env.reset()
        n_warm = int(torch.randint(0, max_warmup + 1, (), generator=rng))
        if warmups is not None:
            n_warm = warmups[i]
        for _ in range(n_warm):
            td.set("action", _scripted_action(td, rng, dim, noise))
            td = env.step(td)["next"]
        priv = td.get("privileged")
        tcp, obj, goal = (priv.get(k)[:3] for k in ("tcp_pose", "obj_pose", "goal_pose"))
        chunks = []
        for m in range(candidates):
            kind = m % 3
            if kind == 2:
                chunk = torch.rand(horizon, dim, generator=rng) * 2 - 1
            else:
                target = obj if kind == 0 else goal
                speed = float(torch.rand((), generator=rng))
                step = ((target - tcp) / (0.1 * horizon)).clamp(-1, 1) * speed * 2
                chunk = torch.zeros(horizon, dim)
                chunk[:, :3] = step + 0.2 * torch.randn(horizon, 3, generator=rng)
            chunk[:, -1] = torch.where(torch.rand(horizon, generator=rng) < 0.5, -1.0, 1.0)
            chunks.append(chunk.clamp(-1, 1))
        cand = torch.stack(chunks)  # (M, H, A)
        # the same keys after a reset and after steps (no reward / done flags)
        row = td.select("observation", "privileged", "language_instruction", strict=False)
        row.set("paths", TensorDict({"chunk": cand}, [candidates]))
        rows.append(row)
    return torch.stack(rows)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot rank-evaluators``."""
    parser.add_argument("--task", default="PickCube", help="registry task name (default PickCube)")
    parser.add_argument(
        "--evaluator",
        default="privileged",
        choices=["privileged", "vlm"],
        help="the evaluator under test (default: privileged)",
    )
    parser.add_argument(
        "--vlm-path", default=None, help="local Qwen3-VL folder for --evaluator vlm"
    )
    parser.add_argument("--states", type=int, default=20, help="number of states (default 20)")
    parser.add_argument(
        "--candidates", type=int, default=6, help="candidates per state (default 6)"
    )
    parser.add_argument("--horizon", type=int, default=8, help="chunk length H (default 8)")
    parser.add_argument("--seed", type=int, default=0, help="first episode seed (default 0)")
    parser.add_argument("--output", default=None, help="also write the report as JSON here")


def run(args: argparse.Namespace) -> int:
    """Score sampled candidates with the evaluator under test and the ground truth; report."""
    from mpcot_rl.envs import ManiSkillEnv, get_task

    from .ground_truth import GroundTruthProgressEvaluator
    from .privileged import PrivilegedProgressEvaluator

    obs_mode = "rgb" if args.evaluator == "vlm" else "state"
    env = ManiSkillEnv(args.task, obs_mode=obs_mode, terminate_on_success=False)
    # the same robot as the sampling env (rgb mode uses the wrist-camera Panda), so that its
    # saved simulator states restore; state observations suffice for executing candidates
    spec = get_task(args.task)
    gt_env = ManiSkillEnv(
        args.task,
        reward_mode="normalized_dense",
        terminate_on_success=False,
        privileged=False,
        robot_uids=spec.rgb_robot_uids if obs_mode == "rgb" else spec.robot_uids,
    )
    try:
        batch = collect_states(
            env,
            states=args.states,
            candidates=args.candidates,
            horizon=args.horizon,
            seed=args.seed,
        )
        if args.evaluator == "privileged":
            evaluator = PrivilegedProgressEvaluator(args.task)
        else:
            if not args.vlm_path:
                logger.error("--evaluator vlm needs --vlm-path (a local model folder)")
                return 2
            from .vlm import VLMProgressEvaluator

            evaluator = VLMProgressEvaluator.from_pretrained(args.vlm_path, task=args.task)
        gt = GroundTruthProgressEvaluator(env=gt_env)
        # restored states must come from the same scenes: rebuild them per state from the seed
        scores = evaluator(batch.clone())
        reference = torch.zeros(args.states, args.candidates)
        for i in range(args.states):
            gt_env.set_seed(args.seed + i)
            gt_env.reset()
            out = gt(batch[i : i + 1].clone())
            reference[i] = out.get(("paths", "progress"))[0]
        report = rank_report(
            scores.get(("paths", "progress")), reference, scores.get(("paths", "progress_valid"))
        )
        report.update({f"evaluator_{k}": float(v) for k, v in evaluator.stats().items()})
        report["task"] = args.task  # type: ignore[assignment]
        report["evaluator"] = args.evaluator  # type: ignore[assignment]
        # undefined statistics (NaN) are written as null, so the report is valid JSON
        clean = {
            k: None if isinstance(v, float) and math.isnan(v) else v for k, v in report.items()
        }
        text = json.dumps(clean, indent=2)
        sys.stdout.write(text + "\n")
        if args.output:
            with open(args.output, "w") as f:
                f.write(text + "\n")
        return 0
    finally:
        env.close()
        gt_env.close()
