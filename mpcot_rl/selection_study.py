"""The path-selection stage of ``mpcot study``: can choosing among the M paths help at all?

The main stage found success flat in M (``docs/results/test_time_scaling.md``) with the scorer's
top-1 agreement with the ground truth near chance. That leaves two explanations: the paths carry
no useful alternatives, or they do and the scorer cannot tell them apart. This stage separates
the two on each MPCoT checkpoint of the study (the same training runs, reused from the cache):

1. ``oracle``: the episode executes, at every control step, the branch chunk of best
   ground-truth progress (restore the simulator state, run each branch's chunk; see
   :func:`~mpcot_rl.path_diagnostics.closed_loop_paths`). That is a perfect scorer with
   simulator lookahead: an upper bound of what selecting among these paths can give, not a
   deployable policy. Run at K = 5 for each M of :data:`ORACLE_WIDTHS`. One-chunk progress is
   myopic, so a second oracle judges each branch over :data:`LOOKAHEAD_CHUNKS` chunks (the
   branch chunk, then the checkpoint's own aggregate from the branch's states: a Monte-Carlo
   value of the branch under the policy, success at any step counting 1), at each M of
   :data:`LOOKAHEAD_WIDTHS` (protocol ``ground_truth_lookahead_3``).
2. ``gt_fit``: a deployable scorer. The checkpoint runs in closed loop at (5, 4) on collection
   seeds (20000+, disjoint from validation and evaluation seeds) with every branch scored by the
   ground truth; only the scorer is then fitted to which branch did best
   (:func:`~mpcot_rl.path_diagnostics.fit_scorer_to_ground_truth`, epoch chosen on held-out
   collection episodes). The refiner, head and backbone are unchanged, so the paths are the
   checkpoint's own. The fitted checkpoint is evaluated on the standard cells beside the
   original one, on the same evaluation seeds (paired test), and its closed-loop agreement with
   the ground truth is measured on evaluation seeds.

Outputs: ``docs/results/path_selection.csv`` (:data:`CSV_COLUMNS`) and ``path_selection.md``.
Every unit is cached under the run folder (``closed_loop/``, ``cells/``, ``policy_gt_scorer/``).

Example:
    >>> from mpcot_rl.selection_study import CSV_COLUMNS, SELECTORS
    >>> CSV_COLUMNS[:4], SELECTORS
    (('task', 'demos', 'train_seed', 'selector'), ('checkpoint', 'gt_fit', 'oracle'))
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch

from mpcot_rl.metrics import (
    atomic_write_text,
    mcnemar_exact,
    mean_sd,
    wilson_interval,
    write_rows_csv,
)

if TYPE_CHECKING:
    from mpcot_rl.study import Setting, Study

logger = logging.getLogger(__name__)

__all__ = [
    "COLLECT_SEED_START",
    "CSV_COLUMNS",
    "FITTED_CELLS",
    "LOOKAHEAD_CHUNKS",
    "LOOKAHEAD_WIDTHS",
    "ORACLE_WIDTHS",
    "SELECTORS",
    "STANDARD_CELLS",
    "selection_stage",
    "write_selection_report",
]

COLLECT_SEED_START = 20_000
"""Seeds of the closed-loop episodes the scorer is fitted on (not validation, not evaluation)."""

ORACLE_WIDTHS: tuple[int, ...] = (2, 4, 8)
"""M of the oracle runs, at K = 5 (M = 1 has nothing to choose: it is the standard cell)."""

LOOKAHEAD_CHUNKS = 3
"""Chunks the lookahead oracle judges each branch over (the branch's, then the policy's)."""

LOOKAHEAD_WIDTHS: tuple[int, ...] = (2, 4)
"""M of the lookahead-oracle runs, at K = 5."""

LOOKAHEAD_PROTOCOL = f"ground_truth_lookahead_{LOOKAHEAD_CHUNKS}"

STANDARD_CELLS: tuple[tuple[int, int, str], ...] = (
    (5, 1, "soft"),
    (5, 2, "soft"),
    (5, 4, "soft"),
    (5, 8, "soft"),
    (5, 4, "hard"),
)
"""Standard evaluation cells of the checkpoint (the M axis at K = 5, and hard selection)."""

FITTED_CELLS: tuple[tuple[int, int, str], ...] = ((5, 4, "soft"), (5, 4, "hard"), (5, 8, "soft"))
"""Standard evaluation cells of the checkpoint with its ground-truth-fitted scorer."""

SELECTORS = ("checkpoint", "gt_fit", "oracle")

CSV_COLUMNS = (
    "task",
    "demos",
    "train_seed",
    "selector",
    "protocol",
    "K",
    "M",
    "aggregation",
    "episodes",
    "successes_once",
    "successes_at_end",
    "states",
    "top1_agreement",
    "chance",
)
"""Columns of ``path_selection.csv``. ``protocol`` is ``standard`` (the evaluation of
``mpcot eval``), ``ground_truth_scored`` (closed loop with every branch executed from the
restored state; ``states``/``top1_agreement``/``chance`` are filled only in the ground-truth
protocols) or ``ground_truth_lookahead_3`` (the same, each branch judged over 3 chunks). For
the oracle the agreement is that of the checkpoint's own scorer on the states the oracle
visits."""

FITTED_SUBDIR = "policy_gt_scorer"


def _closed_loop_cached(
    path: Path, policy: Path, setting: Setting, budget, seeds, workers: int, **kwargs
) -> dict[str, Any]:
    """A cached :func:`~mpcot_rl.path_diagnostics.run_closed_loop` summary (+ per episode)."""
    from mpcot_rl.path_diagnostics import run_closed_loop
    from mpcot_rl.sweep import weights_digest

    fingerprint = {"weights": weights_digest(policy), "task": setting.task, "seeds": list(seeds)}
    if path.exists():
        cached = json.loads(path.read_text())
        if cached.get("fingerprint") == fingerprint:
            return cached
    res = run_closed_loop(policy, setting.task, budget, seeds, workers=workers, **kwargs)
    out = {
        "summary": res.summary(),
        "episode_success_once": [e["success_once"] for e in res.episodes],
        "episode_seeds": [e["seed"] for e in res.episodes],
        "fingerprint": fingerprint,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    if kwargs.get("record"):
        tmp = path.with_suffix(".pt.tmp")
        torch.save({"z": res.z, "progress": res.progress, "state_seeds": res.state_seeds}, tmp)
        tmp.replace(path.with_suffix(".pt"))
    atomic_write_text(path, json.dumps(out, indent=2, sort_keys=True) + "\n")
    return out


def _row(setting, seed, selector, protocol, k, m, agg, s, once=None) -> dict[str, Any]:
    row = {
        "task": setting.task,
        "demos": setting.demos,
        "train_seed": seed,
        "selector": selector,
        "protocol": protocol,
        "K": k,
        "M": m,
        "aggregation": agg,
        "episodes": int(s["episodes"]),
        "successes_once": round(s["successes_once"]),
        "successes_at_end": round(s["successes_at_end"]),
        "states": "",
        "top1_agreement": "",
        "chance": "",
        "_once": once,
    }
    if protocol.startswith("ground_truth"):
        row.update(
            states=int(s["states"]),
            top1_agreement=round(float(s["top1_agreement"]), 4),
            chance=round(float(s["chance"]), 4),
        )
    return row


def _counts(summary: dict[str, Any]) -> tuple[int, int, int]:
    """(episodes, successes_once, successes_at_end) of a standard cell summary."""
    n = int(summary["episodes"])
    once = summary.get("episode_success_once")
    end = summary.get("episode_success_at_end")
    if once is not None and end is not None:
        return n, int(sum(once)), int(sum(end))
    return n, round(n * float(summary["success_once"])), round(n * float(summary["success_at_end"]))


def selection_stage(
    study: Study,
    chosen: str,
    *,
    oracle_episodes: int = 50,
    collect_episodes: int = 60,
    agreement_episodes: int = 25,
    lookahead_episodes: int = 50,
) -> list[dict[str, Any]]:
    """Runs (or reads from the cache) the path-selection units; returns the CSV rows."""
    from mpcot_rl.evaluation import episode_seeds
    from mpcot_rl.path_diagnostics import fit_scorer_to_ground_truth

    plan = study.plan
    rows: list[dict[str, Any]] = []
    for setting in plan.settings:
        for seed in plan.train_seeds:
            policy = study.train(setting, "mpcot", seed, plan.design[chosen])
            run = policy.parent
            cl = run / "closed_loop"
            # 1. fit the scorer to closed-loop ground truth on collection seeds
            fitted = run / FITTED_SUBDIR
            fit_file = fitted / "FIT.json"
            if not fit_file.exists():
                seeds = [COLLECT_SEED_START + i for i in range(collect_episodes)]
                collect = cl / f"collect_K5_M4_n{collect_episodes}.json"
                _closed_loop_cached(
                    collect, policy, setting, (5, 4), seeds, plan.workers, record=True
                )
                rec = torch.load(collect.with_suffix(".pt"))
                try:
                    stats = fit_scorer_to_ground_truth(
                        policy, rec["z"], rec["progress"], fitted, groups=rec["state_seeds"]
                    )
                except ValueError as err:  # too few states where the branches differ
                    stats = {"skipped": str(err)}
                    logger.warning("selection %s s%d: no scorer fit: %s", setting.name, seed, err)
                atomic_write_text(fit_file, json.dumps(stats, indent=2) + "\n")
                logger.info("selection %s s%d: scorer fitted %s", setting.name, seed, stats)
            has_fit = "skipped" not in json.loads(fit_file.read_text())
            scorers = [("checkpoint", policy)] + ([("gt_fit", fitted)] if has_fit else [])
            # 2. standard cells, checkpoint and fitted scorer, same evaluation seeds
            for selector, pol in scorers:
                for k, m, agg in STANDARD_CELLS if selector == "checkpoint" else FITTED_CELLS:
                    s = study.cell(
                        pol, setting, k, m, agg, split="evaluation", episodes=plan.episodes
                    )
                    n, once, end = _counts(s)
                    rows.append(
                        _row(
                            setting,
                            seed,
                            selector,
                            "standard",
                            k,
                            m,
                            agg,
                            {"episodes": n, "successes_once": once, "successes_at_end": end},
                            s.get("episode_success_once"),
                        )
                    )
            # 3. the oracle upper bound along M at K = 5
            eval_seeds = episode_seeds(oracle_episodes)
            for m in ORACLE_WIDTHS:
                path = cl / f"oracle_K5_M{m}_n{oracle_episodes}.json"
                out = _closed_loop_cached(
                    path, policy, setting, (5, m), eval_seeds, plan.workers, execute="oracle"
                )
                rows.append(
                    _row(
                        setting,
                        seed,
                        "oracle",
                        "ground_truth_scored",
                        5,
                        m,
                        "oracle",
                        out["summary"],
                        out["episode_success_once"],
                    )
                )
            # 3b. the same with each branch judged over LOOKAHEAD_CHUNKS chunks
            la_seeds = episode_seeds(lookahead_episodes)
            for m in LOOKAHEAD_WIDTHS if lookahead_episodes > 0 else ():
                path = cl / f"oracle_L{LOOKAHEAD_CHUNKS}_K5_M{m}_n{lookahead_episodes}.json"
                out = _closed_loop_cached(
                    path,
                    policy,
                    setting,
                    (5, m),
                    la_seeds,
                    plan.workers,
                    execute="oracle",
                    lookahead=LOOKAHEAD_CHUNKS,
                )
                rows.append(
                    _row(
                        setting,
                        seed,
                        "oracle",
                        LOOKAHEAD_PROTOCOL,
                        5,
                        m,
                        "oracle",
                        out["summary"],
                        out["episode_success_once"],
                    )
                )
            # 4. closed-loop agreement with the ground truth on evaluation seeds, both scorers
            agree_seeds = episode_seeds(agreement_episodes)
            for selector, pol in scorers:
                path = cl / f"agreement_{selector}_K5_M4_n{agreement_episodes}.json"
                out = _closed_loop_cached(path, pol, setting, (5, 4), agree_seeds, plan.workers)
                rows.append(
                    _row(
                        setting,
                        seed,
                        selector,
                        "ground_truth_scored",
                        5,
                        4,
                        "soft",
                        out["summary"],
                        out["episode_success_once"],
                    )
                )
    return rows


def _pct(x: int, n: int) -> str:
    lo, hi = wilson_interval(x, n)
    return f"{100 * x / n:.1f} [{100 * lo:.0f}, {100 * hi:.0f}]"


def _mean_sd(values: Sequence[float]) -> str:
    if not values:
        return "-"
    mean, sd = mean_sd(values)
    return f"{mean:.1f} +- {sd:.1f}"


def _paired(rows, a: dict, b: dict, n: int | None = None) -> str:
    """McNemar pooled over training seeds between two row selections (first ``n`` episodes)."""

    def pick(sel: dict) -> dict[int, list[int]]:
        return {
            r["train_seed"]: r["_once"]
            for r in rows
            if r["_once"] is not None and all(r[k] == v for k, v in sel.items())
        }

    xa, xb = pick(a), pick(b)
    seeds = sorted(set(xa) & set(xb))
    if not seeds:
        return "not run"
    pa = [x for s in seeds for x in xa[s][:n]]
    pb = [x for s in seeds for x in xb[s][:n]]
    if len(pa) != len(pb):
        return "episode counts differ"
    t = mcnemar_exact(pa, pb)
    return (
        f"{sum(pa)}/{len(pa)} vs {sum(pb)}/{len(pb)}; only the first solved {t['n10']}, "
        f"only the second {t['n01']}, McNemar p = {t['p_value']:.3g}"
    )


def write_selection_report(
    rows: Sequence[dict[str, Any]], out_dir: Path, *, command: str, commit: str, fits=None
) -> Path:
    """``path_selection.csv`` (exact :data:`CSV_COLUMNS`) and ``path_selection.md``."""
    out_dir = Path(out_dir)
    write_rows_csv(out_dir / "path_selection.csv", rows, CSV_COLUMNS)

    lines = [
        "# Path selection: can choosing among the M paths help?",
        "",
        f"Regenerate: `{command}` (commit `{commit}`; cached units are reused). Stage described in",
        "`mpcot_rl/selection_study.py`. Success is success_once in percent; per cell the pooled",
        "count over training seeds with its Wilson 95 % interval, and the mean +- sd over seeds.",
        "",
    ]
    settings = sorted({(r["task"], r["demos"]) for r in rows})
    for task, demos in settings:
        rs = [r for r in rows if (r["task"], r["demos"]) == (task, demos)]
        lines += [f"## {task} from {demos} demonstrations", ""]
        lines += [
            "| selector | protocol | K | M | aggregation | seeds | pooled success | mean +- sd |"
            " top-1 agreement (chance) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        keys = sorted(
            {(r["selector"], r["protocol"], r["K"], r["M"], r["aggregation"]) for r in rs},
            key=lambda k: (k[1], SELECTORS.index(k[0]), k[4] != "soft", k[3]),
        )
        for key in keys:
            g = [
                r
                for r in rs
                if (r["selector"], r["protocol"], r["K"], r["M"], r["aggregation"]) == key
            ]
            x = sum(r["successes_once"] for r in g)
            n = sum(r["episodes"] for r in g)
            rates = [100.0 * r["successes_once"] / r["episodes"] for r in g]
            agree = "-"
            if key[1].startswith("ground_truth"):
                states = sum(r["states"] for r in g)
                a = sum(r["top1_agreement"] * r["states"] for r in g) / max(states, 1)
                c = sum(r["chance"] * r["states"] for r in g) / max(states, 1)
                agree = f"{a:.3f} ({c:.3f}), {states} states"
            lines.append(
                f"| {key[0]} | {key[1]} | {key[2]} | {key[3]} | {key[4]} | {len(g)} | "
                f"{_pct(x, n)} | {_mean_sd(rates)} | {agree} |"
            )
        lines += [
            "",
            "Paired tests (McNemar, pooled over training seeds, same evaluation seeds):",
            "",
        ]
        std = {"task": task, "demos": demos, "protocol": "standard", "K": 5}
        lines.append(
            "- checkpoint vs fitted scorer at (5, 4) soft: "
            + _paired(
                rs,
                {**std, "selector": "checkpoint", "M": 4, "aggregation": "soft"},
                {**std, "selector": "gt_fit", "M": 4, "aggregation": "soft"},
            )
        )
        lines.append(
            "- checkpoint vs fitted scorer at (5, 4) hard: "
            + _paired(
                rs,
                {**std, "selector": "checkpoint", "M": 4, "aggregation": "hard"},
                {**std, "selector": "gt_fit", "M": 4, "aggregation": "hard"},
            )
        )
        for protocol, widths, name in (
            ("ground_truth_scored", ORACLE_WIDTHS, "oracle"),
            (LOOKAHEAD_PROTOCOL, LOOKAHEAD_WIDTHS, f"{LOOKAHEAD_CHUNKS}-chunk lookahead oracle"),
        ):
            sel = {"task": task, "demos": demos, "selector": "oracle", "protocol": protocol}
            oracle_n = min(
                (r["episodes"] for r in rs if all(r[k] == v for k, v in sel.items())),
                default=None,
            )
            if oracle_n is None:
                continue
            for m in widths:
                lines.append(
                    f"- checkpoint vs {name} at (5, {m}), first {oracle_n} evaluation seeds: "
                    + _paired(
                        rs,
                        {**std, "selector": "checkpoint", "M": m, "aggregation": "soft"},
                        {**sel, "M": m},
                        n=oracle_n,
                    )
                )
        lines.append("")
    if fits:
        lines += [
            "## Scorer fits (held-out collection episodes)",
            "",
            "| run | informative states | epoch | agreement before | after | chance |",
            "|---|---|---|---|---|---|",
        ]
        for name, f in sorted(fits.items()):
            if "skipped" in f:
                lines.append(f"| {name} | not fitted: {f['skipped']} | | | | |")
                continue
            lines.append(
                f"| {name} | {int(f['informative'])} | {int(f['epoch'])} | "
                f"{f['val_agreement_before']:.3f} | {f['val_agreement']:.3f} | "
                f"{f['val_chance']:.3f} |"
            )
        lines.append("")
    path = out_dir / "path_selection.md"
    atomic_write_text(path, "\n".join(lines) + "\n")
    return path
