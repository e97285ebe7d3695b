"""Success statistics and per-episode records shared by evaluation, sweeps and reports.

Example:
    >>> from mpcot_rl.metrics import wilson_interval
    >>> low, high = wilson_interval(9, 10)
    >>> round(low, 4), round(high, 4)
    (0.5958, 0.9821)
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Any

# two-sided 95% normal quantile
Z_95 = 1.959963984540054


def wilson_interval(successes: int, trials: int, *, z: float = Z_95) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion.

    Unlike the normal ("Wald") interval it stays inside [0, 1] and does not collapse to a point at
    0/N or N/N, which matters for success rates near 0 % or 100 %. See
    https://en.wikipedia.org/wiki/Binomial_proportion_confidence_interval#Wilson_score_interval

    Args:
        successes: number of successful trials, ``0 <= successes <= trials``.
        trials: number of trials, ``>= 1``.
        z: normal quantile (1.96 for 95 %).

    Returns:
        ``(low, high)`` bounds of the interval.

    Raises:
        ValueError: for negative counts or ``successes > trials``.
    """
    if trials < 1:
        raise ValueError(f"trials must be >= 1, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in [0, trials={trials}], got {successes}")
    n = float(trials)
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2.0 * n)) / denom
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n)) / denom
    low = 0.0 if successes == 0 else max(0.0, centre - half)  # exact at the ends, no rounding
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


@dataclass
class EpisodeRecord:
    """One evaluated episode.

    Attributes:
        task: registry name of the task.
        episode: index of the episode within the evaluation (0-based).
        seed: the reset seed that produced the episode's initial scene.
        success_once: the success condition held at some step.
        success_at_end: the success condition held at the last step.
        steps: number of env steps the episode ran.
        cumulative_success_rate: success_once rate over episodes ``0..episode``.
    """

    task: str
    episode: int
    seed: int
    success_once: bool
    success_at_end: bool
    steps: int
    cumulative_success_rate: float = float("nan")


def with_cumulative_rate(records: Sequence[EpisodeRecord]) -> list[EpisodeRecord]:
    """Returns the records sorted by episode with ``cumulative_success_rate`` filled in."""
    out: list[EpisodeRecord] = []
    hits = 0
    for i, rec in enumerate(sorted(records, key=lambda r: r.episode)):
        hits += int(rec.success_once)
        out.append(EpisodeRecord(**{**asdict(rec), "cumulative_success_rate": hits / (i + 1)}))
    return out


def summarize(records: Sequence[EpisodeRecord]) -> dict[str, Any]:
    """Success rates with 95 % Wilson intervals and the mean episode length.

    Args:
        records: evaluated episodes (at least one).

    Returns:
        A JSON-ready dict with ``episodes``, ``success_once``, ``success_once_ci``,
        ``success_at_end``, ``success_at_end_ci`` and ``mean_steps``.
    """
    if not records:
        raise ValueError("summarize needs at least one episode record, got none")
    n = len(records)
    once = sum(int(r.success_once) for r in records)
    end = sum(int(r.success_at_end) for r in records)
    return {
        "episodes": n,
        "success_once": once / n,
        "success_once_ci": list(wilson_interval(once, n)),
        "success_at_end": end / n,
        "success_at_end_ci": list(wilson_interval(end, n)),
        "mean_steps": sum(r.steps for r in records) / n,
    }


def episode_outcomes(records: Sequence[EpisodeRecord]) -> dict[str, list[int]]:
    """Per-episode outcomes in seed order, for paired tests between cells on the same seeds.

    Examples:
        >>> r = [EpisodeRecord("PickCube", 1, 11, False, False, 50, 0.0),
        ...      EpisodeRecord("PickCube", 0, 10, True, False, 30, 1.0)]
        >>> episode_outcomes(r)["episode_seeds"], episode_outcomes(r)["episode_success_once"]
        ([10, 11], [1, 0])
    """
    ordered = sorted(records, key=lambda r: r.seed)
    return {
        "episode_seeds": [int(r.seed) for r in ordered],
        "episode_success_once": [int(r.success_once) for r in ordered],
        "episode_success_at_end": [int(r.success_at_end) for r in ordered],
    }


