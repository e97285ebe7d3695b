"""``mpcot study``: the test-time scaling study (issue 9), resumable, cached per cell.

Stages, in order (each skips what is already on disk, so a killed study loses at most the unit
of work it was in: a training run resumes from its last checkpoint, an evaluation cell reruns):

1. ``demos``: one motion-planned demonstration set per task; the low-data settings use its first
   N episodes (``data.max_episodes``), so the subsets are nested.
2. ``design``: the path-mechanism candidates (the paper's code scale and ``gamma_div``, the
   geometry-relative ones, winner-takes-all) trained on the first setting with training seed 0
   and compared on *validation* seeds (5000+) at the inference budget; the best success_once
   becomes the ``mpcot`` variant of the main stage (ties go to the earlier, simpler candidate).
3. ``main``: per setting and training seed, ``direct`` (0, 1), ``latent_cot`` (trained (3, 1),
   deployed (5, 1)) and ``mpcot`` (trained (3, 2)) swept over the grid on the evaluation seeds
   (10000+), the same seeds for every cell.
4. ``diagnostics``: path statistics on demonstration states (averaged over inference code
   seeds) and the scorer's top-1 agreement with the ground truth in closed loop (validation
   seeds), per MPCoT checkpoint.
5. ``selection``: can choosing among the paths help? The oracle upper bound and a scorer fitted to
   closed-loop ground truth, per MPCoT checkpoint (:mod:`mpcot_rl.selection_study`), reported in
   ``path_selection.{csv,md}``.
6. ``report``: ``test_time_scaling.csv`` (exact columns below), ``test_time_scaling.md`` with
   tables, paired tests and plots.

Example:
    >>> from mpcot_rl.study import StudyPlan, estimate_seconds
    >>> plan = StudyPlan.quick()
    >>> [f"{s.task}:{s.demos}" for s in plan.settings]
    ['PickCube:10']
    >>> estimate_seconds(plan) > 0
    True
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import json
import logging
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from mpcot_rl.metrics import (
    atomic_write_text,
    cell_dir,
    mcnemar_exact,
    mean_sd,
    write_rows_csv,
)

logger = logging.getLogger(__name__)

CSV_COLUMNS = (
    "task",
    "demos",
    "variant",
    "train_seed",
    "K",
    "M",
    "aggregation",
    "episodes",
    "successes_once",
    "successes_at_end",
    "latency_ms",
)
"""The columns of ``docs/results/test_time_scaling.csv``, in this order (issue 9)."""


def task_configs() -> dict[str, str]:
    """Single-arm registered tasks that ship a ``configs/task/`` recipe -> its name.

    Read from the task registry (:func:`mpcot_rl.envs.tasks.task_config_names`), so a task
    registered with its YAML is a study setting without a change here.
    """
    from mpcot_rl.envs.tasks import get_task, task_config_names

    return {n: c for n, c in task_config_names().items() if get_task(n).num_arms == 1}


TASK_CONFIGS = task_configs()
"""Registry task name -> ``configs/task/`` entry."""

MPCOT_GRID: tuple[tuple[int, int], ...] = (
    (0, 1),
    (1, 3),
    (3, 2),
    (5, 4),
    (7, 6),
    (5, 1),
    (5, 2),
    (5, 8),
    (1, 4),
    (3, 4),
    (7, 4),
)
"""Soft-aggregation cells of each MPCoT checkpoint: the paper's diagonal, M at K = 5, K at M = 4."""

AGGREGATION_CELLS: tuple[tuple[int, int, str], ...] = ((5, 4, "hard"), (5, 4, "uniform"))

DESIGN_CANDIDATES: dict[str, tuple[str, ...]] = {
    "paper": (
        "reasoner.code_scale=0.02",
        "reasoner.code_scale_mode=absolute",
        "loss.gamma_div=null",
    ),
    "geometry": (
        "reasoner.code_scale=0.5",
        "reasoner.code_scale_mode=relative",
        "loss.gamma_div=median",
    ),
    "geometry_wta": (
        "reasoner.code_scale=0.5",
        "reasoner.code_scale_mode=relative",
        "loss.gamma_div=median",
        "loss.lambda_wta=1.0",
    ),
    "geometry_deep": (
        "reasoner.code_scale=0.5",
        "reasoner.code_scale_mode=relative",
        "loss.gamma_div=median",
        "model.train_budget=[5,4]",
    ),
    "geometry_wta_deep": (
        "reasoner.code_scale=0.5",
        "reasoner.code_scale_mode=relative",
        "loss.gamma_div=median",
        "loss.lambda_wta=1.0",
        "model.train_budget=[5,4]",
    ),
}
"""Path-mechanism candidates compared on validation seeds (all with shared dropout masks and
the (0, 1) bypass draw, which are fixes, not options). The ``_deep`` candidates train at the
deployment budget (5, 4) instead of the paper's (3, 2): a weight-tied refiner run for more steps
than it was trained for moves the latent where the head has never decoded."""

DESIGN_CELLS: tuple[tuple[int, int, str], ...] = (
    (5, 4, "soft"),
    (5, 4, "hard"),
    (0, 1, "soft"),
    (3, 2, "soft"),
    (5, 1, "soft"),
)
"""Validation cells of each design candidate; the choice is made on the first."""

VARIANT_MODELS = {"direct": "direct", "latent_cot": "latent_cot", "mpcot": "mpcot"}

VALIDATION_BUDGETS: dict[str, tuple[int, int]] = {
    "direct": (0, 1),
    "latent_cot": (5, 1),
    "mpcot": (5, 8),
}
"""The budget each variant's checkpoints are chosen at on validation seeds (validated settings)."""


@dataclasses.dataclass(frozen=True)
class ValidatedRecipe:
    """A setting trained with its own recipe and evaluated at its best *validation* checkpoint.

    Every variant of the setting trains with ``overrides`` (the direct recipe chosen on validation
    seeds, applied to all variants alike), is evaluated every ``val_every`` steps on
    ``val_episodes`` validation seeds at its :data:`VALIDATION_BUDGETS` budget, and the study
    evaluates the kept ``policy_best`` checkpoint. The runs live under the plan's
    ``validated_dir / "runs"``, where ``scripts/validated_selection.py`` trains the same direct
    and MPCoT runs (one home for them), and a cell that script already evaluated on the same
    checkpoint and seeds is adopted instead of re-run (evaluation is deterministic).
    """

    overrides: tuple[str, ...]
    val_every: int
    val_episodes: int


