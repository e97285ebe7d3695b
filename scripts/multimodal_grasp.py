"""Can latent paths pick between modes? PickCube with two-grasp demonstrations (issue 9).

Every test-time-scaling result so far (``docs/results/``) was measured on motion-planned demos,
which are unimodal: ManiSkill's planner always takes the grasp with the smallest wrist turn, so
a regression head has one answer to learn and there is nothing for M paths to choose between.
The issue's reasoning for paths ("paths can pick between modes instead of averaging them")
needs demonstrations with more than one way to act from the same state. Here each demo seed's
grasp is a coin flip (``mpcot demos --grasp-modes 2``): ManiSkill's grasp, or the equally good
one across the cube's other pair of faces (a 45-90 degree wrist turn). Control is
``pd_ee_delta_pose`` (the wrist turn is an action), features ``pickcube_pose`` (the relative
features plus the gripper's and the cube's orientation and the arm joints), 100 demos; the
evaluation episode is 1.2 x the longest demo (``task.max_episode_steps``), as the second grasp
takes longer than PickCube's 100-step horizon.

Arms (three training seeds each, checkpoints chosen on 50 validation seeds every 500 steps):

- ``direct``: the direct policy (L1 regression: the per-dimension median of the two modes).
- ``wta``: MPCoT with the project's design (``geometry_wta_deep``: winner-takes-all branch BC
  plus BC on the soft aggregate), chosen at (5, 8) soft.
- ``mcl``: multiple-choice learning proper: winner-takes-all branch BC only (no BC on the
  aggregate, which pulls every path to the median), hard selection of the scorer's top path
  (``ablation.aggregation=hard``), chosen at (5, 4).
- ``mcl_long``: ``mcl`` trained for 6000 steps instead of 3000 (learning-rate decay over 6000).
- ``direct_unimodal``: the control, the direct policy on 100 demos of the planner's own grasp
  in the same control mode and features: what the direct policy loses to multimodality.

``--tag coherent`` (session 21) re-trains ``direct`` and ``mcl`` (the same recipe and seeds) and
evaluates ``mcl``, in this order, at (5, 4) hard, (5, 4) and (5, 8) with *coherent* chunk
selection (``mpcot eval --selection coherent``: the scorer's top path at an episode's start,
then at every chunk the path that continues the chunk just executed, so that a policy whose
paths hold the two grasps keeps to one instead of switching between chunks), and (5, 1), and
runs the ``direct_unimodal`` control after them (session 20 did not reach it), then ``mcl`` at
(5, 8) hard and ``mcl_long`` (``mcl`` trained 6000 steps: every ``mcl`` run's best validation
step was its last) at (5, 4) and (5, 8) hard, (5, 8) coherent and (5, 1); the report is
``docs/results/multimodal_grasp_coherent.{csv,md,png}``. Last come ``mcl`` at (0, 1) and the
project's ``wta`` design (aggregate BC kept, soft aggregation) at (5, 8) soft, (5, 1), (0, 1) and
(5, 8) coherent.

Evaluation: 100 seeds (10000-10099) per training seed, the same for every cell; MPCoT at
(0, 1), (5, 1), (5, 4) soft and hard, (5, 8) soft and hard. Writes
``docs/results/multimodal_grasp.{csv,md,png}`` (pooled and per-seed successes, Wilson intervals,
McNemar tests on the same seeds). Resumable: demos, training and every cell check the disk first.

Diagnostics (``--diagnose``, after the cells): which grasp each policy takes. On the first 30
evaluation seeds per training seed the episodes are rolled out again and, at the first grasp,
the wrist turn since the start (folded to +-90 degrees: under 45 is the planner's own grasp,
over 45 the other) and the gripper-to-cube yaw offset (folded to 0-45 degrees: 0 is across two
faces, 45 across the diagonal, what averaging the two grasps would give) are read from the
state; the same measure recovers every demo's recorded mode. Writes
``docs/results/multimodal_grasp_modes.csv`` (one row per episode) and a table in the report.

Usage::

    nice .venv/bin/python scripts/multimodal_grasp.py                # ~2 h on 2 cores
    nice .venv/bin/python scripts/multimodal_grasp.py --arms direct,mcl  # in this order
    nice .venv/bin/python scripts/multimodal_grasp.py --tag coherent --diagnose  # session 21
    .venv/bin/python scripts/multimodal_grasp.py --report-only
    .venv/bin/python scripts/multimodal_grasp.py --quick             # a few-minute smoke run
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import numpy as np

from mpcot_rl.arm_study import COHERENT, Arm, ArmStudy, DemoSet, parse_seeds
from mpcot_rl.metrics import atomic_write_text, mcnemar_text, write_rows_csv
from mpcot_rl.study import DESIGN_CANDIDATES

TASK, DEMOS, SEEDS = "PickCube", 100, (0, 1, 2)
CONTROL = "pd_ee_delta_pose"
COMMON = (
    f"task.control_mode={CONTROL}",
    "task.state_features=pickcube_pose",
)
MCL = (*DESIGN_CANDIDATES["geometry_wta_deep"], "loss.lambda_bc=0.0", "ablation.aggregation=hard")
"""Multiple-choice learning's overrides (the ``mcl`` arm; ``mcl_long`` trains it longer)."""
ARMS: dict[str, Arm] = {
    "direct": Arm("direct", "two_grasp"),
    "wta": Arm("mpcot", "two_grasp", DESIGN_CANDIDATES["geometry_wta_deep"], (5, 8)),
    "mcl": Arm("mpcot", "two_grasp", MCL, (5, 4)),
    "mcl_long": Arm(
        "mpcot", "two_grasp", (*MCL, "optim.steps=6000", "optim.decay_steps=6000"), (5, 4)
    ),
    "direct_unimodal": Arm("direct", "one_grasp"),
}
"""Each arm (:class:`~mpcot_rl.arm_study.Arm`): variant, demo set, overrides and the budget its
checkpoints are chosen at."""
DATA = {
    "two_grasp": DemoSet("multimodal", grasp_modes=2),
    "one_grasp": DemoSet("multimodal_one_grasp"),
}
"""The demo sets: each seed's grasp a coin flip between two, and the planner's own grasp only."""
TAGS: dict[str, dict] = {
    "": dict(arms=("direct", "wta", "mcl", "direct_unimodal"), cells={}, diag={}),
    "coherent": dict(
        arms=("direct", "mcl", "direct_unimodal", "mcl_long", "wta"),
        cells={
            "mcl": (
                (5, 4, "hard"),
                (5, 4, COHERENT),
                (5, 8, COHERENT),
                (5, 1, None),
                (5, 8, "hard"),
                (0, 1, None),
            ),
            "mcl_long": ((5, 4, "hard"), (5, 8, "hard"), (5, 8, COHERENT), (5, 1, None)),
            "wta": ((5, 8, "soft"), (5, 1, None), (0, 1, None), (5, 8, COHERENT)),
        },
        diag={"mcl": ((5, 4, "hard"), (5, 4, COHERENT)), "mcl_long": ((5, 4, "hard"),)},
    ),
}
"""Each study (``--tag``): its arms, and per arm the cells and diagnostic cells that replace
:data:`MPCOT_CELLS` and :data:`DIAG_CELLS`; its report is ``multimodal_grasp{_tag}``. ``""`` is
session 20's study; ``"coherent"`` (session 21) re-trains ``direct`` and ``mcl`` with the same
recipe and seeds and evaluates ``mcl`` with coherent chunk selection."""
MPCOT_CELLS = ((5, 4, "hard"), (5, 4, "soft"), (5, 1, None), (5, 8, "hard"), (5, 8, "soft"))
MPCOT_CELLS += ((0, 1, None),)
"""The MPCoT cells (K, M, aggregation; None: the checkpoint's own, a single path), in the
order they are run: each cell for every training seed before the next, so that a stopped
run leaves whole cells."""
DIAG_CELLS = ((5, 1, None), (5, 4, "soft"), (5, 4, "hard"))
"""The MPCoT cells the grasp diagnostics roll out again (direct: its (0, 1))."""
DIAG_EPISODES = 30


