"""Image demonstrations without re-planning: ``mpcot demos --render-from SRC --out DST``.

A state demonstration set stores ManiSkill's flattened simulator state before every step
(``("privileged", "sim_state")``, see :mod:`mpcot_rl.collectors.storage`). :func:`render_demos`
restores each of those states in a camera-equipped env of the same task and control mode and
renders the requested cameras, so a state set becomes an image set without running the motion
planner again: the planner runs once per episode whatever the observation mode.

How one episode is rendered:

1. The render env (``ManiSkillEnv`` with the task's rgb robot, ``panda_wristcam`` by default,
   which carries the wrist camera) is reset with the episode's seed, so that whatever the seed
   decides outside the physics state matches the recording; its reset state is compared with
   the stored first state.
2. For every step the stored state is restored (``ManiSkillEnv.set_sim_state``), the env's
   state observation is compared with the stored ``("observation", "state")`` (which proves
   the restore reproduces the recording), and only the requested cameras are captured: the
   same sensors, resolution and hidden objects as ``ManiSkillEnv(obs_mode="rgb")``, whose
   images are pixel-identical at the same state.

Grasp flags (observation entries whose name contains ``grasp``, e.g. PickCube's
``extra/is_grasped``) are left out of the comparison: ManiSkill derives them from the contact
forces of the last physics step, which ``set_state`` does not restore. The stored values, taken
while recording, are kept.

Robots:
    Tasks registered with the plain ``panda`` for state (PickCube, PushCube, StackCube, ...) have
    a different robot in rgb mode: ``panda_wristcam`` has the same joints (the state vector has
    the same size and restores exactly) but ManiSkill starts it with joint 7 at -pi/4 instead of
    pi/4, so images rendered from a ``panda`` episode show the hand turned 90 degrees from
    where an rgb evaluation episode starts. :func:`render_demos` refuses such a pair unless
    ``allow_robot_mismatch=True`` (``--allow-robot-mismatch``); the scene outside the robot
    must then still match. A robot whose state vector has another size is always refused.

Output:
    ``DST`` is an ordinary demo set (:func:`mpcot_rl.collectors.load_demos`) with every key of
    the source plus ``("observation", <camera>)`` uint8 ``[3, H, W]`` per requested camera;
    ``("observation", "state")`` becomes what ``ManiSkillEnv(obs_mode="rgb")`` gives a policy:
    ManiSkill's rgb-mode state (qpos, qvel, TCP pose and the task's non-visual inputs such as
    PickCube's goal position), which is the first ``R`` entries of the state-mode vector (checked
    against the task's own rgb-mode layout; ``metadata["render"]["visual_state_dim"]``,
    ``metadata["state_obs_mode"] == "rgb"``); the source's state-mode vector is kept as
    ``("privileged", "state")``. ``metadata["rendered_from"]`` names the source.

Resuming:
    Each rendered episode is written atomically to ``DST/episodes/ep_<seed>/`` (renamed into
    place when complete); a later run with the same settings (``DST/render.json``) skips them,
    and episodes already in ``DST/storage`` from an earlier finished run. The episode folders
    are removed once the storage is consolidated (they would double the disk use).

Examples:
    >>> normalize_cameras(["wrist_image", "image"])
    ('image', 'wrist_image')
    >>> episode_bounds(torch.tensor([0, 0, 0, 1, 1, 2]))
    [(0, 3), (3, 5), (5, 6)]
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import signal
import tempfile
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import NonTensorStack, TensorDict

from mpcot_rl.collectors.storage import (
    DEMO_FORMAT_VERSION,
    EPISODES_DIR,
    STORAGE_DIR,
    DemoFormatError,
    environment_versions,
    finalize_demo_set,
    load_demos,
    read_metadata,
    refuse_other_settings,
    write_json_atomic,
)
from mpcot_rl.processes import exit_status, run_worker_pool
from mpcot_rl.processes import exit_with_parent as _exit_with_parent

__all__ = [
    "CAMERAS",
    "DEFAULT_CAMERAS",
    "RenderMismatchError",
    "add_render_arguments",
    "episode_bounds",
    "normalize_cameras",
    "render_demos",
    "run_render",
    "state_layout",
]

logger = logging.getLogger(__name__)

#: Image keys (under ``"observation"``) that can be rendered, in storage order; the same names as
#: ``ManiSkillEnv(obs_mode="rgb")`` (``right_wrist_image`` exists on bimanual tasks only).
CAMERAS: tuple[str, ...] = ("image", "wrist_image", "right_wrist_image")
#: The two cameras of the single-arm tasks: third-person front camera and wrist camera.
DEFAULT_CAMERAS: tuple[str, ...] = ("image", "wrist_image")

RENDER_CONFIG_FILE = "render.json"
#: Largest |difference| allowed between a restored and a stored state or state observation.
RESTORE_ATOL = 1e-4
#: Observation entries derived from contact forces (not restored by ``set_state``).
_CONTACT_DERIVED = ("grasp",)
_NO_TIME_LIMIT = 100_000
_SIM_STATE = ("privileged", "sim_state")
_STATE = ("observation", "state")


class RenderMismatchError(ValueError):
    """The render env cannot reproduce the recorded episode (robot, scene or state differs)."""


# --------------------------------------------------------------------------------------------- #
# pure helpers
# --------------------------------------------------------------------------------------------- #
def normalize_cameras(cameras: Iterable[str]) -> tuple[str, ...]:
    """Validate camera keys and put them in storage order (:data:`CAMERAS`).

    Args:
        cameras: image keys, e.g. ``("image", "wrist_image")``.

    Returns:
        The distinct keys in the order of :data:`CAMERAS`.

    Raises:
        ValueError: a key is unknown, or none is given.

    Examples:
        >>> normalize_cameras(("image", "image"))
        ('image',)
    """
    if isinstance(cameras, str):
        cameras = (cameras,)
    wanted = set(cameras)
    unknown = sorted(wanted - set(CAMERAS))
    if unknown:
        raise ValueError(f"unknown camera(s) {unknown}; choose from {list(CAMERAS)}")
    if not wanted:
        raise ValueError(f"choose at least one camera from {list(CAMERAS)}")
    return tuple(c for c in CAMERAS if c in wanted)


def episode_bounds(episode: torch.Tensor) -> list[tuple[int, int]]:
    """``[start, stop)`` row ranges of the episodes of a flat demo storage.

    Args:
        episode: int64 ``[N]`` episode ids; every episode must be one contiguous block.

    Returns:
        One ``(start, stop)`` per episode, in storage order.

    Raises:
        ValueError: an episode id appears in two separate blocks.

    Examples:
        >>> episode_bounds(torch.tensor([4, 4, 7]))
        [(0, 2), (2, 3)]
    """
    episode = torch.as_tensor(episode).reshape(-1)
    if episode.numel() == 0:
        return []
    change = torch.nonzero(episode[1:] != episode[:-1]).reshape(-1) + 1
    starts = [0, *change.tolist()]
    stops = [*change.tolist(), int(episode.numel())]
    ids = episode[torch.tensor(starts)]
    if ids.unique().numel() != len(starts):
        raise ValueError("episodes are not contiguous blocks of rows")
    return list(zip(starts, stops, strict=True))


def state_layout(obs: Mapping[str, Any], prefix: str = "") -> list[tuple[str, int, int]]:
    """Name and ``[start, stop)`` of each leaf of a batched ManiSkill observation dict.

    The order is that of ManiSkill's ``flatten_state_dict`` (insertion order, depth first), so
    the ranges index the flat state observation.

    Args:
        obs: nested dict of ``[N]`` or ``[N, k]`` tensors, e.g. ``get_obs(unflattened=True)``.
        prefix: name prefix (used by the recursion).

    Returns:
        ``[(name, start, stop), ...]`` with names like ``"extra/is_grasped"``.

    Examples:
        >>> obs = {"agent": {"qpos": torch.zeros(1, 9)}, "extra": {"is_grasped": torch.zeros(1)}}
        >>> state_layout(obs)
        [('agent/qpos', 0, 9), ('extra/is_grasped', 9, 10)]
    """
    out: list[tuple[str, int, int]] = []
    start = 0
    for key, value in obs.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping):
            sub = state_layout(value, prefix=f"{name}/")
            out += [(n, start + a, start + b) for n, a, b in sub]
            start += sub[-1][2] if sub else 0
            continue
        width = 1 if torch.as_tensor(value).ndim <= 1 else int(torch.as_tensor(value).shape[-1])
        out.append((name, start, start + width))
        start += width
    return out


def _sim_state_ranges(state_dict: Mapping[str, Mapping[str, Any]]) -> dict[str, tuple[int, int]]:
    """Where each actor / articulation sits in ManiSkill's flat ``get_state()`` vector."""
    out: dict[str, tuple[int, int]] = {}
    start = 0
    for group in ("actors", "articulations"):
        for name, value in state_dict.get(group, {}).items():
            width = int(value.shape[-1])
            out[f"{group}/{name}"] = (start, start + width)
            start += width
    return out


