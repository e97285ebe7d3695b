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
from mpcot_rl.metrics import atomic_write_text, mcnemar_exact, wilson_interval

RUNS = Path("outputs/study/runs/StackCube-25")
OUT = Path(os.environ.get("MPCOT_M_POWER_OUT", "outputs/m_power"))
SEEDS = (0, 1, 2)
WIDTHS = (1, 8)
EPISODES = 300


def cell_dir(seed: int, m: int) -> Path:
    return OUT / f"s{seed}_M{m}"


def run_cells(episodes: int) -> None:
    for seed in SEEDS:
        for m in WIDTHS:
            out = cell_dir(seed, m)
            if (out / "summary.json").exists():
                continue
            evaluate_checkpoint(
                RUNS / f"mpcot-s{seed}" / "policy",
                episodes=episodes,
                workers=2,
                budget=(5, m),
                aggregation="soft",
                out_dir=out,
                latency=False,
            )


def outcomes(seed: int, m: int) -> tuple[list[int], list[int]]:
    with open(cell_dir(seed, m) / "episodes.csv") as f:
        rows = sorted(csv.DictReader(f), key=lambda r: int(r["seed"]))
    return [int(r["seed"]) for r in rows], [
        int(r["success_once"] in ("True", "1", "1.0")) for r in rows
    ]


def report() -> None:
    rows, lines = [], []
    pooled: dict[int, list[int]] = {m: [] for m in WIDTHS}
    repro = []
    for seed in SEEDS:
        per = {}
        for m in WIDTHS:
            seeds, ok = outcomes(seed, m)
            per[m] = (seeds, ok)
            pooled[m] += ok
            rows.append(
                {
                    "task": "StackCube",
                    "demos": 25,
                    "train_seed": seed,
                    "K": 5,
                    "M": m,
                    "aggregation": "soft",
                    "episodes": len(ok),
                    "successes_once": sum(ok),
                }
            )
            cached = RUNS / f"mpcot-s{seed}" / "cells" / f"evaluation_K5_M{m}_soft_n100.json"
            if cached.exists():
                old = json.loads(cached.read_text())
                pairs = list(zip(old["episode_success_once"], ok, strict=False))
                same = sum(int(a == b) for a, b in pairs)
                repro.append(
                    f"s{seed} M={m}: {same}/{len(pairs)} episodes with the same outcome as the "
                    "cached cell"
                )
        assert per[1][0] == per[8][0], "cells must share their evaluation seeds"
        t = mcnemar_exact(per[1][1], per[8][1])
        lines.append(
            f"| {seed} | {sum(per[1][1])}/{len(per[1][1])} | {sum(per[8][1])}/{len(per[8][1])} "
            f"| {t['n10']} | {t['n01']} | {t['p_value']:.3g} |"
        )
    t = mcnemar_exact(pooled[1], pooled[8])
    lo1, hi1 = wilson_interval(sum(pooled[1]), len(pooled[1]))
    lo8, hi8 = wilson_interval(sum(pooled[8]), len(pooled[8]))
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    md = [
        "# Does more width help? A powered paired test of M = 1 vs M = 8 (StackCube-25)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/m_scaling_power.py` (commit `{commit}`; "
        "needs the selection stage's checkpoints in `outputs/study/runs/StackCube-25`). "
        f"K = 5, soft aggregation, evaluation seeds 10000-{10000 + len(pooled[1]) // 3 - 1} "
        "per training seed; success_once.",
        "",
        "| train seed | M = 1 | M = 8 | only M = 1 solved | only M = 8 solved | McNemar p |",
        "|---|---|---|---|---|---|",
        *lines,
        f"| pooled | {sum(pooled[1])}/{len(pooled[1])} "
        f"({100 * sum(pooled[1]) / len(pooled[1]):.1f} % [{100 * lo1:.1f}, {100 * hi1:.1f}]) "
        f"| {sum(pooled[8])}/{len(pooled[8])} "
        f"({100 * sum(pooled[8]) / len(pooled[8]):.1f} % [{100 * lo8:.1f}, {100 * hi8:.1f}]) "
        f"| {t['n10']} | {t['n01']} | {t['p_value']:.3g} |",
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
    print("\n".join(md))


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
