"""``mpcot eval CKPT --suite libero_spatial``: the standard LIBERO protocol for any checkpoint.

OpenVLA-OFT's protocol (:func:`mpcot_rl.envs.libero.libero_protocol`): per task, one episode
from each of the fixed initial states in order (50 by default), ``settle_steps`` no-op steps
after the reset that do not count, the suite's step limit (Spatial 220, Object 280, Goal 300,
Long 520), success from the task's BDDL predicates (terminal). Reported per task and per suite
with 95 % Wilson intervals, and the measured episodes per hour.

The policy runs under chunked execution (predict H, execute H) like every other evaluation in
the project. It must act in LIBERO's space (7-D delta end effector and gripper, LIBERO's
gripper sign unless ``gripper_convention`` says otherwise) and read what :class:`LiberoEnv`
gives: the 8-D proprioceptive state, the agent-view and wrist images at the checkpoint's image
size, and the task's instruction. ``"random"`` (uniform actions) is the reference policy.

Interruption loses at most the episode in flight: every finished episode is appended to
``out_dir/episodes_task{NN}.csv`` (one file per task, or per shard of a task's initial states
``episodes_task{NN}_partJofN.csv`` when there are more workers than tasks, so that worker
processes never share a file) and skipped when the command is run again with the same
``out_dir``; ``run.json`` records what the episodes were produced with, and a resume with
anything different is refused.

Example:
    >>> from mpcot_rl.libero_eval import parse_task_ids
    >>> parse_task_ids("0,3-5", num_tasks=10)
    [0, 3, 4, 5]
"""

from __future__ import annotations

import concurrent.futures
import csv
import json
import logging
import multiprocessing as mp
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from mpcot_rl.metrics import atomic_write_text, wilson_interval, write_json

logger = logging.getLogger(__name__)

__all__ = [
    "EPISODE_COLUMNS",
    "evaluate_libero",
    "finished_episodes",
    "format_libero_summary",
    "parse_task_ids",
    "plan_work",
]

EPISODE_COLUMNS = ("suite", "task_id", "init_state_id", "success", "steps", "seconds")
"""Columns of the per-episode CSV files."""

LIBERO_STATE_DIM = 8
LIBERO_ACTION_DIM = 7


def parse_task_ids(spec: str | Sequence[int] | None, *, num_tasks: int) -> list[int]:
    """Task indices from ``"0,3-5"`` (or a list); ``None`` or ``"all"``: every task.

    Raises:
        ValueError: for a malformed spec or an index outside ``0..num_tasks - 1``.
    """
    if spec is None or (isinstance(spec, str) and spec.strip() in ("", "all")):
        return list(range(num_tasks))
    ids: list[int] = []
    parts = spec.split(",") if isinstance(spec, str) else list(spec)
    for part in parts:
        try:
            if isinstance(part, str) and "-" in part.strip()[1:]:
                lo, hi = part.split("-", 1)
                ids.extend(range(int(lo), int(hi) + 1))
            else:
                ids.append(int(part))
        except ValueError:
            raise ValueError(
                f"bad task list {spec!r}: use indices and ranges such as '0,3-5'"
            ) from None
    bad = [i for i in ids if not 0 <= i < num_tasks]
    if bad:
        raise ValueError(f"task ids {bad} out of range; this suite has tasks 0..{num_tasks - 1}")
    return sorted(set(ids))


def _random_chunk_policy(horizon: int) -> Any:
    from tensordict.nn import TensorDictModule

    gen = torch.Generator().manual_seed(0)  # its own stream: the caller's RNG is untouched

    def act(state: torch.Tensor) -> torch.Tensor:
        shape = (*state.shape[:-1], horizon, LIBERO_ACTION_DIM)
        return torch.rand(shape, generator=gen) * 2 - 1

    return TensorDictModule(
        act, in_keys=[("observation", "state")], out_keys=[("vla_action", "chunk")]
    )