VALIDATED_SETTINGS: dict[str, ValidatedRecipe] = {
    "LiftPegUpright-100": ValidatedRecipe(
        overrides=(
            "policy.state_history=true",
            "policy.input_noise=0.1",
            "policy.normalization=mean_std",
            "optim.steps=6000",
            "optim.decay_steps=6000",
            "checkpoint.every=1000",
        ),
        val_every=1000,
        val_episodes=30,
    ),
}
"""Settings with a validated recipe (``docs/results/headroom_recipes.md`` chose LiftPegUpright's;
the study's first two settings keep their session-2 protocol: last checkpoint, tiny_cpu)."""


@dataclasses.dataclass(frozen=True)
class Setting:
    """One task at one number of training demonstrations."""

    task: str
    demos: int

    @property
    def name(self) -> str:
        return f"{self.task}-{self.demos}"


@dataclasses.dataclass
class StudyPlan:
    """What the study runs (see the module docstring)."""

    settings: list[Setting]
    train_seeds: tuple[int, ...] = (0, 1, 2)
    episodes: int = 100
    val_episodes: int = 50
    grid: tuple[tuple[int, int], ...] = MPCOT_GRID
    aggregation_cells: tuple[tuple[int, int, str], ...] = AGGREGATION_CELLS
    design: dict[str, tuple[str, ...]] = dataclasses.field(
        default_factory=lambda: dict(DESIGN_CANDIDATES)
    )
    base_overrides: tuple[str, ...] = ("experiment=tiny_cpu",)
    demos_total: int = 100
    workers: int = 2
    gt_episodes: int = 3
    selection: dict[str, int] = dataclasses.field(
        default_factory=lambda: {
            "oracle_episodes": 50,
            "collect_episodes": 60,
            "agreement_episodes": 25,
            "lookahead_episodes": 50,
        }
    )
    work_dir: Path = Path("outputs/study")
    out_dir: Path = Path("docs/results")
    data_dir: Path = Path("data/study")
    validated: dict[str, ValidatedRecipe] = dataclasses.field(
        default_factory=lambda: dict(VALIDATED_SETTINGS)
    )
    validated_dir: Path = Path("outputs/validated")

    @classmethod
    def default(cls) -> StudyPlan:
        """The study as run for the README: StackCube from 25 and PickCube from 10 demos."""
        return cls(settings=[Setting("StackCube", 25), Setting("PickCube", 10)])

    @classmethod
    def quick(cls) -> StudyPlan:
        """A few-minute smoke version (one setting, one seed, short training, few episodes)."""
        return cls(
            settings=[Setting("PickCube", 10)],
            train_seeds=(0,),
            episodes=4,
            val_episodes=4,
            grid=((0, 1), (5, 1), (5, 2)),
            aggregation_cells=((5, 2, "hard"),),
            design={k: DESIGN_CANDIDATES[k] for k in ("paper", "geometry")},
            base_overrides=("experiment=tiny_cpu", "optim.steps=30", "checkpoint.every=10"),
            demos_total=10,
            gt_episodes=1,
            workers=1,  # 4-episode cells: starting two worker processes per cell costs more
            selection={
                "oracle_episodes": 1,
                "collect_episodes": 4,
                "agreement_episodes": 1,
                "lookahead_episodes": 1,
            },
        )


# --------------------------------------------------------------------------- cost estimate
_TRAIN_SECONDS = {"direct": 60.0, "latent_cot": 110.0, "mpcot": 150.0}  # tiny_cpu, 3000 steps
_STEP_SECONDS = 1.0 / 300.0  # seconds per env step of one evaluation cell, 2 workers (measured)


def _train_scale(plan: StudyPlan, setting: Setting | None = None) -> float:
    """Training length relative to 3000 steps (a validated setting's recipe counts last)."""
    overrides = list(plan.base_overrides)
    if setting is not None and setting.name in plan.validated:
        overrides += plan.validated[setting.name].overrides
    scale = 1.0
    for item in overrides:
        if item.startswith("optim.steps="):
            scale = int(item.split("=")[1]) / 3000.0
    return scale


def _cell_seconds(task: str, episodes: int) -> float:
    from mpcot_rl.envs import get_task

    return 5.0 + episodes * get_task(task).eval_horizon * _STEP_SECONDS


def estimate_seconds(plan: StudyPlan) -> float:
    """Expected wall time of the whole plan on this project's 2-core machine (from nothing)."""
    scale = _train_scale(plan)
    first = plan.settings[0]
    total = len(plan.design) * (
        _TRAIN_SECONDS["mpcot"] * scale
        + len(DESIGN_CELLS) * _cell_seconds(first.task, plan.val_episodes)
    )
    for s in plan.settings:
        cells = 2 + len(plan.grid) + len(plan.aggregation_cells)
        per_seed = sum(_TRAIN_SECONDS.values()) * _train_scale(plan, s) + cells * _cell_seconds(
            s.task, plan.episodes
        )
        per_seed += 60.0 + plan.gt_episodes * 2 * 20.0  # diagnostics
        per_seed += _selection_seconds(plan, s.task)
        total += len(plan.train_seeds) * per_seed
    return total


def _selection_seconds(plan: StudyPlan, task: str) -> float:
    """The selection stage per training seed: closed-loop runs execute 1 + M chunks per step."""
    from mpcot_rl.envs import get_task
    from mpcot_rl.selection_study import (
        FITTED_CELLS,
        LOOKAHEAD_CHUNKS,
        LOOKAHEAD_WIDTHS,
        ORACLE_WIDTHS,
        STANDARD_CELLS,
    )

    horizon = get_task(task).eval_horizon
    sel = plan.selection
    closed = sel["collect_episodes"] * 5 + sel["agreement_episodes"] * 2 * 5
    closed += sum(sel["oracle_episodes"] * (1 + m) for m in ORACLE_WIDTHS)
    la = sel.get("lookahead_episodes", 0)
    closed += sum(la * (1 + m * LOOKAHEAD_CHUNKS) for m in LOOKAHEAD_WIDTHS)
    # 2 workers; a ground-truth chunk also pays a state restore (about 1.5x a plain step)
    closed_s = closed * horizon * _STEP_SECONDS * 1.5
    cells = (len(STANDARD_CELLS) + len(FITTED_CELLS)) * _cell_seconds(task, plan.episodes)
    return closed_s + cells