# --------------------------------------------------------------------------------------------- #
# worker side: one render env per process
# --------------------------------------------------------------------------------------------- #
class _EpisodeRenderer:
    """Restores recorded states in a camera-equipped env and captures the requested cameras.

    The env is a state-mode :class:`mpcot_rl.envs.ManiSkillEnv` (its state observation is then
    comparable with the stored one) built with the rgb robot, whose sensors are configured at
    ``image_size`` exactly as in rgb mode; only the requested sensors are captured.
    """

    def __init__(self, config: Mapping[str, Any]) -> None:
        from mpcot_rl.envs import ManiSkillEnv

        self.config = dict(config)
        self.env = ManiSkillEnv(
            config["task"],
            obs_mode="state",
            control_mode=config["control_mode"],
            image_size=config["image_size"],
            reward_mode=config["reward_mode"],
            robot_uids=config["robot_uids"],
            max_episode_steps=_NO_TIME_LIMIT,
            terminate_on_success=False,
            privileged=False,
        )
        try:
            self._setup()
        except Exception:
            self.env.close()
            raise

    def _setup(self) -> None:
        cfg = self.config
        env = self.env
        ms = env.maniskill_env.unwrapped
        self._ms = ms
        self.state_dim = int(ms.get_state().shape[-1])
        if self.state_dim != cfg["sim_state_dim"]:
            raise RenderMismatchError(
                f"the stored simulator states have {cfg['sim_state_dim']} entries but the "
                f"render env ({cfg['task']}, robot {cfg['robot_uids']!r}) has {self.state_dim}: "
                f"its robot or scene differs from the recording's (robot "
                f"{cfg['source_robot_uids']!r}), so the states cannot be restored; render with "
                "the recording's robot (robot_uids=...) or record the demos with this one"
            )
        # the camera names are ManiSkillEnv's (one owner): front camera, then the wrist cameras
        sensor_names = dict(env._sensor_uids)
        missing = [c for c in cfg["cameras"] if sensor_names.get(c) not in ms._sensors]
        if missing:
            raise ValueError(
                f"robot {cfg['robot_uids']!r} on {cfg['task']} has no camera for {missing} "
                f"(sensors: {sorted(ms._sensors)}); the wrist camera needs 'panda_wristcam'"
            )
        self._sensors = {c: ms._sensors[sensor_names[c]] for c in cfg["cameras"]}
        layout = state_layout(ms.get_obs(ms.get_info(), unflattened=True))
        obs_dim = int(env.observation_spec["observation", "state"].shape[-1])
        keep = torch.ones(obs_dim, dtype=torch.bool)
        self.ignored: list[str] = []
        if layout and layout[-1][2] == obs_dim:
            for name, a, b in layout:
                if any(word in name.rsplit("/", 1)[-1] for word in _CONTACT_DERIVED):
                    keep[a:b] = False
                    self.ignored.append(name)
        else:
            logger.warning("unknown state-observation layout; comparing every entry")
        self._compare = keep
        self.obs_dim = obs_dim
        self.visual_state_dim = self._visual_state_dim(layout)
        ranges = _sim_state_ranges(ms.get_state_dict())
        agents = getattr(ms.agent, "agents", [ms.agent])
        robot_names = {f"articulations/{a.robot.name}" for a in agents}
        self._scene_mask = torch.ones(self.state_dim, dtype=torch.bool)
        for name, (a, b) in ranges.items():
            if name in robot_names:
                self._scene_mask[a:b] = False

    def _visual_state_dim(self, layout: list[tuple[str, int, int]]) -> int:
        """Width of ManiSkill's rgb-mode state, checked to be a prefix of the state-mode one.

        ManiSkill's tabletop tasks build the rgb-mode ``agent`` + ``extra`` observation first and
        append the state-only entries (object poses, relative vectors) after it, so the state
        an rgb env gives is the first ``R`` entries of the state-mode vector. The layout of the
        rgb-mode observation is read from the task itself (``_get_obs_extra`` with the
        observation mode switched to ``rgb`` for the call) and compared name by name. Both of
        ManiSkill's records of the mode are switched: PickCube and StackCube test the string
        (``"state" in self.obs_mode``), PushCube, PullCube, LiftPegUpright, PegInsertionSide and
        others the parsed struct (``self.obs_mode_struct.use_state``); switching the string alone
        kept those tasks' object and goal poses in the "rgb-mode" state (PushCube: 35 entries
        instead of the 25 an rgb env gives).
        """
        from mani_skill.envs.utils.observations import parse_obs_mode_to_struct

        ms = self._ms
        info = ms.get_info()
        saved = ms._obs_mode, ms.obs_mode_struct
        ms._obs_mode, ms.obs_mode_struct = "rgb", parse_obs_mode_to_struct("rgb")
        try:
            visual = {"agent": ms._get_obs_agent(), "extra": ms._get_obs_extra(info)}
        finally:
            ms._obs_mode, ms.obs_mode_struct = saved
        names = [name for name, _, _ in state_layout(visual)]
        if not names or [name for name, _, _ in layout[: len(names)]] != names:
            raise RenderMismatchError(
                f"{self.config['task']}: the rgb-mode state {names} is not a prefix of the "
                f"state-mode one {[name for name, _, _ in layout]}; its layout is unknown"
            )
        return int(layout[len(names) - 1][2])

    def _capture(self) -> dict[str, torch.Tensor]:
        """Render the requested sensors at the current simulator state (as ManiSkill does)."""
        ms = self._ms
        for obj in ms._hidden_objects:  # e.g. PickCube's goal marker is invisible to cameras
            obj.hide_visual()
        ms.scene.update_render(update_sensors=True, update_human_render_cameras=False)
        for sensor in self._sensors.values():
            sensor.capture()
        out = {}
        for key, sensor in self._sensors.items():
            rgb = sensor.get_obs(rgb=True, depth=False, position=False, segmentation=False)["rgb"]
            out[key] = rgb[0].permute(2, 0, 1).to("cpu", torch.uint8)  # (H, W, 3) -> (3, H, W)
        return out

    def render_episode(
        self, seed: int, sim_states: torch.Tensor, states: torch.Tensor
    ) -> tuple[TensorDict, dict[str, Any]]:
        """Render one recorded episode.

        Args:
            seed: the episode's reset seed.
            sim_states: float32 ``[T, D]`` stored simulator states.
            states: float32 ``[T, S]`` stored state observations.

        Returns:
            ``[T]`` TensorDict with ``("observation", <camera>)`` uint8 ``[T, 3, H, W]`` and
            ``"frame"``, and a JSON-ready record (seconds, largest restore difference).

        Raises:
            RenderMismatchError: the reset scene, or a restored state observation, differs from
                the recording.
        """
        cfg = self.config
        t0 = time.perf_counter()
        if states.shape[-1] != self.obs_dim:
            raise RenderMismatchError(
                f"stored state observations have {states.shape[-1]} entries but the render env's "
                f"state observation has {self.obs_dim}; the source is not a state-mode set of "
                f"{cfg['task']} with this robot"
            )
        self.env.set_seed(int(seed))
        self.env.reset()
        reset_state = self.env.get_sim_state()
        # with another robot (same state size) only the scene outside the robot must match
        other_robot = cfg["robot_uids"] != cfg["source_robot_uids"]
        diff = (reset_state - sim_states[0]).abs()
        bad = (diff > RESTORE_ATOL) & (self._scene_mask if other_robot else True)
        if bad.any():
            raise RenderMismatchError(
                f"seed {seed}: the render env resets to another scene than the recording "
                f"(max |diff| {diff[bad].max().item():.3g} at state entries "
                f"{torch.nonzero(bad).reshape(-1)[:8].tolist()}"
                f"{' outside the robot' if other_robot else ''}); the task version, its "
                "settings or the robot differ"
            )
        frames = sim_states.shape[0]
        images: dict[str, list[torch.Tensor]] = {c: [] for c in cfg["cameras"]}
        worst = 0.0
        for t in range(frames):
            obs = self.env.set_sim_state(sim_states[t]).get(_STATE)
            err = (obs - states[t]).abs()[self._compare]
            if err.numel() and (e := float(err.max())) > worst:
                worst = e
                if worst > RESTORE_ATOL:
                    raise RenderMismatchError(
                        f"seed {seed}, step {t}: the restored state observation differs from "
                        f"the stored one by {worst:.3g} (> {RESTORE_ATOL}); the render env does "
                        "not reproduce the recording"
                    )
            for key, image in self._capture().items():
                images[key].append(image)
        td = TensorDict(
            {("observation", key): torch.stack(v) for key, v in images.items()},  # (T, 3, H, W)
            batch_size=[frames],
        )
        td.set("frame", torch.arange(frames, dtype=torch.int64))
        seconds = time.perf_counter() - t0
        record = {
            "seed": int(seed),
            "frames": frames,
            "seconds": round(seconds, 4),
            "max_abs_diff": worst,
            "ignored": self.ignored,
            "visual_state_dim": self.visual_state_dim,
        }
        return td, record

    def close(self) -> None:
        """Close the env."""
        self.env.close()


