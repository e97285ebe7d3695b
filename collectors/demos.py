"""Expert demonstrations from ManiSkill's motion planners: ``mpcot demos``.

For each seed, ManiSkill's motion-planning solution plans the episode in ``pd_joint_pos``,
ManiSkill's trajectory-replay conversion turns the plan into the target control mode (the task's
registered default, e.g. ``pd_ee_delta_pos`` for PickCube), and the converted actions are replayed
open loop from the same seed while every step is recorded (see :mod:`mpcot_rl.collectors.expert`
for the three stages and :mod:`mpcot_rl.collectors.storage` for the stored keys). Episodes whose
plan, conversion or replay does not end in success are dropped and counted by reason.

Seeds:
    Demonstrations use seeds ``DEMO_SEED_START`` (0) upwards, one seed per attempted episode, in
    increasing order; a run stores the first ``num_episodes`` seeds that succeed. Evaluation uses
    seeds from ``EVAL_SEED_START`` (10_000) upwards, so the two ranges are disjoint as long as a
    demo set attempts fewer than 10_000 seeds (:func:`generate_demos` refuses to cross it).
    ``metadata["seeds"]`` lists the seeds of the stored episodes, ``metadata["seed_range"]`` the
    attempted range.

Resuming:
    Each finished episode is written atomically to ``<out>/episodes/ep_<seed>/`` (a memmap
    TensorDict, renamed into place when complete), each dropped seed to
    ``<out>/episodes/failed_<seed>.json``. A later run with the same ``--out`` (and the same task,
    modes and image size, checked against ``<out>/config.json``) skips every seed it finds there,
    so an interrupted run continues where it stopped and a finished run can be extended (ask for
    more episodes). The consolidated storage and ``metadata.json`` are rebuilt at the end of each
    run from the episode folders, which are kept.

LIBERO:
    ``--task libero_object|libero_spatial --libero-task N`` scripts LIBERO-Object or
    LIBERO-Spatial demonstrations from the simulator's privileged object poses instead
    (:mod:`mpcot_rl.collectors.libero_expert`; no download): the same storage, resumable per
    initial state, ``--obs-mode rgb`` for the agent-view and wrist images at ``--image-size``,
    ``state`` for none.

Examples:
    >>> import argparse
    >>> parser = argparse.ArgumentParser(prog="mpcot demos")
    >>> add_arguments(parser)
    >>> args = parser.parse_args(["--task", "PickCube", "--out", "data/pickcube"])
    >>> args.num_episodes, args.obs_mode, args.workers, args.seed_start
    (100, 'state', 1, 0)
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import shutil
import signal
import tempfile
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import torch
from tensordict import NonTensorStack, TensorDict

from mpcot_rl.collectors.storage import (
    DEMO_FORMAT_VERSION,
    EPISODES_DIR,
    STORAGE_DIR,
    environment_versions,
    finalize_demo_set,
    prepare_episode_folder,
    scan_episodes,
    write_episode_outcome,
    write_json_atomic,
)

if TYPE_CHECKING:
    from mpcot_rl.envs.tasks import TaskSpec

__all__ = [
    "DEMO_SEED_START",
    "EVAL_SEED_START",
    "SUPPORTED_CONTROL_MODES",
    "DemoConfig",
    "NoDemonstrationsError",
    "NoMotionPlannerError",
    "add_arguments",
    "generate_demos",
    "resolve_demo_task",
    "run",
]

# one home each (re-exported): the convertible control modes with the tasks, seeds in mpcot_rl.seeds
from mpcot_rl.envs.tasks import SUPPORTED_CONTROL_MODES
from mpcot_rl.processes import Terminated, exit_status, run_worker_pool
from mpcot_rl.processes import exit_with_parent as _exit_with_parent
from mpcot_rl.seeds import DEMO_SEED_START, EVAL_SEED_START

logger = logging.getLogger(__name__)


_OBS_MODES = ("state", "rgb")


class NoMotionPlannerError(ValueError):
    """The task exists but ManiSkill ships no motion-planning solution for it."""


class NoDemonstrationsError(RuntimeError):
    """Every attempted seed was dropped, so there is nothing to store."""


_Terminated = Terminated  # SIGTERM: the workers are stopped at once, finished episodes kept


@dataclasses.dataclass(frozen=True)
class DemoConfig:
    """What identifies a demo set; a resumed run must match the folder's ``config.json``.

    Attributes:
        task: registry name of the task, e.g. ``"PickCube"``.
        env_id: ManiSkill env id.
        obs_mode: ``"state"`` or ``"rgb"``.
        control_mode: control mode of the stored actions.
        image_size: camera width = height (rgb mode; recorded for state mode too, unused).
        robot_uids: ManiSkill robot used for planning, conversion and recording (one per arm
            for a two-arm task; a list in ``config.json``).
        reward_mode: ManiSkill reward mode of the recorded rewards.
        seed_start: first demo seed.
        grasp_modes: 1 for ManiSkill's planner; 2 for multimodal grasps
            (:class:`~mpcot_rl.collectors.expert.ExpertEpisodeMaker`). Left out of
            ``config.json`` when 1, so sets made before the option resume unchanged.
        mode_assignment: how a seed's mode is drawn (``"coin"`` or ``"alternate"``,
            :func:`~mpcot_rl.collectors.expert.grasp_mode_of_seed`); left out when ``"coin"``.
    """

    task: str
    env_id: str
    obs_mode: str
    control_mode: str
    image_size: int
    robot_uids: str | tuple[str, ...]
    reward_mode: str
    seed_start: int = DEMO_SEED_START
    grasp_modes: int = 1
    mode_assignment: str = "coin"

    def to_json(self) -> dict[str, Any]:
        """JSON-ready dict, with the format version."""
        record = dataclasses.asdict(self)
        if isinstance(self.robot_uids, tuple):
            record["robot_uids"] = list(self.robot_uids)
        if self.grasp_modes == 1:
            del record["grasp_modes"]
        if self.mode_assignment == "coin":
            del record["mode_assignment"]
        return {**record, "format_version": DEMO_FORMAT_VERSION}


def resolve_demo_task(task: str) -> TaskSpec:
    """The registry spec of ``task``, checked for a ManiSkill motion-planning solution.

    Args:
        task: short name (``"PickCube"``) or ManiSkill id (``"PickCube-v1"``).

    Returns:
        The task's ``TaskSpec`` from :mod:`mpcot_rl.envs.tasks`.

    Raises:
        ValueError: the task is unknown.
        NoMotionPlannerError: the task has no motion-planning solution (no experts offline).

    Examples:
        >>> resolve_demo_task("PickCube-v1").name
        'PickCube'
        >>> try:
        ...     resolve_demo_task("PokeCube")
        ... except NoMotionPlannerError as err:
        ...     print(str(err)[:50])
        PokeCube has no ManiSkill motion-planning solution
    """
    from mpcot_rl.envs.tasks import UnknownTaskError, get_task, list_tasks

    try:
        spec = get_task(task)
    except UnknownTaskError as err:
        raise ValueError(str(err)) from err
    if not spec.has_motion_planner:
        with_mp = [t for t in list_tasks() if get_task(t).has_motion_planner]
        raise NoMotionPlannerError(
            f"{spec.name} has no ManiSkill motion-planning solution, so no expert "
            f"demonstrations can be generated offline; tasks with one: {', '.join(with_mp)}"
        )
    return spec


def _make_config(
    task: str,
    obs_mode: str,
    control_mode: str | None,
    image_size: int,
    seed_start: int,
    robot_uids: str | None = None,
    grasp_modes: int = 1,
    mode_assignment: str = "coin",
) -> DemoConfig:
    spec = resolve_demo_task(task)
    from mpcot_rl.collectors.expert import (
        check_arms_control_mode,
        check_grasp_modes,
        grasp_mode_of_seed,
    )

    check_grasp_modes(spec.name, grasp_modes)
    grasp_mode_of_seed(0, grasp_modes, mode_assignment)  # checks the assignment
    if obs_mode not in _OBS_MODES:
        raise ValueError(f"obs_mode must be one of {_OBS_MODES}, got {obs_mode!r}")
    mode = control_mode or spec.default_control_mode
    if mode not in SUPPORTED_CONTROL_MODES:
        raise ValueError(
            f"control mode {mode!r} cannot be reached by ManiSkill's conversion from "
            f"pd_joint_pos; choose from {', '.join(SUPPORTED_CONTROL_MODES)}"
        )
    if image_size < 16:
        raise ValueError(f"image_size must be at least 16, got {image_size}")
    if not 0 <= seed_start < EVAL_SEED_START:
        raise ValueError(
            f"seed_start must be in [0, {EVAL_SEED_START}) (evaluation seeds start at "
            f"{EVAL_SEED_START}), got {seed_start}"
        )
    if robot_uids is not None and (not isinstance(robot_uids, str) or not robot_uids):
        raise ValueError(f"robot_uids must be a ManiSkill robot name, got {robot_uids!r}")
    robot = robot_uids or (spec.rgb_robot_uids if obs_mode == "rgb" else spec.robot_uids)
    if not isinstance(robot, str):
        from mpcot_rl.collectors.expert import PROJECT_SOLUTIONS

        if spec.env_id not in PROJECT_SOLUTIONS:
            raise NoMotionPlannerError(
                f"{spec.name} is multi-robot; the Panda planners do not apply"
            )
        if robot_uids is not None:
            raise ValueError(f"{spec.name} has two arms: --robot cannot change them")
        check_arms_control_mode(spec.name, spec.num_arms, mode)
    return DemoConfig(
        task=spec.name,
        env_id=spec.env_id,
        obs_mode=obs_mode,
        control_mode=mode,
        image_size=image_size,
        robot_uids=robot,
        reward_mode=spec.default_reward_mode,
        seed_start=seed_start,
        grasp_modes=grasp_modes,
        mode_assignment=mode_assignment,
    )


# --------------------------------------------------------------------------------------------- #
# worker side (one ExpertEpisodeMaker per process)
# --------------------------------------------------------------------------------------------- #
_WORKER: dict[str, Any] = {}


def _worker_init(config: dict[str, Any], episodes_dir: str, spawned: bool) -> None:
    if spawned:  # no orphans: a worker outlives a killed `mpcot demos` by at most a second
        _exit_with_parent()
    # one CPU env per process: keep torch from oversubscribing the cores
    torch.set_num_threads(1)
    from mpcot_rl.collectors.expert import ExpertEpisodeMaker

    if spawned:  # a spawned worker: Ctrl-C is the main process's business (it lets us finish)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        # after the import: ManiSkill sets its logger's level when it is imported
        for name in ("mani_skill", "py.warnings"):
            logging.getLogger(name).setLevel(logging.ERROR)

    _WORKER["maker"] = ExpertEpisodeMaker(
        config["task"],
        control_mode=config["control_mode"],
        obs_mode=config["obs_mode"],
        image_size=config["image_size"],
        robot_uids=(
            tuple(config["robot_uids"])
            if isinstance(config["robot_uids"], list)
            else config["robot_uids"]
        ),
        reward_mode=config["reward_mode"],
        grasp_modes=config.get("grasp_modes", 1),
        mode_assignment=config.get("mode_assignment", "coin"),
    )
    _WORKER["episodes_dir"] = Path(episodes_dir)


def _worker_episode(seed: int) -> dict[str, Any]:
    outcome, steps = _WORKER["maker"].make(seed)
    write_episode_outcome(_WORKER["episodes_dir"], outcome, steps)
    return dataclasses.asdict(outcome)


# --------------------------------------------------------------------------------------------- #
# main process
# --------------------------------------------------------------------------------------------- #
def _seed_stream(start: int, done: set[int]) -> Iterator[int]:
    seed = start
    while True:
        if seed not in done:
            yield seed
        seed += 1


def generate_demos(
    task: str,
    num_episodes: int,
    out: str | os.PathLike[str],
    *,
    obs_mode: str = "state",
    control_mode: str | None = None,
    image_size: int = 128,
    workers: int = 1,
    seed_start: int = DEMO_SEED_START,
    max_attempts: int | None = None,
    overwrite: bool = False,
    progress: bool = True,
    robot_uids: str | None = None,
    grasp_modes: int = 1,
    mode_assignment: str = "coin",
) -> dict[str, Any]:
    """Generate (or complete) a demo set of ``num_episodes`` successful expert episodes.

    Args:
        task: registry task name or ManiSkill id; must have a motion-planning solution.
        num_episodes: successful episodes to store.
        out: demo-set folder; an existing one made with the same settings is resumed.
        obs_mode: ``"state"`` or ``"rgb"`` (front + wrist 3xHxW uint8 images, proprioception).
        control_mode: control mode of the stored actions; ``None`` takes the task's default.
        image_size: camera width and height in rgb mode.
        workers: worker processes (spawned; one ManiSkill CPU env set each); 0 runs in this
            process (tests, debugging).
        seed_start: first seed (see the module docstring for the seed convention).
        max_attempts: most seeds tried in total (earlier runs included) before giving up;
            default ``4 * num_episodes + 10``.
        overwrite: delete an existing demo folder at ``out`` first.
        progress: show a tqdm progress bar.
        robot_uids: ManiSkill robot to plan and record with (default: the registry's robot for
            ``obs_mode``). Record a state set with the rgb robot (``"panda_wristcam"``) to
            render its cameras later (``mpcot demos --render-from``) without a robot mismatch.
        grasp_modes: 2 makes PickCube's grasp (PickCubeObstacle's route round the box) a
            per-seed coin flip between two equally good ones (multimodal demonstrations;
            ``metadata.json`` counts each mode).
        mode_assignment: ``"coin"`` (a seeded coin per seed) or ``"alternate"`` (``seed %
            2``: as even a split as the dropped seeds allow), with ``grasp_modes=2``.

    Returns:
        The demo set's metadata (also in ``<out>/metadata.json``).

    Raises:
        ValueError: bad arguments, an unknown task or one without a planner, or an ``out``
            folder that holds something else.
        NoDemonstrationsError: every attempted seed was dropped (nothing is stored; the
            dropped seeds are remembered for a later run).
    """
    if num_episodes < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes}")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    config = _make_config(
        task,
        obs_mode,
        control_mode,
        image_size,
        seed_start,
        robot_uids,
        grasp_modes,
        mode_assignment,
    )
    max_attempts = max_attempts if max_attempts is not None else 4 * num_episodes + 10
    out = Path(out)
    episodes_dir = prepare_episode_folder(out, config.to_json(), overwrite)
    ok, failed = scan_episodes(episodes_dir)
    if ok or failed:
        logger.info("resuming %s: %d episodes done, %d seeds dropped", out, len(ok), len(failed))

    started = time.perf_counter()
    new: list[dict[str, Any]] = []
    need = num_episodes - len(ok)
    if need > 0 and len(ok) + len(failed) < max_attempts:
        new = _collect(
            config, episodes_dir, ok, failed, num_episodes, max_attempts, workers, progress
        )
    elapsed = time.perf_counter() - started

    ok, failed = scan_episodes(episodes_dir)
    meta = _consolidate(out, config, ok, failed, num_episodes, elapsed, new)
    if meta["num_episodes"] < num_episodes:
        logger.warning(
            "only %d of %d episodes succeeded within %d attempted seeds",
            meta["num_episodes"],
            num_episodes,
            max_attempts,
        )
    return meta


def _collect(
    config: DemoConfig,
    episodes_dir: Path,
    ok: dict[int, dict[str, Any]],
    failed: dict[int, dict[str, Any]],
    num_episodes: int,
    max_attempts: int,
    workers: int,
    progress: bool,
) -> list[dict[str, Any]]:
    """Run seeds until ``num_episodes`` succeeded; returns this run's outcomes.

    At most ``num_episodes - successes`` seeds are in flight, so the stored set is always the
    first ``num_episodes`` successful seeds, whatever the number of workers or completion order.
    """
    from tqdm.auto import tqdm

    seeds = _seed_stream(config.seed_start, set(ok) | set(failed))
    attempts = len(ok) + len(failed)
    n_ok = len(ok)
    drops = Counter(r["reason"] for r in failed.values())
    results: list[dict[str, Any]] = []
    bar = tqdm(
        total=num_episodes,
        initial=n_ok,
        desc=f"demos {config.task}",
        unit="ep",
        disable=not progress,
        dynamic_ncols=True,
    )

    def account(result: dict[str, Any]) -> None:
        nonlocal n_ok
        results.append(result)
        if result["ok"]:
            n_ok += 1
            bar.update(1)
        else:
            reason = result["reason"]
            drops[reason] += 1
            # exceptions are worth a look each time; expected failures only the first time
            unexpected = reason.endswith("_error") or reason == "worker_crash"
            level = logging.WARNING if unexpected else logging.INFO
            if drops[reason] > 1 and not unexpected:
                level = logging.DEBUG
            logger.log(level, "seed %d dropped (%s): %s", result["seed"], reason, result["message"])
        bar.set_postfix(dropped=sum(drops.values()), refresh=False)

    def next_seed() -> int | None:
        nonlocal attempts
        if attempts >= max_attempts:
            return None
        seed = next(seeds)
        if seed >= EVAL_SEED_START:
            return None
        attempts += 1
        return seed

    try:
        if workers == 0:
            _worker_init(config.to_json(), str(episodes_dir), spawned=False)
            try:
                while n_ok < num_episodes and (seed := next_seed()) is not None:
                    account(_worker_episode(seed))
            finally:
                _WORKER.pop("maker").close()
        else:
            _run_pool(config, episodes_dir, workers, num_episodes, lambda: n_ok, next_seed, account)
    finally:
        bar.close()
    return results


def _run_pool(
    config: DemoConfig,
    episodes_dir: Path,
    workers: int,
    num_episodes: int,
    n_ok: Callable[[], int],
    next_seed: Callable[[], int | None],
    account: Callable[[dict[str, Any]], None],
    max_restarts: int = 3,
) -> None:
    """Feed seeds to ``workers`` spawned processes (:func:`mpcot_rl.processes.run_worker_pool`)
    until ``num_episodes`` have succeeded or the seeds run out.

    When a worker process dies, every seed in flight is recorded as ``worker_crash`` (the pool
    cannot tell which one killed it) and a fresh pool continues, at most ``max_restarts`` times.
    SIGTERM (in the main thread) terminates the workers and raises :class:`_Terminated`; Ctrl-C
    lets the episodes in flight finish.
    """

    def next_job(in_flight: int) -> int | None:
        return next_seed() if n_ok() + in_flight < num_episodes else None

    def on_crash(seed: int) -> dict[str, Any]:
        record = {"seed": seed, "ok": False, "reason": "worker_crash", "seconds": {}}
        record["message"] = "the worker process died while this seed was in flight"
        write_json_atomic(episodes_dir / f"failed_{seed}.json", record)
        return record

    run_worker_pool(
        _worker_episode,
        next_job,
        account,
        workers=workers,
        initializer=_worker_init,
        initargs=(config.to_json(), str(episodes_dir), True),
        on_crash=on_crash,
        max_restarts=max_restarts,
    )


def _consolidate(
    out: Path,
    config: DemoConfig,
    ok: dict[int, dict[str, Any]],
    failed: dict[int, dict[str, Any]],
    num_episodes: int,
    elapsed: float,
    new: list[dict[str, Any]],
) -> dict[str, Any]:
    """Concatenate the first ``num_episodes`` successful episodes into ``<out>/storage``."""
    chosen = sorted(ok)[:num_episodes]
    if not chosen:
        raise NoDemonstrationsError(
            f"no episode of {config.task} succeeded ({len(failed)} seeds dropped: "
            f"{dict(Counter(r['reason'] for r in failed.values()))}); nothing to store"
        )
    last = chosen[-1] if len(chosen) == num_episodes else max([*ok, *failed])
    # counts over the attempted seed prefix that produced the stored episodes
    considered_failed = {s: r for s, r in failed.items() if s <= last}
    drops = Counter(r["reason"] for r in considered_failed.values())
    episodes = [TensorDict.load_memmap(out / EPISODES_DIR / f"ep_{s}" / "steps") for s in chosen]
    lengths = [e.shape[0] for e in episodes]
    total = sum(lengths)

    tmp = Path(tempfile.mkdtemp(dir=out, prefix=f".{STORAGE_DIR}."))
    try:
        template = episodes[0][:1].exclude("language_instruction")
        template.set("episode", torch.zeros(1, dtype=torch.int64))
        steps = template.expand(total).memmap_like(tmp)
        instructions: list[str] = []
        start = 0
        for index, episode in enumerate(episodes):
            n = episode.shape[0]
            part = episode.exclude("language_instruction").to_tensordict()
            part.set("episode", torch.full((n,), index, dtype=torch.int64))
            steps[start : start + n] = part
            instructions.extend(episode.get("language_instruction").tolist())
            start += n
        steps.unlock_().set("language_instruction", NonTensorStack.from_list(instructions))
        steps.memmap_()

        from mpcot_rl.envs.tasks import get_task

        horizon = get_task(config.task).eval_horizon
        plan_failures = drops.get("plan_error", 0) + drops.get("plan_failed", 0)
        attempted = len(chosen) + sum(drops.values())
        seconds = Counter()
        for r in new:
            seconds.update(r["seconds"])
        meta = {
            "source": "maniskill_motion_planning",
            **{k: v for k, v in config.to_json().items() if k != "format_version"},
            "instruction": instructions[0],
            "state_dim": int(steps.get(("observation", "state")).shape[-1]),
            "action_dim": int(steps.get("action").shape[-1]),
            "sim_backend": "physx_cpu",
            "recorder": "mpcot_rl.envs.ManiSkillEnv",
            "num_episodes": len(chosen),
            "counts": {
                "requested": num_episodes,
                "stored": len(chosen),
                "attempted": attempted,
                "planned_ok": attempted - plan_failures,
                "dropped": sum(drops.values()),
                "dropped_by_reason": dict(sorted(drops.items())),
            },
            "seeds": chosen,
            **(
                {"grasp_mode_counts": dict(Counter(str(ok[s]["grasp_mode"]) for s in chosen))}
                if config.grasp_modes > 1
                else {}
            ),
            "seed_range": [config.seed_start, last],
            "seed_convention": (
                f"demo seeds from {DEMO_SEED_START} upwards (first successful ones kept), "
                f"evaluation seeds from {EVAL_SEED_START} upwards"
            ),
            "episode_length": {
                "mean": total / len(lengths),
                "min": min(lengths),
                "max": max(lengths),
            },
            "eval_horizon": horizon,
            "episodes_longer_than_eval_horizon": sum(n > horizon for n in lengths),
            "last_run": {
                "seconds": round(elapsed, 2),
                "new_attempts": len(new),
                "stage_seconds": {k: round(v, 2) for k, v in seconds.items()},
            },
            "versions": environment_versions(),
        }
        return finalize_demo_set(out, tmp, steps, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------------- #
# command line
# --------------------------------------------------------------------------------------------- #
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``mpcot demos`` options to ``parser``."""
    parser.add_argument(
        "--task",
        default=None,
        help="task name, e.g. PickCube (or PickCube-v1); required unless --from-lerobot",
    )
    parser.add_argument(
        "--num-episodes", type=int, default=100, help="successful episodes to store (default 100)"
    )
    parser.add_argument(
        "--obs-mode", choices=_OBS_MODES, default="state", help="observations to record"
    )
    parser.add_argument(
        "--control-mode",
        default=None,
        help="control mode of the stored actions (default: the task's registered default, "
        "e.g. pd_ee_delta_pos for PickCube)",
    )
    parser.add_argument("--out", required=True, type=Path, help="demo-set folder (resumable)")
    parser.add_argument(
        "--workers", type=int, default=1, help="worker processes (0: in this process)"
    )
    parser.add_argument(
        "--image-size", type=int, default=128, help="camera width/height in rgb mode"
    )
    parser.add_argument(
        "--seed-start",
        type=int,
        default=DEMO_SEED_START,
        help=f"first demo seed (default {DEMO_SEED_START}; evaluation uses {EVAL_SEED_START}+)",
    )
    parser.add_argument(
        "--max-attempts",
        type=int,
        default=None,
        help="most seeds to try in total (default 4 * num_episodes + 10)",
    )
    parser.add_argument(
        "--overwrite", action="store_true", help="delete an existing demo set at --out first"
    )
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument(
        "--grasp-modes",
        type=int,
        choices=(1, 2),
        default=1,
        help="2: each PickCube seed's grasp (PickCubeObstacle: its route, left or right of the "
        "box) is a coin flip between two equally good ones (multimodal demonstrations); "
        "default 1, ManiSkill's planner (PickCubeObstacle: the left route)",
    )
    parser.add_argument(
        "--mode-assignment",
        choices=("coin", "alternate"),
        default="coin",
        help="with --grasp-modes 2: each seed's mode from a seeded coin (default) or seed %% 2 "
        "(alternate: as even a split as the dropped seeds allow)",
    )
    parser.add_argument(
        "--robot",
        default=None,
        help="ManiSkill robot to record with (default: the task's robot for --obs-mode); "
        "panda_wristcam makes a state set renderable with the wrist camera",
    )
    parser.add_argument(
        "--libero-task",
        type=int,
        default=None,
        metavar="N",
        help="with --task libero_object (a LIBERO suite): script demonstrations of the suite's "
        "task N from privileged object poses (no download); --obs-mode rgb records the "
        "agent-view and wrist images at --image-size, state records none (fast); "
        "--seed-start is the first fixed initial state (0..49) and --max-attempts caps the "
        "initial states tried",
    )
    parser.add_argument(
        "--from-lerobot",
        type=Path,
        default=None,
        metavar="DIR",
        help="instead of planning, convert this local LeRobot dataset folder into --out "
        "(--task and --control-mode then only label the metadata)",
    )
    from mpcot_rl.collectors.render import add_render_arguments

    add_render_arguments(parser)  # --render-from SRC: images for a state set, no re-planning


