"""PegInsertionSide from 100 demos: direct against multiple-choice paths (issue 9's last part).

The issue's goal names PegInsertionSide from 100 motion-planned demos, above ManiSkill's
published diffusion-policy figure (0.38 success_once). Session 7's raw-state recipe reached
0 / 30 validation successes; ``scripts/headroom_recipes.py`` then chose a recipe on validation
seeds only (session 26: ``peginsertion_relative``, TCP -> peg -> hole differences, reached the
hole's mouth and stopped off its axis (median closest approach 2.9 mm, against a 3 mm
clearance; ``--validation-phases``); ``peginsertion_hole`` adds the peg head, its axis
and the TCP in the hole's frame; without input noise its best checkpoint solved 5 / 30, whose
95 % interval, 0.07-0.34, is below the 0.38 to beat). This study trains that recipe's direct
policy and the multiple-choice-learning arm of the obstacle studies on it, three training seeds
each, and evaluates both on the same evaluation seeds.

Arms (checkpoints chosen on 50 validation seeds every 1000 steps):

- ``direct``: the direct policy (L1 regression), the recipe :data:`RECIPE`.
- ``mcl``: multiple-choice learning (winner-takes-all branch BC only, hard choice of the
  scorer's top path; ``obstacle_routes.py``'s ``MCL``), chosen at (5, 4) hard; cells (5, 4)
  hard, (5, 8) hard, (5, 1), (0, 1).

Evaluation: 100 seeds (10000-10099) per training seed, episodes of the task's 300 steps
(ManiSkill's baseline horizon, as for the 0.38 figure). Writes
``docs/results/peg_insertion.{csv,md,png}`` and, with ``--diagnose`` (the first 30 evaluation
seeds per training seed rolled out again), ``peg_insertion_phases.csv``: where each episode
stopped (peg never lifted; lifted but never within the clearance of the hole's axis at its
mouth; aligned but not inserted; inserted), read from the raw state by :func:`phase_of`.
Resumable: training and every cell check the disk.

Usage::

    nice .venv/bin/python scripts/peg_insertion.py                 # ~2 h on 2 cores
    nice .venv/bin/python scripts/peg_insertion.py --arms direct --seeds 0
    .venv/bin/python scripts/peg_insertion.py --report-only --diagnose
    .venv/bin/python scripts/peg_insertion.py --quick              # a smoke run
    # where a recipe candidate's checkpoint stops, on its 30 validation seeds (5000-5029)
    nice .venv/bin/python scripts/peg_insertion.py --validation-phases \
        outputs/headroom/runs/PegInsertionSide-100/design-l1_hole-s0/policy_best
"""

from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np
import torch

from mpcot_rl.arm_study import WIDTH_PAIRS, Arm, ArmStudy, DemoSet, parse_arms, parse_seeds
from mpcot_rl.envs import get_task
from mpcot_rl.envs.tasks import peg_in_hole_frame
from mpcot_rl.metrics import atomic_write_text, write_rows_csv

sys.path.insert(0, str(Path(__file__).resolve().parent))
import obstacle_routes as pick  # the obstacle studies: the MCL overrides

TASK, DEMOS, SEEDS = "PegInsertionSide", 100, (0, 1, 2)
CONTROL = "pd_ee_delta_pose"
RECIPE = (
    "policy.state_features=peginsertion_hole",
    "policy.state_history=true",
    "policy.input_noise=0.0",
    "policy.normalization=mean_std",
    "policy.head=l1",
    "loss.evaluator=none",
    "optim.steps=6000",
    "optim.decay_steps=6000",
    "checkpoint.every=1000",
)
"""Both arms' recipe: ``headroom_recipes.py``'s ``l1_hole_noise0`` candidate, the best of its
PegInsertionSide candidates on the validation seeds (5 / 30; session 26). The task has no
privileged progress family, so MPCoT trains without the progress reward
(``loss.evaluator=none``), as on LiftPegUpright."""
ARMS: dict[str, Arm] = {
    "direct": Arm("direct", "planned", val_every=1000),
    "mcl": Arm("mpcot", "planned", pick.MCL, (5, 4), val_every=1000),
}
"""Each arm (:class:`~mpcot_rl.arm_study.Arm`); both on ``headroom_recipes.py``'s demo set."""
DATA = {"planned": DemoSet("headroom")}
MPCOT_CELLS = ((5, 4, "hard"), (5, 8, "hard"), (5, 1, None), (0, 1, None))
"""The MPCoT cells (K, M, aggregation; None: a single path), in the order they are run."""
PUBLISHED = 0.38
"""ManiSkill's diffusion policy on PegInsertionSide from 100 demos (issue 9's goal)."""
CLEARANCE = 0.003
"""The hole radius minus the peg's (ManiSkill's PegInsertionSide), metres."""
REPORT = "peg_insertion"
PHASES = ("never lifted", "lifted, not aligned", "aligned, not inserted", "inserted")