_WORKER: dict[str, Any] = {}


def _worker_init(config: dict[str, Any], src: str, episodes_dir: str, spawned: bool) -> None:
    if spawned:
        _exit_with_parent()
        signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the main process's business
        torch.set_num_threads(1)  # one CPU env per process
    _WORKER.update(config=config, episodes_dir=Path(episodes_dir), renderer=None)
    _WORKER["source"] = TensorDict.load_memmap(Path(src) / STORAGE_DIR)


def _worker_episode(job: tuple[int, int, int]) -> dict[str, Any]:
    """Render the episode ``(seed, start, stop)`` of the source and write it atomically."""
    seed, start, stop = job
    t0 = time.perf_counter()
    if _WORKER["renderer"] is None:  # built here, not in the initializer: its errors propagate
        if _WORKER["config"].get("quiet"):
            for name in ("mani_skill", "py.warnings"):
                logging.getLogger(name).setLevel(logging.ERROR)
        _WORKER["renderer"] = _EpisodeRenderer(_WORKER["config"])
    setup = time.perf_counter() - t0
    rows = _WORKER["source"][start:stop]
    steps, record = _WORKER["renderer"].render_episode(
        seed, rows.get(_SIM_STATE).clone(), rows.get(_STATE).clone()
    )
    record["setup_seconds"] = round(setup, 4)
    _write_episode(_WORKER["episodes_dir"], seed, steps, record)
    return record


