"""``mpcot bench-eval``: closed-loop evaluation wall time of one checkpoint at 1 and 2 workers.

The same checkpoint is evaluated on the same seeds once per worker count (TorchRL's
``Collector`` in this process for 1 worker, ``MultiSyncCollector`` over processes otherwise,
each worker with its own env and policy copy and one torch thread), and the table gives each
run's wall time, episodes per minute and speed-up against one worker in the same invocation.
The successes must not depend on the worker count (every episode is seeded); the table says
whether they agree.

``--gc-freeze both`` repeats each worker count with
:func:`~mpcot_rl.envs.freeze_long_lived_objects` off (``MPCOT_GC_FREEZE=0``, Python's default
garbage collection) and on, in that order, in the same invocation: the ratio is the cost of
the full ``gc.collect()`` ManiSkill runs at every reconfiguring reset, and the outcomes must
not change.

Example:
    >>> import argparse
    >>> from mpcot_rl import bench_eval
    >>> parser = argparse.ArgumentParser()
    >>> bench_eval.add_arguments(parser)
    >>> args = parser.parse_args(["outputs/run/policy", "--workers", "1,2", "--episodes", "4"])
    >>> args.workers, args.episodes, args.gc_freeze
    ([1, 2], 4, 'on')
"""

from __future__ import annotations

import argparse
import gc
import os
from pathlib import Path
from typing import Any

__all__ = ["GC_FREEZE_CHOICES", "add_arguments", "benchmark_workers", "run"]

GC_FREEZE_CHOICES = {"on": (True,), "off": (False,), "both": (False, True)}
"""``--gc-freeze``: the settings of :func:`~mpcot_rl.envs.freeze_long_lived_objects` timed."""


def benchmark_workers(
    checkpoint: str | Path,
    *,
    episodes: int = 100,
    workers: tuple[int, ...] = (1, 2),
    split: str = "validation",
    gc_freeze: tuple[bool, ...] = (True,),
) -> list[dict[str, Any]]:
    """Evaluate ``checkpoint`` once per worker count (and gc setting); one row per run.

    Args:
        checkpoint: a policy folder (``save_pretrained``, ``task.json`` beside it).
        episodes: episodes per run (the same seeds for every run).
        workers: worker counts to time.
        split: seed split (validation by default: a timing run reports no success figure).
        gc_freeze: the :func:`~mpcot_rl.envs.freeze_long_lived_objects` settings to time at
            each worker count, in this order (``MPCOT_GC_FREEZE`` is set for the run, workers
            included, and restored after).

    Returns:
        Rows with ``workers``, ``gc_freeze``, ``wall_s``, ``episodes_per_min``, ``speedup``
        (the first run's wall time over this one's), ``successes`` and ``same_outcomes``
        (episode outcomes equal to the first run's).
    """
    from mpcot_rl.envs.maniskill import GC_FREEZE_ENV
    from mpcot_rl.evaluation import evaluate_checkpoint

    if not workers or any(w < 1 for w in workers):
        raise ValueError(f"workers must be positive counts, got {list(workers)}")
    if not gc_freeze:
        raise ValueError("gc_freeze must name at least one setting, got ()")
    rows: list[dict[str, Any]] = []
    before = os.environ.get(GC_FREEZE_ENV)
    try:
        for w in workers:
            for freeze in gc_freeze:
                os.environ[GC_FREEZE_ENV] = "1" if freeze else "0"
                if not freeze:
                    gc.unfreeze()  # an earlier run in this process must not leave it frozen
                summary = evaluate_checkpoint(
                    checkpoint,
                    episodes=episodes,
                    workers=w,
                    split=split,
                    latency=False,
                    show_progress=False,
                )
                outcomes = list(summary["episode_success_once"])
                wall = float(summary["wall_seconds"])
                rows.append(
                    {
                        "workers": w,
                        "gc_freeze": bool(freeze),
                        "wall_s": wall,
                        "episodes_per_min": 60.0 * episodes / wall,
                        "successes": sum(outcomes),
                        "outcomes": outcomes,
                    }
                )
    finally:
        if before is None:
            os.environ.pop(GC_FREEZE_ENV, None)
        else:
            os.environ[GC_FREEZE_ENV] = before
    first_wall, first_outcomes = rows[0]["wall_s"], rows[0]["outcomes"]
    for row in rows:
        row["speedup"] = first_wall / row["wall_s"]
        row["same_outcomes"] = row.pop("outcomes") == first_outcomes
    return rows


def _worker_list(text: str) -> list[int]:
    try:
        counts = [int(x) for x in text.split(",") if x.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"--workers: {text!r} is not a comma list of counts"
        ) from err
    if not counts or any(c < 1 for c in counts):
        raise argparse.ArgumentTypeError(f"--workers: {text!r} must list counts >= 1")
    return counts


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot bench-eval``."""
    parser.add_argument("checkpoint", help="policy folder written by mpcot train")
    parser.add_argument("--episodes", type=int, default=100, help="episodes per run (default 100)")
    parser.add_argument(
        "--workers", type=_worker_list, default=[1, 2], help="worker counts (default: 1,2)"
    )
    parser.add_argument(
        "--split",
        default="validation",
        choices=["validation", "evaluation"],
        help="seed split (default: validation)",
    )
    parser.add_argument(
        "--gc-freeze",
        default="on",
        choices=sorted(GC_FREEZE_CHOICES),
        help="freeze long-lived objects before building envs (default on); both: time off, then "
        "on, at each worker count",
    )


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot bench-eval`` and prints its table."""
    if args.episodes < 1:
        raise ValueError(f"--episodes must be >= 1, got {args.episodes}")
    rows = benchmark_workers(
        args.checkpoint,
        episodes=args.episodes,
        workers=tuple(args.workers),
        split=args.split,
        gc_freeze=GC_FREEZE_CHOICES[args.gc_freeze],
    )
    print(
        f"mpcot bench-eval: {args.checkpoint}, {args.episodes} episodes per run "
        f"({args.split} seeds), {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.2f} at the end"
    )
    print(
        f"{'workers':>8}{'gc freeze':>10}{'wall s':>9}{'episodes/min':>14}{'vs first':>10}"
        f"{'successes':>11}{'same outcomes':>15}"
    )
    for r in rows:
        freeze = "on" if r["gc_freeze"] else "off"
        print(
            f"{r['workers']:>8}{freeze:>10}{r['wall_s']:>9.1f}{r['episodes_per_min']:>14.1f}"
            f"{r['speedup']:>9.2f}x{r['successes']:>11}{r['same_outcomes']!s:>15}"
        )
    return 0
