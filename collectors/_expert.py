"""Simulator side of expert demonstrations: plan, convert, record one episode (one process).

ManiSkill's CPU simulator runs one env per process, so each worker process builds one
:class:`ExpertEpisodeMaker` (three small envs) and calls :meth:`ExpertEpisodeMaker.make` per seed:

1. **plan**: ManiSkill's motion-planning solution for the task (``MP_SOLUTIONS`` of
   ``mani_skill.examples.motionplanning.panda.run``) acts in ``pd_joint_pos``; the actions it
   sends to the env are logged.
2. **convert**: ManiSkill's replay conversion (``mani_skill.trajectory.utils.actions.conversion.
   from_pd_joint_pos``, the code behind ``replay_trajectory -c <mode>``) replays them in a
   ``pd_joint_pos`` env and drives a second env in the target control mode; the actions it
   sends to that env are logged. Both envs are reset with the demo's seed first, as
   ``replay_trajectory`` does with the episode's reset kwargs.
3. **record**: the converted actions are replayed open loop from a fresh reset with the same
   seed in the recording env (the evaluation env when ``mpcot_rl.envs`` provides it), and every
   step's observation, reward, success and flattened simulator state are recorded.

An episode is kept only when the plan, the conversion and the recording replay all end in
success.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from typing import Any

import gymnasium as gym
import mani_skill.envs  # noqa: F401  (registers the ManiSkill tasks with gymnasium)
import numpy as np
import torch
from mani_skill.examples.motionplanning.panda.run import MP_SOLUTIONS
from mani_skill.trajectory.utils.actions import conversion as action_conversion
from mani_skill.utils import common
from tensordict import NonTensorStack, TensorDict

logger = logging.getLogger(__name__)

#: Control modes ManiSkill's conversion reaches from ``pd_joint_pos`` (plus no conversion).
SUPPORTED_CONTROL_MODES = (
    "pd_ee_delta_pos",
    "pd_ee_delta_pose",
    "pd_ee_target_delta_pos",
    "pd_ee_target_delta_pose",
    "pd_joint_pos",
    "pd_joint_delta_pos",
    "pd_joint_target_delta_pos",
)
#: Large enough never to truncate a demo; demo episode ends are set from the demo itself.
_NO_TIME_LIMIT = 100_000


@dataclasses.dataclass
class EpisodeOutcome:
    """What happened to one seed (JSON-ready through :func:`dataclasses.asdict`)."""

    seed: int
    ok: bool
    reason: str | None = None  # plan_error | plan_failed | conversion_failed | replay_failed
    message: str = ""
    plan_steps: int = 0
    num_steps: int = 0
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)


class _ActionLog(gym.Wrapper):
    """Logs every action passed to ``step`` since the last ``reset`` (and the reset state)."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.actions: list[np.ndarray] = []
        self.reset_state: np.ndarray | None = None
        self.last_info: dict[str, Any] = {}

    def reset(self, **kwargs: Any) -> Any:
        out = self.env.reset(**kwargs)
        self.actions = []
        self.reset_state = _flat_state(self.env)
        return out

    def step(self, action: Any) -> Any:
        self.actions.append(np.asarray(common.to_numpy(action), dtype=np.float32).reshape(-1))
        out = self.env.step(action)
        self.last_info = out[-1]
        return out


def _flat_state(env: gym.Env) -> np.ndarray:
    return common.to_numpy(env.unwrapped.get_state())[0].astype(np.float32)


def _flag(x: Any) -> bool:
    return bool(np.asarray(common.to_numpy(x)).reshape(-1)[0])


def make_maniskill_env(
    env_id: str,
    *,
    control_mode: str,
    obs_mode: str,
    image_size: int,
    robot_uids: str | None,
    reward_mode: str | None = None,
) -> gym.Env:
    """A single ManiSkill CPU env without time limit (raw gymnasium API)."""
    kwargs: dict[str, Any] = dict(
        obs_mode=obs_mode,
        control_mode=control_mode,
        reward_mode=reward_mode,
        sim_backend="physx_cpu",
        render_mode=None,
        max_episode_steps=_NO_TIME_LIMIT,
    )
    if obs_mode != "none":
        kwargs["sensor_configs"] = dict(width=image_size, height=image_size)
    if robot_uids is not None:
        kwargs["robot_uids"] = robot_uids
    try:
        return gym.make(env_id, **kwargs)
    except EOFError as err:  # ManiSkill asks on stdin to download missing assets
        raise RuntimeError(
            f"{env_id} needs assets that are not installed (ManiSkill asked to download them)"
        ) from err


