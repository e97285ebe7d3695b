"""On-policy carry labels for the refined paths: one DAgger round on PickCube (issue 9).

``pick_failures.py`` located the refined budgets' closed-loop deficit on the bypass-anchored
PickCube-25 checkpoints: grasping is unaffected, the refined (5, 4) loses the episodes its own
bypass solves in the carry (it drops the cube) and in the final placement (it stops 3-6 cm from
the goal, the tolerance is 2.5 cm). The 25 motion-planned demos never visit those states: the
planner's carry ends at the goal. This script gives the refined paths a training signal on the
states the policy itself reaches there, DAgger's way (Ross et al., 2011):

1. ``collect``: roll each checkpoint out at the refined budget on *training-range* seeds (1000+,
   never the validation 5000+ or evaluation 10000+ seeds), keep every episode's carry segment
   (from the first grasp to the first success plus ``TAIL`` steps or the episode end; a drop
   stays in and is relabelled with the expert's re-grasp), relabel every step with the expert
   below, and write the segments as a
   demo set (:func:`mpcot_rl.collectors.storage.write_demo_set`: the same keys as ``mpcot
   demos``, the privileged poses read from the observed state; rewards and successes are those
   of the policy's executed step). Segments of the checkpoints are interleaved so that the
   first ``N`` episodes hold each checkpoint's share (training reads the first
   ``data.max_episodes`` of every set).
2. Train with the set added to the demos (``data.extra_paths``; every batch holds a share of
   each set by step count) through ``validated_selection.py --variant`` (checkpoint chosen on
   validation seeds, cells on evaluation seeds, paired tests against the same direct runs).
3. ``expert``: the carry expert's own ceiling: the checkpoint acts until the cube is grasped, the
   expert from then on (validation seeds). It says how much of the deficit a perfect carry
   could recover, and checks the expert.

The carry expert is memoryless, so a label needs no simulator: with the cube held it commands
``clip_norm(GAIN * (goal - obj), MAX_NORM)`` in normalised ``pd_ee_delta_pos`` units (1.0 is
0.1 m) and keeps the gripper closed (-1). ``GAIN`` and ``MAX_NORM`` are read off the 25 demos'
carry phase (their commands near the goal are 5-9 x the remaining distance, their peak carry
command about 0.4), not tuned on any closed loop.

Usage::

    nice .venv/bin/python scripts/dagger_carry.py collect \\
        outputs/validated/runs/PickCube-25/design-bypassbc-s{0,1,2}/policy_best \\
        --budget 5,4 --seeds-per-run 16 --out data/dagger/PickCube-25
    nice .venv/bin/python scripts/validated_selection.py --setting PickCube:25 \\
        --data-dir data/lowdata --episodes 100 --variant bypassbc_dagger \\
        --mpcot-extra 'loss.lambda_bypass=1.0 data.extra_paths=[data/dagger/PickCube-25]'
    nice .venv/bin/python scripts/dagger_carry.py expert \\
        outputs/validated/runs/PickCube-25/design-bypassbc-s{0,1,2}/policy_best \\
        --budget 5,4 --episodes 50 --out docs/results/dagger_carry_expert_PickCube-25.csv
    # the data control: each direct run's recipe plus the same set, one evaluation cell each
    nice .venv/bin/python scripts/dagger_carry.py control --episodes 100
    # a second round: the round-1 checkpoints' rollouts on fresh training-range seeds
    nice .venv/bin/python scripts/dagger_carry.py collect \\
        outputs/validated/runs/PickCube-25/design-bypassbc_dagger-s{0,1,2}/policy_best \\
        --budget 5,4 --seeds-per-run 16 --seed-start 2000 --out data/dagger/PickCube-25-r2
    SETS=data/dagger/PickCube-25,data/dagger/PickCube-25-r2
    nice .venv/bin/python scripts/validated_selection.py --setting PickCube:25 \\
        --data-dir data/lowdata --episodes 100 --variant bypassbc_dagger2 \\
        --mpcot-extra "loss.lambda_bypass=1.0 data.extra_paths=[$SETS]"
    nice .venv/bin/python scripts/dagger_carry.py control --episodes 100 \\
        --name direct_dagger2 --data $SETS
    # docs/results/dagger_carry_PickCube-25.md: every cell per seed and pooled, paired tests
    .venv/bin/python scripts/dagger_carry.py report
"""

