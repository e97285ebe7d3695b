"""Env-stepping benchmark: ManiSkillEnv against raw ManiSkill, for 1 and 2 processes.

For each observation mode it measures, in the same run:

- one process: raw ManiSkill ``BaseEnv.step`` on the env that ``ManiSkillEnv`` wraps (same
  instance, same configuration, same random actions) and ``ManiSkillEnv.step_and_maybe_reset``
  (what TorchRL collectors call), in alternating blocks so that load from other programs hits
  both alike;
- two processes: two raw ManiSkill envs in two worker processes, and a TorchRL ``ParallelEnv``
  of two ``ManiSkillEnv`` workers; aggregate env steps per second.

The overhead is ``raw steps/s / torchrl steps/s - 1``. Both loops reset at the same horizon.
The CLI owner wires :func:`add_arguments` and :func:`run` as ``mpcot bench-env``.

Examples:
    >>> import argparse
    >>> from mpcot_rl.envs import benchmark
    >>> parser = argparse.ArgumentParser()
    >>> _ = benchmark.add_arguments(parser)
    >>> args = parser.parse_args(["--modes", "state", "--steps", "10"])
    >>> args.task, args.modes, args.processes
    ('PickCube', ['state'], [1, 2])
"""

from __future__ import annotations

import argparse
import logging
import multiprocessing as mp
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import torch

from .tasks import get_task

__all__ = ["BenchResult", "add_arguments", "bench_one_process", "bench_two_processes", "run"]

logger = logging.getLogger(__name__)


@dataclass
class BenchResult:
    """Throughput of one configuration.

    Attributes:
        task: task name.
        obs_mode: ``"state"`` or ``"rgb"``.
        processes: number of env processes.
        privileged: whether the ``privileged`` sub-TensorDict was written.
        privileged_entries: which of it: ``"all"``, ``"poses"`` (all but ``sim_state``),
            ``"none"``, or the entries' names.
        image_size: camera side in rgb mode (0 in state mode).
        cameras: the cameras rendered in rgb mode (``"-"`` in state mode).
        env: ``"bare"`` (``ManiSkillEnv`` alone), ``"make_env"`` (inside the
            ``TransformedEnv`` with ``InitTracker`` that :func:`~mpcot_rl.envs.make_env` returns
            and evaluation uses) or ``"parallel"`` (``ParallelEnv`` of two).
        steps: env steps timed per loop kind (all processes together).
        raw_steps_per_s: raw ManiSkill stepping (total steps / total time).
        env_steps_per_s: ManiSkillEnv (TorchRL) stepping (total steps / total time).
        overhead: median over alternating rounds of (TorchRL time / raw time) - 1; robust to
            load from other programs, which hits single rounds.
    """

    task: str
    obs_mode: str
    processes: int
    privileged: bool
    steps: int
    raw_steps_per_s: float
    env_steps_per_s: float
    overhead: float
    privileged_entries: str = "all"
    image_size: int = 0
    cameras: str = "-"
    env: str = "bare"

    @property
    def overhead_total(self) -> float:
        """raw steps/s over TorchRL steps/s from the totals, minus 1 (sensitive to load spikes)."""
        return self.raw_steps_per_s / self.env_steps_per_s - 1.0


def _actions(n: int, dim: int, seed: int) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.rand(n, dim, generator=gen) * 2 - 1


def _raw_loop(raw: Any, actions: torch.Tensor, horizon: int) -> float:
    """Step a ManiSkill env with ``actions``, resetting at ``horizon`` or termination."""
    start = time.perf_counter()
    for action in actions:
        _, _, terminated, _, _ = raw.step(action)
        if bool(terminated.any()) or int(raw.elapsed_steps.max()) >= horizon:
            raw.reset()
    return time.perf_counter() - start


def _env_loop(env: Any, td: Any, actions: torch.Tensor) -> tuple[float, Any]:
    shape = env.action_spec.shape
    start = time.perf_counter()
    for action in actions:
        td.set("action", action.expand(shape))
        _, td = env.step_and_maybe_reset(td)
    return time.perf_counter() - start, td


