"""mpcot study: the report's exact columns, the paired test, plans, and a real quick run."""

from __future__ import annotations

import argparse
import csv
import json
import math

import pytest
import torch

from mpcot_rl import study
from mpcot_rl.metrics import mcnemar_exact
from mpcot_rl.path_diagnostics import branch_action_spread


def test_mcnemar_matches_the_binomial_tail() -> None:
    a = [1] * 30 + [0] * 20
    b = [1] * 22 + [0] * 8 + [1] * 15 + [0] * 5  # 8 lost, 15 gained
    out = mcnemar_exact(a, b)
    assert (out["n10"], out["n01"]) == (8, 15)
    tail = sum(math.comb(23, i) for i in range(9)) / 2**23
    assert out["p_value"] == pytest.approx(2 * tail)
    assert mcnemar_exact(a, a)["p_value"] == 1.0
    with pytest.raises(ValueError, match="equal lengths"):
        mcnemar_exact([1], [1, 0])


def _rows():
    rows = []
    for seed in (0, 1, 2):
        for variant, k, m, once in (("direct", 0, 1, 30), ("mpcot", 5, 4, 45), ("mpcot", 5, 1, 40)):
            outcomes = [1] * once + [0] * (50 - once)
            rows.append(
                {
                    "task": "StackCube",
                    "demos": 25,
                    "variant": variant,
                    "train_seed": seed,
                    "K": k,
                    "M": m,
                    "aggregation": "soft",
                    "episodes": 50,
                    "successes_once": once,
                    "successes_at_end": once - 1,
                    "latency_ms": 0.5 + k * 0.1,
                    "_once": outcomes,
                }
            )
    return rows


