"""A direct baseline for the headroom tasks of issue 9, chosen on validation seeds only.

The issue's headroom tasks (LiftPegUpright, PullCubeTool, PegInsertionSide, ...) had no recipe:
MPCoT can only improve on a direct policy that does something. This script trains the direct
policy (``model=direct``, ``experiment=tiny_cpu``) from 100 motion-planned demonstrations of
each task with each candidate recipe, evaluates it every ``--every`` steps on validation seeds
(5000+, closed loop, ``eval.every``) and keeps the best checkpoint (``policy_best``). Nothing
here touches the evaluation seeds (10000+): the chosen recipe is what the comparison of direct
and MPCoT then uses.

Every candidate uses the change since the previous step, input noise 0.1 (unless it says
otherwise) and z-scored actions (StackCube's recipe); they differ in the state they read, the
action head and the width:

- ``l1``: the raw ManiSkill state, the regression head (``policy.head=l1``);
- ``flow``: the raw state, the rectified-flow head (``policy.head=flow``, DESIGN.md point 5);
- ``flow_wide``: the raw state, the flow head at twice the width (``policy.dim=256``, 512-wide
  MLPs);
- ``l1_relative``, ``flow_relative``: ``l1`` and ``flow`` on the task's task-relative feature
  set (its first ``feature_sets`` entry, e.g. ``peginsertion_relative``: TCP -> peg -> hole
  differences, orientations and sizes; session 26, after the raw state's 0 / 30 on
  PegInsertionSide);
- ``l1_hole``, ``flow_hole`` (PegInsertionSide only): ``peginsertion_hole``, the relative set
  plus the peg head, the peg's axis and the TCP in the hole's frame (derived features): from
  ``l1_relative`` the policy reached the hole's mouth and stopped there, off its axis;
- ``l1_hole_noise0``, ``l1_hole_noise002``: ``l1_hole`` with input noise 0 and 0.02 instead of
  0.1. The noise is in standard deviations of each feature over the demos; the peg head's
  position in the hole's frame has a standard deviation of 4-15 cm per axis over the 100
  demos, so 0.1 is 0.4-1.5 cm of noise against the hole's 3 mm clearance (PickCube's goal
  tolerance is 2.5 cm).
- ``l1_hole_dagger``: ``l1_hole_noise0`` with the insertion expert's corrections added
  (``data.extra_paths``: ``scripts/peg_corrector.py collect`` on ``l1_hole_noise0``'s best
  checkpoint, 100 training-range seeds, which gave 53 successful expert segments: the first
  50 are used, ``data.extra_max_episodes=50``; every batch holds a share of each set by step
  count);
- ``l1_hole_dagger2``: ``l1_hole_dagger`` with a second round of corrections added (DAgger's
  aggregation: ``collect`` on ``l1_hole_dagger``'s best checkpoint, rollout seeds 1100-1199;
  the first 50 segments of each round);
- ``l1_hole_noise0_ema``, ``l1_hole_dagger_ema``: ``l1_hole_noise0`` and ``l1_hole_dagger``
  evaluated and exported as an exponential moving average of their weights
  (``optim.ema_decay=0.999``, PyTorch's ``AveragedModel``; ManiSkill's diffusion-policy
  baseline, the 0.38, evaluates such an average; session 28, after the validation curves of
  the others were seen to swing by 3-6 of 30 between neighbouring checkpoints);
- ``l1_hole_long``: ``l1_hole_noise0`` trained for 30000 steps (learning-rate decay over the
  same length), validated every 5000 (session 27: the 6000-step runs are cheap to train, 60
  steps/s, and ManiSkill's diffusion-policy baseline trains far longer than 6000 steps).

The progress reward plays no part (direct policies have no paths to score). Demonstrations come
from ``mpcot demos`` (``data/headroom/<task>``, generated here when missing). Resumable: a run
with a ``DONE`` file is skipped, an interrupted run resumes from its checkpoint.

Writes ``docs/results/headroom_recipes.{csv,md}``: per task and candidate the validation curve,
the best step and its success with a Wilson interval.

Usage::

    nice .venv/bin/python scripts/headroom_recipes.py                 # ~15 min per task
    nice .venv/bin/python scripts/headroom_recipes.py --tasks LiftPegUpright --candidates flow
    nice .venv/bin/python scripts/headroom_recipes.py --tasks PegInsertionSide \
        --candidates l1_relative,flow_relative,l1_hole,flow_hole,l1_hole_noise0,l1_hole_noise002
    .venv/bin/python scripts/headroom_recipes.py --report-only
    .venv/bin/python scripts/headroom_recipes.py --quick              # a 2-minute smoke run
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import subprocess
import sys
from pathlib import Path

from mpcot_rl.envs.tasks import get_task
from mpcot_rl.metrics import atomic_write_text, read_rows_csv, read_table_rows, wilson_interval
from mpcot_rl.study import Setting, Study, StudyPlan
from mpcot_rl.training import read_scalar_log

TASKS = ("LiftPegUpright", "PullCubeTool", "PegInsertionSide")
COMMON = (
    "policy.state_history=true",
    "policy.normalization=mean_std",
)
INPUT_NOISE = 0.1
"""The training-time input noise (std on the standardised input) unless a candidate sets its
own ``policy.input_noise``."""
INPUT_NOISE_OVERRIDE = f"policy.input_noise={INPUT_NOISE}"
PEG_DAGGER = "data/peg_dagger/PegInsertionSide"
"""``scripts/peg_corrector.py collect``'s intervention data (``l1_hole_dagger``)."""
PEG_DAGGER2 = "data/peg_dagger2/PegInsertionSide"
"""The second round's intervention data (``l1_hole_dagger2``): ``collect`` on
``l1_hole_dagger``'s best checkpoint (training seed 0), rollout seeds 1100-1199."""
EMA_DECAY = 0.999
"""``_ema`` candidates: the decay of the weight average that is evaluated and exported
(``optim.ema_decay``; a window of about 1000 of the 6000 steps)."""
CANDIDATES: dict[str, tuple[str, ...]] = {
    "l1": ("policy.head=l1",),
    "flow": ("policy.head=flow",),
    "flow_wide": (
        "policy.head=flow",
        "policy.dim=256",
        "policy.backbone_hidden=512",
        "policy.head_hidden=512",
    ),
    "l1_relative": ("policy.head=l1",),
    "flow_relative": ("policy.head=flow",),
    "l1_hole": ("policy.head=l1", "policy.state_features=peginsertion_hole"),
    "flow_hole": ("policy.head=flow", "policy.state_features=peginsertion_hole"),
    "l1_hole_noise0": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
    ),
    "l1_hole_noise002": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.02",
    ),
    "l1_hole_dagger": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
        f"data.extra_paths=[{PEG_DAGGER}]",
        "data.extra_max_episodes=50",
    ),
    "l1_hole_dagger2": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
        f"data.extra_paths=[{PEG_DAGGER},{PEG_DAGGER2}]",
        "data.extra_max_episodes=50",
    ),
    "l1_hole_noise0_ema": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
        f"optim.ema_decay={EMA_DECAY}",
    ),
    "l1_hole_dagger_ema": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
        f"data.extra_paths=[{PEG_DAGGER}]",
        "data.extra_max_episodes=50",
        f"optim.ema_decay={EMA_DECAY}",
    ),
    "l1_hole_long": (
        "policy.head=l1",
        "policy.state_features=peginsertion_hole",
        "policy.input_noise=0.0",
        "optim.steps=30000",
        "optim.decay_steps=30000",
        "checkpoint.every=5000",
        "eval.every=5000",
    ),
}
"""Recipe candidates (beside ``COMMON``); the first two run by default. A ``_relative``
candidate also reads the task's task-relative feature set (:func:`relative_features`)."""
DEFAULT_CANDIDATES = ("l1", "flow")
STEPS, EVERY, VAL_EPISODES, DEMOS = 6000, 1000, 30, 100
COLUMNS = ("task", "candidate", "step", "val_episodes", "val_successes")