class Layout(ArmStudy):
    """The study's :class:`~mpcot_rl.arm_study.ArmStudy`."""

    def __init__(self, quick: bool) -> None:
        super().__init__(
            "peg_insertion",
            TASK,
            CONTROL,
            ARMS,
            DATA,
            design_prefix="pi",
            common=RECIPE,
            demos=DEMOS,
            seeds=SEEDS,
            quick=quick,
        )

    def horizon(self) -> int:
        """The task's evaluation episode (300 steps; the demos' longest is 423)."""
        return 20 if self.quick else get_task(TASK).eval_horizon

    def cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        return [(0, 1, None)] if self.is_direct(arm) else list(MPCOT_CELLS)


def phase_of(state: np.ndarray) -> dict:
    """Where one PegInsertionSide episode stopped, from its raw states ``[T, 43]``.

    ManiSkill's geometry: the hole runs through the box along the hole frame's x axis, from
    its mouth at ``x = -L`` (``L`` the peg's half length, which is also the box's half depth)
    to ``x = +L``; its cross-section is square, the peg's half width plus the 3 mm clearance
    (``box_hole_radius``); success is the peg head at ``x >= -1.5 cm``, i.e. ``L - 1.5`` cm
    past the mouth, with ``|y|, |z|`` within the hole's half width. In the hole's frame
    (:func:`mpcot_rl.envs.tasks.peg_in_hole_frame`): ``lift_cm``, the highest the peg's
    centre rose above its resting height (its half width); ``offset_mm``, the smallest
    lateral offset of the head from the axis (``max(|y|, |z|)``, the square hole's measure)
    while it was within 3 cm in front of the mouth or inside the hole; ``depth_cm``, the
    farthest the head got past the mouth (negative: it never reached it); ``inside_cm``, the
    farthest it got past the mouth inside the hole's cross-section (``None``: never in the
    hole; the head may pass the mouth's plane beside the box). ``phase``: "never
    lifted" (under 1 cm), "lifted, not aligned" (never within the clearance of the axis in
    front of the mouth, never in the hole), "aligned, not inserted", "inserted".

    Examples:
        >>> s = np.zeros((2, 43)); s[:, 28] = s[:, 38] = 1.0      # identity orientations
        >>> s[:, 32], s[:, 33], s[:, 42] = 0.1, 0.02, 0.023        # half length, widths
        >>> s[:, 35], s[:, 37] = 0.3, 0.08                          # hole at x = 0.3: mouth 0.2
        >>> s[0, 27] = 0.02; s[1, 25], s[1, 27] = 0.19, 0.08        # lifted, head 9 cm in
        >>> phase_of(s)["phase"], phase_of(s)["depth_cm"]
        ('inserted', 9.0)
        >>> s[1, 25], s[1, 26] = 0.09, 0.01                         # 1 cm short, 1 cm off axis
        >>> phase_of(s)["phase"], phase_of(s)["offset_mm"]
        ('lifted, not aligned', 10.0)
    """
    s = np.asarray(state, dtype=np.float64)
    local = peg_in_hole_frame(torch.as_tensor(s))[:, :3].numpy()  # the head, hole frame
    half_length, width, hole = s[:, 32], s[:, 33], s[:, 42]
    lift = float((s[:, 27] - width).max())
    x, lateral = local[:, 0], np.abs(local[:, 1:]).max(axis=-1)
    past = x + half_length  # past the mouth
    inside = (past >= 0) & (lateral <= hole)
    near = inside | ((past >= -0.03) & (past < 0))
    closest = float(lateral[near].min()) if near.any() else None
    aligned = inside | (near & (lateral <= hole - width))
    inserted = (x >= -0.015) & (lateral <= hole)
    if inserted.any():
        phase = PHASES[3]
    elif aligned.any():
        phase = PHASES[2]
    elif lift >= 0.01:
        phase = PHASES[1]
    else:
        phase = PHASES[0]
    return dict(
        phase=phase,
        lift_cm=round(100 * lift, 2),
        offset_mm=None if closest is None else round(1000 * closest, 1),
        depth_cm=round(100 * float(past.max()), 2),
        inside_cm=round(100 * float(past[inside].max()), 2) if inside.any() else None,
    )


