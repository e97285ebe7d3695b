"""How much of the refinement helps? Decoding between the bypass and the refined latent (issue 9).

Within one MPCoT checkpoint the refined budgets solve fewer episodes than the bypass (0, 1), yet
open loop they fit the demos as well. This probe asks whether the refinement's *direction* is
wrong or only its *size*: at inference the aggregated latent is replaced by

    l_alpha = c + alpha * (l - c),

the backbone context ``c`` and the reasoner's aggregate ``l`` at the budget, so ``alpha = 0`` is
the bypass (bit for bit), ``alpha = 1`` the checkpoint as trained, and values between shrink the
refinement (the paths and the scorer are untouched; only what the head decodes changes). The
shrinkage is applied by a forward hook on the reasoner, inside each collector worker; nothing in
the library changes. Success is monotone in alpha if the refinement points the wrong way; a
peak inside (0, 1) above both ends says it points the right way but overshoots.

Every cell runs the same seeds (validation seeds 5000+ by default: this chooses, it does not
report). Resumable: finished cells are kept in the CSV.

Usage::

    nice .venv/bin/python scripts/refine_scale.py \\
        outputs/validated/runs/PickCube-25/design-bypassbc-s0/policy_best ... \\
        --budgets 5,4 --alphas 0,0.25,0.5,0.75,1 --episodes 50 \\
        --out docs/results/refine_scale_PickCube-25.csv
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import torch

COLUMNS = ("checkpoint", "K", "M", "alpha", "split", "episodes", "successes_once", "outcomes")


def _shrink_hook(alpha: float):
    def hook(module, args, tensordict):
        latent, context = tensordict.get("latent"), tensordict.get("context")
        tensordict.set("latent", context + alpha * (latent - context))
        return tensordict

    return hook


def scaled_actor(path: str, budget: tuple[int, int], alpha: float) -> torch.nn.Module:
    """The checkpoint's chunked actor with the reasoner's latent shrunk towards the context."""
    from mpcot_rl.evaluation import _checkpoint_actor

    actor = _checkpoint_actor(path, budget, None)
    reasoners = [m for m in actor.modules() if type(m).__name__ == "LatentReasoner"]
    if len(reasoners) != 1:
        raise RuntimeError(f"expected one LatentReasoner in {path}, found {len(reasoners)}")
    if alpha != 1.0:  # alpha = 1 is the checkpoint as trained, bit for bit
        reasoners[0].register_forward_hook(_shrink_hook(alpha))
    return actor


def run_cell(path: str, budget, alpha: float, seeds: list[int], workers: int) -> list[int]:
    from mpcot_rl.evaluation import checkpoint_trajectories
    from mpcot_rl.metrics import episode_outcomes

    records, _ = checkpoint_trajectories(
        path,
        tuple(budget),
        seeds,
        workers=workers,
        actor_factory=functools.partial(scaled_actor, path, tuple(budget), float(alpha)),
        keep=None,
    )
    return episode_outcomes(records)["episode_success_once"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="policy folders")
    ap.add_argument("--budgets", default="5,4", help="K,M[;K,M...]")
    ap.add_argument("--alphas", default="0,0.25,0.5,0.75,1")
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--split", default="validation", choices=("validation", "evaluation"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from mpcot_rl.metrics import atomic_write_text, read_rows_csv, write_rows_csv
    from mpcot_rl.seeds import episode_seeds

    budgets = [tuple(int(x) for x in b.split(",")) for b in args.budgets.split(";")]
    alphas = [float(a) for a in args.alphas.split(",")]
    seeds = episode_seeds(args.episodes, split=args.split)
    out = Path(args.out)
    rows: list[dict] = read_rows_csv(out)
    done = {
        (r["checkpoint"], int(r["K"]), int(r["M"]), float(r["alpha"]), r["split"]) for r in rows
    }
    for path in args.runs:
        for k, m in budgets:
            for alpha in alphas:
                if (path, k, m, alpha, args.split) in done:
                    continue
                outcomes = run_cell(path, (k, m), alpha, seeds, args.workers)
                rows.append(
                    {
                        "checkpoint": path,
                        "K": k,
                        "M": m,
                        "alpha": alpha,
                        "split": args.split,
                        "episodes": len(outcomes),
                        "successes_once": sum(outcomes),
                        "outcomes": "".join(str(x) for x in outcomes),
                    }
                )
                write_rows_csv(out, rows, COLUMNS, extrasaction="raise")
                print(
                    f"{path} ({k}, {m}) alpha {alpha}: {sum(outcomes)}/{len(outcomes)}", flush=True
                )
    md = out.with_suffix(".md")
    command = "nice .venv/bin/python scripts/refine_scale.py " + " ".join(argv or sys.argv[1:])
    atomic_write_text(md, "\n".join(report_lines(rows, command)) + "\n")
    print(f"report: {md}")
    return 0


def report_lines(rows: list[dict], command: str) -> list[str]:
    """Markdown: successes per (budget, alpha) per checkpoint and pooled, paired with alpha 0."""
    from mpcot_rl.metrics import mcnemar_text, wilson_interval
    from mpcot_rl.study import _git_commit

    commit = _git_commit()
    ckpts = list(dict.fromkeys(r["checkpoint"] for r in rows))
    keys = sorted({(int(r["K"]), int(r["M"]), float(r["alpha"]), r["split"]) for r in rows})
    cell = {
        (r["checkpoint"], int(r["K"]), int(r["M"]), float(r["alpha"]), r["split"]): r for r in rows
    }
    lines = [
        "# Decoding between the bypass and the refined latent (`scripts/refine_scale.py`)",
        "",
        f"Regenerate: `{command}` (commit `{commit}`). The head decodes "
        "`c + alpha * (l - c)`: alpha = 0 is the checkpoint's bypass, 1 the checkpoint as "
        "trained. Successes (success_once) per checkpoint on the same seeds; paired: episodes "
        "only alpha = 0 / only this alpha solved (pooled over checkpoints), exact McNemar p.",
        "",
        "| (K, M) | alpha | split | "
        + " | ".join(Path(c).parent.name for c in ckpts)
        + " | pooled | vs alpha = 0 |",
        "|---" * (len(ckpts) + 5) + "|",
    ]
    for k, m, alpha, split in keys:
        got = [cell.get((c, k, m, alpha, split)) for c in ckpts]
        per = [f"{r['successes_once']}/{r['episodes']}" if r else "--" for r in got]
        done = [r for r in got if r]
        x, n = sum(int(r["successes_once"]) for r in done), sum(int(r["episodes"]) for r in done)
        lo, hi = wilson_interval(x, n)
        base = [cell.get((r["checkpoint"], k, m, 0.0, split)) for r in done]
        if all(base) and alpha != 0.0:
            a = [int(ch) for b in base for ch in b["outcomes"]]
            b = [int(ch) for r in done for ch in r["outcomes"]]
            vs = mcnemar_text(a, b)
        else:
            vs = "--"
        lines.append(
            f"| ({k}, {m}) | {alpha:g} | {split} | "
            + " | ".join(per)
            + f" | {x}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %) | {vs} |"
        )
    return lines


if __name__ == "__main__":
    sys.exit(main())
