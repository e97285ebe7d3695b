"""Is the M = 1 -> 8 gain of the StackCube-25 checkpoints real? A powered paired test (issue 9).

The selection stage (``docs/results/path_selection.md``) measured, on 100 evaluation episodes
per training seed, K = 5 soft success of 25.0 / 25.7 / 27.0 / 29.3 % at M = 1 / 2 / 4 / 8:
monotone in every seed, but 21 vs 34 discordant episodes (McNemar p = 0.10). This script
evaluates the same three checkpoints at (5, 1) and (5, 8) on 300 evaluation seeds each
(10000-10299; the first 100 repeat the cached cells, a determinism check) and writes
``docs/results/m_scaling_power.{csv,md}``.

Resumable: each (seed, M) cell writes ``outputs/m_power/s{seed}_M{M}/summary.json`` and is
skipped when it exists.

Usage::

    nice .venv/bin/python scripts/m_scaling_power.py            # ~45 min on 2 cores
    .venv/bin/python scripts/m_scaling_power.py --report-only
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
    episode_outcomes,
    mcnemar_text,
    read_records_csv,
    wilson_interval,
)

RUNS = Path("outputs/study/runs/StackCube-25")
OUT = Path(os.environ.get("MPCOT_M_POWER_OUT", "outputs/m_power"))
SEEDS = (0, 1, 2)
CELLS: tuple[tuple[int, str], ...] = (
    (1, "soft"),
    (4, "soft"),
    (8, "soft"),
    (8, "uniform"),
    (1, "zero_code"),
)
"""(M, aggregation) at K = 5. M = 4 is the training width; uniform at M = 8 averages the paths
without the scorer: if it matches soft, the gain along M comes from averaging the paths, not
from weighting them. ``zero_code`` is the control for what averaging does: one path at K = 5
whose code is zero (the same checkpoint with ``code_scale = 0``; its inference codes are a pure
function of it). If it matches M = 8, averaging more paths only cancels the code offset a
single path carries. A cell whose runs are missing is left out of the report."""
EPISODES = 300


DIRECT = (0, "direct")
"""The direct policy (no reasoning, (0, 1)) of the same seed, trained on the same 25 demos with
the study's settings (``mpcot study``'s ``direct`` variant), as a cell of its own."""


def cell_dir(seed: int, m: int, agg: str) -> Path:
    if (m, agg) == DIRECT:
        return OUT / f"s{seed}_direct"
    return OUT / (f"s{seed}_M{m}" if agg == "soft" else f"s{seed}_M{m}_{agg}")


def zero_code_policy(seed: int) -> Path:
    """A copy of the seed's MPCoT checkpoint with ``code_scale = 0`` (same weights)."""
    import shutil

    src, dst = RUNS / f"mpcot-s{seed}" / "policy", OUT / "zero_code" / f"s{seed}"
    if not (dst / "config.json").exists():
        dst.mkdir(parents=True, exist_ok=True)
        for name in ("model.safetensors", "task.json"):
            shutil.copy2(src / name, dst / name)
        cfg = json.loads((src / "config.json").read_text())
        cfg["config"]["code_scale"] = 0.0
        atomic_write_text(dst / "config.json", json.dumps(cfg, indent=2) + "\n")
    return dst


def direct_policy(seed: int) -> Path:
    """Trains (or finds in the study's cache) the direct policy of ``seed``."""
    from mpcot_rl.study import Setting, Study, StudyPlan

    return Study(StudyPlan.default(), show_progress=False).train(
        Setting("StackCube", 25), "direct", seed
    )


def run_cells(episodes: int) -> None:
    for seed in SEEDS:
        for m, agg in (*CELLS, DIRECT):
            out = cell_dir(seed, m, agg)
            if (out / "summary.json").exists():
                continue
            if (m, agg) == DIRECT:
                evaluate_checkpoint(
                    direct_policy(seed), episodes=episodes, workers=2, out_dir=out, latency=False
                )
                continue
            zero = agg == "zero_code"
            evaluate_checkpoint(
                zero_code_policy(seed) if zero else RUNS / f"mpcot-s{seed}" / "policy",
                episodes=episodes,
                workers=2,
                budget=(5, m),
                aggregation="soft" if zero else agg,
                out_dir=out,
                latency=False,
            )


def outcomes(seed: int, m: int, agg: str) -> tuple[list[int], list[int]]:
    out = episode_outcomes(read_records_csv(cell_dir(seed, m, agg) / "episodes.csv"))
    return out["episode_seeds"], out["episode_success_once"]


