"""The (K, M) test-time scaling sweep: grid, per-cell cache, Markdown/CSV tables and plots.

One checkpoint is evaluated at every budget of a grid on the same episodes and seeds. Each cell's
result is written to its own JSON file as soon as it is finished, so an interrupted sweep resumes
where it stopped and a rerun skips finished cells.

Example:
    >>> from mpcot_rl.sweep import parse_grid, variant_name
    >>> parse_grid("0,1 3,2 5,4")
    [(0, 1), (3, 2), (5, 4)]
    >>> variant_name(0, 1), variant_name(5, 1), variant_name(5, 4)
    ('Direct', 'Latent CoT', 'Multi-path Latent CoT')
"""

from __future__ import annotations

import csv
import io
import json
import logging
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import Any

from mpcot_rl.metrics import atomic_write_text
from mpcot_rl.reasoning import AGGREGATIONS, parse_grid  # both re-exported

logger = logging.getLogger(__name__)

# The paper's depth-width table (Table "Depth-width scaling").
DEFAULT_GRID: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 1),
    (3, 1),
    (5, 1),
    (7, 1),
    (1, 3),
    (3, 2),
    (3, 4),
    (5, 4),
    (5, 6),
    (7, 6),
)

CellResult = dict[str, Any]


def variant_name(k: int, m: int) -> str:
    """The paper's name for a budget: direct decoding, single-path or multi-path latent CoT."""
    if k == 0 and m == 1:
        return "Direct"
    return "Latent CoT" if m == 1 else "Multi-path Latent CoT"


def cell_path(cache_dir: Path, k: int, m: int, aggregation: str) -> Path:
    """Where the result of one cell is cached."""
    return Path(cache_dir) / f"cell_K{k}_M{m}_{aggregation}.json"