def _write_episode(episodes_dir: Path, seed: int, steps: TensorDict, record: dict) -> None:
    """Write one rendered episode as a folder renamed into place when complete."""
    tmp = Path(tempfile.mkdtemp(dir=episodes_dir, prefix=f".tmp_ep_{seed}."))
    steps.memmap_(tmp / "images")
    (tmp / "record.json").write_text(json.dumps(record, indent=2))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    final = episodes_dir / f"ep_{seed}"
    if final.exists():  # a leftover from a crash
        shutil.rmtree(final)
    os.replace(tmp, final)


def _close_worker() -> None:
    renderer = _WORKER.pop("renderer", None)
    if renderer is not None:
        renderer.close()
    _WORKER.clear()


# --------------------------------------------------------------------------------------------- #
# main process
# --------------------------------------------------------------------------------------------- #
def _prepare_dst(dst: Path, config: dict[str, Any], overwrite: bool) -> Path:
    config_path = dst / RENDER_CONFIG_FILE
    if dst.exists() and any(dst.iterdir()) and not config_path.is_file():
        raise ValueError(
            f"{str(dst)!r} is not empty and not a rendered demo set (no {RENDER_CONFIG_FILE}); "
            "choose another --out"
        )
    if dst.exists() and overwrite:
        shutil.rmtree(dst)
    if config_path.is_file():
        refuse_other_settings(
            config_path, config, made="images rendered", advice="use another --out or --overwrite"
        )
    dst.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config_path, config)
    episodes_dir = dst / EPISODES_DIR
    episodes_dir.mkdir(exist_ok=True)
    return episodes_dir