def _direct_of(key: tuple) -> tuple | None:
    return None if key[0] == "direct" else ("direct", 0, 1, None)


def report(lay: Layout, phases: list[dict] | None = None) -> None:
    rows, pooled = lay.outcomes(list(ARMS), lay.cells)
    if not rows:
        return
    lay.report.mkdir(parents=True, exist_ok=True)
    lay.write_csv(rows, lay.report / f"{REPORT}.csv")
    n = lay.episodes * len(lay.seeds)
    md = [
        "# PegInsertionSide from 100 demos: direct against multiple-choice paths (issue 9)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/peg_insertion.py` (commit "
        f"`{lay.commit()}`). {lay.demos} motion-planned `{CONTROL}` demos "
        f"(`data/headroom/{TASK}`), both arms on the recipe `{' '.join(RECIPE)}` (chosen on "
        "validation seeds, `docs/results/headroom_recipes.md`), episodes of "
        f"{lay.horizon()} steps, checkpoints chosen on {lay.val_episodes} validation seeds "
        f"every 1000 steps, {lay.episodes} evaluation seeds from 10000 per training seed (the "
        f"same for every cell). The goal: above {PUBLISHED:.2f} (ManiSkill's diffusion policy "
        "from 100 demos). Arms are described in the script's docstring.",
        "",
        "Only the cells evaluated at every training seed are in the table "
        f"(the per-seed rows of all of them: `{REPORT}.csv`).",
        "",
    ]
    md += lay.success_table(pooled, _direct_of, "vs direct (McNemar, same seeds)")
    pairs = [(("mcl", *a), ("mcl", *b)) for a, b in WIDTH_PAIRS]
    lines = lay.pair_lines(pooled, pairs)
    if lines:
        md += ["", "Paired tests (same evaluation seeds):", "", *lines]
    if phases:
        write_rows_csv(lay.report / f"{REPORT}_phases.csv", phases, list(phases[0]))
        md += [
            "",
            "## Where the episodes stop",
            "",
            "The first evaluation seeds of each cell rolled out again (`--diagnose`, "
            f"`{REPORT}_phases.csv`), read from the raw state in the hole's frame "
            "(`phase_of`): never lifted (the peg's centre rose under 1 cm), lifted but never "
            f"within the {1000 * CLEARANCE:.0f} mm clearance of the hole's axis in the 3 cm in "
            "front of its mouth and never in the hole, aligned (or in the hole) but not "
            "inserted to the success depth, inserted; the offset is the head's closest "
            "lateral distance from the axis there (max(|y|, |z|): the hole is square).",
            "",
            "| cell | episodes | " + " | ".join(PHASES) + " | median closest offset (mm) |",
            "|---|---|" + "---|" * len(PHASES) + "---|",
        ]
        by_cell: dict[tuple, list[dict]] = collections.defaultdict(list)
        for r in phases:
            agg = None if r["aggregation"] == "single" else r["aggregation"]
            by_cell[(r["arm"], int(r["K"]), int(r["M"]), agg)].append(r)
        for key, group in by_cell.items():
            counts = collections.Counter(r["phase"] for r in group)
            offsets = [r["offset_mm"] for r in group if r["offset_mm"] is not None]
            med = f"{np.median(offsets):.1f}" if offsets else "-"
            md.append(
                f"| {lay.name(key)} | {len(group)} | "
                + " | ".join(str(counts.get(p, 0)) for p in PHASES)
                + f" | {med} |"
            )
    atomic_write_text(lay.report / f"{REPORT}.md", "\n".join(md) + "\n")
    lay.plot(
        pooled,
        lay.report / f"{REPORT}.png",
        f"PegInsertionSide, 100 demos (ManiSkill's diffusion policy: {PUBLISHED:.2f})",
        f"success once ({n} episodes: {len(lay.seeds)} seeds x {lay.episodes}; 95 % Wilson)",
    )


