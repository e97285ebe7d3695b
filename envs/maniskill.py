"""ManiSkill3 tasks as TorchRL environments (``mpcot_rl.envs.ManiSkillEnv``).

TorchRL's ``GymWrapper`` cannot wrap ManiSkill3 (ManiSkill always returns batched torch tensors,
also on its one-env CPU backend, which breaks the wrapper's batch-size and spec inference), so
:class:`ManiSkillEnv` is a small :class:`~torchrl.envs.EnvBase` written directly over ManiSkill's
``BaseEnv``. It keeps ManiSkill's torch tensors (no numpy round trip), builds its specs once, and
adds what the rest of mpcot-rl needs: TorchRL's VLA observation keys, the task's language
instruction, a ``success`` flag and a ``privileged`` sub-TensorDict (TCP, object and goal poses,
grasp flag, restorable simulator state).
"""

from __future__ import annotations

import gc
import logging
import math
import os
import weakref
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np
import torch
from tensordict import NonTensorData, TensorDict, TensorDictBase, is_tensor_collection
from tensordict.utils import is_non_tensor
from torchrl.data import Bounded, Categorical, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from .tasks import TaskSpec, get_task

__all__ = [
    "POSE_KEYS",
    "PRIVILEGED_KEYS",
    "AssetsNotInstalledError",
    "ChunkedActor",
    "ManiSkillEnv",
    "TransformedManiSkillEnv",
    "check_assets",
    "chunked_actor",
    "freeze_long_lived_objects",
    "make_env",
    "missing_assets",
    "parallel_env_kwargs",
]

logger = logging.getLogger(__name__)

OBS_MODES = ("state", "rgb")
SIM_BACKENDS = ("physx_cpu", "physx_cuda", "cpu", "gpu", "cuda")
_CPU_BACKENDS = ("physx_cpu", "cpu")
_IDENTITY_QUAT = (1.0, 0.0, 0.0, 0.0)
PRIVILEGED_KEYS = ("tcp_pose", "tcp_poses", "obj_pose", "goal_pose", "is_grasped", "sim_state")
"""Every entry of the ``privileged`` sub-TensorDict, in the order it is written."""
POSE_KEYS = PRIVILEGED_KEYS[:-1]
"""What the privileged progress evaluator reads: all but ``sim_state``, the costly one."""
_DONE_KEYS = ("done", "terminated", "truncated")


class AssetsNotInstalledError(RuntimeError):
    """A ManiSkill task needs assets that are not on disk (ManiSkill would prompt on stdin)."""


GC_FREEZE_ENV = "MPCOT_GC_FREEZE"
"""Environment variable: ``0`` turns :func:`freeze_long_lived_objects` off (default on)."""


def freeze_long_lived_objects() -> bool:
    """Moves the objects alive now out of the cyclic garbage collector's sight (``gc.freeze``).

    ManiSkill calls ``gc.collect()`` whenever it rebuilds a scene, which the evaluation protocol
    does at every reset (``reconfiguration_freq=1``). A full collection walks every tracked
    object of the process, and with torch, TorchRL and SAPIEN imported that is about half a
    million objects: 0.25-0.37 s per reset on a 2-core CPU, about half of what a PickCube
    episode's 100 steps take. Called just before each ManiSkill env is built, this function
    first collects (after ``gc.unfreeze()``, so that anything frozen by an earlier call and
    since dropped is freed now), then freezes what survives: the imported modules, a loaded
    policy, data sets. The collections inside ManiSkill's resets then walk only the objects
    made since, the scenes among them, which are freed as before. Results are unchanged. What
    is frozen and later becomes garbage held only by reference cycles waits for the next call
    (the next env built in the process) instead of the next collection; set
    ``MPCOT_GC_FREEZE=0`` to keep Python's default behaviour.

    Returns:
        Whether the objects were frozen (False when ``MPCOT_GC_FREEZE=0``).

    Example:
        >>> import gc
        >>> freeze_long_lived_objects() == (os.environ.get(GC_FREEZE_ENV, "1") != "0")
        True
        >>> gc.get_freeze_count() > 0 or os.environ.get(GC_FREEZE_ENV) == "0"
        True
    """
    if os.environ.get(GC_FREEZE_ENV, "1") == "0":
        return False
    gc.unfreeze()
    gc.collect()
    gc.freeze()
    return True


def missing_assets(env_id: str) -> list[str]:
    """ManiSkill asset ids that ``env_id`` needs and that are not downloaded.

    This mirrors the check ManiSkill's ``EnvSpec.make`` runs before it prompts on stdin, so that
    we can raise a clear error instead of ManiSkill's ``EOFError`` (no terminal) or ``exit()``.

    Args:
        env_id: a ManiSkill environment id such as ``"PickCube-v1"``.

    Returns:
        The missing data-source ids (empty when everything is installed).

    Raises:
        KeyError: if ``env_id`` is not a registered ManiSkill environment.
    """
    from mani_skill.utils import assets
    from mani_skill.utils.registration import REGISTERED_ENVS

    if env_id not in REGISTERED_ENVS:
        raise KeyError(f"{env_id!r} is not a registered ManiSkill environment")
    missing = []
    for asset_id in REGISTERED_ENVS[env_id].asset_download_ids or []:
        if asset_id in assets.DATA_GROUPS:
            ids = assets.expand_data_group_into_individual_data_source_ids(asset_id)
        else:
            ids = [asset_id]
        missing += [i for i in ids if not assets.is_data_source_downloaded(i)]
    return missing


def check_assets(env_id: str) -> None:
    """Raise :class:`AssetsNotInstalledError` if ``env_id`` needs assets that are not installed.

    Args:
        env_id: a ManiSkill environment id.

    Raises:
        AssetsNotInstalledError: naming the missing assets and the command that installs them.
    """
    missing = missing_assets(env_id)
    if missing:
        shown = ", ".join(missing[:5]) + (
            f" (and {len(missing) - 5} more)" if len(missing) > 5 else ""
        )
        raise AssetsNotInstalledError(
            f"ManiSkill task {env_id} needs assets that are not installed: {shown}. "
            f"Install them beforehand with `python -m mani_skill.utils.download_asset {env_id}` "
            "(nothing is downloaded at run time)."
        )


class _DropUnsupportedRobotWarning(logging.Filter):
    """Drops ManiSkill's warning that panda_wristcam is not in a task's robot list.

    The wrist-camera Panda is the same arm with a camera mount; we use it on purpose in rgb mode.
    """

    def filter(self, record: logging.LogRecord) -> bool:
        return "not in the task's list of supported robots" not in record.getMessage()


CAMERAS = ("image", "wrist_image", "right_wrist_image")
"""The camera entries an rgb ``ManiSkillEnv`` can write under ``"observation"``."""


def _drop_sensors(raw: Any, uids: Sequence[str]) -> None:
    """Take sensors out of a ManiSkill env's render list, now and after every reconfiguration.

    ManiSkill renders every sensor in ``_sensors`` for each observation and rebuilds that dict in
    ``_setup_sensors`` whenever the scene is reconfigured; wrapping that method on this instance
    keeps the dropped sensors out. The camera entities stay in the scene, unrendered.
    """
    if not uids:
        return
    setup = raw._setup_sensors

    def setup_without(options: dict) -> None:
        setup(options)
        for uid in uids:
            raw._sensors.pop(uid, None)

    raw._setup_sensors = setup_without
    for uid in uids:
        raw._sensors.pop(uid, None)


