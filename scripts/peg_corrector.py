"""A memoryless insertion expert for PegInsertionSide, and the ceiling it gives a policy (issue 9).

Session 27 found that the direct PegInsertionSide policies fit the motion-planned demos to a
fraction of a millimetre per step on the demos' own states, and fail in closed loop at the
hole's mouth: they never line the peg up with the hole in front of it, or line it up and do not
push it in (``scripts/peg_insertion.py --validation-phases``). Demos with corrections in them
(DAgger's labels on the policy's own states) need an expert that can act from any state with
the peg in the hand; ManiSkill's motion planner plans from a fresh grasp. This is that expert,
in the demos' ``pd_ee_delta_pose`` actions, read from the raw 43-D state alone:

- the grasp is whatever the hand holds now: the TCP -> peg transform of the current state;
- the target pose of the peg: its axis on the hole's axis and its head ``STANDOFF`` in front
  of the mouth, until the head is within ``LATERAL_TOL`` of the axis there, the axis within
  ``ANGLE_TOL`` of the hole's, or the head is already in the hole; then the head at the hole's
  centre (1.5 cm past ManiSkill's success depth), still on the axis;
- the TCP's target is the peg's target through the grasp; the action moves it there, at most
  ``MAX_STEP`` m and ``MAX_TURN`` rad per control step, gripper closed.

``ceiling`` rolls a checkpoint out on validation seeds alone and with the expert taking over
once the peg is lifted and its head within ``TAKEOVER`` of the mouth (latched until the
episode ends): how much of the policy's failure at the hole the expert recovers, and a check of
the expert itself before any of its labels are trained on. ``collect`` rolls the same hybrid out
on training-range seeds (1000+) and writes the expert's successful segments as a demo set
(HG-DAgger's intervention data), for ``data.extra_paths`` (``headroom_recipes.py``'s
``l1_hole_dagger`` candidate). ``report`` writes ``docs/results/peg_dagger.{md,csv,png}``:
every candidate of :data:`ARMS` and training seed evaluated on the evaluation seeds, paired as
:data:`PAIRS` says and with the peg study's demos-only direct arm (session 28: 36, 30, 24 of 100
with one round of corrections, 11, 12, 22 without).

Usage::

    nice .venv/bin/python scripts/peg_corrector.py ceiling \\
        outputs/headroom/runs/PegInsertionSide-100/design-l1_hole_noise0-s0/policy_best \\
        --episodes 30
    nice .venv/bin/python scripts/peg_corrector.py collect \\
        outputs/headroom/runs/PegInsertionSide-100/design-l1_hole_noise0-s0/policy_best \\
        --episodes 100 --out data/peg_dagger/PegInsertionSide
    # the expert only at the mouth (the policy aligns the peg itself): --takeover 0.01
    nice .venv/bin/python scripts/peg_corrector.py ceiling \\
        outputs/headroom/runs/PegInsertionSide-100/design-l1_hole_dagger-s0/policy_best \\
        --episodes 30 --takeover 0.01
    .venv/bin/python scripts/peg_corrector.py report   # after the evaluations (see ARMS)
"""

from __future__ import annotations

import argparse
import functools
import sys
from pathlib import Path

import torch

from mpcot_rl.envs.tasks import peg_in_hole_frame
from mpcot_rl.evaluation import ExpertHandover

_TCP_P, _TCP_Q = slice(18, 21), slice(21, 25)
_PEG_P, _PEG_Q = slice(25, 28), slice(28, 32)
_HOLE_P, _HOLE_Q = slice(35, 38), slice(38, 42)
STANDOFF = 0.01
"""How far in front of the mouth the head is lined up before the push, metres."""
LATERAL_TOL, ANGLE_TOL = 0.002, 0.01
"""Lined up: the head within 2 mm of the axis (the clearance is 3 mm) and the axis within
0.01 rad of the hole's (3 mm clearance over a 10 cm half length is 0.03 rad)."""
GAIN = 3.0
"""The TCP is commanded ``GAIN`` times its pose error (then clipped to :data:`MAX_STEP`,
:data:`MAX_TURN`): the controller's target is the current pose plus the action, and with a
gain of 1 the arm settled 1-2.4 mm short of its target in front of the mouth (two validation
episodes, first version)."""
MAX_STEP, MAX_TURN = 0.01, 0.05
"""The largest TCP move per control step: 1 cm and 0.05 rad (half the controller's bound)."""
TAKEOVER = 0.10
"""``ceiling``: the expert takes over once the lifted peg's head is this close to the mouth."""
SCALE = 0.1
"""``pd_ee_delta_pose``: an action of 1 is 0.1 m or 0.1 rad."""
ROT_SIGN = -1.0
"""The controller turns the TCP about the world axis by minus the rotation action (measured on
ManiSkill 3's Panda: +0.5 on an axis for three steps turned the TCP by -0.059 rad about that
world axis); ``test_peg_corrector`` checks it on the real controller."""


