"""A second obstacle task: two routes round a box, then a stack (issue 9).

``scripts/obstacle_routes.py`` found one headroom setting (PickCubeObstacle from 75 balanced
demos) where multiple-choice-trained paths more than halve the direct policy's failures; the
issue asks for two. This study runs the same protocol on a second task with the same
multimodality and a longer, harder tail: ``StackCubeObstacle`` (:mod:`mpcot_rl.envs.obstacle`),
StackCube with the box in front of the red cube and the green cube behind it. Each demo seed's
route passes the box on the left or the right, alternating by seed (``mpcot demos
--grasp-modes 2 --mode-assignment alternate``); the mean of a seed's two plans runs into the box
(``--check-average``). Control ``pd_ee_delta_pos``, StackCube's recipe (features
``stackcube_relative``); the evaluation episode is 1.2 x the longest demo.

Arms (three training seeds each, checkpoints chosen on 50 validation seeds every 500 steps;
decided before any was trained, session 25):

- ``direct``: the direct policy from 100 demos (L1 regression), PickCubeObstacle's recipe.
- ``mcl``: multiple-choice learning (winner-takes-all branch BC only, hard choice of the
  scorer's top path), chosen at (5, 4) hard, as ``obstacle_routes.py``'s ``mcl_balanced``;
  cells (5, 4) hard, (5, 8) hard, (5, 1), (0, 1).
- ``direct_50``, ``mcl_50``: the same from the set's first 50 demos.

Evaluation: 100 seeds (10000-10099) per training seed, the same for every cell. Writes
``docs/results/stack_obstacle_routes.{csv,md,png}`` and, with ``--diagnose`` (the first 30
evaluation seeds per training seed rolled out again), ``stack_obstacle_routes_routes.csv``: the
side each episode's gripper passes the box, and where each failure stopped (blocked by the box,
past it but never lifting cube A, lifted but not stacked; StackCube's state has no grasp flag,
so "grasped" reads "lifted at least 1 cm"). Resumable: demos, training and every cell check
the disk.

Usage::

    nice .venv/bin/python scripts/stack_obstacle_routes.py --check-average   # ~1 min
    nice .venv/bin/python scripts/stack_obstacle_routes.py                   # ~2 h on 2 cores
    nice .venv/bin/python scripts/stack_obstacle_routes.py --arms direct,mcl
    .venv/bin/python scripts/stack_obstacle_routes.py --report-only --diagnose
    .venv/bin/python scripts/stack_obstacle_routes.py --quick                # a smoke run
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from mpcot_rl.arm_study import WIDTH_PAIRS, Arm, ArmStudy, DemoSet
from mpcot_rl.envs.obstacle import route_of as obstacle_route_of
from mpcot_rl.metrics import atomic_write_text

sys.path.insert(0, str(Path(__file__).resolve().parent))
import obstacle_routes as pick  # the PickCubeObstacle study: its shared pieces

TASK, DEMOS, SEEDS = "StackCubeObstacle", 100, (0, 1, 2)
CONTROL = "pd_ee_delta_pos"
ARMS: dict[str, Arm] = {
    "direct": Arm("direct", "balanced"),
    "mcl": Arm("mpcot", "balanced", pick.MCL, (5, 4)),
    "direct_50": Arm("direct", "balanced", demos=DEMOS // 2),
    "mcl_50": Arm("mpcot", "balanced", pick.MCL, (5, 4), demos=DEMOS // 2),
}
"""Each arm (:class:`~mpcot_rl.arm_study.Arm`): variant, demo set, overrides, the budget its
checkpoints are chosen at, and how many demos it trains on (the ``_50`` arms: the first 50)."""
DATA = {"balanced": DemoSet("stack_obstacle", grasp_modes=2, mode_assignment="alternate")}
"""The demo set: routes alternating by seed (``--mode-assignment alternate``)."""
MPCOT_CELLS = ((5, 4, "hard"), (5, 8, "hard"), (5, 1, None), (0, 1, None))
"""The MPCoT cells (K, M, aggregation; None: a single path), in the order they are run."""
DIAG_CELLS = ((5, 4, "hard"), (5, 1, None), (0, 1, None))
#: raw StackCube state (48-D) indices: TCP position, cube A position
_TCP, _CUBE_A = slice(18, 21), slice(25, 28)
REPORT = "stack_obstacle_routes"


class Layout(ArmStudy):
    """The study's :class:`~mpcot_rl.arm_study.ArmStudy`: its arms, demo set and cells."""

    def __init__(self, quick: bool) -> None:
        super().__init__(
            "stack_obstacle",
            TASK,
            CONTROL,
            ARMS,
            DATA,
            design_prefix="so",
            demos=DEMOS,
            seeds=SEEDS,
            quick=quick,
        )

    def cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        return [(0, 1, None)] if self.is_direct(arm) else list(MPCOT_CELLS)

    def diag_cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        return [(0, 1, None)] if self.is_direct(arm) else list(DIAG_CELLS)


