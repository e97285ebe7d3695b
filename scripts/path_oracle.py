"""How much choosing among a checkpoint's M paths could give: the ground-truth oracle (issue 9).

The DAgger checkpoints of ``dagger_carry.py`` are the first whose refined paths disagree where
it matters (31 / 37 PickCube-25 evaluation episodes solved by only one of (5, 4) and the bypass,
against 4 / 29 before), so selection might now be where test-time compute pays, as it was not on
session 3's StackCube checkpoints. This script measures the ceiling of any scorer on them: at
every chunk boundary the simulator state is restored, each of the M branch chunks is executed
(:func:`mpcot_rl.path_diagnostics.run_closed_loop`, ``execute="oracle"``), judged over
``lookahead`` chunks (1: the branch's own chunk; L > 1: then the checkpoint's aggregate for
L - 1 more, a Monte-Carlo value of the branch under the policy), and the episode goes on with
the best branch. Not deployable; an upper bound on what a scorer trained on those states could
reach with these paths.

Each (checkpoint, budget, lookahead) unit writes one row per evaluation seed to ``--out``
(resumable unit by unit); the report pairs every unit with the checkpoint's own soft cell on the
same seeds (``--cells``, the ``validated_selection.py`` cells) by exact McNemar.

Usage::

    nice .venv/bin/python scripts/path_oracle.py \\
        outputs/validated/runs/PickCube-25/design-bypassbc_dagger2-s{0,1,2}/policy_best \\
        --budget '5,4;5,8' --lookahead 3 --episodes 30 \\
        --out docs/results/path_oracle_PickCube-25_dagger2.csv
    # what a scorer fitted to that ground truth makes of it (deployable: no simulator at test)
    nice .venv/bin/python scripts/path_oracle.py \\
        outputs/validated/runs/PickCube-25/design-bypassbc_dagger2-s{0,1,2}/policy_best \\
        --budget 5,8 --lookahead 3 --fit-episodes 30 --episodes 100 \\
        --out docs/results/path_scorer_fit_PickCube-25_dagger2.csv
"""

from __future__ import annotations

import argparse
import itertools
import shlex
import shutil
import sys
from pathlib import Path

import torch

COLUMNS = [
    "checkpoint",
    "K",
    "M",
    "lookahead",
    "seed",
    "success_once",
    "top1_agreement",
    "chance",
    "progress_spread",
]
"""One row per evaluation episode; the last three are the unit's per-state means (the
checkpoint's own scorer against the oracle's pick, a random pick, best minus worst branch)."""
CELLS = Path("outputs/validated/cells/PickCube-25")


def cell_name(checkpoint: str, budget: tuple[int, int]) -> str:
    """``mpcot-bypassbc_dagger2-s0_K5_M4`` for ``.../design-bypassbc_dagger2-s0/policy_best``:
    the name ``validated_selection.py`` gives the checkpoint's own cell."""
    from mpcot_rl.metrics import cell_dir

    run = Path(checkpoint).parent.name
    if run.startswith("design-"):
        run = "mpcot-" + run[len("design-") :]
    return cell_dir("", run, budget).name


def oracle_rows(
    checkpoint: str,
    task: str,
    budget: tuple[int, int],
    lookahead: int,
    seeds: list[int],
    workers: int = 2,
    **kwargs,
) -> list[dict]:
    """One oracle unit: the rows of :data:`COLUMNS` for ``seeds``."""
    from mpcot_rl.path_diagnostics import run_closed_loop

    res = run_closed_loop(
        checkpoint,
        task,
        budget,
        seeds,
        workers=workers,
        execute="oracle",
        lookahead=lookahead,
        **kwargs,
    )
    summary = res.summary()
    means = {k: round(summary.get(k, float("nan")), 4) for k in COLUMNS[-3:]}
    return [
        {
            "checkpoint": checkpoint,
            "K": budget[0],
            "M": budget[1],
            "lookahead": lookahead,
            "seed": e["seed"],
            "success_once": int(e["success_once"]),
            **means,
        }
        for e in res.episodes
    ]


