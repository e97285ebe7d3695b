"""A study of arms: train a few named policies on a few demo sets, evaluate cells, pair them.

The issue-9 mode studies (``scripts/multimodal_grasp.py``, ``scripts/obstacle_routes.py``) each
compare a handful of *arms* (a variant, a demo set, a list of Hydra overrides and the budget
its checkpoints are chosen at) over three training seeds, evaluate every arm at a few *cells*
(K, M, aggregation) on the same evaluation seeds, and pair the cells with McNemar tests. What
they share lives here: where each run, cell and demo set is on disk, resumable training and
evaluation, the pooled success table, the paired-test lines, the CSV and the bar plot, and the
cached closed-loop rollouts their diagnostics read. What a study measures of an episode (a
grasp, a route) and how it words its report stay in its script.

Every unit checks the disk first (a run's ``DONE``, a cell's ``summary.json``, a diagnostic
cache), so a stopped study loses at most the unit it was in.

Example:
    >>> import tempfile
    >>> arms = {"direct": Arm("direct", "two"), "mcl": Arm("mpcot", "two", budget=(5, 4))}
    >>> lay = ArmStudy("demo", "PickCube", "pd_ee_delta_pos", arms, {"two": DemoSet("two", 2)},
    ...                design_prefix="dm", root=Path(tempfile.mkdtemp()))
    >>> lay.cell("mcl", 0, (5, 4, "hard")).name
    'mcl-s0_K5_M4_hard'
    >>> lay.run("direct", 1).name
    'design-dm-direct-s1'
    >>> lay.name(("mcl", 5, 4, "hard")), lay.name(("direct", 0, 1, None))
    ('mcl (5, 4) hard', 'direct (0, 1)')
"""

from __future__ import annotations

import dataclasses
import json
import math
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpcot_rl.metrics import (
    atomic_write_text,
    cell_dir,
    cell_success_once,
    mcnemar_text,
    plot_success_bars,
    wilson_interval,
    write_rows_csv,
)

if TYPE_CHECKING:
    from mpcot_rl.study import Study

Pooled = Mapping[tuple, Mapping[int, Mapping[int, int]]]
"""Pooled cells: ``(arm, K, M, aggregation) -> {training seed: {episode seed: 0 / 1}}``."""

__all__ = [
    "COHERENT",
    "WIDTH_PAIRS",
    "Arm",
    "ArmStudy",
    "Cell",
    "DemoSet",
    "parse_arms",
    "parse_seeds",
]

COHERENT = "coherent"
"""A cell's aggregation ``"coherent"``: coherent chunk selection
(:meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`), the reasoner's own aggregation otherwise."""

Cell = tuple[int, int, "str | None"]
"""(K, M, aggregation): ``None`` is the checkpoint's own (one path), :data:`COHERENT` coherent
chunk selection, else an aggregation rule (``"hard"``, ``"soft"``)."""


@dataclasses.dataclass(frozen=True)
class Arm:
    """One arm of a study.

    Attributes:
        model: ``"direct"`` or ``"mpcot"``.
        data: the key of its :class:`DemoSet`.
        extra: Hydra overrides after the study's common ones.
        budget: the (K, M) its checkpoints are chosen at on the validation seeds.
        demos: how many of the set's demos it trains on (None: the study's count).
        val_every: how often it is validated, in steps (None: the study's).
    """

    model: str
    data: str
    extra: tuple[str, ...] = ()
    budget: tuple[int, int] = (0, 1)
    demos: int | None = None
    val_every: int | None = None

    def __post_init__(self) -> None:
        if self.model not in ("direct", "mpcot"):
            raise ValueError(f"an arm's model must be 'direct' or 'mpcot', got {self.model!r}")


@dataclasses.dataclass(frozen=True)
class DemoSet:
    """A demonstration set: its folder under the data root and how its modes are drawn
    (``mpcot demos --grasp-modes``, ``--mode-assignment``)."""

    folder: str
    grasp_modes: int = 1
    mode_assignment: str = "coin"


WIDTH_PAIRS: tuple[tuple[Cell, Cell], ...] = (
    ((5, 8, "hard"), (5, 4, "hard")),
    ((5, 4, "hard"), (5, 1, None)),
    ((5, 4, "hard"), (0, 1, None)),
)
"""The within-checkpoint pairs the multiple-choice studies test: wider than trained, width
against a single path, refinement against the bypass."""