class Layout(ArmStudy):
    """The study's :class:`~mpcot_rl.arm_study.ArmStudy`; ``tag`` picks the cells (:data:`TAGS`)."""

    def __init__(self, quick: bool, tag: str = "") -> None:
        super().__init__(
            "multimodal",
            TASK,
            CONTROL,
            ARMS,
            DATA,
            design_prefix="mm",
            horizon_data="two_grasp",
            common=COMMON,
            demos=DEMOS,
            seeds=SEEDS,
            quick=quick,
        )
        self.tag = tag

    def cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        if self.is_direct(arm):
            return [(0, 1, None)]
        return list(TAGS[self.tag]["cells"].get(arm, MPCOT_CELLS))

    def diag_cells(self, arm: str) -> list[tuple[int, int, str | None]]:
        if self.is_direct(arm):
            return [(0, 1, None)]
        return list(TAGS[self.tag]["diag"].get(arm, DIAG_CELLS))


def _closing_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (degrees) of the gripper's closing axis (the TCP frame's y axis), wxyz quaternions."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.degrees(np.arctan2(1 - 2 * (x * x + z * z), 2 * (x * y - w * z)))


def _box_yaw(q: np.ndarray) -> np.ndarray:
    """Yaw (degrees) of the cube's x axis, wxyz quaternions."""
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.degrees(np.arctan2(2 * (x * y + w * z), 1 - 2 * (y * y + z * z)))