def _scan(episodes_dir: Path) -> dict[int, dict[str, Any]]:
    """Rendered episodes on disk (seed -> record); removes half-written leftovers."""
    done: dict[int, dict[str, Any]] = {}
    for entry in episodes_dir.iterdir():
        if entry.name.startswith(".tmp"):
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink()
        elif entry.name.startswith("ep_") and (entry / "record.json").is_file():
            done[int(entry.name[3:])] = json.loads((entry / "record.json").read_text())
    return done


def _previous_storage(
    dst: Path, lengths: Mapping[int, int]
) -> tuple[TensorDict | None, dict[int, tuple[int, int]], dict[int, dict[str, Any]]]:
    """Images of a finished earlier run at ``dst``: storage, seed -> rows, seed -> record."""
    try:
        _, meta = load_demos(dst)  # validates the folder
    except (FileNotFoundError, DemoFormatError):
        return None, {}, {}
    data = TensorDict.load_memmap(dst / STORAGE_DIR)  # memory-mapped: images stay on disk
    records = {int(k): v for k, v in meta.get("render", {}).get("episodes", {}).items()}
    rows: dict[int, tuple[int, int]] = {}
    for start, stop in episode_bounds(data.get("episode")):
        seed = int(data.get("seed")[start])
        if lengths.get(seed) == stop - start and seed in records:
            rows[seed] = (start, stop)
    return data, rows, records