from __future__ import annotations

import argparse
import functools
import json
import sys
from collections.abc import Iterator
from pathlib import Path

import torch

from mpcot_rl.evaluation import ExpertHandover

GAIN = 6.0
"""Carry command per metre of cube-to-goal distance, in normalised action units."""
MAX_NORM = 0.4
"""Largest carry command (normalised units; the demos' carry peaks near it)."""
TAIL = 3
"""Steps kept after the first success (the demos run a few steps past it)."""
HOVER = 0.05
"""Height above the cube the re-grasp approaches from (m)."""
MIN_STEPS = 32
"""Shortest segment kept: one training window, ``(seq_len - 1) * stride + horizon`` = 3 * 8 + 8."""
SEED_START = 1000
"""Rollout seeds of the collection: training range, disjoint from validation and evaluation."""

# PickCube's 42-D observed state: qpos 0:9, qvel 9:18, is_grasped 18, tcp pose 19:26,
# goal position 26:29, cube pose 29:36, tcp-to-cube 36:39, cube-to-goal 39:42
GRASPED, TCP, GOAL, OBJ = 18, slice(19, 26), slice(26, 29), slice(29, 36)
EXPERT_COLUMNS = ("checkpoint", "K", "M", "arm", "seed", "success_once", "grasped")


def carry_action(state: torch.Tensor) -> torch.Tensor:
    """The carry expert's ``pd_ee_delta_pos`` action ``[..., 4]`` for PickCube states ``[..., 42]``.

    Examples:
        >>> s = torch.zeros(42)
        >>> s[26:29] = torch.tensor([0.0, 0.0, 0.3]); s[29:32] = torch.tensor([0.0, 0.0, 0.29])
        >>> carry_action(s)  # 1 cm below the goal: 6 x 0.01 upwards, gripper closed
        tensor([ 0.0000,  0.0000,  0.0600, -1.0000])
    """
    return _command(state[..., GOAL] - state[..., OBJ][..., :3], -1.0)


def expert_action(state: torch.Tensor) -> torch.Tensor:
    """The memoryless expert: :func:`carry_action` while the cube is held, else a re-grasp.

    The re-grasp (after a drop) moves the open gripper ``HOVER`` m above the cube until it is
    within 1 cm of it in the plane, descends until the tool point is within 8 mm of the cube's
    centre, and then closes without moving (the cube stays within 8 mm while the fingers close,
    so no memory is needed).

    Examples:
        >>> s = torch.zeros(42); s[18] = 1.0  # held: the carry
        >>> bool(torch.equal(expert_action(s), carry_action(s)))
        True
        >>> s[18] = 0.0; s[29:32] = torch.tensor([0.1, 0.0, 0.02])  # dropped 10 cm away
        >>> expert_action(s)  # to the hover point above it, open
        tensor([0.3277, 0.0000, 0.2294, 1.0000])
    """
    tcp, obj = state[..., TCP][..., :3], state[..., OBJ][..., :3]
    offset = obj - tcp
    hover = offset + torch.tensor([0.0, 0.0, HOVER], dtype=state.dtype)
    planar = offset[..., :2].norm(dim=-1, keepdim=True)
    near = offset.norm(dim=-1, keepdim=True) <= 0.008
    target = torch.where(planar > 0.01, hover, torch.where(near, torch.zeros_like(offset), offset))
    grip = torch.where(near & (planar <= 0.01), -1.0, 1.0)
    regrasp = torch.cat([_command(target, 1.0)[..., :3], grip.to(state.dtype)], dim=-1)
    held = state[..., GRASPED : GRASPED + 1] > 0.5
    return torch.where(held, carry_action(state), regrasp)


