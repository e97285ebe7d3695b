"""``scripts/vision_language.py``: recipe names, overrides and a report that loses no row.

A longer recipe (``--steps``) or checkpoint selection (``--val-every``) must train into runs of
its own name, so the first recipe's row is never overwritten by another recipe's, and the report
keeps rows of runs whose checkpoints are no longer on disk.
"""

from __future__ import annotations

import csv
import json

import pytest

from tests._scripts import load_script


@pytest.fixture
def vl(tmp_path, monkeypatch):
    module = load_script("vision_language", "vision_language")
    monkeypatch.setattr(module, "ROOT", tmp_path / "out")
    monkeypatch.setattr(module, "DATA", tmp_path / "data")
    monkeypatch.chdir(tmp_path)
    return module


def test_each_recipe_trains_into_its_own_run_and_says_what_it_evaluates(vl) -> None:
    assert vl.policy_name("direct", 0) == "PickCube-rgb64-direct-s0"  # the first recipe's name
    assert "eval.episodes=0" in vl.recipe_overrides()
    assert vl.eval_checkpoint("direct", 0).name == "policy"
    vl.RECIPE.update(steps=20000, val_every=2000, val_episodes=30)
    assert vl.policy_name("direct", 1) == "PickCube-rgb64-steps20000-val2000-direct-s1"
    assert vl.policy_name("mpcot", 0, "flow") == "PickCube-rgb64-steps20000-val2000-flow-mpcot-s0"
    over = vl.recipe_overrides()
    assert "optim.steps=20000" in over and "optim.decay_steps=20000" in over
    assert "eval.every=2000" in over and "eval.episodes=30" in over
    assert vl.eval_checkpoint("direct", 1).name == "policy_best"
    assert not any(o.startswith("optim.ema_decay") for o in over)
    vl.RECIPE.update(ema_decay=0.999)
    assert vl.policy_name("direct", 1) == "PickCube-rgb64-steps20000-val2000-ema0.999-direct-s1"
    assert "optim.ema_decay=0.999" in vl.recipe_overrides()


def test_bad_recipe_options_name_the_value(vl) -> None:
    with pytest.raises(SystemExit, match="--steps: 0 must be 1 or more"):
        vl.main(["--steps", "0", "--report-only"])
    with pytest.raises(SystemExit, match="--val-every: -1 must be 0 or more"):
        vl.main(["--val-every", "-1", "--report-only"])
    with pytest.raises(SystemExit, match=r"--ema: 1.0 must be in \[0, 1\)"):
        vl.main(["--ema", "1", "--report-only"])


def test_the_report_keeps_earlier_rows_and_adds_runs_on_disk(vl, tmp_path) -> None:
    results = tmp_path / "docs" / "results"
    results.mkdir(parents=True)
    with open(results / "vision_language.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(vl.COLUMNS))
        w.writeheader()
        w.writerow(
            dict(
                zip(
                    vl.COLUMNS,
                    ("PickCube", "rgb", "PickCube-rgb64-direct-s0", "direct", 0, 0, 1, 100, 48, 39),
                    strict=True,
                )
            )
        )
    vl.RECIPE.update(steps=20000, val_every=2000, val_episodes=30)
    name = vl.policy_name("direct", 0)
    run = vl.ROOT / "runs" / name
    run.mkdir(parents=True)
    (run / "recipe.json").write_text(
        json.dumps(
            {
                "policy": name,
                "variant": "direct",
                "seed": 0,
                "head": "l1",
                **vl.RECIPE,
                "chosen": "14000 (27/30)",
            }
        )
    )
    cell = vl.cell_dir("direct", 0, 0, 1)
    cell.mkdir(parents=True)
    (cell / "summary.json").write_text(
        json.dumps({"episodes": 100, "success_once": 0.81, "success_at_end": 0.7})
    )
    text = vl.main(["--report-only"]) or (results / "vision_language.md").read_text()
    with open(results / "vision_language.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["policy"], r["successes_once"]) for r in rows] == [
        ("PickCube-rgb64-direct-s0", "48"),
        (name, "81"),
    ]
    assert "14000 (27/30)" in text and "earlier run, not on disk" in text
    # the run leaves the disk: its line keeps its recipe and chosen checkpoint (the record)
    import shutil

    shutil.rmtree(vl.ROOT)
    vl.main(["--report-only"])
    text = (results / "vision_language.md").read_text()
    assert "| PickCube | direct | l1 | 20000 | 14000 (27/30) | 0 | (0, 1) | 81/100" in text
    assert "| PickCube | direct | l1 | 3000 | last | 0 | (0, 1) | 48/100" in text


def test_a_finished_run_gets_its_recipe_written_on_the_next_call(vl) -> None:
    vl.RECIPE.update(steps=20000, val_every=2000, val_episodes=30)
    run = vl.run_dir("direct", 0)
    (run / "policy_best").mkdir(parents=True)
    (run / "DONE").write_text("{}")
    (run / "policy_best" / "eval.json").write_text(
        json.dumps({"step": 4000, "success_once": 0.5, "episodes": 30})
    )
    assert vl.stage_train("direct", 0).name == "policy_best"  # no training: DONE is there
    recipe = json.loads((run / "recipe.json").read_text())
    assert recipe["policy"] == run.name and recipe["chosen"] == "4000 (15/30)"
    assert [r["policy"] for r in vl.runs_on_disk()] == [run.name]


def test_another_task_trains_under_its_own_names_and_joins_the_report(vl, tmp_path) -> None:
    from mpcot_rl.envs import UnknownTaskError

    with pytest.raises(UnknownTaskError, match="Bogus"):
        vl.main(["--task", "Bogus", "--report-only"])
    vl.TASK = "StackCube"
    name = vl.policy_name("direct", 0)
    assert name == "StackCube-rgb64-direct-s0" and vl.rgb_set().name == "StackCube-rgb64"
    assert vl.data_cost_file("StackCube").name == "data_cost_StackCube.json"
    assert vl.data_cost_file("PickCube").name == "data_cost.json"  # the first set's own name
    run = vl.ROOT / "runs" / name
    run.mkdir(parents=True)
    (run / "DONE").write_text("{}")
    vl.write_recipe("direct", 0)
    assert json.loads((run / "recipe.json").read_text())["task"] == "StackCube"
    cell = vl.cell_dir("direct", 0, 0, 1)
    cell.mkdir(parents=True)
    (cell / "summary.json").write_text(
        json.dumps({"episodes": 100, "success_once": 0.3, "success_at_end": 0.2})
    )
    text = vl.main(["--task", "StackCube", "--report-only"])
    results = tmp_path / "docs" / "results"
    with open(results / "vision_language.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [(r["task"], r["policy"], r["successes_once"]) for r in rows] == [
        ("StackCube", name, "30")
    ]
    assert "| StackCube | direct | l1 | 3000 | last | 0 | (0, 1) | 30/100" in (
        text or (results / "vision_language.md").read_text()
    )