def _generate_from_args(args: argparse.Namespace) -> dict[str, Any]:
    return generate_demos(
        args.task,
        args.num_episodes,
        args.out,
        obs_mode=args.obs_mode,
        control_mode=args.control_mode,
        image_size=args.image_size,
        workers=args.workers,
        seed_start=args.seed_start,
        max_attempts=args.max_attempts,
        overwrite=args.overwrite,
        progress=not args.no_progress,
        robot_uids=args.robot,
        grasp_modes=args.grasp_modes,
        mode_assignment=args.mode_assignment,
    )


def run(args: argparse.Namespace) -> int:
    """Run ``mpcot demos``; prints a one-paragraph summary.

    Returns:
        0 when all requested episodes are stored, 1 when fewer succeeded within
        ``--max-attempts``, 130 when interrupted (Ctrl-C) and 143 when terminated (SIGTERM);
        finished episodes are kept, rerun to resume.
    """
    if getattr(args, "render_from", None) is not None:
        from mpcot_rl.collectors.render import run_render

        return run_render(args)
    if args.from_lerobot is not None:
        from mpcot_rl.collectors.lerobot import convert_lerobot

        meta = convert_lerobot(
            args.from_lerobot,
            args.out,
            task=args.task,
            control_mode=args.control_mode,
            overwrite=args.overwrite,
        )
        print(
            f"converted {meta['num_episodes']} LeRobot episodes ({meta['num_steps']} steps, "
            f"{meta['obs_mode']}) from {args.from_lerobot} into {args.out}"
        )
        return 0
    if args.task is None:
        raise ValueError("--task is required (or --from-lerobot DIR to convert a dataset)")
    if getattr(args, "libero_task", None) is not None or args.task.startswith("libero"):
        return _run_libero(args)
    try:
        meta = _generate_from_args(args)
    except NoDemonstrationsError as err:
        print(f"mpcot demos: {err}")
        return 1
    except KeyboardInterrupt as err:
        return _interrupted(args.out, err)
    counts = meta["counts"]
    print(
        f"{meta['task']}: stored {counts['stored']}/{counts['requested']} episodes "
        f"({meta['num_steps']} steps, {meta['obs_mode']}, {meta['control_mode']}) in "
        f"{args.out}; attempted {counts['attempted']} seeds, planned ok {counts['planned_ok']}, "
        f"dropped {counts['dropped']} {counts['dropped_by_reason']}; this run "
        f"{meta['last_run']['seconds']:.1f} s"
    )
    return 0 if counts["stored"] >= counts["requested"] else 1


