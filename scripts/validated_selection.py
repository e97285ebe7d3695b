"""Is MPCoT's seed-to-seed collapse a checkpoint lottery? Checkpoints chosen on validation seeds.

``docs/results/m_scaling_power.md`` evaluated the *last* checkpoint of each StackCube-25 run: MPCoT
(5, 8) beat the direct policy on training seed 0 (152 vs 117 of 300), tied on seed 2 and
collapsed on seed 1 (13 of 300) although its validation losses were like the other seeds'. A
behaviour-cloned policy's closed-loop success can move a lot between checkpoints whose losses
are alike, so the last checkpoint is a lottery ticket for both arms. This script retrains both
arms with the same recipe (the study's settings; MPCoT with the design stage's choice
``geometry_wta_deep``), evaluates every 500 steps on 50 *validation* seeds (5000-5049; MPCoT at
(5, 8), direct at (0, 1)) and keeps the best checkpoint (``policy_best``, TorchRL-style periodic
evaluation in ``mpcot train``), then evaluates the chosen checkpoints on 300 *evaluation* seeds
(10000-10299): direct (0, 1), MPCoT (5, 8) and MPCoT (5, 1).

Writes ``docs/results/validated_selection.{csv,md,png}``: the validation curves (what the
last-checkpoint protocol hid) and the paired tests. Resumable: training resumes from its
checkpoint, each evaluation cell writes ``outputs/validated/cells/<name>/summary.json`` and is
skipped when it exists.

With ``--head flow`` both arms use the generative flow-matching head (``policy.head=flow``,
DESIGN.md point 5: every branch decoded from the same fixed noise) instead of the L1 head; the
runs and cells go to ``outputs/validated_flow`` and the report to
``docs/results/validated_selection_flow.{csv,md,png}``, with paired tests against the L1 head's
cells on the same evaluation seeds where those exist.

Usage::

    nice .venv/bin/python scripts/validated_selection.py            # ~100 min on 2 cores
    nice .venv/bin/python scripts/validated_selection.py --head flow
    .venv/bin/python scripts/validated_selection.py --report-only
    .venv/bin/python scripts/validated_selection.py --quick         # a 3-minute smoke run
    # an MPCoT variant on a setting: its own runs, cells and report, the same direct runs
    nice .venv/bin/python scripts/validated_selection.py --setting LiftPegUpright:100 \
        --data-dir data/headroom --extra '...' --variant width1 \
        --mpcot-extra 'reasoner.min_train_width=1'
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from mpcot_rl.evaluation import evaluate_checkpoint
from mpcot_rl.metrics import (
    atomic_write_text,
    cell_dir,
    episode_outcomes,
    mcnemar_text,
    read_records_csv,
    wilson_interval,
)
from mpcot_rl.study import DESIGN_CANDIDATES, Setting, Study, StudyPlan
from mpcot_rl.training import read_scalar_log

SETTING = Setting("StackCube", 25)
SEEDS = (0, 1, 2)
DESIGN = "geometry_wta_deep"
VAL_EVERY, VAL_EPISODES, EPISODES = 500, 50, 300
ARMS = {"direct": (0, 1), "mpcot": (5, 8)}
"""Each arm with the budget its checkpoints are chosen at on validation seeds."""
CELLS: tuple[tuple[str, int, int], ...] = (
    ("direct", 0, 1),
    ("mpcot", 5, 8),
    ("mpcot", 5, 1),
    ("mpcot", 5, 4),
    ("mpcot", 0, 1),
)
"""Evaluation cells of each seed's chosen checkpoints, in the order they are run ((5, 4), the
issue's headline budget, was added in session 6; MPCoT's own (0, 1) bypass, which must come
within 5 points of the direct policy, in session 7)."""


class Plan:
    def __init__(
        self,
        quick: bool,
        head: str = "l1",
        *,
        setting: Setting | None = None,
        data_dir: str | None = None,
        extra: tuple[str, ...] = (),
        episodes: int | None = None,
        val_every: int | None = None,
        val_episodes: int | None = None,
        variant: str | None = None,
        mpcot_extra: tuple[str, ...] = (),
    ) -> None:
        self.quick, self.head = quick, head
        # an MPCoT variant (its own runs and cells, the same direct runs and cells)
        self.variant, self.mpcot_extra = variant, tuple(mpcot_extra)
        default = "outputs/validated" if head == "l1" else f"outputs/validated_{head}"
        root = Path(os.environ.get("MPCOT_VALIDATED_OUT", default))
        self.work = root / "quick" if quick else root
        self.l1_work = Path(os.environ.get("MPCOT_VALIDATED_OUT", "outputs/validated"))
        if quick:
            self.l1_work = self.l1_work / "quick"
        if quick:  # a few demonstrations of the same task
            self.setting = Setting(setting.task, 4) if setting else Setting("StackCube", 5)
        else:
            self.setting = setting or SETTING
        # the README's StackCube-25 protocol keeps its original file and cell names
        self.default_setting = setting is None or setting == SETTING
        self.suffix = "" if head == "l1" else f"_{head}"
        if not self.default_setting:
            self.suffix += f"_{self.setting.name}"
        self.cell_prefix = "" if self.default_setting else f"{self.setting.name}/"
        if variant:
            self.suffix += f"_{variant}"
        self.head_overrides = () if head == "l1" else (f"policy.head={head}",)
        self.extra = tuple(extra)
        from mpcot_rl.envs.tasks import get_task

        # tasks the privileged progress evaluator has no scoring family for train without the
        # progress reward (said in the report)
        self.no_progress = get_task(self.setting.task).progress_family is None
        if self.no_progress:
            self.extra += ("loss.evaluator=none",)
        self.seeds = (0,) if quick else SEEDS
        self.val_every, self.val_episodes = (
            (10, 2) if quick else (val_every or VAL_EVERY, val_episodes or VAL_EPISODES)
        )
        self.episodes = 3 if quick else (episodes or EPISODES)
        self.report_dir = self.work / "report" if quick else Path("docs/results")
        plan = StudyPlan.quick() if quick else StudyPlan.default()
        plan.work_dir = self.work
        plan.data_dir = Path(data_dir or "data/study")
        plan.settings = [self.setting]
        plan.demos_total = max(plan.demos_total, self.setting.demos)
        self.study = Study(plan, show_progress=not quick)
        cli = []
        if not self.default_setting:
            cli += [
                f"--setting {self.setting.task}:{self.setting.demos}",
                f"--data-dir {plan.data_dir}",
            ]
        if extra:
            cli.append("--extra '" + " ".join(extra) + "'")
        if episodes:
            cli.append(f"--episodes {episodes}")
        if val_every:
            cli.append(f"--val-every {val_every}")
        if val_episodes:
            cli.append(f"--val-episodes {val_episodes}")
        if variant:
            cli.append(f"--variant {variant} --mpcot-extra '" + " ".join(mpcot_extra) + "'")
        self.cli_suffix = "".join(" " + c for c in cli)

    def run_dir(self, arm: str, seed: int) -> Path:
        if arm == "mpcot" and self.variant:
            return self.study.run_dir(self.setting, arm, seed, design=self.variant)
        return self.study.run_dir(self.setting, arm, seed)

    def cell_dir(self, arm: str, k: int, m: int, seed: int) -> Path:
        tag = f"{arm}-{self.variant}" if arm == "mpcot" and self.variant else arm
        return cell_dir(self.work / "cells", f"{self.cell_prefix}{tag}-s{seed}", (k, m))

    def base_cell_dir(self, arm: str, k: int, m: int, seed: int) -> Path:
        """The same cell of the plain MPCoT runs (for ``--variant``)."""
        return cell_dir(self.work / "cells", f"{self.cell_prefix}{arm}-s{seed}", (k, m))

    def l1_cell_dir(self, arm: str, k: int, m: int, seed: int) -> Path:
        """The L1 head's cell of the same arm, budget and seed (for ``--head flow``)."""
        return cell_dir(self.l1_work / "cells", f"{self.cell_prefix}{arm}-s{seed}", (k, m))