# --------------------------------------------------------------------------- work units
def setting_runs(plan: StudyPlan, setting: Setting) -> Path:
    """The folder of a setting's main-stage runs: under ``validated_dir`` for a validated
    setting (shared with ``scripts/validated_selection.py``), else under ``work_dir``."""
    root = plan.validated_dir if setting.name in plan.validated else plan.work_dir
    return Path(root) / "runs" / setting.name


class Study:
    """Runs a :class:`StudyPlan`; every unit checks the disk first."""

    def __init__(self, plan: StudyPlan, *, show_progress: bool = True) -> None:
        self.plan = plan
        self.show_progress = show_progress
        self.work = Path(plan.work_dir)
        self.work.mkdir(parents=True, exist_ok=True)

    # ----------------------------------------------------------------- demos
    def demo_path(self, task: str) -> Path:
        return Path(self.plan.data_dir) / task

    def ensure_demos(self) -> None:
        from mpcot_rl.collectors.demos import generate_demos

        for task in dict.fromkeys(s.task for s in self.plan.settings):
            need = max(
                [self.plan.demos_total] + [s.demos for s in self.plan.settings if s.task == task]
            )
            path = self.demo_path(task)
            if (path / "metadata.json").exists():
                meta = json.loads((path / "metadata.json").read_text())
                if int(meta.get("num_episodes", 0)) >= need:
                    continue
            logger.info("study: generating %d %s demonstrations at %s", need, task, path)
            generate_demos(task, need, path, workers=self.plan.workers, progress=self.show_progress)

    # ----------------------------------------------------------------- training
    def run_dir(self, setting: Setting, variant: str, seed: int, design: str | None = None) -> Path:
        if design is not None:
            return self.work / "runs" / setting.name / f"design-{design}-s{seed}"
        return setting_runs(self.plan, setting) / f"{variant}-s{seed}"

    def policy_name(self, setting: Setting) -> str:
        """The checkpoint the study evaluates: ``policy_best`` for validated settings."""
        return "policy_best" if setting.name in self.plan.validated else "policy"

    def train(
        self, setting: Setting, variant: str, seed: int, extra: Sequence[str] = (), design=None
    ) -> Path:
        from mpcot_rl.training import load_config, train

        run_dir = self.run_dir(setting, variant, seed, design)
        recipe = self.plan.validated.get(setting.name) if design is None else None
        chosen = run_dir / ("policy" if recipe is None else "policy_best")
        done = run_dir / "DONE"
        if done.exists() and (chosen / "model.safetensors").exists():
            return chosen
        validation: list[str] = []
        if recipe is not None:
            k, m = VALIDATION_BUDGETS[variant]
            validation = [
                *recipe.overrides,
                f"eval.every={recipe.val_every}",
                f"eval.episodes={recipe.val_episodes}",
                f"eval.budget=[{k},{m}]",
            ]
        if _no_progress_family(setting.task):
            # the privileged progress evaluator has no scoring family for this task
            validation.insert(0, "loss.evaluator=none")
        overrides = [
            f"task={task_configs()[setting.task]}",
            f"model={VARIANT_MODELS[variant]}",
            *self.plan.base_overrides,
            f"data.path={self.demo_path(setting.task)}",
            f"data.max_episodes={setting.demos}",
            f"seed={seed}",
            f"out_dir={run_dir}",
            "eval.episodes=0",
            *extra,
            *validation,
        ]
        cfg = load_config(overrides)
        t0 = time.perf_counter()
        result = train(cfg, show_progress=self.show_progress)
        atomic_write_text(
            done,
            json.dumps(
                {
                    "overrides": overrides,
                    "seconds": time.perf_counter() - t0,
                    "steps": result.steps,
                    "commit": _git_commit(),
                }
            )
            + "\n",
        )
        return chosen  # run/policy (train's policy_path) or, validated, run/policy_best

    # ----------------------------------------------------------------- evaluation cells
    def cell(
        self,
        policy: Path,
        setting: Setting,
        k: int,
        m: int,
        agg: str,
        *,
        split: str,
        episodes: int,
    ) -> dict[str, Any]:
        from mpcot_rl.evaluation import checkpoint_latency, evaluate_checkpoint
        from mpcot_rl.sweep import weights_digest

        path = self.cell_path(policy, k, m, agg, split=split, episodes=episodes)
        fingerprint = {"weights": weights_digest(policy), "task": setting.task, "split": split}
        if path.exists():
            cached = json.loads(path.read_text())
            if cached.get("fingerprint") == fingerprint:
                return cached
        adopted = self._adoptable(policy, setting, k, m, agg, split=split, episodes=episodes)
        # only the reported (evaluation) cells are timed: validation cells choose, not report
        timed = split == "evaluation"
        if adopted is not None:  # the same episodes, already run: only the latency is timed
            summary, source = adopted
            if timed:
                summary["latency_ms"] = checkpoint_latency(
                    policy, (k, m), task=setting.task, aggregation=agg
                )
            summary["adopted_from"] = str(source)
        else:
            summary = evaluate_checkpoint(
                policy,
                task=setting.task,
                episodes=episodes,
                workers=self.plan.workers,
                budget=(k, m),
                aggregation=agg,
                split=split,
                latency=timed,
                show_progress=False,
            )
        summary["fingerprint"] = fingerprint
        atomic_write_text(path, json.dumps(summary, indent=2, sort_keys=True) + "\n")
        return summary

    @staticmethod
    def cell_path(policy: Path, k: int, m: int, agg: str, *, split: str, episodes: int) -> Path:
        """Where :meth:`cell` caches a policy's cell: ``run/cells/<name>.json``. The exported
        policy is ``run/policy``; other policies of the run (``policy_best``, a refitted scorer)
        get their own cache names."""
        prefix = "" if policy.name == "policy" else f"{policy.name}_"
        return policy.parent / "cells" / f"{prefix}{split}_K{k}_M{m}_{agg}_n{episodes}.json"

    def _adoptable(
        self,
        policy: Path,
        setting: Setting,
        k: int,
        m: int,
        agg: str,
        *,
        split: str,
        episodes: int,
    ) -> tuple[dict[str, Any], Path] | None:
        """The summary ``scripts/validated_selection.py`` wrote for this very cell, if any.

        Its cells are ``validated_dir/cells/<setting>/<run>_K<k>_M<m>/summary.json``; one is
        adopted only if it evaluated the same checkpoint folder at the same budget, aggregation,
        split and number of episodes (evaluation is deterministic, so re-running it would give
        the same outcomes).
        """
        if setting.name not in self.plan.validated:
            return None
        source = (
            cell_dir(
                Path(self.plan.validated_dir) / "cells" / setting.name, policy.parent.name, (k, m)
            )
            / "summary.json"
        )
        if not source.exists():
            return None
        summary = json.loads(source.read_text())
        same = (
            Path(summary.get("checkpoint", "")).resolve() == policy.resolve()
            and (summary.get("K"), summary.get("M")) == (k, m)
            and summary.get("aggregation") == agg
            and summary.get("split") == split
            and int(summary.get("episodes", -1)) == episodes
            and summary.get("task") == setting.task
        )
        return (summary, source) if same else None

    # ----------------------------------------------------------------- stages
    def design_stage(self) -> dict[str, Any]:
        """Trains each candidate on the first setting (seed 0); picks one on validation seeds."""
        setting = self.plan.settings[0]
        rows = []
        for name, overrides in self.plan.design.items():
            policy = self.train(setting, "mpcot", 0, overrides, design=name)
            for k, m, agg in DESIGN_CELLS:
                s = self.cell(
                    policy, setting, k, m, agg, split="validation", episodes=self.plan.val_episodes
                )
                rows.append(
                    {
                        "candidate": name,
                        "K": k,
                        "M": m,
                        "aggregation": agg,
                        "episodes": s["episodes"],
                        "successes_once": round(s["success_once"] * s["episodes"]),
                        "successes_at_end": round(s["success_at_end"] * s["episodes"]),
                    }
                )
        scores = {
            r["candidate"]: r["successes_once"]
            for r in rows
            if (r["K"], r["M"], r["aggregation"]) == (5, 4, "soft")
        }
        chosen = max(scores, key=lambda c: (scores[c], -list(self.plan.design).index(c)))
        record = {"setting": setting.name, "rows": rows, "chosen": chosen}
        atomic_write_text(self.work / "design.json", json.dumps(record, indent=2) + "\n")
        return record

    def main_stage(self, chosen: str, *, run_missing: bool = True) -> list[dict[str, Any]]:
        """Trains and evaluates every (setting, seed, variant, cell); returns the CSV rows.

        Work is ordered so that the headline comparison is complete first across all seeds
        (direct (0, 1) and MPCoT (5, 4)), then the M axis at K = 5, then everything else. With
        ``run_missing=False`` only finished (cached) cells are returned, nothing is run.
        """
        mpcot_extra = self.plan.design[chosen]
        grid = [(k, m, "soft") for k, m in self.plan.grid] + list(self.plan.aggregation_cells)

        def priority(variant: str, cell: tuple[int, int, str]) -> int:
            if (variant, cell) in (("direct", (0, 1, "soft")), ("mpcot", (5, 4, "soft"))):
                return 0
            if variant == "mpcot" and cell[0] == 5 and cell[2] == "soft":
                return 1
            return 2

        units = []
        for si, setting in enumerate(self.plan.settings):
            for seed in self.plan.train_seeds:
                cells = {
                    "direct": ((), [(0, 1, "soft")]),
                    "mpcot": (mpcot_extra, grid),
                    "latent_cot": ((), [(5, 1, "soft"), (0, 1, "soft")]),
                }
                for vi, (variant, (extra, todo)) in enumerate(cells.items()):
                    for ci, cell in enumerate(todo):
                        order = (si, priority(variant, cell), seed, vi, ci)
                        units.append((order, setting, variant, seed, extra, cell))
        units.sort(key=lambda u: u[0])
        self.planned_cells = len(units)
        rows = []
        for _, setting, variant, seed, extra, (k, m, agg) in units:
            run = self.run_dir(setting, variant, seed)
            if not run_missing:
                cached = self.cell_path(
                    run / self.policy_name(setting),
                    k,
                    m,
                    agg,
                    split="evaluation",
                    episodes=self.plan.episodes,
                )
                if not cached.exists():
                    continue
                rows.append(_row(setting, variant, seed, k, m, agg, json.loads(cached.read_text())))
                continue
            policy = self.train(setting, variant, seed, extra)
            s = self.cell(
                policy, setting, k, m, agg, split="evaluation", episodes=self.plan.episodes
            )
            rows.append(_row(setting, variant, seed, k, m, agg, s))
            logger.info(
                "study %s %s s%d (%d,%d) %s: %d/%d",
                setting.name,
                variant,
                seed,
                k,
                m,
                agg,
                rows[-1]["successes_once"],
                rows[-1]["episodes"],
            )
        order = {v: i for i, v in enumerate(("direct", "latent_cot", "mpcot"))}
        rows.sort(
            key=lambda r: (
                r["task"],
                r["demos"],
                order[r["variant"]],
                r["train_seed"],
                r["K"],
                r["M"],
            )
        )
        return rows

    def diagnostics_stage(self) -> dict[str, Any]:
        from mpcot_rl.path_diagnostics import demo_path_statistics, scorer_ground_truth_agreement

        out: dict[str, Any] = {}
        path = self.work / "diagnostics.json"
        if path.exists():
            out = json.loads(path.read_text())
        grid = [(k, m) for k, m in self.plan.grid]
        for setting in self.plan.settings:
            for seed in self.plan.train_seeds:
                key = f"{setting.name}/s{seed}"
                run = self.run_dir(setting, "mpcot", seed)
                if key in out or not (run / "DONE").exists():
                    continue
                chosen = self.policy_name(setting)
                stats = demo_path_statistics(run, grid, policy_subdir=chosen)
                gt = scorer_ground_truth_agreement(
                    run / chosen,
                    setting.task,
                    [(5, 2), (5, 4)],
                    episodes=self.plan.gt_episodes,
                )
                out[key] = {
                    "demo": {f"{k},{m}": v for (k, m), v in stats.items()},
                    "ground_truth": {f"{k},{m}": v for (k, m), v in gt.items()},
                }
                atomic_write_text(path, json.dumps(out, indent=2) + "\n")
        return out