class Plan:
    def __init__(self, args: argparse.Namespace) -> None:
        self.quick = args.quick
        root = Path(os.environ.get("MPCOT_HEADROOM_OUT", "outputs/headroom"))
        self.work = root / "quick" if self.quick else root
        self.data = Path(os.environ.get("MPCOT_HEADROOM_DATA", "data/headroom"))
        if self.quick:
            self.data = self.data / "quick"
        self.tasks = [t.strip() for t in args.tasks.split(",") if t.strip()]
        self.candidates = [c.strip() for c in args.candidates.split(",") if c.strip()]
        for c in self.candidates:
            if c not in CANDIDATES:
                raise SystemExit(f"unknown candidate {c!r}; choose from {sorted(CANDIDATES)}")
        self.train_seeds = parse_seeds(args.train_seeds)
        self.demos = 4 if self.quick else DEMOS
        self.steps, self.every = (20, 10) if self.quick else (args.steps, args.every)
        self.val_episodes = 2 if self.quick else args.val_episodes
        self.report_dir = self.work / "report" if self.quick else Path("docs/results")
        plan = StudyPlan.default()
        plan.settings = [Setting(t, self.demos) for t in self.tasks]
        plan.demos_total = self.demos
        plan.work_dir, plan.data_dir = self.work, self.data
        self.study = Study(plan, show_progress=not self.quick)

    def setting(self, task: str) -> Setting:
        return Setting(task, self.demos)

    def run_dir(self, task: str, candidate: str, seed: int = 0) -> Path:
        return self.study.run_dir(self.setting(task), "direct", seed, design=candidate)