def _run_jobs(
    jobs: list[tuple[int, int, int]],
    workers: int,
    init_args: tuple[Any, ...],
    account: Callable[[dict[str, Any]], None],
) -> None:
    if workers == 0:
        _worker_init(*init_args, spawned=False)
        try:
            for job in jobs:
                account(_worker_episode(job))
        finally:
            _close_worker()
        return
    if not jobs:
        return
    queue = iter(jobs)
    run_worker_pool(
        _worker_episode,
        lambda in_flight: next(queue, None),
        account,
        workers=min(workers, len(jobs)),
        initializer=_worker_init,
        initargs=(*init_args, True),
    )  # a job lost with a crashed worker is rendered again (rendering is deterministic)


def render_demos(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    *,
    image_size: int = 128,
    cameras: Sequence[str] = DEFAULT_CAMERAS,
    workers: int = 1,
    robot_uids: str | None = None,
    allow_robot_mismatch: bool = False,
    overwrite: bool = False,
    progress: bool = True,
) -> dict[str, Any]:
    """Render camera images for every step of a state demo set, without re-planning.

    Args:
        src: a state-mode demo set (``mpcot demos --obs-mode state``) with
            ``("privileged", "sim_state")``.
        dst: the image demo set to write (resumed when it holds a run with the same settings).
        image_size: camera width = height in pixels.
        cameras: image keys to render, from :data:`CAMERAS`; the others are not rendered.
        workers: worker processes (spawned, one env each); 0 renders in this process.
        robot_uids: robot of the render env; ``None`` takes the task's rgb robot, the one
            ``ManiSkillEnv(obs_mode="rgb")`` evaluates with.
        allow_robot_mismatch: render even though the recording used another robot of the same
            state size (see the module docstring); the scene outside the robot must match.
        overwrite: delete an existing rendered set at ``dst`` first.
        progress: show a tqdm progress bar (frames).

    Returns:
        The metadata of ``dst`` (also in ``dst/metadata.json``); ``metadata["render"]`` holds
        the settings, this run's timing and the restore check.

    Raises:
        FileNotFoundError: ``src`` does not exist.
        DemoFormatError: ``src`` is not a demo set.
        ValueError: ``src`` has no simulator states or is not a state set, bad arguments,
            ``dst`` holds something else, or the robots differ without ``allow_robot_mismatch``.
        RenderMismatchError: the render env cannot restore the recorded states (another state
            size, scene or observation).
    """
    from mpcot_rl.envs.tasks import get_task

    src, dst = Path(src), Path(dst)
    if dst.resolve() == src.resolve():
        raise ValueError("--out must differ from the source demo set")
    if not isinstance(image_size, int) or image_size < 16:
        raise ValueError(f"image_size must be an int >= 16, got {image_size!r}")
    if workers < 0:
        raise ValueError(f"workers must be >= 0, got {workers}")
    cameras = normalize_cameras(cameras)
    _, src_meta = load_demos(src)  # validates the folder
    source = TensorDict.load_memmap(src / STORAGE_DIR)
    for key in (_SIM_STATE, _STATE, "seed"):
        if source.get(key, None) is None:
            raise ValueError(
                f"{str(src)!r} has no {key!r} entry; only demo sets recorded in the simulator "
                "(`mpcot demos`) can be rendered"
            )
    if src_meta.get("obs_mode", "state") != "state":
        raise ValueError(
            f"{str(src)!r} is an {src_meta.get('obs_mode')!r} set; render from its state set"
        )
    spec = get_task(src_meta["task"])
    robot = robot_uids or spec.rgb_robot_uids
    if not isinstance(robot, str):
        raise ValueError(f"{spec.name} is multi-robot; rendering supports one robot")
    source_robot = src_meta.get("robot_uids", spec.robot_uids)
    if robot != source_robot and not allow_robot_mismatch:
        raise ValueError(
            f"{str(src)!r} was recorded with robot {source_robot!r} but images need "
            f"{robot!r} (the rgb robot of {spec.name}); its start pose differs (joint 7 turned "
            "90 degrees on the Panda), so rendered episodes would not start like rgb "
            "evaluation episodes. Pass allow_robot_mismatch=True (--allow-robot-mismatch) to "
            "render anyway, or render from demos recorded with that robot"
        )
    bounds = episode_bounds(source.get("episode"))
    if not bounds:
        raise ValueError(f"{str(src)!r} holds no episodes")
    seeds = [int(source.get("seed")[a]) for a, _ in bounds]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{str(src)!r} has several episodes with the same seed")
    lengths = {s: b - a for s, (a, b) in zip(seeds, bounds, strict=True)}

    config = {
        "task": spec.name,
        "control_mode": src_meta.get("control_mode") or spec.default_control_mode,
        "reward_mode": src_meta.get("reward_mode") or spec.default_reward_mode,
        "image_size": image_size,
        "cameras": list(cameras),
        "robot_uids": robot,
        "source_robot_uids": source_robot,
        "sim_state_dim": int(source.get(_SIM_STATE).shape[-1]),
        "format_version": DEMO_FORMAT_VERSION,
    }
    episodes_dir = _prepare_dst(dst, config, overwrite)
    done = {s: r for s, r in _scan(episodes_dir).items() if r.get("frames") == lengths.get(s)}
    old_data, old_rows, old_records = _previous_storage(dst, lengths)
    cached = {s for s in old_rows if s not in done}
    jobs = [
        (s, a, b)
        for s, (a, b) in zip(seeds, bounds, strict=True)
        if s not in done and s not in cached
    ]
    if done or cached:
        logger.info(
            "resuming %s: %d of %d episodes already rendered",
            dst,
            len(done) + len(cached),
            len(seeds),
        )

    from tqdm.auto import tqdm

    bar = tqdm(
        total=sum(b - a for _, a, b in jobs),
        desc=f"render {spec.name}",
        unit="frame",
        disable=not progress,
        dynamic_ncols=True,
    )
    new: list[dict[str, Any]] = []

    def account(record: dict[str, Any]) -> None:
        new.append(record)
        done[record["seed"]] = record
        bar.update(record["frames"])

    started = time.perf_counter()
    worker_config = {**config, "quiet": workers > 0}
    try:
        if jobs:
            _run_jobs(jobs, workers, (worker_config, str(src), str(episodes_dir)), account)
    finally:
        bar.close()
    elapsed = time.perf_counter() - started
    records = {s: done[s] if s in done else old_records[s] for s in seeds}
    unchanged = not done and list(old_rows) == seeds and len(old_data) == bounds[-1][1]
    if unchanged:  # a finished run of the same settings: nothing to rebuild
        meta = read_metadata(dst)
    else:
        meta = _consolidate(
            dst, src, src_meta, source, bounds, seeds, records, (old_data, old_rows), config
        )
    frames = sum(r["frames"] for r in new)
    render_seconds = sum(r["seconds"] for r in new)
    meta["render"]["last_run"] = {
        "seconds": round(elapsed, 2),
        "new_episodes": len(new),
        "frames": frames,
        "workers": workers,
        "seconds_per_frame": round(render_seconds / frames, 5) if frames else None,
        "env_setup_seconds": round(sum(r.get("setup_seconds", 0.0) for r in new), 2),
    }
    write_json_atomic(dst / "metadata.json", meta)
    shutil.rmtree(episodes_dir, ignore_errors=True)  # consolidated; they would double the disk
    return meta