def route_of(state: np.ndarray) -> dict:
    """The route and outcome of one episode from its raw StackCube states ``[T, 48]``
    (:func:`mpcot_rl.envs.obstacle.route_of` on the TCP and cube A positions; no grasp flag,
    so ``grasped`` is "cube A lifted at least 1 cm").

    Examples:
        >>> s = np.zeros((3, 48)); s[:, 25] = -0.17          # cube A at x = -0.17, box at -0.08
        >>> s[:, 18] = [0.0, -0.08, -0.15]; s[:, 19] = [0.0, -0.16, -0.16]
        >>> route_of(s)["route"], route_of(s)["grasped"]
        ('right', 0)
    """
    return obstacle_route_of(state[:, _TCP], state[:, _CUBE_A])


def _direct_of(arm: str) -> tuple:
    """The direct cell trained on ``arm``'s demos."""
    return ("direct_50" if ARMS[arm].demos else "direct", 0, 1, None)


def report(lay: Layout, arms: list[str], routes: list[dict] | None = None) -> None:
    commit = lay.commit()
    lay.report.mkdir(parents=True, exist_ok=True)
    rows, pooled = lay.outcomes(arms, lay.cells)
    if not rows:
        return
    lay.write_csv(rows, lay.report / f"{REPORT}.csv")
    n = lay.episodes * len(lay.seeds)
    md = [
        "# StackCubeObstacle: two routes round a box, then a stack (issue 9)",
        "",
        f"Regenerate: `nice .venv/bin/python scripts/stack_obstacle_routes.py` (commit "
        f"`{commit}`). {lay.demos} `pd_ee_delta_pos` demos (the `_50` arms: the first 50), each "
        "seed's route round the box alternating between left and right (`mpcot demos "
        "--grasp-modes 2 --mode-assignment alternate`), features `stackcube_relative`, episodes "
        f"of {lay.horizon()} steps, checkpoints chosen on {lay.val_episodes} validation seeds "
        f"every {lay.val_every} steps, {lay.episodes} evaluation seeds from 10000 per training "
        "seed (the same for every cell). Arms are described in the script's docstring.",
    ]
    md += pick.premise_lines(lay, REPORT)
    md += ["", "The last column pairs each MPCoT cell with the direct policy on the same demos."]
    md += [""]
    md += lay.success_table(
        pooled,
        lambda key: None if lay.is_direct(key[0]) else _direct_of(key[0]),
        "vs direct (McNemar, same seeds)",
    )
    pairs = [
        *(
            ((arm, *cell), _direct_of(arm))
            for arm in ("mcl", "mcl_50")
            for cell in ((5, 4, "hard"), (5, 8, "hard"), (5, 1, None), (0, 1, None))
        ),
        *(((arm, *a), (arm, *b)) for arm in ("mcl", "mcl_50") for a, b in WIDTH_PAIRS),
    ]
    lines = lay.pair_lines(pooled, pairs)
    if lines:
        md += ["", "Paired tests (same evaluation seeds):", "", *lines]
    md += pick.route_section(
        lay,
        routes,
        REPORT,
        ' Here the goal is the stack, and "grasped" reads "cube A lifted at least 1 cm" '
        "(StackCube's state has no grasp flag).",
    )
    atomic_write_text(lay.report / f"{REPORT}.md", "\n".join(md) + "\n")
    lay.plot(
        pooled,
        lay.report / f"{REPORT}.png",
        "StackCubeObstacle, two-route demonstrations",
        f"success once ({n} episodes: {len(lay.seeds)} seeds x {lay.episodes}; 95 % Wilson)",
    )


def main() -> None:
    pick.study_main(__doc__, ARMS, Layout, "balanced", report, route_of, REPORT)


if __name__ == "__main__":
    main()