def _camera_names(cameras: Sequence[str] | None) -> tuple[str, ...] | None:
    if cameras is None:
        return None
    names = (cameras,) if isinstance(cameras, str) else tuple(cameras)
    unknown = [c for c in names if c not in CAMERAS]
    if unknown or not names:
        raise ValueError(f"cameras: {list(names)} is not a non-empty subset of {list(CAMERAS)}")
    return names


def _privileged_keys(privileged: bool | Sequence[str]) -> tuple[str, ...]:
    """``ManiSkillEnv``'s ``privileged`` argument as the entries to write, in canonical order."""
    if isinstance(privileged, bool):
        return PRIVILEGED_KEYS if privileged else ()
    if isinstance(privileged, str):
        privileged = [privileged]
    keys = list(privileged)
    unknown = [k for k in keys if k not in PRIVILEGED_KEYS]
    if unknown:
        raise ValueError(
            f"privileged: unknown entries {unknown}; choose from {list(PRIVILEGED_KEYS)}, or "
            "pass True (all) or False (none)"
        )
    return tuple(k for k in PRIVILEGED_KEYS if k in keys)


def _sapien_poses(objs: Sequence[Any]) -> np.ndarray:
    """(N, 7) float32 xyz + wxyz of SAPIEN entities or link components (CPU simulator)."""
    rows = np.empty((len(objs), 7), dtype=np.float32)
    for i, obj in enumerate(objs):
        pose = obj.entity_pose if hasattr(obj, "entity_pose") else obj.pose
        rows[i, :3] = pose.p
        rows[i, 3:] = pose.q
    return rows


class _CpuStateReader:
    """ManiSkill's flat ``get_state()`` of one CPU-simulated env, read from SAPIEN in one pass.

    ``get_state()`` flattens a state dict of per-actor and per-articulation tensors, each built
    through ManiSkill's ``Pose`` and tensor conversions: about 0.19 ms per step for PickCube,
    the largest single cost of the privileged sub-TensorDict. This reads the same numbers
    (non-static actors in registry order: position, wxyz quaternion, linear and angular
    velocity; then each articulation: root pose and velocities, joint positions and velocities)
    into one float32 array. :meth:`build` compares the result with ``get_state()`` bit for bit
    and returns None where they differ (e.g. a controller that adds its own state), so the
    caller falls back to ManiSkill's.
    """

    def __init__(self, actors: list[tuple[Any, Any]], articulations: list[tuple[Any, Any]]):
        self._actors = actors  # (SAPIEN entity, dynamic rigid body or None)
        self._articulations = articulations  # (PhysX articulation, its root link component)
        dofs = [int(art.dof) for art, _ in articulations]
        self._size = 13 * len(actors) + sum(13 + 2 * d for d in dofs)

    @classmethod
    def build(cls, raw: Any) -> _CpuStateReader | None:
        """A reader for ``raw``'s current scene if it reproduces ``raw.get_state()`` exactly."""
        scene = raw.unwrapped.scene
        if scene.gpu_sim_enabled:
            return None
        registry = scene.state_dict_registry
        try:
            actors = [
                (a._objs[0], a._bodies[0] if a.px_body_type == "dynamic" else None)
                for a in registry.actors.values()
                if a.px_body_type != "static"
            ]
            articulations = [(a._objs[0], a.root._objs[0]) for a in registry.articulations.values()]
            reader = cls(actors, articulations)
            same = torch.equal(reader(), raw.get_state())
        except (AttributeError, IndexError, RuntimeError, ValueError) as err:
            logger.debug("sim_state: ManiSkill's get_state() kept (%s)", err)
            return None
        if not same:
            logger.debug("sim_state: the direct read differs from get_state(); keeping ManiSkill's")
            return None
        return reader

    def __call__(self) -> torch.Tensor:
        """[1, D] float32, equal to ``get_state()``."""
        rows = np.zeros(self._size, dtype=np.float32)
        i = 0
        for entity, body in self._actors:
            pose = entity.pose
            rows[i : i + 3] = pose.p
            rows[i + 3 : i + 7] = pose.q
            if body is not None:
                rows[i + 7 : i + 10] = body.linear_velocity
                rows[i + 10 : i + 13] = body.angular_velocity
            i += 13
        for art, root in self._articulations:
            pose = root.entity_pose
            rows[i : i + 3] = pose.p
            rows[i + 3 : i + 7] = pose.q
            rows[i + 7 : i + 10] = root.linear_velocity
            rows[i + 10 : i + 13] = root.angular_velocity
            qpos, qvel = art.qpos, art.qvel
            n = len(qpos)
            rows[i + 13 : i + 13 + n] = qpos
            rows[i + 13 + n : i + 13 + 2 * n] = qvel
            i += 13 + 2 * n
        return torch.from_numpy(rows)[None]


def _actor_pose(entity: Any) -> torch.Tensor:
    """Raw pose [N, 7] (xyz + wxyz) of an actor/link or of a ManiSkill ``Pose``.

    On the CPU simulator the poses are read from the SAPIEN objects directly: the same numbers
    as ManiSkill's ``entity.pose.raw_pose``, at about a quarter of its cost (it builds a ``Pose``
    through several tensor conversions), which matters once per step.
    """
    objs = getattr(entity, "_objs", None)
    scene = getattr(entity, "scene", None)
    if objs and scene is not None and not scene.gpu_sim_enabled:
        return torch.from_numpy(_sapien_poses(objs))
    pose = entity.pose if hasattr(entity, "pose") else entity
    return pose.raw_pose


