"""Sweep grid parsing, per-cell caching and the reports (no simulator: a fake cell evaluator)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest

from mpcot_rl import sweep


def _fake_cell(k: int, m: int, agg: str) -> dict:
    # a deterministic, budget-dependent result, so cached and fresh values can be compared
    rate = min(1.0, 0.5 + 0.05 * k + 0.02 * m)
    return {
        "episodes": 20,
        "success_once": rate,
        "success_once_ci": [rate - 0.1, min(1.0, rate + 0.1)],
        "success_at_end": rate / 2,
        "success_at_end_ci": [0.1, 0.5],
        "mean_steps": 80.0,
        "latency_ms": 1.0 + 0.2 * k * m,
        "path_consistency": 0.5 if m > 1 else None,
        "path_similarity": 0.9 if m > 1 else None,
    }


def test_parse_grid() -> None:
    assert sweep.parse_grid("(0,1) 5,4") == [(0, 1), (5, 4)]
    assert sweep.parse_grid(["3,2"]) == [(3, 2)]
    assert sweep.parse_grid("0x1, 5x4") == [(0, 1), (5, 4)] == sweep.parse_grid("0x1 5X4")
    for bad in ["5", "a,b", "-1,2", "2,0", ""]:
        with pytest.raises(ValueError):
            sweep.parse_grid(bad)


def test_every_cell_is_produced_and_cached(tmp_path: Path) -> None:
    calls: list[tuple[int, int, str]] = []

    def evaluate(k: int, m: int, agg: str) -> dict:
        calls.append((k, m, agg))
        return _fake_cell(k, m, agg)

    grid = list(sweep.DEFAULT_GRID)
    fp = {"checkpoint": "x", "episodes": 20}
    first = sweep.run_sweep(evaluate, grid, tmp_path, fingerprint=fp)
    assert [(r["K"], r["M"]) for r in first] == grid
    assert len(calls) == len(grid)
    assert not any(r["cached"] for r in first)

    # a rerun evaluates nothing and returns identical metrics
    calls.clear()
    second = sweep.run_sweep(evaluate, grid, tmp_path, fingerprint=fp)
    assert calls == []
    assert all(r["cached"] for r in second)
    assert [r["success_once"] for r in second] == [r["success_once"] for r in first]

    # a different setup (fingerprint) does not reuse the cache
    sweep.run_sweep(evaluate, grid[:2], tmp_path, fingerprint={"checkpoint": "y"})
    assert len(calls) == 2


def test_aggregation_variants_only_for_multi_path(tmp_path: Path) -> None:
    results = sweep.run_sweep(
        _fake_cell, [(3, 1), (3, 4)], tmp_path, aggregations=("soft", "hard", "uniform")
    )
    assert [(r["K"], r["M"], r["aggregation"]) for r in results] == [
        (3, 1, "soft"),
        (3, 4, "soft"),
        (3, 4, "hard"),
        (3, 4, "uniform"),
    ]
    with pytest.raises(ValueError, match="unknown aggregation"):
        sweep.run_sweep(_fake_cell, [(1, 2)], tmp_path, aggregations=("mean",))


def test_reports(tmp_path: Path) -> None:
    results = sweep.run_sweep(_fake_cell, sweep.DEFAULT_GRID, tmp_path / "cells")
    paths = sweep.write_reports(results, tmp_path / "out", title="PickCube")
    table = paths["markdown"].read_text()
    assert table.startswith("# PickCube")
    # a header, a separator and one row per cell
    rows = [line for line in table.splitlines() if line.startswith("| ")]
    assert len(rows) == 2 + len(sweep.DEFAULT_GRID)
    assert "| Direct | (0,1) | -- |" in table
    assert "1.00x" in table  # the (0,1) row is its own latency baseline
    best = max(results, key=lambda r: r["success_once"])
    assert f"**{100 * best['success_once']:.1f}" in table
    with paths["csv"].open() as f:
        rows_csv = list(csv.DictReader(f))
    assert len(rows_csv) == len(sweep.DEFAULT_GRID)
    assert float(rows_csv[0]["success_once_low"]) == pytest.approx(0.42)
    for p in paths["plots"]:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert p.stat().st_size > 5_000
    cell = json.loads(sweep.cell_path(tmp_path / "cells", 5, 4, "soft").read_text())
    assert cell["variant"] == "Multi-path Latent CoT"