def _command(delta: torch.Tensor, grip: float) -> torch.Tensor:
    delta = GAIN * delta
    norm = delta.norm(dim=-1, keepdim=True).clamp_min(1e-9)
    delta = delta * (MAX_NORM / norm).clamp(max=1.0)
    return torch.cat([delta, torch.full_like(delta[..., :1], grip)], dim=-1)


def carry_segment(grasped: torch.Tensor, success: torch.Tensor) -> tuple[int, int] | None:
    """``[start, end)`` of an episode from its first grasp: to the first success + ``TAIL`` or the
    end (a drop stays in, relabelled with the re-grasp); ``None`` when nothing is grasped or the
    segment is under ``MIN_STEPS`` (a quick, successful carry).

    Examples:
        >>> g = torch.tensor([0] * 5 + [1] * 40 + [0] * 5).bool()
        >>> carry_segment(g, torch.zeros(50, dtype=torch.bool))
        (5, 50)
        >>> carry_segment(g, torch.arange(50) >= 20)  # success 15 steps after the grasp
    """
    idx = grasped.nonzero().reshape(-1)
    if idx.numel() == 0:
        return None
    start, end = int(idx[0]), int(grasped.numel())
    won = success[start:].nonzero().reshape(-1)
    if won.numel():
        end = min(end, start + int(won[0]) + 1 + TAIL)
    return (start, end) if end - start >= MIN_STEPS else None


def relabelled_steps(traj, start: int, end: int, episode: int, instruction: str):
    """The demo-set rows of one carry segment, the expert's action on every step."""
    from mpcot_rl.collectors.storage import segment_steps

    state = traj["observation", "state"].reshape(traj.shape[0], -1)[start:end]
    n = state.shape[0]
    goal = torch.cat([state[:, GOAL], torch.tensor([[1.0, 0, 0, 0]]).expand(n, 4)], -1)
    privileged = {
        "tcp_pose": state[:, TCP].clone(),
        "tcp_poses": state[:, None, TCP].clone(),
        "obj_pose": state[:, OBJ].clone(),
        "goal_pose": goal,
        "is_grasped": state[:, GRASPED : GRASPED + 1] > 0.5,
    }
    return segment_steps(
        traj,
        start,
        end,
        episode=episode,
        instruction=instruction,
        action=expert_action(state),
        extra={"privileged": privileged},
    )


def _rollouts(policy_dir: str, budget: tuple[int, int], seeds: list[int], factory=None) -> dict:
    from mpcot_rl.evaluation import checkpoint_trajectories

    records, kept = checkpoint_trajectories(
        policy_dir, budget, seeds, task="PickCube", actor_factory=factory
    )
    return {"records": {r.seed: r for r in records}, "kept": kept}


def collect(
    runs: list[str], budget: tuple[int, int], per_run: int, out: Path, seed_start: int = SEED_START
) -> dict:
    """Roll every checkpoint out, relabel the carry segments, write the demo set at ``out``."""
    from mpcot_rl.collectors.storage import environment_versions, write_demo_set
    from mpcot_rl.envs import get_task
    from mpcot_rl.seeds import VALIDATION_SEED_START

    instruction = get_task("PickCube").instruction
    if seed_start < 0 or seed_start + per_run > VALIDATION_SEED_START:
        raise ValueError(
            f"rollout seeds {seed_start}..{seed_start + per_run - 1} must stay in the training "
            f"range [0, {VALIDATION_SEED_START}): validation and evaluation seeds only choose "
            "and report"
        )
    seeds = list(range(seed_start, seed_start + per_run))
    per_checkpoint, counts = [], []
    for path in runs:
        kept = _rollouts(path, budget, seeds)["kept"]
        segments = []
        for s in seeds:
            traj = kept[s]
            grasped = traj["observation", "state"].reshape(traj.shape[0], -1)[:, GRASPED] > 0.5
            seg = carry_segment(grasped, traj["next", "success"].reshape(-1).bool())
            if seg is not None:
                segments.append((traj, *seg))
        per_checkpoint.append(segments)
        counts.append({"checkpoint": path, "rollouts": len(seeds), "segments": len(segments)})
        print(f"{path}: {len(segments)} carry segments of {len(seeds)} rollouts", flush=True)
    order = _interleave(per_checkpoint)
    steps = torch.cat(
        [relabelled_steps(t, a, b, i, instruction) for i, (t, a, b) in enumerate(order)]
    )
    lengths = [b - a for _, a, b in order]
    meta = {
        "source": "dagger_carry",
        "task": "PickCube",
        "env_id": get_task("PickCube").env_id,
        "control_mode": "pd_ee_delta_pos",
        "obs_mode": "state",
        "instruction": instruction,
        "num_episodes": len(order),
        "budget": list(budget),
        "expert": {"gain": GAIN, "max_norm": MAX_NORM, "tail": TAIL, "min_steps": MIN_STEPS},
        "rollout_seeds": seeds,
        "checkpoints": counts,
        "episode_length": {
            "mean": sum(lengths) / len(lengths),
            "min": min(lengths),
            "max": max(lengths),
        },
        "note": "observations are the policy's own; actions are the carry expert's labels; "
        "rewards and successes are those of the policy's executed step",
        "versions": environment_versions(),
    }
    write_demo_set(out, steps, meta)
    return meta


