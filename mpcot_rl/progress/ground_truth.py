"""Ground-truth progress: restore the saved simulator state and execute the candidate."""

from __future__ import annotations

import logging
from typing import Any

import torch
from torch import Tensor

from .base import EvaluatorInputs, PerStateEvaluator

__all__ = ["GroundTruthProgressEvaluator"]

logger = logging.getLogger(__name__)


class GroundTruthProgressEvaluator(PerStateEvaluator):
    """Executes each candidate chunk from the saved simulator state and measures progress.

    For every state, each candidate is run from ``("privileged", "sim_state")`` restored into a
    private :class:`~mpcot_rl.envs.ManiSkillEnv` (``reward_mode="normalized_dense"``, no early
    termination). Progress is 1 if the task's success flag holds after the last executed step,
    otherwise ManiSkill's normalised dense reward there, clipped to [0, 1]. This is the reference
    that other evaluators are validated against (:mod:`mpcot_rl.progress.ranking`); it is a
    rollout, so it is slow (about 120 env steps/s on one CPU core) and needs the simulator.

    Restoring is exact only within the episode the state came from (ManiSkill's state vector
    holds poses and velocities, not scene geometry re-randomised at reconfiguration), so the env
    should be the one the states were recorded from, or created with the same seed; pass it as
    ``env``.

    Keys read: ``("paths", "chunk")`` ``[*B, M, H, A]`` (env action units), ``("privileged",
    "sim_state")`` ``[*B, D]``.

    Args:
        task: registry task name (ignored when ``env`` is given).
        control_mode: the candidates' control mode (``None``: the task's default).
        env: an existing ``ManiSkillEnv`` to use (single env, batch size ``[]``).
        env_kwargs: extra keyword arguments for the ``ManiSkillEnv`` it creates.
    """

    state_keys = (("privileged", "sim_state"),)

    def __init__(
        self,
        task: str | None = None,
        *,
        control_mode: str | None = None,
        env: Any | None = None,
        env_kwargs: dict[str, Any] | None = None,
    ) -> None:
        super().__init__()
        if env is None:
            if task is None:
                raise ValueError("give a task name or an env")
            from mpcot_rl.envs import ManiSkillEnv

            kwargs = {"reward_mode": "normalized_dense", "terminate_on_success": False}
            kwargs.update(env_kwargs or {})
            env = ManiSkillEnv(task, control_mode=control_mode, **kwargs)
        if tuple(env.batch_size) != ():
            raise ValueError("the ground-truth evaluator needs a single (unbatched) env")
        self.env = env

    def execute(self, sim_state: Tensor, chunk: Tensor) -> tuple[float, bool]:
        """Run one ``[H, A]`` chunk from ``sim_state``; return ``(progress, success)``."""
        rewards, successes = self.env.execute_chunk(sim_state, chunk)
        success = bool(successes[-1])
        progress = 1.0 if success else float(rewards[-1].clamp(0.0, 1.0))
        return progress, success

    def score_state(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        cand = inputs[self.candidates_key][0]  # (M, H, A)
        state = inputs[("privileged", "sim_state")][0]  # (D,)
        progress = torch.tensor([self.execute(state, cand[m])[0] for m in range(cand.shape[0])])
        return progress, torch.ones_like(progress, dtype=torch.bool)

    def close(self) -> None:
        """Close the simulator."""
        self.env.close()