def _entries_label(privileged: bool | Sequence[str]) -> str:
    from .maniskill import POSE_KEYS, PRIVILEGED_KEYS, _privileged_keys

    keys = _privileged_keys(privileged)
    if not keys:
        return "none"
    if keys == PRIVILEGED_KEYS:
        return "all"
    return "poses" if keys == POSE_KEYS else "+".join(keys)


def _result(
    task: str,
    mode: str,
    procs: int,
    privileged: bool | Sequence[str],
    steps: int,
    raw_t: list,
    env_t: list,
) -> BenchResult:
    ratios = sorted(e / r for e, r in zip(env_t, raw_t, strict=True))
    median = (
        ratios[len(ratios) // 2]
        if len(ratios) % 2
        else 0.5 * sum(ratios[len(ratios) // 2 - 1 : len(ratios) // 2 + 1])
    )
    label = _entries_label(privileged)
    return BenchResult(
        task,
        mode,
        procs,
        label != "none",
        steps,
        steps / sum(raw_t),
        steps / sum(env_t),
        median - 1,
        label,
    )


def bench_one_process(
    task: str,
    obs_mode: str,
    *,
    steps: int = 300,
    block: int = 10,
    privileged: bool | Sequence[str] = True,
    image_size: int = 128,
    seed: int = 0,
    cameras: Sequence[str] | None = None,
    wrapped: bool = False,
) -> BenchResult:
    """Raw ManiSkill vs ManiSkillEnv stepping in this process, in alternating blocks.

    Both loops drive the same ManiSkill instance (the one ManiSkillEnv wraps) with the same
    random actions, so the only difference is the TorchRL layer.

    Args:
        task: registered task name.
        obs_mode: ``"state"`` or ``"rgb"``.
        steps: env steps timed per loop kind.
        block: steps per alternating block.
        privileged: the privileged sub-TensorDict the TorchRL env writes (``ManiSkillEnv``'s
            argument: all, none, or the entries).
        image_size: camera resolution in rgb mode.
        seed: seed for the scene and the random actions.
        cameras: cameras rendered in rgb mode (``ManiSkillEnv``'s argument; None: all).
        wrapped: time the env as :func:`~mpcot_rl.envs.make_env` returns it (with TorchRL's
            ``InitTracker``, which chunked actors need) instead of ``ManiSkillEnv`` alone.

    Returns:
        The measured throughputs.
    """
    from torchrl.envs import InitTracker

    from .maniskill import ManiSkillEnv, TransformedManiSkillEnv

    base = ManiSkillEnv(
        task, obs_mode=obs_mode, image_size=image_size, privileged=privileged, cameras=cameras
    )
    env = TransformedManiSkillEnv(base, InitTracker()) if wrapped else base
    try:
        raw = base.maniskill_env
        blocks = max(1, steps // block)
        actions = _actions(block * blocks, base.action_dim, seed)
        env.set_seed(seed)
        td = env.reset()
        # warm-up (first calls allocate buffers)
        _raw_loop(raw, actions[:3], env.max_episode_steps)
        _, td = _env_loop(env, td, actions[:3])
        raw_t, env_t = [], []
        for i in range(blocks):
            chunk = actions[i * block : (i + 1) * block]
            raw_t.append(_raw_loop(raw, chunk, env.max_episode_steps))
            dt, td = _env_loop(env, td, chunk)
            env_t.append(dt)
        res = _result(task, obs_mode, 1, privileged, block * blocks, raw_t, env_t)
        res.env = "make_env" if wrapped else "bare"
        return _with_cameras(res, image_size, cameras)
    finally:
        env.close()


def _with_cameras(res: BenchResult, image_size: int, cameras: Sequence[str] | None) -> BenchResult:
    if res.obs_mode == "rgb":
        res.image_size = image_size
        res.cameras = "all" if cameras is None else "+".join(cameras)
    return res


def _raw_worker(
    task: str,
    obs_mode: str,
    image_size: int,
    rounds: int,
    steps: int,
    seed: int,
    barrier: Any,
    queue: Any,
    cameras: Sequence[str] | None = None,
) -> None:
    from .maniskill import ManiSkillEnv

    # the same construction path as the TorchRL env; only the stepping is raw
    env = ManiSkillEnv(
        task, obs_mode=obs_mode, image_size=image_size, privileged=False, cameras=cameras
    )
    raw = env.maniskill_env
    raw.reset(seed=seed)
    actions = _actions(steps, env.action_dim, seed)
    _raw_loop(raw, actions[:3], env.max_episode_steps)
    for _ in range(rounds):
        barrier.wait()
        queue.put(_raw_loop(raw, actions, env.max_episode_steps))
    env.close()


def bench_two_processes(
    task: str,
    obs_mode: str,
    *,
    steps: int = 300,
    rounds: int = 5,
    privileged: bool | Sequence[str] = True,
    image_size: int = 128,
    seed: int = 0,
    start_method: str = "spawn",
    cameras: Sequence[str] | None = None,
) -> BenchResult:
    """Two raw ManiSkill worker processes vs a TorchRL ``ParallelEnv`` of two ManiSkillEnvs.

    The ``ParallelEnv`` is configured as :func:`mpcot_rl.envs.make_env` does
    (:func:`~mpcot_rl.envs.maniskill.parallel_env_kwargs`). Both sets of processes stay alive
    and take turns (``rounds`` alternating rounds of
    ``steps // rounds`` steps per process), so load from other programs hits both alike.

    Args:
        task: registered task name.
        obs_mode: ``"state"`` or ``"rgb"``.
        steps: env steps per process and loop kind.
        rounds: number of alternating rounds.
        privileged: write the privileged sub-TensorDict in the TorchRL env.
        image_size: camera resolution in rgb mode.
        seed: seed for the scenes and the random actions.
        start_method: multiprocessing start method for both.
        cameras: cameras rendered in rgb mode (None: all).

    Returns:
        Aggregate throughputs (both processes together).
    """
    from functools import partial

    from torchrl.envs import ParallelEnv

    from .maniskill import ManiSkillEnv, parallel_env_kwargs

    per_round = max(1, steps // rounds)
    ctx = mp.get_context(start_method)
    barrier = ctx.Barrier(3)
    queue = ctx.Queue()
    procs = [
        ctx.Process(
            target=_raw_worker,
            args=(task, obs_mode, image_size, rounds, per_round, seed + i, barrier, queue, cameras),
            daemon=True,
        )
        for i in range(2)
    ]
    for p in procs:
        p.start()
    env = ParallelEnv(
        2,
        partial(
            ManiSkillEnv,
            task,
            obs_mode=obs_mode,
            image_size=image_size,
            privileged=privileged,
            cameras=cameras,
        ),
        mp_start_method=start_method,
        **parallel_env_kwargs(2),
    )
    try:
        env.set_seed(seed)
        td = env.reset()
        actions = _actions(per_round, env.action_spec.shape[-1], seed)
        _, td = _env_loop(env, td, actions[:3])
        raw_t, env_t = [], []
        for _ in range(rounds):
            barrier.wait()
            raw_t.append(max(queue.get(), queue.get()))
            dt, td = _env_loop(env, td, actions)
            env_t.append(dt)
    finally:
        env.close()
        for p in procs:
            p.join(timeout=30)
    res = _result(task, obs_mode, 2, privileged, 2 * per_round * rounds, raw_t, env_t)
    res.env = "parallel"
    return _with_cameras(res, image_size, cameras)


def add_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the benchmark's options to ``parser`` (for ``mpcot bench-env``)."""
    parser.add_argument("--task", default="PickCube", help="registered task (default PickCube)")
    parser.add_argument(
        "--modes",
        nargs="+",
        default=["state", "rgb"],
        choices=["state", "rgb"],
        help="observation modes to benchmark",
    )
    parser.add_argument(
        "--processes",
        nargs="+",
        type=int,
        default=[1, 2],
        choices=[1, 2],
        help="process counts to benchmark",
    )
    parser.add_argument(
        "--steps", type=int, default=300, help="env steps per loop in state mode (per process)"
    )
    parser.add_argument(
        "--rgb-steps", type=int, default=40, help="env steps per loop in rgb mode (per process)"
    )
    parser.add_argument(
        "--image-size",
        type=int,
        nargs="+",
        default=[128],
        help="camera resolution(s) in rgb mode (e.g. 64 96 128)",
    )
    parser.add_argument(
        "--cameras",
        nargs="+",
        default=["all"],
        help="camera sets rendered in rgb mode, each 'all' or a '+'-joined list of image, "
        "wrist_image, right_wrist_image (e.g. all image)",
    )
    parser.add_argument(
        "--also-unprivileged",
        action="store_true",
        help="also time ManiSkillEnv without the privileged sub-TensorDict",
    )
    parser.add_argument(
        "--also-poses",
        action="store_true",
        help="also time ManiSkillEnv with the privileged poses only (no sim_state: what the "
        "privileged progress evaluator reads)",
    )
    parser.add_argument(
        "--also-wrapped",
        action="store_true",
        help="also time each one-process configuration inside make_env's TransformedEnv "
        "(InitTracker), as evaluation and the collectors step it",
    )
    parser.add_argument("--seed", type=int, default=0)
    return parser


def _table(results: list[BenchResult]) -> str:
    head = (
        f"{'task':<14}{'obs':<7}{'px':>5}{'cameras':>18}{'procs':>6}{'env':>9}{'privileged':>11}"
        f"{'steps':>7}"
        f"{'raw steps/s':>13}{'torchrl steps/s':>17}{'overhead':>10}{'(totals)':>10}"
    )
    lines = [head, "-" * len(head)]
    for r in results:
        lines.append(
            f"{r.task:<14}{r.obs_mode:<7}{r.image_size or '-':>5}{r.cameras:>18}{r.processes:>6}"
            f"{r.env:>9}{r.privileged_entries:>11}{r.steps:>7}"
            f"{r.raw_steps_per_s:>13.1f}{r.env_steps_per_s:>17.1f}{100 * r.overhead:>9.1f}%"
            f"{100 * r.overhead_total:>9.1f}%"
        )
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    """Run the benchmark from parsed arguments and print its table; returns an exit code."""
    task = get_task(args.task).name
    if args.steps < 6 or args.rgb_steps < 6:
        raise ValueError(
            f"--steps and --rgb-steps must be at least 6, got {args.steps}, {args.rgb_steps}"
        )
    from .maniskill import POSE_KEYS

    variants: list[bool | Sequence[str]] = [True]
    if args.also_poses:
        variants.append(POSE_KEYS)
    if args.also_unprivileged:
        variants.append(False)
    camera_sets = [None if c == "all" else tuple(c.split("+")) for c in args.cameras]
    results: list[BenchResult] = []
    for mode in args.modes:
        steps = args.steps if mode == "state" else args.rgb_steps
        looks = [(s, c) for s in args.image_size for c in camera_sets] if mode == "rgb" else []
        for size, cams in looks or [(args.image_size[0], None)]:
            for procs in args.processes:
                for privileged in variants:
                    kw: dict[str, Any] = dict(
                        steps=steps,
                        privileged=privileged,
                        image_size=size,
                        seed=args.seed,
                        cameras=cams,
                    )
                    if procs == 1:
                        runs = [bench_one_process(task, mode, **kw)]
                        if args.also_wrapped:
                            runs.append(bench_one_process(task, mode, wrapped=True, **kw))
                    else:
                        runs = [bench_two_processes(task, mode, **kw)]
                    for res in runs:
                        logger.debug("%s", asdict(res))
                        results.append(res)
    print(_table(results))
    print(
        "overhead: median over alternating rounds of torchrl time / raw time - 1 (goal < 10%); "
        "(totals): the same from total times. 1 process: the same env instance in alternating "
        "blocks of 10 steps; 2 processes: 2 raw workers vs torchrl ParallelEnv(2), alternating; "
        "env: ManiSkillEnv alone (bare), in make_env's TransformedEnv with InitTracker, or "
        "ParallelEnv(2) (parallel)."
    )
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m mpcot_rl.envs.benchmark`` entry point."""
    parser = add_arguments(argparse.ArgumentParser(description=__doc__.split("\n")[0]))
    logging.basicConfig(level=logging.WARNING)
    return run(parser.parse_args(argv))


if __name__ == "__main__":
    raise SystemExit(main())
