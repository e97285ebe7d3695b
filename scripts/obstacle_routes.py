"""Two routes round an obstacle, whose average fails: can latent paths pick one? (issue 9).

The two-grasp PickCube study (``scripts/multimodal_grasp.py``) found that its modes cost the
direct policy nothing (one-grasp control 145 vs two-grasp 143 of 300), so there was nothing for
paths to win back. This study uses modes whose average fails by construction:
``PickCubeObstacle`` (:mod:`mpcot_rl.envs.obstacle`) puts a fixed box between the gripper's start
and the cube, and each demo seed's route passes it on the left or on the right (a coin flip,
``mpcot demos --grasp-modes 2``); the mean of a seed's two routes runs into the box (checked
below, ``--check-average``). Control ``pd_ee_delta_pos``, PickCube's recipe (features
``pickcube_relative``), 100 demos; the evaluation episode is 1.2 x the longest demo.

Arms (three training seeds each, checkpoints chosen on 50 validation seeds every 500 steps):

- ``direct_one_route``: the control, the direct policy on 100 demos of the left route only:
  what the direct policy can do without multimodality. It runs first: the question is whether
  two routes cost the direct policy anything.
- ``direct``: the direct policy on the two-route demos (L1 regression: the per-dimension median,
  which for a 56 / 44 split of the modes lies in the larger one).
- ``direct_balanced``, ``mcl_balanced``: the same on demos whose routes alternate by seed
  (``--mode-assignment alternate``), so that neither route is the median's.
- ``direct_balanced_50``, ``mcl_balanced_50``: the same from the set's first 50 demos (a second,
  lower-data setting).
- ``direct_balanced_75``, ``mcl_balanced_75``: the same from the first 75 (session 24: between
  the 100-demo setting, where MCL more than halves the direct failures but the direct policy
  fails only 8 %, and the 50-demo one, where it fails 11 % and MCL does not halve them).
- ``direct_balanced_60``, ``mcl_balanced_60``: the same from the first 60 (session 25, added
  after the 50- and 75-demo results were known, to map where the win appears between them).
- ``wta_balanced_75``: the paper's objective on the 75-demo setting instead of MCL's (session
  25): ``geometry_wta_deep`` as it is (BC on the soft aggregate, the path-preference terms,
  winner-takes-all branch BC), chosen at (5, 4); cells (5, 4) soft (its own aggregation),
  (5, 1), (0, 1), (5, 4) hard, (5, 8) soft. Does the win need MCL's hard choice and no
  aggregate BC?
- ``direct_balanced_long``, ``mcl_balanced_long``, ``direct_balanced_50_long``,
  ``mcl_balanced_50_long``: the balanced arms again on twice the schedule (6000 steps, the
  learning rate decayed over all of them, validated every 1000 steps), because every run of the
  3000-step round chose its last checkpoint on the validation seeds: are both still short of
  what their data allows, and does the comparison change when they are not?
- ``mcl``: multiple-choice learning (winner-takes-all branch BC only, hard choice of the
  scorer's top path), chosen at (5, 4) hard; cells (5, 4) hard, (5, 4) coherent, (5, 8) hard,
  (5, 8) coherent, (5, 1), (0, 1).

Evaluation: 100 seeds (10000-10099) per training seed, the same for every cell. Writes
``docs/results/obstacle_routes.{csv,md,png}`` (pooled and per-seed successes, Wilson intervals,
McNemar tests on the same seeds). Resumable: demos, training and every cell check the disk.

Diagnostics (``--diagnose``): which way each policy goes. On the first 30 evaluation seeds per
training seed the episodes are rolled out again; from the state, the side of the box on which
the gripper first passes its front face (``left`` / ``right``), or ``blocked`` when it never
gets past; where each failure stopped (blocked, never grasped, grasped but not at the goal);
written to ``docs/results/obstacle_routes_routes.csv`` and tabled in the report.
Only the ``--arms`` given are rolled out; the other arms' caches are read as they are.

Usage::

    nice .venv/bin/python scripts/obstacle_routes.py --check-average   # the premise, ~1 min
    nice .venv/bin/python scripts/obstacle_routes.py                   # ~3 h on 2 cores
    nice .venv/bin/python scripts/obstacle_routes.py --arms direct_one_route,direct
    nice .venv/bin/python scripts/obstacle_routes.py --arms direct_balanced,mcl_balanced,mcl
    .venv/bin/python scripts/obstacle_routes.py --report-only --diagnose
    .venv/bin/python scripts/obstacle_routes.py --quick               # a few-minute smoke run
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable, Mapping

import numpy as np

from mpcot_rl.arm_study import (
    COHERENT,
    WIDTH_PAIRS,
    Arm,
    ArmStudy,
    DemoSet,
    parse_arms,
    parse_seeds,
)
from mpcot_rl.envs.obstacle import route_of as obstacle_route_of
from mpcot_rl.metrics import atomic_write_text, mcnemar_text, plot_success_lines, write_rows_csv
from mpcot_rl.study import DESIGN_CANDIDATES

TASK, DEMOS, SEEDS = "PickCubeObstacle", 100, (0, 1, 2)
CONTROL = "pd_ee_delta_pos"
MCL = (*DESIGN_CANDIDATES["geometry_wta_deep"], "loss.lambda_bc=0.0", "ablation.aggregation=hard")
"""Multiple-choice learning's overrides, as in ``scripts/multimodal_grasp.py``."""
LONG = ("optim.steps=6000", "optim.decay_steps=6000", "checkpoint.every=1000")
"""The ``_long`` arms' schedule: twice the steps, the learning rate decayed over all of them
(every 3000-step run of the first round chose its last checkpoint on the validation seeds)."""
ARMS: dict[str, Arm] = {
    "direct_one_route": Arm("direct", "one_route"),
    "direct": Arm("direct", "two_route"),
    "direct_balanced": Arm("direct", "balanced"),
    "mcl_balanced": Arm("mpcot", "balanced", MCL, (5, 4)),
    "direct_balanced_50": Arm("direct", "balanced", demos=DEMOS // 2),
    "mcl_balanced_50": Arm("mpcot", "balanced", MCL, (5, 4), demos=DEMOS // 2),
    "mcl": Arm("mpcot", "two_route", MCL, (5, 4)),
    "direct_balanced_75": Arm("direct", "balanced", demos=75),
    "mcl_balanced_75": Arm("mpcot", "balanced", MCL, (5, 4), demos=75),
    "direct_balanced_60": Arm("direct", "balanced", demos=60),
    "mcl_balanced_60": Arm("mpcot", "balanced", MCL, (5, 4), demos=60),
    "wta_balanced_75": Arm(
        "mpcot", "balanced", DESIGN_CANDIDATES["geometry_wta_deep"], (5, 4), demos=75
    ),
    "direct_balanced_50_long": Arm("direct", "balanced", LONG, demos=DEMOS // 2, val_every=1000),
    "mcl_balanced_50_long": Arm(
        "mpcot", "balanced", (*MCL, *LONG), (5, 4), demos=DEMOS // 2, val_every=1000
    ),
    "direct_balanced_long": Arm("direct", "balanced", LONG, val_every=1000),
    "mcl_balanced_long": Arm("mpcot", "balanced", (*MCL, *LONG), (5, 4), val_every=1000),
}
"""Each arm (:class:`~mpcot_rl.arm_study.Arm`): variant, demo set, overrides, the budget its
checkpoints are chosen at, and how many of the set's demos it trains on (default
:data:`DEMOS`; the ``_50``, ``_60`` and ``_75`` arms: the first 50, 60 or 75). The ``_long`` arms
train on :data:`LONG`'s schedule and are validated every 1000 steps (the others every 500)."""
DATA: dict[str, DemoSet] = {
    "two_route": DemoSet("obstacle", grasp_modes=2),
    "one_route": DemoSet("obstacle_one_route"),
    "balanced": DemoSet("obstacle_balanced", grasp_modes=2, mode_assignment="alternate"),
}
"""The demo sets: the seeded coin (56 left / 44 right of 100), the left route only, and the
routes alternating by seed (``--mode-assignment alternate``: as even as the dropped seeds
allow)."""
MPCOT_CELLS = (
    (5, 4, "hard"),
    (5, 4, COHERENT),
    (5, 8, "hard"),
    (5, 8, COHERENT),
    (5, 1, None),
    (0, 1, None),
)
"""The MPCoT cells (K, M, aggregation; None: a single path), in the order they are run."""
WTA_CELLS = ((5, 4, None), (5, 1, None), (0, 1, None), (5, 4, "hard"), (5, 8, None))
"""The ``wta_`` arms' cells (None at M > 1: the checkpoint's own soft aggregation)."""
DIAG_CELLS = ((5, 4, "hard"), (5, 1, None), (0, 1, None))
WTA_DIAG_CELLS = ((5, 4, None), (5, 1, None), (0, 1, None))
DIAG_EPISODES = 30
#: raw PickCube state (42-D) indices: TCP position, cube position
_TCP, _CUBE = slice(19, 22), slice(29, 32)


class Layout(ArmStudy):
    """The study's :class:`~mpcot_rl.arm_study.ArmStudy`: its arms, demo sets and cells."""

    def __init__(self, quick: bool) -> None:
        super().__init__(
            "obstacle",
            TASK,
            CONTROL,
            ARMS,
            DATA,
            design_prefix="ob",
            horizon_data="two_route",
            demos=DEMOS,
            seeds=SEEDS,
            quick=quick,
        )

    def cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        if self.is_direct(arm):
            return [(0, 1, None)]
        return list(WTA_CELLS if arm.startswith("wta") else MPCOT_CELLS)

    def diag_cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        if self.is_direct(arm):
            return [(0, 1, None)]
        return list(WTA_DIAG_CELLS if arm.startswith("wta") else DIAG_CELLS)


def route_of(state: np.ndarray) -> dict:
    """Which side of the box an episode's gripper passes, from its raw states ``[T, 42]``
    (:func:`mpcot_rl.envs.obstacle.route_of` on the TCP and cube positions and PickCube's
    ``is_grasped``, index 18).

    Examples:
        >>> s = np.zeros((3, 42)); s[:, 29] = -0.17          # cube at x = -0.17, box at -0.08
        >>> s[:, 19] = [0.0, -0.08, -0.15]; s[:, 20] = [0.0, 0.16, 0.16]
        >>> route_of(s)["route"]
        'left'
        >>> s[:, 19] = [0.0, 0.0, -0.02]; route_of(s)["route"]
        'blocked'
    """
    return obstacle_route_of(state[:, _TCP], state[:, _CUBE], state[:, 18] > 0.5)


def diagnose(
    lay: ArmStudy,
    arms: list[str],
    rollout: bool = True,
    read: Callable[[np.ndarray], dict] = route_of,
) -> list[dict]:
    """Per-episode routes of every finished run's diagnostic cells (cached per cell); ``read``
    turns an episode's raw states into its route (the task's :func:`route_of`)."""
    return lay.rollouts(
        arms,
        lay.diag_cells,
        2 if lay.quick else DIAG_EPISODES,
        lambda episode, _: read(episode["observation", "state"].numpy()),
        "_routes.json",
        rollout=rollout,
        fields=("switches", "grasped", "lift_cm"),
    )


def check_average(lay: ArmStudy, seeds: range, report_name: str = "obstacle_routes") -> dict:
    """Plan both routes of each seed of ``lay.task`` and replay their mean (joint targets, the
    shorter plan held at its end): how often each route and the mean route succeed; written to
    ``<report_name>_average.json``."""
    from mpcot_rl.collectors.expert import ExpertEpisodeMaker

    maker = ExpertEpisodeMaker(
        lay.task, control_mode="pd_joint_pos", obs_mode="state", grasp_modes=2
    )
    counts = dict(seeds=0, left=0, right=0, both=0, mean_route=0)
    try:
        for seed in seeds:
            counts["seeds"] += 1
            plans = [maker.plan(seed, mode=mode)[0] for mode in (0, 1)]
            ok = [p is not None and maker.replay_joint_actions(seed, p) for p in plans]
            counts["left"] += ok[0]
            counts["right"] += ok[1]
            if all(ok):
                counts["both"] += 1
                n = max(len(p) for p in plans)
                held = [np.concatenate([p, np.repeat(p[-1:], n - len(p), 0)]) for p in plans]
                counts["mean_route"] += maker.replay_joint_actions(seed, (held[0] + held[1]) / 2)
    finally:
        maker.close()
    lay.report.mkdir(parents=True, exist_ok=True)
    atomic_write_text(lay.report / f"{report_name}_average.json", json.dumps(counts) + "\n")
    return counts


ORACLE_RUNS = {
    "path_oracle_obstacle_balanced_50.csv": ("mcl_balanced_50", "--budget 5,4 --lookahead 1"),
    "path_oracle_obstacle_balanced_50_L3.csv": ("mcl_balanced_50", "--budget 5,4 --lookahead 3"),
}
"""``scripts/path_oracle.py``'s rows (in the report folder): the arm whose checkpoints it ran on
and its options."""


def _oracle_section(lay: Layout) -> list[str]:
    """Markdown: the ground-truth oracle over an arm's paths, paired per evaluation seed with the
    checkpoint's own hard cell and the direct policy on the same demos."""
    from mpcot_rl.metrics import read_rows_csv

    out = []
    for name, (arm, options) in ORACLE_RUNS.items():
        rows = read_rows_csv(lay.report / name)
        if not rows:
            continue
        first = [r for r in rows if f"design-ob-{arm}-s" in r["checkpoint"]]
        if not first:
            continue
        budget = int(first[0]["K"]), int(first[0]["M"])
        paired, firsts = lay.oracle_pairs(rows, arm, _direct_of(arm)[0], budget)
        orc, own, direct = paired["oracle"], paired["own"], paired["direct"]
        agree = [f"{float(r['top1_agreement']):.2f} ({float(r['chance']):.2f})" for r in firsts]
        if not orc:
            continue
        runs = " ".join(f"{lay.run(arm, x)}/policy_best" for x in lay.seeds)
        out += [
            "",
            f"Ground-truth oracle over `{arm}`'s paths (`nice .venv/bin/python "
            f"scripts/path_oracle.py {runs} --task {TASK} {options} --episodes "
            f"{len(orc) // len(lay.seeds)} --out docs/results/{name}`): at every chunk boundary "
            "the state is restored, each branch's chunk executed and judged (L = 1: dense reward "
            "after it; L = 3: after two more chunks of the policy), the best one kept. "
            f"Oracle {sum(orc)} / {len(orc)}, own hard {sum(own)}, direct {sum(direct)} on the "
            f"same seeds; oracle vs own {mcnemar_text(orc, own)}, vs direct "
            f"{mcnemar_text(orc, direct)}; the scorer's top-1 agreement with the oracle "
            f"(chance) per seed {' / '.join(agree)}.",
        ]
    head = [
        "",
        "## The ground-truth (dense-reward) oracle among the paths",
        "",
        "Not deployable: the best branch by ManiSkill's normalised dense reward, which rewards "
        "closing the straight-line distance to the cube and so knows nothing of the box.",
    ]
    return [*head, *out] if out else []


def _direct_of(arm: str) -> tuple:
    """The cell of the direct arm trained on ``arm``'s demos, on ``arm``'s schedule."""

    def key(spec: Arm) -> tuple:
        steps = [o for o in spec.extra if o.startswith("optim.steps=")]
        return spec.data, spec.demos, steps

    arms = [a for a, spec in ARMS.items() if spec.model == "direct" and key(spec) == key(ARMS[arm])]
    return (arms[0], 0, 1, None)


def failures_text(rs: list[dict]) -> str:
    """The route table's last column (``-`` for caches from before these fields)."""
    if not all("grasped" in r for r in rs):
        return "-"
    failed = [r for r in rs if not r["success_once"]]
    blocked = sum(r["route"] == "blocked" for r in failed)
    held = sum(r["route"] != "blocked" and r["grasped"] for r in failed)
    return f"{blocked} / {len(failed) - blocked - held} / {held}"


def route_table(lay: ArmStudy, rows: list[dict], per_seed: int, note: str = "") -> list[str]:
    """Markdown: the route, success and failure counts of :func:`diagnose`'s rows per cell
    (``note`` is appended to the table's explanation)."""
    if not rows:
        return []
    out = [
        "",
        "## Which way each policy goes",
        "",
        f"First {per_seed} evaluation seeds per training seed, rolled out again: the side of the "
        "box on which the gripper first gets behind it, or `blocked` when it never does; the "
        "closest approach (cm) of the TCP to the box's centre line while level with it "
        "(median; the demos pass at 16 cm, the box is 4 cm to each side). Successes are of "
        "these episodes. The failures by where they stopped: blocked by the box, past it but "
        "never grasping the cube, or grasped (and lifted or not) but not at the goal." + note,
        "",
        "| cell | episodes | left | right | blocked | left / right / blocked per training seed "
        "| successes | successes left / right | median closest approach (cm) "
        "| failures blocked / no grasp / grasped |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        agg = None if r["aggregation"] == "single" else r["aggregation"]
        groups.setdefault((r["arm"], r["K"], r["M"], agg), []).append(r)
    for key, rs in groups.items():
        by = {side: [r for r in rs if r["route"] == side] for side in ("left", "right", "blocked")}
        closest = [r["closest_cm"] for r in rs if not math.isnan(r["closest_cm"])]
        per_seed = " · ".join(
            "/".join(
                str(sum(r["route"] == side and r["train_seed"] == seed for r in rs))
                for side in ("left", "right", "blocked")
            )
            for seed in sorted({r["train_seed"] for r in rs})
        )
        out.append(
            f"| {lay.name(key)} | {len(rs)} | {len(by['left'])} | {len(by['right'])} | "
            f"{len(by['blocked'])} | {per_seed} | {sum(r['success_once'] for r in rs)} | "
            f"{sum(r['success_once'] for r in by['left'])} / "
            f"{sum(r['success_once'] for r in by['right'])} | "
            f"{np.median(closest):.1f} | {failures_text(rs)} |"
            if closest
            else f"| {lay.name(key)} | {len(rs)} | - | - | - | - | - | - | - | - |"
        )
    return out


def premise_lines(lay: ArmStudy, report_name: str) -> list[str]:
    """Markdown: :func:`check_average`'s counts (``<report_name>_average.json``), if written."""
    average = lay.report / f"{report_name}_average.json"
    if not average.exists():
        return []
    c = json.loads(average.read_text())
    return [
        "",
        f"The premise (`--check-average`, seeds 0-{c['seeds'] - 1}): the left route succeeds "
        f"on {c['left']} and the right on {c['right']} of {c['seeds']} seeds; replaying the "
        f"mean of a seed's two plans (joint targets) succeeds on {c['mean_route']} of the "
        f"{c['both']} seeds where both do.",
    ]


def route_section(
    lay: ArmStudy, routes: list[dict] | None, report_name: str, note: str = ""
) -> list[str]:
    """Writes :func:`diagnose`'s rows to ``<report_name>_routes.csv``; their :func:`route_table`."""
    if not routes:
        return []
    columns = sorted({k for r in routes for k in r})
    write_rows_csv(lay.report / f"{report_name}_routes.csv", routes, columns)
    return route_table(lay, routes, 2 if lay.quick else DIAG_EPISODES, note)


def report(lay: Layout, arms: list[str], routes: list[dict] | None = None) -> None:
    commit = lay.commit()
    lay.report.mkdir(parents=True, exist_ok=True)
    rows, pooled = lay.outcomes(arms, lay.cells)
    if not rows:
        return
    lay.write_csv(rows, lay.report / "obstacle_routes.csv")
    n = lay.episodes * len(lay.seeds)
    md = [
        "# PickCubeObstacle: two routes whose average fails (issue 9)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/obstacle_routes.py` (commit `{commit}`). "
        f"{lay.demos} `pd_ee_delta_pos` demos per set, each seed's route round the box a coin "
        "flip between left and right (`mpcot demos --grasp-modes 2`; the `direct_one_route` "
        "control: the left route only; the `_balanced` arms: routes alternating by seed, "
        "`--mode-assignment alternate`), features `pickcube_relative`, episodes of "
        f"{lay.horizon()} steps, checkpoints chosen on {lay.val_episodes} validation seeds every "
        f"{lay.val_every} steps (the `_long` arms every 1000), {lay.episodes} evaluation seeds "
        "from 10000 per training seed "
        "(the same for every cell). Arms are described in the script's docstring.",
    ]
    md += premise_lines(lay, "obstacle_routes")
    md += [
        "",
        "The last column pairs each MPCoT cell with the direct policy trained on the same demos, "
        "and each direct policy with the one on the coin-flip demos (`direct`).",
        "",
    ]
    direct_key = ("direct", 0, 1, None)
    md += lay.success_table(
        pooled,
        lambda key: direct_key if lay.is_direct(key[0]) else _direct_of(key[0]),
        "vs direct (McNemar, same seeds)",
        name_reference=True,
    )
    pairs = [
        (("direct_one_route", 0, 1, None), direct_key),
        (("direct_balanced", 0, 1, None), direct_key),
        (("mcl_balanced", 5, 4, "hard"), ("direct_balanced", 0, 1, None)),
        (("mcl_balanced", 5, 8, "hard"), ("direct_balanced", 0, 1, None)),
        (("mcl_balanced", 5, 8, COHERENT), ("direct_balanced", 0, 1, None)),
        (("direct_balanced_50", 0, 1, None), ("direct_balanced", 0, 1, None)),
        (("mcl_balanced_50", 5, 4, "hard"), ("direct_balanced_50", 0, 1, None)),
        (("mcl_balanced_50", 5, 8, "hard"), ("direct_balanced_50", 0, 1, None)),
        (("direct_balanced_75", 0, 1, None), ("direct_balanced", 0, 1, None)),
        (("mcl_balanced_75", 5, 4, "hard"), ("direct_balanced_75", 0, 1, None)),
        (("mcl_balanced_75", 5, 8, "hard"), ("direct_balanced_75", 0, 1, None)),
        (("mcl_balanced_75", 5, 1, None), ("direct_balanced_75", 0, 1, None)),
        (("wta_balanced_75", 5, 4, None), ("direct_balanced_75", 0, 1, None)),
        (("wta_balanced_75", 5, 4, "hard"), ("direct_balanced_75", 0, 1, None)),
        (("wta_balanced_75", 5, 4, None), ("mcl_balanced_75", 5, 4, "hard")),
        (("wta_balanced_75", 5, 4, None), ("wta_balanced_75", 5, 1, None)),
        (("wta_balanced_75", 5, 4, None), ("wta_balanced_75", 0, 1, None)),
        (("wta_balanced_75", 5, 8, None), ("wta_balanced_75", 5, 4, None)),
        (("mcl_balanced_60", 5, 4, "hard"), ("direct_balanced_60", 0, 1, None)),
        (("mcl_balanced_60", 5, 8, "hard"), ("direct_balanced_60", 0, 1, None)),
        (("mcl_balanced_60", 5, 1, None), ("direct_balanced_60", 0, 1, None)),
        *(
            ((f"{v}_balanced{d}_long", *cell), (f"{v}_balanced{d}", *cell))
            for d in ("_50", "")
            for v, cell in (("direct", (0, 1, None)), ("mcl", (5, 4, "hard")))
        ),
        *(
            ((f"mcl_balanced{d}_long", *cell), (f"direct_balanced{d}_long", 0, 1, None))
            for d in ("_50", "")
            for cell in ((5, 4, "hard"), (5, 8, "hard"), (5, 1, None))
        ),
        *(
            ((arm, *a), (arm, *b))
            for arm in (
                "mcl",
                "mcl_balanced",
                "mcl_balanced_50",
                "mcl_balanced_75",
                "mcl_balanced_60",
                "mcl_balanced_long",
                "mcl_balanced_50_long",
            )
            for a, b in (
                ((5, 4, COHERENT), (5, 4, "hard")),
                ((5, 8, COHERENT), (5, 8, "hard")),
                *WIDTH_PAIRS,
            )
        ),
    ]
    lines = lay.pair_lines(pooled, pairs)
    if lines:
        md += ["", "Paired tests (same evaluation seeds):", "", *lines]
    md += route_section(lay, routes, "obstacle_routes")
    md += _demos_section(lay, pooled)
    md += _oracle_section(lay)
    atomic_write_text(lay.report / "obstacle_routes.md", "\n".join(md) + "\n")
    _plot(lay, pooled, n)


DEMO_COUNTS = ((50, "_50"), (60, "_60"), (75, "_75"), (100, ""))
"""The balanced arms of session 23's 3000-step recipe by demo count (arm name suffixes)."""
DEMO_CELLS = (
    ("direct (0, 1)", "direct_balanced", (0, 1, None)),
    ("MCL (5, 4) hard", "mcl_balanced", (5, 4, "hard")),
    ("MCL (5, 1)", "mcl_balanced", (5, 1, None)),
    ("MCL bypass (0, 1)", "mcl_balanced", (0, 1, None)),
)
"""The lines of the success-vs-demos figure: label, arm prefix, cell."""


def _by_demos(lay: Layout, pooled: dict) -> dict[str, list[int | None]]:
    """Pooled successes of :data:`DEMO_CELLS` at each of :data:`DEMO_COUNTS` (None: not run)."""
    out = {}
    for label, prefix, cell in DEMO_CELLS:
        keys = [(prefix + suffix, *cell) for _, suffix in DEMO_COUNTS]
        out[label] = [lay.successes(pooled, key) if key in pooled else None for key in keys]
    return out


def _demos_section(lay: Layout, pooled: dict) -> list[str]:
    """Markdown: the 3000-step balanced arms' successes by demo count (and the figure)."""
    series = _by_demos(lay, pooled)
    if not any(w is not None for wins in series.values() for w in wins):
        return []
    counts = [d for d, _ in DEMO_COUNTS]
    n = lay.episodes * len(lay.seeds)
    md = [
        "",
        "## Success by demo count (balanced demos, 3000 steps)",
        "",
        "The first 50, 60, 75 or all 100 demos of the balanced set, each arm's pooled successes "
        f"of {n}; the direct failure rate decides whether a demo "
        "count is a headroom setting (at least 10 %). Figure: `obstacle_routes_demos.png`.",
        "",
        "| cell | " + " | ".join(f"{d} demos" for d in counts) + " |",
        "|---|" + "---|" * len(counts),
    ]
    for label, wins in series.items():
        md.append(f"| {label} | " + " | ".join("-" if w is None else str(w) for w in wins) + " |")
    direct = series["direct (0, 1)"]
    md.append(
        "| direct failure rate | "
        + " | ".join("-" if w is None else f"{100 * (n - w) / n:.1f} %" for w in direct)
        + " |"
    )
    plot_success_lines(
        lay.report / "obstacle_routes_demos.png",
        counts,
        series,
        n,
        title="PickCubeObstacle, balanced two-route demos (3000 steps)",
        xlabel="demonstrations",
    )
    return md


def _plot(lay: Layout, pooled: dict, n: int) -> None:
    lay.plot(
        pooled,
        lay.report / "obstacle_routes.png",
        "PickCubeObstacle, two-route demonstrations",
        f"success once ({n} episodes: {len(lay.seeds)} seeds x {lay.episodes}; 95 % Wilson)",
    )


def study_main(
    doc: str,
    arms: Mapping[str, Arm],
    layout: Callable[[bool], ArmStudy],
    demo_set: str,
    report: Callable[..., None],
    read: Callable[[np.ndarray], dict],
    report_name: str,
) -> None:
    """The command line both obstacle studies share: ``--arms``, ``--seeds``, ``--quick``,
    ``--report-only``, ``--diagnose`` and ``--check-average``; trains and evaluates the arms
    (``demo_set``'s longest demo sets the episode), then writes the report."""
    parser = argparse.ArgumentParser(description=doc.split("\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument(
        "--arms", default=",".join(arms), help=f"of {', '.join(arms)}, in this order"
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="train and evaluate only these training seeds, e.g. '0,2' (default: all); "
        "two processes with disjoint seeds can share the work",
    )
    parser.add_argument(
        "--diagnose",
        action="store_true",
        help="also the route diagnostics of --arms (cached per cell; other arms' caches are read)",
    )
    parser.add_argument(
        "--check-average",
        type=int,
        nargs="?",
        const=20,
        default=None,
        metavar="SEEDS",
        help="plan both routes on seeds 0..SEEDS-1 (default 20) and replay their mean, then stop",
    )
    args = parser.parse_args()
    lay = layout(args.quick)
    try:
        chosen = parse_arms(args.arms, arms)
        run_seeds = parse_seeds(args.seeds, lay.seeds)
    except ValueError as err:
        parser.error(str(err))
    if args.check_average is not None:
        if args.check_average < 1:
            parser.error(f"--check-average needs at least 1 seed, got {args.check_average}")
        print(check_average(lay, range(args.check_average), report_name))
        return
    if not args.report_only:
        lay.ensure_demos(demo_set)  # its longest demo sets the episode
        lay.run_arms(chosen, run_seeds, lay.cells, after_cell=lambda: report(lay, list(arms)))
    # roll out the diagnostics of the arms asked for; the others' caches are read as they are
    routes = [
        row
        for arm in arms
        for row in diagnose(lay, [arm], rollout=args.diagnose and arm in chosen, read=read)
    ]
    report(lay, list(arms), routes)
    print(f"wrote {lay.report / f'{report_name}.md'}")


def main() -> None:
    study_main(__doc__, ARMS, Layout, "two_route", report, route_of, "obstacle_routes")


if __name__ == "__main__":
    main()
