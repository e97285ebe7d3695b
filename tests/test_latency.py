"""Latency benchmark: structure of its output (no timing assertions)."""

from __future__ import annotations

import argparse
import io
import json

import pytest
import torch

from mpcot_rl import latency


def _args(*extra: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    latency.add_arguments(parser)
    return parser.parse_args(["--warmup", "1", "--iters", "2", *extra])


def test_cli_prints_grid_share_and_ratios_and_writes_json(tmp_path) -> None:
    args = _args(
        "--backbone", "vision_language", "--dim", "32", "--image-size", "32", "--grid", "3x2,5x4",
        "--scaling-depths", "1,2", "--scaling-width", "4", "--json", str(tmp_path / "lat.json"),
    )  # fmt: skip
    out = io.StringIO()
    assert latency.run(args, stream=out) == 0
    text = out.getvalue()
    assert "backbone=vision_language d=32 image=32px" in text and "fp32" in text
    for cell in ("(0, 1)", "(3, 2)", "(5, 4)", "vs (0,1)", "(K, 4) ms"):
        assert cell in text
    data = json.loads((tmp_path / "lat.json").read_text())
    assert [(r["depth"], r["width"]) for r in data["grid"]] == [(0, 1), (3, 2), (5, 4)]
    direct = data["grid"][0]
    assert direct["ratio_vs_direct"] == pytest.approx(1.0)
    for row in data["grid"]:
        assert row["policy"]["iters"] == 2 and row["policy"]["mean_ms"] > 0
        assert row["reasoner_share"] >= 0
    assert [s["depth"] for s in data["scaling"]] == [1, 2]
    assert all(s["width"] == 4 and s["ratio"] > 0 for s in data["scaling"])


def test_benchmark_runs_a_checkpoint(tmp_path) -> None:
    policy, _ = latency.make_benchmark_policy("state", dim=16, state_dim=5)
    policy.save_pretrained(tmp_path / "ckpt")
    out = io.StringIO()
    args = _args("--checkpoint", str(tmp_path / "ckpt"), "--grid", "1x1", "--scaling-depths", "")
    assert latency.run(args, stream=out) == 0
    assert "backbone=state d=16" in out.getvalue() and "width scaling" not in out.getvalue()


def test_measure_and_grid_parsing() -> None:
    calls = []
    stats = latency.measure(lambda: calls.append(1), device=torch.device("cpu"), warmup=3, iters=5)
    assert len(calls) == 8 and stats.iters == 5 and stats.median_ms >= 0
    a, b = [], []
    both = latency.measure_interleaved(
        [lambda: a.append(len(b)), lambda: b.append(len(a))], device=torch.device("cpu"),
        warmup=0, iters=3,
    )  # fmt: skip
    assert a == [0, 1, 2] and b == [1, 2, 3]  # round-robin
    assert [s.iters for s in both] == [3, 3]
    assert latency.parse_grid("0x1, 5x4") == [(0, 1), (5, 4)]
    with pytest.raises(ValueError, match="KxM"):
        latency.parse_grid("5-4")