def _interleave(groups: list[list]) -> list:
    out = []
    for i in range(max(len(g) for g in groups)):
        out += [g[i] for g in groups if i < len(g)]
    return out


def _held(state: torch.Tensor) -> torch.Tensor:
    """``[..., 1]``: the cube is grasped."""
    return state[..., GRASPED : GRASPED + 1] > 0.5


class CarryExpertActor(ExpertHandover):
    """The checkpoint's chunked actor until the cube is first grasped, :func:`expert_action`
    from then on (until the episode ends: a drop is re-grasped by the expert)."""

    def __init__(self, actor: torch.nn.Module) -> None:
        super().__init__(actor, _held, expert_action)


def _expert_actor(path: str, budget: tuple[int, int]) -> torch.nn.Module:
    from mpcot_rl.evaluation import _checkpoint_actor

    return CarryExpertActor(_checkpoint_actor(path, budget, None))


def expert_rows(
    runs: list[str], budget: tuple[int, int], episodes: int, done: set
) -> Iterator[list[dict]]:
    """Per (checkpoint, arm) cell not in ``done``, its rows: one per validation seed (5000+),
    the checkpoint alone (``policy``) or with the carry expert (``carry_expert``)."""
    from mpcot_rl.seeds import VALIDATION_SEED_START

    seeds = list(range(VALIDATION_SEED_START, VALIDATION_SEED_START + episodes))
    for path in runs:
        for arm in ("policy", "carry_expert"):
            if (path, arm) in done:
                continue
            factory = functools.partial(_expert_actor, path, budget) if arm != "policy" else None
            out = _rollouts(path, budget, seeds, factory)
            rows = []
            for s in seeds:
                state = out["kept"][s]["observation", "state"]
                rows.append(
                    {
                        "checkpoint": path,
                        "K": budget[0],
                        "M": budget[1],
                        "arm": arm,
                        "seed": s,
                        "success_once": int(out["records"][s].success_once),
                        "grasped": int(bool((state[..., GRASPED] > 0.5).any())),
                    }
                )
            yield rows