def insertion_action(state: torch.Tensor, retract: float = 0.0) -> torch.Tensor:
    """The expert's ``pd_ee_delta_pose`` action ``[..., 7]`` for raw states ``[..., 43]``.

    ``retract`` (metres, default 0: off): with the head less than this far into the hole and
    not lined up, back out to the stand-off and line up again instead of pushing (a jammed
    entry, which a push only presses harder); deeper in, the hole guides the peg and the push
    goes on. Measured in session 29, it does not work: taking over at 1 cm from
    ``l1_hole_dagger`` seed 0 with ``retract=0.01`` solved 0 of 30 validation episodes (the
    plain expert 15, the policy alone 12): in the mouth the peg is rarely within the 2 mm /
    0.01 rad of "lined up", so the expert backs out again and again.

    Example:
        >>> s = torch.zeros(43); s[21] = s[28] = s[38] = 1.0    # identity orientations
        >>> s[32], s[33], s[42] = 0.1, 0.02, 0.023              # half length, widths
        >>> s[35] = 0.5; s[25] = s[18] = 0.25                  # head 5 cm short of the mouth
        >>> [round(v, 3) + 0.0 for v in insertion_action(s).tolist()]  # 1 cm on, closed
        [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]
    """
    from mani_skill.utils.geometry.rotation_conversions import (
        matrix_to_axis_angle,
        quaternion_apply,
        quaternion_invert,
        quaternion_multiply,
        quaternion_to_matrix,
    )

    s = state.float()
    half = s[..., 32:33]
    local = peg_in_hole_frame(s)
    head, axis = local[..., :3], local[..., 3:6]
    lateral = head[..., 1:].abs().amax(-1, keepdim=True)
    angle = torch.arccos(axis[..., :1].clamp(-1.0, 1.0))
    inside = (head[..., :1] >= -half) & (lateral <= s[..., 42:43])
    aligned = (lateral <= LATERAL_TOL) & (angle <= ANGLE_TOL)
    lined_up = aligned & (head[..., :1] >= -half - 0.02)
    depth = head[..., :1] + half  # past the mouth (> 0: the head is in the hole)
    jammed = inside & (depth < retract) & ~aligned
    push = (inside & ~jammed) | lined_up
    # the head's target in the hole's frame: in front of the mouth, or at the hole's centre
    x = torch.where(push, torch.zeros_like(half), -half - STANDOFF)
    q_hole = s[..., _HOLE_Q]
    centre = torch.cat([x - half, torch.zeros_like(x), torch.zeros_like(x)], dim=-1)
    peg_p = s[..., _HOLE_P] + quaternion_apply(q_hole, centre)  # the peg's target, world
    peg_q = q_hole
    # the grasp: the TCP in the peg's frame now, carried to the peg's target
    q_peg_inv = quaternion_invert(s[..., _PEG_Q])
    grasp_p = quaternion_apply(q_peg_inv, s[..., _TCP_P] - s[..., _PEG_P])
    grasp_q = quaternion_multiply(q_peg_inv, s[..., _TCP_Q])
    tcp_p = peg_p + quaternion_apply(peg_q, grasp_p)
    tcp_q = quaternion_multiply(peg_q, grasp_q)
    move = GAIN * (tcp_p - s[..., _TCP_P])
    move = move * (MAX_STEP / move.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
    turn_m = quaternion_to_matrix(tcp_q) @ quaternion_to_matrix(s[..., _TCP_Q]).transpose(-1, -2)
    turn = GAIN * matrix_to_axis_angle(turn_m)  # world frame
    turn = turn * (MAX_TURN / turn.norm(dim=-1, keepdim=True).clamp_min(1e-9)).clamp(max=1.0)
    grip = torch.full_like(half, -1.0)
    return torch.cat([move / SCALE, ROT_SIGN * turn / SCALE, grip], dim=-1)


def takes_over(state: torch.Tensor, distance: float = TAKEOVER) -> torch.Tensor:
    """``[..., 1]``: the peg lifted (over 2 cm above its resting height) and its head within
    ``distance`` (default :data:`TAKEOVER`) in front of the mouth, or past it.

    A short ``distance`` leaves the approach and the alignment to the policy and hands over
    only at the mouth, so the expert's corrections start from the states where the policy's own
    alignment ends (the ones session 28 found it stalls in), not from the expert's.

    Example:
        >>> s = torch.zeros(43); s[21] = s[28] = s[38] = 1.0
        >>> s[32], s[33] = 0.1, 0.02; s[35], s[37] = 0.5, 0.1   # mouth at x = 0.4, z = 0.1
        >>> s[25], s[27] = 0.25, 0.1                             # lifted, head 5 cm short
        >>> bool(takes_over(s)), bool(takes_over(s, distance=0.01))
        (True, False)
    """
    local = peg_in_hole_frame(state.float())
    past = local[..., :1] + state[..., 32:33]
    lifted = (state[..., 27:28] - state[..., 33:34]) > 0.02
    return lifted & (past >= -distance)


class InsertionExpertActor(ExpertHandover):
    """The checkpoint's chunked actor until :func:`takes_over` (at ``distance`` from the
    mouth), :func:`insertion_action` (with ``retract``) from then on (latched until the episode
    ends)."""

    def __init__(
        self, actor: torch.nn.Module, distance: float = TAKEOVER, retract: float = 0.0
    ) -> None:
        super().__init__(
            actor,
            functools.partial(takes_over, distance=distance),
            functools.partial(insertion_action, retract=retract),
        )


def _expert_actor(path: str, distance: float = TAKEOVER, retract: float = 0.0) -> torch.nn.Module:
    from mpcot_rl.evaluation import _checkpoint_actor

    return InsertionExpertActor(_checkpoint_actor(path, (0, 1), None), distance, retract)


def _check_distance(distance: float, name: str = "takeover distance") -> float:
    if not 0.0 <= distance <= 0.5:
        raise ValueError(f"{name} must be in [0, 0.5] m, got {distance!r}")
    return float(distance)


def ceiling(
    checkpoint: str, episodes: int, distance: float = TAKEOVER, retract: float = 0.0
) -> str:
    """One line per arm: ``checkpoint`` alone and with the expert taking over at ``distance``
    from the mouth (backing out of a jammed entry shallower than ``retract``), on the first
    ``episodes`` validation seeds, with the exact McNemar test on the pairs."""
    from mpcot_rl.evaluation import checkpoint_trajectories
    from mpcot_rl.metrics import mcnemar_text
    from mpcot_rl.seeds import VALIDATION_SEED_START

    distance = _check_distance(distance)
    retract = _check_distance(retract, "retract depth")
    seeds = list(range(VALIDATION_SEED_START, VALIDATION_SEED_START + episodes))
    got = {}
    for arm, factory in (
        ("policy", None),
        ("policy + expert", functools.partial(_expert_actor, checkpoint, distance, retract)),
    ):
        records, _ = checkpoint_trajectories(
            checkpoint, (0, 1), seeds, actor_factory=factory, keep=lambda seed: False
        )
        got[arm] = [int(r.success_once) for r in sorted(records, key=lambda r: r.seed)]
    a, b = got["policy"], got["policy + expert"]
    return (
        f"{checkpoint}: policy {sum(a)}/{len(a)}, policy + expert at {100 * distance:g} cm"
        f"{f' (retract {100 * retract:g} cm)' if retract else ''} "
        f"{sum(b)}/{len(b)} (only policy / only with the expert: {mcnemar_text(a, b)})"
    )


TAIL = 5
"""``collect``: steps kept after an expert segment's first success."""
SEED_START = 1000
"""``collect``: rollout seeds start here, in the training range (never validation 5000+ or
evaluation 10000+)."""


def expert_segment(takeover: torch.Tensor, success: torch.Tensor) -> tuple[int, int] | None:
    """``[start, end)`` of the expert's part of one hybrid episode: from the first step it
    acts to its first success plus :data:`TAIL`; ``None`` if it never acted or never succeeded
    (a failed correction is no demonstration).

    Examples:
        >>> t = torch.arange(50) >= 10
        >>> expert_segment(t, torch.arange(50) >= 30)
        (10, 36)
        >>> expert_segment(t, torch.zeros(50, dtype=torch.bool)) is None
        True
    """
    acted = takeover.nonzero().reshape(-1)
    won = success.nonzero().reshape(-1)
    if acted.numel() == 0 or won.numel() == 0 or int(won[0]) < int(acted[0]):
        return None
    return int(acted[0]), min(int(success.numel()), int(won[0]) + 1 + TAIL)


def collect(
    checkpoint: str,
    episodes: int,
    out: Path,
    seed_start: int = SEED_START,
    distance: float = TAKEOVER,
    retract: float = 0.0,
) -> dict:
    """Roll ``checkpoint`` out with the expert taking over at ``distance`` from the mouth
    (training-range seeds) and write the expert's successful segments as a demo set at ``out``
    (HG-DAgger's intervention data: the states where the expert takes over are the policy's
    own, the actions from there on the expert's, executed, so every chunk is one the expert
    carried out)."""
    from mpcot_rl.collectors.storage import environment_versions, segment_steps, write_demo_set
    from mpcot_rl.envs import get_task
    from mpcot_rl.evaluation import checkpoint_trajectories
    from mpcot_rl.seeds import VALIDATION_SEED_START

    distance = _check_distance(distance)
    retract = _check_distance(retract, "retract depth")
    if seed_start < 0 or seed_start + episodes > VALIDATION_SEED_START:
        raise ValueError(
            f"rollout seeds {seed_start}..{seed_start + episodes - 1} must stay in the training "
            f"range [0, {VALIDATION_SEED_START}): validation and evaluation seeds only choose "
            "and report"
        )
    spec = get_task("PegInsertionSide")
    seeds = list(range(seed_start, seed_start + episodes))
    records, kept = checkpoint_trajectories(
        checkpoint,
        (0, 1),
        seeds,
        actor_factory=functools.partial(_expert_actor, checkpoint, distance, retract),
    )
    parts, lengths = [], []
    for seed in seeds:
        traj = kept[seed]
        state = traj["observation", "state"].reshape(traj.shape[0], -1)
        success = traj["next", "success"].reshape(-1).bool()
        # the actor latches, so the expert acts from the first step it takes over
        seg = expert_segment(takes_over(state, distance)[:, 0], success)
        if seg is None:
            continue
        a, b = seg
        parts.append(segment_steps(traj, a, b, episode=len(parts), instruction=spec.instruction))
        lengths.append(b - a)
    if not parts:
        raise RuntimeError(f"the expert completed no episode of {len(seeds)} from {checkpoint}")
    meta = {
        "source": "peg_corrector",
        "task": spec.name,
        "env_id": spec.env_id,
        "control_mode": "pd_ee_delta_pose",
        "obs_mode": "state",
        "instruction": spec.instruction,
        "num_episodes": len(parts),
        "rollout_seeds": seeds,
        "checkpoint": checkpoint,
        "hybrid_successes": sum(int(r.success_once) for r in records),  # policy + expert
        "expert": {
            "standoff": STANDOFF,
            "lateral_tol": LATERAL_TOL,
            "angle_tol": ANGLE_TOL,
            "gain": GAIN,
            "max_step": MAX_STEP,
            "max_turn": MAX_TURN,
            "takeover": distance,
            "retract": retract,
            "tail": TAIL,
        },
        "episode_length": {
            "mean": sum(lengths) / len(lengths),
            "min": min(lengths),
            "max": max(lengths),
        },
        "note": "states up to the takeover are the policy's; actions from there on the "
        "insertion expert's, executed; only the segments that ended in success",
        "versions": environment_versions(),
    }
    write_demo_set(out, torch.cat(parts), meta)
    print(f"{out}: {len(parts)} expert segments of {len(seeds)} rollouts", flush=True)
    return meta


RUNS = Path("outputs/headroom/runs/PegInsertionSide-100")
CELLS = Path("outputs/peg_dagger_eval")
ARMS = (
    ("l1_hole_noise0", "the demos only", 0),
    ("l1_hole_dagger", "demos + expert segments", 1),
    ("l1_hole_dagger2", "demos + two rounds of expert segments", 2),
    ("l1_hole_noise0_ema", "the demos only; weight average", 0),
    ("l1_hole_dagger_ema", "demos + expert segments; weight average", 1),
)
"""``report``: ``headroom_recipes.py`` candidates (name, data, rounds of corrections), each
training seed evaluated with ``mpcot eval <run>/policy_best --episodes 100 --max-episode-steps
300 --no-latency --out <CELLS>/<candidate>-s<seed>`` on the evaluation seeds 10000-10099."""
PAIRS = (
    ("l1_hole_noise0", "l1_hole_dagger"),
    ("l1_hole_dagger", "l1_hole_dagger2"),
    ("l1_hole_noise0", "l1_hole_noise0_ema"),
    ("l1_hole_dagger", "l1_hole_dagger_ema"),
)
"""``report``: the paired comparisons (each on every training seed both arms have)."""
STUDY_CELLS = Path("outputs/peg_insertion/cells")
"""``scripts/peg_insertion.py``'s direct cells (``direct-s<seed>_K0_M1``): ``l1_hole_noise0``'s
recipe on training seeds 0-2, each chosen on 50 validation seeds (not 30), evaluated on the
same evaluation seeds; ``report`` pairs the corrected arms with them seed by seed."""


def _cells(cells: Path, name: str) -> list[int]:
    """The training seeds of ``name`` with an evaluated cell under ``cells``, sorted."""
    seeds = []
    for summary in cells.glob(f"{name}-s*/summary.json"):
        tail = summary.parent.name[len(name) + 2 :]
        if tail.isdigit():
            seeds.append(int(tail))
    return sorted(seeds)


def report(
    out: Path = Path("docs/results"),
    runs: Path = RUNS,
    cells: Path = CELLS,
    study_cells: Path = STUDY_CELLS,
) -> str:
    """``peg_dagger.{md,csv,png}``: every arm and training seed on the evaluation seeds, with
    the validation curves, the exact McNemar test of each of :data:`PAIRS` (and of the corrected
    arms against the peg study's direct cells) on the same training seed, and each arm's total
    over its training seeds."""
    import json

    from mpcot_rl.metrics import (
        atomic_write_text,
        mcnemar_text,
        plot_success_lines,
        wilson_interval,
        write_rows_csv,
    )
    from mpcot_rl.study import _git_commit
    from mpcot_rl.training import read_scalar_log

    rows, outcomes = [], {}
    for name, what, _ in ARMS:
        for seed in _cells(cells, name):
            got = json.loads((cells / f"{name}-s{seed}" / "summary.json").read_text())
            outcomes[name, seed] = got["episode_success_once"]
            run = runs / f"design-{name}-s{seed}"
            curve = read_scalar_log(run, "eval/success_once")
            best = json.loads((run / "policy_best" / "eval.json").read_text())
            rows.append(
                {
                    "candidate": name,
                    "data": what,
                    "train_seed": seed,
                    "validation_curve": " ".join(
                        f"{int(t)}:{round(v * best['episodes'])}" for t, v in curve
                    ),
                    "chosen_step": best["step"],
                    "episodes": got["episodes"],
                    "successes_once": sum(got["episode_success_once"]),
                    "successes_at_end": sum(got["episode_success_at_end"]),
                    "max_episode_steps": got["max_episode_steps"],
                }
            )
    if not rows:
        raise SystemExit(f"no evaluated cell under {cells}")
    out.mkdir(parents=True, exist_ok=True)
    write_rows_csv(out / "peg_dagger.csv", rows, list(rows[0]))
    md = [
        "# PegInsertionSide: the demos and the insertion expert's corrections (issue 9)",
        "",
        f"Commit `{_git_commit()}`. Regenerate: `nice .venv/bin/python scripts/peg_corrector.py "
        "collect outputs/headroom/runs/PegInsertionSide-100/design-l1_hole_noise0-s0/policy_best "
        "--episodes 100 --out data/peg_dagger/PegInsertionSide`, `nice .venv/bin/python "
        "scripts/headroom_recipes.py --tasks PegInsertionSide --candidates "
        "l1_hole_noise0,l1_hole_dagger`, the second round `nice .venv/bin/python "
        "scripts/peg_corrector.py collect "
        "outputs/headroom/runs/PegInsertionSide-100/design-l1_hole_dagger-s0/policy_best "
        "--episodes 100 --seed-start 1100 --out data/peg_dagger2/PegInsertionSide` and "
        "`nice .venv/bin/python scripts/headroom_recipes.py --tasks PegInsertionSide "
        "--candidates l1_hole_dagger,l1_hole_dagger2 --train-seeds 0,1,2`, then for each "
        "candidate and training seed `nice .venv/bin/mpcot eval "
        "outputs/headroom/runs/PegInsertionSide-100/design-<candidate>-s<seed>/policy_best "
        "--episodes 100 --max-episode-steps 300 --no-latency --out "
        "outputs/peg_dagger_eval/<candidate>-s<seed>`, then `.venv/bin/python "
        "scripts/peg_corrector.py report`. Each checkpoint chosen on 30 validation seeds (5000+) "
        "every 1000 steps; 100 evaluation seeds (10000-10099), 300-step episodes. "
        "`l1_hole_dagger` trains on the 100 demos plus 50 expert segments (HG-DAgger "
        "intervention data from 100 rollouts of `l1_hole_noise0` on training-range seeds "
        "1000-1099); `l1_hole_dagger2` adds 50 more from 100 rollouts of `l1_hole_dagger` "
        "(training seed 0) on seeds 1100-1199. Both use more data than the 100 demos "
        "ManiSkill's diffusion-policy figure (0.38) uses, so the comparison with that figure is "
        "not like for like. The second round's rollouts come from training seed 0's "
        "checkpoint only; its seeds 1 and 2 train on the same data.",
        "",
        "| candidate | data | training seed | validation successes of 30 by step | chosen step | "
        "success_once (95 % CI) | success_at_end |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lo, hi = wilson_interval(r["successes_once"], r["episodes"])
        md.append(
            f"| `{r['candidate']}` | {r['data']} | {r['train_seed']} | {r['validation_curve']} | "
            f"{r['chosen_step']} | {r['successes_once']}/{r['episodes']} "
            f"({100 * lo:.0f}-{100 * hi:.0f} %) | {r['successes_at_end']}/{r['episodes']} |"
        )
    totals = []
    for name, _, _ in ARMS:
        mine = [r for r in rows if r["candidate"] == name]
        if len(mine) > 1:
            k, n = sum(r["successes_once"] for r in mine), sum(r["episodes"] for r in mine)
            lo, hi = wilson_interval(k, n)
            seeds = ", ".join(str(r["successes_once"]) for r in mine)
            totals.append(
                f"- `{name}` over {len(mine)} training seeds: {k}/{n} "
                f"({100 * lo:.0f}-{100 * hi:.0f} %; per seed {seeds})"
            )
    if totals:
        md += ["", "Totals over training seeds (success_once):", "", *totals]
    pairs = [
        f"- `{a}` / `{b}`, training seed {seed}: "
        + mcnemar_text(outcomes[a, seed], outcomes[b, seed])
        for a, b in PAIRS
        for seed in sorted(s for n, s in outcomes if n == a and (b, s) in outcomes)
    ]
    if pairs:
        md += [
            "",
            "Paired on the same evaluation seeds (only the first / only the second solved, "
            "exact McNemar):",
            "",
            *pairs,
        ]
    study = {
        seed: json.loads(f.read_text())
        for seed in range(3)
        if (f := study_cells / f"direct-s{seed}_K0_M1" / "summary.json").exists()
    }
    if study:
        per_seed = ", ".join(f"{sum(v['episode_success_once'])}" for v in study.values())
        md += [
            "",
            "The demos-only recipe on three training seeds: the peg study's direct arm "
            "(`scripts/peg_insertion.py`, the `l1_hole_noise0` recipe, each checkpoint chosen "
            "on 50 validation seeds; on training seed 0 it chose the same checkpoint, with the "
            f"same outcomes episode by episode) solved {per_seed} of 100 (training seeds "
            f"{', '.join(map(str, study))}). Paired with it:",
            "",
            *(
                f"- peg-study direct / `{name}`, training seed {seed}: "
                + mcnemar_text(study[seed]["episode_success_once"], outcomes[name, seed])
                for name in ("l1_hole_dagger", "l1_hole_dagger2")
                for seed in study
                if (name, seed) in outcomes
            ),
        ]
    series: dict[str, list[int | None]] = {}
    rounds = 1 + max(r for _, _, r in ARMS)
    for r in rows:
        average = r["candidate"].endswith("_ema")
        label = f"training seed {r['train_seed']}" + (", weight average" if average else "")
        line = series.setdefault(label, [None] * rounds)
        line[next(k for n, _, k in ARMS if n == r["candidate"])] = r["successes_once"]
    plot_success_lines(
        out / "peg_dagger.png",
        list(range(rounds)),
        dict(sorted(series.items())),
        rows[0]["episodes"],
        title="PegInsertionSide, evaluation seeds (DP from 100 demos: 0.38)",
        xlabel="rounds of expert corrections (0: the demos only)",
    )
    md += ["", "![success by correction round](peg_dagger.png)"]
    text = "\n".join(md) + "\n"
    atomic_write_text(out / "peg_dagger.md", text)
    return text


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = parser.add_subparsers(dest="command", required=True)
    c = sub.add_parser("ceiling", help="a checkpoint alone and with the expert (validation)")
    c.add_argument("checkpoints", nargs="+")
    c.add_argument("--episodes", type=int, default=30)
    takeover_help = (
        f"the expert takes over once the lifted peg's head is this close to the mouth, metres "
        f"(default {TAKEOVER}; e.g. 0.01: only the push at the mouth is the expert's)"
    )
    c.add_argument("--takeover", type=float, default=TAKEOVER, help=takeover_help)
    retract_help = (
        "the expert backs out of an entry shallower than this (metres) that is not lined up, "
        "instead of pushing (default 0: off)"
    )
    c.add_argument("--retract", type=float, default=0.0, help=retract_help)
    k = sub.add_parser("collect", help="the expert's segments from a checkpoint's rollouts")
    k.add_argument("checkpoint")
    k.add_argument("--episodes", type=int, default=100)
    k.add_argument("--seed-start", type=int, default=SEED_START)
    k.add_argument("--out", type=Path, required=True)
    k.add_argument("--takeover", type=float, default=TAKEOVER, help=takeover_help)
    k.add_argument("--retract", type=float, default=0.0, help=retract_help)
    sub.add_parser("report", help="docs/results/peg_dagger.{md,csv} from the evaluated cells")
    args = parser.parse_args(argv)
    if args.command == "report":
        print(report())
        return 0
    if args.episodes < 1:
        parser.error(f"--episodes must be >= 1, got {args.episodes}")
    if args.command == "collect":
        if not Path(args.checkpoint).is_dir():
            parser.error(f"no checkpoint folder at {args.checkpoint}")
        try:
            collect(
                args.checkpoint,
                args.episodes,
                args.out,
                args.seed_start,
                args.takeover,
                args.retract,
            )
        except ValueError as err:
            parser.error(str(err))
        return 0
    try:
        _check_distance(args.takeover)
        _check_distance(args.retract, "retract depth")
    except ValueError as err:
        parser.error(str(err))
    for ckpt in args.checkpoints:
        if not Path(ckpt).is_dir():
            parser.error(f"no checkpoint folder at {ckpt}")
        print(ceiling(ckpt, args.episodes, args.takeover, args.retract), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