def _row(setting: Setting, variant: str, seed: int, k: int, m: int, agg: str, s: dict) -> dict:
    n = int(s["episodes"])
    return {
        "task": setting.task,
        "demos": setting.demos,
        "variant": variant,
        "train_seed": seed,
        "K": k,
        "M": m,
        "aggregation": agg,
        "episodes": n,
        "successes_once": round(s["success_once"] * n),
        "successes_at_end": round(s["success_at_end"] * n),
        "latency_ms": round(float(s["latency_ms"]), 4) if s.get("latency_ms") is not None else "",
        "_once": s.get("episode_success_once"),
    }


# --------------------------------------------------------------------------- report
def write_csv(rows: Sequence[dict[str, Any]], path: Path) -> None:
    """``test_time_scaling.csv`` with exactly :data:`CSV_COLUMNS`."""
    write_rows_csv(path, rows, CSV_COLUMNS)


_mean_sd = mean_sd  # kept for importers of the private name


def summarize_rows(rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """Per (setting, variant, K, M, aggregation): mean and sd over training seeds, per seed."""
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["task"], r["demos"], r["variant"], r["K"], r["M"], r["aggregation"])
        groups.setdefault(key, []).append(r)
    out = []
    for key, rs in groups.items():
        rates = [100.0 * r["successes_once"] / r["episodes"] for r in rs]
        ends = [100.0 * r["successes_at_end"] / r["episodes"] for r in rs]
        lat = [float(r["latency_ms"]) for r in rs if r["latency_ms"] != ""]
        mean, sd = _mean_sd(rates)
        out.append(
            {
                "task": key[0],
                "demos": key[1],
                "variant": key[2],
                "K": key[3],
                "M": key[4],
                "aggregation": key[5],
                "seeds": len(rs),
                "once_mean": mean,
                "once_sd": sd,
                "per_seed": [f"{r['successes_once']}/{r['episodes']}" for r in rs],
                "end_mean": _mean_sd(ends)[0],
                "latency_ms": sum(lat) / len(lat) if lat else float("nan"),
            }
        )
    return out