def expert_report(rows: list[dict], command: str) -> str:
    from mpcot_rl.metrics import mcnemar_exact, wilson_interval
    from mpcot_rl.study import _git_commit

    lines = [
        "# The carry expert's ceiling on PickCube-25 (issue 9)",
        "",
        f"Regenerate: `{command}` (commit `{_git_commit()}`). Validation seeds; `policy`: the "
        "checkpoint at the budget alone; `carry_expert`: the same checkpoint until the cube is "
        f"grasped, then `scripts/dagger_carry.py`'s carry expert (gain {GAIN}, max "
        f"{MAX_NORM}). Paired McNemar on the same seeds.",
        "",
        "| checkpoint | (K, M) | policy | carry expert | 95% CI (expert) "
        "| policy only / expert only | p |",
        "|---|---|---|---|---|---|---|",
    ]
    keys = sorted({(r["checkpoint"], int(r["K"]), int(r["M"])) for r in rows})
    pooled = {"policy": [], "carry_expert": []}
    for ckpt, k, m in keys:
        arm = {
            a: sorted(
                (int(r["seed"]), int(r["success_once"]))
                for r in rows
                if r["checkpoint"] == ckpt and r["arm"] == a
            )
            for a in pooled
        }
        if not all(arm.values()):
            continue
        a, b = [x for _, x in arm["policy"]], [x for _, x in arm["carry_expert"]]
        for name, v in (("policy", a), ("carry_expert", b)):
            pooled[name] += v
        lo, hi = wilson_interval(sum(b), len(b))
        test = mcnemar_exact(a, b)
        lines.append(
            f"| {ckpt} | ({k}, {m}) | {sum(a)}/{len(a)} | {sum(b)}/{len(b)} | "
            f"[{lo:.2f}, {hi:.2f}] | {test['n10']} / {test['n01']} | {test['p_value']:.3g} |"
        )
    a, b = pooled["policy"], pooled["carry_expert"]
    if a and len(a) == len(b):
        test = mcnemar_exact(a, b)
        lines.append(
            f"| pooled | | {sum(a)}/{len(a)} | {sum(b)}/{len(b)} | | "
            f"{test['n10']} / {test['n01']} | {test['p_value']:.3g} |"
        )
    return "\n".join(lines) + "\n"


RUNS = Path("outputs/validated/runs/PickCube-25")
CELLS = Path("outputs/validated/cells/PickCube-25")
ARMS = (
    ("direct", "direct", (0, 1)),
    ("direct + DAgger", "direct_dagger", (0, 1)),
    ("MPCoT bypass-anchored", "mpcot-bypassbc", (0, 1)),
    ("MPCoT bypass-anchored", "mpcot-bypassbc", (5, 1)),
    ("MPCoT bypass-anchored", "mpcot-bypassbc", (5, 4)),
    ("MPCoT bypass-anchored", "mpcot-bypassbc", (5, 8)),
    ("MPCoT bypass-anchored + DAgger", "mpcot-bypassbc_dagger", (0, 1)),
    ("MPCoT bypass-anchored + DAgger", "mpcot-bypassbc_dagger", (5, 1)),
    ("MPCoT bypass-anchored + DAgger", "mpcot-bypassbc_dagger", (5, 4)),
    ("MPCoT bypass-anchored + DAgger", "mpcot-bypassbc_dagger", (5, 8)),
    ("direct + 2 DAgger rounds", "direct_dagger2", (0, 1)),
    ("MPCoT bypass-anchored + 2 DAgger rounds", "mpcot-bypassbc_dagger2", (0, 1)),
    ("MPCoT bypass-anchored + 2 DAgger rounds", "mpcot-bypassbc_dagger2", (5, 1)),
    ("MPCoT bypass-anchored + 2 DAgger rounds", "mpcot-bypassbc_dagger2", (5, 4)),
    ("MPCoT bypass-anchored + 2 DAgger rounds", "mpcot-bypassbc_dagger2", (5, 8)),
)
"""The report's rows: label, cell prefix under :data:`CELLS`, budget."""
PAIRS = (
    ("mpcot-bypassbc_dagger", (5, 4), "mpcot-bypassbc_dagger", (0, 1)),
    ("mpcot-bypassbc", (5, 4), "mpcot-bypassbc", (0, 1)),
    ("mpcot-bypassbc_dagger", (5, 4), "mpcot-bypassbc", (5, 4)),
    ("mpcot-bypassbc_dagger", (0, 1), "mpcot-bypassbc", (0, 1)),
    ("direct_dagger", (0, 1), "direct", (0, 1)),
    ("mpcot-bypassbc_dagger", (5, 4), "direct_dagger", (0, 1)),
    ("mpcot-bypassbc_dagger2", (5, 4), "mpcot-bypassbc_dagger2", (0, 1)),
    ("mpcot-bypassbc_dagger2", (5, 8), "mpcot-bypassbc_dagger2", (5, 1)),
    ("mpcot-bypassbc_dagger2", (5, 4), "mpcot-bypassbc_dagger", (5, 4)),
    ("mpcot-bypassbc_dagger2", (0, 1), "mpcot-bypassbc_dagger", (0, 1)),
    ("direct_dagger2", (0, 1), "direct_dagger", (0, 1)),
    ("mpcot-bypassbc_dagger2", (5, 4), "direct_dagger2", (0, 1)),
)
"""Paired comparisons (a, b) on the same evaluation seeds."""


