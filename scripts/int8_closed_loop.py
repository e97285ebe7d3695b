"""Does int8 inference keep a checkpoint's closed-loop success? (issue 11's latency options)

``mpcot latency --variants ...,int8`` found PyTorch's dynamic int8 quantisation the one CPU
option that meets the (5, 4) latency-overhead goal, and that it moves the aggregate chunk by up
to 0.06 on random weights. This script asks what that costs a trained policy in the simulator:
each checkpoint of :data:`RUNS` is evaluated on the same 100 evaluation seeds (10000-10099) at
its reported budget with ``mpcot eval``, once as loaded (fp32) and once with ``--precision
int8``, and the two are paired per seed (exact
McNemar). The checkpoints are PickCubeObstacle-60's multiple-choice (MCL) policies, the setting
where latent paths beat the direct policy (issue 9): ``(5, 4)``, hard choice. Cells are cached
(``outputs/int8_check/<run>_K5_M4_hard_<precision>``), so a stop loses only the running cell.

Writes ``docs/results/int8_closed_loop.{csv,md}``.

Usage::

    nice .venv/bin/python scripts/int8_closed_loop.py
    .venv/bin/python scripts/int8_closed_loop.py --report-only
"""

from __future__ import annotations

import argparse
import subprocess
from pathlib import Path

from mpcot_rl.metrics import (
    atomic_write_text,
    cell_dir,
    mcnemar_text,
    read_records_csv,
    wilson_interval,
    write_rows_csv,
)

RUNS = {
    f"mcl_balanced_60-s{s}": Path(
        f"outputs/obstacle/runs/PickCubeObstacle-60/design-ob-mcl_balanced_60-s{s}/policy_best"
    )
    for s in range(3)
}
BUDGET, AGGREGATION, EPISODES = (5, 4), "hard", 100
PRECISIONS = ("default", "int8")
CELLS = Path("outputs/int8_check")
OUT = Path("docs/results")
COLUMNS = (
    "task",
    "run",
    "train_seed",
    "K",
    "M",
    "aggregation",
    "precision",
    "episodes",
    "successes_once",
    "successes_at_end",
)


def cell(run: str, precision: str) -> Path:
    """The cached cell of one run at one precision (``default`` is written ``fp32``)."""
    name = "fp32" if precision == "default" else precision
    return cell_dir(CELLS, run, BUDGET, f"_{AGGREGATION}_{name}")


def evaluate(run: str, checkpoint: Path, precision: str) -> None:
    """One cell through ``mpcot eval`` (one worker, no latency timing), unless it is cached."""
    out = cell(run, precision)
    if (out / "summary.json").exists():
        return
    if not checkpoint.exists():
        raise FileNotFoundError(
            f"{checkpoint} is missing: train it first (scripts/obstacle_routes.py --arms "
            "mcl_balanced_60)"
        )
    cmd = [
        ".venv/bin/mpcot", "eval", str(checkpoint), "--budget", f"{BUDGET[0]},{BUDGET[1]}",
        "--aggregation", AGGREGATION, "--episodes", str(EPISODES), "--workers", "1",
        "--no-latency", "--no-progress", "--precision", precision, "--out", str(out),
    ]  # fmt: skip
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def report() -> str:
    """Rows per run and precision, and the paired tests, as Markdown (also written to disk)."""
    rows, lines = [], []
    pooled: dict[str, list[int]] = {p: [] for p in PRECISIONS}
    for run in RUNS:
        paths = {p: cell(run, p) / "episodes.csv" for p in PRECISIONS}
        if not all(path.exists() for path in paths.values()):
            continue
        records_of = {p: read_records_csv(path) for p, path in paths.items()}
        outcomes = {
            p: {r.seed: int(r.success_once) for r in recs} for p, recs in records_of.items()
        }
        for p, records in records_of.items():
            rows.append(
                {
                    "task": "PickCubeObstacle",
                    "run": run,
                    "train_seed": int(run.rsplit("-s", 1)[1]),
                    "K": BUDGET[0],
                    "M": BUDGET[1],
                    "aggregation": AGGREGATION,
                    "precision": "fp32" if p == "default" else p,
                    "episodes": len(records),
                    "successes_once": sum(int(r.success_once) for r in records),
                    "successes_at_end": sum(int(r.success_at_end) for r in records),
                }
            )
        seeds = sorted(outcomes["default"])
        a = [outcomes["default"][s] for s in seeds]
        b = [outcomes["int8"][s] for s in seeds]
        pooled["default"] += a
        pooled["int8"] += b
        lines.append(
            f"| {run} | {sum(a)} / {len(a)} | {sum(b)} / {len(b)} | {mcnemar_text(a, b)} |"
        )
    if not rows:
        return ""
    a, b = pooled["default"], pooled["int8"]
    lo_a, hi_a = wilson_interval(sum(a), len(a))
    lo_b, hi_b = wilson_interval(sum(b), len(b))
    lines.append(
        f"| pooled | {sum(a)} / {len(a)} [{100 * lo_a:.1f}, {100 * hi_a:.1f}] % | {sum(b)} / "
        f"{len(b)} [{100 * lo_b:.1f}, {100 * hi_b:.1f}] % | {mcnemar_text(a, b)} |"
    )
    write_rows_csv(OUT / "int8_closed_loop.csv", rows, COLUMNS)
    md = "\n".join(
        [
            "# int8 inference in closed loop (issue 11)",
            "",
            "Regenerate: `nice .venv/bin/python scripts/int8_closed_loop.py` (cells cached in "
            f"`{CELLS}`). PickCubeObstacle from 60 balanced demos, the multiple-choice (MCL) "
            f"policies of issue 9 at ({BUDGET[0]}, {BUDGET[1]}), {AGGREGATION} choice, "
            f"{EPISODES} evaluation seeds from 10000 (the same for both precisions); int8: "
            "`mpcot eval --precision int8` (dynamic int8 quantisation of every `nn.Linear`).",
            "",
            "| run | fp32 success_once | int8 success_once | only fp32 / only int8, McNemar |",
            "| --- | --- | --- | --- |",
            *lines,
            "",
        ]
    )
    atomic_write_text(OUT / "int8_closed_loop.md", md)
    return md


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--report-only", action="store_true", help="only rewrite the report")
    args = ap.parse_args(argv)
    if not args.report_only:
        for run, checkpoint in RUNS.items():
            for precision in PRECISIONS:
                evaluate(run, checkpoint, precision)
    print(report())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