def _consolidate(
    dst: Path,
    src: Path,
    src_meta: Mapping[str, Any],
    source: TensorDict,
    bounds: list[tuple[int, int]],
    seeds: list[int],
    records: Mapping[int, dict[str, Any]],
    previous: tuple[TensorDict | None, dict[int, tuple[int, int]]],
    config: Mapping[str, Any],
) -> dict[str, Any]:
    """Write ``dst/storage``: the source's steps plus the rendered images, episodes in order."""
    old_data, old_rows = previous
    cameras = config["cameras"]
    image_keys = [("observation", c) for c in cameras]

    def images_of(seed: int) -> TensorDict:
        folder = dst / EPISODES_DIR / f"ep_{seed}" / "images"
        if folder.is_dir():
            return TensorDict.load_memmap(folder).select(*image_keys)
        a, b = old_rows[seed]
        return old_data[a:b].select(*image_keys)

    total = bounds[-1][1] if bounds else 0
    widths = {int(r["visual_state_dim"]) for r in records.values() if "visual_state_dim" in r}
    if len(widths) != 1:
        raise RenderMismatchError(f"episodes disagree on the rgb-mode state width: {widths}")
    visual = widths.pop()

    def steps_of(a: int, b: int, seed: int) -> TensorDict:
        part = source[a:b].exclude("language_instruction").to_tensordict()
        # the policy's state is what an rgb env gives (the recorded grasp flags included); the
        # source's state-mode vector stays under ("privileged", "state")
        full = part.get(_STATE)
        part.set(("privileged", "state"), full)
        part.set(_STATE, full[..., :visual].clone())
        part.update(images_of(seed)[: b - a].to_tensordict())
        return part

    tmp = Path(tempfile.mkdtemp(dir=dst, prefix=f".{STORAGE_DIR}."))
    try:
        a0, b0 = bounds[0]
        template = steps_of(a0, min(b0, a0 + 1), seeds[0])[:1]
        steps = template.expand(total).memmap_like(tmp)
        for seed, (a, b) in zip(seeds, bounds, strict=True):
            steps[a:b] = steps_of(a, b, seed)
        instructions = source.get("language_instruction", None)
        if instructions is not None:
            listed = instructions.tolist() if hasattr(instructions, "tolist") else instructions
            steps.unlock_().set("language_instruction", NonTensorStack.from_list(list(listed)))
            steps.memmap_()
        keep = {"format", "format_version", "num_steps", "statistics", "keys", "last_run"}
        diffs = [float(r.get("max_abs_diff", 0.0)) for r in records.values()]
        ignored = next((r["ignored"] for r in records.values() if "ignored" in r), [])
        meta = {k: v for k, v in src_meta.items() if k not in keep}
        meta.update(
            obs_mode="rgb",
            image_size=config["image_size"],
            cameras=list(cameras),
            robot_uids=config["robot_uids"],
            state_obs_mode="rgb",
            state_dim=visual,
            rendered_from={
                "path": str(src.resolve()),
                "obs_mode": src_meta.get("obs_mode", "state"),
                "robot_uids": config["source_robot_uids"],
                "num_steps": int(src_meta.get("num_steps", total)),
                "num_episodes": len(seeds),
            },
            render={
                "renderer": "mpcot_rl.collectors.render_demos",
                "note": (
                    "images rendered by restoring each stored ('privileged', 'sim_state'); "
                    "('observation', 'state') is the rgb-mode state (the first "
                    f"{visual} entries of the source's state-mode vector, which is kept as "
                    "('privileged', 'state'))"
                ),
                "visual_state_dim": visual,
                "cameras": list(cameras),
                "image_size": config["image_size"],
                "robot_uids": config["robot_uids"],
                "robot_mismatch": config["robot_uids"] != config["source_robot_uids"],
                "restore_check": {
                    "max_abs_diff": max(diffs) if diffs else 0.0,
                    "atol": RESTORE_ATOL,
                    "not_compared": ignored,
                },
                "episodes": {
                    str(s): {k: v for k, v in records[s].items() if k != "ignored"} for s in seeds
                },
            },
            versions=environment_versions(),
        )
        return finalize_demo_set(dst, tmp, steps, meta)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# --------------------------------------------------------------------------------------------- #