def test_report_has_the_exact_columns_tables_and_paired_test(tmp_path) -> None:
    plan = study.StudyPlan.default()
    plan.out_dir = plan.work_dir = tmp_path
    scalars = tmp_path / "runs" / "StackCube-25" / "mpcot-s0" / "logs" / "scalars"
    (scalars / "val").mkdir(parents=True)
    (scalars / "loss_bc.csv").write_text("50,0.5\n100,0.25\n")
    (scalars / "val" / "loss_bc.csv").write_text("50,0.75\n")
    design = {
        "setting": "StackCube-25",
        "chosen": "geometry",
        "rows": [
            {
                "candidate": c,
                "K": 5,
                "M": 4,
                "aggregation": "soft",
                "episodes": 50,
                "successes_once": n,
                "successes_at_end": n - 2,
            }
            for c, n in (("paper", 16), ("geometry", 22))
        ],
    }
    report = study.write_report(plan, _rows(), design, None, command="mpcot study", commit="abc123")
    with open(tmp_path / "test_time_scaling.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == study.CSV_COLUMNS
        rows = list(reader)
    assert len(rows) == 9 and "_once" not in rows[0]
    text = report.read_text()
    assert "abc123" in text and "mpcot study" in text
    assert "| paper | `reasoner.code_scale=0.02 reasoner.code_scale_mode=absolute" in text
    assert "| 16 (14) |" in text and "Chosen for the main stage: **geometry**" in text
    assert "| mpcot | (5,4) | soft | 90.0 ± 0.0 | 45/50, 45/50, 45/50 |" in text
    # 45 vs 30 of 50 on each of 3 seeds, nested outcomes: 45 discordant pairs, all for MPCoT
    assert "direct-only successes 0, MPCoT-only 45" in text
    assert "failure rate direct 40.0 %, MPCoT 10.0 %".lower() in text.lower()
    assert "is **met**" in text
    assert "| StackCube-25 | mpcot-s0 | 0.3750 | 0.7500 | -- | -- | -- |" in text
    assert "non-decreasing from M = 1 to 4: **yes**" in text
    assert (tmp_path / "test_time_scaling_StackCube-25.png").stat().st_size > 1000


def test_paired_test_needs_both_variants() -> None:
    rows = [r for r in _rows() if r["variant"] == "direct"]
    assert study.paired_test(rows, "StackCube", 25) is None


def test_plan_arguments_are_checked() -> None:
    parser = argparse.ArgumentParser()
    study.add_arguments(parser)
    plan = study.plan_from_args(parser.parse_args(["--settings", "PickCube:10", "--seeds", "3"]))
    assert plan.settings == [study.Setting("PickCube", 10)] and plan.train_seeds == (3,)
    for bad, match in (
        (["--settings", "Pick:10"], "TASK:DEMOS"),
        (["--settings", "PickCube:1"], "DEMOS >= 2"),
        (["--episodes", "0"], "--episodes must be >= 1"),
        (["--design", "magic"], "--design must be one of"),
    ):
        with pytest.raises(ValueError, match=match):
            study.plan_from_args(parser.parse_args(bad))
    assert study.estimate_seconds(study.StudyPlan.default()) > study.estimate_seconds(
        study.StudyPlan.quick()
    )


def test_branch_action_spread() -> None:
    chunks = torch.zeros(3, 2, 4, 2)
    chunks[:, 1] = 0.5
    assert torch.allclose(branch_action_spread(chunks), torch.full((3,), 0.5))
    assert branch_action_spread(chunks[:, :1]).eq(0).all()


@pytest.mark.sim
@pytest.mark.slow
def test_quick_study_runs_end_to_end_and_resumes(tmp_path, capsys) -> None:
    """The real thing on a tiny plan: demos, design, training, cells, diagnostics, report."""
    from mpcot_rl.cli import main

    args = [
        "study",
        "--quick",
        "--no-progress",
        "--work-dir",
        str(tmp_path / "work"),
        "--out",
        str(tmp_path / "out"),
        "--data-dir",
        str(tmp_path / "data"),
    ]
    assert main(args) == 0
    with open(tmp_path / "out" / "test_time_scaling.csv") as f:
        rows = list(csv.DictReader(f))
    cells = {(r["variant"], r["K"], r["M"], r["aggregation"]) for r in rows}
    assert ("direct", "0", "1", "soft") in cells and ("mpcot", "5", "2", "hard") in cells
    assert all(int(r["episodes"]) == 4 for r in rows)
    design = json.loads((tmp_path / "work" / "design.json").read_text())
    assert design["chosen"] in ("paper", "geometry")
    diag = json.loads((tmp_path / "work" / "diagnostics.json").read_text())
    gt = diag["PickCube-10/s0"]["ground_truth"]["5,2"]
    assert gt["states"] > 0 and 0.0 <= gt["top1_agreement"] <= 1.0
    # the selection stage: oracle rows along M, the checkpoint's standard cells, its agreement
    with open(tmp_path / "out" / "path_selection.csv") as f:
        sel = list(csv.DictReader(f))
    oracle = [r for r in sel if r["selector"] == "oracle"]
    one = [r for r in oracle if r["protocol"] == "ground_truth_scored"]
    assert sorted(int(r["M"]) for r in one) == [2, 4, 8]
    ahead = [r for r in oracle if r["protocol"] == "ground_truth_lookahead_3"]
    assert sorted(int(r["M"]) for r in ahead) == [2, 4]
    assert all(int(r["states"]) > 0 and int(r["episodes"]) == 1 for r in ahead)
    assert all(int(r["states"]) > 0 for r in oracle)
    assert {(r["K"], r["M"]) for r in sel if r["selector"] == "checkpoint"} >= {
        ("5", "1"),
        ("5", "4"),
    }
    assert (
        tmp_path / "work" / "runs" / "PickCube-10" / "mpcot-s0" / "policy_gt_scorer" / "FIT.json"
    ).exists()
    assert "Path selection" in (tmp_path / "out" / "path_selection.md").read_text()
    # a second run finds everything cached and only rewrites the report
    capsys.readouterr()
    mtime = (tmp_path / "work" / "runs" / "PickCube-10" / "mpcot-s0" / "DONE").stat().st_mtime
    assert main([*args, "--stages", "main,report"]) == 0
    assert (
        tmp_path / "work" / "runs" / "PickCube-10" / "mpcot-s0" / "DONE"
    ).stat().st_mtime == mtime


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory):
    """A real (tiny) MPCoT training run with the geometry-relative codes and WTA."""
    from mpcot_rl import training
    from mpcot_rl.bench_train import synthetic_demo_set

    root = tmp_path_factory.mktemp("study_run")
    demos = synthetic_demo_set(root / "demos", episodes=8, length=40, learnable=True)
    cfg = training.load_config(
        [
            "experiment=tiny_cpu",
            f"data.path={demos}",
            f"out_dir={root / 'run'}",
            "data.max_episodes=6",
            "policy.dim=32",
            "policy.backbone_hidden=32",
            "policy.head_hidden=32",
            "policy.instruction_dim=8",
            "optim.batch_size=8",
            "optim.steps=20",
            "optim.decay_steps=20",
            "checkpoint.every=10",
            "eval.episodes=0",
            "reasoner.code_scale=0.5",
            "reasoner.code_scale_mode=relative",
            "loss.gamma_div=median",
            "loss.lambda_wta=1.0",
            "loss.evaluator=none",
        ]
    )
    training.train(cfg, show_progress=False)
    return root / "run"