def parse_seeds(text: str) -> list[int]:
    """``--train-seeds``: comma-separated non-negative integers.

    Examples:
        >>> parse_seeds("0,1, 2")
        [0, 1, 2]
        >>> parse_seeds("0,-1")
        Traceback (most recent call last):
        ...
        SystemExit: --train-seeds takes non-negative integers such as 0,1,2, got '0,-1'
    """
    try:
        seeds = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        seeds = []
    if not seeds or min(seeds) < 0:
        raise SystemExit(f"--train-seeds takes non-negative integers such as 0,1,2, got {text!r}")
    return list(dict.fromkeys(seeds))


def relative_features(task: str) -> str:
    """The name of ``task``'s task-relative feature set (its first ``feature_sets`` entry).

    Raises:
        SystemExit: for a task that declares none.
    """
    sets = get_task(task).feature_sets
    if not sets:
        raise SystemExit(f"{task} has no task-relative feature set; use a raw-state candidate")
    return sets[0].name


def overrides(p: Plan, candidate: str, task: str) -> list[str]:
    features = (
        [f"policy.state_features={relative_features(task)}"]
        if candidate.endswith("_relative")
        else []
    )
    own = CANDIDATES[candidate]
    noise = [] if any(o.startswith("policy.input_noise=") for o in own) else [INPUT_NOISE_OVERRIDE]
    schedule = [
        f"optim.steps={p.steps}",
        f"optim.decay_steps={p.steps}",
        f"checkpoint.every={p.every}",
        f"eval.every={p.every}",
    ]

    # a candidate's own schedule (``l1_hole_long``) replaces the default one, but not a smoke
    # run's
    def key(option: str) -> str:
        return option.split("=", 1)[0]

    if p.quick:
        taken = set(map(key, schedule))
        own = tuple(o for o in own if key(o) not in taken)
    else:
        taken = set(map(key, own))
        schedule = [o for o in schedule if key(o) not in taken]
    return [
        *COMMON,
        *noise,
        *own,
        *features,
        "loss.evaluator=none",
        *schedule,
        f"eval.episodes={p.val_episodes}",
        "eval.budget=[0,1]",
    ]


def train_all(p: Plan) -> None:
    p.study.ensure_demos()
    for task in p.tasks:
        for cand in p.candidates:
            for seed in p.train_seeds:
                print(f"== {task} / {cand} / training seed {seed}", flush=True)
                p.study.train(
                    p.setting(task), "direct", seed, overrides(p, cand, task), design=cand
                )


def _committed(report_dir: Path, on_disk: set[tuple[str, str]]) -> tuple[list[dict], list[str]]:
    """The CSV rows and Markdown table rows of the report in ``report_dir`` whose (task,
    candidate) has no run on this disk."""
    rows = [
        r
        for r in read_rows_csv(report_dir / "headroom_recipes.csv")
        if (r["task"], r["candidate"]) not in on_disk
    ]
    lines = read_table_rows(
        report_dir / "headroom_recipes.md",
        lambda c: len(c) >= 2 and c[1] in CANDIDATES and (c[0], c[1]) not in on_disk,
    )
    return rows, lines