# command line (options of `mpcot demos`)
# --------------------------------------------------------------------------------------------- #
def add_render_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``--render-from`` options to the ``mpcot demos`` parser.

    ``--out``, ``--image-size``, ``--workers``, ``--overwrite`` and ``--no-progress`` are shared
    with demo generation.
    """
    parser.add_argument(
        "--render-from",
        type=Path,
        default=None,
        metavar="SRC",
        help="instead of planning, render camera images for the state demo set SRC into --out "
        "by restoring its simulator states (nothing is re-planned)",
    )
    parser.add_argument(
        "--cameras",
        nargs="+",
        choices=CAMERAS,
        default=list(DEFAULT_CAMERAS),
        help="cameras to render with --render-from (default: image wrist_image)",
    )
    parser.add_argument(
        "--allow-robot-mismatch",
        action="store_true",
        help="with --render-from: render even if SRC was recorded with another robot of the "
        "same state size (e.g. panda for a panda_wristcam render)",
    )


def run_render(args: argparse.Namespace) -> int:
    """Run ``mpcot demos --render-from SRC --out DST``; prints a one-line summary.

    Returns:
        0 when every episode is rendered, 130 when interrupted (finished episodes are kept;
        rerun to resume).
    """
    if args.task is not None:
        from mpcot_rl.envs.tasks import get_task

        recorded = read_metadata(args.render_from).get("task")
        if get_task(args.task).name != recorded:
            raise ValueError(f"--task {args.task} but {args.render_from} holds {recorded} demos")
    try:
        meta = render_demos(
            args.render_from,
            args.out,
            image_size=args.image_size,
            cameras=args.cameras,
            workers=args.workers,
            allow_robot_mismatch=args.allow_robot_mismatch,
            overwrite=args.overwrite,
            progress=not args.no_progress,
        )
    except KeyboardInterrupt as err:
        print(f"interrupted: rendered episodes are kept in {args.out}; run again to continue")
        return exit_status(err)
    run = meta["render"]["last_run"]
    per_frame = run["seconds_per_frame"]
    print(
        f"{meta['task']}: {meta['num_episodes']} episodes ({meta['num_steps']} steps) with "
        f"{', '.join(meta['cameras'])} at {meta['image_size']} px in {args.out}; this run "
        f"rendered {run['new_episodes']} episodes in {run['seconds']:.1f} s"
        + (f" ({per_frame * 1000:.0f} ms/frame)" if per_frame else "")
    )
    return 0