def report() -> None:
    cells = [
        c
        for c in (DIRECT, *CELLS)
        if all((cell_dir(s, *c) / "episodes.csv").exists() for s in SEEDS)
    ]
    rows, lines, repro = [], [], []
    pooled: dict[tuple[int, str], list[int]] = {c: [] for c in cells}
    per: dict[tuple[int, tuple[int, str]], list[int]] = {}
    for seed in SEEDS:
        seeds0 = None
        for m, agg in cells:
            seeds, ok = outcomes(seed, m, agg)
            assert seeds0 is None or seeds == seeds0, "cells must share their evaluation seeds"
            seeds0 = seeds
            per[seed, (m, agg)] = ok
            pooled[m, agg] += ok
            rows.append(
                {
                    "task": "StackCube",
                    "demos": 25,
                    "variant": "direct" if (m, agg) == DIRECT else "mpcot",
                    "train_seed": seed,
                    "K": 0 if (m, agg) == DIRECT else 5,
                    "M": 1 if (m, agg) == DIRECT else m,
                    "aggregation": "soft" if (m, agg) == DIRECT else agg,
                    "episodes": len(ok),
                    "successes_once": sum(ok),
                }
            )
            cached = RUNS / f"mpcot-s{seed}" / "cells" / f"evaluation_K5_M{m}_{agg}_n100.json"
            if (m, agg) != DIRECT and cached.exists():
                old = json.loads(cached.read_text())
                pairs = list(zip(old["episode_success_once"], ok, strict=False))
                same = sum(int(a == b) for a, b in pairs)
                repro.append(
                    f"s{seed} (5, {m}) {agg}: {same}/{len(pairs)} episodes with the same outcome "
                    "as the cached cell"
                )
    comparisons = [
        (a, b)
        for a, b in (
            (DIRECT, (8, "soft")),
            ((1, "soft"), (8, "soft")),
            ((4, "soft"), (8, "soft")),
            ((1, "zero_code"), (8, "soft")),
            ((8, "soft"), (8, "uniform")),
        )
        if a in cells and b in cells
    ]

    def name(c: tuple[int, str]) -> str:
        if c == DIRECT:
            return "direct (0, 1)"
        return f"MPCoT (5, {c[0]}) {c[1].replace('_', ' ')}"

    head = " | ".join(name(c) for c in cells)
    tests = " | ".join(f"{name(a)} vs {name(b)}" for a, b in comparisons)
    for seed in SEEDS:
        counts = " | ".join(f"{sum(per[seed, c])}/{len(per[seed, c])}" for c in cells)
        ps = " | ".join(mcnemar_text(per[seed, a], per[seed, b]) for a, b in comparisons)
        lines.append(f"| {seed} | {counts} | {ps} |")
    pooled_counts = []
    for c in cells:
        x, n = sum(pooled[c]), len(pooled[c])
        lo, hi = wilson_interval(x, n)
        pooled_counts.append(f"{x}/{n} ({100 * x / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}])")
    ps = " | ".join(mcnemar_text(pooled[a], pooled[b]) for a, b in comparisons)
    lines.append(f"| pooled | {' | '.join(pooled_counts)} | {ps} |")
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    n_seeds = len(pooled[cells[0]]) // len(SEEDS)
    md = [
        "# Does more width help? A powered paired test along M (StackCube-25)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/m_scaling_power.py` (commit `{commit}`; "
        "needs the selection stage's checkpoints in `outputs/study/runs/StackCube-25`). "
        f"MPCoT at K = 5; evaluation seeds 10000-{10000 + n_seeds - 1} per training seed; "
        "success_once. The direct policy of each seed is trained on the same 25 demos with the "
        "study's settings (`outputs/study/runs/StackCube-25/direct-s*`). "
        "Test columns: episodes only the first / only the second variant solved, exact McNemar p.",
        "",
        f"| train seed | {head} | {tests} |",
        "|---|" + "---|" * (len(cells) + len(comparisons)),
        *lines,
        "",
        "Determinism check (the first 100 seeds were evaluated before, in the selection stage):",
        "",
        *[f"- {r}" for r in repro],
        "",
    ]
    Path("docs/results").mkdir(parents=True, exist_ok=True)
    atomic_write_text(Path("docs/results/m_scaling_power.md"), "\n".join(md))
    with open("docs/results/m_scaling_power.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    _plot(per, cells, commit)
    print("\n".join(md))


def _plot(per: dict, cells: list, commit: str) -> None:
    """Success vs M per training seed (soft), the zero-code path and the direct policy."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    widths = [m for m, agg in cells if agg == "soft"]
    for i, seed in enumerate(SEEDS):
        color = f"C{i}"
        rates = [100 * sum(per[seed, (m, "soft")]) / len(per[seed, (m, "soft")]) for m in widths]
        ax.plot(widths, rates, "o-", color=color, label=f"MPCoT K = 5, seed {seed}")
        if DIRECT in cells:
            ok = per[seed, DIRECT]
            ax.axhline(100 * sum(ok) / len(ok), color=color, ls="--", lw=1)
        if (1, "zero_code") in cells:
            ok = per[seed, (1, "zero_code")]
            ax.plot([1], [100 * sum(ok) / len(ok)], "x", color=color, ms=9)
    ax.set_xscale("log", base=2)
    ax.set_xticks(widths, [str(m) for m in widths])
    ax.set_xlabel("M (paths at test time)")
    ax.set_ylabel("success_once % (300 evaluation episodes)")
    ax.set_title(f"StackCube from 25 demos: dashed = direct, x = one zero-code path ({commit})")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig("docs/results/m_scaling_power.png", dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--episodes", type=int, default=EPISODES)
    p.add_argument("--report-only", action="store_true")
    args = p.parse_args(argv)
    if not args.report_only:
        run_cells(args.episodes)
    report()
    return 0


if __name__ == "__main__":
    sys.exit(main())
