"""Absolute joint targets against the delta-EE recipe (issue 13), in simulation.

The paper's robot takes absolute joint targets in 25-step chunks. Here, on one task and the same
demonstration seeds, the direct policy is trained three ways, everything else equal (the task's
delta-EE recipe: task-relative features, their change, input noise, z-scored actions,
``experiment=tiny_cpu``):

- ``delta_ee``: the task's default control mode (``pd_ee_delta_pos`` for PickCube), H = 8;
- ``joint_h25``: ``pd_joint_pos`` (the motion planner's own actions: 7 arm joint targets in rad
  and the gripper), ``action_interface=absolute_joint`` (rewards compare targets directly),
  the features plus the 7 arm joint angles (``<task>_joint``), H = 25 (the paper's chunk);
- ``joint_h8``: the same, H = 8, which separates the interface from the chunk length;
- ``joint_res_h25`` / ``joint_res_h8``: the same two with ``policy.action_reference=[0..6]``:
  the head predicts each chunk's arm targets as offsets from the joints at the chunk's first
  step and the policy adds them back (absolute targets at the interface, residuals inside);
- ``joint_res_rel_h8``: residual H = 8 with the delta-EE recipe's task-relative features only
  (no joint angles in the input: the reference alone says where the arm is);
- ``joint_res_ik_h8``: residual H = 8 with ``<task>_joint_ik``: the joint features plus the
  TCP -> cube and TCP -> goal offsets mapped into joint space through the arm's Jacobian
  (:func:`mpcot_rl.envs.tasks.pickcube_joint_offsets`; on StackCube the TCP -> red cube and
  TCP -> stacked-place offsets, :func:`mpcot_rl.envs.tasks.stackcube_joint_offsets`).
  Session 14 found the residual policy's failures in the last centimetres at the goal, where
  a Cartesian offset must become seven joint offsets through a pose-dependent map.
- ``joint_res_ik_h4``: the same with H = 4 (twice the queries). From H = 25 to H = 8 the
  residual policy gained 22 points (56 % -> 78 %, 3000 steps): does a shorter chunk still help?
- ``joint_res_ik_n03_h8``: ``joint_res_ik_h8`` with a third of the recipe's training-time input
  noise (``policy.input_noise=0.03`` on the standardised input, not 0.1). On the joint angles
  0.1 standard deviations is about 2-3 cm at the hand, the scale of the misses at the goal.
- ``joint_res_ik_ema_h8``: ``joint_res_ik_h8`` evaluated with a weight average
  (``optim.ema_decay=0.999``), as ManiSkill's diffusion-policy baseline evaluates its policies.
- ``joint_res_relik_h8``: ``joint_res_ik_h8`` without the joint angles in the input
  (``<task>_relative_ik``: the task-relative features and the joint-space offsets; StackCube
  only). On StackCube the angles are what the residual policy fails with (0-2 of 50 validation
  successes with them, 14-17 without, ``joint_res_rel_h8``); at 3000 steps this set solved
  22 of 200 against ``joint_res_rel_h8``'s 44 (session 32).
- ``joint_res_relyaw_h8``: ``joint_res_rel_h8`` plus the turn the gripper must still make to
  grasp the cube square-on (``<task>_relative_yaw``,
  :func:`mpcot_rl.envs.tasks.grasp_yaw`; StackCube only). The planner's joint demos turn the
  wrist by the cube's yaw before the grasp; the relative features hold positions only, and
  delta-EE's demos do not turn (``pd_ee_delta_pos`` holds the orientation). At 3000 steps:
  70 of 200 against ``joint_res_rel_h8``'s 44 (session 32).
- ``joint_res_ikyaw_ema_h8``: ``joint_res_ik_ema_h8`` plus the same turn
  (``pickcube_joint_ik_yaw``; PickCube only): PickCube's joint demos turn the wrist the same way.
  At 8000 steps: 269 of 300 against 267 (session 32; no difference).
- ``joint_res_relikyaw_h8``: ``joint_res_relyaw_h8`` plus the joint-space offsets
  (``stackcube_relative_ik_yaw``; StackCube only): with the turn, the angle-free policy grasps
  and then releases the cube centimetres off the green one. At 3000 steps: 33 and 80 of 100
  over two training seeds, against the turn alone's 35 and 35 (session 32).

Stages, each resumable: demos (motion planning, 100 successful episodes per control mode, the
same seeds), training (checkpoints chosen on validation seeds 5000+: ``eval.every``), evaluation
on seeds 10000-10099. Writes ``docs/results/absolute_joint.{csv,md}``.

Usage::

    nice .venv/bin/python scripts/absolute_joint.py                 # PickCube, seeds 0,1,2
    nice .venv/bin/python scripts/absolute_joint.py --task StackCube --demos 100
    nice .venv/bin/python scripts/absolute_joint.py --interfaces delta_ee,joint_res_h8 --steps 8000
    .venv/bin/python scripts/absolute_joint.py --quick              # a 2-minute smoke run
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from mpcot_rl.metrics import (
    atomic_write_text,
    episode_outcomes,
    mcnemar_text,
    read_records_csv,
    read_rows_csv,
    read_table_rows,
    table_cells,
    wilson_interval,
)

INTERFACES = (
    "delta_ee",
    "joint_h25",
    "joint_h8",
    "joint_res_h25",
    "joint_res_h8",
    "joint_res_rel_h8",
    "joint_res_ik_h8",
    "joint_res_ik_h4",
    "joint_res_ik_n03_h8",
    "joint_res_ik_ema_h8",
    "joint_res_relik_h8",
    "joint_res_relyaw_h8",
    "joint_res_ikyaw_ema_h8",
    "joint_res_relikyaw_h8",
)
PAIRS = (
    ("joint_res_ik_h8", "joint_res_h8"),
    ("joint_res_ik_h4", "joint_res_ik_h8"),
    ("joint_res_ik_n03_h8", "joint_res_ik_h8"),
    ("joint_res_ik_ema_h8", "joint_res_ik_h8"),
    ("joint_res_rel_h8", "joint_res_h8"),
    ("joint_res_relik_h8", "joint_res_rel_h8"),
    ("joint_res_relik_h8", "joint_res_ik_h8"),
    ("joint_res_relyaw_h8", "joint_res_rel_h8"),
    ("joint_res_ikyaw_ema_h8", "joint_res_ik_ema_h8"),
    ("joint_res_relikyaw_h8", "joint_res_relyaw_h8"),
)
"""Joint interfaces compared with each other on the same seeds (beside each against delta-EE):
the joint-space offsets against the same residual policy without them, each one-change
variant of the offsets policy against it, and the policies without the joint angles in the
input against the same ones with them."""
FEATURE_KINDS = {
    "rel": "relative",
    "ik": "joint_ik",
    "relik": "relative_ik",
    "relyaw": "relative_yaw",
    "ikyaw": "joint_ik_yaw",
    "relikyaw": "relative_ik_yaw",
}
"""An interface name's feature token -> the ``<task>_<suffix>`` feature set it trains on (no
token: ``<task>_joint``, the relative features and the joint angles)."""
DEFAULT_STEPS = 3000  # experiment=tiny_cpu's optim.steps
COLUMNS = (
    "task",
    "demos",
    "interface",
    "control_mode",
    "horizon",
    "train_seed",
    "chosen_step",
    "validation_successes",
    "episodes",
    "successes_once",
    "successes_at_end",
)


class Plan:
    def __init__(self, task: str, demos: int, quick: bool, steps: int = DEFAULT_STEPS) -> None:
        from mpcot_rl.envs import get_task
        from mpcot_rl.study import task_configs

        self.spec = get_task(task)
        self.task, self.demos, self.quick = self.spec.name, demos, quick
        self.steps = steps
        # Runs at a non-default training length live beside the default ones, never over them.
        self.tag = "" if steps == DEFAULT_STEPS else f"-steps{steps}"
        self.config = task_configs()[self.task]
        root = Path(os.environ.get("MPCOT_JOINT_OUT", "outputs/absolute_joint"))
        self.root = root / "quick" if quick else root
        self.data = Path("data/absolute_joint") / ("quick" if quick else "")
        self.val_every, self.val_episodes = (4, 2) if quick else (500, 50)
        self.episodes = 2 if quick else 100
        self.report_dir = self.root / "report" if quick else Path("docs/results")

    def control_mode(self, interface: str) -> str:
        return self.spec.default_control_mode if interface == "delta_ee" else "pd_joint_pos"

    def horizon(self, interface: str) -> int:
        return int(interface.rsplit("_h", 1)[1]) if "_h" in interface else 8

    def demo_dir(self, interface: str) -> Path:
        return self.data / f"{self.task}-{self.control_mode(interface)}"

    def run_dir(self, interface: str, seed: int) -> Path:
        return self.root / "runs" / f"{self.task}-{self.demos}-{interface}{self.tag}-s{seed}"

    def cell_dir(self, interface: str, seed: int) -> Path:
        return self.root / "cells" / f"{self.task}-{self.demos}-{interface}{self.tag}-s{seed}"

    @property
    def report_name(self) -> str:
        # PickCube's report keeps its first name; another task's never overwrites it
        task = "" if self.task == "PickCube" else f"_{self.task}"
        return "absolute_joint" + task + self.tag.replace("-", "_")

    def overrides(self, interface: str, seed: int) -> list[str]:
        out = [
            "experiment=tiny_cpu",
            f"task={self.config}",
            "model=direct",
            f"data.path={self.demo_dir(interface)}",
            f"data.max_episodes={self.demos}",
            f"seed={seed}",
            f"out_dir={self.run_dir(interface, seed)}",
            f"policy.horizon={self.horizon(interface)}",
            f"eval.every={self.val_every}",
            f"eval.episodes={self.val_episodes}",
        ]
        if interface != "delta_ee":
            parts = interface.split("_")
            suffix = next((FEATURE_KINDS[t] for t in parts if t in FEATURE_KINDS), "joint")
            features = f"{self.config}_{suffix}"
            out += [
                "task.control_mode=pd_joint_pos",
                "task.action_interface=absolute_joint",
                f"task.state_features={features}",
            ]
        if interface.startswith("joint_res"):
            out.append("policy.action_reference=[0,1,2,3,4,5,6]")  # qpos 0:7 lead the state
        if "_n03_" in interface:
            out.append("policy.input_noise=0.03")
        if "_ema_" in interface:
            out.append("optim.ema_decay=0.999")
        if self.steps != DEFAULT_STEPS:
            # The learning-rate decay follows the training length.
            out += [f"optim.steps={self.steps}", f"optim.decay_steps={self.steps}"]
        if self.quick:
            out += ["optim.steps=8", "optim.batch_size=4", "data.val_fraction=0"]
        return out


def stage_demos(p: Plan, interfaces: list[str]) -> None:
    """The demonstrations of the control modes ``interfaces`` need (each mode once)."""
    from mpcot_rl.collectors import generate_demos

    for mode in dict.fromkeys(p.control_mode(i) for i in interfaces):
        generate_demos(
            p.task,
            p.demos,
            p.data / f"{p.task}-{mode}",
            control_mode=mode,
            workers=2,
            progress=not p.quick,
        )


def stage_train(p: Plan, interface: str, seed: int) -> None:
    from mpcot_rl.training import load_config, train

    out = p.run_dir(interface, seed)
    if (out / "DONE").exists():
        return
    result = train(load_config(p.overrides(interface, seed)), show_progress=not p.quick)
    atomic_write_text(out / "DONE", json.dumps({"steps": result.steps}) + "\n")


def stage_eval(p: Plan, interface: str, seed: int) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint

    out = p.cell_dir(interface, seed)
    if (out / "summary.json").exists():
        return
    evaluate_checkpoint(
        p.run_dir(interface, seed) / "policy_best",
        episodes=p.episodes,
        workers=2,
        out_dir=out,
        latency=False,
        show_progress=not p.quick,
    )


def _line_key(line: str) -> tuple[str, int]:
    """(interface, train seed) of one per-seed Markdown row."""
    cells = table_cells(line)
    return cells[0], int(cells[3])


def _committed(
    p: Plan, seeds: list[int], on_disk: set[tuple[str, int]]
) -> tuple[list[dict], list[str]]:
    """The CSV rows and per-seed Markdown rows of ``p``'s report whose (interface, seed) is
    one of ``seeds`` and has no evaluation on this disk."""
    keep = {(i, s) for i in INTERFACES for s in seeds} - on_disk
    rows = [
        r
        for r in read_rows_csv(p.report_dir / f"{p.report_name}.csv")
        if (r["interface"], int(r["train_seed"])) in keep
    ]
    lines = read_table_rows(
        p.report_dir / f"{p.report_name}.md",
        lambda c: len(c) == 8 and c[3].isdigit() and (c[0], int(c[3])) in keep,
    )
    return rows, lines


EPISODE_COLUMNS = ("interface", "train_seed", "episode_seed", "success_once", "success_at_end")


def _committed_episodes(path: Path) -> dict[tuple[str, int], dict]:
    """Per-episode outcomes written by an earlier report (``<report>_episodes.csv``), so that
    paired tests reach runs that are no longer on this disk."""
    out: dict[tuple[str, int], dict] = {}
    if not path.exists():
        return out
    for r in sorted(read_rows_csv(path), key=lambda r: int(r["episode_seed"])):
        key = (r["interface"], int(r["train_seed"]))
        if key[0] not in INTERFACES:
            continue
        cell = out.setdefault(key, {c: [] for c in EPISODE_COLUMNS[2:]})
        for c in EPISODE_COLUMNS[2:]:
            cell[c].append(int(r[c]))
    return out


def report(p: Plan, seeds: list[int]) -> str:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    committed_csv = p.report_dir / f"{p.report_name}.csv"
    if committed_csv.exists():  # a run of some seeds keeps the committed rows of the others
        seeds = sorted(set(seeds) | {int(r["train_seed"]) for r in read_rows_csv(committed_csv)})
    rows, lines = [], []
    on_disk: set[tuple[str, int]] = set()  # (interface, seed) evaluated on this disk
    episodes_file = p.report_dir / f"{p.report_name}_episodes.csv"
    episodes = _committed_episodes(episodes_file)  # this disk's evaluations replace these
    for interface in INTERFACES:
        for seed in seeds:
            cell = p.cell_dir(interface, seed)
            if not (cell / "summary.json").exists():
                continue
            s = json.loads((cell / "summary.json").read_text())
            best_file = p.run_dir(interface, seed) / "policy_best" / "eval.json"
            best = json.loads(best_file.read_text())
            recs = episode_outcomes(read_records_csv(cell / "episodes.csv"))
            on_disk.add((interface, seed))
            episodes[interface, seed] = {
                "episode_seed": recs["episode_seeds"],
                "success_once": recs["episode_success_once"],
                "success_at_end": recs["episode_success_at_end"],
            }
            n = int(s["episodes"])
            once, end = round(s["success_once"] * n), round(s["success_at_end"] * n)
            row = dict(
                zip(
                    COLUMNS,
                    (
                        p.task,
                        p.demos,
                        interface,
                        s.get("control_mode", p.control_mode(interface)),
                        p.horizon(interface),
                        seed,
                        best["step"],
                        round(best["success_once"] * p.val_episodes),
                        n,
                        once,
                        end,
                    ),
                    strict=True,
                )
            )
            rows.append(row)
            lo, hi = wilson_interval(once, n)
            test = "-"
            ref = episodes.get(("delta_ee", seed))
            if (
                interface != "delta_ee"
                and ref is not None
                and ref["episode_seed"] == recs["episode_seeds"]
            ):
                test = mcnemar_text(ref["success_once"], recs["episode_success_once"])
            lines.append(
                f"| {interface} | {row['control_mode']} | {row['horizon']} | {seed} | "
                f"{row['chosen_step']} ({row['validation_successes']}/{p.val_episodes}) | "
                f"{once}/{n} ({100 * lo:.0f}-{100 * hi:.0f} %) | {end}/{n} | {test} |"
            )
    # the report's rows of runs that are not on this disk (an earlier session's machine) are
    # carried over as they stand, so that adding an interface does not drop the others
    old_rows, old_lines = _committed(p, seeds, on_disk)
    rows += old_rows
    lines += old_lines
    counts = {
        key: (sum(episodes[key]["success_once"]), len(episodes[key]["success_once"]))
        for key in on_disk
    }
    counts |= {
        (r["interface"], int(r["train_seed"])): (int(r["successes_once"]), int(r["episodes"]))
        for r in old_rows
    }
    order = {(i, s): n for n, (i, s) in enumerate((i, s) for i in INTERFACES for s in seeds)}
    rows.sort(key=lambda r: order[r["interface"], int(r["train_seed"])])
    lines.sort(key=lambda line: order[_line_key(line)])
    pooled = []
    for interface in INTERFACES:
        got = [counts[interface, s] for s in seeds if (interface, s) in counts]
        if not got:
            continue
        x, n = sum(k for k, _ in got), sum(m for _, m in got)
        lo, hi = wilson_interval(x, n)
        rates = [100 * k / m for k, m in got]
        spread = f"{min(rates):.0f}-{max(rates):.0f}"
        pooled.append(
            f"| {interface} | {len(got)} | {x}/{n} ({100 * x / n:.1f} % [{100 * lo:.1f}, "
            f"{100 * hi:.1f}]) | {spread} |"
        )
    p.report_dir.mkdir(parents=True, exist_ok=True)
    if rows:
        with open(p.report_dir / f"{p.report_name}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(COLUMNS))
            w.writeheader()
            w.writerows(rows)
    regen = "scripts/absolute_joint.py" + (" --quick" if p.quick else "")
    if seeds != [0, 1, 2]:
        regen += f" --seeds {','.join(map(str, seeds))}"
    if p.task != "PickCube":
        regen += f" --task {p.task}"
    present = [i for i in INTERFACES if any((i, s) in counts for s in seeds)]
    if present and present != list(INTERFACES):
        regen += f" --interfaces {','.join(present)}"
    if p.steps != DEFAULT_STEPS:
        regen += f" --steps {p.steps}"
    if episodes:
        ep_rows = [
            dict(zip(EPISODE_COLUMNS, (i, s, *values), strict=True))
            for (i, s) in sorted(episodes, key=lambda key: (INTERFACES.index(key[0]), key[1]))
            for values in zip(*(episodes[i, s][c] for c in EPISODE_COLUMNS[2:]), strict=True)
        ]
        with open(episodes_file, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(EPISODE_COLUMNS))
            w.writeheader()
            w.writerows(ep_rows)
    once_of = {key: cell["success_once"] for key, cell in episodes.items()}
    paired = []
    for a, b in PAIRS:
        both = [
            s
            for s in seeds
            if (a, s) in once_of
            and (b, s) in once_of
            and episodes[a, s]["episode_seed"] == episodes[b, s]["episode_seed"]  # same episodes
        ]
        if both:
            per_seed = "; ".join(
                f"seed {s}: {mcnemar_text(once_of[a, s], once_of[b, s])}" for s in both
            )
            pooled_ab = mcnemar_text(
                [x for s in both for x in once_of[a, s]], [x for s in both for x in once_of[b, s]]
            )
            paired.append(
                f"- {a} / {b} (only {a} / only {b} solved): {per_seed}; pooled {pooled_ab}"
            )
    md = [
        f"# Absolute joint targets vs the delta-EE recipe: {p.task} from {p.demos} demos"
        + (f", {p.steps} training steps" if p.steps != DEFAULT_STEPS else ""),
        "",
        f"Regenerate: `nice .venv/bin/python {regen}` (commit `{commit}`). Direct policy "
        "(`model=direct`, `experiment=tiny_cpu`), the task's recipe; `joint_*` adds the 7 arm "
        "joint angles to the features and trains on `pd_joint_pos` demos of the same seeds with "
        "`task.action_interface=absolute_joint`; `joint_res_*` predicts the arm targets relative "
        "to the chunk's first joint angles (`policy.action_reference=[0,...,6]`). Checkpoint "
        "chosen on "
        f"{p.val_episodes} validation seeds every {p.val_every} steps; {p.episodes} evaluation "
        "seeds (10000+). Test: episodes only delta-EE / only this interface solved, exact "
        "McNemar p, same seeds. Each interface is described in the script's docstring; "
        f"per-episode outcomes of every evaluated cell are in `{p.report_name}_episodes.csv`.",
        "",
        "| interface | control mode | H | train seed | chosen step (validation) | "
        "success_once (95 % CI) | success_at_end | vs delta_ee |",
        "|---|---|---|---|---|---|---|---|",
        *lines,
        "",
        "| interface | seeds | pooled success_once | per-seed range % |",
        "|---|---|---|---|",
        *pooled,
        "",
    ]
    if paired:
        md += ["Paired tests between joint interfaces (same evaluation seeds, exact McNemar):", ""]
        md += [*paired, ""]
    text = "\n".join(md)
    atomic_write_text(p.report_dir / f"{p.report_name}.md", text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="PickCube")
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--interfaces", default=",".join(INTERFACES))
    ap.add_argument(
        "--steps",
        type=int,
        default=DEFAULT_STEPS,
        help="training steps per run (and its learning-rate decay); runs and report of a "
        "non-default length get their own names (absolute_joint_steps<N>; another task than "
        "PickCube: absolute_joint_<task>...)",
    )
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="smoke run: 2 demos, 8 steps")
    args = ap.parse_args(argv)
    demos = 2 if args.quick else args.demos
    if args.steps < 1:
        raise SystemExit(f"--steps: {args.steps} is not a positive number of training steps")
    p = Plan(args.task, demos, args.quick, args.steps)
    seeds = [int(s) for s in args.seeds.split(",") if s]
    interfaces = [i for i in args.interfaces.split(",") if i]
    for i in interfaces:
        if i not in INTERFACES:
            raise SystemExit(f"--interfaces: {i!r} is not one of {INTERFACES}")
    if not args.report_only:
        stage_demos(p, interfaces)
        for seed in seeds:
            for interface in interfaces:
                stage_train(p, interface, seed)
                stage_eval(p, interface, seed)
    print(report(p, seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