class ManiSkillEnv(EnvBase):
    """A ManiSkill3 task as a TorchRL environment, with VLA keys and privileged state.

    Output keys (batch size ``[]`` for one env, ``[num_envs]`` on the GPU simulator):

    - ``("observation", "state")`` float32 [S]: ManiSkill's full flattened state observation
      in ``obs_mode="state"``; in ``obs_mode="rgb"`` the flattened ``agent`` and ``extra``
      observation as in ManiSkill's RGB baselines: qpos, qvel, TCP pose and the non-visual task
      inputs ManiSkill gives visual policies (e.g. PickCube's goal position, which the cameras do
      not show).
    - ``("observation", "image")`` / ``("observation", "wrist_image")`` uint8 [3, H, W]
      (rgb mode): the task's front camera (``base_camera``) and the wrist camera
      (``hand_camera`` of ``panda_wristcam``; the left arm's on bimanual tasks, the right arm's
      then also at ``("observation", "right_wrist_image")``).
    - ``"language_instruction"`` (NonTensorData str), ``"action"`` float32 [A], ``"reward"``
      [1], ``"done"``, ``"terminated"``, ``"truncated"``, ``"success"`` bool [1].
    - ``("privileged", ...)``: ``tcp_pose`` [7] (left arm on bimanual tasks), ``tcp_poses``
      [num_arms, 7], ``obj_pose`` [7], ``goal_pose`` [7] (identity quaternion when the task only
      constrains a position), ``is_grasped`` bool [1], ``sim_state`` float32 [D]
      (ManiSkill's ``get_state()``, restorable with :meth:`set_sim_state`).

    Episodes end with ``terminated`` when ManiSkill reports success (``terminate_on_success``)
    and with ``truncated`` after ``max_episode_steps``.

    Args:
        task: registered task name (``"PickCube"`` or ``"PickCube-v1"``) or a ``TaskSpec``.

    Keyword Args:
        obs_mode: ``"state"`` or ``"rgb"``.
        control_mode: ManiSkill control mode; ``None`` selects the task's registered default.
        image_size: side of the square camera images in rgb mode.
        max_episode_steps: episode horizon; ``None`` selects the task's evaluation horizon.
        sim_backend: ``"physx_cpu"`` (one env per process) or ``"physx_cuda"`` (needs a GPU).
        num_envs: number of simulated envs in this process (> 1 only on ``physx_cuda``).
        reward_mode: ManiSkill reward mode; ``None`` selects the task's default
            (``"normalized_dense"``, or ``"sparse"`` where the task has no dense reward).
        device: device of the output tensors; ``None`` uses the simulator's device.
        robot_uids: override the ManiSkill robot (default: the registry's choice per obs mode).
        render_size: side of the frames returned by :meth:`render` (ManiSkill's human-render
            camera); ``None`` keeps ManiSkill's default (512).
        reconfiguration_freq: ManiSkill's scene reconfiguration frequency (``1`` rebuilds and
            re-randomises object geometry at every reset, as ManiSkill's evaluation protocol
            does; ``None`` keeps the task's default).
        terminate_on_success: end the episode (``terminated``) when the task succeeds; set False
            to run fixed-length episodes for success-at-end evaluation.
        cameras: the camera entries to output in rgb mode (``"image"``, ``"wrist_image"``,
            ``"right_wrist_image"``); ``None`` for all the robot has. A camera left out is not
            rendered at all (its sensor leaves ManiSkill's render list, again after every scene
            rebuild); the robot and its camera mount stay the same, so the images that remain
            look as in training. Rendering costs per camera, almost not per pixel.
        privileged: write the ``privileged`` sub-TensorDict: ``True`` for all of
            :data:`PRIVILEGED_KEYS`, ``False`` for none, or the entries to write (e.g.
            :data:`POSE_KEYS`). ``sim_state`` is the costly one (ManiSkill's ``get_state()``, about
            a tenth of a state-mode step): leave it out where nothing restores states.
        maniskill_kwargs: extra keyword arguments for the ManiSkill constructor.

    Raises:
        UnknownTaskError: for a task that is not registered.
        AssetsNotInstalledError: for a task whose ManiSkill assets are not installed.
        ValueError: for an observation mode, control mode, reward mode, backend or size the task
            or machine does not support.

    Examples:
        >>> import torch
        >>> from mpcot_rl.envs import ManiSkillEnv
        >>> env = ManiSkillEnv("PickCube", max_episode_steps=5)
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["observation", "state"].shape, td["language_instruction"]
        (torch.Size([42]), 'pick up the red cube and move it to the goal position')
        >>> td["privileged", "sim_state"].shape
        torch.Size([70])
        >>> td["action"] = torch.zeros(4)
        >>> out = env.step(td)["next"]
        >>> out["reward"].shape, out["success"].dtype
        (torch.Size([1]), torch.bool)
        >>> env.close()
    """

    def __init__(
        self,
        task: str | TaskSpec,
        *,
        obs_mode: Literal["state", "rgb"] = "state",
        control_mode: str | None = None,
        image_size: int = 128,
        max_episode_steps: int | None = None,
        sim_backend: str = "physx_cpu",
        num_envs: int = 1,
        reward_mode: str | None = None,
        device: str | torch.device | None = None,
        robot_uids: str | tuple[str, ...] | None = None,
        render_size: int | None = None,
        reconfiguration_freq: int | None = None,
        terminate_on_success: bool = True,
        privileged: bool | Sequence[str] = True,
        maniskill_kwargs: dict[str, Any] | None = None,
        cameras: Sequence[str] | None = None,
    ) -> None:
        spec = get_task(task)
        self.privileged_keys = _privileged_keys(privileged)
        self.cameras = _camera_names(cameras)
        kwargs = self._validate(
            spec,
            obs_mode=obs_mode,
            control_mode=control_mode,
            image_size=image_size,
            max_episode_steps=max_episode_steps,
            sim_backend=sim_backend,
            num_envs=num_envs,
            reward_mode=reward_mode,
            render_size=render_size,
        )
        self.task = spec
        self.obs_mode = obs_mode
        self.control_mode = control_mode or spec.default_control_mode
        self.image_size = int(image_size)
        self.max_episode_steps = int(max_episode_steps or spec.eval_horizon)
        self.num_envs = int(num_envs)
        self.terminate_on_success = bool(terminate_on_success)
        self.privileged = bool(self.privileged_keys)
        self.instruction = spec.instruction
        if robot_uids is None:
            robot_uids = spec.rgb_robot_uids if obs_mode == "rgb" else spec.robot_uids
        kwargs["robot_uids"] = robot_uids
        if reconfiguration_freq is not None:
            kwargs["reconfiguration_freq"] = reconfiguration_freq
        kwargs.update(maniskill_kwargs or {})
        self._env = self._make_maniskill(spec, kwargs)

        try:
            sim_device = self._env.device
            batch_size = torch.Size([]) if self.num_envs == 1 else torch.Size([self.num_envs])
            super().__init__(device=sim_device if device is None else device, batch_size=batch_size)
            self._unbatched = self.num_envs == 1
            self._copy_to_device = torch.device(self.device) != torch.device(sim_device)
            self._pending_seed: int | None = None
            self._td_device = torch.device(self.device)
            self._instruction_src: str | None = None  # see _instruction_data
            self._instruction_nt: NonTensorData | None = None
            self._init_handles()
            self._make_specs()
            self.is_closed = False  # EnvBase starts "closed"; close() now closes ManiSkill
        except Exception:
            self._env.close()  # do not leak the SAPIEN scene
            raise

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _validate(
        spec: TaskSpec,
        *,
        obs_mode: str,
        control_mode: str | None,
        image_size: int,
        max_episode_steps: int | None,
        sim_backend: str,
        num_envs: int,
        reward_mode: str | None,
        render_size: int | None,
    ) -> dict[str, Any]:
        if obs_mode not in OBS_MODES:
            raise ValueError(f"obs_mode {obs_mode!r} is not supported; allowed: {list(OBS_MODES)}")
        mode = control_mode or spec.default_control_mode
        if mode not in spec.supported_control_modes:
            raise ValueError(
                f"control mode {mode!r} is not supported for {spec.name}; "
                f"allowed: {list(spec.supported_control_modes)}"
            )
        rmode = reward_mode or spec.default_reward_mode
        if rmode not in spec.reward_modes:
            raise ValueError(
                f"reward mode {rmode!r} is not supported for {spec.name}; "
                f"allowed: {list(spec.reward_modes)}"
            )
        if sim_backend not in SIM_BACKENDS:
            raise ValueError(
                f"sim_backend {sim_backend!r} is not supported; allowed: {list(SIM_BACKENDS)}"
            )
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive int, got {num_envs!r}")
        gpu_sim = sim_backend not in _CPU_BACKENDS
        if not gpu_sim and num_envs > 1:
            raise ValueError(
                f"num_envs={num_envs} needs sim_backend='physx_cuda'; the CPU simulator runs one "
                "env per process, use torchrl.envs.ParallelEnv (see mpcot_rl.envs.make_env) "
                "for several processes"
            )
        if gpu_sim and not torch.cuda.is_available():
            raise ValueError(
                f"sim_backend={sim_backend!r} needs a CUDA GPU and none is visible; "
                "use sim_backend='physx_cpu'"
            )
        for name, value in (("image_size", image_size), ("render_size", render_size)):
            if value is not None and (not isinstance(value, int) or value < 1):
                raise ValueError(f"{name} must be a positive int, got {value!r}")
        if max_episode_steps is not None and (
            not isinstance(max_episode_steps, int) or max_episode_steps < 1
        ):
            raise ValueError(f"max_episode_steps must be a positive int, got {max_episode_steps!r}")
        kwargs: dict[str, Any] = dict(
            num_envs=num_envs,
            obs_mode=obs_mode,
            reward_mode=rmode,
            control_mode=mode,
            render_mode="rgb_array",
            sim_backend=sim_backend,
            render_backend="gpu" if torch.cuda.is_available() else "cpu",
            sensor_configs=dict(width=image_size, height=image_size),
        )
        if render_size is not None:
            kwargs["human_render_camera_configs"] = dict(width=render_size, height=render_size)
        return kwargs

    @staticmethod
    def _make_maniskill(spec: TaskSpec, kwargs: dict[str, Any]) -> Any:
        import mani_skill.envs  # noqa: F401  (registers the tasks)
        from mani_skill.utils.registration import REGISTERED_ENVS

        from .obstacle import PickCubeObstacleEnv  # noqa: F401  (registers the project's variants)

        if spec.env_id not in REGISTERED_ENVS:
            raise ValueError(
                f"{spec.name}: {spec.env_id!r} is not registered in the installed ManiSkill"
            )
        check_assets(spec.env_id)
        from mani_skill.utils.logging_utils import logger as ms_logger

        quiet = _DropUnsupportedRobotWarning()
        ms_logger.addFilter(quiet)
        freeze_long_lived_objects()  # ManiSkill's per-reset gc.collect() then walks the scenes only
        try:
            env = REGISTERED_ENVS[spec.env_id].make(**spec.eval_kwargs, **kwargs)
        except EOFError as err:  # ManiSkill asked on stdin whether to download something
            raise AssetsNotInstalledError(
                f"ManiSkill task {spec.env_id} (robot {kwargs.get('robot_uids')!r}) needs assets "
                "that are not installed and tried to ask whether to download them; install "
                f"them with `python -m mani_skill.utils.download_asset {spec.env_id}`"
            ) from err
        finally:
            ms_logger.removeFilter(quiet)
        logger.debug("created ManiSkill %s with %s", spec.env_id, kwargs)
        return env

    def _init_handles(self) -> None:
        env = self._env
        spec = self.task
        agent = env.agent
        self._bind_actors()  # self._agents, the object and goal handles
        if len(self._agents) != spec.num_arms:
            raise ValueError(
                f"{spec.name} is registered with {spec.num_arms} arm(s) but ManiSkill built "
                f"{len(self._agents)}"
            )
        self._agent_uids = list(agent.agents_dict) if hasattr(agent, "agents_dict") else None
        for a in self._agents:
            if self.control_mode not in a.supported_control_modes:
                raise ValueError(
                    f"control mode {self.control_mode!r} is not supported by robot {a.uid}; "
                    f"allowed: {list(a.supported_control_modes)}"
                )
        # action layout: one flat vector, arms in ManiSkill's agent order (left arm first)
        space = env.single_action_space
        if self._agent_uids is not None:
            boxes = [space[uid] for uid in self._agent_uids]
            self._action_splits = [int(math.prod(b.shape)) for b in boxes]
            low = torch.cat([torch.as_tensor(b.low).flatten() for b in boxes])
            high = torch.cat([torch.as_tensor(b.high).flatten() for b in boxes])
        else:
            self._action_splits = None
            low = torch.as_tensor(space.low).flatten()
            high = torch.as_tensor(space.high).flatten()
        self._action_low = low.to(torch.float32)
        self._action_high = high.to(torch.float32)
        self.action_dim = int(low.numel())
        # cameras (rgb mode)
        self._front_cam = "base_camera"
        hand = [n for n in env.unwrapped._sensors if n.endswith("hand_camera")]
        if self.obs_mode == "rgb":
            if self._front_cam not in env.unwrapped._sensors:
                raise ValueError(f"{spec.name} has no 'base_camera' sensor")
            if not hand and (self.cameras is None or "wrist_image" in self.cameras):
                raise ValueError(
                    f"robot {self._agents[0].uid!r} has no wrist camera; rgb mode needs "
                    "robot_uids='panda_wristcam' (the registry default)"
                )
        uids = {"image": self._front_cam, "wrist_image": hand[0] if hand else None}
        if len(hand) > 1:
            uids["right_wrist_image"] = hand[1]
        # every camera this robot has, rendered or not (the demo renderer reads it)
        self._sensor_uids = {c: u for c, u in uids.items() if u is not None}
        wanted = self.cameras if self.cameras is not None else tuple(uids)
        missing = [c for c in wanted if uids.get(c) is None]
        if self.obs_mode == "rgb" and missing:
            raise ValueError(f"cameras: {spec.name}'s robot has no {missing} camera(s)")
        self._camera_uids = {c: uids[c] for c in uids if c in wanted and uids[c] is not None}
        if self.obs_mode == "rgb" and self.cameras is not None:
            _drop_sensors(
                env.unwrapped,
                [u for u in uids.values() if u not in self._camera_uids.values() and u is not None],
            )
        self._sim_dev = env.device
        # one env on the CPU simulator, outputs on its device: poses can be read from SAPIEN
        self._single_cpu_env = (
            self._unbatched and not self._copy_to_device and not env.unwrapped.scene.gpu_sim_enabled
        )
        self._identity_quat = torch.tensor(_IDENTITY_QUAT, device=self._sim_dev)
        self._obj_off, self._goal_off = self._pose_offsets()
        self._bind_state_reader()

    def _bind_actors(self) -> None:
        """(Re)bind the robot, object and goal handles to ManiSkill's current scene.

        ManiSkill builds new agent and actor objects whenever it reconfigures the scene
        (``reconfiguration_freq``); handles kept from construction would then read the poses of
        the first scene's removed entities. Called at construction and after every reset.
        """
        env = self._env
        spec = self.task
        agent = env.agent
        self._agents = list(agent.agents) if hasattr(agent, "agents") else [agent]
        self._obj = getattr(env, spec.obj_actor)
        self._goal_actor = None if spec.goal.startswith("@") else getattr(env, spec.goal)
        # the SAPIEN objects of the single-CPU-env pose read: the TCPs, the object, the goal
        # (None where one of them is not an entity, e.g. a goal given as a bare Pose)
        entities = [a.tcp for a in self._agents] + [self._obj]
        if self._goal_actor is not None:
            entities.append(self._goal_actor)
        objs = [getattr(e, "_objs", None) for e in entities]
        self._pose_objs = [o[0] for o in objs] if all(objs) else None

    def _pose_offsets(self) -> tuple[int | None, int | None]:
        """Where the object's and goal actor's poses sit in ManiSkill's flat state vector.

        ``get_state()`` starts with 13 numbers (pose 7, velocities 6) per non-static actor, in
        registry order; reading the poses from it saves two simulator queries per step. The
        layout is checked against the live poses, and the direct queries are used if it fails.
        """
        env = self._env
        offsets: dict[str, int] = {}
        start = 0
        for actor in env.scene.state_dict_registry.actors.values():
            if actor.px_body_type == "static":
                continue
            offsets[actor.name] = start
            start += 13
        goal = self._goal_actor
        candidates = []
        for entity in (self._obj, goal):
            name = getattr(entity, "name", None)
            has_pose = entity is not None and hasattr(entity, "px_body_type")
            candidates.append(offsets.get(name) if has_pose else None)
        state = env.get_state()
        for entity, off in zip((self._obj, goal), candidates, strict=True):
            if off is not None and not torch.allclose(
                state[:, off : off + 7], entity.pose.raw_pose, atol=1e-6
            ):
                logger.debug("state layout differs from ManiSkill's; querying poses directly")
                return None, None
        return candidates[0], candidates[1]

    def _make_specs(self) -> None:
        b = self.batch_size
        dev = self.device
        self._false = torch.zeros((*b, 1), dtype=torch.bool, device=dev)
        td = self._reset_td(self._env.get_obs(self._env.get_info()), self._env.get_info())
        obs = Composite(
            state=Unbounded(shape=(*b, td["observation", "state"].shape[-1]), device=dev),
            shape=b,
            device=dev,
        )
        if self.obs_mode == "rgb":
            for key, _ in td["observation"].items():
                if key != "state":
                    obs[key] = Unbounded(
                        shape=(*b, 3, self.image_size, self.image_size),
                        dtype=torch.uint8,
                        device=dev,
                    )
        full = Composite(
            observation=obs,
            language_instruction=NonTensor(shape=b, example_data=self.instruction, device=dev),
            success=Categorical(2, dtype=torch.bool, shape=(*b, 1), device=dev),
            shape=b,
            device=dev,
        )
        if self.privileged:
            specs = {
                "tcp_pose": Unbounded(shape=(*b, 7), device=dev),
                "tcp_poses": Unbounded(shape=(*b, self.task.num_arms, 7), device=dev),
                "obj_pose": Unbounded(shape=(*b, 7), device=dev),
                "goal_pose": Unbounded(shape=(*b, 7), device=dev),
                "is_grasped": Categorical(2, dtype=torch.bool, shape=(*b, 1), device=dev),
            }
            if "sim_state" in self.privileged_keys:
                sim_dim = td["privileged", "sim_state"].shape[-1]
                specs["sim_state"] = Unbounded(shape=(*b, sim_dim), device=dev)
            full["privileged"] = Composite(
                {k: specs[k] for k in self.privileged_keys}, shape=b, device=dev
            )
        self.observation_spec = full
        self.action_spec = Bounded(
            low=self._action_low.expand(*b, self.action_dim).clone(),
            high=self._action_high.expand(*b, self.action_dim).clone(),
            shape=(*b, self.action_dim),
            device=dev,
        )
        self.reward_spec = Unbounded(shape=(*b, 1), device=dev)
        self.done_spec = Composite(
            done=Categorical(2, dtype=torch.bool, shape=(*b, 1), device=dev),
            terminated=Categorical(2, dtype=torch.bool, shape=(*b, 1), device=dev),
            truncated=Categorical(2, dtype=torch.bool, shape=(*b, 1), device=dev),
            shape=b,
            device=dev,
        )
        self._action_shape = tuple(self.action_spec.shape)

    # ------------------------------------------------------------------ public helpers
    @property
    def maniskill_env(self) -> Any:
        """The underlying ManiSkill ``BaseEnv`` (for what this wrapper does not expose)."""
        return self._env

    @property
    def elapsed_steps(self) -> torch.Tensor:
        """Control steps since the last reset, per env ([] or [N], int32)."""
        steps = self._env.elapsed_steps
        return steps[0] if self._unbatched else steps

    def get_sim_state(self) -> torch.Tensor:
        """ManiSkill's flattened simulator state ([D], or [N, D] for N envs)."""
        return self._out(self._sim_state())

    def _sim_state(self) -> torch.Tensor:
        """[N, D] ``get_state()``, read directly from SAPIEN where that gives the same numbers."""
        reader = self._state_reader
        return reader() if reader is not None else self._env.get_state()

    def _bind_state_reader(self) -> None:
        # after construction and every reset (a reconfiguring reset builds new SAPIEN objects)
        wanted = "sim_state" in self.privileged_keys and self._single_cpu_env
        self._state_reader = _CpuStateReader.build(self._env) if wanted else None

    def set_sim_state(
        self, sim_state: torch.Tensor, *, elapsed_steps: int | torch.Tensor | None = None
    ) -> TensorDictBase:
        """Restore a state saved from ``("privileged", "sim_state")`` and return its observation.

        The returned TensorDict has the keys of :meth:`reset`'s output (done flags False), so a
        chunk can be executed from it with ``env.rollout(H, policy, tensordict=td,
        auto_reset=False)``. Restoring is only meaningful within the episode (scene
        configuration) the state came from: object geometry randomised at reconfiguration
        (e.g. PegInsertionSide's peg size) and goals kept outside the physics state (e.g.
        PlugCharger's goal pose) are not part of ManiSkill's state vector.

        Args:
            sim_state: [D] (or [N, D]) float tensor from ``("privileged", "sim_state")``.
            elapsed_steps: step counter to restore (it drives truncation); unchanged if None.

        Returns:
            The observation TensorDict at the restored state.

        Raises:
            ValueError: if the state has the wrong size.
        """
        state = torch.as_tensor(sim_state, dtype=torch.float32)
        expected = (
            self.observation_spec["privileged", "sim_state"].shape[-1]
            if "sim_state" in self.privileged_keys
            else None
        )
        n = self.num_envs
        if expected is None:
            expected = self._env.get_state().shape[-1]
        if state.numel() != n * expected:
            raise ValueError(
                f"sim_state has shape {tuple(state.shape)}; expected ({expected},) per env "
                f"for {self.task.name} with {n} env(s)"
            )
        self._env.set_state(state.reshape(n, expected).to(self._sim_dev))
        for a in self._agents:
            a.controller.reset()
        if elapsed_steps is not None:
            self._env._elapsed_steps[:] = torch.as_tensor(elapsed_steps, device=self._sim_dev)
        info = self._env.get_info()
        return self._reset_td(self._env.get_obs(info), info)

    @torch.no_grad()
    def execute_chunk(
        self, sim_state: torch.Tensor, chunk: torch.Tensor, *, stop_on_done: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Restore ``sim_state`` and step the ``[H, A]`` chunk (one unbatched env).

        Args:
            sim_state: a state from :meth:`get_sim_state` / ``("privileged", "sim_state")``.
            chunk: the actions, one per step.
            stop_on_done: stop after a step that ends the episode (success or truncation).

        Returns:
            ``(rewards, successes)`` of the steps run, ``[h]`` each (``h <= H``).
        """
        td = self.set_sim_state(sim_state)
        rewards, successes = [], []
        for action in chunk:
            td.set("action", action.to(torch.float32))
            nxt = self.step(td).get("next")
            rewards.append(nxt.get("reward").reshape(()))
            successes.append(nxt.get("success").reshape(()))
            if stop_on_done and bool(nxt.get("done").any()):
                break
            td = nxt
        return torch.stack(rewards), torch.stack(successes)

    def close(self, *, raise_if_closed: bool = True) -> None:
        """Close the ManiSkill env (its SAPIEN scene and renderer) and this env."""
        if not self.is_closed:
            self._env.close()
        super().close(raise_if_closed=raise_if_closed)

    def render(self) -> torch.Tensor:
        """A frame of ManiSkill's human-render camera, uint8 [H, W, 3] ([N, H, W, 3] for N envs).

        Useful for videos; the policy's own images are in the observation in rgb mode.
        """
        return self._out(self._env.render())

    # ------------------------------------------------------------------ EnvBase hooks
    def _set_seed(self, seed: int | None) -> None:
        # applied at the next reset: ManiSkill seeds episodes through reset(seed=...)
        self._pending_seed = None if seed is None else int(seed)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        options: dict[str, Any] = {}
        mask = None if tensordict is None or self._unbatched else tensordict.get("_reset", None)
        if mask is not None:
            mask = mask.reshape(self.num_envs)
            if not mask.all():
                options["env_idx"] = mask.nonzero().squeeze(-1).to(self._sim_dev)
        seed, self._pending_seed = self._pending_seed, None
        obs, info = self._env.reset(seed=seed, options=options)
        self._bind_actors()  # a reconfiguring reset builds new actors
        self._bind_state_reader()
        return self._reset_td(obs, info)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        action = tensordict.get("action")
        if tuple(action.shape) != self._action_shape:
            raise ValueError(
                f"action has shape {tuple(action.shape)}; {self.task.name} with "
                f"{self.control_mode} expects {self._action_shape} "
                f"({self.task.num_arms} arm(s) x {self.action_dim // self.task.num_arms})"
            )
        # the sum is finite for finite actions (unless it overflows): one reduction per step
        if not math.isfinite(float(action.sum())) and not torch.isfinite(action).all():
            bad = action[~torch.isfinite(action)]
            raise ValueError(
                f"action contains non-finite values ({bad.tolist()[:4]}); expected finite "
                f"values, within [{self._action_low.min().item()}, "
                f"{self._action_high.max().item()}] per dimension"
            )
        act = action.to(self._sim_dev) if self._copy_to_device else action
        if self._action_splits is not None:
            parts = act.split(self._action_splits, dim=-1)
            act = dict(zip(self._agent_uids, parts, strict=True))
        obs, reward, terminated, _, info = self._env.step(act)
        fields = self._obs_fields(obs, info)
        fields["reward"] = self._col(reward).to(torch.float32)
        fields["success"] = self._col(info["success"])
        terminated = self._col(terminated) if self.terminate_on_success else self._false.clone()
        truncated = self._col(self._env.elapsed_steps >= self.max_episode_steps)
        fields["terminated"] = terminated
        fields["truncated"] = truncated
        fields["done"] = terminated | truncated
        return self._td(fields)

    # ------------------------------------------------------------------ conversion
    def _out(self, x: torch.Tensor) -> torch.Tensor:
        """[N, ...] simulator tensor -> this env's batch layout and device."""
        if self._unbatched:
            x = x[0]
        return x.to(self.device) if self._copy_to_device else x

    def _col(self, x: torch.Tensor) -> torch.Tensor:
        """[N] simulator tensor -> [*batch, 1]."""
        x = x.reshape(*self.batch_size, 1)
        return x.to(self.device) if self._copy_to_device else x

    def _reset_td(self, obs: Any, info: dict) -> TensorDictBase:
        fields = self._obs_fields(obs, info)
        fields["success"] = self._col(info["success"])
        for key in _DONE_KEYS:
            fields[key] = self._false.clone()
        return self._td(fields)

    # ------------------------------------------------------------------ TorchRL's per-step checks
    # TorchRL's step() reshapes the reward to its spec and fills in missing done flags (and
    # TransformedEnv calls the latter on its base env). This env's _step and _reset write the
    # reward as [*batch, 1] float32 and all three done flags as [*batch, 1] bool themselves, so
    # both only cost time here (about 35 us per step on a 2-core CPU, a tenth of what TorchRL
    # adds to a ManiSkill step); `run_type_checks=True` keeps TorchRL's full checks.
    @classmethod
    def _complete_done(cls, done_spec: Composite, data: TensorDictBase) -> TensorDictBase:
        if all(data._get_str(key, None) is not None for key in _DONE_KEYS):
            return data
        return super()._complete_done(done_spec, data)

    def _step_proc_data(self, next_tensordict_out: TensorDictBase) -> TensorDictBase:
        if self.run_type_checks:
            return super()._step_proc_data(next_tensordict_out)
        return next_tensordict_out

    @property
    def _step_mdp(self) -> Callable[[TensorDictBase], TensorDictBase]:
        # TorchRL's own step_mdp, cached (and invalidated) its way, behind this env's fast path
        generic = super()._step_mdp
        fast = self.__dict__.get("_fast_step_mdp")
        if fast is None or fast.generic is not generic:
            fast = self.__dict__["_fast_step_mdp"] = _StepMDPFastPath(self, generic)
        return fast

    def _td(self, fields: dict[str, Any]) -> TensorDictBase:
        # fields are built by this class with the right shapes and device: skip validation
        return TensorDict._new_unsafe(fields, batch_size=self.batch_size, device=self._td_device)

    def _obs_fields(self, obs: Any, info: dict) -> dict[str, Any]:
        if self.obs_mode == "state":
            observation = self._td({"state": self._out(obs)})
        else:
            from mani_skill.utils.common import flatten_state_dict

            state = flatten_state_dict(
                {"agent": obs["agent"], "extra": obs["extra"]}, use_torch=True
            )
            data = obs["sensor_data"]
            images = {name: data[uid]["rgb"] for name, uid in self._camera_uids.items()}
            fields = {"state": self._out(state.to(torch.float32))}
            for key, rgb in images.items():
                fields[key] = self._out(rgb.permute(0, 3, 1, 2))  # (N, H, W, 3) -> (N, 3, H, W)
            observation = self._td(fields)
        out: dict[str, Any] = {
            "observation": observation,
            "language_instruction": self._instruction_data(),
        }
        if self.privileged:
            out["privileged"] = self._privileged_td(info)
        return out

    def _instruction_data(self) -> NonTensorData:
        """The instruction entry, built once per instruction text instead of once per step.

        Every TensorDict this env returns holds the same object; TorchRL's ``step_mdp`` and
        ``set_non_tensor`` replace it rather than change it, so sharing it is safe.
        """
        if self._instruction_src is not self.instruction:
            self._instruction_nt = NonTensorData(
                self.instruction, batch_size=self.batch_size, device=self._td_device
            )
            self._instruction_src = self.instruction
        return self._instruction_nt

    def _privileged_td(self, info: dict) -> TensorDictBase:
        keys = self.privileged_keys
        # The flat state holds the object's and goal's poses: read them from it when it is
        # fetched anyway, query the two actors when it is not.
        state = self._sim_state() if "sim_state" in keys else None  # (N, D)
        if self._single_cpu_env and self._pose_objs is not None:
            return self._cpu_poses_td(info, state)
        fields: dict[str, torch.Tensor] = {}
        if "tcp_pose" in keys or "tcp_poses" in keys:
            if len(self._agents) == 1:
                tcps = _actor_pose(self._agents[0].tcp).unsqueeze(1)  # (N, 1, 7)
            else:
                tcps = torch.stack([_actor_pose(a.tcp) for a in self._agents], dim=1)
            fields["tcp_pose"] = self._out(tcps[:, 0])
            fields["tcp_poses"] = self._out(tcps)  # (N, arms, 7)
        if "obj_pose" in keys or "goal_pose" in keys:
            off = self._obj_off
            use_state = state is not None and off is not None
            obj = state[:, off : off + 7] if use_state else _actor_pose(self._obj)
            fields["obj_pose"] = self._out(obj)
            fields["goal_pose"] = self._out(self._goal_pose(obj, state))
        if "is_grasped" in keys:
            fields["is_grasped"] = self._col(self._grasped(info))
        if state is not None:
            fields["sim_state"] = self._out(state)
        return self._td({k: fields[k] for k in keys})

    def _cpu_poses_td(self, info: dict, state: torch.Tensor | None = None) -> TensorDictBase:
        """The privileged entries of one CPU-simulated env, the poses read from SAPIEN at once.

        The same numbers as the general path (a test holds the two equal), at about half its
        cost: every pose is copied into one (arms + 2, 7) array, turned into a tensor once.
        ``state`` is the [1, D] flat simulator state where ``sim_state`` is asked for.
        """
        keys = self.privileged_keys
        arms = len(self._agents)
        goal_actor = self._goal_actor
        rows = _sapien_poses(self._pose_objs)
        if goal_actor is not None and self.task.goal_kind != "pose":
            rows[arms + 1, 3:] = _IDENTITY_QUAT  # the task constrains a position only
        poses = torch.from_numpy(rows)
        obj = poses[arms]
        goal = poses[arms + 1] if goal_actor is not None else self._goal_pose(obj[None], None)[0]
        fields = {
            "tcp_pose": poses[0],
            "tcp_poses": poses[:arms],
            "obj_pose": obj,
            "goal_pose": goal,
        }
        if "is_grasped" in keys:
            fields["is_grasped"] = self._grasped(info).reshape(1)
        if state is not None:
            fields["sim_state"] = state[0]
        return self._td({k: fields[k] for k in keys})

    def _grasped(self, info: dict) -> torch.Tensor:
        """[N] bool: ManiSkill's own grasp flag where the task reports one, else the agent's."""
        key = self.task.grasp_info_key
        return info[key] if key is not None else self._agents[0].is_grasping(self._obj)

    def _goal_pose(self, obj: torch.Tensor, state: torch.Tensor | None) -> torch.Tensor:
        spec = self.task
        env = self._env
        if spec.goal == "@upright_peg":
            half_length = float(getattr(env, "peg_half_length", 0.12))
            goal = obj.clone()
            goal[:, 2] = half_length
            goal[:, 3:] = _upright_quat(obj.device)
            return goal
        if spec.goal == "@robot_base":
            pos = self._agents[0].robot.pose.p
        else:
            off = self._goal_off
            pose = (
                state[:, off : off + 7]
                if off is not None and state is not None
                else _actor_pose(getattr(env, spec.goal))
            )
            if spec.goal_kind == "pose":
                return pose
            pos = pose[:, :3]
        return torch.cat([pos, self._identity_quat.expand(pos.shape[0], 4)], dim=-1)


class _StepMDPFastPath:
    """TorchRL's ``step_mdp`` for :class:`ManiSkillEnv`'s fixed layout, in one pass.

    ``step_mdp`` (what ``step_and_maybe_reset`` and ``rollout`` call after each step) builds the
    next root TensorDict: the root's entries minus ``"next"``, the reward and the done flags,
    then the observation and done entries from ``"next"``, nested TensorDicts shallow-copied,
    non-tensor entries cloned. TorchRL walks a key tree to do it, copying the root's
    ``observation`` and ``privileged`` only to overwrite their every entry; it was about 60 % of
    what TorchRL adds to a ManiSkill step. This does the same in one pass where the result is
    the same by construction: plain TensorDicts, every observation entry present in ``"next"``,
    and the root's nested observation entries holding no key that ``"next"``'s lacks (with one,
    TorchRL merges the two). Anything else goes to TorchRL's ``_StepMDP`` (``generic``); a test
    holds the two equal on real steps. One difference, on purpose: the instruction entry, which
    the env shares between all its TensorDicts (see ``ManiSkillEnv._instruction_data``), is
    passed on instead of cloned.
    """

    def __init__(
        self,
        env: ManiSkillEnv,
        generic: Callable[[TensorDictBase], TensorDictBase],
        spec: Composite | None = None,
    ):
        self.generic = generic
        self._env = weakref.ref(env)  # the env holds this object: no reference cycle
        # the observation spec of the env that steps: ``env``'s, or a TransformedEnv's over it
        spec = env.observation_spec if spec is None else spec
        self._from_next = (*spec.keys(), *_DONE_KEYS)
        self._nested = {k: frozenset(v.keys()) for k, v in spec.items() if isinstance(v, Composite)}
        self._flat = frozenset(
            k
            for k, v in spec.items()
            if isinstance(v, Composite)
            and not any(isinstance(leaf, (Composite, NonTensor)) for leaf in v.values())
        )
        self._drop = frozenset(("next", "reward", "_reset", *self._from_next))

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        nxt = tensordict._get_str("next", None)
        if type(tensordict) is not TensorDict or type(nxt) is not TensorDict:
            return self.generic(tensordict)
        root, src = tensordict._tensordict, nxt._tensordict
        env = self._env()
        shared = None if env is None else env._instruction_nt  # shared already: not cloned
        out: dict[str, Any] = {}
        for key in self._from_next:
            value = src.get(key)
            if value is None:
                return self.generic(tensordict)
            keys = self._nested.get(key)
            if keys is not None:
                old = root.get(key)
                if (
                    type(value) is not TensorDict
                    or value._tensordict.keys() != keys
                    or (
                        old is not None
                        and (type(old) is not TensorDict or old._tensordict.keys() - keys)
                    )
                ):
                    return self.generic(tensordict)
                value = (
                    # TorchRL's shallow copy, of a TensorDict whose entries are all tensors
                    TensorDict._new_unsafe(
                        dict(value._tensordict), batch_size=value.batch_size, device=value.device
                    )
                    if key in self._flat
                    else value.copy()
                )
            elif is_non_tensor(value) and value is not shared:
                value = value.clone()
            out[key] = value
        for key, value in root.items():
            if key not in self._drop:
                out[key] = value.copy() if is_tensor_collection(value) else value
        return TensorDict._new_unsafe(
            out, batch_size=tensordict.batch_size, device=tensordict.device
        )


class TransformedManiSkillEnv(TransformedEnv):
    """TorchRL's ``TransformedEnv`` over one :class:`ManiSkillEnv`, with its fast ``step_mdp``.

    A ``TransformedEnv`` builds the next root TensorDict with TorchRL's generic ``_StepMDP`` over
    its transformed specs, not with the base env's: on PickCube that was a third of what
    TorchRL adds per step inside :func:`make_env`'s env (with ``InitTracker``). This class is
    ``TransformedEnv`` itself but for that one step, which goes through the same one-pass
    ``step_mdp`` as :class:`ManiSkillEnv` (over this env's observation spec, so transform
    outputs such as ``"is_init"`` are carried over), falling back to TorchRL's for any layout
    it does not recognise; ``tests/test_envs.py`` holds the two equal on real steps.

    Args:
        env: the :class:`ManiSkillEnv`.
        *args: the transform and the other arguments of ``TransformedEnv``.
        **kwargs: keyword arguments of ``TransformedEnv``.

    Examples:
        >>> from torchrl.envs import InitTracker, TransformedEnv
        >>> issubclass(TransformedManiSkillEnv, TransformedEnv)
        True
    """

    @property
    def _step_mdp(self) -> Callable[[TensorDictBase], TensorDictBase]:
        generic = super()._step_mdp
        fast = self.__dict__.get("_fast_step_mdp")
        if fast is None or fast.generic is not generic:
            base = self.base_env
            if not isinstance(base, ManiSkillEnv):
                return generic
            fast = _StepMDPFastPath(base, generic, self.observation_spec)
            self.__dict__["_fast_step_mdp"] = fast
        return fast


_UPRIGHT: dict[torch.device, torch.Tensor] = {}


def _upright_quat(device: torch.device) -> torch.Tensor:
    """LiftPegUpright's success orientation: XYZ Euler (pi/2, 0, pi/2) as a wxyz quaternion.

    The peg spawns lying with Euler (pi/2, 0, 0); ManiSkill's test is |third XYZ Euler angle|
    within 0.08 rad of pi/2, which with the first angle at pi/2 puts the long axis vertical.
    """
    if device not in _UPRIGHT:
        from mani_skill.utils.geometry import rotation_conversions as rc

        euler = torch.tensor([[math.pi / 2, 0.0, math.pi / 2]])
        quat = rc.matrix_to_quaternion(rc.euler_angles_to_matrix(euler, "XYZ"))[0]
        _UPRIGHT[device] = quat.to(device)
    return _UPRIGHT[device]


def parallel_env_kwargs(num_workers: int, use_buffers: bool | None = None) -> dict[str, Any]:
    """Keyword arguments for ``torchrl.envs.ParallelEnv`` suited to this machine.

    TorchRL 0.15's ``ParallelEnv`` with shared buffers has the parent process spin-poll
    shared-memory flags while the workers step: it keeps one core busy. With no spare core
    (``os.cpu_count() <= num_workers + 1``) that starves the workers; pipes
    (``use_buffers=False``, an OS-level wait) were 2-2.5x faster for two PickCube workers on a
    2-core machine. ``use_buffers=None`` picks pipes in that case and TorchRL's default otherwise.

    Args:
        num_workers: number of env processes.
        use_buffers: force TorchRL's ``use_buffers``; None chooses as above.

    Returns:
        ``{"use_buffers": ...}``, or an empty dict for TorchRL's default.
    """
    import os

    if use_buffers is None and (os.cpu_count() or 1) <= num_workers + 1:
        use_buffers = False
    return {} if use_buffers is None else {"use_buffers": use_buffers}


def make_env(
    task: str | TaskSpec,
    *,
    num_workers: int = 1,
    init_tracker: bool = True,
    mp_start_method: str | None = None,
    use_buffers: bool | None = None,
    **env_kwargs: Any,
) -> EnvBase:
    """A ready-to-roll env: one :class:`ManiSkillEnv`, or a ``ParallelEnv`` of several processes.

    ``InitTracker`` is added (``"is_init"``), which :func:`chunked_actor`'s
    ``MultiStepActorWrapper`` needs to know when an episode restarts.

    Args:
        task: registered task name or spec.
        num_workers: number of env processes (``1``: the env runs in this process).
        init_tracker: append TorchRL's ``InitTracker`` transform.
        mp_start_method: multiprocessing start method for ``ParallelEnv`` (TorchRL's default
            when None).
        use_buffers: ``ParallelEnv``'s shared-buffer mode; None chooses per machine (see
            :func:`parallel_env_kwargs`).
        **env_kwargs: forwarded to :class:`ManiSkillEnv`.

    Returns:
        The environment (batch size ``[]`` for one worker, ``[num_workers]`` otherwise).
    """
    from functools import partial

    from torchrl.envs import InitTracker, ParallelEnv

    if not isinstance(num_workers, int) or num_workers < 1:
        raise ValueError(f"num_workers must be a positive int, got {num_workers!r}")
    spec = get_task(task)
    if num_workers == 1:
        env: EnvBase = ManiSkillEnv(spec, **env_kwargs)
    else:
        kwargs = parallel_env_kwargs(num_workers, use_buffers)
        if mp_start_method is not None:
            kwargs["mp_start_method"] = mp_start_method
        env = ParallelEnv(num_workers, partial(ManiSkillEnv, spec.name, **env_kwargs), **kwargs)
    if init_tracker:
        wrapper = TransformedManiSkillEnv if num_workers == 1 else TransformedEnv
        env = wrapper(env, InitTracker())
    return env


class ChunkedActor(MultiStepActorWrapper):
    """TorchRL's ``MultiStepActorWrapper`` that also works on unbatched (batch size ``[]``) data.

    TorchRL's wrapper selects the rows to re-plan with a boolean mask, which adds a batch
    dimension of 1 to an unbatched TensorDict (actions would come out as [1, A]); one CPU
    :class:`ManiSkillEnv` is unbatched, so such inputs run as a batch of one and are squeezed
    back. Acting needs no gradients, so it runs under ``torch.no_grad()`` (envs such as
    ManiSkill convert actions to numpy). This is the project's one chunked-execution wrapper:
    :meth:`mpcot_rl.MPCoTPolicy.as_chunked_actor` and the server client's use it too. Build it
    with :func:`chunked_actor`.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from mpcot_rl.envs import chunked_actor
        >>> policy = TensorDictModule(
        ...     lambda s: torch.arange(3.0).view(3, 1).expand(*s.shape[:-1], 3, 2),
        ...     in_keys=["state"], out_keys=[("vla_action", "chunk")])
        >>> actor = chunked_actor(policy, 3)
        >>> td = TensorDict(state=torch.zeros(5), is_init=torch.ones(1, dtype=torch.bool))
        >>> actor(td)["action"].tolist()  # queries the policy, executes step 0 of the chunk
        [0.0, 0.0]
        >>> td["is_init"] = torch.zeros(1, dtype=torch.bool)
        >>> actor(td)["action"].tolist(), actor(td)["action"].tolist()
        ([1.0, 1.0], [2.0, 2.0])
    """

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.batch_dims == 0:
            out = super().forward(tensordict.unsqueeze(0))
            tensordict.update(out.squeeze(0))
            return tensordict
        return super().forward(tensordict)


def chunked_actor(
    policy: Callable | torch.nn.Module,
    n_steps: int,
    *,
    chunk_key: Sequence[str] | str = ("vla_action", "chunk"),
    replan_interval: int | None = None,
) -> torch.nn.Module:
    """Run a chunk-emitting policy open-loop: query it once, execute ``n_steps`` env steps.

    Thin wrapper over TorchRL's ``MultiStepActorWrapper``: the policy writes an ``[*B, H, A]``
    chunk at ``chunk_key``; the wrapper caches it and writes one step at ``"action"`` per env
    step, re-querying the policy when the cache is spent or an episode restarts (``"is_init"``,
    from ``InitTracker``; :func:`make_env` adds it).

    Args:
        policy: a ``TensorDictModuleBase`` writing ``chunk_key``.
        n_steps: chunk length H (steps executed per query).
        chunk_key: where the policy writes its chunk.
        replan_interval: re-query after this many steps (``None``: after all ``n_steps``).

    Returns:
        A :class:`ChunkedActor` (TorchRL's ``MultiStepActorWrapper``, also accepting unbatched
        TensorDicts, i.e. one CPU env).
    """
    from tensordict.nn import TensorDictModuleBase

    if not isinstance(policy, TensorDictModuleBase):
        raise TypeError(
            f"policy must be a TensorDictModuleBase writing {chunk_key!r}, got {type(policy)}"
        )
    if not isinstance(n_steps, int) or n_steps < 1:
        raise ValueError(f"n_steps must be a positive int, got {n_steps!r}")
    key = tuple(chunk_key) if not isinstance(chunk_key, str) else chunk_key
    return ChunkedActor(
        policy,
        n_steps=n_steps,
        chunk_keys=[key],
        action_keys=["action"],
        replan_interval=replan_interval,
    )