def train_direct_control(
    sets: list[Path], seeds: tuple[int, ...], episodes: int, name: str = "direct_dagger"
) -> None:
    """The data control: each direct run's exact recipe with the DAgger sets added, its checkpoint
    chosen on validation seeds, then one evaluation cell (seeds 10000+), as run ``name``."""
    if not sets:
        raise ValueError("the data control needs at least one DAgger set (--data)")
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.metrics import atomic_write_text
    from mpcot_rl.study import _git_commit
    from mpcot_rl.training import load_config, train

    for seed in seeds:
        run = RUNS / f"{name}-s{seed}"
        base = json.loads((RUNS / f"direct-s{seed}" / "DONE").read_text())["overrides"]
        if not (run / "DONE").exists():
            overrides = [o for o in base if not o.startswith("out_dir=")]
            overrides += [f"out_dir={run}", f"data.extra_paths=[{','.join(map(str, sets))}]"]
            result = train(load_config(overrides), show_progress=False)
            record = {"overrides": overrides, "steps": result.steps, "commit": _git_commit()}
            atomic_write_text(run / "DONE", json.dumps(record) + "\n")
        cell = CELLS / f"{name}-s{seed}_K0_M1"
        if not (cell / "summary.json").exists():
            evaluate_checkpoint(
                run / "policy_best",
                episodes=episodes,
                workers=2,
                budget=(0, 1),
                out_dir=cell,
                latency=False,
                show_progress=False,
            )
        print(f"{name} seed {seed}: done", flush=True)


def _outcomes(
    prefix: str, budget: tuple[int, int], seed: int, cells: Path = CELLS
) -> dict[int, int] | None:
    from mpcot_rl.metrics import cell_dir, cell_success_once

    return cell_success_once(cell_dir(cells, f"{prefix}-s{seed}", budget))