def test_training_with_wta_logs_its_terms_and_uses_only_the_first_demos(tiny_run) -> None:
    scalars = tiny_run / "logs" / "scalars"
    for name in ("loss_wta", "loss_winner", "winner_accuracy", "path_spread", "loss_div"):
        assert (scalars / f"{name}.csv").exists(), name
    from mpcot_rl import training

    cfg = training.load_config(
        [
            "experiment=tiny_cpu",
            f"data.path={tiny_run.parent / 'demos'}",
            f"out_dir={tiny_run}_x",
            "data.max_episodes=99",
        ]
    )
    with pytest.raises(ValueError, match=r"data\.max_episodes=99 but .* holds 8 episodes"):
        training.build_components(cfg, torch.device("cpu"))
    # an extra set takes data.max_episodes unless data.extra_max_episodes says otherwise
    demos = tiny_run.parent / "demos"
    base = [
        "experiment=tiny_cpu",
        f"data.path={demos}",
        f"data.extra_paths=[{demos}]",
        f"out_dir={tiny_run}_x",
        "data.max_episodes=6",
    ]
    _, _, train_eps, val_eps = training._open_demo_set(
        training.load_config(base), str(demos), extra=True
    )
    assert len(train_eps) + len(val_eps) == 6
    cfg = training.load_config([*base, "data.extra_max_episodes=4"])
    _, _, train_eps, val_eps = training._open_demo_set(cfg, str(demos), extra=True)
    assert len(train_eps) + len(val_eps) == 4
    _, _, train_eps, val_eps = training._open_demo_set(cfg, str(demos))  # data.path: 6
    assert len(train_eps) + len(val_eps) == 6
    cfg = training.load_config([*base, "data.extra_max_episodes=9"])
    with pytest.raises(ValueError, match=r"data\.extra_max_episodes=9 but .* holds 8 episodes"):
        training.build_components(cfg, torch.device("cpu"))


def test_demo_path_statistics_on_a_trained_run(tiny_run) -> None:
    from mpcot_rl.path_diagnostics import demo_path_statistics

    stats = demo_path_statistics(
        tiny_run, [(0, 1), (3, 2), (5, 4)], sequences=16, code_seeds=(7, 11)
    )
    assert set(stats) == {(0, 1), (3, 2), (5, 4)}
    assert stats[(0, 1)]["path_spread"] == 0.0 and stats[(0, 1)]["branch_action_l1"] == 0.0
    for km in ((3, 2), (5, 4)):
        v = stats[km]
        assert v["path_spread"] > 0 and v["branch_action_l1"] > 0, v  # relative codes: apart
        assert 0.0 <= v["path_consistency"] <= 1.0
        assert v["path_consistency_chance"] >= 1.0 / km[1] - 1e-6


def test_report_from_a_partial_cache_does_not_overwrite(tmp_path, monkeypatch, capsys) -> None:
    from mpcot_rl import study

    def partial(self, chosen, *, run_missing=True):
        self.planned_cells = 5
        return [{"task": "PickCube"}] * 2

    monkeypatch.setattr(study.Study, "main_stage", partial)
    args = study_args(tmp_path, stages="report")
    assert study.run(args) == 0
    assert "report not rewritten: 3 of 5 main-stage cells are not in the cache" in (
        capsys.readouterr().out
    )
    assert not (tmp_path / "out" / "test_time_scaling.csv").exists()


def study_args(tmp_path, *, stages: str):
    import argparse

    from mpcot_rl import study

    parser = argparse.ArgumentParser()
    study.add_arguments(parser)
    return parser.parse_args(
        [
            "--quick",
            "--stages",
            stages,
            "--work-dir",
            str(tmp_path / "work"),
            "--out",
            str(tmp_path / "out"),
            "--data-dir",
            str(tmp_path / "data"),
            "--no-progress",
        ]
    )


