"""Why is one refined path a bad policy? Its code, or the refinement itself (issue 9).

On PickCube-25 a checkpoint's single refined path (K, 1) succeeds far less often than its
bypass (0, 1) or its average over M paths, in closed loop, although its open-loop error on
held-out demonstrations is the average's (``val/loss_branch`` vs ``val/loss_bc``). At inference a
path's code is fixed for the whole episode (the first rows of a bank drawn from seed 7), so a
single path could carry one systematic, episode-long offset that averaging over M codes cancels.
This script separates the two readings on the same evaluation seeds, per checkpoint:

- (K, 1) with the inference code bank drawn from other seeds (``mpcot eval --code-seed``): if
  the code is what hurts, success moves with the code seed;
- with ``--redraw``, (K, 1) with codes redrawn at every chunk (``mpcot eval --code-redraw``):
  the offset then changes at each query, noise instead of one episode-long drift;
- (K, 1) with a zero code (a copy of the checkpoint with ``code_scale = 0``, so the one path
  starts from the context itself and only the refinement acts): if the refinement itself hurts,
  the zero code is as bad as the others; if the code's offset hurts, it recovers towards the
  bypass.

Cells are written beside the checkpoint family's own cells (``metrics.cell_dir`` layout, suffix
``_code<S>`` or ``_zerocode``; the code-seed-7 cell is the family's plain (K, 1) cell, reused
when it exists). Report: ``<out>.md`` and ``<out>.csv`` (one row per checkpoint and code), with
each family's pooled counts, Wilson intervals and exact McNemar tests on the same seeds.

Usage::

    nice .venv/bin/python scripts/single_path_codes.py \\
        outputs/validated/runs/PickCube-25/{mpcot,design-branchbc}-s{0,1,2} \\
        --cells outputs/validated/cells/PickCube-25 --code-seeds 7,1,2 --episodes 100 \\
        --out docs/results/single_path_codes_PickCube-25
"""

from __future__ import annotations

import argparse
import itertools
import json
import shutil
import sys
from pathlib import Path

from mpcot_rl.metrics import (
    atomic_write_text,
    cell_dir,
    cell_success_once,
    mcnemar_text,
    wilson_interval,
    write_json,
    write_rows_csv,
)
from mpcot_rl.reasoning import INFERENCE_CODE_SEED

DEFAULT_SEED = INFERENCE_CODE_SEED
"""The inference code bank's seed every checkpoint uses (7)."""
COLUMNS = ("checkpoint", "K", "M", "code", "episodes", "successes_once")


def cell_tag(run: Path) -> str:
    """The cell name validated_selection.py gives a run (``design-<v>-sN``: ``mpcot-<v>-sN``)."""
    name = run.name
    return "mpcot-" + name.removeprefix("design-") if name.startswith("design-") else name


def family(tag: str) -> str:
    """``mpcot-branchbc-s1`` -> ``mpcot-branchbc`` (a checkpoint family pools its seeds)."""
    head, _, seed = tag.rpartition("-s")
    return head if seed.isdigit() else tag


def zero_code_copy(checkpoint: Path) -> Path:
    """A copy of ``checkpoint`` whose inference codes are zero (``code_scale = 0``)."""
    out = checkpoint.with_name(checkpoint.name + "_zerocode")
    if not (out / "model.safetensors").exists():
        shutil.copytree(checkpoint, out, dirs_exist_ok=True)
        config = json.loads((checkpoint / "config.json").read_text())
        config["config"]["code_scale"] = 0.0  # the PolicyConfig inside the saved format
        write_json(out / "config.json", config)
    return out


def codes_of(seeds: list[int], zero: bool, redraw: bool = False) -> list[str]:
    return [str(s) for s in seeds] + (["zero"] if zero else []) + (["redraw"] if redraw else [])


def code_cell(cells: Path, tag: str, budget: tuple[int, int], code: str) -> Path:
    if code == str(DEFAULT_SEED):
        return cell_dir(cells, tag, budget)
    suffix = {"zero": "_zerocode", "redraw": "_coderedraw"}.get(code, f"_code{code}")
    return cell_dir(cells, tag, budget, suffix)


