"""Per-path rewards, returns and advantages as a TensorDict module (DESIGN.md point 6)."""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from mpcot_rl import functional as F

__all__ = ["DEFAULT_GAMMA", "PathRewardEstimator"]

logger = logging.getLogger(__name__)

#: Return discount. The paper does not state gamma. Path codes are held fixed over a training
#: sequence, so path m is the same hypothesis at every control step and its return should credit
#: it for staying consistent with the expert over the next few chunks. 0.9 gives an effective
#: horizon of 1 / (1 - 0.9) = 10 control steps = 80 env steps at H = 8, about one PickCube
#: demonstration (78 steps on average, PLATFORM.md), while keeping the current step's reward
#: dominant (weight 1 against 0.9**l for step t + l). ``gamma=0`` trains on immediate rewards.
DEFAULT_GAMMA = 0.9


class PathRewardEstimator(TensorDictModuleBase):
    """Scores every decoded branch and turns the scores into returns and advantages.

    For each state of a ``[*B, T]`` batch of sequences and each path m:

    .. math::
        r_{t,m} &= \\beta_a r^{act}_{t,m} + \\beta_p r^{prog}_{t,m} + \\beta_s r^{end}_{t,m} \\\\
        R_{t,m} &= \\sum_{l \\ge t} \\gamma^{l-t} r_{l,m} \\ \\text{(within the episode)}, \\qquad
        A_{t,m} = R_{t,m} - \\frac{1}{M} \\sum_j R_{t,j}

    with :func:`~mpcot_rl.functional.masked_action_consistency_reward`,
    :func:`~mpcot_rl.functional.standardize_progress` and
    :func:`~mpcot_rl.functional.masked_endpoint_consistency_reward`. Everything written is
    detached. Like TorchRL's value estimators (``GAE``), it writes into the TensorDict it is given
    and returns it; the last batch dimension is time (a batch with no batch dims is one state).

    Keys read (defaults, remappable with :meth:`set_keys`): ``("paths", "chunk")`` candidates
    ``[*B, M, H, A]`` and ``("vla_action", "chunk")`` expert ``[*B, H, A]`` (env units; see
    ``action_transform``), ``"action_is_pad"`` ``[*B, H]`` (optional), ``("paths", "progress")``
    and ``("paths", "progress_valid")`` ``[*B, M]`` (produced by ``progress_evaluator`` when
    missing), ``("next", "done")`` ``[*B, 1]`` (optional). Keys written under ``"paths"``
    (``[*B, M]``): ``reward_act``, ``reward_prog``, ``reward_end``, ``reward``, ``return``,
    ``advantage``.

    Args:
        gamma: return discount; see :data:`DEFAULT_GAMMA` for the choice of 0.9.
        beta_act: weight of action consistency (0 switches it off).
        beta_prog: weight of standardised progress (0 switches it off and skips the evaluator).
        beta_end: weight of endpoint consistency (0 switches it off).
        endpoint_scale: the endpoint scale (0.05).
        cumulative: cumulative-sum targets (relative actions, simulation) or absolute targets
            (``False``: absolute joints, compared in normalised units).
        action_transform: applied to candidates and expert before the consistency rewards, e.g.
            the policy's ``normalizer.normalize`` for the absolute-joint form :math:`\\mathcal{N}`.
        progress_evaluator: a :class:`~mpcot_rl.progress.ProgressEvaluator` called when progress
            is missing from the input; without one, missing progress gives ``reward_prog = 0``.
        action_scale: per-action-dimension factors to physical units (metres per unit of a
            translation dimension, radians per unit of a rotation dimension, 0 for dimensions
            left out), applied to candidates and expert before the action and endpoint rewards;
            e.g. ``(0.1, 0.1, 0.1, 0.0)`` for ManiSkill's ``pd_ee_delta_pos`` (see
            :meth:`mpcot_rl.envs.ActionConvention.physical_scale`). ``None``: the rewards compare
            env action units, every dimension included (the paper's formula read literally).
        gripper_index: the gripper command's dimension; with it, ``beta_grip`` weighs
            :func:`~mpcot_rl.functional.masked_gripper_consistency_reward` (the gripper is then
            scored apart from the translation, in [-1, 0]).
        beta_grip: weight of the gripper reward (used only with ``gripper_index``).

    Examples:
        >>> from tensordict import TensorDict
        >>> B, T, M, H, A = 2, 3, 2, 4, 7
        >>> td = TensorDict({
        ...     "paths": TensorDict({"chunk": torch.randn(B, T, M, H, A)}, [B, T, M]),
        ...     "vla_action": {"chunk": torch.randn(B, T, H, A)},
        ...     "action_is_pad": torch.zeros(B, T, H, dtype=torch.bool),
        ...     "next": {"done": torch.zeros(B, T, 1, dtype=torch.bool)},
        ... }, [B, T])
        >>> td = PathRewardEstimator(beta_prog=0.0)(td)
        >>> td["paths", "advantage"].shape
        torch.Size([2, 3, 2])
        >>> torch.allclose(td["paths", "advantage"].sum(-1), torch.zeros(B, T), atol=1e-5)
        True
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the estimator (see the class docstring); remap with ``set_keys``."""

        candidates: NestedKey = ("paths", "chunk")
        expert: NestedKey = ("vla_action", "chunk")
        pad_mask: NestedKey = "action_is_pad"
        progress: NestedKey = ("paths", "progress")
        progress_valid: NestedKey = ("paths", "progress_valid")
        done: NestedKey = ("next", "done")
        reward_act: NestedKey = ("paths", "reward_act")
        reward_prog: NestedKey = ("paths", "reward_prog")
        reward_end: NestedKey = ("paths", "reward_end")
        reward_grip: NestedKey = ("paths", "reward_grip")
        reward: NestedKey = ("paths", "reward")
        path_return: NestedKey = ("paths", "return")
        advantage: NestedKey = ("paths", "advantage")

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        gamma: float = DEFAULT_GAMMA,
        beta_act: float = 1.0,
        beta_prog: float = 1.0,
        beta_end: float = 1.0,
        endpoint_scale: float = 0.05,
        cumulative: bool = True,
        action_transform: Callable[[torch.Tensor], torch.Tensor] | None = None,
        progress_evaluator: Callable[[TensorDictBase], TensorDictBase] | None = None,
        action_scale: Sequence[float] | None = None,
        gripper_index: int | None = None,
        beta_grip: float = 1.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if endpoint_scale <= 0:
            raise ValueError(f"endpoint_scale must be > 0, got {endpoint_scale}")
        self.gamma = float(gamma)
        self.beta_act = float(beta_act)
        self.beta_prog = float(beta_prog)
        self.beta_end = float(beta_end)
        self.endpoint_scale = float(endpoint_scale)
        self.cumulative = bool(cumulative)
        self.action_transform = action_transform
        self.progress_evaluator = progress_evaluator
        if action_scale is not None:
            action_scale = torch.as_tensor([float(x) for x in action_scale])
            if not bool((action_scale >= 0).all()) or not bool((action_scale > 0).any()):
                raise ValueError(
                    f"action_scale must be >= 0 with at least one positive entry, got "
                    f"{action_scale.tolist()}"
                )
        self.action_scale = action_scale
        self.gripper_index = None if gripper_index is None else int(gripper_index)
        self.beta_grip = float(beta_grip)
        self._warned_no_progress = False
        self.tensor_keys = self._AcceptedKeys()
        self._refresh_keys()

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.candidates, k.expert, k.pad_mask, k.progress, k.progress_valid, k.done]
        self.out_keys = [
            k.reward_act,
            k.reward_prog,
            k.reward_end,
            k.reward_grip,
            k.reward,
            k.path_return,
            k.advantage,
        ]

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Remap tensordict keys (``None`` restores a default), as in TorchRL's losses."""
        for name, value in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{name!r} is not an accepted key; accepted: "
                    f"{sorted(self._AcceptedKeys.__dataclass_fields__)}"
                )
            setattr(
                self.tensor_keys,
                name,
                getattr(self.default_keys(), name) if value is None else value,
            )
        self._refresh_keys()

    def _progress(
        self, td: TensorDictBase, shape: torch.Size
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        k = self.tensor_keys
        if k.progress not in td.keys(True) and self.progress_evaluator is not None:
            self.progress_evaluator(td)
        if k.progress not in td.keys(True):
            if not self._warned_no_progress:
                logger.warning(
                    "no %s in the batch and no progress evaluator: reward_prog is 0", k.progress
                )
                self._warned_no_progress = True
            return None
        progress = td.get(k.progress).reshape(shape)
        valid = td.get(k.progress_valid, None)
        if valid is None:
            valid = torch.isfinite(progress)
        return progress, valid.reshape(shape).bool()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the per-path rewards, returns and advantages into ``tensordict`` and return it."""
        k = self.tensor_keys
        candidates = tensordict.get(k.candidates)  # (*B, M, H, A)
        expert = tensordict.get(k.expert)  # (*B, H, A)
        if candidates.shape[:-3] != expert.shape[:-2] or candidates.shape[-2:] != expert.shape[-2:]:
            raise ValueError(
                f"candidates {tuple(candidates.shape)} and expert {tuple(expert.shape)} do not "
                "match as [*B, M, H, A] and [*B, H, A]"
            )
        pad = tensordict.get(k.pad_mask, None)
        if pad is None:
            pad = torch.zeros(expert.shape[:-1], dtype=torch.bool, device=expert.device)
        if self.action_transform is not None:
            candidates = self.action_transform(candidates)
            expert = self.action_transform(expert)
        candidates = candidates.detach()
        expert = expert.detach()
        path_shape = candidates.shape[:-2]  # (*B, M)
        r_grip = None
        if self.gripper_index is not None:
            g = self.gripper_index
            if not -expert.shape[-1] <= g < expert.shape[-1]:
                raise ValueError(
                    f"gripper_index {g} is outside the action's {expert.shape[-1]} dimensions"
                )
            if self.beta_grip != 0:
                r_grip = F.masked_gripper_consistency_reward(
                    candidates[..., g], expert[..., g], pad
                )
        if self.action_scale is not None:
            scale = self.action_scale.to(device=expert.device, dtype=expert.dtype)
            if scale.numel() != expert.shape[-1]:
                raise ValueError(
                    f"action_scale has {scale.numel()} entries, the actions {expert.shape[-1]}"
                )
            keep = scale > 0
            candidates = candidates[..., keep] * scale[keep]
            expert = expert[..., keep] * scale[keep]

        zeros = torch.zeros(path_shape, dtype=candidates.dtype, device=candidates.device)
        r_act = zeros
        if self.beta_act != 0:
            r_act = F.masked_action_consistency_reward(
                candidates, expert, pad, cumulative=self.cumulative
            )
        r_end = zeros
        if self.beta_end != 0:
            r_end = F.masked_endpoint_consistency_reward(
                candidates, expert, pad, scale=self.endpoint_scale, cumulative=self.cumulative
            )
        r_prog = zeros
        if self.beta_prog != 0:
            prog = self._progress(tensordict, path_shape)
            if prog is not None:
                r_prog = F.standardize_progress(prog[0].to(zeros.dtype), prog[1])
        reward = F.composite_reward(
            r_act,
            r_prog,
            r_end,
            beta_act=self.beta_act,
            beta_prog=self.beta_prog,
            beta_end=self.beta_end,
        )  # (*B, M)
        if r_grip is not None:
            reward = reward + self.beta_grip * r_grip
        else:
            r_grip = zeros

        if reward.ndim >= 2:
            done = tensordict.get(k.done, None)
            if done is not None:
                done = done.reshape(*reward.shape[:-1], -1)  # (*B, 1)
            returns = F.discounted_returns(reward, gamma=self.gamma, done=done)  # (*B, M)
        else:  # a single state: no time dimension
            returns = reward
        advantage = F.path_advantages(returns)

        for key, value in (
            (k.reward_act, r_act),
            (k.reward_prog, r_prog),
            (k.reward_end, r_end),
            (k.reward_grip, r_grip),
            (k.reward, reward),
            (k.path_return, returns),
            (k.advantage, advantage),
        ):
            tensordict.set(key, value)
        return tensordict

    def extra_repr(self) -> str:
        return (
            f"gamma={self.gamma}, betas=({self.beta_act}, {self.beta_prog}, {self.beta_end}), "
            f"endpoint_scale={self.endpoint_scale}, cumulative={self.cumulative}, "
            f"physical_units={self.action_scale is not None}, gripper_index={self.gripper_index}"
        )