def train_all(
    p: Plan, seeds: tuple[int, ...] | None = None, arms: tuple[str, ...] = tuple(ARMS)
) -> None:
    for seed in p.seeds if seeds is None else seeds:
        for arm, (k, m) in ARMS.items():
            if arm not in arms:
                continue
            extra = [
                *p.head_overrides,
                *p.extra,
                *(DESIGN_CANDIDATES[DESIGN] if arm == "mpcot" else ()),
                *(p.mpcot_extra if arm == "mpcot" else ()),
                f"eval.every={p.val_every}",
                f"eval.episodes={p.val_episodes}",
                f"eval.budget=[{k},{m}]",
            ]
            design = p.variant if arm == "mpcot" else None
            p.study.train(p.setting, arm, seed, extra, design=design)


def long_dir(p: Plan, steps: int, seed: int) -> Path:
    return p.study.run_dir(p.setting, "mpcot", seed, design=f"long{steps}")


def long_cell(p: Plan, steps: int, seed: int) -> Path:
    return p.work / "cells" / f"mpcot-long{steps}-s{seed}_K5_M8"


def train_and_eval_long(p: Plan, steps: int, seeds: list[int]) -> None:
    """MPCoT trained ``steps`` steps (learning rate decayed over them), evaluated every
    ``steps / 6`` steps on validation seeds; its chosen checkpoint at (5, 8) on evaluation seeds."""
    every = max(1, steps // 6)
    for seed in seeds:
        extra = [
            *DESIGN_CANDIDATES[DESIGN],
            f"optim.steps={steps}",
            f"optim.decay_steps={steps}",
            f"checkpoint.every={every}",
            f"eval.every={every}",
            f"eval.episodes={p.val_episodes}",
            "eval.budget=[5,8]",
        ]
        p.study.train(p.setting, "mpcot", seed, extra, design=f"long{steps}")
        out = long_cell(p, steps, seed)
        if not (out / "summary.json").exists():
            evaluate_checkpoint(
                long_dir(p, steps, seed) / "policy_best",
                episodes=p.episodes,
                workers=2,
                budget=(5, 8),
                out_dir=out,
                latency=False,
                show_progress=not p.quick,
            )


def long_report(p: Plan, steps: int, seeds: list[int]) -> list[str]:
    lines = []
    for seed in seeds:
        run = long_dir(p, steps, seed)
        curve = read_scalar_log(run, "eval/success_once")
        if not curve:
            continue
        best = json.loads((run / "policy_best" / "eval.json").read_text())
        row = [
            f"| {seed} | "
            + ", ".join(f"{st}: {round(v * p.val_episodes)}" for st, v in curve)
            + f" | {best['step']} |"
        ]
        cell = long_cell(p, steps, seed) / "episodes.csv"
        direct = p.cell_dir("direct", 0, 1, seed) / "episodes.csv"
        short = p.cell_dir("mpcot", 5, 8, seed) / "episodes.csv"
        if cell.exists() and direct.exists() and short.exists():
            a = episode_outcomes(read_records_csv(cell))["episode_success_once"]
            d = episode_outcomes(read_records_csv(direct))["episode_success_once"]
            b = episode_outcomes(read_records_csv(short))["episode_success_once"]
            row[0] += f" {sum(a)}/{len(a)} | {sum(b)}/{len(b)} | {sum(d)}/{len(d)} | "
            row[0] += f"{mcnemar_text(b, a)} | {mcnemar_text(d, a)} |"
        else:
            row[0] += " - | - | - | - | - |"
        lines += row
    if not lines:
        return []
    return [
        f"## MPCoT trained {steps} steps (learning rate decayed over them)",
        "",
        f"Validation successes of {p.val_episodes} at each evaluated step, the chosen step, and "
        f"the chosen checkpoint at (5, 8) on the same {p.episodes} evaluation seeds as the "
        "3000-step runs above. Tests: 3000-step MPCoT vs this one, direct vs this one.",
        "",
        f"| train seed | validation curve | chosen | MPCoT {steps} (5, 8) | MPCoT 3000 (5, 8) | "
        f"direct (0, 1) | 3000 vs {steps} | direct vs {steps} |",
        "|---|---|---|---|---|---|---|---|",
        *lines,
        "",
    ]


def eval_all(
    p: Plan, seeds: tuple[int, ...] | None = None, arms: tuple[str, ...] = tuple(ARMS)
) -> None:
    for arm, k, m in CELLS:
        if arm not in arms:
            continue
        for seed in p.seeds if seeds is None else seeds:
            out = p.cell_dir(arm, k, m, seed)
            if (out / "summary.json").exists():
                continue
            evaluate_checkpoint(
                p.run_dir(arm, seed) / "policy_best",
                episodes=p.episodes,
                workers=2,
                budget=(k, m),
                out_dir=out,
                latency=False,
                show_progress=not p.quick,
            )


def outcomes(p: Plan, arm: str, k: int, m: int, seed: int) -> tuple[list[int], list[int]]:
    out = episode_outcomes(read_records_csv(p.cell_dir(arm, k, m, seed) / "episodes.csv"))
    return out["episode_seeds"], out["episode_success_once"]


def _name(arm: str, k: int, m: int) -> str:
    return "direct (0, 1)" if arm == "direct" else f"MPCoT ({k}, {m})"


def report(p: Plan, long: tuple[int, list[int]] | None = None) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    p.report_dir.mkdir(parents=True, exist_ok=True)
    regen = "scripts/validated_selection.py" + (" --quick" if p.quick else "")
    if p.head != "l1":
        regen += f" --head {p.head}"
    regen += p.cli_suffix
    head_text = (
        ""
        if p.head == "l1"
        else f" Action head: `{p.head}` (`policy.head={p.head}`) for both arms."
    )
    if p.extra:
        head_text += f" Both arms also: `{' '.join(p.extra)}`."
    if p.variant:
        head_text += (
            f" MPCoT variant `{p.variant}`: also `{' '.join(p.mpcot_extra)}` (its own runs and "
            "cells; the direct arm's are those of the plain comparison)."
        )
    if p.no_progress:
        head_text += (
            f" {p.setting.task} has no scoring family in the privileged progress evaluator, so "
            "MPCoT trains without the progress reward (`loss.evaluator=none`)."
        )
    md = [
        f"# Checkpoints chosen on validation seeds ({p.setting.name}, issue 9)"
        + ("" if p.head == "l1" else f", {p.head} head"),
        "",
        f"Regenerate: `nice .venv/bin/python {regen}` (commit `{commit}`).{head_text} Both arms "
        "trained with "
        "the study's settings (MPCoT: the design stage's `geometry_wta_deep`, trained at (5, 4)); "
        f"every {p.val_every} steps each run is evaluated on {p.val_episodes} validation seeds "
        "(5000+; MPCoT at (5, 8), direct at (0, 1)) and the best checkpoint is kept "
        "(`eval.every`, `policy_best`; ties keep the earlier step). The chosen checkpoints are "
        f"then evaluated on {p.episodes} evaluation seeds (10000+). success_once throughout.",
        "",
        "## Validation curves (successes of "
        f"{p.val_episodes} validation episodes at each evaluated step)",
        "",
    ]
    curves: dict[tuple[str, int], list[tuple[int, float]]] = {}
    for arm in ARMS:
        for seed in p.seeds:
            curve = read_scalar_log(p.run_dir(arm, seed), "eval/success_once")
            if curve:
                curves[arm, seed] = curve
    steps = sorted({s for c in curves.values() for s, _ in c})
    if curves:
        md += [
            "| run | " + " | ".join(str(s) for s in steps) + " | chosen step | last / best |",
            "|---|" + "---|" * (len(steps) + 2),
        ]
        for (arm, seed), c in curves.items():
            by = dict(c)
            best_rec = json.loads((p.run_dir(arm, seed) / "policy_best" / "eval.json").read_text())
            cells = " | ".join(
                f"{round(by[s] * p.val_episodes)}" if s in by else "-" for s in steps
            )
            last = round(c[-1][1] * p.val_episodes)
            best = round(best_rec["success_once"] * p.val_episodes)
            md.append(f"| {arm} s{seed} | {cells} | {best_rec['step']} | {last} / {best} |")
        md.append("")
    done = [c for c in CELLS if all((p.cell_dir(*c, s) / "episodes.csv").exists() for s in p.seeds)]
    rows: list[dict] = []
    if done:
        per: dict[tuple[int, tuple[str, int, int]], list[int]] = {}
        pooled: dict[tuple[str, int, int], list[int]] = {c: [] for c in done}
        for seed in p.seeds:
            ref = None
            for c in done:
                seeds, ok = outcomes(p, *c, seed)
                assert ref is None or seeds == ref, "cells must share their evaluation seeds"
                ref = seeds
                per[seed, c] = ok
                pooled[c] += ok
                rows.append(
                    {
                        "task": p.setting.task,
                        "demos": p.setting.demos,
                        "variant": c[0],
                        "train_seed": seed,
                        "K": c[1],
                        "M": c[2],
                        "checkpoint": "best_on_validation",
                        "episodes": len(ok),
                        "successes_once": sum(ok),
                    }
                )
        comparisons = [
            (a, b)
            for a, b in (
                (CELLS[0], CELLS[1]),
                (CELLS[2], CELLS[1]),
                (CELLS[0], CELLS[3]),
                (CELLS[2], CELLS[3]),
                (CELLS[0], CELLS[4]),
            )
            if a in done and b in done
        ]
        head = " | ".join(_name(*c) for c in done)
        tests = " | ".join(f"{_name(*a)} vs {_name(*b)}" for a, b in comparisons)
        md += [
            f"## Evaluation seeds 10000-{10000 + p.episodes - 1} (chosen checkpoints)",
            "",
            "Test columns: episodes only the first / only the second variant solved, exact "
            "McNemar p.",
            "",
            f"| train seed | {head} | {tests} |",
            "|---|" + "---|" * (len(done) + len(comparisons)),
        ]
        for seed in p.seeds:
            counts = " | ".join(f"{sum(per[seed, c])}/{len(per[seed, c])}" for c in done)
            ps = " | ".join(mcnemar_text(per[seed, a], per[seed, b]) for a, b in comparisons)
            md.append(f"| {seed} | {counts} | {ps} |")
        pooled_counts = []
        for c in done:
            x, n = sum(pooled[c]), len(pooled[c])
            lo, hi = wilson_interval(x, n)
            pooled_counts.append(f"{x}/{n} ({100 * x / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}])")
        ps = " | ".join(mcnemar_text(pooled[a], pooled[b]) for a, b in comparisons)
        md += [f"| pooled | {' | '.join(pooled_counts)} | {ps} |", ""]
    if p.head != "l1":
        md += head_comparison(p, done)
        md += branch_diagnostics(p)
    if p.variant:
        md += head_comparison(p, done, variant=True)
    if _plot_width(p, commit):
        md += [f"![success vs M](validated_selection{p.suffix}_width.png)", ""]
    if long is not None:
        md += long_report(p, *long)
    missing = [c for c in CELLS if c not in done]
    if missing:
        md += [f"Not yet evaluated: {', '.join(_name(*c) for c in missing)}.", ""]
    p.report_dir.mkdir(parents=True, exist_ok=True)
    text = "\n".join(md)
    atomic_write_text(p.report_dir / f"validated_selection{p.suffix}.md", text)
    if rows:
        with open(p.report_dir / f"validated_selection{p.suffix}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
    if curves:
        _plot(p, curves, commit)
    return text


def head_comparison(
    p: Plan, done: list[tuple[str, int, int]], *, variant: bool = False
) -> list[str]:
    """This head's cells against the L1 head's on the same evaluation seeds (paired); with
    ``variant``, the MPCoT variant's cells against the plain MPCoT runs' instead."""
    lines = []
    for c in done:
        if variant and c[0] != "mpcot":
            continue
        per, pooled_a, pooled_b = [], [], []
        for seed in p.seeds:
            l1 = (p.base_cell_dir if variant else p.l1_cell_dir)(*c, seed) / "episodes.csv"
            if not l1.exists():
                break
            seeds_a, a = outcomes(p, *c, seed)
            ref = episode_outcomes(read_records_csv(l1))
            if ref["episode_seeds"] != seeds_a:
                break
            b = ref["episode_success_once"]
            per.append(f"{sum(a)} vs {sum(b)} ({mcnemar_text(a, b)})")
            pooled_a += a
            pooled_b += b
        else:
            lines.append(
                f"| {_name(*c)} | {' | '.join(per)} | {sum(pooled_a)} vs {sum(pooled_b)} "
                f"({mcnemar_text(pooled_a, pooled_b)}) |"
            )
    if not lines:
        return []
    seeds = " | ".join(f"seed {s}" for s in p.seeds)
    if variant:
        return [
            f"## MPCoT `{' '.join(p.mpcot_extra)}` ({p.variant}) against plain MPCoT",
            "",
            f"Successes of {p.episodes} of the variant vs the plain MPCoT runs (same recipe, "
            "arm, budget, seeds and evaluation episodes); in brackets episodes only the variant "
            "/ only the plain runs solved and the exact McNemar p.",
            "",
            f"| cell | {seeds} | pooled |",
            "|---|" + "---|" * (len(p.seeds) + 1),
            *lines,
            "",
        ]
    return [
        f"## {p.head} head against the L1 head (same arm, budget, seeds and evaluation episodes)",
        "",
        f"Successes of {p.episodes} with the {p.head} head vs with the L1 head "
        f"(`{p.l1_work}`); in brackets episodes only the {p.head} / only the L1 policy solved "
        "and the exact McNemar p.",
        "",
        f"| cell | {seeds} | pooled |",
        "|---|" + "---|" * (len(p.seeds) + 1),
        *lines,
        "",
    ]


def branch_diagnostics(p: Plan, sequences: int = 512) -> list[str]:
    """Do the branches of the chosen MPCoT checkpoints decode different actions? (5, 8), on
    held-out demonstration states (episodes the runs did not train on), the L1 head's runs
    beside this head's: path spread, branch action spread (mean pairwise L1 between branch
    chunks) and the aggregate's L1 to the expert, both in normalised action units."""
    from mpcot_rl.collectors.storage import load_demos
    from mpcot_rl.evaluation import path_statistics
    from mpcot_rl.policy import load_policy

    demo_dir = p.study.demo_path(p.setting.task)
    if not (demo_dir / "storage").exists():
        return []
    storage, _ = load_demos(demo_dir)
    total = int(storage[:]["episode"].max()) + 1
    held_out = list(range(p.setting.demos, total))
    if not held_out:
        return []
    lines = []
    for head, work in (("l1", p.l1_work), (p.head, p.work)):
        for seed in p.seeds:
            run = work / "runs" / p.setting.name / f"mpcot-s{seed}" / "policy_best"
            if not (run / "model.safetensors").exists():
                continue
            policy = load_policy(run)
            v = path_statistics(policy, demo_dir, [(5, 8)], sequences=sequences, episodes=held_out)[
                (5, 8)
            ]
            lines.append(
                f"| {head} | {seed} | {v['path_spread']:.2f} | {v['branch_action_l1']:.3f} | "
                f"{v['aggregate_l1']:.3f} | {v['path_consistency']:.2f} "
                f"({v['path_consistency_chance']:.2f}) |"
            )
    if not lines:
        return []
    return [
        "## Do the branches decode different actions? (chosen MPCoT checkpoints, (5, 8))",
        "",
        f"{sequences} states of held-out demonstrations (episodes {held_out[0]}-{held_out[-1]}"
        f" of the set; training used the first {p.setting.demos}). Branch action spread: mean "
        "pairwise L1 between the 8 branch chunks; aggregate L1: the decoded aggregate against "
        "the expert chunk (normalised units, both). Consistency: how often the scorer's top "
        "path has the best action + endpoint return against the expert (chance in brackets).",
        "",
        "| head | train seed | path spread | branch action spread | aggregate L1 | consistency |",
        "|---|---|---|---|---|---|",
        *lines,
        "",
    ]


def _plot_width(p: Plan, commit: str) -> bool:
    """Success vs M at K = 5 per training seed, this head solid (and, for another head, the L1
    head dashed), with this head's direct policy as a dotted level; False when no cell is there
    yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def rate(cell: Path) -> float | None:
        f = cell / "summary.json"
        return 100 * json.loads(f.read_text())["success_once"] if f.exists() else None

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    drawn = False
    for seed in p.seeds:
        heads = [(p.head, p.cell_dir, "o-")]
        if p.head != "l1":
            heads.append(("l1", p.l1_cell_dir, "s--"))
        for head, cell_of, style in heads:
            pts = [(m, rate(cell_of("mpcot", 5, m, seed))) for m in (1, 4, 8)]
            pts = [(m, r) for m, r in pts if r is not None]
            if pts:
                drawn = True
                ax.plot(*zip(*pts, strict=True), style, color=f"C{seed}",
                        label=f"MPCoT {head} seed {seed}")  # fmt: skip
            direct = rate(p.cell_dir("direct", 0, 1, seed))
            if direct is not None and head == p.head:
                ax.axhline(direct, color=f"C{seed}", ls=":", lw=1)
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xticks([1, 4, 8])
    ax.set_xlabel("M (paths) at K = 5")
    ax.set_ylabel(f"success_once % ({p.episodes} evaluation episodes)")
    vs = " (solid) vs L1 head (dashed)" if p.head != "l1" else ""
    ax.set_title(f"{p.setting.name}: {p.head} head{vs}; dotted: {p.head} direct ({commit})")
    ax.title.set_fontsize(8)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p.report_dir / f"validated_selection{p.suffix}_width.png", dpi=110)
    plt.close(fig)
    return True


def _plot(p: Plan, curves: dict, commit: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for (arm, seed), c in curves.items():
        ax.plot(
            [s for s, _ in c],
            [100 * v for _, v in c],
            "o-" if arm == "mpcot" else "s--",
            color=f"C{seed}",
            label=f"{_name(arm, *ARMS[arm])} seed {seed}",
        )
    ax.set_xlabel("training step")
    ax.set_ylabel(f"success_once % ({p.val_episodes} validation episodes)")
    head = "" if p.head == "l1" else f", {p.head} head"
    ax.set_title(f"{p.setting.name}{head}: closed-loop success along training ({commit})")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(p.report_dir / f"validated_selection{p.suffix}.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="a few-minute smoke run (StackCube-5)")
    ap.add_argument(
        "--long-steps", type=int, default=0, help="also train MPCoT this many steps (e.g. 6000)"
    )
    ap.add_argument("--long-seeds", default="0", help="training seeds of the longer MPCoT runs")
    ap.add_argument(
        "--head",
        default="l1",
        choices=("l1", "flow"),
        help="action head of both arms (flow: the generative head; its own outputs and report)",
    )
    ap.add_argument(
        "--setting",
        default=None,
        help="TASK:DEMOS to run instead of StackCube:25 (its own cells and report)",
    )
    ap.add_argument("--data-dir", default=None, help="demonstration sets (data/study)")
    ap.add_argument("--extra", default="", help="training overrides of both arms (the recipe)")
    ap.add_argument("--episodes", type=int, default=None, help=f"evaluation episodes ({EPISODES})")
    ap.add_argument(
        "--val-every", type=int, default=None, help=f"steps between validations ({VAL_EVERY})"
    )
    ap.add_argument(
        "--val-episodes", type=int, default=None, help=f"validation episodes ({VAL_EPISODES})"
    )
    ap.add_argument(
        "--variant",
        default=None,
        help="name of an MPCoT variant (its own runs, cells and report; the direct arm is "
        "shared), e.g. width1 with --mpcot-extra 'reasoner.min_train_width=1'",
    )
    ap.add_argument("--mpcot-extra", default="", help="the variant's MPCoT-only overrides")
    ap.add_argument(
        "--arms",
        default=",".join(ARMS),
        help="arms to train and evaluate, comma-separated (default: both; 'mpcot' leaves the "
        "direct arm's runs and cells as they are on disk, the report reads what exists)",
    )
    args = ap.parse_args(argv)
    arms = tuple(a for a in args.arms.split(",") if a)
    bad = sorted(set(arms) - set(ARMS))
    if bad or not arms:
        ap.error(f"--arms must name some of {', '.join(ARMS)}, got {args.arms!r}")
    if bool(args.variant) != bool(args.mpcot_extra.strip()):
        ap.error("--variant and --mpcot-extra go together")
    if args.variant and not args.variant.replace("_", "").isalnum():
        ap.error(f"--variant must be a short name of letters, digits and _, got {args.variant!r}")
    setting = None
    if args.setting:
        task, _, demos = args.setting.partition(":")
        if not demos.isdigit() or int(demos) < 2:
            ap.error(f"--setting must be TASK:DEMOS with DEMOS >= 2, got {args.setting!r}")
        setting = Setting(task, int(demos))
    for name in ("episodes", "val_every", "val_episodes"):
        value = getattr(args, name)
        if value is not None and value < 1:
            ap.error(f"--{name.replace('_', '-')} must be >= 1, got {value}")
    p = Plan(
        args.quick,
        args.head,
        setting=setting,
        data_dir=args.data_dir,
        extra=tuple(args.extra.split()),
        episodes=args.episodes,
        val_every=args.val_every,
        val_episodes=args.val_episodes,
        variant=args.variant,
        mpcot_extra=tuple(args.mpcot_extra.split()),
    )
    if set(arms) != set(ARMS):
        p.cli_suffix += f" --arms {','.join(arms)}"
    long = None
    if args.long_steps > 0:
        long = (args.long_steps, [int(x) for x in args.long_seeds.split(",") if x])
    if not args.report_only:
        # seed by seed, so that an interrupted run leaves whole seeds (trained and evaluated)
        for seed in p.seeds:
            train_all(p, (seed,), arms)
            eval_all(p, (seed,), arms)
        if long is not None:
            train_and_eval_long(p, *long)
    print(report(p, long))
    return 0


if __name__ == "__main__":
    sys.exit(main())
