"""One language-conditioned pixel policy for a suite of ManiSkill tasks (issue 10).

The suite (``configs/suite/<name>.yaml``) names the tasks, one control mode for all, the demo
count and the image size. Stages, each resumable (a finished stage is skipped, a finished cell
is cached):

1. ``demos``: motion-planned demos per task in the suite's control mode, recorded in state mode
   with the rgb robot (``panda_wristcam``);
2. ``render``: the front and wrist cameras per task by restoring each stored simulator state
   (no re-planning); each set's state becomes the task's rgb-mode state;
3. ``train``: one ``mpcot train experiment=rgb_cpu`` run over every task's set
   (``data.path`` + ``data.extra_paths``, ``policy.state_pad=true``: the tasks' rgb-mode states
   differ in width; no progress reward: the privileged evaluator scores one task family), direct
   and MPCoT, per training seed; the last checkpoint;
4. ``eval``: per task, the same evaluation seeds (10000+), direct (0, 1), MPCoT (5, 4) and its
   (0, 1) with the task's own instruction, and the language ablation (``--instruction``):
   direct and MPCoT (5, 4) told the next task's instruction.

Writes ``docs/results/vision_language_suite.{csv,md}`` (another suite than ``maniskill6``:
``vision_language_suite_<name>.{csv,md}``): the columns of
``docs/results/vision_language.csv`` plus ``instruction`` (``own`` or ``next``), per task and
cell, with intervals, pooled over tasks, and paired tests on the same episodes.

Usage::

    nice .venv/bin/python scripts/maniskill_suite.py                 # maniskill6, hours
    nice .venv/bin/python scripts/maniskill_suite.py --episodes 50 --seeds 0
    nice .venv/bin/python scripts/maniskill_suite.py --stages data   # demos + rendering only
    nice .venv/bin/python scripts/maniskill_suite.py --steps 12000 --ema 0.999 --variants direct
    .venv/bin/python scripts/maniskill_suite.py --report-only
    .venv/bin/python scripts/maniskill_suite.py --quick              # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from omegaconf import OmegaConf

from mpcot_rl.arm_study import parse_arms
from mpcot_rl.metrics import (
    atomic_write_text,
    episode_outcomes,
    mcnemar_exact,
    read_records_csv,
    wilson_interval,
    write_rows_csv,
)
from mpcot_rl.metrics import cell_dir as metrics_cell_dir
from mpcot_rl.study import DESIGN_CANDIDATES

ROOT = Path(os.environ.get("MPCOT_SUITE_OUT", "outputs/maniskill_suite"))
DATA = Path(os.environ.get("MPCOT_SUITE_DATA", "data/suite"))
DESIGN = "geometry_wta_deep"
# (variant, K, M, instruction): "own" is each task's instruction, "next" the next task's
CELLS: tuple[tuple[str, int, int, str], ...] = (
    ("direct", 0, 1, "own"),
    ("mpcot", 5, 4, "own"),
    ("mpcot", 0, 1, "own"),
    ("direct", 0, 1, "next"),
    ("mpcot", 5, 4, "next"),
)
QUICK_TRAIN = (
    "optim.steps=4",
    "optim.decay_steps=4",
    "checkpoint.every=2",
    "optim.batch_size=8",
    "policy.conv_channels=[8,8]",
)
"""Training overrides of ``--quick`` (a few steps of a tiny network)."""
COLUMNS = (
    "task",
    "obs_mode",
    "policy",
    "variant",
    "train_seed",
    "K",
    "M",
    "episodes",
    "successes_once",
    "successes_at_end",
    "instruction",
)


DEFAULT_SUITE = "maniskill6"
STAGES = ("data", "train", "eval")
VARIANTS = ("direct", "mpcot")


class Plan:
    def __init__(
        self,
        suite: str,
        seeds: list[int],
        episodes: int,
        quick: bool,
        steps: int | None = None,
        ema: float = 0.0,
    ) -> None:
        from mpcot_rl.envs import get_task

        cfg = OmegaConf.load(Path("configs/suite") / f"{suite}.yaml")
        self.suite, self.seeds, self.quick = str(cfg.name), seeds, quick
        # training length (None: experiment=rgb_cpu's 3000 steps) and weight average
        self.steps, self.ema = steps, ema
        self.tasks = [get_task(t).name for t in cfg.tasks][: 2 if quick else None]
        self.control_mode = str(cfg.control_mode)
        self.demos = 2 if quick else int(cfg.demos)
        self.size = 32 if quick else int(cfg.image_size)
        self.state_pad = bool(cfg.state_pad)
        self.episodes = 1 if quick else episodes
        self.root = ROOT / "quick" if quick else ROOT
        self.data_root = self.root / "data" if quick else DATA
        self.report_dir = self.root / "report" if quick else Path("docs/results")
        self.instructions = {t: get_task(t).instruction for t in self.tasks}
        # the first suite keeps its report's name; another suite's report carries its name
        self.report_stem = "vision_language_suite" + (
            "" if self.suite == DEFAULT_SUITE else f"_{self.suite}"
        )

    def state_set(self, task: str) -> Path:
        return self.data_root / f"{task}-{self.control_mode}-state-wristcam"

    def rgb_set(self, task: str) -> Path:
        return self.data_root / f"{task}-{self.control_mode}-rgb{self.size}"

    @property
    def recipe_tag(self) -> str:
        """The run-name part for a recipe other than the first (3000 steps, no average)."""
        tag = f"steps{self.steps}-" if self.steps is not None else ""
        return tag + (f"ema{self.ema:g}-" if self.ema else "")

    def policy_name(self, variant: str, seed: int) -> str:
        return f"{self.suite}-rgb{self.size}-{self.recipe_tag}{variant}-s{seed}"

    def recipe_overrides(self) -> list[str]:
        out = []
        if self.steps is not None:
            out += [f"optim.steps={self.steps}", f"optim.decay_steps={self.steps}"]
        if self.ema:
            out.append(f"optim.ema_decay={self.ema}")
        return out

    def run_dir(self, variant: str, seed: int) -> Path:
        return self.root / "runs" / self.policy_name(variant, seed)

    def cell_dir(self, variant: str, seed: int, task: str, k: int, m: int, text: str) -> Path:
        tag = "" if text == "own" else f"_{text}"
        run = f"{self.policy_name(variant, seed)}_{task}"
        return metrics_cell_dir(self.root / "cells", run, (k, m), tag)

    def next_task(self, task: str) -> str:
        return self.tasks[(self.tasks.index(task) + 1) % len(self.tasks)]


def stage_data(p: Plan) -> None:
    from mpcot_rl.collectors import generate_demos, render_demos

    for task in p.tasks:
        generate_demos(
            task,
            p.demos,
            p.state_set(task),
            control_mode=p.control_mode,
            workers=2,
            robot_uids="panda_wristcam",
            progress=not p.quick,
        )
        render_demos(
            p.state_set(task), p.rgb_set(task), image_size=p.size, workers=2, progress=not p.quick
        )


def stage_train(p: Plan, variant: str, seed: int) -> None:
    from mpcot_rl.study import task_configs
    from mpcot_rl.training import load_config, train

    out = p.run_dir(variant, seed)
    if (out / "DONE").exists():
        return
    extra = ",".join(str(p.rgb_set(t)) for t in p.tasks[1:])
    cfg = load_config(
        [
            "experiment=rgb_cpu",
            f"task={task_configs()[p.tasks[0]]}",
            f"task.control_mode={p.control_mode}",
            f"model={variant}",
            f"data.path={p.rgb_set(p.tasks[0])}",
            f"data.extra_paths=[{extra}]",
            f"policy.state_pad={str(p.state_pad).lower()}",
            "loss.evaluator=none",  # the privileged evaluator scores one task family
            f"policy.image_size={p.size}",
            f"seed={seed}",
            "eval.episodes=0",
            f"out_dir={out}",
            *(DESIGN_CANDIDATES[DESIGN] if variant == "mpcot" else ()),
            *p.recipe_overrides(),
            *(QUICK_TRAIN if p.quick else ()),
        ]
    )
    t0 = time.perf_counter()
    result = train(cfg, show_progress=not p.quick)
    done = {"seconds": round(time.perf_counter() - t0, 1), "steps": result.steps}
    atomic_write_text(out / "DONE", json.dumps(done) + "\n")


def stage_eval(p: Plan, variant: str, seed: int, k: int, m: int, text: str) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint

    for task in p.tasks:
        out = p.cell_dir(variant, seed, task, k, m, text)
        if (out / "summary.json").exists():
            continue
        evaluate_checkpoint(
            p.run_dir(variant, seed) / "policy",
            task=task,
            episodes=p.episodes,
            workers=2,
            budget=(k, m),
            out_dir=out,
            latency=False,
            show_progress=not p.quick,
            instruction=None if text == "own" else p.instructions[p.next_task(task)],
        )


def report(p: Plan) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    rows, lines, outcomes = [], [], {}
    for variant, k, m, text in CELLS:
        for seed in p.seeds:
            per_task, pooled = [], []
            for task in p.tasks:
                cell = p.cell_dir(variant, seed, task, k, m, text)
                if not (cell / "summary.json").exists():
                    per_task.append("--")
                    continue
                s = json.loads((cell / "summary.json").read_text())
                recs = episode_outcomes(read_records_csv(cell / "episodes.csv"))
                once = recs["episode_success_once"]
                outcomes[variant, k, m, text, seed, task] = once
                n = int(s["episodes"])
                end = round(s["success_at_end"] * n)
                rows.append(
                    dict(
                        zip(
                            COLUMNS,
                            (
                                task,
                                "rgb",
                                p.policy_name(variant, seed),
                                variant,
                                seed,
                                k,
                                m,
                                n,
                                sum(once),
                                end,
                                text,
                            ),
                            strict=True,
                        )
                    )
                )
                per_task.append(f"{sum(once)}/{n}")
                pooled += once
            summary = "--"
            if pooled:
                lo, hi = wilson_interval(sum(pooled), len(pooled))
                summary = (
                    f"{sum(pooled)}/{len(pooled)} ({100 * sum(pooled) / len(pooled):.0f} % "
                    f"[{100 * lo:.0f}, {100 * hi:.0f}])"
                )
            lines.append(
                f"| {variant} | ({k}, {m}) | {text} | {seed} | {' | '.join(per_task)} | {summary} |"
            )
    write_rows_csv(p.report_dir / f"{p.report_stem}.csv", rows, COLUMNS, extrasaction="raise")
    tests = []
    for a, b in (
        (("direct", 0, 1, "own"), ("mpcot", 5, 4, "own")),
        (("mpcot", 0, 1, "own"), ("mpcot", 5, 4, "own")),
        (("direct", 0, 1, "own"), ("direct", 0, 1, "next")),
        (("mpcot", 5, 4, "own"), ("mpcot", 5, 4, "next")),
    ):
        for seed in p.seeds:
            keys = [t for t in p.tasks if (*a, seed, t) in outcomes and (*b, seed, t) in outcomes]
            if len(keys) < len(p.tasks):
                continue
            xa = [x for t in keys for x in outcomes[(*a, seed, t)]]
            xb = [x for t in keys for x in outcomes[(*b, seed, t)]]
            r = mcnemar_exact(xa, xb)
            tests.append(
                f"- seed {seed}: {a[0]} {a[1:3]} {a[3]} vs {b[0]} {b[1:3]} {b[3]}: only the first "
                f"succeeds on {r['n10']} episodes, only the second on {r['n01']}, exact McNemar "
                f"p = {r['p_value']:.3g}."
            )
    flags = [" --quick"] if p.quick else []
    if p.suite != DEFAULT_SUITE:
        flags.append(f" --suite {p.suite}")
    if p.steps is not None:
        flags.append(f" --steps {p.steps}")
    if p.ema:
        flags.append(f" --ema {p.ema:g}")
    regen = "scripts/maniskill_suite.py" + "".join(flags)
    recipe = f"{p.steps or 3000} training steps" + (f", weight average {p.ema:g}" if p.ema else "")
    if p.quick:
        recipe = "a few training steps of a tiny network (--quick)"
    md = [
        f"# One pixel policy for the {p.suite} suite (issue 10)",
        "",
        f"Regenerate: `nice .venv/bin/python {regen}` (commit `{commit}`; resumable, runs and "
        f"cells under `{p.root}`).",
        "",
        f"Protocol: {p.demos} motion-planned demos per task in `{p.control_mode}`, rendered at "
        f"{p.size} px (front and wrist cameras, the task's rgb-mode state, zero-padded to the "
        "widest: `policy.state_pad`); one `mpcot train experiment=rgb_cpu` run over every task "
        f"(`data.extra_paths`, {recipe}), direct and MPCoT "
        f"(`{' '.join(DESIGN_CANDIDATES[DESIGN])}`), the last checkpoint; per task "
        f"{p.episodes} evaluation episodes (seeds 10000+, the same for every cell). `next`: the "
        "policy is told the next task's instruction (the language ablation).",
        "",
        "| variant | (K, M) | instruction | train seed | "
        + " | ".join(p.tasks)
        + " | pooled [95 % CI] |",
        "|---|---|---|---|" + "---|" * len(p.tasks) + "---|",
        *lines,
        "",
        *(["Paired tests on the same episodes:", "", *tests, ""] if tests else []),
    ]
    atomic_write_text(p.report_dir / f"{p.report_stem}.md", "\n".join(md) + "\n")
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default=DEFAULT_SUITE, help="configs/suite/<name>.yaml")
    ap.add_argument("--seeds", default="0", help="training seeds, e.g. 0,1,2")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation episodes per task")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="a smoke run (2 tasks, 2 demos each)")
    ap.add_argument("--stages", default=",".join(STAGES), help="some of data,train,eval")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="some of direct,mpcot")
    ap.add_argument("--steps", type=int, default=None, help="training steps (rgb_cpu: 3000)")
    ap.add_argument("--ema", type=float, default=0.0, help="optim.ema_decay (0: none)")
    args = ap.parse_args(argv)
    stages, variants = (
        _choice(ap, "--stages", args.stages, STAGES),
        _choice(ap, "--variants", args.variants, VARIANTS),
    )
    if args.steps is not None and args.steps < 1:
        ap.error(f"--steps must be a positive number of training steps, got {args.steps}")
    if not 0.0 <= args.ema < 1.0:
        ap.error(f"--ema must be in [0, 1) (0: no weight average), got {args.ema}")
    suites = sorted(f.stem for f in Path("configs/suite").glob("*.yaml"))
    if args.suite not in suites:
        ap.error(
            f"--suite must name one of {','.join(suites)} (configs/suite/), got {args.suite!r}"
        )
    seeds = [int(s) for s in args.seeds.split(",") if s]
    p = Plan(args.suite, seeds, args.episodes, args.quick, args.steps, args.ema)
    if not args.report_only:
        if "data" in stages:
            stage_data(p)
        for seed in p.seeds:
            for variant in variants:
                if "train" in stages:
                    stage_train(p, variant, seed)
            for variant, k, m, text in CELLS:
                if "eval" in stages and variant in variants:
                    stage_eval(p, variant, seed, k, m, text)
    print(report(p))
    return 0


def _choice(
    ap: argparse.ArgumentParser, flag: str, value: str, allowed: tuple[str, ...]
) -> list[str]:
    try:
        names = parse_arms(value, allowed)
    except ValueError:
        names = []
    if not names:
        ap.error(f"{flag} must name some of {','.join(allowed)}, got {value!r}")
    return names


if __name__ == "__main__":
    sys.exit(main())
