"""Bimanual policies (issue 13): two-arm tasks from scripted demos, 2 x (7 + 1)-D absolute joints.

Stages, each resumable (a finished stage is skipped), per task (``--task``):

1. ``demos``: 100 demos of the scripted pair (:mod:`mpcot_rl.collectors.bimanual_expert`;
   TwoRobotPickCube: the left arm pushes the cube over the midline, the right arm picks it up and
   brings it to the goal; TwoRobotStackCube: the left arm lifts the blue cube, the right arm
   pushes the green one onto the target, the left arm stacks the blue cube on it), recorded as
   ``pd_joint_pos`` absolute joint targets (``mpcot demos --task TASK``);
2. ``train``: a direct policy (``model=direct``, ``experiment=tiny_cpu``) per training seed with
   each arm's chunk relative to its own joints at the chunk's start
   (``policy.action_reference=[0..6, -1, 18..24, -1]``: qpos of the left arm lead the state, the
   right arm's follow both arms' 9 + 9; the grippers absolute), the checkpoint chosen every
   ``--val-every`` steps on validation seeds 5000+;
3. ``eval``: the chosen checkpoint on evaluation seeds 10000+.

Writes ``docs/results/bimanual.{csv,md}`` (every task's rows).

Usage::

    nice .venv/bin/python scripts/bimanual.py                     # TwoRobotPickCube, seeds 0, 1
    nice .venv/bin/python scripts/bimanual.py --task TwoRobotStackCube
    .venv/bin/python scripts/bimanual.py --report-only
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from mpcot_rl.metrics import (
    atomic_write_text,
    plot_success_bars,
    read_rows_csv,
    wilson_interval,
    write_rows_csv,
)

TASKS = ("TwoRobotPickCube", "TwoRobotStackCube")
COLUMNS = (
    "task",
    "demos",
    "control_mode",
    "variant",
    "steps",
    "train_seed",
    "chosen_step",
    "val_successes",
    "val_episodes",
    "K",
    "M",
    "episodes",
    "successes_once",
    "successes_at_end",
)
REFERENCE = "[0,1,2,3,4,5,6,-1,18,19,20,21,22,23,24,-1]"
"""Each arm's joints at the chunk's start (state indices) for its 7 targets; grippers absolute."""
LEGACY_STEPS = 5000
"""The training length of rows written before the CSV had a ``steps`` column (session 30)."""
ROOT = Path(os.environ.get("MPCOT_BIMANUAL_OUT", "outputs/bimanual"))
DATA = Path(os.environ.get("MPCOT_BIMANUAL_DATA", "data/bimanual"))


class Plan:
    """Where everything goes and how it is trained (``quick``: a smoke run in its own folders)."""

    def __init__(
        self,
        *,
        task: str = "TwoRobotPickCube",
        demos: int,
        steps: int,
        val_every: int,
        val_episodes: int,
        episodes: int,
        quick: bool = False,
    ) -> None:
        self.task, self.config = task, task.lower()
        self.demos, self.steps, self.quick = demos, steps, quick
        self.val_every, self.val_episodes, self.episodes = val_every, val_episodes, episodes
        self.root = ROOT / "quick" if quick else ROOT
        self.data = DATA / "quick" if quick else DATA
        self.report_dir = self.root / "report" if quick else Path("docs/results")

    @property
    def demo_dir(self) -> Path:
        return self.data / self.task

    def run_name(self, seed: int, steps: int | None = None) -> str:
        return f"{self.task}-{self.demos}-joint_res-steps{steps or self.steps}-s{seed}"

    def run_dir(self, seed: int) -> Path:
        return self.root / "runs" / self.run_name(seed)

    def demos_file(self, seed: int, steps: int | None = None) -> Path:
        """What the run trained on (the recording's counts), committed beside the report: two
        recordings of the same seeds differ (two-worker recording is not bit-reproducible)."""
        return self.report_dir / "bimanual_demos" / f"{self.run_name(seed, steps)}.json"

    def phases_file(self, seed: int, steps: int | None = None) -> Path:
        """Phase counts live beside the report (committed), not with the runs."""
        return self.report_dir / "bimanual_phases" / f"{self.run_name(seed, steps)}.json"

    def cell_dir(self, seed: int) -> Path:
        from mpcot_rl.metrics import cell_dir

        return cell_dir(self.root / "cells", self.run_dir(seed).name, (0, 1))

    def overrides(self, seed: int) -> list[str]:
        out = [
            "experiment=tiny_cpu",
            f"task={self.config}",
            "model=direct",
            f"data.path={self.demo_dir}",
            f"data.max_episodes={self.demos}",
            f"seed={seed}",
            f"out_dir={self.run_dir(seed)}",
            f"policy.action_reference={REFERENCE}",
            "loss.evaluator=none",  # no progress family for two arms; a direct policy needs none
            f"optim.steps={self.steps}",
            f"optim.decay_steps={self.steps}",
            f"eval.every={self.val_every}",
            f"eval.episodes={self.val_episodes}",
        ]
        if self.quick:
            out += ["optim.steps=8", "optim.batch_size=4", "data.val_fraction=0"]
        return out


def stage_demos(p: Plan) -> None:
    from mpcot_rl.collectors import generate_demos

    generate_demos(p.task, p.demos, p.demo_dir, workers=2, progress=not p.quick)


def stage_train(p: Plan, seed: int) -> None:
    from mpcot_rl.training import load_config, train

    out = p.run_dir(seed)
    if (out / "DONE").exists():
        return
    result = train(load_config(p.overrides(seed)), show_progress=not p.quick)
    meta = json.loads((p.demo_dir / "metadata.json").read_text())
    recording = {k: meta.get(k) for k in ("counts", "episode_length")}
    p.demos_file(seed).parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(p.demos_file(seed), json.dumps(recording, indent=2) + "\n")
    atomic_write_text(out / "DONE", json.dumps({"steps": result.steps}) + "\n")


def stage_eval(p: Plan, seed: int) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint

    out = p.cell_dir(seed)
    if (out / "summary.json").exists():
        return
    evaluate_checkpoint(
        p.run_dir(seed) / "policy_best",
        episodes=p.episodes,
        workers=2,
        out_dir=out,
        latency=False,
        show_progress=not p.quick,
    )


PHASES = {
    "TwoRobotPickCube": (
        "never pushed over",
        "pushed over, never lifted",
        "lifted, not at the goal",
        "at the goal, not solved",
        "solved",
    ),
    "TwoRobotStackCube": (
        "blue cube never lifted",
        "green cube never on the target",
        "not stacked",
        "stacked, not solved",
        "solved",
    ),
}
"""Where an episode stopped, in the order the scripted pair goes (read from privileged poses)."""


STATE_SLICES = {
    "TwoRobotPickCube": {"cube": slice(50, 53), "cube_to_goal": slice(63, 66)},
    "TwoRobotStackCube": {"target": slice(50, 53), "blue": slice(53, 56), "green": slice(60, 63)},
}
"""Where the phase reader finds positions in ManiSkill's flat state (both arms' qpos and qvel,
9 + 9 each, lead; then the task's extras in ManiSkill's order)."""


def phase_of(task: str, state: np.ndarray, success_once: bool) -> str:
    """The furthest phase an episode reached, from its raw ManiSkill states ``[T, D]``.

    TwoRobotPickCube: the cube over the midline (y >= 0), lifted (centre above 4 cm), within
    2.5 cm of the goal. TwoRobotStackCube: the blue cube lifted, the green cube within 6 cm of
    the target's centre in xy, the blue cube on the green one (ManiSkill's test: 3.3 cm in xy,
    4 cm +- 5 mm above).

    Example:
        >>> import numpy as np
        >>> s = np.zeros((3, 66)); s[:, 52] = 0.02; s[:, 51] = 0.15; s[:, 65] = 0.2
        >>> phase_of("TwoRobotPickCube", s, False)
        'pushed over, never lifted'
    """
    names, at = PHASES[task], STATE_SLICES[task]
    if success_once:
        return names[4]
    if task == "TwoRobotPickCube":
        cube, to_goal = state[:, at["cube"]], state[:, at["cube_to_goal"]]
        if not (cube[:, 1] >= 0.0).any():
            return names[0]
        if not (cube[:, 2] > 0.04).any():
            return names[1]
        return names[3] if (np.linalg.norm(to_goal, axis=1) <= 0.025).any() else names[2]
    blue, green, target = state[:, at["blue"]], state[:, at["green"]], state[:, at["target"]]
    if not (blue[:, 2] > 0.04).any():
        return names[0]
    if not (np.linalg.norm(green[:, :2] - target[:, :2], axis=1) < 0.06).any():
        return names[1]
    offset = blue - green
    stacked = (np.linalg.norm(offset[:, :2], axis=1) <= 0.033) & (
        np.abs(offset[:, 2] - 0.04) <= 0.005
    )
    return names[3] if stacked.any() else names[2]


def stage_phases(p: Plan, seed: int, episodes: int) -> dict:
    """Phase counts of the chosen checkpoint on ``episodes`` validation seeds (cached)."""
    from mpcot_rl.evaluation import checkpoint_trajectories
    from mpcot_rl.seeds import VALIDATION_SEED_START

    out = p.phases_file(seed)
    if out.exists():
        return json.loads(out.read_text())
    seeds = [VALIDATION_SEED_START + i for i in range(episodes)]
    records, trajs = checkpoint_trajectories(p.run_dir(seed) / "policy_best", (0, 1), seeds)
    counts = dict.fromkeys(PHASES[p.task], 0)
    for r in records:
        state = trajs[r.seed]["observation", "state"].numpy()
        counts[phase_of(p.task, state, bool(r.success_once))] += 1
    result = {"episodes": len(records), "counts": counts}
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    return result


DESCRIPTION = {
    "TwoRobotPickCube": "the left arm pushes the cube over the midline, the right arm picks it up "
    "and brings it to the goal",
    "TwoRobotStackCube": "the left arm lifts the blue cube, the right arm pushes the green cube "
    "onto the target at half speed, the left arm sets the blue cube on it and lets go",
}


def _row(p: Plan, seed: int) -> dict | None:
    """The CSV row of ``p``'s task and ``seed`` if its evaluation is on disk."""
    cell = p.cell_dir(seed)
    if not (cell / "summary.json").exists():
        return None
    s = json.loads((cell / "summary.json").read_text())
    best = json.loads((p.run_dir(seed) / "policy_best" / "eval.json").read_text())
    n = int(s["episodes"])
    values = (
        p.task,
        p.demos,
        s.get("control_mode", "pd_joint_pos"),
        "direct",
        p.steps,
        seed,
        best["step"],
        round(best["success_once"] * best["episodes"]),
        best["episodes"],
        0,
        1,
        n,
        round(s["success_once"] * n),
        round(s["success_at_end"] * n),
    )
    return dict(zip(COLUMNS, values, strict=True))