def mean_sd(values: Sequence[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for a single value), e.g. over training seeds.

    Examples:
        >>> mean_sd([1.0, 3.0])
        (2.0, 1.4142135623730951)
    """
    import statistics

    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Writes ``text`` to ``path`` so that readers never see a half-written file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # mkstemp makes it private
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_rows_csv(
    path: str | os.PathLike[str],
    rows: Iterable[Mapping[str, Any]],
    columns: Sequence[str],
    *,
    extrasaction: str = "ignore",
) -> None:
    """Writes dict rows as CSV with exactly ``columns`` (header first), atomically.

    The one CSV writer of results tables (``test_time_scaling.csv``, ``online_rl.csv``, the
    diagnostic scripts' tables): keys outside ``columns`` are dropped (``extrasaction="raise"``
    refuses them), missing ones are written empty.

    Examples:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "t.csv"
        >>> write_rows_csv(out, [{"task": "PickCube", "K": 5, "note": "dropped"}], ("task", "K"))
        >>> out.read_text().splitlines()
        ['task,K', 'PickCube,5']
        >>> read_rows_csv(out)
        [{'task': 'PickCube', 'K': '5'}]
    """
    import io

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=list(columns), extrasaction=extrasaction)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write_text(path, buf.getvalue())


def read_rows_csv(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """The rows of a CSV file as dicts of strings; ``[]`` when the file does not exist."""
    path = Path(path)
    if not path.exists():
        return []
    with path.open(encoding="utf-8", newline="") as f:
        return list(csv.DictReader(f))


def table_cells(line: str) -> list[str]:
    """The stripped cells of one Markdown table row.

    Example:
        >>> table_cells("| a | 3 |")
        ['a', '3']
    """
    return [c.strip() for c in line.strip().strip("|").split("|")]


def read_table_rows(path: str | os.PathLike[str], keep: Callable[[list[str]], bool]) -> list[str]:
    r"""The Markdown table rows of a report whose cells ``keep`` accepts, as they stand.

    What a study script reads to carry over the rows of runs that are not on this disk when it
    rewrites its report (the CSV side: :func:`read_rows_csv`).

    Args:
        path: a Markdown file; missing: ``[]``.
        keep: called with a row's :func:`table_cells` (``| a | b |`` -> ``["a", "b"]``); header and
            separator rows are passed too, so it should check what it reads.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "r.md"
        >>> _ = f.write_text("| run | n |\n|---|---|\n| a | 3 |\n| b | 4 |\n")
        >>> read_table_rows(f, lambda cells: cells[0] == "b")
        ['| b | 4 |']
    """
    path = Path(path)
    if not path.exists():
        return []
    return [
        line
        for line in path.read_text(encoding="utf-8").splitlines()
        if line.startswith("| ") and keep(table_cells(line))
    ]


def write_records_csv(path: str | os.PathLike[str], records: Iterable[EpisodeRecord]) -> None:
    """Writes episode records as CSV (one row per episode, header included), atomically."""
    import io

    buf = io.StringIO()
    names = [f.name for f in fields(EpisodeRecord)]
    writer = csv.DictWriter(buf, fieldnames=names)
    writer.writeheader()
    for rec in records:
        writer.writerow(asdict(rec))
    atomic_write_text(path, buf.getvalue())


def read_records_csv(path: str | os.PathLike[str]) -> list[EpisodeRecord]:
    """Reads records written by :func:`write_records_csv`."""
    with open(path, encoding="utf-8", newline="") as f:
        rows = list(csv.DictReader(f))
    out = []
    for row in rows:
        out.append(
            EpisodeRecord(
                task=row["task"],
                episode=int(row["episode"]),
                seed=int(row["seed"]),
                success_once=row["success_once"] == "True",
                success_at_end=row["success_at_end"] == "True",
                steps=int(row["steps"]),
                cumulative_success_rate=float(row["cumulative_success_rate"]),
            )
        )
    return out


def cell_dir(
    root: str | os.PathLike[str], run: str, budget: Sequence[int], suffix: str = ""
) -> Path:
    """The folder of one evaluation cell: ``root / f"{run}_K{K}_M{M}{suffix}"``.

    The layout every study script writes cells in (``evaluate_checkpoint(..., out_dir=...)``
    puts ``episodes.csv`` and ``summary.json`` there); ``run`` may hold a sub-folder
    (``"PickCube-25/mpcot-s0"``). ``suffix`` tells apart cells of one run and budget that
    differ in something else, e.g. the language ablation's ``"_wrong"`` instruction.

    Examples:
        >>> cell_dir("outputs/validated/cells", "PickCube-25/mpcot-s0", (5, 4)).as_posix()
        'outputs/validated/cells/PickCube-25/mpcot-s0_K5_M4'
        >>> cell_dir("cells", "suite-mpcot-s0_PickCube", (5, 4), "_wrong").as_posix()
        'cells/suite-mpcot-s0_PickCube_K5_M4_wrong'
    """
    k, m = (int(x) for x in budget)
    if suffix and ("/" in suffix or "\\" in suffix):
        raise ValueError(f"cell suffix {suffix!r} must not contain a path separator")
    return Path(root) / f"{run}_K{k}_M{m}{suffix}"


def cell_success_once(cell: str | os.PathLike[str]) -> dict[int, int] | None:
    """``{episode seed: success_once}`` of a cell's ``episodes.csv``; None if it has none yet.

    What a paired test between two cells on the same seeds reads.

    Examples:
        >>> import tempfile
        >>> d = Path(tempfile.mkdtemp()) / "mpcot-s0_K5_M4"
        >>> print(cell_success_once(d))
        None
        >>> write_records_csv(d / "episodes.csv", [EpisodeRecord("PickCube", 0, 10000, True,
        ...     False, 40, 1.0), EpisodeRecord("PickCube", 1, 10001, False, False, 50, 0.5)])
        >>> cell_success_once(d)
        {10000: 1, 10001: 0}
    """
    path = Path(cell) / "episodes.csv"
    if not path.exists():
        return None
    return {r.seed: int(r.success_once) for r in read_records_csv(path)}


def write_json(path: str | os.PathLike[str], obj: Any) -> None:
    """Writes ``obj`` as indented JSON, atomically."""
    atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def mcnemar_exact(a: Sequence[int | bool], b: Sequence[int | bool]) -> dict[str, float]:
    """Exact (binomial) McNemar test for two variants evaluated on the same episodes.

    Only the discordant pairs carry information: ``n01`` episodes that ``a`` failed and ``b``
    solved, ``n10`` the reverse. Under the null hypothesis of equal success rates each
    discordant pair is a fair coin, so the two-sided p-value is
    ``min(1, 2 * P[Binomial(n01 + n10, 1/2) <= min(n01, n10)])``.

    Args:
        a: per-episode outcomes (0/1) of the first variant.
        b: outcomes of the second variant on the same episodes, in the same order.

    Returns:
        ``{"n01", "n10", "p_value"}`` (p = 1 with no discordant pair).

    Examples:
        >>> mcnemar_exact([0] * 10 + [1] * 10, [1] * 20)  # b solves 10 more, never fewer
        {'n01': 10, 'n10': 0, 'p_value': 0.001953125}
    """
    if len(a) != len(b):
        raise ValueError(f"paired outcomes need equal lengths, got {len(a)} and {len(b)}")
    n01 = sum(1 for x, y in zip(a, b, strict=True) if not x and y)
    n10 = sum(1 for x, y in zip(a, b, strict=True) if x and not y)
    n = n01 + n10
    if n == 0:
        return {"n01": 0, "n10": 0, "p_value": 1.0}
    tail = sum(math.comb(n, i) for i in range(min(n01, n10) + 1)) / 2**n
    return {"n01": n01, "n10": n10, "p_value": min(1.0, 2.0 * tail)}


def mcnemar_text(a: Sequence[int | bool], b: Sequence[int | bool]) -> str:
    """:func:`mcnemar_exact` as the reports print it: ``"n10 / n01, p = P"``.

    ``n10`` episodes only ``a`` solved, ``n01`` only ``b``; ``P`` to three significant digits.

    Examples:
        >>> mcnemar_text([0] * 10 + [1] * 10, [1] * 20)
        '0 / 10, p = 0.00195'
    """
    t = mcnemar_exact(a, b)
    return f"{t['n10']} / {t['n01']}, p = {t['p_value']:.3g}"


def _wilson_errors(successes: Sequence[int], trials: int) -> tuple[list[float], list[list[float]]]:
    """Rates and their 95 % Wilson error bars as matplotlib takes them (``[below, above]``)."""
    rates = [w / trials for w in successes]
    bounds = [wilson_interval(w, trials) for w in successes]
    below = [r - lo for r, (lo, _) in zip(rates, bounds, strict=True)]
    above = [hi - r for r, (_, hi) in zip(rates, bounds, strict=True)]
    return rates, [below, above]


def plot_success_bars(
    path: str | os.PathLike[str],
    labels: Sequence[str],
    successes: Sequence[int],
    trials: int,
    *,
    title: str,
    xlabel: str,
) -> None:
    """A horizontal bar chart of success rates with 95 % Wilson bars, first label on top (PNG).

    Args:
        path: the PNG to write.
        labels: one per bar, e.g. ``"mcl (5, 4) hard"``.
        successes: the successes of each bar, out of ``trials``.
        trials: episodes per bar.
        title: the figure's title.
        xlabel: the x axis's label (say what was pooled).

    Example:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "bars.png"
        >>> plot_success_bars(out, ["direct", "mpcot"], [143, 125], 300, title="t", xlabel="x")
        >>> out.stat().st_size > 0
        True
    """
    if len(labels) != len(successes):
        raise ValueError(f"{len(labels)} labels for {len(successes)} success counts")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rates, (below, above) = _wilson_errors(successes, trials)
    err = [below[::-1], above[::-1]]
    fig, ax = plt.subplots(figsize=(7, 0.35 * len(labels) + 1.2))
    ax.barh(list(labels)[::-1], rates[::-1], xerr=err, color="tab:blue", capsize=3)
    ax.set_xlim(0, 1)
    ax.set_xlabel(xlabel)
    ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_success_lines(
    path: str | os.PathLike[str],
    x: Sequence[float],
    series: Mapping[str, Sequence[int | None]],
    trials: int,
    *,
    title: str,
    xlabel: str,
) -> None:
    """Success rate against ``x`` for each series, with 95 % Wilson bars (PNG).

    Args:
        path: the PNG to write.
        x: the x values (e.g. demo counts), one per point.
        series: ``label -> successes at each x`` out of ``trials`` (None: not measured, left
            out of the line).
        trials: episodes per point.
        title: the figure's title.
        xlabel: the x axis's label.

    Example:
        >>> import tempfile, pathlib
        >>> out = pathlib.Path(tempfile.mkdtemp()) / "lines.png"
        >>> plot_success_lines(out, [50, 100], {"direct": [260, 277], "mcl": [None, 297]}, 300,
        ...                    title="t", xlabel="demos")
        >>> out.stat().st_size > 0
        True
    """
    bad = {k: len(v) for k, v in series.items() if len(v) != len(x)}
    if bad:
        raise ValueError(f"series {bad} must have one value per x ({len(x)})")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4))
    for label, wins in series.items():
        pts = [(xi, w) for xi, w in zip(x, wins, strict=True) if w is not None]
        if not pts:
            continue
        xs = [p[0] for p in pts]
        rates, err = _wilson_errors([w for _, w in pts], trials)
        ax.errorbar(xs, rates, yerr=err, marker="o", capsize=3, label=label)
    ax.set_xticks(list(x))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(f"success once (of {trials})")
    ax.set_title(title)
    ax.legend(loc="lower right")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