VALIDATION_PHASES = Path("outputs/peg_insertion/validation_phases.csv")
"""Per-episode phases of ``--validation-phases`` (a cache: a checkpoint in it is not rolled out
again)."""


def validation_phases(checkpoint: str, episodes: int = 30, cache: Path = VALIDATION_PHASES) -> str:
    """One line: ``checkpoint``'s successes and phase counts on the first ``episodes``
    validation seeds (5000+, the seeds its recipe was chosen on), how many of the episodes that
    were not inserted had the head in the hole, and the median closest offset of the peg head
    from the hole's axis at the mouth. Each episode's :func:`phase_of` goes to ``cache``."""
    from mpcot_rl.evaluation import checkpoint_trajectories
    from mpcot_rl.metrics import read_rows_csv
    from mpcot_rl.seeds import VALIDATION_SEED_START

    seeds = list(range(VALIDATION_SEED_START, VALIDATION_SEED_START + episodes))
    rows = read_rows_csv(cache)
    got = [r for r in rows if r["checkpoint"] == checkpoint and int(r["seed"]) in seeds]
    if len(got) < len(seeds) or any("inside_cm" not in r for r in got):
        records, kept = checkpoint_trajectories(checkpoint, (0, 1), seeds, workers=1)
        got = [
            dict(
                checkpoint=checkpoint,
                seed=r.seed,
                success_once=int(r.success_once),
                **phase_of(kept[r.seed]["observation", "state"].numpy()),
            )
            for r in records
        ]
        rows = [r for r in rows if r["checkpoint"] != checkpoint] + got
        cache.parent.mkdir(parents=True, exist_ok=True)
        write_rows_csv(cache, rows, list(got[0]))
    counts = collections.Counter(g["phase"] for g in got)
    offsets = [float(g["offset_mm"]) for g in got if g["offset_mm"] not in (None, "")]
    entered = sum(g["phase"] != PHASES[3] and g["inside_cm"] not in (None, "") for g in got)
    return (
        f"{checkpoint}: {sum(int(g['success_once']) for g in got)}/{len(got)} successes; "
        + ", ".join(f"{p} {counts.get(p, 0)}" for p in PHASES)
        + f" (of those not inserted, {entered} had the head in the hole)"
        + (f"; median closest offset {np.median(offsets):.2f} mm" if offsets else "")
    )


OPEN_LOOP_PHASES = ("away from the mouth", "at the mouth", "in the hole")
ACTION_SCALE = 0.1
"""``pd_ee_delta_pose``'s bound: an action of 1 is 0.1 m (position) or 0.1 rad (rotation)."""


def open_loop_phase(state: torch.Tensor) -> torch.Tensor:
    """Each demo step's phase index into :data:`OPEN_LOOP_PHASES`, from the raw states [N, 43].

    "at the mouth": the peg head within 3 cm in front of the hole's mouth (``x = -L``, see
    :func:`phase_of`), where it is aligned before it enters; "in the hole": past the mouth;
    the rest: "away from the mouth".

    Example:
        >>> s = torch.zeros(3, 43); s[:, 28] = s[:, 38] = 1.0; s[:, 32] = 0.1
        >>> s[:, 35] = torch.tensor([0.5, 0.22, 0.1])          # head 40 cm, 2 cm short, 10 in
        >>> open_loop_phase(s).tolist()
        [0, 1, 2]
    """
    past = peg_in_hole_frame(state)[:, 0] + state[:, 32]  # past the mouth
    return torch.where(past >= 0, 2, torch.where(past >= -0.03, 1, 0))