class _ManiSkillRecorder:
    """Records by replaying actions in a raw ManiSkill env (used until/unless ``mpcot_rl.envs``).

    ``("observation", "state")`` is ManiSkill's flat state observation in ``obs_mode="state"``
    and qpos, qvel, TCP pose (25-D for the Panda) in ``obs_mode="rgb"``; images come from the
    ``base_camera`` (front) and ``hand_camera`` (wrist, ``panda_wristcam``) sensors.
    """

    name = "maniskill"

    def __init__(
        self,
        env_id: str,
        *,
        control_mode: str,
        obs_mode: str,
        image_size: int,
        robot_uids: str | None,
        reward_mode: str | None,
    ) -> None:
        self.obs_mode = obs_mode
        self.env = make_maniskill_env(
            env_id,
            control_mode=control_mode,
            obs_mode=obs_mode,
            image_size=image_size,
            robot_uids=robot_uids,
            reward_mode=reward_mode,
        )

    def _observation(self, obs: Any) -> dict[str, torch.Tensor]:
        if self.obs_mode == "state":
            return {"state": torch.as_tensor(obs[0], dtype=torch.float32)}
        agent, extra, sensors = obs["agent"], obs["extra"], obs["sensor_data"]
        state = torch.cat([agent["qpos"][0], agent["qvel"][0], extra["tcp_pose"][0]]).float()
        return {
            "state": state,
            "image": sensors["base_camera"]["rgb"][0].permute(2, 0, 1).contiguous(),
            "wrist_image": sensors["hand_camera"]["rgb"][0].permute(2, 0, 1).contiguous(),
        }

    def replay(self, seed: int, actions: np.ndarray) -> tuple[list[dict[str, Any]], np.ndarray]:
        """Reset with ``seed``, step through ``actions``; per-step records and the reset state."""
        obs, _ = self.env.reset(seed=seed)
        base = self.env.unwrapped
        reset_state = _flat_state(self.env)
        rows = []
        for action in actions:
            row: dict[str, Any] = {"observation": self._observation(obs)}
            row["privileged"] = {
                "sim_state": torch.as_tensor(_flat_state(self.env)),
                "tcp_pose": base.agent.tcp.pose.raw_pose[0].float().clone(),
            }
            obs, reward, _, _, info = self.env.step(torch.as_tensor(action)[None])
            row["reward"] = float(np.asarray(common.to_numpy(reward)).reshape(-1)[0])
            row["success"] = _flag(info["success"])
            rows.append(row)
        return rows, reset_state

    def close(self) -> None:
        self.env.close()