def _task_section(p: Plan, rows: list[dict]) -> list[str]:
    lines = []
    for r in rows:
        n, once = int(r["episodes"]), int(r["successes_once"])
        lo, hi = wilson_interval(once, n)
        lines.append(
            f"| {r['steps']} | {r['train_seed']} | {r['chosen_step']} "
            f"({r['val_successes']}/{r['val_episodes']}) | {once}/{n} "
            f"({100 * lo:.0f}-{100 * hi:.0f} %) | {r['successes_at_end']}/{n} |"
        )
    pooled = []
    for steps in sorted({int(r["steps"]) for r in rows}):
        group = [r for r in rows if int(r["steps"]) == steps]
        n = sum(int(r["episodes"]) for r in group)
        once = sum(int(r["successes_once"]) for r in group)
        end = sum(int(r["successes_at_end"]) for r in group)
        lo, hi = wilson_interval(once, n)
        rates = [100 * int(r["successes_once"]) / int(r["episodes"]) for r in group]
        pooled.append(
            f"- {steps} steps, pooled over {len(group)} training seed(s): success_once "
            f"{once}/{n} ({100 * once / n:.1f} % [{100 * lo:.1f}, {100 * hi:.1f}]; per seed "
            f"{min(rates):.0f}-{max(rates):.0f} %), success_at_end {end}/{n}."
        )
    out = [f"## {p.task}", "", f"Scripted pair: {DESCRIPTION[p.task]}.", ""]
    # the recording each run trained on, grouped (rows without a record: the one on this disk)
    meta_file = p.demo_dir / "metadata.json"
    on_disk = json.loads(meta_file.read_text()) if meta_file.exists() else {}
    recordings: dict[str, list[str]] = {}
    for r in rows:
        f = p.demos_file(int(r["train_seed"]), int(r["steps"]))
        meta = json.loads(f.read_text()) if f.exists() else on_disk
        counts, length = meta.get("counts") or {}, meta.get("episode_length") or {}
        if counts:
            line = (
                f"{counts.get('stored')} stored of {counts.get('attempted')} seeds tried "
                f"(dropped: {counts.get('dropped_by_reason')}), {length.get('mean', 0):.1f} steps "
                f"on average ({length.get('min')}-{length.get('max')}; the task's episode: 100)"
            )
            recordings.setdefault(line, []).append(f"{r['steps']} steps seed {r['train_seed']}")
    for line, runs in recordings.items():
        which = f" (the runs {', '.join(runs)})" if len(recordings) > 1 else ""
        out += [f"Demos{which}: {line}.", ""]
    phase_lines = []
    for r in rows:
        f = p.phases_file(int(r["train_seed"]), int(r["steps"]))
        if f.exists():
            ph = json.loads(f.read_text())
            shown = "; ".join(f"{k}: {v}" for k, v in ph["counts"].items())
            phase_lines.append(
                f"- {r['steps']} steps, seed {r['train_seed']}, the chosen checkpoint on "
                f"{ph['episodes']} validation seeds: {shown}."
            )
    if phase_lines:
        phase_lines = ["Where the policy's episodes stop (`--phases`):", "", *phase_lines, ""]
    return [
        *out,
        "| training steps | train seed | chosen step (validation) | success_once (95 % CI) "
        "| success_at_end |",
        "|---|---|---|---|---|",
        *lines,
        "",
        *pooled,
        "",
        *phase_lines,
    ]