def evaluate(
    runs: list[Path], cells: Path, budget, seeds: list[int], zero: bool, episodes: int, redraw: bool
) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint

    for run in runs:
        tag = cell_tag(run)
        for code in codes_of(seeds, zero, redraw):
            out = code_cell(cells, tag, budget, code)
            if (out / "summary.json").exists():
                continue
            path = run / "policy_best"
            evaluate_checkpoint(
                zero_code_copy(path) if code == "zero" else path,
                episodes=episodes,
                workers=2,
                budget=budget,
                out_dir=out,
                latency=False,
                show_progress=False,
                code_seed=int(code) if code.isdigit() and code != str(DEFAULT_SEED) else None,
                code_redraw=code == "redraw",
            )
            rate = json.loads((out / "summary.json").read_text())["success_once"]
            print(f"{tag} {budget} code {code}: {rate:.2f}")


def _label(name: str, k: int, m: int) -> str:
    """A pooled row's name: a code (``"7"``, ``"zero"``) or a reference cell's name."""
    if name == "zero":
        return f"({k}, {m}) zero code"
    if name == "redraw":
        return f"({k}, {m}) codes redrawn every chunk"
    return f"({k}, {m}) code {name}" if name.isdigit() else name


def _count(x: list[int]) -> str:
    lo, hi = wilson_interval(sum(x), len(x))
    return f"{sum(x)}/{len(x)} [{100 * lo:.0f}, {100 * hi:.0f}]"


