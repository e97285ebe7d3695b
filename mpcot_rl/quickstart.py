"""``mpcot quickstart``: demonstrations -> a direct baseline and MPCoT -> a (K, M) sweep, on CPU.

The README's main job. It chains the real commands on a small default (PickCube, state
observations, the ``tiny_cpu`` training preset) and ends with the depth-width table and the
success-vs-latency plot of the MPCoT checkpoint, next to the direct (0, 1) baseline trained with
the same data, steps and seeds. Every stage shows progress, and every stage resumes: rerunning
after an interruption reuses the finished demonstrations, checkpoints and sweep cells.

``--smoke`` shrinks everything (a handful of demos, a few training steps, two episodes per cell)
so that CI can run the whole chain in a couple of minutes; its numbers mean nothing.

Example:
    >>> from mpcot_rl.quickstart import QuickstartPlan
    >>> plan = QuickstartPlan.default(smoke=True)
    >>> plan.demos, plan.train_steps
    (4, 20)
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class QuickstartPlan:
    """What the quickstart runs.

    Attributes:
        task: registry task name.
        demos: demonstrations to generate.
        train_steps: optimiser steps for each of the two policies.
        episodes: evaluation episodes per sweep cell (evaluation seeds from 10_000).
        workers: env processes for demonstrations and evaluation.
        grid: budgets of the MPCoT sweep (the direct baseline is evaluated at (0, 1)).
        overrides: extra Hydra overrides for both training runs.
    """

    task: str = "PickCube"
    demos: int = 100
    train_steps: int = 3000
    episodes: int = 50
    workers: int = 2
    grid: tuple[tuple[int, int], ...] = ((0, 1), (3, 1), (1, 3), (3, 2), (5, 4), (7, 6))
    overrides: tuple[str, ...] = ()

    @classmethod
    def default(cls, *, smoke: bool = False) -> QuickstartPlan:
        """The README's default, or the CI smoke version."""
        if smoke:
            return cls(demos=4, train_steps=20, episodes=2, grid=((0, 1), (3, 2)))
        return cls()

    def estimate_minutes(self) -> float:
        """A rough wall-clock estimate on 2 CPU cores (measured rates of each stage)."""
        demos = self.demos * 1.0 / self.workers  # ~1 s of CPU per PickCube demo (plan+record)
        train = 2 * self.train_steps / 30.0  # ~30-50 optimiser steps/s for the tiny config
        cells = 1 + len(self.grid)
        evaluation = cells * (20.0 + self.episodes * 100 / (80.0 * self.workers))
        return (demos + train + evaluation + 30.0) / 60.0


def _train(plan: QuickstartPlan, model: str, demos: Path, out: Path, smoke: bool) -> Path:
    from mpcot_rl import training

    overrides = [
        "experiment=tiny_cpu",
        f"task={plan.task.lower()}",
        f"model={model}",
        f"data.path={demos}",
        f"out_dir={out}",
        f"optim.steps={plan.train_steps}",
        f"optim.decay_steps={plan.train_steps}",
        "eval.episodes=0",
        *plan.overrides,
    ]
    if smoke:
        overrides += ["checkpoint.every=10", "logger.log_every=10"]
    cfg = training.load_config(overrides)
    if (out / "policy" / "model.safetensors").exists():
        logger.info("%s: reusing the finished checkpoint in %s", model, out)
        return out / "policy"
    result = training.train(cfg)
    logger.info(
        "%s: %d steps, %.0f samples/s -> %s", model, result.steps, result.samples_per_second, out
    )
    return result.policy_path


