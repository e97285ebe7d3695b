"""Where and how PickCube episodes fail, per budget of one checkpoint (issue 9 diagnostics).

The refined budgets of the PickCube-25 MPCoT checkpoints solve fewer evaluation episodes than the
same checkpoints' bypass (0, 1), while open loop (held-out demo L1, input sensitivity) no budget
differs. This script asks where in the closed-loop episode the difference appears. It runs each
``POLICY_DIR:K,M`` on the same seeds (TorchRL collectors, the evaluation env) and reads every
episode from the 42-D PickCube state the policy observed (``is_grasped`` 18, ``tcp_pos`` 19:22,
``goal_pos`` 26:29, ``obj_pos`` 29:32):

- ``phase``: ``success`` (ManiSkill's success at some step), ``never_grasped``, ``dropped`` (grasped
  at some step, not at the end), ``carried_not_placed`` (grasped at the end, never a success);
- ``first_grasp_step``, ``success_step`` (-1: never), ``grasp_losses`` (grasped -> not grasped);
- ``reach_min_m``: the closest the TCP came to the cube before the first grasp (or in the episode);
- ``end_obj_goal_m``: cube-goal distance at the end; ``mean_action_norm``: mean norm of the
  executed translation actions (normalised controller units), which shows a slower policy.

Writes one row per (checkpoint, budget, seed) to the CSV, prints a summary table per budget,
and writes the Markdown report beside the CSV (``.md``: per arm, and where each refined
budget fails the episodes its own bypass solved).

Usage::

    nice .venv/bin/python scripts/pick_failures.py \\
        outputs/validated/runs/PickCube-25/design-bypassbc-s0/policy_best:0,1 \\
        outputs/validated/runs/PickCube-25/design-bypassbc-s0/policy_best:5,4 \\
        --episodes 100 --out docs/results/pick_failures_PickCube-25_bypassbc.csv
"""

from __future__ import annotations

import argparse
import statistics
import sys
from pathlib import Path

import torch

PHASES = ("success", "never_grasped", "dropped", "carried_not_placed")
COLUMNS = (
    "checkpoint",
    "K",
    "M",
    "seed",
    "phase",
    "first_grasp_step",
    "success_step",
    "grasp_losses",
    "reach_min_m",
    "end_obj_goal_m",
    "mean_action_norm",
)


def episode_row(traj) -> dict:
    """The failure reading of one kept trajectory (``traj_format="cat"`` rows of one episode)."""
    state = traj["observation", "state"].reshape(traj.shape[0], -1)
    grasped = state[:, 18] > 0.5
    tcp, goal, obj = state[:, 19:22], state[:, 26:29], state[:, 29:32]
    success = traj["next", "success"].reshape(-1)
    action = traj["action"].reshape(traj.shape[0], -1)

    def first(mask: torch.Tensor) -> int:
        idx = mask.nonzero()
        return int(idx[0]) if idx.numel() else -1

    g = first(grasped)
    reach = torch.norm(tcp - obj, dim=-1)[: g + 1 if g >= 0 else None]
    losses = int((grasped[:-1] & ~grasped[1:]).sum())
    if bool(success.any()):
        phase = "success"
    elif g < 0:
        phase = "never_grasped"
    elif not bool(grasped[-1]):
        phase = "dropped"
    else:
        phase = "carried_not_placed"
    return {
        "phase": phase,
        "first_grasp_step": g,
        "success_step": first(success),
        "grasp_losses": losses,
        "reach_min_m": round(float(reach.min()), 4),
        "end_obj_goal_m": round(float(torch.norm(obj[-1] - goal[-1])), 4),
        "mean_action_norm": round(float(torch.norm(action[:, :3], dim=-1).mean()), 4),
    }


def run(policy_dir: str, budget: tuple[int, int], seeds: list[int], workers: int) -> list[dict]:
    from mpcot_rl.evaluation import checkpoint_trajectories

    # the checkpoint's own env: its control mode (e.g. pd_joint_pos) and observations
    _, kept = checkpoint_trajectories(policy_dir, budget, seeds, task="PickCube", workers=workers)
    head = {"checkpoint": policy_dir, "K": budget[0], "M": budget[1]}
    return [{**head, "seed": s, **episode_row(kept[s])} for s in seeds]


def budget_label(r: dict) -> str:
    return f"({r['K']}, {r['M']})"


def arm_label(r: dict) -> str:
    """``direct (0, 1)`` for ``.../direct-s0/policy_best`` at (0, 1)."""
    return f"{Path(r['checkpoint']).parent.name.rsplit('-s', 1)[0]} {budget_label(r)}"