def parse_arms(text: str, allowed: Iterable[str]) -> list[str]:
    """``--arms`` as the study scripts take it: comma-separated names of ``allowed``.

    Examples:
        >>> parse_arms("mcl,direct", ("direct", "mcl"))
        ['mcl', 'direct']
        >>> parse_arms("nope", ("direct", "mcl"))
        Traceback (most recent call last):
        ...
        ValueError: unknown arms ['nope']; choose from direct, mcl
    """
    allowed = list(allowed)
    chosen = [a for a in text.split(",") if a]
    bad = [a for a in chosen if a not in allowed]
    if bad:
        raise ValueError(f"unknown arms {bad}; choose from {', '.join(allowed)}")
    return chosen


def parse_seeds(text: str | None, allowed: Sequence[int]) -> list[int]:
    """``--seeds`` as the study scripts take it: comma-separated training seeds of ``allowed``.

    Examples:
        >>> parse_seeds("0,2", (0, 1, 2)), parse_seeds(None, (0, 1, 2))
        ([0, 2], [0, 1, 2])
        >>> parse_seeds("3", (0, 1, 2))
        Traceback (most recent call last):
        ...
        ValueError: training seeds [3] are not in the study's [0, 1, 2]
    """
    if text is None:
        return list(allowed)
    try:
        seeds = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise ValueError(f"--seeds must be comma-separated integers, got {text!r}") from None
    bad = [x for x in seeds if x not in allowed]
    if bad:
        raise ValueError(f"training seeds {bad} are not in the study's {list(allowed)}")
    return seeds