def report(p: Plan) -> Path:
    commit = subprocess.run(
        ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()
    rows, lines = [], []
    # every task and candidate on disk, not only this call's; the report's rows of runs that
    # are not on this disk (an earlier session's machine) are carried over as they stand
    curves = {
        (task, cand): points
        for task in dict.fromkeys([*TASKS, *p.tasks])
        for cand in CANDIDATES
        if (points := read_scalar_log(p.run_dir(task, cand), "eval/success_once"))
    }
    old_rows, old_lines = _committed(p.report_dir, set(curves))
    rows += old_rows
    lines += old_lines
    for (task, cand), points in curves.items():
        run = p.run_dir(task, cand)
        n = p.val_episodes
        for step, v in points:
            rows.append(dict(zip(COLUMNS, (task, cand, step, n, round(v * n)), strict=True)))
        best_file = run / "policy_best" / "eval.json"
        best = json.loads(best_file.read_text()) if best_file.exists() else None
        done = (run / "DONE").exists()
        seconds = (
            f"{json.loads((run / 'DONE').read_text())['seconds']:.0f}" if done else "not finished"
        )
        if best is not None:
            k = round(best["success_once"] * best["episodes"])
            lo, hi = wilson_interval(k, best["episodes"])
            chosen = f"{best['step']}: {k}/{best['episodes']} [{lo:.2f}, {hi:.2f}]"
        else:
            chosen = "-"
        lines.append(
            f"| {task} | {cand} | "
            + ", ".join(f"{s}: {round(v * n)}" for s, v in points)
            + f" | {chosen} | {seconds} |"
        )
    p.report_dir.mkdir(parents=True, exist_ok=True)
    with open(p.report_dir / "headroom_recipes.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(rows)
    regen = "scripts/headroom_recipes.py" + (" --quick" if p.quick else "")
    md = [
        "# Direct baselines for the headroom tasks (issue 9), validation seeds only",
        "",
        f"Regenerate: `nice .venv/bin/python {regen}` (commit `{commit}`). The direct policy "
        f"(`model=direct`, `experiment=tiny_cpu`, training seed 0) from {p.demos} "
        f"motion-planned demonstrations, {p.steps} steps, evaluated every {p.every} steps on "
        f"{p.val_episodes} validation seeds (5000+); the best checkpoint is kept. Every "
        f"candidate: state history, input noise {INPUT_NOISE} unless it sets its own, z-scored "
        "actions, the raw ManiSkill state "
        "unless its name ends in `_relative` (then `policy.state_features=` the task's "
        "task-relative set, e.g. `peginsertion_relative`) or it names a set. Candidates: "
        + "; ".join(f"`{c}`: `{' '.join(CANDIDATES[c])}`" for c in CANDIDATES)
        + ". success_once.",
        "",
        "| task | candidate | validation successes at each step | best step: successes "
        "[95 % Wilson] | train s |",
        "|---|---|---|---|---|",
        *lines,
        "",
    ]
    out = p.report_dir / "headroom_recipes.md"
    atomic_write_text(out, "\n".join(md))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--tasks", default=",".join(TASKS))
    ap.add_argument("--candidates", default=",".join(DEFAULT_CANDIDATES))
    ap.add_argument(
        "--train-seeds",
        default="0",
        help="training seeds to train (the report reads seed 0; peg_corrector.py reports all)",
    )
    ap.add_argument("--steps", type=int, default=STEPS)
    ap.add_argument("--every", type=int, default=EVERY)
    ap.add_argument("--val-episodes", type=int, default=VAL_EPISODES)
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    p = Plan(args)
    if not args.report_only:
        per = p.steps / 3000 * 150 + p.steps / p.every * p.val_episodes * 2.0
        runs = len(p.tasks) * len(p.candidates) * len(p.train_seeds)
        print(
            f"headroom recipes: {len(p.tasks)} task(s) x {len(p.candidates)} candidate(s) x "
            f"{len(p.train_seeds)} training seed(s); expected about "
            f"{runs * per / 60:.0f} min on 2 cores "
            "(finished runs skipped; demos ~5 min per task when missing)",
            flush=True,
        )
        train_all(p)
    print(f"report: {report(p)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
