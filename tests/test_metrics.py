"""Wilson intervals, episode records and their files."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from mpcot_rl.metrics import (
    EpisodeRecord,
    read_records_csv,
    summarize,
    wilson_interval,
    with_cumulative_rate,
    write_records_csv,
)


@pytest.mark.parametrize(
    ("k", "n", "expected"),
    [
        # reference values: statsmodels proportion_confint(k, n, method="wilson")
        (9, 10, (0.5958, 0.9821)),
        (0, 10, (0.0, 0.2775)),
        (10, 10, (0.7225, 1.0)),
        (50, 100, (0.4038, 0.5962)),
        (90, 100, (0.8256, 0.9448)),
    ],
)
def test_wilson_matches_reference(k: int, n: int, expected: tuple[float, float]) -> None:
    low, high = wilson_interval(k, n)
    assert low == pytest.approx(expected[0], abs=1e-4)
    assert high == pytest.approx(expected[1], abs=1e-4)


def test_wilson_is_exact_at_the_ends() -> None:
    assert wilson_interval(0, 3)[0] == 0.0
    assert wilson_interval(3, 3)[1] == 1.0


def test_wilson_contains_point_estimate_and_shrinks_with_n() -> None:
    small = wilson_interval(7, 10)
    large = wilson_interval(700, 1000)
    assert small[0] < 0.7 < small[1]
    assert (large[1] - large[0]) < (small[1] - small[0])


@pytest.mark.parametrize(("k", "n"), [(1, 0), (-1, 5), (6, 5)])
def test_wilson_rejects_bad_counts(k: int, n: int) -> None:
    with pytest.raises(ValueError, match="must be"):
        wilson_interval(k, n)


def _records() -> list[EpisodeRecord]:
    return [
        EpisodeRecord("PickCube", 1, 10_001, False, False, 100),
        EpisodeRecord("PickCube", 0, 10_000, True, True, 61),
        EpisodeRecord("PickCube", 2, 10_002, True, False, 100),
    ]


def test_cumulative_rate_and_summary() -> None:
    recs = with_cumulative_rate(_records())
    assert [r.episode for r in recs] == [0, 1, 2]
    assert [r.cumulative_success_rate for r in recs] == pytest.approx([1.0, 0.5, 2 / 3])
    summary = summarize(recs)
    assert summary["episodes"] == 3
    assert summary["success_once"] == pytest.approx(2 / 3)
    assert summary["success_at_end"] == pytest.approx(1 / 3)
    assert summary["mean_steps"] == pytest.approx(87.0)
    assert summary["success_once_ci"][0] < 2 / 3 < summary["success_once_ci"][1]
    with pytest.raises(ValueError, match="at least one"):
        summarize([])


def test_records_round_trip(tmp_path: Path) -> None:
    recs = with_cumulative_rate(_records())
    path = tmp_path / "sub" / "episodes.csv"
    write_records_csv(path, recs)
    back = read_records_csv(path)
    assert back == recs
    assert not math.isnan(back[-1].cumulative_success_rate)
    assert not list(path.parent.glob(".*.tmp"))  # no temporary file left behind


def test_cell_dir_suffix_and_a_bad_suffix():
    from mpcot_rl.metrics import cell_dir

    assert cell_dir("c", "run", (5, 4), "_wrong").name == "run_K5_M4_wrong"
    assert cell_dir("c", "a/run", ("0", "1")).as_posix() == "c/a/run_K0_M1"
    with pytest.raises(ValueError, match="'_a/b'"):
        cell_dir("c", "run", (5, 4), "_a/b")