class ArmStudy:
    """The layout and the shared steps of a study of arms (module docstring).

    Args:
        name: the study's folder under ``outputs/`` (runs, cells).
        task: the task every arm trains and is evaluated on.
        control: the demos' control mode.
        arms: ``name -> Arm``, in the order a full run trains them.
        data: ``key -> DemoSet``.
        design_prefix: run folders are ``runs/<task>-<demos>/design-<prefix>-<arm>-s<seed>``.
        horizon_data: the demo set whose longest demo sets the evaluation episode (1.2 x,
            in tens, at least 100); default the first.
        common: overrides every arm trains with, before ``task.max_episode_steps``.
        demos, seeds, episodes: demos per arm, training seeds, evaluation episodes per cell.
        quick: a few-minute smoke run (4 demos, seed 0, 2 episodes, under ``quick/``).
        root: the outputs folder (default ``outputs/<name>``).
    """

    def __init__(
        self,
        name: str,
        task: str,
        control: str,
        arms: Mapping[str, Arm],
        data: Mapping[str, DemoSet],
        *,
        design_prefix: str,
        horizon_data: str | None = None,
        common: Sequence[str] = (),
        demos: int = 100,
        seeds: Sequence[int] = (0, 1, 2),
        episodes: int = 100,
        quick: bool = False,
        root: Path | None = None,
    ) -> None:
        unknown = sorted({a.data for a in arms.values()} - set(data))
        if unknown:
            raise ValueError(f"arms use demo sets {unknown} that are not in {sorted(data)}")
        self.task, self.control, self.arms, self.sets = task, control, dict(arms), dict(data)
        self.prefix, self.common, self.quick = design_prefix, tuple(common), quick
        self.horizon_data = horizon_data or next(iter(data))
        base = Path("outputs") / name if root is None else Path(root)
        self.root = base / "quick" if quick else base
        self.data = Path("data") / ("quick" if quick else "")
        self.report = self.root / "report" if quick else Path("docs/results")
        self.demos = 4 if quick else demos
        self.seeds = (0,) if quick else tuple(seeds)
        self.episodes = 2 if quick else episodes
        self.val_every, self.val_episodes = (5, 2) if quick else (500, 50)

    # ----------------------------------------------------------------- layout
    def is_direct(self, arm: str) -> bool:
        return self.arms[arm].model == "direct"

    def data_dir(self, data: str) -> Path:
        return self.data / self.sets[data].folder

    def demo_dir(self, data: str) -> Path:
        return self.data_dir(data) / self.task

    def demos_of(self, arm: str) -> int:
        """How many demos ``arm`` trains on (the quick run: all of its few)."""
        return self.demos if self.quick else (self.arms[arm].demos or self.demos)

    def val_every_of(self, arm: str) -> int:
        """How often ``arm``'s run is validated (steps)."""
        return self.val_every if self.quick else (self.arms[arm].val_every or self.val_every)

    def study(self, data: str, demos: int | None = None) -> Study:
        """The :class:`mpcot_rl.study.Study` that trains on demo set ``data``."""
        from mpcot_rl.study import Setting, Study, StudyPlan

        plan = StudyPlan.quick() if self.quick else StudyPlan.default()
        plan.work_dir = self.root
        plan.data_dir = self.data_dir(data)
        plan.settings = [Setting(self.task, demos or self.demos)]
        return Study(plan, show_progress=not self.quick)

    def run(self, arm: str, seed: int) -> Path:
        """The run folder of ``arm`` at training seed ``seed``."""
        study = self.study(self.arms[arm].data, self.demos_of(arm))
        return study.run_dir(study.plan.settings[0], "x", seed, design=f"{self.prefix}-{arm}")

    def cell(self, arm: str, seed: int, *cell: Any) -> Path:
        """The evaluation cell's folder (``cells/<arm>-s<seed>_K<K>_M<M>[_<aggregation>]``);
        the cell as one :data:`Cell` or as ``K, M, aggregation``."""
        k, m, agg = cell[0] if len(cell) == 1 else cell
        return cell_dir(self.root / "cells", f"{arm}-s{seed}", (k, m), f"_{agg}" if agg else "")

    def name(self, key: tuple) -> str:
        """A pooled cell's label, ``"mcl (5, 4) hard"``; a direct arm's ``"direct (0, 1)"``."""
        arm, k, m, agg = key
        if self.is_direct(arm):
            return f"{arm} (0, 1)"
        return f"{arm} ({k}, {m})" + (f" {agg}" if agg else "")

    # ----------------------------------------------------------------- work
    def ensure_demos(self, data: str) -> Path:
        """Plans the demo set unless it has enough demos on disk."""
        from mpcot_rl.collectors import generate_demos

        out, spec = self.demo_dir(data), self.sets[data]
        meta = out / "metadata.json"
        if not (meta.exists() and json.loads(meta.read_text())["num_episodes"] >= self.demos):
            generate_demos(
                self.task,
                self.demos,
                out,
                control_mode=self.control,
                grasp_modes=spec.grasp_modes,
                mode_assignment=spec.mode_assignment,
                workers=2,
                progress=not self.quick,
            )
        return out

    def horizon(self) -> int:
        """The evaluation episode: 1.2 x the longest demo of :attr:`horizon_data`, in tens."""
        meta = json.loads((self.demo_dir(self.horizon_data) / "metadata.json").read_text())
        return max(100, 10 * math.ceil(1.2 * meta["episode_length"]["max"] / 10))

    def train(self, arm: str, seed: int) -> Path:
        """Trains ``arm`` at ``seed`` unless done; returns its chosen checkpoint."""
        spec = self.arms[arm]
        study = self.study(spec.data, self.demos_of(arm))
        k, m = spec.budget
        extra = [
            *self.common,
            f"task.max_episode_steps={self.horizon()}",
            *spec.extra,
            f"eval.every={self.val_every_of(arm)}",
            f"eval.episodes={self.val_episodes}",
            f"eval.budget=[{k},{m}]",
        ]
        variant = "direct" if self.is_direct(arm) else "mpcot"
        study.train(study.plan.settings[0], variant, seed, extra, design=f"{self.prefix}-{arm}")
        return self.run(arm, seed) / "policy_best"

    def evaluate(self, arm: str, seed: int, cell: Cell) -> None:
        """Evaluates one cell on the evaluation seeds unless its summary is on disk."""
        from mpcot_rl.evaluation import evaluate_checkpoint

        out = self.cell(arm, seed, cell)
        if (out / "summary.json").exists():
            return
        k, m, agg = cell
        evaluate_checkpoint(
            self.train(arm, seed),  # done: returns the chosen checkpoint
            episodes=self.episodes,
            workers=2,
            budget=(k, m),
            aggregation=None if agg == COHERENT else agg,
            selection="coherent" if agg == COHERENT else "aggregate",
            out_dir=out,
            latency=False,
            show_progress=not self.quick,
        )

    def run_arms(
        self,
        arms: Iterable[str],
        seeds: Sequence[int],
        cells_of: Callable[[str], Sequence[Cell]],
        after_cell: Callable[[], None] | None = None,
    ) -> None:
        """Trains each arm at ``seeds``, then evaluates its cells (``cells_of(arm)``), each cell
        for every seed before the next so that a stopped run leaves whole cells;
        ``after_cell()`` (e.g. the report) runs after each."""
        for arm in arms:
            self.ensure_demos(self.arms[arm].data)
            for seed in seeds:
                self.train(arm, seed)
            for cell in cells_of(arm):
                for seed in seeds:
                    self.evaluate(arm, seed, cell)
                if after_cell is not None:
                    after_cell()

    def rollouts(
        self,
        arms: Iterable[str],
        cells_of: Callable[[str], Sequence[Cell]],
        episodes: int,
        measure: Callable[[Any, Path], dict],
        suffix: str,
        rollout: bool = True,
        fields: Sequence[str] = (),
    ) -> list[dict]:
        """Per-episode diagnostics of every finished run's cells ``cells_of(arm)``.

        The first ``episodes`` evaluation seeds are rolled out again and ``measure(trajectory,
        checkpoint)`` reads each episode (its TensorDict of ``[T]`` steps); the rows of a cell
        are cached beside it in ``<cell><suffix>`` (JSON). Without ``rollout``, only what is
        cached is read; with it, a cache whose rows lack one of ``fields`` (written before
        ``measure`` read them) is rolled out again.
        """
        from mpcot_rl.evaluation import checkpoint_trajectories, episode_seeds

        seeds = episode_seeds(episodes)
        rows = []
        for arm in arms:
            for seed in self.seeds:
                run = self.run(arm, seed)
                if not (run / "DONE").exists():
                    continue
                for cell in cells_of(arm):
                    k, m, agg = cell
                    path = self.cell(arm, seed, cell)
                    cache = path.with_name(path.name + suffix)
                    got = json.loads(cache.read_text()) if cache.exists() else None
                    if got is None and not rollout:
                        continue
                    if rollout and got is not None and not all(f in g for g in got for f in fields):
                        got = None  # stale: measured before these fields
                    if got is None:
                        records, kept = checkpoint_trajectories(
                            run / "policy_best",
                            (k, m),
                            seeds,
                            aggregation=None if agg == COHERENT else agg,
                            selection="coherent" if agg == COHERENT else "aggregate",
                            workers=2,
                        )
                        got = []
                        for r in records:
                            got.append(dict(episode_seed=r.seed, success_once=int(r.success_once)))
                            got[-1].update(measure(kept[r.seed], run / "policy_best"))
                        atomic_write_text(cache, json.dumps(got))
                    for g in got:
                        rows.append(
                            dict(
                                arm=arm,
                                train_seed=seed,
                                K=k,
                                M=m,
                                aggregation=agg or "single",
                                **g,
                            )
                        )
        return rows

    # ----------------------------------------------------------------- results
    @staticmethod
    def commit() -> str:
        """The short commit the report is written at (``"unknown"`` outside git)."""
        from mpcot_rl.study import _git_commit

        return _git_commit()

    def outcomes(
        self, arms: Iterable[str], cells_of: Callable[[str], Sequence[Cell]]
    ) -> tuple[list[dict], dict[tuple, dict[int, dict[int, int]]]]:
        """The per-seed rows of every evaluated cell, and the pooled cells (those evaluated at
        every training seed): ``(arm, K, M, aggregation) -> {seed: {episode seed: 0 / 1}}``."""
        rows, pooled = [], {}
        for arm in arms:
            for cell in cells_of(arm):
                k, m, agg = cell
                per_seed = {}
                for seed in self.seeds:
                    outcome = cell_success_once(self.cell(arm, seed, cell))
                    if outcome is None:
                        continue
                    per_seed[seed] = outcome
                    rows.append(
                        dict(
                            task=self.task,
                            demos=self.demos_of(arm),
                            arm=arm,
                            train_seed=seed,
                            K=k,
                            M=m,
                            aggregation=agg or "single",
                            episodes=len(outcome),
                            successes_once=sum(outcome.values()),
                        )
                    )
                if len(per_seed) == len(self.seeds):
                    pooled[(arm, k, m, agg)] = per_seed
        return rows, pooled

    def flat(self, pooled: Pooled, key: tuple) -> list[int]:
        """A pooled cell's outcomes, seed by seed and episode seed by episode seed."""
        return [v for seed in self.seeds for _, v in sorted(pooled[key][seed].items())]

    def successes(self, pooled: Pooled, key: tuple) -> int:
        """A pooled cell's successes over every training seed and episode."""
        return sum(self.flat(pooled, key))

    def success_table(
        self,
        pooled: Pooled,
        reference: Callable[[tuple], tuple | None],
        last_column: str,
        *,
        name_reference: bool = False,
    ) -> list[str]:
        """Markdown: one row per pooled cell (successes, Wilson interval, per training seed, and
        a McNemar test against ``reference(key)`` when that cell is pooled too, prefixed with
        the reference's name with ``name_reference``)."""
        n = self.episodes * len(self.seeds)
        md = [
            f"| cell | successes of {n} | 95 % interval | per training seed | {last_column} |",
            "|---|---|---|---|---|",
        ]
        for key in pooled:
            s = self.successes(pooled, key)
            lo, hi = wilson_interval(s, n)
            seeds = " / ".join(str(sum(pooled[key][x].values())) for x in self.seeds)
            ref = reference(key)
            test = "-"
            if ref is not None and ref in pooled and ref != key:
                test = self.pair_text(pooled, key, ref)
                test = f"{self.name(ref)}: {test}" if name_reference else test
            md.append(f"| {self.name(key)} | {s} | {lo:.2f}-{hi:.2f} | {seeds} | {test} |")
        return md

    def pair_text(self, pooled: Pooled, ka: tuple, kb: tuple) -> str:
        """The McNemar test of two pooled cells on the same episodes (``"n10 / n01, p = P"``)."""
        return mcnemar_text(self.flat(pooled, ka), self.flat(pooled, kb))

    def pair_lines(self, pooled: Pooled, pairs: Iterable[tuple[tuple, tuple]]) -> list[str]:
        """``- a vs b: n10 / n01, p = ...`` for each pair whose two cells are pooled."""
        return [
            f"- {self.name(ka)} vs {self.name(kb)}: {self.pair_text(pooled, ka, kb)}"
            for ka, kb in pairs
            if ka in pooled and kb in pooled
        ]

    def oracle_pairs(
        self,
        rows: Sequence[Mapping[str, str]],
        arm: str,
        direct: str,
        budget: tuple[int, int],
    ) -> tuple[dict[str, list[int]], list[Mapping[str, str]]]:
        """``scripts/path_oracle.py``'s rows of ``arm``'s checkpoints, paired per episode seed
        with ``arm``'s own hard cell at ``budget`` and ``direct``'s (0, 1) cell.

        A training seed counts when it has rows and both cells are on disk. Returns the
        paired outcomes (``"oracle"``, ``"own"``, ``"direct"``: 0 / 1 in seed then episode-seed
        order) and each counted seed's first row (its per-checkpoint figures: agreement,
        chance, spread).
        """
        paired: dict[str, list[int]] = {"oracle": [], "own": [], "direct": []}
        firsts = []
        for seed in self.seeds:
            unit = [r for r in rows if f"design-{self.prefix}-{arm}-s{seed}/" in r["checkpoint"]]
            own = cell_success_once(self.cell(arm, seed, (*budget, "hard")))
            ref = cell_success_once(self.cell(direct, seed, (0, 1, None)))
            if not unit or own is None or ref is None:
                continue
            firsts.append(unit[0])
            for r in sorted(unit, key=lambda r: int(r["seed"])):
                paired["oracle"].append(int(r["success_once"]))
                paired["own"].append(own[int(r["seed"])])
                paired["direct"].append(ref[int(r["seed"])])
        return paired, firsts

    def write_csv(self, rows: Sequence[dict], path: Path) -> None:
        """The per-seed rows of :meth:`outcomes` as CSV, the columns in the first row's order."""
        write_rows_csv(path, rows, list(rows[0]))

    def plot(self, pooled: Pooled, path: Path, title: str, xlabel: str) -> None:
        """The pooled cells as a success bar chart with Wilson bars (PNG)."""
        wins = [self.successes(pooled, key) for key in pooled]
        plot_success_bars(
            path,
            [self.name(key) for key in pooled],
            wins,
            self.episodes * len(self.seeds),
            title=title,
            xlabel=xlabel,
        )
