"""Open-loop error per budget on held-out demonstrations, beside closed-loop success (issue 9).

On LiftPegUpright-100 a single refined path, MPCoT (5, 1), fails in closed loop on two of three
training seeds while (0, 1), (5, 4) and (5, 8) of the same checkpoints do not. This asks whether
the failure is visible open loop, on the demonstration states the run held out of training
(its validation episodes): the decoded aggregate's L1 to the expert chunk (normalised action
units), the branches' action spread and the path spread per budget, from
:func:`mpcot_rl.evaluation.path_statistics` (the same states and deployed codes for every
budget). If (5, 1) is as accurate as (5, 4) open loop, the closed-loop collapse is compounding
at states the demos do not cover; if it is already worse, the single refined path is off the
training distribution (compute dropout never trains M = 1 with K > 0 unless
``reasoner.min_train_width=1``).

The same L1 on the run's own training episodes asks whether the refiner adds fit at all: if
(5, 4) fits the training demos better than the bypass but not the held-out ones, the refinement
is capacity that does not generalise (overfitting); if it fits neither better, the refiner adds
no function the bypass lacks. The direct runs give the reference for both.

The input sensitivity asks the closed-loop question open loop: how far a budget's chunk moves
when the state moves a little (Gaussian noise of ``--sigma`` times each state dimension's spread
over the sampled states, one draw shared by every budget), as it does once execution drifts
from the demonstrations. A budget that is as accurate as the bypass on the demos but more
sensitive to its input compounds its errors faster in closed loop.

Usage::

    nice .venv/bin/python scripts/open_loop_budgets.py            # ~5 min
    nice .venv/bin/python scripts/open_loop_budgets.py --runs mpcot-s0,design-width1-s0
    nice .venv/bin/python scripts/open_loop_budgets.py --setting PickCube-25 \
        --runs direct-s0,direct-s1,direct-s2,mpcot-s0,mpcot-s1,mpcot-s2

Writes ``docs/results/open_loop_budgets_<setting>.md`` (``LiftPegUpright-100`` by default).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import torch

BUDGETS = ((0, 1), (5, 1), (5, 4), (5, 8))
RUNS = (
    "direct-s0",
    "direct-s1",
    "direct-s2",
    "mpcot-s0",
    "mpcot-s1",
    "mpcot-s2",
    "design-nowta-s0",
    "design-nowta-s1",
    "design-nowta-s2",
    "design-width1-s0",
    "design-width1-s1",
    "design-width1-s2",
)
SETTING = "LiftPegUpright-100"
ROOT = Path("outputs/validated")


def cell_successes(run: str, k: int, m: int, setting: str = SETTING) -> int | None:
    """Closed-loop successes of the run's chosen checkpoint (validated_selection's cells)."""
    arm, _, seed = run.rpartition("-s")
    name = run if arm in ("mpcot", "direct") else f"mpcot-{arm.removeprefix('design-')}-s{seed}"
    from mpcot_rl.metrics import cell_dir

    summary = cell_dir(ROOT / "cells" / setting, name, (k, m)) / "summary.json"
    if not summary.exists():
        return None
    s = json.loads(summary.read_text())
    return round(s["success_once"] * s["episodes"])


def main(argv: list[str] | None = None) -> int:
    from omegaconf import OmegaConf

    from mpcot_rl.data import split_episodes
    from mpcot_rl.evaluation import load_policy, path_statistics

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", default=",".join(RUNS))
    ap.add_argument("--sequences", type=int, default=1024, help="held-out states per budget")
    ap.add_argument("--setting", default=SETTING, help="a folder of outputs/validated/runs")
    ap.add_argument(
        "--sigma", type=float, default=0.1, help="state noise of the input sensitivity (x spread)"
    )
    args = ap.parse_args(argv)
    setting = args.setting
    if not (ROOT / "runs" / setting).is_dir():
        ap.error(f"--setting {setting!r}: no runs under {ROOT / 'runs' / setting}")
    torch.set_num_threads(1)
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    lines = []
    for run in [r for r in args.runs.split(",") if r]:
        run_dir = ROOT / "runs" / setting / run
        cfg = OmegaConf.load(run_dir / "config.yaml")
        meta = json.loads((Path(cfg.data.path) / "metadata.json").read_text())
        n = int(cfg.data.max_episodes or meta["num_episodes"])
        train_eps, val_eps = split_episodes(n, float(cfg.data.val_fraction), int(cfg.seed))
        policy = load_policy(run_dir / "policy_best")
        budgets = BUDGETS if run.startswith(("mpcot", "design")) else ((0, 1),)
        stats = path_statistics(
            policy,
            cfg.data.path,
            budgets,
            sequences=args.sequences,
            episodes=val_eps,
            sensitivity_sigma=args.sigma,
        )
        fit = path_statistics(
            policy, cfg.data.path, budgets, sequences=args.sequences, episodes=train_eps
        )
        for k, m in budgets:
            st = stats[k, m]
            got = cell_successes(run, k, m, setting)
            lines.append(
                f"| {run} | ({k}, {m}) | {fit[k, m]['aggregate_l1']:.4f} | "
                f"{st['aggregate_l1']:.4f} | "
                f"{st['branch_action_l1']:.4f} | "
                f"{st['path_spread']:.3f} | "
                f"{st['input_sensitivity']:.4f} | "
                f"{'--' if got is None else f'{got}/100'} |"
            )
        print(f"{run}: done", flush=True)
    md = [
        f"# Open-loop error per budget on held-out demonstrations ({setting}, issue 9)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/open_loop_budgets.py --setting {setting} "
        f"--runs {args.runs} --sigma {args.sigma}` (commit `{commit}`). "
        f"Each run's best validation checkpoint (`policy_best`), {args.sequences} states sampled "
        "from the demonstration episodes the run held out of training (its validation split), "
        "and as many from its training episodes, the deployed codes; aggregate L1: the decoded "
        "chunk against the expert's, normalised action units (train: on training episodes, "
        "without the training input noise; held-out: on the held-out ones); branch spread: "
        "mean pairwise L1 of the branches' chunks; path spread: "
        "mean pairwise latent distance over the aggregate's norm; input sensitivity: L1 between "
        "the held-out aggregate and the aggregate decoded after Gaussian state noise of "
        f"{args.sigma} x each state dimension's spread (one draw, shared by every budget "
        "and run); closed loop: successes of the same checkpoint on evaluation seeds "
        "10000-10099 (`validated_selection.py`'s cells).",
        "",
        "| run | (K, M) | train L1 | held-out L1 | branch spread | path spread "
        "| input sensitivity | closed-loop success |",
        "|---|---|---|---|---|---|---|---|",
        *lines,
        "",
    ]
    out = Path("docs/results") / f"open_loop_budgets_{setting}.md"
    out.write_text("\n".join(md))
    print("\n".join(md))
    return 0


if __name__ == "__main__":
    sys.exit(main())