def _own(cells: Path, checkpoint: str, budget: tuple[int, int]) -> dict[int, int]:
    """The checkpoint's own cell at ``budget``: success_once by evaluation seed ({} if none)."""
    from mpcot_rl.metrics import cell_success_once

    return cell_success_once(cells / cell_name(checkpoint, budget)) or {}


def _paired(
    cells: Path, checkpoint: str, budget: tuple[int, int], mine: dict[int, int]
) -> tuple[list[int], list[int]]:
    """The checkpoint's own cell at ``budget`` and ``mine`` (seed -> success), on their common
    seeds: the two outcome lists a paired test reads."""
    own = _own(cells, checkpoint, budget)
    common = sorted(set(mine) & set(own))
    return [own[s] for s in common], [mine[s] for s in common]


def _pair(xa: list[int], xb: list[int]) -> str:
    from mpcot_rl.metrics import mcnemar_exact

    t = mcnemar_exact(xa, xb)
    return f"{sum(xa)}/{len(xa)} | {t['n10']} / {t['n01']} | {t['p_value']:.3g}"


def report(rows: list[dict], cells: Path, command: str, commit: str) -> str:
    """Per unit and pooled over checkpoints: the oracle against the checkpoint's own soft cell
    at the same budget and against its bypass (0, 1), on the same seeds (exact McNemar)."""
    from mpcot_rl.metrics import wilson_interval

    lines = [
        "# The path oracle: what choosing among the M paths could give (issue 9)",
        "",
        f"Regenerate: `{command}` (commit `{commit}`). Evaluation seeds; `oracle`: at every "
        "chunk boundary each branch chunk is executed from the restored simulator state, judged "
        "over `L` chunks (L > 1: the checkpoint's own aggregate after the branch), and the best "
        "is executed (not deployable: an upper bound for a scorer on these paths). `soft`: the "
        "checkpoint as deployed at the same budget, its own evaluation cell; `bypass`: the same "
        "checkpoint at (0, 1); both on the same seeds (`x only / oracle only`: discordant "
        "episodes, exact McNemar p). `agreement`: how often the checkpoint's scorer's top path "
        "is a best branch (chance: a random pick); `spread`: best minus worst branch ground "
        "truth, per state.",
        "",
        "| checkpoint | (K, M) | L | oracle | soft | soft only / oracle only | p | bypass "
        "| bypass only / oracle only | p | agreement (chance) | spread |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    units: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (r["checkpoint"], int(r["K"]), int(r["M"]), int(r["lookahead"]))
        units.setdefault(key, []).append(r)
    pooled: dict[tuple, dict[str, list[int]]] = {}
    for (ckpt, k, m, la), sel in units.items():
        mine = {int(r["seed"]): int(r["success_once"]) for r in sel}
        cols = []
        agg = pooled.setdefault((k, m, la), {})
        for name, budget in (("soft", (k, m)), ("bypass", (0, 1))):
            xa, xb = _paired(cells, ckpt, budget, mine)
            agg.setdefault(name, []).extend(xa)
            agg.setdefault(f"oracle_vs_{name}", []).extend(xb)
            cols.append(_pair(xa, xb) if xa else "-- | -- | --")
        first = sel[0]
        lines.append(
            f"| {Path(ckpt).parent.name} | ({k}, {m}) | {la} | {sum(mine.values())}/{len(mine)} "
            f"| {cols[0]} | {cols[1]} | {float(first['top1_agreement']):.2f} "
            f"({float(first['chance']):.2f}) | {float(first['progress_spread']):.3f} |"
        )
    lines += ["", "Pooled over the checkpoints (paired on the same seeds):", ""]
    lines += [
        "| (K, M) | L | oracle | 95% CI (oracle) | soft | soft only / oracle only | p | bypass "
        "| bypass only / oracle only | p |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for (k, m, la), agg in sorted(pooled.items()):
        xb = agg["oracle_vs_soft"] or agg["oracle_vs_bypass"]
        if not xb:
            continue
        lo, hi = wilson_interval(sum(xb), len(xb))
        cols = [
            _pair(agg[n], agg[f"oracle_vs_{n}"]) if agg[n] else "-- | -- | --"
            for n in ("soft", "bypass")
        ]
        lines.append(
            f"| ({k}, {m}) | {la} | {sum(xb)}/{len(xb)} | [{lo:.2f}, {hi:.2f}] | {cols[0]} | "
            f"{cols[1]} |"
        )
    return "\n".join(lines) + "\n"


FIT_COLUMNS = [
    "checkpoint",
    "K",
    "M",
    "lookahead",
    "aggregation",
    "seed",
    "success_once",
    "val_agreement_before",
    "val_agreement",
    "val_chance",
]
"""``--fit-episodes``: one row per evaluation episode of the checkpoint with the fitted scorer;
the last three are the fit's held-out top-1 agreement before / after and by chance."""


def fit_scorer(
    checkpoint: str,
    task: str,
    budget: tuple[int, int],
    lookahead: int,
    episodes: int,
    workers: int = 2,
    **kwargs,
) -> tuple[Path, dict]:
    """The checkpoint with only its scorer fitted to ``lookahead``-chunk ground truth.

    The checkpoint runs as deployed (its soft aggregate executed) on ``episodes`` collection
    seeds (20000+, never validation or evaluation seeds); at every chunk boundary each branch is
    judged over ``lookahead`` chunks in the simulator, and
    :func:`mpcot_rl.path_diagnostics.fit_scorer_to_ground_truth` fits the scorer to prefer the
    best branches (held-out states: whole episodes). Saved beside the checkpoint as
    ``policy_la{L}_M{M}_scorer`` (its ``FIT.json`` records the fit); reused when present.
    """
    import json

    from mpcot_rl.metrics import atomic_write_text
    from mpcot_rl.path_diagnostics import fit_scorer_to_ground_truth, run_closed_loop
    from mpcot_rl.seeds import COLLECT_SEED_START

    out = Path(checkpoint).parent / f"policy_la{lookahead}_M{budget[1]}_scorer"
    if (out / "FIT.json").exists():
        return out, json.loads((out / "FIT.json").read_text())
    seeds = [COLLECT_SEED_START + i for i in range(episodes)]
    res = run_closed_loop(
        checkpoint, task, budget, seeds, workers=workers, record=True, lookahead=lookahead, **kwargs
    )
    stats = fit_scorer_to_ground_truth(checkpoint, res.z, res.progress, out, groups=res.state_seeds)
    stats.update(collection_seeds=[seeds[0], seeds[-1]], lookahead=lookahead, budget=list(budget))
    if (Path(checkpoint) / "task.json").is_file():  # the task and control mode it was trained in
        shutil.copyfile(Path(checkpoint) / "task.json", out / "task.json")
    atomic_write_text(out / "FIT.json", json.dumps(stats, indent=2) + "\n")
    return out, stats


def fit_report(rows: list[dict], cells: Path, command: str, commit: str) -> str:
    """The fitted scorer's checkpoints against the original's soft cell and bypass, pooled."""
    from mpcot_rl.metrics import wilson_interval

    lines = [
        "# A scorer fitted to multi-chunk ground truth (issue 9)",
        "",
        f"Regenerate: `{command}` (commit `{commit}`). Only the scorer is refitted (paths, "
        "refiner and head are the checkpoint's own), on collection seeds 20000+ "
        "(`fit_scorer`); evaluated on evaluation seeds and paired with the original "
        "checkpoint's soft cell at the same budget and its bypass (0, 1) on the same seeds.",
        "",
        "| (K, M) | L | aggregation | fitted | 95% CI | held-out agreement before -> after "
        "(chance) | original soft | original only / fitted only | p | bypass "
        "| bypass only / fitted only | p |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        key = (int(r["K"]), int(r["M"]), int(r["lookahead"]), r["aggregation"])
        groups.setdefault(key, []).append(r)
    for (k, m, la, agg), sel in sorted(groups.items()):
        fitted = [int(r["success_once"]) for r in sel]
        lo, hi = wilson_interval(sum(fitted), len(fitted))
        fits = {r["checkpoint"]: r for r in sel}.values()
        agree = " / ".join(
            f"{float(f['val_agreement_before']):.2f} -> {float(f['val_agreement']):.2f} "
            f"({float(f['val_chance']):.2f})"
            for f in fits
        )
        by_checkpoint: dict[str, dict[int, int]] = {}
        for r in sel:
            by_checkpoint.setdefault(r["checkpoint"], {})[int(r["seed"])] = int(r["success_once"])
        cols = []
        for budget in ((k, m), (0, 1)):  # each cell read once per checkpoint
            xa, xb = [], []
            for ckpt, mine in by_checkpoint.items():
                own, fit = _paired(cells, ckpt, budget, mine)
                xa += own
                xb += fit
            cols.append(_pair(xa, xb) if xa else "-- | -- | --")
        lines.append(
            f"| ({k}, {m}) | {la} | {agg} | {sum(fitted)}/{len(fitted)} | [{lo:.2f}, {hi:.2f}] "
            f"| {agree} | {cols[0]} | {cols[1]} |"
        )
    return "\n".join(lines) + "\n" + "".join(_along_width(groups))


def _along_width(groups: dict[tuple, list[dict]]) -> list[str]:
    """Markdown: the fitted scorer at each width against the next wider one, paired on the same
    (checkpoint, seed) episodes: whether selection pays more with more paths."""
    by_width: dict[tuple, dict[int, dict[tuple[str, int], int]]] = {}
    for (k, m, la, agg), sel in groups.items():
        outcome = {(r["checkpoint"], int(r["seed"])): int(r["success_once"]) for r in sel}
        by_width.setdefault((k, la, agg), {})[m] = outcome
    lines: list[str] = []
    for (k, la, agg), widths in sorted(by_width.items()):
        ms = sorted(widths)
        for narrow, wide in itertools.pairwise(ms):
            common = sorted(widths[narrow].keys() & widths[wide].keys())
            if common:
                xa = [widths[narrow][c] for c in common]
                xb = [widths[wide][c] for c in common]
                lines.append(
                    f"| {la} | {agg} | ({k}, {narrow}) -> ({k}, {wide}) | {_pair(xa, xb)} | "
                    f"{sum(xb)}/{len(xb)} |"
                )
    if not lines:
        return []
    return [
        "\n## Along the width: the fitted scorer at M against the next wider M\n\n",
        "The same checkpoints and evaluation seeds; narrow only / wide only, exact McNemar p.\n\n",
        "| L | aggregation | widths | narrow | narrow only / wide only | p | wide |\n",
        "|---|---|---|---|---|---|---|\n",
        *(line + "\n" for line in lines),
    ]


def run_fit(args, budgets, lookaheads, command: str) -> None:
    """``--fit-episodes``: fit, then evaluate each of ``--aggregations``; resumable per
    (checkpoint, cell)."""
    import functools

    from mpcot_rl.evaluation import _checkpoint_actor, checkpoint_trajectories
    from mpcot_rl.metrics import atomic_write_text, read_rows_csv, write_rows_csv
    from mpcot_rl.seeds import episode_seeds
    from mpcot_rl.study import _git_commit

    seeds = episode_seeds(args.episodes)
    rows = read_rows_csv(args.out)
    done = {(r["checkpoint"], r["K"], r["M"], r["lookahead"], r["aggregation"]) for r in rows}
    for budget in budgets:
        for path in args.runs:
            for la in lookaheads:
                fitted, stats = fit_scorer(path, args.task, budget, la, args.fit_episodes)
                for agg in args.aggregations.split(","):
                    if (path, str(budget[0]), str(budget[1]), str(la), agg) in done:
                        continue
                    factory = functools.partial(_checkpoint_actor, str(fitted), budget, agg)
                    records, _ = checkpoint_trajectories(
                        fitted, budget, seeds, task=args.task, actor_factory=factory, keep=None
                    )
                    head = {"checkpoint": path, "K": budget[0], "M": budget[1]}
                    head.update(lookahead=la, aggregation=agg)
                    fit = {k: round(float(stats[k]), 4) for k in FIT_COLUMNS[-3:]}
                    rows += [
                        {**head, "seed": r.seed, "success_once": int(r.success_once), **fit}
                        for r in records
                    ]
                    write_rows_csv(args.out, rows, FIT_COLUMNS, extrasaction="raise")
                    solved = sum(r.success_once for r in records)
                    print(f"{path} {budget} L={la} {agg}: {solved}/{len(seeds)}", flush=True)
    md = args.out.with_suffix(".md")
    atomic_write_text(md, fit_report(rows, args.cells, command, _git_commit()))
    print(md.read_text())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="checkpoint folders (policy_best)")
    ap.add_argument("--task", default="PickCube")
    ap.add_argument("--budget", default="5,4", help="K,M[;K,M...]")
    ap.add_argument("--lookahead", default="1,3", help="chunks each branch is judged over")
    ap.add_argument("--episodes", type=int, default=50, help="evaluation seeds 10000+")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--cells", type=Path, default=CELLS, help="the checkpoints' own cells")
    ap.add_argument("--out", type=Path, required=True, help="CSV; the report beside it (.md)")
    ap.add_argument(
        "--fit-episodes",
        type=int,
        default=0,
        help="instead of the oracle: fit the scorer to L-chunk ground truth on this many "
        "collection episodes (20000+), then evaluate it soft and hard on --episodes",
    )
    ap.add_argument(
        "--aggregations", default="soft,hard", help="--fit-episodes: the cells evaluated"
    )
    args = ap.parse_args(argv)
    try:
        budgets = [tuple(int(x) for x in b.split(",")) for b in args.budget.split(";") if b]
        lookaheads = [int(x) for x in args.lookahead.split(",")]
        if not budgets or any(len(b) != 2 for b in budgets) or min(lookaheads) < 1:
            raise ValueError
    except ValueError:
        ap.error(
            f"--budget {args.budget!r} / --lookahead {args.lookahead!r}: expected K,M[;K,M] "
            "and chunk counts >= 1, e.g. --budget '5,4;5,8' --lookahead 1,3"
        )
    if args.episodes < 1:
        ap.error(f"--episodes must be >= 1, got {args.episodes}")
    for path in args.runs:
        if not (Path(path) / "model.safetensors").is_file():
            ap.error(f"{path} is not a policy folder (no model.safetensors)")
    torch.set_num_threads(1)
    from mpcot_rl.metrics import atomic_write_text, read_rows_csv, write_rows_csv
    from mpcot_rl.seeds import episode_seeds
    from mpcot_rl.study import _git_commit

    command = "nice .venv/bin/python scripts/path_oracle.py " + " ".join(
        shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])
    )
    if args.fit_episodes < 0:
        ap.error(f"--fit-episodes must be >= 0, got {args.fit_episodes}")
    bad = sorted(set(args.aggregations.split(",")) - {"soft", "hard", "uniform"})
    if bad:
        ap.error(f"--aggregations: unknown {bad}; choose from soft, hard, uniform")
    if args.fit_episodes:
        run_fit(args, budgets, lookaheads, command)
        return 0
    seeds = episode_seeds(args.episodes)
    rows = read_rows_csv(args.out)
    done = {(r["checkpoint"], int(r["K"]), int(r["M"]), int(r["lookahead"])) for r in rows}
    for budget in budgets:
        for path in args.runs:
            for la in lookaheads:
                if (path, *budget, la) in done:
                    continue
                rows += oracle_rows(path, args.task, budget, la, seeds, workers=args.workers)
                write_rows_csv(args.out, rows, COLUMNS, extrasaction="raise")  # one unit a time
                solved = sum(int(r["success_once"]) for r in rows[-len(seeds) :])
                print(f"{path} {budget} L={la}: {solved}/{len(seeds)}", flush=True)
    md = args.out.with_suffix(".md")
    atomic_write_text(md, report(rows, args.cells, command, _git_commit()))
    print(md.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