def _load_actor(
    policy: str,
    budget: tuple[int, int] | None,
    aggregation: str | None,
    device: str = "cpu",
    instruction: str | None = None,
) -> Any:
    """The chunked actor for ``policy`` (a checkpoint folder or ``"random"``) and what it reads."""
    from mpcot_rl.envs import chunked_actor

    if policy == "random":
        return chunked_actor(_random_chunk_policy(8), 8), {"image_size": 128, "wrist": False}
    from mpcot_rl.policy import load_policy

    model = load_policy(policy, budget=budget, aggregation=aggregation, device=device)
    cfg = model.config
    if cfg.action_dim != LIBERO_ACTION_DIM:
        raise ValueError(
            f"{policy} decodes {cfg.action_dim}-D actions; LIBERO takes {LIBERO_ACTION_DIM}-D "
            "delta end-effector + gripper actions"
        )
    if cfg.backbone == "state" and cfg.state_dim != LIBERO_STATE_DIM:
        raise ValueError(
            f"{policy} reads a {cfg.state_dim}-D state; LIBERO gives the "
            f"{LIBERO_STATE_DIM}-D proprioceptive state (eef position, axis-angle, gripper)"
        )
    needs = cfg.observation_needs()
    if needs.state_history:
        raise ValueError(f"{policy} reads a state history; the LIBERO protocol runner does not")
    wrist = "wrist_image" in needs.cameras
    actor = model.as_chunked_actor(instruction=instruction)
    return actor, {"image_size": needs.image_size, "wrist": wrist}


def finished_episodes(out_dir: str | Path, task_id: int) -> dict[int, dict[str, Any]]:
    """Finished episodes of one task in a protocol run's ``out_dir``, by initial state: the
    rows of its CSV file and of the files of its shards, if any (:data:`EPISODE_COLUMNS`)."""
    done: dict[int, dict[str, Any]] = {}
    for path in sorted(Path(out_dir).glob(f"episodes_task{task_id:02d}*.csv")):
        with open(path, newline="") as f:
            done.update({int(r["init_state_id"]): r for r in csv.DictReader(f)})
    return done