def _fold(deg: np.ndarray | float, period: float) -> np.ndarray | float:
    return (deg + period / 2) % period - period / 2


def grasp_of(state: np.ndarray) -> dict:
    """The first grasp of an episode's raw PickCube states ``[T, 42]``: mode, turn, offset.

    ``is_grasped`` (index 18) reads true at the reset, so the grasp is its first rise after it.
    """
    grasped = state[:, 18] > 0.5
    rises = np.nonzero(grasped[1:] & ~grasped[:-1])[0] + 1
    if len(rises) == 0:
        return dict(grasped=0, mode="none", turn_deg="", offset_deg="")
    t = int(rises[0])
    tcp, cube = _closing_yaw(state[:, 22:26]), _box_yaw(state[:, 32:36])
    turn = float(_fold(tcp[t] - tcp[0], 180.0))  # the two fingers are alike
    offset = abs(float(_fold(tcp[t] - cube[t], 90.0)))  # the cube's faces repeat every 90
    return dict(
        grasped=1,
        mode="own" if abs(turn) < 45 else "other",
        turn_deg=round(turn, 1),
        offset_deg=round(offset, 1),
    )


def action_jumps(actions: np.ndarray, horizon: int) -> dict:
    """Mean absolute change of the executed action ``[T, A]`` into the first step of each chunk
    (``boundary_jump``, steps H, 2H, ...) and into every other step (``within_jump``): a policy
    that switches grasp mode between chunks jumps at the boundaries."""
    step = np.abs(np.diff(actions, axis=0)).mean(-1)  # step[t - 1]: the change into step t
    at = np.arange(1, len(actions)) % horizon == 0
    return dict(
        boundary_jump=round(float(step[at].mean()), 4) if at.any() else "",
        within_jump=round(float(step[~at].mean()), 4) if (~at).any() else "",
    )


@functools.cache
def _chunk_horizon(policy: Path) -> int:
    """A checkpoint's chunk horizon, from its ``config.json`` (read once per checkpoint)."""
    config = json.loads((policy / "config.json").read_text())
    return int(config.get("config", config)["horizon"])


def _episode_grasp(episode, policy: Path) -> dict:
    """:func:`grasp_of` and :func:`action_jumps` of one rolled-out episode."""
    got = grasp_of(episode["observation", "state"].numpy())
    got.update(action_jumps(episode["action"].numpy(), _chunk_horizon(policy)))
    return got


def diagnose(lay: Layout, arms: list[str], rollout: bool = True) -> list[dict]:
    """Per-episode grasps of every finished run's diagnostic cells (cached per cell); without
    ``rollout`` only the cells already cached."""
    episodes = 2 if lay.quick else DIAG_EPISODES
    return lay.rollouts(arms, lay.diag_cells, episodes, _episode_grasp, "_grasps.json", rollout)


ORACLE_RUNS = {
    "path_oracle_multimodal_mcl.csv": "--budget 5,4 --lookahead 1,3",
    "path_oracle_multimodal_mcl_M8.csv": "--budget 5,8 --lookahead 1",
}
"""``scripts/path_oracle.py``'s rows for the ``mcl`` checkpoints (in the report folder), and the
budget and lookahead options that wrote each."""