def report(
    runs, cells: Path, budget, seeds: list[int], zero: bool, out: Path, regen: str, redraw=False
) -> str:
    from mpcot_rl.study import _git_commit

    k, m = budget
    codes = codes_of(seeds, zero, redraw)
    refs = {"bypass (0, 1)": (0, 1), "(5, 4) soft": (5, 4), "(5, 8) soft": (5, 8)}
    rows, per_family = [], {}
    table = []
    for run in runs:
        tag = cell_tag(run)
        got = {c: cell_success_once(code_cell(cells, tag, budget, c)) for c in codes}
        ref = {name: cell_success_once(cell_dir(cells, tag, b)) for name, b in refs.items()}
        if any(v is None for v in got.values()):
            table.append(f"| {tag} | " + " | ".join("-" for _ in (*codes, *refs)) + " |")
            continue
        episode_seeds = sorted(next(iter(got.values())))
        fam = per_family.setdefault(family(tag), {})
        cols = []
        for c in codes:
            assert sorted(got[c]) == episode_seeds, "cells must share their evaluation seeds"
            ok = [got[c][s] for s in episode_seeds]
            fam.setdefault(c, []).extend(ok)
            cols.append(f"{sum(ok)}")
            rows.append(
                {
                    "checkpoint": tag,
                    "K": k,
                    "M": m,
                    "code": c,
                    "episodes": len(ok),
                    "successes_once": sum(ok),
                }
            )
        for name, r in ref.items():
            if r is not None and sorted(r) == episode_seeds:
                if fam.get(name, []) is not None:
                    fam.setdefault(name, []).extend(r[s] for s in episode_seeds)
                cols.append(f"{sum(r.values())}")
            else:
                fam[name] = None  # not every seed has it: not pooled
                cols.append("-")
        table.append(f"| {tag} | " + " | ".join(cols) + " |")
    write_rows_csv(out.with_suffix(".csv"), rows, COLUMNS)
    code_names = [_label(c, k, m) for c in codes]
    md = [
        f"# One refined path: its code or the refinement? ({', '.join(per_family) or '-'})",
        "",
        f"Regenerate: `{regen}` (commit `{_git_commit()}`). success_once on the same evaluation "
        f"seeds for every cell; code S: the inference code bank drawn from seed S "
        f"(`mpcot eval --code-seed S`; {DEFAULT_SEED} is every checkpoint's own); zero: a copy "
        "of the checkpoint with `code_scale = 0`, the one path starting from the context itself; "
        "redraw: fresh codes at every chunk (`mpcot eval --code-redraw`, each worker's draws "
        f"seeded with {DEFAULT_SEED}). The bypass and (5, M) columns are the checkpoints' own "
        "cells where they exist.",
        "",
        "| checkpoint | " + " | ".join([*code_names, *refs]) + " |",
        "|---|" + "---|" * (len(codes) + len(refs)),
        *table,
        "",
        "## Pooled over each family's training seeds",
        "",
        "Counts with Wilson 95 % intervals; tests: episodes only the first / only the second "
        "solved, exact McNemar p.",
        "",
    ]
    for fam, got in per_family.items():
        md += [f"### {fam}", "", "| cell | successes |", "|---|---|"]
        md += [
            f"| {_label(name, k, m)} | {_count(x)} |" for name, x in got.items() if x is not None
        ]
        md += ["", "| comparison | test |", "|---|---|"]
        pairs = []
        if "zero" in got:
            pairs += [(f"code {c}", "zero") for c in codes if c != "zero"]
            pairs += [("zero", "bypass (0, 1)")]
        if "redraw" in got:
            pairs += [(f"code {DEFAULT_SEED}", "redraw"), ("redraw", "bypass (0, 1)")]
        pairs += [(f"code {DEFAULT_SEED}", "bypass (0, 1)")]
        pairs += [
            (f"code {a}", f"code {b}")
            for a, b in itertools.pairwise(codes)
            if {a, b}.isdisjoint({"zero", "redraw"})
        ]
        for a, b in pairs:
            xa = got.get(a.removeprefix("code "))
            xb = got.get(b.removeprefix("code "))
            if xa and xb:
                md.append(f"| ({k}, {m}) {a} vs {b} | {mcnemar_text(xa, xb)} |")
        md.append("")
    text = "\n".join(md)
    atomic_write_text(out.with_suffix(".md"), text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path, help="run folders holding policy_best")
    ap.add_argument("--cells", type=Path, required=True, help="the runs' cell folder")
    ap.add_argument("--budget", default="5,1", help="K,M of the single path (5,1)")
    ap.add_argument("--code-seeds", default="7,1,2", help="inference code seeds (7 first)")
    ap.add_argument("--no-zero-code", action="store_true", help="skip the zero-code cells")
    ap.add_argument(
        "--redraw", action="store_true", help="also (K, 1) with codes redrawn at every chunk"
    )
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--out", type=Path, required=True, help="report path without suffix")
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args(argv)
    try:
        k, m = (int(x) for x in args.budget.split(","))
        seeds = [int(s) for s in args.code_seeds.split(",") if s.strip()]
    except ValueError:
        ap.error(
            f"--budget must be K,M and --code-seeds integers, got {args.budget!r}, "
            f"{args.code_seeds!r}"
        )
    if m != 1:
        ap.error(f"--budget must be a single path (K,1), got {args.budget!r}")
    if not seeds or len(set(seeds)) != len(seeds):
        ap.error(f"--code-seeds must be distinct integers, got {args.code_seeds!r}")
    missing = [str(r) for r in args.runs if not (r / "policy_best").is_dir()]
    if missing:
        ap.error(f"no policy_best in {', '.join(missing)}")
    zero = not args.no_zero_code
    if not args.report_only:
        evaluate(args.runs, args.cells, (k, m), seeds, zero, args.episodes, args.redraw)
    regen = "nice .venv/bin/python scripts/single_path_codes.py " + " ".join(
        str(r) for r in args.runs
    )
    regen += f" --cells {args.cells} --budget {k},{m} --code-seeds {args.code_seeds}"
    regen += (" --no-zero-code" if not zero else "") + (" --redraw" if args.redraw else "")
    regen += f" --episodes {args.episodes}"
    regen += f" --out {args.out}"
    print(report(args.runs, args.cells, (k, m), seeds, zero, args.out, regen, args.redraw))
    return 0


if __name__ == "__main__":
    sys.exit(main())