class ExpertEpisodeMaker:
    """Plans, converts and records one expert episode per seed in the current process.

    Args:
        env_id: ManiSkill env id, e.g. ``"PickCube-v1"`` (must have a motion-planning solution).
        control_mode: target control mode of the recorded actions.
        obs_mode: ``"state"`` or ``"rgb"``.
        instruction: language instruction stored with every step.
        image_size: camera width = height in rgb mode.
        robot_uids: ManiSkill robot; ``None`` picks ``panda_wristcam`` for rgb (wrist camera)
            and the task's default Panda otherwise. Planning, conversion and recording share it.
        reward_mode: ManiSkill reward mode of the recorded rewards (``None``: the task's).
    """

    def __init__(
        self,
        env_id: str,
        *,
        control_mode: str,
        obs_mode: str,
        instruction: str,
        image_size: int = 128,
        robot_uids: str | None = None,
        reward_mode: str | None = None,
    ) -> None:
        if env_id not in MP_SOLUTIONS:
            raise ValueError(f"{env_id} has no ManiSkill motion-planning solution")
        if control_mode not in SUPPORTED_CONTROL_MODES:
            raise ValueError(
                f"control mode {control_mode!r} is not reachable by ManiSkill's conversion; "
                f"choose from {SUPPORTED_CONTROL_MODES}"
            )
        if robot_uids is None and obs_mode == "rgb":
            robot_uids = "panda_wristcam"
        self.env_id = env_id
        self.control_mode = control_mode
        self.instruction = instruction
        self.solve = MP_SOLUTIONS[env_id]
        make = dict(obs_mode="none", image_size=image_size, robot_uids=robot_uids)
        # pd_joint_pos env: the planner acts in it, then it is the conversion's source env.
        self.joint_env = _ActionLog(make_maniskill_env(env_id, control_mode="pd_joint_pos", **make))
        self.target_env = None
        if control_mode != "pd_joint_pos":
            self.target_env = _ActionLog(
                make_maniskill_env(env_id, control_mode=control_mode, **make)
            )
        self.recorder = _ManiSkillRecorder(
            env_id,
            control_mode=control_mode,
            obs_mode=obs_mode,
            image_size=image_size,
            robot_uids=robot_uids,
            reward_mode=reward_mode,
        )

    def plan(self, seed: int) -> tuple[np.ndarray | None, str | None, str]:
        """Joint-position actions of the motion plan, or ``(None, reason, message)``."""
        try:
            res = self.solve(self.joint_env, seed=seed, debug=False, vis=False)
        except Exception as err:  # mplib and the solutions raise bare exceptions
            return None, "plan_error", f"{type(err).__name__}: {err}"
        if isinstance(res, int) and res == -1:
            return None, "plan_failed", "the planner found no path"
        if not _flag(res[-1]["success"]):
            return None, "plan_failed", "the plan ends without success"
        return np.stack(self.joint_env.actions), None, ""

    def convert(self, seed: int, joint_actions: np.ndarray) -> np.ndarray | None:
        """Actions in the target control mode from ManiSkill's conversion, ``None`` on failure."""
        if self.target_env is None:
            return joint_actions
        self.joint_env.reset(seed=seed)
        self.target_env.reset(seed=seed)
        info = action_conversion.from_pd_joint_pos(
            self.control_mode, joint_actions, self.joint_env, self.target_env
        )
        if not info or not _flag(info.get("success", False)):
            return None
        return np.stack(self.target_env.actions)

    def make(self, seed: int) -> tuple[EpisodeOutcome, TensorDict | None]:
        """Plan, convert and record the episode of ``seed``.

        Returns:
            The outcome and, when it is ok, the episode's steps as a ``[T]`` TensorDict (keys of
            :mod:`mpcot_rl.collectors.storage`, without ``"episode"``).
        """
        out = EpisodeOutcome(seed=seed, ok=False)
        t0 = time.perf_counter()
        joint_actions, reason, message = self.plan(seed)
        out.seconds["plan"] = time.perf_counter() - t0
        if joint_actions is None:
            out.reason, out.message = reason, message
            return out, None
        out.plan_steps = len(joint_actions)
        plan_reset_state = self.joint_env.reset_state

        t0 = time.perf_counter()
        actions = self.convert(seed, joint_actions)
        out.seconds["convert"] = time.perf_counter() - t0
        if actions is None:
            out.reason, out.message = "conversion_failed", "converted actions end without success"
            return out, None

        t0 = time.perf_counter()
        rows, reset_state = self.recorder.replay(seed, actions)
        out.seconds["record"] = time.perf_counter() - t0
        if plan_reset_state is not None and not np.allclose(
            reset_state, plan_reset_state, atol=1e-5
        ):
            out.reason = "replay_failed"
            out.message = "the recording env's reset state differs from the planning env's"
            return out, None
        if not rows[-1]["success"]:
            out.reason = "replay_failed"
            out.message = "open-loop replay of the converted actions ends without success"
            return out, None
        out.ok = True
        out.num_steps = len(rows)
        return out, self._to_tensordict(seed, actions, rows)

    def _to_tensordict(
        self, seed: int, actions: np.ndarray, rows: list[dict[str, Any]]
    ) -> TensorDict:
        n = len(rows)
        last = torch.zeros(n, 1, dtype=torch.bool)
        last[-1] = True
        td = TensorDict(
            {
                "frame": torch.arange(n, dtype=torch.int64),
                "seed": torch.full((n,), seed, dtype=torch.int64),
                "action": torch.as_tensor(actions, dtype=torch.float32),
                "is_init": torch.arange(n)[:, None] == 0,
                "observation": torch.stack(
                    [TensorDict(r["observation"], []) for r in rows]
                ).to_dict(),
                "privileged": torch.stack(
                    [TensorDict(r["privileged"], []) for r in rows]
                ).to_dict(),
                "next": {
                    "reward": torch.tensor([[r["reward"]] for r in rows], dtype=torch.float32),
                    "success": torch.tensor([[r["success"]] for r in rows], dtype=torch.bool),
                    "terminated": last.clone(),
                    "truncated": torch.zeros(n, 1, dtype=torch.bool),
                    "done": last.clone(),
                },
            },
            batch_size=[n],
        )
        td.set("language_instruction", NonTensorStack.from_list([self.instruction] * n))
        return td

    def close(self) -> None:
        """Close the envs."""
        self.joint_env.close()
        if self.target_env is not None:
            self.target_env.close()
        self.recorder.close()
