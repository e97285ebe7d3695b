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


def test_benchmark_runs_a_state_history_checkpoint_at_both_precisions(tmp_path) -> None:
    # a checkpoint whose backbone reads ("observation", "state_history") (the obstacle and peg
    # recipes): the synthetic observation must carry it (it did not before session 29)
    from mpcot_rl.policy import MPCoTPolicy, PolicyConfig

    MPCoTPolicy(
        PolicyConfig(state_dim=5, dim=16, action_dim=2, state_history=True)
    ).save_pretrained(tmp_path / "ckpt")
    out = io.StringIO()
    args = _args(
        "--checkpoint", str(tmp_path / "ckpt"), "--grid", "0x1,1x2", "--scaling-depths", "",
        "--variants", "default,int8",
    )  # fmt: skip
    assert latency.run(args, stream=out) == 0
    assert "variant=default" in out.getvalue() and "variant=int8" in out.getvalue()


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


def test_variants_are_timed_and_compared_in_one_run(tmp_path) -> None:
    args = _args(
        "--backbone", "state", "--dim", "32", "--grid", "5x4", "--scaling-depths", "5",
        "--scaling-width", "4", "--variants", "default,int8,compile",
        "--json", str(tmp_path / "lat.json"),
    )  # fmt: skip
    out = io.StringIO()
    assert latency.run(args, stream=out) == 0
    text = out.getvalue()
    assert "variant=int8" in text and "(int8 dynamic)" in text and "variants (each timed" in text
    data = json.loads((tmp_path / "lat.json").read_text())
    by_name = {v["variant"]: v for v in data["variants"]}
    assert list(by_name) == ["default", "int8", "compile"]
    assert data["grid"] == by_name["default"]["grid"]  # the top-level tables are the first's
    assert by_name["default"]["chunk_max_abs_diff"] == 0.0
    # int8 weights move the chunk a little; compiling the reasoner leaves it (numerically) alone
    assert 0.0 < by_name["int8"]["chunk_max_abs_diff"] < 0.5
    assert by_name["compile"]["chunk_max_abs_diff"] < 1e-4
    for v in by_name.values():
        assert [(r["depth"], r["width"]) for r in v["grid"]] == [(0, 1), (5, 4)]
        assert v["scaling"][0]["ratio"] > 0


def test_variant_errors_name_the_choices() -> None:
    with pytest.raises(ValueError, match="unknown latency variant 'fp16'; choose from"):
        latency.run(_args("--backbone", "state", "--dim", "8", "--variants", "fp16"))
    with pytest.raises(ValueError, match="int8 variant runs on the CPU only"):
        latency.variant_context("int8", torch.device("cuda"))
    # the int8 copy is a new module; the original keeps its float weights
    policy, _ = latency.make_benchmark_policy("state", dim=8, state_dim=3)
    q = latency.apply_variant(policy, "int8", torch.device("cpu"))
    assert q is not policy and isinstance(policy.reasoner.refiner.in_z, torch.nn.Linear)
    assert type(q.reasoner.refiner.in_z).__module__.startswith("torch.ao.nn.quantized")