def report(plans: list[Plan], seeds: list[int]) -> str:
    """Rows of every evaluated (task, seed) on disk, plus committed rows of those not on disk."""
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    p0 = plans[0]
    csv_path = p0.report_dir / "bimanual.csv"
    rows: dict[tuple[str, int, int], dict] = {}
    if csv_path.exists():
        for r in read_rows_csv(csv_path):
            r["steps"] = r.get("steps") or LEGACY_STEPS
            rows[r["task"], int(r["steps"]), int(r["train_seed"])] = r
    for p in plans:
        for seed in seeds:
            row = _row(p, seed)
            if row is not None:
                rows[p.task, p.steps, seed] = row
    md = [
        f"# Bimanual: two-arm tasks from {p0.demos} scripted demos, 2 x (7 + 1)-D absolute joints",
        "",
        "Regenerate: `nice .venv/bin/python scripts/bimanual.py --task TASK --steps N` "
        f"(report at commit `{commit}`). Demos: the scripted pairs of "
        "`mpcot_rl.collectors.bimanual_expert` (the two arms' top-down reaches do not meet on "
        "the table, so a cube cannot change hands: it is pushed across), recorded as "
        "`pd_joint_pos` targets. Policy: `model=direct`, `experiment=tiny_cpu`, the raw "
        "ManiSkill state (both arms' qpos and qvel, both TCP poses, the cubes' poses and the "
        "task's offsets) with the task recipe's history and input noise, each arm's 7 joint "
        "targets relative to its own joints at the chunk's start "
        f"(`policy.action_reference={REFERENCE}`), chunks of 8. Trained for the steps in the "
        f"table (`--steps`), the checkpoint chosen every {p0.val_every} on "
        f"{p0.val_episodes} validation seeds (5000+); "
        f"{p0.episodes} evaluation seeds (10000+), the same for every training seed.",
        "",
    ]
    ordered = []
    for p in plans:
        task_rows = [rows[k] for k in sorted(rows) if k[0] == p.task]
        if task_rows:
            md += _task_section(p, task_rows)
            ordered += task_rows
    p0.report_dir.mkdir(parents=True, exist_ok=True)
    if ordered:
        write_rows_csv(csv_path, ordered, COLUMNS)
        trials = {int(r["episodes"]) for r in ordered}
        if len(trials) == 1:  # one bar per (task, training seed), 95 % Wilson intervals
            plot_success_bars(
                p0.report_dir / "bimanual.png",
                [f"{r['task']} {r['steps']} steps seed {r['train_seed']}" for r in ordered],
                [int(r["successes_once"]) for r in ordered],
                trials.pop(),
                title="Two-arm tasks, absolute joint targets, 100 scripted demos",
                xlabel="success_once on evaluation seeds 10000+ (95 % Wilson interval)",
            )
            md += ["![bimanual success](bimanual.png)", ""]
    text = "\n".join(md)
    atomic_write_text(p0.report_dir / "bimanual.md", text)
    return text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="TwoRobotPickCube", choices=TASKS)
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--demos", type=int, default=100)
    ap.add_argument("--steps", type=int, default=5000)
    ap.add_argument("--val-every", type=int, default=1000)
    ap.add_argument("--val-episodes", type=int, default=30)
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument(
        "--phases",
        type=int,
        default=0,
        help="also read where the chosen checkpoints' episodes stop on N validation seeds",
    )
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true", help="smoke run: 3 demos, 8 steps, 2 episodes")
    args = ap.parse_args(argv)
    for name in ("demos", "steps", "val_every", "val_episodes", "episodes"):
        if getattr(args, name) < 1:
            raise SystemExit(f"--{name.replace('_', '-')}: {getattr(args, name)} must be 1 or more")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s]
    except ValueError:
        raise SystemExit(
            f"--seeds: {args.seeds!r} is not a comma-separated list of integers"
        ) from None
    if args.quick:
        args.demos, args.steps, args.val_every, args.val_episodes, args.episodes = 3, 8, 4, 1, 2
    settings = dict(
        demos=args.demos,
        steps=args.steps,
        val_every=args.val_every,
        val_episodes=args.val_episodes,
        episodes=args.episodes,
        quick=args.quick,
    )
    p = Plan(task=args.task, **settings)
    if not args.report_only:
        stage_demos(p)
        for seed in seeds:
            stage_train(p, seed)
            stage_eval(p, seed)
            if args.phases:
                stage_phases(p, seed, args.phases)
    # the report covers every task's cells on disk with these settings, and committed rows
    print(report([Plan(task=t, **settings) for t in TASKS], seeds))
    return 0


if __name__ == "__main__":
    sys.exit(main())
