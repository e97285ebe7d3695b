"""A LIBERO-Object or -Spatial task from scripted demonstrations, on held-out states (issue 14).

Stages, each resumable (a finished stage is skipped, an interrupted evaluation resumes at the
episode in flight):

1. ``demos``: scripted demonstrations of one LIBERO-Object (or, with ``--suite
   libero_spatial``, LIBERO-Spatial) task from fixed initial states 25-49 (``mpcot demos --task
   libero_object --libero-task N --seed-start 25``), with the
   agent-view and wrist images at 64 px;
2. ``train``: ``mpcot train experiment=libero_cpu`` for the direct policy and for MPCoT (the
   study's path mechanism, ``geometry_wta_deep``, trained at (5, 4)); the last checkpoint is
   evaluated: LIBERO has no seeds outside its 50 fixed states to choose a checkpoint on;
3. ``eval``: the standard protocol (``mpcot eval CKPT --suite libero_object --tasks N``) on the
   *held-out* initial states 0-24, direct at (0, 1), MPCoT at (5, 4) and at its own (0, 1).

Writes ``docs/results/libero_heldout.{csv,md}`` (``libero_heldout_spatial.{csv,md}`` for
LIBERO-Spatial): successes per cell with Wilson intervals, the
paired test on the same initial states, the costs (seconds per demo, per training run, per
evaluation episode).

Usage::

    MUJOCO_GL=egl nice .venv/bin/python scripts/libero_heldout.py          # ~50 min on 2 cores
    MUJOCO_GL=egl nice .venv/bin/python scripts/libero_heldout.py --suite libero_spatial
    .venv/bin/python scripts/libero_heldout.py --report-only
    MUJOCO_GL=egl .venv/bin/python scripts/libero_heldout.py --quick       # a smoke run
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

TASK_ID, SIZE = 0, 64
TRAIN_START, TRAIN_STATES, HELD_OUT = 25, 25, 25
ROOT = Path(os.environ.get("MPCOT_LIBERO_OUT", "outputs/libero_heldout"))
DATA = Path(os.environ.get("MPCOT_LIBERO_DATA", "data/libero_scripted"))
DESIGN = "geometry_wta_deep"
"""The study's path mechanism (``mpcot_rl.study.DESIGN_CANDIDATES``); ``--design`` picks another
candidate, whose runs and cells get its name."""
CELLS: tuple[tuple[str, int, int], ...] = (("direct", 0, 1), ("mpcot", 5, 4), ("mpcot", 0, 1))
COLUMNS = (
    "suite",
    "task_id",
    "variant",
    "design",
    "drop_noops",
    "train_seed",
    "K",
    "M",
    "init_states",
    "episodes",
    "successes",
)


class Plan:
    def __init__(
        self,
        quick: bool,
        task_id: int,
        seed: int,
        design: str = DESIGN,
        drop_noops: bool = False,
        suite: str = SUITES[0],
    ) -> None:
        self.quick, self.task_id, self.seed, self.design = quick, task_id, seed, design
        self.suite = suite
        self.report_name = "libero_heldout" + ("" if suite == SUITES[0] else "_spatial")
        self.drop_noops = drop_noops
        self.root = ROOT / "quick" if quick else ROOT
        self.demos = 2 if quick else TRAIN_STATES
        self.held_out = 1 if quick else HELD_OUT
        self.data = (self.root / "data" if quick else DATA) / (
            f"{suite.removeprefix('libero_')}{task_id}_rgb{SIZE}_from{TRAIN_START}"
        )
        self.report_dir = self.root / "report" if quick else Path("docs/results")
        self.quick_overrides = (
            ["optim.steps=4", "optim.decay_steps=4", "checkpoint.every=2", "optim.batch_size=4"]
            if quick
            else []
        )
        self.max_steps = 16 if quick else None

    def tag(self, variant: str, design: str | None = None, drop: bool | None = None) -> str:
        """Run name: the default design and data keep the plain ``mpcot`` / ``direct`` names."""
        design = self.design if design is None else design
        drop = self.drop_noops if drop is None else drop
        if variant == "mpcot" and design != DESIGN:
            variant = f"mpcot-{design}"
        if drop:
            variant += "-nonoop"
        return f"{self.suite}{self.task_id}-{variant}-s{self.seed}"

    def run_dir(self, variant: str, design: str | None = None, drop: bool | None = None) -> Path:
        return self.root / "runs" / self.tag(variant, design, drop)

    def cell_dir(
        self, variant: str, k: int, m: int, design: str | None = None, drop: bool | None = None
    ) -> Path:
        return metrics_cell_dir(self.root / "cells", self.tag(variant, design, drop), (k, m))


def stage_demos(p: Plan) -> dict:
    from mpcot_rl.collectors.libero_expert import generate_libero_demos
    from mpcot_rl.collectors.storage import read_metadata

    if (p.data / "metadata.json").exists():
        meta = read_metadata(p.data)
        if int(meta.get("num_episodes", 0)) >= p.demos:
            return meta
    return generate_libero_demos(
        p.suite,
        p.task_id,
        p.demos,
        p.data,
        images=True,
        image_size=SIZE,
        init_state_start=TRAIN_START,
        progress=True,
    )


def stage_train(p: Plan, variant: str) -> Path:
    from mpcot_rl.training import load_config, train

    out = p.run_dir(variant)
    if (out / "DONE").exists():
        return out / "policy"
    cfg = load_config(
        [
            "experiment=libero_cpu",
            f"task.name={p.suite}",
            f"model={variant}",
            f"data.path={p.data}",
            f"seed={p.seed}",
            f"out_dir={out}",
            *(DESIGN_CANDIDATES[p.design] if variant == "mpcot" else ()),
            *(["data.drop_noops=true"] if p.drop_noops else []),
            *p.quick_overrides,
        ]
    )
    t0 = time.perf_counter()
    result = train(cfg, show_progress=not p.quick)
    atomic_write_text(
        out / "DONE",
        json.dumps(
            {
                "seconds": round(time.perf_counter() - t0, 1),
                "steps": result.steps,
                "samples_per_second": result.samples_per_second,
            }
        )
        + "\n",
    )
    return result.policy_path


def stage_eval(p: Plan, variant: str, k: int, m: int) -> dict:
    from mpcot_rl.libero_eval import evaluate_libero

    out = p.cell_dir(variant, k, m)
    if (out / "summary.json").exists():
        return json.loads((out / "summary.json").read_text())
    return evaluate_libero(
        p.run_dir(variant) / "policy",
        p.suite,
        tasks=[p.task_id],
        trials=p.held_out,
        budget=(k, m),
        workers=2,
        max_steps=p.max_steps,
        out_dir=out,
    )


def outcomes(
    p: Plan, variant: str, k: int, m: int, design: str | None = None, drop: bool = False
) -> dict[int, int]:
    """Init state -> success of one cell, from its per-episode files."""
    from mpcot_rl.libero_eval import finished_episodes

    rows = finished_episodes(p.cell_dir(variant, k, m, design, drop), p.task_id)
    return {s: int(r["success"]) for s, r in rows.items() if s < p.held_out}


def arms_on_disk(p: Plan) -> list[tuple[str, str | None, bool]]:
    """``(variant, design, drop_noops)`` of every run on disk: the plain data first, direct
    before MPCoT, the default design first."""
    order = sorted(DESIGN_CANDIDATES, key=lambda d: (d != DESIGN, list(DESIGN_CANDIDATES).index(d)))
    arms: list[tuple[str, str | None, bool]] = []
    for drop in (False, True):
        candidates = [("direct", None)] + [("mpcot", d) for d in order]
        for variant, design in candidates:
            if (p.run_dir(variant, design or DESIGN, drop) / "DONE").exists():
                arms.append((variant, design, drop))
    return arms


def cells_on_disk(p: Plan, variant: str, design: str, drop: bool) -> list[tuple[int, int]]:
    """Budgets of an arm's evaluated cells on disk, e.g. extra ones run with
    ``mpcot eval RUN/policy --suite libero_object --tasks N --trials 25 --budget K,M
    --out CELLS/<run>_K<K>_M<M>``."""
    prefix = p.tag(variant, design, drop) + "_K"
    out = []
    for cell in (p.root / "cells").glob(f"{prefix}*_M*"):
        k, _, m = cell.name[len(prefix) :].partition("_M")
        if k.isdigit() and m.isdigit() and (cell / "summary.json").exists():
            out.append((int(k), int(m)))
    return out


def _label(variant: str, design: str | None, drop: bool) -> str:
    return variant + (f" {design}" if design else "") + (" (no-ops dropped)" if drop else "")


def report(p: Plan) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    arms = arms_on_disk(p) or [("direct", None, p.drop_noops), ("mpcot", p.design, p.drop_noops)]
    cells = []
    for v, d, drop in arms:
        budgets = [(k, m) for cv, k, m in CELLS if cv == v]
        budgets += sorted(set(cells_on_disk(p, v, d or DESIGN, drop)) - set(budgets))
        cells += [(v, k, m, d, drop) for k, m in budgets]
    rows, lines = [], []
    for variant, k, m, design, drop in cells:
        got = outcomes(p, variant, k, m, design or DESIGN, drop)
        name = f"{design or '-'} | {'yes' if drop else 'no'}"
        if len(got) < p.held_out:
            lines.append(
                f"| {variant} | {name} | ({k}, {m}) | {len(got)}/{p.held_out} run | -- | -- |"
            )
            continue
        n, s = len(got), sum(got.values())
        lo, hi = wilson_interval(s, n)
        cell = p.cell_dir(variant, k, m, design or DESIGN, drop)
        summary = json.loads((cell / "summary.json").read_text())
        rows.append(
            {
                "suite": p.suite,
                "task_id": p.task_id,
                "variant": variant,
                "design": design or "",
                "drop_noops": int(drop),
                "train_seed": p.seed,
                "K": k,
                "M": m,
                "init_states": f"0-{p.held_out - 1}",
                "episodes": n,
                "successes": s,
            }
        )
        lines.append(
            f"| {variant} | {name} | ({k}, {m}) | {s}/{n} | {100 * s / n:.0f} % "
            f"[{100 * lo:.0f}, {100 * hi:.0f}] | {summary.get('episodes_per_hour', 0):.0f} |"
        )
    write_rows_csv(p.report_dir / f"{p.report_name}.csv", rows, COLUMNS, extrasaction="raise")
    tests = []
    for variant, design, drop in arms:
        if variant != "mpcot":
            continue
        pairs = [(("direct", 0, 1, DESIGN, drop), ("mpcot", 5, 4, design, drop))]
        pairs.append((("mpcot", 0, 1, design, drop), ("mpcot", 5, 4, design, drop)))
        for a, b in pairs:
            oa, ob = outcomes(p, *a), outcomes(p, *b)
            if len(oa) == len(ob) == p.held_out:
                keys = sorted(oa)
                t = mcnemar_exact([oa[s] for s in keys], [ob[s] for s in keys])
                la = _label(a[0], a[3] if a[0] == "mpcot" else None, drop)
                tests.append(
                    f"- {la} {a[1:3]} vs {_label('mpcot', design, drop)} (5, 4): only the "
                    f"first succeeds on {t['n10']} states, only the second on {t['n01']}, "
                    f"exact McNemar p = {t['p_value']:.3g}."
                )
    meta_file = p.data / "metadata.json"
    meta = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    costs = []
    if meta:
        run = meta.get("last_run", {})
        costs.append(
            f"demos: {meta.get('num_episodes')} scripted episodes from initial states "
            f"{TRAIN_START}-{TRAIN_START + p.demos - 1}, success rate "
            f"{meta.get('success_rate', 0):.2f}, {run.get('seconds_per_episode', 0):.1f} s per "
            f"episode with {SIZE} px images"
        )
    for variant, design, drop in arms:
        done = p.run_dir(variant, design or DESIGN, drop) / "DONE"
        if not done.exists():  # --report-only before anything was trained
            continue
        d = json.loads(done.read_text())
        costs.append(
            f"{_label(variant, design, drop)} training: {d['steps']} steps in "
            f"{d['seconds'] / 60:.1f} min"
        )
    regen = "scripts/libero_heldout.py" + (" --quick" if p.quick else "")
    regen += f" --suite {p.suite}" if p.suite != SUITES[0] else ""
    others = sorted(
        {
            (" --design " + d if d and d != DESIGN else "") + (" --drop-noops" if drop else "")
            for _, d, drop in arms
        }
        - {""}
    )
    regen_more = "".join(f"; `... {o.strip()}`" for o in others)
    designs = list(dict.fromkeys(d for _, d, _ in arms if d))
    md = [
        f"# {p.suite} task {p.task_id} from scripted demonstrations, held-out initial states "
        "(issue 14)",
        "",
        f"Regenerate: `MUJOCO_GL=egl nice .venv/bin/python {regen}`{regen_more} (commit "
        f"`{commit}`; resumable, runs and cells under `{p.root}`).",
        "",
        f"Protocol: {p.demos} scripted demonstrations (agent-view and wrist images at {SIZE} px, "
        f"8-D proprioceptive state, the task's instruction) from the fixed initial states "
        f"{TRAIN_START}-{TRAIN_START + p.demos - 1}; `mpcot train experiment=libero_cpu` "
        "(the last checkpoint: LIBERO has no states outside its 50 fixed ones to "
        "choose a checkpoint on); MPCoT with one of the study's path-mechanism candidates "
        "(`mpcot_rl.study.DESIGN_CANDIDATES`: "
        + "; ".join(f"{d}: `{' '.join(DESIGN_CANDIDATES[d])}`" for d in designs)
        + "); `no-ops dropped`: trained with `data.drop_noops=true` (OpenVLA's filter of steps "
        "with no arm motion and an unchanged gripper command). Evaluation: the standard "
        "protocol (10 settle steps, the suite's step limit, success from the task's predicates) "
        f"on the held-out initial states 0-{p.held_out - 1}, the same states for every cell; "
        f"training seed {p.seed}.",
        "",
        "| variant | design | no-ops dropped | (K, M) | successes | rate [95 % CI] | "
        "episodes / hour |",
        "|---|---|---|---|---|---|---|",
        *lines,
        "",
        *(["Paired tests on the same initial states:", "", *tests, ""] if tests else []),
        *(["Costs on this 2-core machine: " + "; ".join(costs) + ".", ""] if costs else []),
    ]
    atomic_write_text(p.report_dir / f"{p.report_name}.md", "\n".join(md) + "\n")
    return "\n".join(md)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="a smoke run (2 demos, 4 steps)")
    ap.add_argument("--suite", default=SUITES[0], choices=SUITES, help="LIBERO suite")
    ap.add_argument("--task-id", type=int, default=TASK_ID, help="task index in the suite")
    ap.add_argument("--seed", type=int, default=0, help="training seed")
    ap.add_argument(
        "--design",
        default=DESIGN,
        choices=sorted(DESIGN_CANDIDATES),
        help=f"MPCoT's path-mechanism candidate ({DESIGN}); the direct runs are shared",
    )
    ap.add_argument(
        "--drop-noops",
        action="store_true",
        help="train both arms with data.drop_noops=true (own runs and cells)",
    )
    args = ap.parse_args(argv)
    p = Plan(args.quick, args.task_id, args.seed, args.design, args.drop_noops, args.suite)
    if not args.report_only:
        stage_demos(p)
        for variant in ("direct", "mpcot"):
            stage_train(p, variant)
        for variant, k, m in CELLS:
            stage_eval(p, variant, k, m)
    print(report(p))
    return 0


if __name__ == "__main__":
    sys.exit(main())