def _oracle_section(lay: Layout) -> list[str]:
    """Markdown: the ground-truth oracle over ``mcl``'s paths (``scripts/path_oracle.py`` rows,
    from the :data:`ORACLE_RUNS` files that exist), per (K, M, L), paired with the checkpoint's
    own hard cell at that budget and the direct policy of the same training seed on the same
    evaluation seeds."""
    from mpcot_rl.metrics import read_rows_csv

    runs = " ".join(f"$R/design-mm-mcl-s{s}/policy_best" for s in lay.seeds)
    rows, commands = [], []
    for name, options in ORACLE_RUNS.items():
        got = read_rows_csv(lay.report / name)
        if got:
            rows += got
            commands.append(
                f"`nice .venv/bin/python scripts/path_oracle.py {runs} {options} --episodes 30 "
                f"--out docs/results/{name}`"
            )
    if not rows:
        return []
    out = [
        "",
        "## A perfect scorer among the MCL paths (ground-truth oracle)",
        "",
        "At every chunk boundary the simulator state is restored and each of the M branch "
        "chunks is executed; the episode goes on with the branch of best ground truth "
        "(L = 1: ManiSkill's normalised dense reward after the branch's chunk, or success; "
        "L = 3: after the branch, two more chunks of the checkpoint itself). Not deployable: an "
        "upper bound for a scorer that judges these paths by that ground truth. "
        "`R=outputs/multimodal/runs/PickCube-100`, then " + ", ".join(commands) + "; paired on "
        "the same seeds with the checkpoint's own hard cell at that budget and the direct policy "
        "of the same training seed.",
        "",
        "| (K, M) | L | oracle | own hard | direct (0, 1) | oracle vs own | oracle vs direct "
        "| scorer's top-1 agreement with the oracle (chance) | best - worst branch progress |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    units = sorted({(int(r["K"]), int(r["M"]), int(r["lookahead"])) for r in rows})
    for k, m, la in units:
        unit = [r for r in rows if (int(r["K"]), int(r["M"]), int(r["lookahead"])) == (k, m, la)]
        paired, firsts = lay.oracle_pairs(unit, "mcl", "direct", (k, m))
        orc, own, direct = paired["oracle"], paired["own"], paired["direct"]
        agree = [float(r["top1_agreement"]) for r in firsts]
        chance = [float(r["chance"]) for r in firsts]
        spread = [float(r["progress_spread"]) for r in firsts]
        if not orc:
            continue
        agreement = " / ".join(f"{a:.2f} ({c:.2f})" for a, c in zip(agree, chance, strict=True))
        out.append(
            f"| ({k}, {m}) | {la} | {sum(orc)} / {len(orc)} | {sum(own)} | {sum(direct)} "
            f"| {mcnemar_text(orc, own)} | {mcnemar_text(orc, direct)} | {agreement} | "
            + " / ".join(f"{x:.3f}" for x in spread)
            + " |"
        )
    return out


def _grasp_table(lay: Layout, rows: list[dict], per_seed: int) -> list[str]:
    if not rows:
        return []
    out = [
        "",
        "## Which grasp each policy takes",
        "",
        f"First {per_seed} evaluation seeds per training seed, rolled out again; at the "
        "first grasp, the wrist turn since the start (under 45 degrees: the planner's own "
        "grasp, over: the other) and the gripper-to-cube yaw offset (0: across two faces, 45: "
        "across the diagonal). Successes are of these episodes. On the 100 demos the same "
        "measure gives every recorded mode and offsets of at most 1 degree. The action jumps "
        "are the mean absolute change of the executed action (env units, per dimension) into "
        "the first step of each chunk and into the other steps: a policy that changes its mind "
        "between chunks jumps at the chunk starts.",
        "",
        "| cell | episodes | no grasp | own grasp | other grasp | offset > 15 deg | "
        "successes | successes with offset > 15 deg | action jump at chunk starts | "
        "action jump within chunks |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    groups: dict[tuple, list[dict]] = {}
    for r in rows:
        agg = None if r["aggregation"] == "single" else r["aggregation"]
        groups.setdefault((r["arm"], r["K"], r["M"], agg), []).append(r)
    for key, rs in groups.items():
        off = [r for r in rs if r["grasped"] and r["offset_deg"] > 15]
        out.append(
            f"| {lay.name(key)} | {len(rs)} | {sum(r['mode'] == 'none' for r in rs)} | "
            f"{sum(r['mode'] == 'own' for r in rs)} | {sum(r['mode'] == 'other' for r in rs)} | "
            f"{len(off)} | {sum(r['success_once'] for r in rs)} | "
            f"{sum(r['success_once'] for r in off)} | {_mean(rs, 'boundary_jump')} | "
            f"{_mean(rs, 'within_jump')} |"
        )
    return out


def _mean(rows: list[dict], key: str) -> str:
    values = [r[key] for r in rows if r.get(key, "") != ""]
    return f"{np.mean(values):.3f}" if values else "-"


def report(lay: Layout, grasps: list[dict] | None = None) -> None:
    tag = lay.tag
    arms = list(TAGS[tag]["arms"])
    stem = "multimodal_grasp" + (f"_{tag}" if tag else "")
    commit = lay.commit()
    lay.report.mkdir(parents=True, exist_ok=True)
    rows, pooled = lay.outcomes(arms, lay.cells)
    if not rows:
        return
    lay.write_csv(rows, lay.report / f"{stem}.csv")

    n = lay.episodes * len(lay.seeds)
    md = [
        "# Two-grasp PickCube: can latent paths pick between modes? (issue 9)",
        "",
        "Regenerate: `nice .venv/bin/python scripts/multimodal_grasp.py"
        + (f" --tag {tag}" if tag else "")
        + f"` (commit `{commit}`). "
        f"{lay.demos} delta-pose demos per set, each seed's grasp a coin flip between "
        "ManiSkill's and the one across the other faces (`mpcot demos --grasp-modes 2`; the "
        "`direct_unimodal` control: the planner's own grasp only), features `pickcube_pose`, "
        f"episodes of {lay.horizon()} steps, checkpoints chosen on {lay.val_episodes} validation "
        f"seeds every {lay.val_every} steps, {lay.episodes} evaluation seeds from 10000 per "
        "training seed (the same for every cell). Arms are described in the script's docstring.",
        "",
    ]
    direct_key = ("direct", 0, 1, None)
    md += lay.success_table(pooled, lambda key: direct_key, "vs direct (McNemar)")
    pairs = []
    md += ["", "Paired tests within an MPCoT checkpoint (same seeds):", ""]
    for arm in arms:
        if lay.is_direct(arm):
            continue
        for a, b in (
            ((5, 4, COHERENT), (5, 4, "hard")),
            ((5, 4, COHERENT), (5, 1, None)),
            ((5, 8, COHERENT), (5, 4, COHERENT)),
            ((5, 8, COHERENT), (5, 8, "hard")),
            ((5, 4, "hard"), (5, 4, "soft")),
            ((5, 8, "hard"), (5, 8, "soft")),
            ((5, 4, "hard"), (5, 1, None)),
            ((5, 8, "hard"), (5, 4, "hard")),
            ((5, 4, "hard"), (0, 1, None)),
            ((5, 8, "soft"), (0, 1, None)),
            ((5, 8, "soft"), (5, 1, None)),
            ((5, 8, COHERENT), (5, 8, "soft")),
        ):
            pairs.append(((arm, *a), (arm, *b)))
    md += lay.pair_lines(pooled, pairs)
    longer = lay.pair_lines(
        pooled, ((("mcl_long", *c), ("mcl", *c)) for c in lay.cells("mcl_long"))
    )
    if longer:
        md += ["", "Trained 6000 vs 3000 steps (the same training and evaluation seeds):", ""]
        md += longer
    if grasps:
        write_rows_csv(lay.report / f"{stem}_modes.csv", grasps, list(grasps[0]))
        md += _grasp_table(lay, grasps, 2 if lay.quick else DIAG_EPISODES)
    if tag == COHERENT:
        md += _oracle_section(lay)
    atomic_write_text(lay.report / f"{stem}.md", "\n".join(md) + "\n")
    _plot(lay, pooled, n, stem)


def _plot(lay: Layout, pooled: dict, n: int, stem: str) -> None:
    lay.plot(
        pooled,
        lay.report / f"{stem}.png",
        "PickCube, two-grasp demonstrations",
        f"success once ({n} episodes: 3 training seeds x {lay.episodes}; 95 % Wilson bars)",
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--report-only", action="store_true")
    parser.add_argument(
        "--tag",
        default="",
        choices=list(TAGS),
        help="which study: '' (session 20's arms) or 'coherent' (session 21: coherent cells)",
    )
    parser.add_argument(
        "--arms", default=None, help=f"of {', '.join(ARMS)} (default: the tag's, in order)"
    )
    parser.add_argument(
        "--seeds",
        default=None,
        help="train and evaluate only these training seeds, e.g. '0,2' (default: all); "
        "two processes with disjoint seeds can share the work",
    )
    parser.add_argument(
        "--diagnose", action="store_true", help="also the grasp diagnostics (cached per cell)"
    )
    args = parser.parse_args()
    arms = (
        list(TAGS[args.tag]["arms"])
        if args.arms is None
        else [a for a in args.arms.split(",") if a]
    )
    bad = [a for a in arms if a not in ARMS]
    if bad:
        parser.error(f"unknown arms {bad}; choose from {', '.join(ARMS)}")
    lay = Layout(args.quick, args.tag)
    try:
        run_seeds = parse_seeds(args.seeds, lay.seeds)
    except ValueError as err:
        parser.error(str(err))
    if not args.report_only:
        lay.ensure_demos("two_grasp")  # its longest demo sets the episode
        lay.run_arms(arms, run_seeds, lay.cells, after_cell=lambda: report(lay))
    grasps = diagnose(lay, list(TAGS[args.tag]["arms"]), rollout=args.diagnose)
    report(lay, grasps)
    print(f"wrote {lay.report / ('multimodal_grasp' + (f'_{args.tag}' if args.tag else ''))}.md")


if __name__ == "__main__":
    main()