def test_a_validated_setting_trains_with_its_recipe_and_evaluates_the_best_checkpoint(
    tmp_path, monkeypatch
) -> None:
    """LiftPegUpright-100: recipe, validation every N steps at the variant's budget, no progress
    reward (no scoring family), runs in the validated folder, and policy_best is evaluated."""
    from mpcot_rl import training

    seen = {}

    def fake_train(cfg, show_progress=True):
        seen["cfg"] = cfg
        best = tmp_path / "validated" / "runs" / "LiftPegUpright-100" / "mpcot-s1" / "policy_best"
        best.mkdir(parents=True)
        (best / "model.safetensors").write_bytes(b"")

        class Result:
            steps = 6000
            policy_path = best.parent / "policy"

        return Result()

    monkeypatch.setattr(training, "train", fake_train)
    plan = study.StudyPlan.default()
    plan.work_dir, plan.validated_dir = tmp_path / "work", tmp_path / "validated"
    runner = study.Study(plan, show_progress=False)
    setting = study.Setting("LiftPegUpright", 100)
    policy = runner.train(setting, "mpcot", 1, study.DESIGN_CANDIDATES["geometry_wta_deep"])
    assert policy == tmp_path / "validated" / "runs" / "LiftPegUpright-100" / "mpcot-s1" / (
        "policy_best"
    )
    cfg = seen["cfg"]
    assert list(cfg.eval.budget) == [5, 8] and cfg.eval.every == 1000 and cfg.eval.episodes == 30
    assert cfg.optim.steps == 6000 and cfg.loss.evaluator == "none"
    assert cfg.loss.lambda_wta == 1.0  # the design's overrides are kept
    # trained once: a second call finds DONE and the best checkpoint
    seen.clear()
    assert runner.train(setting, "mpcot", 1) == policy and not seen
    # a setting without a validated recipe keeps the study's own folder and last checkpoint
    assert runner.run_dir(study.Setting("StackCube", 25), "mpcot", 0).parent.parent == (
        tmp_path / "work" / "runs"
    )
    assert runner.policy_name(study.Setting("StackCube", 25)) == "policy"


def test_a_validated_selection_cell_is_adopted_only_when_it_is_the_same_cell(tmp_path) -> None:
    plan = study.StudyPlan.default()
    plan.work_dir, plan.validated_dir = tmp_path / "work", tmp_path / "validated"
    runner = study.Study(plan, show_progress=False)
    setting = study.Setting("LiftPegUpright", 100)
    policy = runner.run_dir(setting, "direct", 0) / "policy_best"
    cell = tmp_path / "validated" / "cells" / "LiftPegUpright-100" / "direct-s0_K0_M1"
    cell.mkdir(parents=True)
    summary = {
        "checkpoint": str(policy),
        "K": 0,
        "M": 1,
        "aggregation": "soft",
        "split": "evaluation",
        "episodes": 100,
        "task": "LiftPegUpright",
        "success_once": 0.41,
    }
    (cell / "summary.json").write_text(json.dumps(summary))
    kwargs = {"split": "evaluation", "episodes": 100}
    found = runner._adoptable(policy, setting, 0, 1, "soft", **kwargs)
    assert found is not None and found[0]["success_once"] == 0.41
    assert runner._adoptable(policy, setting, 0, 1, "soft", split="evaluation", episodes=50) is None
    assert runner._adoptable(policy, setting, 0, 1, "hard", **kwargs) is None
    other = runner.run_dir(setting, "direct", 0) / "policy"
    assert runner._adoptable(other, setting, 0, 1, "soft", **kwargs) is None
    assert runner._adoptable(policy, study.Setting("StackCube", 25), 0, 1, "soft", **kwargs) is None


def test_the_shared_csv_keeps_the_rows_of_settings_a_run_does_not_cover(tmp_path) -> None:
    plan = study.StudyPlan.default()
    plan.out_dir = plan.work_dir = tmp_path
    study.write_report(plan, _rows(), None, None, command="mpcot study", commit="abc")
    lift = [dict(r, task="LiftPegUpright", demos=100) for r in _rows() if r["variant"] != "mpcot"]
    report = study.write_report(
        plan, lift, None, None, command="x", commit="def", report_name="test_time_scaling_lift"
    )
    assert report.name == "test_time_scaling_lift.md"
    with open(tmp_path / "test_time_scaling.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["task"], r["demos"]) for r in rows].count(("StackCube", "25")) == 9
    assert [r["task"] for r in rows].count("LiftPegUpright") == 3
    text = report.read_text()
    assert "Validated protocol" in text and "loss.evaluator=none" in text
    assert "also holds the rows of StackCube-25" in text
    # rerunning the same setting replaces its rows instead of adding them again
    study.write_report(plan, lift, None, None, command="x", commit="g", report_name="t2")
    with open(tmp_path / "test_time_scaling.csv") as f:
        assert len(list(csv.DictReader(f))) == 12