def comparison_report(seeds: tuple[int, ...], command: str, cells: Path = CELLS) -> str:
    """The DAgger round against the runs it starts from, per seed and pooled, with paired tests."""
    from mpcot_rl.metrics import mcnemar_exact, wilson_interval
    from mpcot_rl.study import _git_commit

    head = " | ".join(f"seed {s}" for s in seeds)
    lines = [
        "# DAgger rounds on the carry: PickCube-25 (issue 9)",
        "",
        f"Regenerate: `{command}` (commit `{_git_commit()}`; the runs' own commits are in their "
        "`DONE` files). Successes (`success_once`) on evaluation seeds 10000-10099 per training "
        "seed; every checkpoint chosen on validation seeds 5000-5049 during training. DAgger "
        "sets (`scripts/dagger_carry.py collect`): round 1, `data/dagger/PickCube-25`, the carry "
        "segments of the three bypass-anchored checkpoints' own (5, 4) rollouts on training-range "
        "seeds 1000-1015, relabelled by the carry expert; round 2, `data/dagger/PickCube-25-r2`, "
        "the same from the three round-1 (`+ DAgger`) checkpoints on seeds 2000-2015. Each is "
        "added to the 25 demos with `data.extra_paths` (25 episodes read from each set); the "
        "direct arms of a round train the same sets (the data control).",
        "",
        f"| arm | (K, M) | {head} | pooled | 95% CI |",
        "|---|---|" + "---|" * len(seeds) + "---|---|",
    ]
    for label, prefix, budget in ARMS:
        found = [_outcomes(prefix, budget, s, cells) for s in seeds]
        per_seed = [f"{sum(c.values())}/{len(c)}" if c else "--" for c in found]
        done = [c for c in found if c]
        succ, n = sum(sum(c.values()) for c in done), sum(len(c) for c in done)
        ci = wilson_interval(succ, n) if n else None
        lines.append(
            f"| {label} | {budget} | {' | '.join(per_seed)} | "
            + (f"{succ}/{n} | [{ci[0]:.2f}, {ci[1]:.2f}] |" if n else "-- | |")
        )
    lines += [
        "",
        "Paired tests, pooled over the seeds where both cells exist (exact McNemar; "
        "`a only / b only`: episodes only one of the two solved).",
        "",
        "| a | b | a | b | a only / b only | p |",
        "|---|---|---|---|---|---|",
    ]
    for pa, ba, pb, bb in PAIRS:
        xa, xb = [], []
        for s in seeds:
            ca, cb = _outcomes(pa, ba, s, cells), _outcomes(pb, bb, s, cells)
            if ca and cb:
                common = sorted(set(ca) & set(cb))
                xa += [ca[e] for e in common]
                xb += [cb[e] for e in common]
        if not xa:
            continue
        t = mcnemar_exact(xa, xb)
        lines.append(
            f"| {pa} {ba} | {pb} {bb} | {sum(xa)}/{len(xa)} | {sum(xb)}/{len(xb)} | "
            f"{t['n10']} / {t['n01']} | {t['p_value']:.3g} |"
        )
    return "\n".join(lines) + "\n"


ROUNDS = (
    ("no DAgger", "mpcot-bypassbc", "direct"),
    ("1 round", "mpcot-bypassbc_dagger", "direct_dagger"),
    ("2 rounds", "mpcot-bypassbc_dagger2", "direct_dagger2"),
)
"""The figure's rounds: label, MPCoT cell prefix, the direct arm trained on the same data."""
BUDGETS = ((0, 1), (5, 1), (5, 4), (5, 8))


