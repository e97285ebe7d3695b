"""PegInsertionSide's study pieces: the phase reader, the recipe candidates and their report.

``scripts/peg_insertion.py`` reads where an episode stopped from raw states in the hole's frame;
``scripts/headroom_recipes.py`` builds each candidate's overrides (the task's relative set, an
input noise of the candidate's own) and keeps the report's rows of runs that are not on disk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests._scripts import SCRIPTS, load_script


def _script(name: str):
    return load_script(name, name)


def _peg_state(t: int) -> np.ndarray:
    s = np.zeros((t, 43))
    s[:, 28] = s[:, 38] = 1.0  # identity orientations: the peg's axis is the hole's
    s[:, 32], s[:, 33], s[:, 42] = 0.1, 0.02, 0.023  # half length, radius, hole radius
    s[:, 35], s[:, 37] = 0.3, 0.08  # the hole's mouth at x = 0.3, 8 cm up
    s[:, 27] = 0.02  # resting on the table
    return s


def test_the_phase_reader_tells_each_way_an_episode_stops() -> None:
    peg = _script("peg_insertion")
    s = _peg_state(3)  # the mouth at x = 0.2 (hole centre 0.3, half length 0.1)
    assert peg.phase_of(s)["phase"] == "never lifted"
    s[1:, 27] = 0.08  # lifted 6 cm, the head far from the hole
    got = peg.phase_of(s)
    assert got["phase"] == "lifted, not aligned" and got["lift_cm"] == 6.0
    assert got["offset_mm"] is None  # never within 3 cm of the mouth
    s[2, 25], s[2, 26] = 0.08, 0.002  # head 2 cm short of the mouth, 2 mm off the axis
    got = peg.phase_of(s)
    assert got["phase"] == "aligned, not inserted" and got["offset_mm"] == 2.0
    assert got["depth_cm"] == -2.0 and got["inside_cm"] is None
    s[2, 26], s[2, 37] = 0.0, 0.085  # 5 mm off in z: outside the 3 mm clearance
    assert peg.phase_of(s)["phase"] == "lifted, not aligned"
    s[2, 25] = 0.15  # in the hole 5 cm (a state the walls allow only within the clearance)
    got = peg.phase_of(s)
    assert got["phase"] == "aligned, not inserted" and got["depth_cm"] == 5.0
    assert got["inside_cm"] == 5.0
    s[2, 25] = 0.19  # 9 cm in: the head 1 cm from the hole's centre (success needs -1.5 cm)
    assert peg.phase_of(s)["phase"] == "inserted"


def test_the_study_layout_uses_the_tasks_horizon_and_both_arms_cells() -> None:
    peg = _script("peg_insertion")
    lay = peg.Layout(quick=False)
    assert lay.horizon() == 300 and lay.demo_dir("planned") == Path(
        "data/headroom/PegInsertionSide"
    )
    assert lay.cells("direct") == [(0, 1, None)] and (5, 4, "hard") in lay.cells("mcl")
    assert "policy.state_features=peginsertion_hole" in peg.RECIPE


def test_recipe_candidates_read_the_tasks_features_and_their_own_noise(tmp_path: Path) -> None:
    rec = _script("headroom_recipes")
    plan = rec.Plan(
        rec.argparse.Namespace(
            quick=False,
            tasks="PegInsertionSide",
            candidates="l1",
            steps=6000,
            every=1000,
            val_episodes=30,
            train_seeds="0,2",
        )
    )
    assert plan.train_seeds == [0, 2]
    assert plan.run_dir("PegInsertionSide", "l1_hole_dagger", 2).name == "design-l1_hole_dagger-s2"
    with pytest.raises(SystemExit, match="--train-seeds takes non-negative integers"):
        rec.parse_seeds("0,one")
    # the second round aggregates both rounds' segments (DAgger), 50 of each
    two = rec.overrides(plan, "l1_hole_dagger2", "PegInsertionSide")
    assert f"data.extra_paths=[{rec.PEG_DAGGER},{rec.PEG_DAGGER2}]" in two
    assert "data.extra_max_episodes=50" in two
    assert "optim.ema_decay=0.999" in rec.overrides(plan, "l1_hole_dagger_ema", "PegInsertionSide")
    assert "policy.state_features=peginsertion_relative" in rec.overrides(
        plan, "l1_relative", "PegInsertionSide"
    )
    assert "policy.input_noise=0.1" in rec.overrides(plan, "l1", "PegInsertionSide")
    own = rec.overrides(plan, "l1_hole_noise0", "PegInsertionSide")
    assert [o for o in own if o.startswith("policy.input_noise=")] == ["policy.input_noise=0.0"]
    # a candidate's own schedule replaces the default one (each key once), not a smoke run's
    long = rec.overrides(plan, "l1_hole_long", "PegInsertionSide")
    steps = [o for o in long if o.split("=")[0] in ("optim.steps", "eval.every")]
    assert steps == ["optim.steps=30000", "eval.every=5000"]
    plan.quick = True
    quick = rec.overrides(plan, "l1_hole_long", "PegInsertionSide")
    assert [o for o in quick if o.startswith("optim.steps=")] == ["optim.steps=6000"]
    plan.quick = False
    with pytest.raises(SystemExit, match="PullCubeTool has no task-relative feature set"):
        rec.overrides(plan, "l1_relative", "PullCubeTool")
    # the report keeps the rows of runs that are not on this disk
    (tmp_path / "headroom_recipes.csv").write_text(
        "task,candidate,step,val_episodes,val_successes\n"
        "LiftPegUpright,l1,1000,30,3\nPegInsertionSide,l1_hole,1000,30,1\n"
    )
    (tmp_path / "headroom_recipes.md").write_text(
        "| task | candidate | x | y | z |\n|---|---|---|---|---|\n"
        "| LiftPegUpright | l1 | 1000: 3 | 1000: 3/30 | 869 |\n"
        "| PegInsertionSide | l1_hole | 1000: 1 | 1000: 1/30 | 10 |\n"
    )
    rows, lines = rec._committed(tmp_path, {("PegInsertionSide", "l1_hole")})
    assert [(r["task"], r["candidate"]) for r in rows] == [("LiftPegUpright", "l1")]
    assert lines == ["| LiftPegUpright | l1 | 1000: 3 | 1000: 3/30 | 869 |"]


def test_the_study_names_bad_arms_and_seeds() -> None:
    import subprocess
    import sys

    for argv, message in (
        (["--arms", "nope"], "unknown arms ['nope']; choose from direct, mcl"),
        (["--seeds", "7"], "training seeds [7] are not in the study's [0, 1, 2]"),
    ):
        got = subprocess.run(
            [sys.executable, str(SCRIPTS / "peg_insertion.py"), *argv],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert got.returncode == 2 and message in got.stderr, (argv, got.stderr[-500:])


def test_validation_phases_summarise_the_cached_episodes(tmp_path: Path) -> None:
    """A checkpoint whose episodes are cached is summarised without a rollout; an episode that
    was not inserted but had the head past the mouth is counted as in the hole."""
    peg = _script("peg_insertion")
    cache = tmp_path / "phases.csv"
    cache.write_text(
        "checkpoint,seed,success_once,phase,lift_cm,offset_mm,depth_cm,inside_cm\n"
        'ck,5000,0,"lifted, not aligned",5.0,,3.0,\n'  # past the mouth's plane, beside the box
        'ck,5001,0,"aligned, not inserted",5.0,2.0,4.5,4.5\n'
        "ck,5002,1,inserted,5.0,1.0,9.0,9.0\n"
        'other,5000,0,"never lifted",0.0,,-20.0,\n'
    )
    line = peg.validation_phases("ck", episodes=3, cache=cache)
    assert line.startswith("ck: 1/3 successes; never lifted 0, lifted, not aligned 1, aligned")
    assert "(of those not inserted, 1 had the head in the hole)" in line
    assert line.endswith("median closest offset 1.50 mm")
