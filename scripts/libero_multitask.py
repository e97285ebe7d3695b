"""One language-conditioned policy for several LIBERO-Object or -Spatial tasks, on held-out states.

Issues 14 and 10.

Stages, each resumable (a finished stage is skipped, an interrupted evaluation resumes at the
episode in flight):

1. ``demos``: scripted demonstrations of each task from its fixed initial states 25-49 with the
   agent-view and wrist images at 64 px (the same sets ``scripts/libero_heldout.py`` makes, so
   task 0's is shared);
2. ``train``: one ``mpcot train experiment=libero_cpu`` run over every task's set
   (``data.path`` + ``data.extra_paths``: each batch holds a share of each task, each task
   with its own instruction), for the direct policy and for MPCoT (the study's path mechanism),
   with OpenVLA's no-op filter (``data.drop_noops=true``: without it MPCoT stalls at the
   expert's pauses, see ``docs/results/libero_heldout.md``); the last checkpoint;
3. ``eval``: the standard protocol (``mpcot eval CKPT --suite SUITE --tasks ...``) on
   the *held-out* initial states 0..N-1 of every task: direct (0, 1), MPCoT (5, 4) and its
   (0, 1); and the language ablation: each task run with the next task's instruction
   (``--instruction``), direct and MPCoT (5, 4).

Writes ``docs/results/libero_multitask.{csv,md}`` (``libero_multitask_spatial.{csv,md}`` with
``--suite libero_spatial``): successes per task and cell with Wilson intervals, pooled over
tasks, paired tests on the same (task, state) episodes.

LIBERO-Spatial (``--suite libero_spatial``) is the suite where the instruction is the whole
task: every task moves a black bowl onto the plate, and the scenes differ only in where the two
bowls stand, so the language ablation asks whether the policy picks the bowl it is told to.

Usage::

    MUJOCO_GL=egl nice .venv/bin/python scripts/libero_multitask.py           # 5 tasks, hours
    MUJOCO_GL=egl nice .venv/bin/python scripts/libero_multitask.py --tasks 0-9 --held-out 10
    MUJOCO_GL=egl nice .venv/bin/python scripts/libero_multitask.py --suite libero_spatial
    .venv/bin/python scripts/libero_multitask.py --report-only
    MUJOCO_GL=egl .venv/bin/python scripts/libero_multitask.py --quick        # a smoke run
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

from mpcot_rl.collectors.libero_expert import SCRIPTED_SUITES as SUITES  # the expert's suites
from mpcot_rl.metrics import atomic_write_text, mcnemar_exact, wilson_interval, write_rows_csv
from mpcot_rl.metrics import cell_dir as metrics_cell_dir
from mpcot_rl.study import DESIGN_CANDIDATES

SIZE, TRAIN_START = 64, 25
ROOT = Path(os.environ.get("MPCOT_LIBERO_MT_OUT", "outputs/libero_multitask"))
DATA = Path(os.environ.get("MPCOT_LIBERO_DATA", "data/libero_scripted"))
DESIGN = "geometry_wta_deep"
# (variant, K, M, instruction): "own" is each task's instruction, "next" the next task's
CELLS: tuple[tuple[str, int, int, str], ...] = (
    ("direct", 0, 1, "own"),
    ("mpcot", 5, 4, "own"),
    ("mpcot", 0, 1, "own"),
    ("direct", 0, 1, "next"),
    ("mpcot", 5, 4, "next"),
)
COLUMNS = (
    "suite",
    "tasks",
    "task_id",
    "variant",
    "train_seed",
    "K",
    "M",
    "instruction",
    "episodes",
    "successes",
)


class Plan:
    def __init__(
        self,
        tasks: list[int],
        demos: int,
        held_out: int,
        steps: int,
        seed: int,
        quick: bool,
        suite: str = SUITES[0],
    ) -> None:
        self.suite = suite
        self.tasks = tasks[:2] if quick else tasks
        self.seed, self.quick = seed, quick
        self.demos = 2 if quick else demos
        self.held_out = 1 if quick else held_out
        self.steps = 4 if quick else steps
        self.root = ROOT / "quick" if quick else ROOT
        self.data_root = self.root / "data" if quick else DATA
        self.report_dir = self.root / "report" if quick else Path("docs/results")
        self.max_steps = 16 if quick else None
        self.name = f"{suite}{self.tasks[0]}-{self.tasks[-1]}x{len(self.tasks)}"
        self.report_name = "libero_multitask" + ("" if suite == SUITES[0] else "_spatial")

    def data(self, task: int) -> Path:
        short = self.suite.removeprefix("libero_")  # object0_..., spatial0_...
        return self.data_root / f"{short}{task}_rgb{SIZE}_from{TRAIN_START}"

    def run_dir(self, variant: str) -> Path:
        return self.root / "runs" / f"{self.name}-{variant}-s{self.seed}"

    def cell_dir(self, variant: str, k: int, m: int, instruction: str) -> Path:
        tag = "" if instruction == "own" else f"_{instruction}"
        return metrics_cell_dir(
            self.root / "cells", f"{self.name}-{variant}-s{self.seed}", (k, m), tag
        )

    def instruction(self, task: int) -> str:
        return json.loads((self.data(task) / "metadata.json").read_text())["instruction"]

    def next_task(self, task: int) -> int:
        i = self.tasks.index(task)
        return self.tasks[(i + 1) % len(self.tasks)]


def stage_demos(p: Plan) -> None:
    from mpcot_rl.collectors.libero_expert import generate_libero_demos
    from mpcot_rl.collectors.storage import read_metadata

    for task in p.tasks:
        meta = p.data(task) / "metadata.json"
        if meta.exists() and int(read_metadata(p.data(task)).get("num_episodes", 0)) >= p.demos:
            continue
        generate_libero_demos(
            p.suite,
            task,
            p.demos,
            p.data(task),
            images=True,
            image_size=SIZE,
            init_state_start=TRAIN_START,
            progress=not p.quick,
        )


def stage_train(p: Plan, variant: str) -> None:
    from mpcot_rl.training import load_config, train

    out = p.run_dir(variant)
    if (out / "DONE").exists():
        return
    extra = ",".join(str(p.data(t)) for t in p.tasks[1:])
    cfg = load_config(
        [
            "experiment=libero_cpu",
            f"task.name={p.suite}",
            f"model={variant}",
            f"data.path={p.data(p.tasks[0])}",
            f"data.extra_paths=[{extra}]",
            f"data.max_episodes={p.demos}",
            "data.drop_noops=true",
            f"seed={p.seed}",
            f"out_dir={out}",
            f"optim.steps={p.steps}",
            f"optim.decay_steps={p.steps}",
            *(DESIGN_CANDIDATES[DESIGN] if variant == "mpcot" else ()),
            *(["checkpoint.every=2", "optim.batch_size=8"] if p.quick else []),
        ]
    )
    t0 = time.perf_counter()
    result = train(cfg, show_progress=not p.quick)
    done = {"seconds": round(time.perf_counter() - t0, 1), "steps": result.steps}
    atomic_write_text(out / "DONE", json.dumps(done) + "\n")


def stage_eval(p: Plan, variant: str, k: int, m: int, instruction: str) -> None:
    from mpcot_rl.libero_eval import evaluate_libero

    out = p.cell_dir(variant, k, m, instruction)
    if (out / "summary.json").exists():
        return
    policy = p.run_dir(variant) / "policy"
    if instruction == "own":
        evaluate_libero(
            policy,
            p.suite,
            tasks=p.tasks,
            trials=p.held_out,
            budget=(k, m),
            workers=2,
            max_steps=p.max_steps,
            out_dir=out,
        )
        return
    # the language ablation: one run per task, each with the next task's instruction
    for task in p.tasks:
        evaluate_libero(
            policy,
            p.suite,
            tasks=[task],
            trials=p.held_out,
            budget=(k, m),
            workers=2,
            max_steps=p.max_steps,
            out_dir=out / f"task{task:02d}",
            instruction=p.instruction(p.next_task(task)),
        )
    atomic_write_text(out / "summary.json", json.dumps({"tasks": p.tasks}) + "\n")


def outcomes(p: Plan, variant: str, k: int, m: int, instruction: str) -> dict[tuple, int]:
    """(task, init state) -> success of one cell, from its per-episode files."""
    from mpcot_rl.libero_eval import finished_episodes

    out = {}
    for task in p.tasks:
        cell = p.cell_dir(variant, k, m, instruction)
        folder = cell if instruction == "own" else cell / f"task{task:02d}"
        for s, row in finished_episodes(folder, task).items():
            if s < p.held_out:
                out[task, s] = int(row["success"])
    return out


def report(p: Plan) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    want = len(p.tasks) * p.held_out
    rows, lines, got_all = [], [], {}
    for variant, k, m, instruction in CELLS:
        got = outcomes(p, variant, k, m, instruction)
        got_all[variant, k, m, instruction] = got
        per_task = []
        for task in p.tasks:
            vals = [v for (t, _), v in got.items() if t == task]
            per_task.append(f"{sum(vals)}/{len(vals)}" if vals else "--")
            if len(vals) == p.held_out:
                rows.append(
                    {
                        "suite": p.suite,
                        "tasks": p.name,
                        "task_id": task,
                        "variant": variant,
                        "train_seed": p.seed,
                        "K": k,
                        "M": m,
                        "instruction": instruction,
                        "episodes": len(vals),
                        "successes": sum(vals),
                    }
                )
        n, s = len(got), sum(got.values())
        pooled = "--"
        if n:
            lo, hi = wilson_interval(s, n)
            pooled = f"{s}/{n} ({100 * s / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}])"
        lines.append(
            f"| {variant} | ({k}, {m}) | {instruction} | {' | '.join(per_task)} | {pooled} |"
        )
    write_rows_csv(p.report_dir / f"{p.report_name}.csv", rows, COLUMNS, extrasaction="raise")
    tests = []
    for a, b in (
        (("direct", 0, 1, "own"), ("mpcot", 5, 4, "own")),
        (("mpcot", 0, 1, "own"), ("mpcot", 5, 4, "own")),
        (("direct", 0, 1, "own"), ("direct", 0, 1, "next")),
        (("mpcot", 5, 4, "own"), ("mpcot", 5, 4, "next")),
    ):
        oa, ob = got_all[a], got_all[b]
        if len(oa) == len(ob) == want:
            keys = sorted(oa)
            t = mcnemar_exact([oa[x] for x in keys], [ob[x] for x in keys])
            tests.append(
                f"- {a[0]} {a[1:3]} {a[3]} instruction vs {b[0]} {b[1:3]} {b[3]}: only the "
                f"first succeeds on {t['n10']} episodes, only the second on {t['n01']}, exact "
                f"McNemar p = {t['p_value']:.3g}."
            )
    costs = []
    for variant in ("direct", "mpcot"):
        done = p.run_dir(variant) / "DONE"
        if done.exists():
            d = json.loads(done.read_text())
            costs.append(f"{variant} training: {d['steps']} steps in {d['seconds'] / 60:.1f} min")
    regen = "scripts/libero_multitask.py" + (" --quick" if p.quick else "")
    regen += f" --tasks {p.tasks[0]}-{p.tasks[-1]}" if not p.quick else ""
    regen += f" --suite {p.suite}" if p.suite != SUITES[0] else ""
    instructions = []
    for task in p.tasks:
        meta = p.data(task) / "metadata.json"
        if meta.exists():
            instructions.append(f'{task}: "{json.loads(meta.read_text())["instruction"]}"')
    md = [
        f"# One policy for {p.suite} tasks {p.tasks[0]}-{p.tasks[-1]}, held-out initial "
        "states (issues 14, 10)",
        "",
        f"Regenerate: `MUJOCO_GL=egl nice .venv/bin/python {regen}` (commit `{commit}`; "
        f"resumable, runs and cells under `{p.root}`).",
        "",
        f"Protocol: {p.demos} scripted demonstrations per task (agent-view and wrist images at "
        f"{SIZE} px, 8-D state, the task's instruction) from the fixed initial states "
        f"{TRAIN_START}-{TRAIN_START + p.demos - 1}; one `mpcot train experiment=libero_cpu` run "
        f"over all {len(p.tasks)} tasks (`data.extra_paths`, {p.steps} steps, "
        "`data.drop_noops=true`, the last checkpoint), direct and MPCoT "
        f"(`{' '.join(DESIGN_CANDIDATES[DESIGN])}`); the standard protocol on the held-out "
        f"states 0-{p.held_out - 1} of every task, the same episodes for every cell; training "
        f"seed {p.seed}. `next`: each task run with the next task's instruction (the language "
        "ablation: what the policy does when told to fetch another object, or another bowl, "
        "in this scene).",
        "",
        "Instructions: " + "; ".join(instructions) + ".",
        "",
        "| variant | (K, M) | instruction | "
        + " | ".join(f"task {t}" for t in p.tasks)
        + " | pooled [95 % CI] |",
        "|---|---|---|" + "---|" * len(p.tasks) + "---|",
        *lines,
        "",
        *(["Paired tests on the same episodes:", "", *tests, ""] if tests else []),
        *(["Costs on this 2-core machine: " + "; ".join(costs) + ".", ""] if costs else []),
    ]
    atomic_write_text(p.report_dir / f"{p.report_name}.md", "\n".join(md) + "\n")
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    from mpcot_rl.libero_eval import parse_task_ids

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--suite", default=SUITES[0], choices=SUITES, help="LIBERO suite")
    ap.add_argument("--tasks", default="0-4", help="task indices in the suite (default 0-4)")
    ap.add_argument("--demos", type=int, default=25, help="scripted demos per task")
    ap.add_argument("--held-out", type=int, default=10, help="held-out initial states per task")
    ap.add_argument("--steps", type=int, default=6000, help="training steps")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="a smoke run (2 demos, 4 steps)")
    args = ap.parse_args(argv)
    tasks = parse_task_ids(args.tasks, num_tasks=10)
    if len(tasks) < 2:
        raise SystemExit(f"--tasks: a multi-task run needs at least 2 tasks, got {tasks}")
    if not 1 <= args.held_out <= TRAIN_START:
        raise SystemExit(
            f"--held-out must be in 1..{TRAIN_START} (states 0..24), got {args.held_out}"
        )
    p = Plan(tasks, args.demos, args.held_out, args.steps, args.seed, args.quick, args.suite)
    if not args.report_only:
        stage_demos(p)
        for variant in ("direct", "mpcot"):
            stage_train(p, variant)
        for cell in CELLS:
            stage_eval(p, *cell)
    print(report(p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