def plot_rounds(seeds: tuple[int, ...], path: Path, commit: str, cells: Path = CELLS) -> bool:
    """Pooled success vs budget, one line per DAgger round (95 % Wilson bars), the direct arm
    trained on the same data as a dotted level; False when no cell exists yet."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mpcot_rl.metrics import wilson_interval

    def pooled(prefix: str, budget: tuple[int, int]) -> tuple[int, int] | None:
        found = [c for c in (_outcomes(prefix, budget, s, cells) for s in seeds) if c]
        if len(found) != len(seeds):
            return None  # a point is drawn only when every seed's cell is there
        return sum(sum(c.values()) for c in found), sum(len(c) for c in found)

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    drawn = False
    for i, (label, prefix, direct) in enumerate(ROUNDS):
        pts = [(j, pooled(prefix, b)) for j, b in enumerate(BUDGETS)]
        pts = [(j, c) for j, c in pts if c is not None]
        if pts:
            drawn = True
            x = [j + 0.06 * (i - 1) for j, _ in pts]
            rate = [100 * k / n for _, (k, n) in pts]
            ci = [wilson_interval(k, n) for _, (k, n) in pts]
            lo = [r - 100 * c[0] for r, c in zip(rate, ci, strict=True)]
            hi = [100 * c[1] - r for r, c in zip(rate, ci, strict=True)]
            ax.errorbar(x, rate, yerr=[lo, hi], fmt="o-", color=f"C{i}", capsize=3,
                        label=f"MPCoT bypass-anchored, {label}")  # fmt: skip
        d = pooled(direct, (0, 1))
        if d is not None:
            ax.axhline(100 * d[0] / d[1], color=f"C{i}", ls=":", lw=1.2,
                       label=f"direct, {label}")  # fmt: skip
    if not drawn:
        plt.close(fig)
        return False
    ax.set_xticks(range(len(BUDGETS)), [f"({k}, {m})" for k, m in BUDGETS])
    ax.set_xlabel("test-time budget (K, M)")
    n = len(seeds)
    ax.set_ylabel(f"success_once % ({n} seeds x 100 evaluation episodes)")
    ax.set_title(f"PickCube-25: DAgger rounds on the carry (commit {commit})", fontsize=9)
    ax.set_ylim(bottom=max(0.0, ax.get_ylim()[0] - 12))  # room for the legend below the points
    ax.legend(fontsize=7, loc="lower center", ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("stage", choices=("collect", "expert", "control", "report"))
    ap.add_argument("runs", nargs="*", help="collect / expert: checkpoint folders (policy_best)")
    ap.add_argument(
        "--data",
        default="data/dagger/PickCube-25",
        help="control: the DAgger sets, comma-separated (a later round adds its set)",
    )
    ap.add_argument(
        "--name", default="direct_dagger", help="control: the run / cell name (direct_dagger2)"
    )
    ap.add_argument("--seeds", default="0,1,2", help="control / report: training seeds")
    ap.add_argument("--budget", default="5,4", help="K,M the checkpoints roll out at")
    ap.add_argument("--seeds-per-run", type=int, default=12, help="collect: rollouts each")
    ap.add_argument(
        "--seed-start",
        type=int,
        default=SEED_START,
        help="collect: first rollout seed (a later round takes fresh ones; below 5000)",
    )
    ap.add_argument(
        "--episodes",
        type=int,
        default=50,
        help="expert: validation episodes each; control: evaluation episodes (use 100)",
    )
    ap.add_argument(
        "--out", type=Path, default=None, help="collect: demo set; expert: CSV; report: Markdown"
    )
    args = ap.parse_args(argv)
    try:
        budget = tuple(int(x) for x in args.budget.split(","))
        if len(budget) != 2:
            raise ValueError
    except ValueError:
        ap.error(f"--budget {args.budget!r}: expected K,M, e.g. 5,4")
    for path in args.runs:
        if not (Path(path) / "model.safetensors").is_file():
            ap.error(f"{path} is not a policy folder (no model.safetensors)")
    command = "nice .venv/bin/python scripts/dagger_carry.py " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    seeds = tuple(int(x) for x in args.seeds.split(","))
    if args.stage == "control":
        sets = [Path(p) for p in args.data.split(",") if p]
        for path in sets:
            if not (path / "metadata.json").is_file():
                ap.error(f"--data {str(path)!r} is not a demo set (no metadata.json)")
        train_direct_control(sets, seeds, args.episodes, args.name)
        return 0
    if args.stage == "report":
        from mpcot_rl.metrics import atomic_write_text

        out = args.out or Path("docs/results/dagger_carry_PickCube-25.md")
        atomic_write_text(out, comparison_report(seeds, command))
        from mpcot_rl.study import _git_commit

        if plot_rounds(seeds, out.with_suffix(".png"), _git_commit()):
            print(f"figure: {out.with_suffix('.png')}")
        print(out.read_text())
        return 0
    if not args.runs or args.out is None:
        ap.error(f"{args.stage} needs checkpoint folders and --out")
    if args.stage == "collect":
        try:
            meta = collect(args.runs, budget, args.seeds_per_run, args.out, args.seed_start)
        except ValueError as err:
            ap.error(str(err))
        print(json.dumps({k: meta[k] for k in ("num_episodes", "checkpoints")}, indent=1))
        return 0
    from mpcot_rl.metrics import atomic_write_text, read_rows_csv, write_rows_csv

    rows = read_rows_csv(args.out)
    done = {(r["checkpoint"], r["arm"]) for r in rows}
    for new in expert_rows(args.runs, budget, args.episodes, done):
        rows += new
        # resumable: one (checkpoint, arm) cell at a time
        write_rows_csv(args.out, rows, EXPERT_COLUMNS, extrasaction="raise")
    atomic_write_text(args.out.with_suffix(".md"), expert_report(rows, command))
    print(args.out.with_suffix(".md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