def paired_test(rows: Sequence[dict[str, Any]], task: str, demos: int) -> dict[str, Any] | None:
    """McNemar, MPCoT (5, 4) soft vs direct (0, 1), pairing (training seed, evaluation seed)."""

    def outcomes(variant: str, k: int, m: int) -> dict[int, list[int]]:
        return {
            r["train_seed"]: r["_once"]
            for r in rows
            if r["task"] == task
            and r["demos"] == demos
            and r["variant"] == variant
            and (r["K"], r["M"], r["aggregation"]) == (k, m, "soft")
            and r.get("_once") is not None
        }

    a, b = outcomes("direct", 0, 1), outcomes("mpcot", 5, 4)
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    pooled_a = [x for s in seeds for x in a[s]]
    pooled_b = [x for s in seeds for x in b[s]]
    per_seed = {s: mcnemar_exact(a[s], b[s]) for s in seeds}
    fail_a = 1 - sum(pooled_a) / len(pooled_a)
    fail_b = 1 - sum(pooled_b) / len(pooled_b)
    return {
        "seeds": seeds,
        "pooled": mcnemar_exact(pooled_a, pooled_b),
        "per_seed": per_seed,
        "direct_failure": fail_a,
        "mpcot_failure": fail_b,
        "halved": fail_a >= 0.10 and fail_b <= fail_a / 2,
    }