def run_quickstart(plan: QuickstartPlan, out: str | Path, *, smoke: bool = False) -> dict:
    """Runs every stage and returns paths and the sweep results."""
    from mpcot_rl import sweep
    from mpcot_rl.collectors import generate_demos

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    stages: dict[str, float] = {}

    # 1. expert demonstrations (resumable)
    demos = out / "demos"
    generate_demos(plan.task, plan.demos, demos, workers=plan.workers)
    stages["demos"] = time.perf_counter() - t0

    # 2. the direct (0, 1) baseline and 3. MPCoT, same data, steps and seeds
    t = time.perf_counter()
    direct = _train(plan, "direct", demos, out / "direct", smoke)
    stages["train_direct"] = time.perf_counter() - t
    t = time.perf_counter()
    mpcot = _train(plan, "mpcot", demos, out / "mpcot", smoke)
    stages["train_mpcot"] = time.perf_counter() - t

    # 4. the same evaluation seeds for the baseline and for every budget of the MPCoT checkpoint
    t = time.perf_counter()
    common = dict(
        task=plan.task, episodes=plan.episodes, workers=plan.workers, demos=demos, latency_iters=50
    )
    base = sweep.sweep_checkpoint(direct, out / "sweep_direct", grid=[(0, 1)], **common)
    cells = sweep.sweep_checkpoint(mpcot, out / "sweep_mpcot", grid=plan.grid, **common)
    stages["sweep"] = time.perf_counter() - t

    baseline = dict(base[0], variant="Direct baseline (own checkpoint)")
    cells = [
        dict(c, variant="MPCoT checkpoint, reasoning bypassed") if (c["K"], c["M"]) == (0, 1) else c
        for c in cells
    ]
    results = [baseline, *cells]
    reports = sweep.write_reports(results, out, title=f"{plan.task}: quickstart")
    summary = {
        "plan": dataclasses.asdict(plan),
        "smoke": smoke,
        "seconds": {**stages, "total": time.perf_counter() - t0},
        "reports": {k: str(v) for k, v in reports.items() if k != "plots"},
        "plots": [str(p) for p in reports["plots"]],
    }
    (out / "quickstart.json").write_text(json.dumps(summary, indent=2) + "\n")
    summary["results"] = results
    return summary


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot quickstart``."""
    parser.add_argument("--out", default="outputs/quickstart", help="output folder (resumable)")
    parser.add_argument("--task", default=None, help="registry task (default PickCube)")
    parser.add_argument("--demos", type=int, default=None, help="demonstrations to generate")
    parser.add_argument("--steps", type=int, default=None, help="training steps per policy")
    parser.add_argument("--episodes", type=int, default=None, help="episodes per sweep cell")
    parser.add_argument("--workers", type=int, default=None, help="env processes")
    parser.add_argument("--smoke", action="store_true", help="tiny settings for CI")
    parser.add_argument(
        "overrides", nargs="*", help="extra Hydra overrides for training, e.g. policy.dim=256"
    )


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot quickstart`` and prints the table."""
    from mpcot_rl.sweep import markdown_table

    plan = QuickstartPlan.default(smoke=args.smoke)
    changes: dict[str, Any] = {
        "task": args.task,
        "demos": args.demos,
        "train_steps": args.steps,
        "episodes": args.episodes,
        "workers": args.workers,
    }
    plan = dataclasses.replace(plan, **{k: v for k, v in changes.items() if v is not None})
    plan = dataclasses.replace(plan, overrides=tuple(args.overrides))
    print(
        f"mpcot quickstart: {plan.demos} {plan.task} demos -> direct baseline and MPCoT "
        f"({plan.train_steps} steps each) -> sweep of {len(plan.grid)} budgets x "
        f"{plan.episodes} episodes. Expect about {plan.estimate_minutes():.0f} minutes on "
        f"2 CPU cores. Output: {args.out}",
        flush=True,
    )
    summary = run_quickstart(plan, args.out, smoke=args.smoke)
    print(markdown_table(summary["results"]))
    minutes = summary["seconds"]["total"] / 60
    print(f"done in {minutes:.1f} min; table {summary['reports']['markdown']}")
    print(f"plots: {', '.join(summary['plots'])}")
    return 0