def open_loop(checkpoint: str, data: str = f"data/headroom/{TASK}") -> list[str]:
    """How well ``checkpoint`` fits its demonstrations, by phase: Markdown table rows.

    The policy's first action of its chunk at every demo step (the recorded state and its
    history, no rollout) against the demo's action there, as the L1 error per step in mm of
    the TCP's position target and mrad of its rotation (:data:`ACTION_SCALE`), beside the
    demos' own mean action magnitude: whether the policy has learnt the alignment at the
    mouth at all, apart from where its own errors take it in closed loop.
    """
    from mpcot_rl.collectors.storage import load_demos
    from mpcot_rl.data import _training_view
    from mpcot_rl.policy import MPCoTPolicy

    storage, meta = load_demos(data)
    view = _training_view(storage, None)[:]
    phase = open_loop_phase(view["observation", "state"])
    policy = MPCoTPolicy.from_pretrained(checkpoint).eval()
    obs = view.select(("observation", "state"), ("observation", "state_history")).clone()
    obs.set_non_tensor(
        "language_instruction", meta.get("instruction") or get_task(TASK).instruction
    )
    with torch.no_grad():
        first = policy(obs)["vla_action", "chunk"][:, 0]
    demo = view["action"]
    err = (first - demo).abs() * 1000 * ACTION_SCALE  # mm / mrad per step
    lines = []
    for i, name in enumerate(OPEN_LOOP_PHASES):
        m = phase == i
        if not bool(m.any()):
            continue
        size = demo[m].abs() * 1000 * ACTION_SCALE
        lines.append(
            f"| {checkpoint} | {name} | {int(m.sum())} | {err[m, :3].mean():.2f} | "
            f"{err[m, 3:6].mean():.2f} | {size[:, :3].mean():.2f} | {size[:, 3:6].mean():.2f} |"
        )
    return lines


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument("--arms", default=",".join(ARMS), help=f"of {', '.join(ARMS)}")
    parser.add_argument("--seeds", default=None, help="training seeds, e.g. '0,2' (default all)")
    parser.add_argument(
        "--diagnose", action="store_true", help="also the phase diagnostics (cached per cell)"
    )
    parser.add_argument(
        "--validation-phases",
        nargs="+",
        metavar="CKPT",
        help="print where these direct checkpoints stop on 30 validation seeds, then stop",
    )
    parser.add_argument(
        "--open-loop",
        nargs="+",
        metavar="CKPT",
        help="print how these checkpoints fit the demos' actions by phase, then stop",
    )
    args = parser.parse_args(argv)
    if args.open_loop:
        print(
            "| checkpoint | phase | demo steps | position error (mm) | rotation error (mrad) "
            "| demo position step (mm) | demo rotation step (mrad) |\n" + "|---" * 7 + "|"
        )
        for ckpt in args.open_loop:
            print("\n".join(open_loop(ckpt)), flush=True)
        return
    if args.validation_phases:
        for ckpt in args.validation_phases:
            print(validation_phases(ckpt), flush=True)
        return
    lay = Layout(args.quick)
    try:
        chosen = parse_arms(args.arms, ARMS)
        run_seeds = parse_seeds(args.seeds, lay.seeds)
    except ValueError as err:
        parser.error(str(err))
    if not args.report_only:
        lay.ensure_demos("planned")
        lay.run_arms(chosen, run_seeds, lay.cells, after_cell=lambda: report(lay))
    phases = lay.rollouts(
        list(ARMS),
        lay.cells,
        2 if lay.quick else 30,
        lambda episode, _: phase_of(episode["observation", "state"].numpy()),
        "_phases.json",
        rollout=args.diagnose,
    )
    report(lay, phases or None)
    print(f"report: {lay.report / f'{REPORT}.md'}")


if __name__ == "__main__":
    main()