def _interrupted(out: str | os.PathLike[str], err: KeyboardInterrupt) -> int:
    """Say what an interrupted collection kept; the exit status (143 on SIGTERM, 130 on Ctrl-C)."""
    kept = len(list((Path(out) / EPISODES_DIR).glob("ep_*")))
    print(
        f"interrupted: {kept} finished episodes are kept in {out}; run the same "
        "command again to continue"
    )
    return exit_status(err)


def _run_libero(args: argparse.Namespace) -> int:
    """``mpcot demos --task libero_object --libero-task N``: scripted LIBERO demonstrations."""
    from mpcot_rl.collectors.libero_expert import NoSuccessfulEpisodesError, generate_libero_demos

    if args.libero_task is None:
        raise ValueError(
            f"--task {args.task} is a LIBERO suite: pass --libero-task N (the task index) to "
            "script its demonstrations, or --from-lerobot DIR to convert a LeRobot set"
        )
    try:
        meta = generate_libero_demos(
            args.task,
            args.libero_task,
            args.num_episodes,
            args.out,
            images=args.obs_mode == "rgb",
            image_size=args.image_size,
            init_state_start=args.seed_start,
            max_attempts=args.max_attempts,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except NoSuccessfulEpisodesError as err:
        print(f"mpcot demos: {err}")
        return 1
    except KeyboardInterrupt as err:
        return _interrupted(args.out, err)
    counts, run = meta["counts"], meta["last_run"]
    per_episode = run["seconds_per_episode"]
    print(
        f"{meta['task']} task {meta['task_id']} ({meta['instruction']!r}): stored "
        f"{counts['stored']}/{counts['requested']} scripted episodes ({meta['num_steps']} steps, "
        f"{meta['obs_mode']}, {meta['control_mode']}) in {args.out}; attempted "
        f"{counts['attempted']} initial states, success rate {meta['success_rate']:.2f}; "
        f"this run {run['seconds']:.1f} s"
        + (f", {per_episode:.2f} s per successful episode" if per_episode else "")
    )
    return 0 if counts["stored"] >= counts["requested"] else 1