def run_sweep(
    evaluate_cell: Callable[[int, int, str], CellResult],
    grid: Iterable[tuple[int, int]],
    cache_dir: str | Path,
    *,
    aggregations: Sequence[str] = ("soft",),
    fingerprint: dict[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> list[CellResult]:
    """Evaluates every (K, M, aggregation) cell, skipping cells already cached.

    Args:
        evaluate_cell: ``(K, M, aggregation) -> dict`` of metrics for one cell (success rates,
            intervals, latency, path statistics).
        grid: budgets to evaluate.
        cache_dir: folder with one JSON file per finished cell.
        aggregations: aggregation variants to evaluate for multi-path cells (single-path cells
            are aggregation-free and evaluated once, as "soft").
        fingerprint: what identifies the sweep (checkpoint, task, episodes, seeds). A cached cell
            with a different fingerprint is recomputed rather than silently reused.
        progress: optional callback receiving a one-line status per cell.

    Returns:
        One result per cell, in grid order, each with ``K``, ``M``, ``aggregation``, ``variant``
        and ``cached`` (whether it came from the cache) added.
    """
    for agg in aggregations:
        if agg not in AGGREGATIONS:
            raise ValueError(f"unknown aggregation {agg!r}; choose from {AGGREGATIONS}")
    cache_dir = Path(cache_dir)
    cache_dir.mkdir(parents=True, exist_ok=True)
    fingerprint = dict(fingerprint or {})
    results: list[CellResult] = []
    for k, m in grid:
        for agg in aggregations if m > 1 else ("soft",):
            path = cell_path(cache_dir, k, m, agg)
            if path.exists():
                cached = json.loads(path.read_text())
                if cached.get("fingerprint") == fingerprint:
                    cached["cached"] = True
                    results.append(cached)
                    if progress:
                        progress(f"({k},{m}) {agg}: cached")
                    continue
                logger.warning("cached cell %s was made by another sweep setup; recomputing", path)
            if progress:
                progress(f"({k},{m}) {agg}: evaluating")
            result = dict(evaluate_cell(k, m, agg))
            result.update(
                K=k, M=m, aggregation=agg, variant=variant_name(k, m), fingerprint=fingerprint
            )
            atomic_write_text(path, json.dumps(result, indent=2, sort_keys=True) + "\n")
            result["cached"] = False
            results.append(result)
    return results


def _pct(x: float | None) -> str:
    return "--" if x is None else f"{100.0 * x:.1f}"


def _ci(ci: Sequence[float] | None) -> str:
    return "" if not ci else f" [{100.0 * ci[0]:.0f}, {100.0 * ci[1]:.0f}]"


def _num(x: float | None, fmt: str) -> str:
    return "--" if x is None else format(x, fmt)


def markdown_table(results: Sequence[CellResult]) -> str:
    """A table laid out like the paper's depth-width table, with 95 % intervals in brackets."""
    if not results:
        raise ValueError("no sweep results to tabulate")
    base = next((r for r in results if r["K"] == 0 and r["M"] == 1), None)
    base_lat = base.get("latency_ms") if base else None
    lines = [
        "| Variant | (K,M) | Agg. | success_once % [95% CI] | success_at_end % | latency (ms) "
        "| latency / (0,1) | path cons. % (chance) | refine. sim. | spread |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    best = max(r["success_once"] for r in results)
    for r in results:
        agg = "--" if r["M"] == 1 else r["aggregation"].capitalize()
        once = _pct(r["success_once"]) + _ci(r.get("success_once_ci"))
        if r["success_once"] == best:
            once = f"**{once}**"
        lat = r.get("latency_ms")
        ratio = "--" if lat is None or not base_lat else f"{lat / base_lat:.2f}x"
        cons = _pct(r.get("path_consistency")) if r["M"] > 1 else "--"
        if r["M"] > 1 and r.get("path_consistency_chance") is not None:
            cons += f" ({_pct(r['path_consistency_chance'])})"
        lines.append(
            f"| {r['variant']} | ({r['K']},{r['M']}) | {agg} | {once} | "
            f"{_pct(r.get('success_at_end'))} | {_num(lat, '.2f')} | {ratio} | "
            f"{cons} | "
            f"{_num(r.get('path_similarity'), '.2f') if r['M'] > 1 else '--'} | "
            f"{_num(r.get('path_spread'), '.3f') if r['M'] > 1 else '--'} |"
        )
    return "\n".join(lines) + "\n"


CSV_FIELDS = (
    "variant",
    "K",
    "M",
    "aggregation",
    "episodes",
    "success_once",
    "success_once_low",
    "success_once_high",
    "success_at_end",
    "success_at_end_low",
    "success_at_end_high",
    "mean_steps",
    "latency_ms",
    "path_consistency",
    "path_consistency_chance",
    "path_similarity",
    "path_spread",
)


def results_csv(results: Sequence[CellResult]) -> str:
    """The sweep as CSV text, one row per cell."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    writer.writeheader()
    for r in results:
        row = dict(r)
        for key in ("success_once", "success_at_end"):
            ci = r.get(f"{key}_ci") or (None, None)
            row[f"{key}_low"], row[f"{key}_high"] = ci
        writer.writerow(row)
    return buf.getvalue()


def plot_sweep(
    results: Sequence[CellResult], out_dir: str | Path, *, title: str = ""
) -> list[Path]:
    """Saves two PNG plots: success vs latency (labelled by (K, M)) and success vs K per M.

    Returns:
        The paths of the written files.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    soft = [r for r in results if r["aggregation"] == "soft"]
    paths = []

    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
    colors: dict[str, str] = {}
    for r in soft:
        if r.get("latency_ms") is None:
            continue
        ci = r.get("success_once_ci") or (r["success_once"], r["success_once"])
        y = 100 * r["success_once"]
        variant = r.get("variant", variant_name(r["K"], r["M"]))
        first = variant not in colors
        colors.setdefault(variant, f"C{len(colors)}")
        ax.errorbar(
            r["latency_ms"],
            y,
            yerr=[[y - 100 * ci[0]], [100 * ci[1] - y]],
            fmt="o",
            color=colors[variant],
            capsize=3,
            label=variant if first else None,
        )
        ax.annotate(
            f"({r['K']},{r['M']})",
            (r["latency_ms"], y),
            textcoords="offset points",
            xytext=(4, 4),
            fontsize=8,
        )
    ax.set_xlabel("policy-query latency (ms, batch 1)")
    ax.set_ylabel("success_once (%), 95% Wilson interval")
    ax.set_title(title or "success vs latency")
    ax.legend(fontsize=8, loc="best")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "success_vs_latency.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)

    fig, ax = plt.subplots(figsize=(6.0, 4.2), dpi=120)
    for m in sorted({r["M"] for r in soft}):
        rows = sorted((r for r in soft if r["M"] == m), key=lambda r: r["K"])
        ax.plot(
            [r["K"] for r in rows], [100 * r["success_once"] for r in rows], "o-", label=f"M={m}"
        )
    ax.set_xlabel("refinement depth K")
    ax.set_ylabel("success_once (%)")
    ax.set_title(title or "success vs depth, per width")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "success_vs_depth.png"
    fig.savefig(p)
    plt.close(fig)
    paths.append(p)
    return paths


def write_reports(results: Sequence[CellResult], out_dir: str | Path, *, title: str = "") -> dict:
    """Writes ``sweep.md``, ``sweep.csv`` and the plots into ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    table = markdown_table(results)
    atomic_write_text(out_dir / "sweep.md", (f"# {title}\n\n" if title else "") + table)
    atomic_write_text(out_dir / "sweep.csv", results_csv(results))
    plots = plot_sweep(results, out_dir, title=title)
    return {"markdown": out_dir / "sweep.md", "csv": out_dir / "sweep.csv", "plots": plots}


# --------------------------------------------------------------------------- one checkpoint
def _path_facts(path: Path, policy: Any, demos: str | Path, grid: Sequence[tuple[int, int]]):
    """Path consistency (training rewards), refinement similarity and spread per budget.

    For a policy exported by ``mpcot train`` (its run folder holds ``config.yaml``) this is
    :func:`mpcot_rl.path_diagnostics.demo_path_statistics`: the rewards the scorer was trained
    with (progress included), averaged over several inference code seeds. For any other policy
    folder it falls back to action and endpoint consistency at the deployed codes.
    """
    from mpcot_rl import evaluation

    run_dir = Path(path).parent
    if (run_dir / "config.yaml").is_file():
        from mpcot_rl.path_diagnostics import demo_path_statistics

        stats = demo_path_statistics(run_dir, grid, policy_subdir=Path(path).name)
        return {
            km: {
                "path_consistency": v["path_consistency"],
                "path_consistency_chance": v["path_consistency_chance"],
                "path_similarity": v["refinement_similarity"],
                "path_spread": v["path_spread"],
                "branch_action_l1": v["branch_action_l1"],
            }
            for km, v in stats.items()
        }
    return evaluation.path_statistics(policy, demos, grid)


def weights_digest(path: Path) -> str:
    """First 16 hex digits of the SHA-256 of a policy folder's weights ("" when none)."""
    import hashlib

    weights = Path(path) / "model.safetensors"
    return hashlib.sha256(weights.read_bytes()).hexdigest()[:16] if weights.exists() else ""


def sweep_checkpoint(
    path: str | Path,
    out_dir: str | Path,
    *,
    task: str | None = None,
    grid: Sequence[tuple[int, int]] = DEFAULT_GRID,
    aggregations: Sequence[str] = ("soft",),
    episodes: int = 50,
    workers: int = 2,
    split: str = "evaluation",
    demos: str | Path | None = None,
    latency_iters: int = 100,
    show_progress: bool = True,
) -> list[CellResult]:
    """Evaluates one checkpoint at every budget of ``grid`` on the same seeds; writes reports.

    Args:
        path: policy folder (``save_pretrained``).
        out_dir: where ``cells/`` (the per-cell cache), ``sweep.md``, ``sweep.csv`` and the plots
            go. Rerunning with the same arguments skips finished cells.
        task: registry task (default: the checkpoint's ``task.json``).
        grid: budgets; ``(0, 1)`` is the direct-decoding reference.
        aggregations: aggregation variants for multi-path cells.
        episodes: episodes per cell (seeds of ``split``; the same for every cell).
        workers: env processes.
        split: ``"evaluation"`` or ``"validation"`` seeds.
        demos: a demonstration set for path consistency / similarity (optional).
        latency_iters: timed iterations of the latency protocol (20 warm-ups).
        show_progress: progress bars.

    Returns:
        The per-cell results, in grid order.
    """
    from mpcot_rl import evaluation

    path, out_dir = Path(path), Path(out_dir)
    policy = evaluation.load_policy(path)
    task = task or evaluation._checkpoint_task(path)
    needs = policy.config.observation_needs()
    obs_mode, image_size = needs.obs_mode, needs.image_size
    grid = list(grid)
    fingerprint = {
        "checkpoint": str(path.resolve()),
        "weights": weights_digest(path),
        "task": task,
        "episodes": episodes,
        "split": split,
        "demos": str(demos) if demos else None,
    }
    memo: dict[str, Any] = {}

    def budget_facts() -> tuple[dict, dict]:
        # measured once, for the whole grid, the first time a cell is not cached
        if not memo:
            example = evaluation._example_observation(
                task, obs_mode, image_size, needs.state_history
            )
            memo["latency"] = evaluation.measure_latency(policy, example, grid, iters=latency_iters)
            memo["paths"] = _path_facts(path, policy, demos, grid) if demos else {}
        return memo["latency"], memo["paths"]

    def evaluate_cell(k: int, m: int, agg: str) -> CellResult:
        latency, paths = budget_facts()
        result = evaluation.evaluate_checkpoint(
            path,
            task=task,
            episodes=episodes,
            workers=workers,
            budget=(k, m),
            aggregation=agg,
            split=split,
            latency=False,
            show_progress=show_progress,
        )
        result["latency_ms"] = latency.get((k, m))
        result.update(paths.get((k, m), {}))
        return result

    results = run_sweep(
        evaluate_cell,
        grid,
        out_dir / "cells",
        aggregations=aggregations,
        fingerprint=fingerprint,
        progress=(lambda msg: logger.info("sweep %s", msg)) if show_progress else None,
    )
    write_reports(results, out_dir, title=f"{task}: (K, M) sweep of {path}")
    return results


def add_arguments(parser: Any) -> None:
    """Options of ``mpcot sweep``."""
    parser.add_argument("checkpoint", help="policy folder written by `mpcot train`")
    parser.add_argument("--out", required=True, help="output folder (also the per-cell cache)")
    parser.add_argument("--task", default=None)
    parser.add_argument(
        "--grid",
        default=" ".join(f"{k},{m}" for k, m in DEFAULT_GRID),
        help="budgets as 'K,M K,M ...' (default: the paper's grid)",
    )
    parser.add_argument("--aggregations", default="soft", help="comma-separated: soft,hard,uniform")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--split", choices=["evaluation", "validation"], default="evaluation")
    parser.add_argument("--demos", default=None, help="demo set for path consistency/similarity")
    parser.add_argument("--latency-iters", type=int, default=100)
    parser.add_argument("--no-progress", action="store_true")


def run(args: Any) -> int:
    """Runs ``mpcot sweep`` and prints the table."""
    results = sweep_checkpoint(
        args.checkpoint,
        args.out,
        task=args.task,
        grid=parse_grid(args.grid),
        aggregations=[a.strip() for a in args.aggregations.split(",") if a.strip()],
        episodes=args.episodes,
        workers=args.workers,
        split=args.split,
        demos=args.demos,
        latency_iters=args.latency_iters,
        show_progress=not args.no_progress,
    )
    print(markdown_table(results))
    print(
        f"reports in {args.out}: sweep.md, sweep.csv, success_vs_latency.png, success_vs_depth.png"
    )
    return 0