def plan_work(
    task_ids: Sequence[int], trials: int, workers: int
) -> list[list[tuple[int, tuple[int, ...], str]]]:
    """Split the episodes between workers: ``(task_id, initial states, file suffix)`` units.

    With at least as many tasks as workers, whole tasks are dealt out. With fewer, each task's
    initial states are dealt (interleaved) into shards, so that one task's evaluation also
    runs in parallel; each shard appends to its own file ``episodes_taskNN_partJofN.csv``, so
    that no two processes ever write one file, and a resume reads all of a task's files.

    Examples:
        >>> plan_work([0, 1, 2], 4, 2)
        [[(0, (0, 1, 2, 3), ''), (2, (0, 1, 2, 3), '')], [(1, (0, 1, 2, 3), '')]]
        >>> plan_work([3], 5, 2)
        [[(3, (0, 2, 4), '_part0of2')], [(3, (1, 3), '_part1of2')]]
    """
    states = tuple(range(trials))
    if workers <= len(task_ids):
        return [[(t, states, "") for t in task_ids[w::workers]] for w in range(workers)]
    shards = max(1, min(trials, workers // len(task_ids)))
    return [
        [(t, states[j::shards], f"_part{j}of{shards}" if shards > 1 else "")]
        for t in task_ids
        for j in range(shards)
    ]


def _run_tasks(args: tuple) -> list[dict[str, Any]]:
    """Worker: its units' episodes, appended to the units' CSV files as they finish."""
    (policy, suite, units, budget, aggregation, out_dir, convention, max_steps, device, text) = args
    torch.set_num_threads(1)
    from torchrl.envs import InitTracker, TransformedEnv

    from mpcot_rl.envs import LiberoEnv

    actor, needs = _load_actor(policy, budget, aggregation, device, text)
    rows: list[dict[str, Any]] = []
    for task_id, states, suffix in units:
        path = Path(out_dir) / f"episodes_task{task_id:02d}{suffix}.csv"
        done = finished_episodes(Path(out_dir), task_id)
        todo = [k for k in states if k not in done]
        rows.extend(r for k, r in done.items() if k in states)
        if not todo:
            continue
        base = LiberoEnv(
            suite,
            task_id,
            image_size=needs["image_size"],
            wrist_image=needs["wrist"],
            gripper_convention=convention,
            max_episode_steps=max_steps,
        )
        env = TransformedEnv(base, InitTracker())
        try:
            new_file = not path.exists()
            with open(path, "a", newline="") as f:
                writer = csv.DictWriter(f, fieldnames=EPISODE_COLUMNS)
                if new_file:
                    writer.writeheader()
                for k in todo:
                    t0 = time.perf_counter()
                    td = env.reset(init_state_id=k)
                    traj = env.rollout(
                        base.max_episode_steps,
                        actor,
                        tensordict=td,
                        auto_reset=False,
                        break_when_any_done=True,
                    )
                    row = {
                        "suite": suite,
                        "task_id": task_id,
                        "init_state_id": k,
                        "success": int(bool(traj["next", "success"].any())),
                        "steps": int(traj.batch_size[0]),
                        "seconds": round(time.perf_counter() - t0, 3),
                    }
                    writer.writerow(row)
                    f.flush()
                    rows.append(row)
                    logger.info(
                        "%s task %d init state %d: %s in %d steps",
                        suite,
                        task_id,
                        k,
                        "success" if row["success"] else "failure",
                        row["steps"],
                    )
        finally:
            env.close()
    return rows


def _instructions(suite: str, task_ids: Sequence[int]) -> dict[int, str]:
    from mpcot_rl.envs.libero import check_libero

    try:
        from mpcot_rl.envs.libero import _import_libero

        _import_libero(check_libero())
        from libero.libero import benchmark

        bench = benchmark.get_benchmark_dict()[suite]()
        return {i: bench.get_task(i).language for i in task_ids}
    except Exception as err:  # the instructions only label the report
        logger.warning("could not read the task instructions: %s", err)
        return {i: "" for i in task_ids}


def evaluate_libero(
    policy: str | Path,
    suite: str,
    *,
    tasks: str | Sequence[int] | None = None,
    trials: int | None = None,
    budget: tuple[int, int] | None = None,
    aggregation: str | None = None,
    gripper_convention: str = "libero",
    max_steps: int | None = None,
    workers: int = 1,
    out_dir: str | Path,
    device: str = "cpu",
    instruction: str | None = None,
) -> dict[str, Any]:
    """Runs the LIBERO protocol for ``policy`` on ``suite`` (resumable through ``out_dir``).

    Args:
        policy: a checkpoint folder, or ``"random"``.
        suite: a LIBERO suite (:data:`mpcot_rl.envs.libero.SUITES`).
        tasks: task indices (``"0,3-5"`` or a list; default all).
        trials: episodes per task, from initial states ``0..trials - 1`` (default: the
            protocol's 50).
        budget: ``(K, M)`` (default: the checkpoint's).
        aggregation: ``soft``, ``hard`` or ``uniform`` (default: the checkpoint's).
        gripper_convention: the sign convention the policy's gripper dimension was trained in.
        max_steps: override the suite's step limit (tests, quick looks; not the protocol).
        workers: processes; tasks are split between them.
        out_dir: where the per-episode CSV files, ``per_task.csv`` and ``summary.json`` go.
        device: where the policy runs (``cpu``, ``cuda``, ``cuda:N``, ``auto``); the simulator
            stays on the CPU and each query's inputs are moved.
        instruction: query the policy with this instruction instead of each task's (the
            language ablation); part of the run's settings.

    Returns:
        The summary: per-task and per-suite successes with 95 % Wilson intervals, episodes per
        hour of this run, and what was evaluated.

    Raises:
        ValueError: for a bad suite, task list, trial count or worker count, a checkpoint that
            does not fit LIBERO's observation and action spaces, or a resume of ``out_dir``
            with different settings.
    """
    from mpcot_rl.envs.libero import libero_protocol

    protocol = libero_protocol(suite)
    task_ids = parse_task_ids(tasks, num_tasks=protocol.num_tasks)
    trials = protocol.trials_per_task if trials is None else trials
    if isinstance(trials, bool) or not isinstance(trials, int) or not 1 <= trials <= 50:
        raise ValueError(f"trials must be an int in 1..50 (fixed initial states), got {trials!r}")
    if not isinstance(workers, int) or workers < 1:
        raise ValueError(f"workers must be a positive int, got {workers!r}")
    policy = str(policy)
    if policy != "random" and not Path(policy).is_dir():
        raise ValueError(f"policy must be a checkpoint folder or 'random', got {policy!r}")
    from mpcot_rl.device import resolve_device

    device = str(resolve_device(device))  # a bad name or a missing GPU fails here
    _load_actor(policy, budget, aggregation, device, instruction)  # fail here, not in a worker
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    settings = {
        "policy": policy,
        "suite": suite,
        "budget": list(budget) if budget else None,
        "aggregation": aggregation,
        "gripper_convention": gripper_convention,
        "max_steps": max_steps or protocol.max_steps,
        "settle_steps": protocol.settle_steps,
        # only when set: folders written before the option resume unchanged
        **({"instruction": instruction} if instruction is not None else {}),
    }
    run_file = out / "run.json"
    if run_file.exists():
        before = json.loads(run_file.read_text())
        if before != settings:
            changed = sorted(k for k in settings if before.get(k) != settings[k])
            raise ValueError(
                f"{out} holds episodes produced with different settings ({changed}: "
                f"{[before.get(k) for k in changed]} then, {[settings[k] for k in changed]} "
                "now); use another --out"
            )
    write_json(run_file, settings)
    already = sum(sum(1 for k in finished_episodes(out, t) if k < trials) for t in task_ids)
    jobs = [
        (
            policy,
            suite,
            units,
            budget,
            aggregation,
            str(out),
            gripper_convention,
            max_steps,
            device,
            instruction,
        )
        for units in plan_work(task_ids, trials, workers)
    ]
    workers = len(jobs)
    t0 = time.perf_counter()
    if workers == 1:
        parts = [_run_tasks(jobs[0])]
    else:
        with concurrent.futures.ProcessPoolExecutor(
            max_workers=workers, mp_context=mp.get_context("spawn")
        ) as pool:
            parts = list(pool.map(_run_tasks, jobs))
    wall = time.perf_counter() - t0
    rows = [r for part in parts for r in part if int(r["init_state_id"]) < trials]
    new = len(rows) - already
    return _summarise(rows, suite, task_ids, trials, settings, out, wall, new)


def _summarise(
    rows: list[dict[str, Any]],
    suite: str,
    task_ids: list[int],
    trials: int,
    settings: dict[str, Any],
    out: Path,
    wall: float,
    new: int,
) -> dict[str, Any]:
    instructions = _instructions(suite, task_ids)
    per_task = []
    for t in task_ids:
        ok = [int(r["success"]) for r in rows if int(r["task_id"]) == t]
        lo, hi = wilson_interval(sum(ok), len(ok))
        per_task.append(
            {
                "suite": suite,
                "task_id": t,
                "instruction": instructions.get(t, ""),
                "trials": len(ok),
                "successes": sum(ok),
                "success_rate": sum(ok) / max(len(ok), 1),
                "ci_low": lo,
                "ci_high": hi,
            }
        )
    n = sum(p["trials"] for p in per_task)
    s = sum(p["successes"] for p in per_task)
    lo, hi = wilson_interval(s, n)
    with open(out / "per_task.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(per_task[0]))
        writer.writeheader()
        writer.writerows(per_task)
    summary = {
        **settings,
        "tasks": task_ids,
        "trials_per_task": trials,
        "episodes": n,
        "successes": s,
        "success_rate": s / max(n, 1),
        "ci_low": lo,
        "ci_high": hi,
        "episodes_this_run": new,
        "wall_seconds_this_run": round(wall, 1),
        "episodes_per_hour": round(3600 * new / wall, 1) if new > 0 and wall > 0 else None,
        "per_task": per_task,
    }
    write_json(out / "summary.json", summary)
    atomic_write_text(out / "summary.md", format_libero_summary(summary) + "\n")
    return summary


def format_libero_summary(summary: dict[str, Any]) -> str:
    """The per-task table and the suite line of :func:`evaluate_libero`'s summary (Markdown)."""
    lines = [
        f"LIBERO {summary['suite']}: {summary['policy']}",
        "",
        "| task | instruction | successes | rate [95 % CI] |",
        "|---|---|---|---|",
    ]
    for p in summary["per_task"]:
        lines.append(
            f"| {p['task_id']} | {p['instruction']} | {p['successes']}/{p['trials']} | "
            f"{100 * p['success_rate']:.1f} % [{100 * p['ci_low']:.1f}, {100 * p['ci_high']:.1f}] |"
        )
    lines.append(
        f"| suite | | {summary['successes']}/{summary['episodes']} | "
        f"{100 * summary['success_rate']:.1f} % "
        f"[{100 * summary['ci_low']:.1f}, {100 * summary['ci_high']:.1f}] |"
    )
    eph = summary.get("episodes_per_hour")
    lines += [
        "",
        f"{summary['episodes_this_run']} episodes run now in {summary['wall_seconds_this_run']} s"
        + (f" ({eph} episodes/hour)" if eph else "")
        + f"; step limit {summary['max_steps']}, {summary['settle_steps']} settle steps.",
    ]
    return "\n".join(lines)