def summary_lines(rows: list[dict], key=budget_label, title: str = "(K, M)") -> list[str]:
    """A Markdown table: phase counts and medians per ``key`` (default: budget), pooled."""
    out = [
        f"| {title} | episodes | " + " | ".join(PHASES) + " | median first grasp (grasped) "
        "| median success step (solved) | grasp losses / episode | median end cube-goal m "
        "| mean action norm |",
        "|---" * (len(PHASES) + 7) + "|",
    ]
    groups: dict[str, list[dict]] = {}
    for r in rows:
        groups.setdefault(key(r), []).append(r)
    for label, sel in groups.items():
        grasp = [r["first_grasp_step"] for r in sel if r["first_grasp_step"] >= 0]
        solved = [r["success_step"] for r in sel if r["success_step"] >= 0]
        cells = [str(sum(r["phase"] == p for r in sel)) for p in PHASES]
        out.append(
            f"| {label} | {len(sel)} | "
            + " | ".join(cells)
            + f" | {statistics.median(grasp) if grasp else '-'}"
            f" | {statistics.median(solved) if solved else '-'}"
            f" | {sum(r['grasp_losses'] for r in sel) / len(sel):.2f}"
            f" | {statistics.median(r['end_obj_goal_m'] for r in sel):.3f}"
            f" | {statistics.mean(r['mean_action_norm'] for r in sel):.3f} |"
        )
    return out


def paired_lines(rows: list[dict]) -> list[str]:
    """Markdown: per checkpoint, where the refined budgets fail on the seeds its bypass solved."""
    by: dict[tuple[str, int, int], dict[int, dict]] = {}
    for r in rows:
        by.setdefault((r["checkpoint"], r["K"], r["M"]), {})[r["seed"]] = r
    out = []
    for (ckpt, k, m), cell in sorted(by.items()):
        bypass = by.get((ckpt, 0, 1))
        if (k, m) == (0, 1) or bypass is None:
            continue
        seeds = sorted(cell.keys() & bypass.keys())
        lost = [cell[s] for s in seeds if bypass[s]["phase"] == "success"]
        lost = [r for r in lost if r["phase"] != "success"]
        gained = [s for s in seeds if cell[s]["phase"] == "success" != bypass[s]["phase"]]
        near = sum(r["end_obj_goal_m"] < 0.06 for r in lost if r["phase"] == "carried_not_placed")
        phases = ", ".join(f"{p} {sum(r['phase'] == p for r in lost)}" for p in PHASES[1:])
        out.append(f"| {ckpt} | ({k}, {m}) | {len(lost)} | {phases} | {near} | {len(gained)} |")
    if not out:
        return []
    head = [
        "| checkpoint | (K, M) | solved by the bypass only | how the budget failed those "
        "| of them carried to within 6 cm | solved by the budget only |",
        "|---|---|---|---|---|---|",
    ]
    return head + out


def write_report(rows: list[dict], path: Path, command: str) -> None:
    from mpcot_rl.metrics import atomic_write_text
    from mpcot_rl.study import _git_commit

    lines = [
        "# Where PickCube episodes fail, per budget (`scripts/pick_failures.py`)",
        "",
        f"Regenerate: `{command}` (commit `{_git_commit()}`; finished runs are read from the CSV).",
        "Phases from the state the policy observed (see the script); seeds as in the CSV.",
        "",
        "## Pooled over the training seeds of each arm",
        "",
        *summary_lines(rows, key=arm_label, title="arm, budget"),
    ]
    paired = paired_lines(rows)  # only for checkpoints run at (0, 1) and a refined budget
    if paired:
        lines += ["", "## Per checkpoint: the episodes only its bypass solved", "", *paired]
    atomic_write_text(path, "\n".join(lines) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", help="POLICY_DIR:K,M")
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--split", default="evaluation", choices=("evaluation", "validation"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", required=True, help="CSV path (resumable: finished runs are kept)")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from mpcot_rl.metrics import read_rows_csv, write_rows_csv
    from mpcot_rl.seeds import episode_seeds

    seeds = episode_seeds(args.episodes, split=args.split)
    out = Path(args.out)
    rows: list[dict] = read_rows_csv(out)
    for r in rows:
        for c in ("K", "M", "seed", "first_grasp_step", "success_step", "grasp_losses"):
            r[c] = int(r[c])
        for c in ("reach_min_m", "end_obj_goal_m", "mean_action_norm"):
            r[c] = float(r[c])
    for item in args.runs:
        path, _, spec = item.partition(":")
        if not spec:
            ap.error(f"{item!r}: give the budget as POLICY_DIR:K,M")
        budget = tuple(int(x) for x in spec.split(","))
        if any((r["checkpoint"], r["K"], r["M"]) == (path, *budget) for r in rows):
            continue
        rows += run(path, budget, seeds, args.workers)
        write_rows_csv(out, rows, COLUMNS, extrasaction="raise")
        print(item, "done", flush=True)
    print("\n".join(summary_lines(rows)))
    md = out.with_suffix(".md")
    write_report(
        rows, md, "nice .venv/bin/python scripts/pick_failures.py " + " ".join(argv or sys.argv[1:])
    )
    print(f"report: {md}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