def _plot(summary: Sequence[dict[str, Any]], rows, setting: tuple[str, int], path: Path) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover - matplotlib is a dependency
        return False
    task, demos = setting
    mine = [s for s in summary if s["task"] == task and s["demos"] == demos]
    soft = [s for s in mine if s["variant"] == "mpcot" and s["aggregation"] == "soft"]
    direct = next((s for s in mine if s["variant"] == "direct"), None)
    latent = next((s for s in mine if s["variant"] == "latent_cot" and s["K"] == 5), None)
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    for ax, (fixed, axis, label) in zip(
        axes[:2], (("K", "M", "M (paths) at K = 5"), ("M", "K", "K (depth) at M = 4")), strict=True
    ):
        value = 5 if fixed == "K" else 4
        pts = sorted((s[axis], s) for s in soft if s[fixed] == value)
        if pts:
            xs = [p[0] for p in pts]
            ax.errorbar(
                xs,
                [p[1]["once_mean"] for p in pts],
                yerr=[p[1]["once_sd"] for p in pts],
                marker="o",
                capsize=3,
                label="MPCoT checkpoint (mean ± sd over seeds)",
            )
            for r in rows:
                if (
                    r["task"] == task
                    and r["demos"] == demos
                    and r["variant"] == "mpcot"
                    and r["aggregation"] == "soft"
                    and r[fixed] == value
                ):
                    ax.scatter(r[axis], 100 * r["successes_once"] / r["episodes"], s=10, c="gray")
        if direct:
            ax.axhline(
                direct["once_mean"], color="k", ls="--", label="direct (0,1), own checkpoint"
            )
        if latent and fixed == "K":
            ax.axhline(latent["once_mean"], color="tab:green", ls=":", label="latent CoT (5,1)")
        ax.set_xlabel(label)
        ax.set_ylabel("success_once %")
        ax.set_ylim(-2, 102)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    ax = axes[2]
    for s in soft:
        ax.scatter(s["latency_ms"], s["once_mean"], c="tab:blue", s=18)
        ax.annotate(f"({s['K']},{s['M']})", (s["latency_ms"], s["once_mean"]), fontsize=7)
    if direct:
        ax.scatter(direct["latency_ms"], direct["once_mean"], c="k", marker="s", label="direct")
        ax.legend(fontsize=7)
    ax.set_xlabel("policy latency (ms, batch 1, CPU)")
    ax.set_ylabel("success_once %")
    ax.set_ylim(-2, 102)
    ax.grid(alpha=0.3)
    fig.suptitle(f"{task} from {demos} demos")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_report(
    plan: StudyPlan,
    rows: Sequence[dict[str, Any]],
    design: dict[str, Any] | None,
    diagnostics: dict[str, Any] | None,
    *,
    command: str,
    commit: str,
    report_name: str = "test_time_scaling",
) -> Path:
    """Writes the CSV, the Markdown report and one plot per setting into ``plan.out_dir``.

    ``test_time_scaling.csv`` is shared by every study run: rows of settings this run does not
    cover are kept from the file as it is, so a study of one new setting adds its rows without
    dropping the others'. The Markdown report, ``<report_name>.md``, covers this run's settings.
    """
    out = Path(plan.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    covered = {(r["task"], int(r["demos"])) for r in rows}
    kept = [
        r
        for r in _read_csv_rows(out / "test_time_scaling.csv")
        if (r["task"], int(r["demos"])) not in covered
    ]
    write_csv([*kept, *rows], out / "test_time_scaling.csv")
    summary = summarize_rows(rows)
    lines = [
        "# Test-time scaling study (issue 9)",
        "",
        f"Regenerate: `{command}` (resumable; finished runs and cells are cached under "
        f"`{plan.work_dir}`). Report written at commit `{commit}`; each run's `DONE` file under "
        "`runs/` records its overrides (and, from session 2 on, the commit it was trained at).",
        "",
        f"Protocol: {plan.episodes} evaluation episodes per cell on seeds 10000-"
        f"{10000 + plan.episodes - 1} (the same for every cell), training seeds "
        f"{', '.join(map(str, plan.train_seeds))}; hyper-parameters chosen on validation seeds "
        f"5000-{5000 + plan.val_episodes - 1} only. Training: `{' '.join(plan.base_overrides)}`, "
        "the task's BC recipe (configs/task), the first N demonstrations of one motion-planned "
        "set. success_once in %, mean ± sd over training seeds, per-seed counts.",
        "",
    ]
    if design:
        cells = list(dict.fromkeys((r["K"], r["M"], r["aggregation"]) for r in design["rows"]))
        lines += [
            f"## Path-mechanism design (validation seeds, training seed 0, {design['setting']})",
            "",
            "Every candidate has the fixes (one dropout mask per state shared by its paths, the "
            "(0, 1) bypass draw, frozen evaluator, rewards in metres with the gripper apart). "
            "success_once (success_at_end) out of the validation episodes:",
            "",
            "| candidate | overrides | "
            + " | ".join(f"({k},{m}) {agg}" for k, m, agg in cells)
            + " |",
            "| --- | --- | " + " | ".join("---" for _ in cells) + " |",
        ]
        for name in dict.fromkeys(r["candidate"] for r in design["rows"]):
            by_cell = {
                (r["K"], r["M"], r["aggregation"]): r
                for r in design["rows"]
                if r["candidate"] == name
            }
            values = []
            for cell in cells:
                r = by_cell.get(cell)
                values.append(
                    "--" if r is None else f"{r['successes_once']} ({r['successes_at_end']})"
                )
            lines.append(
                f"| {name} | `{' '.join(plan.design.get(name, ()))}` | " + " | ".join(values) + " |"
            )
        lines += ["", f"Chosen for the main stage: **{design['chosen']}**.", ""]
    for task, demos in dict.fromkeys((r["task"], r["demos"]) for r in rows):
        lines += [f"## {task} from {demos} demonstrations", ""]
        recipe = plan.validated.get(f"{task}-{demos}")
        if recipe is not None:
            budgets = ", ".join(f"{v} {b}" for v, b in VALIDATION_BUDGETS.items())
            lines += [
                f"Validated protocol: every variant trains with `{' '.join(recipe.overrides)}` "
                f"(the direct recipe chosen on validation seeds), is evaluated every "
                f"{recipe.val_every} steps on {recipe.val_episodes} validation seeds "
                f"(5000-{5000 + recipe.val_episodes - 1}) at its own budget ({budgets}), and "
                f"every cell below evaluates the kept best checkpoint (`policy_best`; runs under "
                f"`{Path(plan.validated_dir) / 'runs' / f'{task}-{demos}'}`)."
                + (
                    " The task has no scoring family in the privileged progress evaluator, so "
                    "MPCoT trains without the progress reward (`loss.evaluator=none`)."
                    if _no_progress_family(task)
                    else ""
                ),
                "",
            ]
        lines += [
            "| variant | (K,M) | agg. | success_once % (mean ± sd) | per seed | "
            "success_at_end % | latency ms |",
            "| --- | --- | --- | --- | --- | --- | --- |",
        ]
        for s in summary:
            if (s["task"], s["demos"]) != (task, demos):
                continue
            lines.append(
                f"| {s['variant']} | ({s['K']},{s['M']}) | {s['aggregation']} | "
                f"{s['once_mean']:.1f} ± {s['once_sd']:.1f} | {', '.join(s['per_seed'])} | "
                f"{s['end_mean']:.1f} | {s['latency_ms']:.2f} |"
            )
        test = paired_test(rows, task, demos)
        if test:
            p = test["pooled"]
            lines += [
                "",
                f"Paired test, MPCoT (5,4) soft vs direct (0,1), exact McNemar pooled over "
                f"training seeds {test['seeds']} (pairs: training seed x evaluation seed): "
                f"direct-only successes {p['n10']}, MPCoT-only {p['n01']}, p = {p['p_value']:.3g}. "
                f"Failure rate direct {100 * test['direct_failure']:.1f} %, MPCoT "
                f"{100 * test['mpcot_failure']:.1f} %: the goal (direct failure >= 10 % and MPCoT "
                f"at most half of it, p < 0.05) is "
                f"**{'met' if test['halved'] and p['p_value'] < 0.05 else 'not met'}**. Per seed: "
                + "; ".join(
                    f"s{s}: {v['n10']} vs {v['n01']}, p = {v['p_value']:.3g}"
                    for s, v in test["per_seed"].items()
                )
                + ".",
            ]
        k5 = sorted(
            (s["M"], s["once_mean"])
            for s in summary
            if (s["task"], s["demos"], s["variant"], s["K"], s["aggregation"])
            == (task, demos, "mpcot", 5, "soft")
        )
        if k5:
            upto4 = [v for mm, v in k5 if mm <= 4]
            mono = all(b >= a for a, b in itertools.pairwise(upto4))
            lines += [
                "",
                "Success at K = 5 as M grows: "
                + ", ".join(f"M={mm}: {v:.1f}" for mm, v in k5)
                + f" (non-decreasing from M = 1 to 4: **{'yes' if mono else 'no'}**).",
            ]
        fig = out / f"test_time_scaling_{task}-{demos}.png"
        if _plot(summary, rows, (task, demos), fig):
            lines += ["", f"![{task} from {demos} demos]({fig.name})", ""]
    if diagnostics:
        lines += _diagnostics_lines(diagnostics)
    setting_dirs = sorted(setting_runs(plan, Setting(task, int(d))) for task, d in covered)
    lines += fit_lines(plan.work_dir, setting_dirs)
    others = sorted({f"{r['task']}-{r['demos']}" for r in kept})
    if others:
        lines += [
            "",
            "`test_time_scaling.csv` also holds the rows of "
            + ", ".join(others)
            + " from earlier study runs (their own reports name them).",
        ]
    atomic_write_text(out / f"{report_name}.md", "\n".join(lines) + "\n")
    return out / f"{report_name}.md"


def _no_progress_family(task: str) -> bool:
    """Whether the privileged progress evaluator has no scoring family for ``task``."""
    from mpcot_rl.envs.tasks import get_task

    return get_task(task).progress_family is None


def _read_csv_rows(path: Path) -> list[dict[str, Any]]:
    """The rows of an existing ``test_time_scaling.csv`` (none if there is no file)."""
    import csv

    if not path.exists():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def _last_mean(run: Path, name: str, n: int = 5) -> float | None:
    from mpcot_rl.training import read_scalar_log

    values = [v for _, v in read_scalar_log(run, name)]
    return sum(values[-n:]) / len(values[-n:]) if values else None


def fit_lines(work_dir: Path, setting_dirs: Sequence[Path] | None = None) -> list[str]:
    """Training-log figures per run: BC loss on training vs held-out demos, path geometry.

    The runs are those under ``work_dir/runs``, or, with ``setting_dirs``, the runs of those
    setting folders only (``<runs>/<setting>``).
    """
    if setting_dirs is None:
        runs = sorted(Path(work_dir).glob("runs/*/*/logs/scalars"))
    else:
        runs = sorted(r for d in setting_dirs for r in Path(d).glob("*/logs/scalars"))
    if not runs:
        return []
    lines = [
        "## Training fit and path geometry (training logs, mean of the last 5 log points)",
        "",
        "`train BC` / `val BC`: L1 of the aggregate in normalised action units on training / "
        "held-out demonstrations (validation in evaluation mode at the training budget); "
        "`val spread`, `val refine. sim.`, `val consistency`: the path metrics on held-out "
        "demonstrations at the training budget.",
        "",
        "| setting | run | train BC | val BC | val spread | val refine. sim. | val consistency |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]

    def fmt(x: float | None, f: str = ".4f") -> str:
        return "--" if x is None else format(x, f)

    for scalars in runs:
        run = scalars.parent.parent
        lines.append(
            f"| {run.parent.name} | {run.name} | {fmt(_last_mean(run, 'loss_bc'))} | "
            f"{fmt(_last_mean(run, 'val/loss_bc'))} | "
            f"{fmt(_last_mean(run, 'val/path_spread'), '.3f')} | "
            f"{fmt(_last_mean(run, 'val/path_similarity'), '.3f')} | "
            f"{fmt(_last_mean(run, 'val/path_consistency'), '.2f')} |"
        )
    return [*lines, ""]


def _diagnostics_lines(diag: dict[str, Any]) -> list[str]:
    lines = [
        "## Diagnostics",
        "",
        "On demonstration states (validation episodes of each run, the run's own training "
        "rewards), averaged over inference code seeds 7, 11, 13, 17, 19: `spread` = mean "
        "pairwise ||z_m - z_j|| / ||z_bar||; `refine. sim.` = mean pairwise cosine of z_m - c; "
        "`branch L1` = mean pairwise L1 between the decoded branch chunks (normalised action "
        "units) beside `agg. L1` = L1 of the aggregate to the expert; `consistency` = fraction of "
        "states whose top-scored path has the best return, `chance` = that of a random pick "
        "(ties count).",
        "",
        "| run | (K,M) | spread | refine. sim. | branch L1 | agg. L1 | consistency | chance |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for run, d in diag.items():
        for km, v in d["demo"].items():
            if km == "0,1":
                continue
            lines.append(
                f"| {run} | ({km}) | {v['path_spread']:.3f} | {v['refinement_similarity']:.3f} | "
                f"{v['branch_action_l1']:.4f} | {v['aggregate_l1']:.3f} | "
                f"{v['path_consistency']:.2f} | {v['path_consistency_chance']:.2f} |"
            )
    lines += [
        "",
        "Scorer vs ground truth in closed loop (validation seeds): at each control step every "
        "branch chunk is executed from the restored simulator state; `top-1` = fraction of "
        "states where the scorer's top path attains the best progress (ties count), `chance` = "
        "a random pick's; progress of the best, the picked and the mean branch; `gap` = mean "
        "best-minus-worst progress.",
        "",
        "| run | (K,M) | states | top-1 | chance | best | picked | mean | gap |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for run, d in diag.items():
        for km, v in d["ground_truth"].items():
            lines.append(
                f"| {run} | ({km}) | {int(v['states'])} | {v.get('top1_agreement', 0):.2f} | "
                f"{v.get('chance', 0):.2f} | {v.get('best_progress', 0):.3f} | "
                f"{v.get('picked_progress', 0):.3f} | {v.get('mean_progress', 0):.3f} | "
                f"{v.get('progress_spread', 0):.3f} |"
            )
    return [*lines, ""]


# --------------------------------------------------------------------------- CLI
STAGES = ("demos", "design", "main", "diagnostics", "selection", "report")


def _git_commit() -> str:
    import subprocess

    try:
        return subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot study``."""
    parser.add_argument("--quick", action="store_true", help="a few-minute smoke version")
    parser.add_argument(
        "--settings",
        default=None,
        help="TASK:DEMOS list, e.g. 'StackCube:25,PickCube:10' (default: the README's study)",
    )
    parser.add_argument("--seeds", default=None, help="training seeds, e.g. 0,1,2")
    parser.add_argument(
        "--episodes", type=int, default=None, help="evaluation episodes per cell (100)"
    )
    parser.add_argument(
        "--val-episodes", type=int, default=None, help="validation episodes per design cell (50)"
    )
    parser.add_argument("--stages", default=",".join(STAGES), help=f"subset of {STAGES}")
    parser.add_argument("--work-dir", default=None, help="runs and cell cache (outputs/study)")
    parser.add_argument("--out", default=None, help="report folder (docs/results)")
    parser.add_argument("--data-dir", default=None, help="demonstration sets (data/study)")
    parser.add_argument("--design", default=None, help="skip the design stage: use this candidate")
    parser.add_argument(
        "--report-name",
        default="test_time_scaling",
        help="Markdown report name in --out (test_time_scaling); the CSV is shared and merged",
    )
    parser.add_argument("--no-progress", action="store_true")


def plan_from_args(args: argparse.Namespace) -> StudyPlan:
    plan = StudyPlan.quick() if args.quick else StudyPlan.default()
    if args.settings:
        settings, known = [], task_configs()
        for item in args.settings.split(","):
            task, _, demos = item.partition(":")
            if task not in known or not demos.isdigit() or int(demos) < 2:
                raise ValueError(
                    f"setting {item!r} must be TASK:DEMOS with TASK in {sorted(known)} "
                    "and DEMOS >= 2"
                )
            settings.append(Setting(task, int(demos)))
        plan.settings = settings
    if args.seeds:
        plan.train_seeds = tuple(int(s) for s in args.seeds.split(","))
    for name in ("episodes", "val_episodes"):
        value = getattr(args, name)
        if value is not None:
            if value < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {value}")
            setattr(plan, name, value)
    if args.work_dir:
        plan.work_dir = Path(args.work_dir)
    if args.out:
        plan.out_dir = Path(args.out)
    if args.data_dir:
        plan.data_dir = Path(args.data_dir)
    if args.design and args.design not in plan.design:
        raise ValueError(f"--design must be one of {sorted(plan.design)}, got {args.design!r}")
    return plan


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot study``."""
    try:
        plan = plan_from_args(args)
    except ValueError as err:
        print(f"mpcot study: {err}")
        return 2
    stages = [s.strip() for s in args.stages.split(",") if s.strip()]
    bad = sorted(set(stages) - set(STAGES))
    if bad:
        print(f"mpcot study: unknown stages {bad}; choose from {STAGES}")
        return 2
    print(
        f"mpcot study: {len(plan.settings)} setting(s) x {len(plan.train_seeds)} training seed(s), "
        f"{plan.episodes} episodes per cell; expected about "
        f"{estimate_seconds(plan) / 60:.0f} min from nothing on 2 cores (finished parts skipped)"
    )
    study = Study(plan, show_progress=not args.no_progress)
    if "demos" in stages:
        study.ensure_demos()
    design = None
    if args.design:
        chosen = args.design
    elif "design" in stages:
        design = study.design_stage()
        chosen = design["chosen"]
        print(f"design stage: chose {chosen!r} on validation seeds")
    elif (study.work / "design.json").exists():
        design = json.loads((study.work / "design.json").read_text())
        chosen = design["chosen"]
    else:
        chosen = "geometry"
    if design is None and (study.work / "design.json").exists():
        design = json.loads((study.work / "design.json").read_text())
    rows = (
        study.main_stage(chosen, run_missing="main" in stages)
        if ("main" in stages or "report" in stages)
        else []
    )
    diagnostics = study.diagnostics_stage() if "diagnostics" in stages else None
    if diagnostics is None and (study.work / "diagnostics.json").exists():
        diagnostics = json.loads((study.work / "diagnostics.json").read_text())
    missing = getattr(study, "planned_cells", len(rows)) - len(rows)
    if "report" in stages and rows and missing and "main" not in stages:
        # a report from a partial cache would overwrite a complete one with fewer rows
        print(
            f"report not rewritten: {missing} of {study.planned_cells} main-stage cells are not "
            "in the cache; run with --stages main,report to complete them"
        )
    elif "report" in stages and rows:
        cmd = "mpcot study" + (" --quick" if args.quick else "")
        for flag in ("settings", "seeds", "episodes", "data_dir", "design", "work_dir"):
            value = getattr(args, flag, None)
            if value is not None:
                cmd += f" --{flag.replace('_', '-')} {value}"
        name = getattr(args, "report_name", "test_time_scaling")
        if name != "test_time_scaling":
            cmd += f" --report-name {name}"
        report = write_report(
            plan, rows, design, diagnostics, command=cmd, commit=_git_commit(), report_name=name
        )
        print(f"report: {report}")
    if "selection" in stages:
        from mpcot_rl.selection_study import selection_stage, write_selection_report

        sel_rows = selection_stage(study, chosen, **plan.selection)
        fits = {}
        for setting in plan.settings:
            for seed in plan.train_seeds:
                fit = study.run_dir(setting, "mpcot", seed) / "policy_gt_scorer" / "FIT.json"
                if fit.exists():
                    fits[f"{setting.name}/s{seed}"] = json.loads(fit.read_text())
        cmd = "mpcot study --stages selection" + (" --quick" if args.quick else "")
        cmd += f" --design {chosen}"
        report = write_selection_report(
            sel_rows, plan.out_dir, command=cmd, commit=_git_commit(), fits=fits
        )
        print(f"selection report: {report}")
    return 0
