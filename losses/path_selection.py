"""Advantage-weighted path selection: the reward objective that trains only the scorer (eq. 12)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule

from mpcot_rl import functional as F

__all__ = ["PathSelectionLoss"]

_MODES = ("expectation", "sample")


class PathSelectionLoss(LossModule):
    """Path-selection loss on detached path states.

    .. math::
        \\mathcal{L}_{RL} = -\\mathbb{E}_{m \\sim p_\\omega}\\left[\\mathrm{sg}(A_m)
        \\log p_\\omega(m)\\right], \\qquad
        p_\\omega = \\mathrm{softmax}(h_\\omega(\\mathrm{sg}(z^{(K)})) / \\tau)

    The logits are recomputed by ``scorer`` on *detached* path states, so this term updates the
    scorer and nothing upstream of it (refiner, backbone, codes). With ``mode="expectation"``
    (default) the expectation over the M paths is exact, with the weights :math:`p(m)` detached
    (the score-function form's gradient is then :math:`-\\sum_m p_m A_m \\nabla \\log p_m`);
    ``mode="sample"`` draws one path per state from :math:`p` (single-sample REINFORCE).

    Keys read: ``("paths", "z")`` ``[*B, M, d]``, ``("paths", "advantage")`` ``[*B, M]``
    (computed by ``estimator`` when missing). Output: ``loss_rl`` and the detached diagnostics
    ``path_entropy`` (nats) and ``path_consistency`` (see
    :func:`~mpcot_rl.functional.path_consistency`).

    Args:
        scorer: ``scorer(z) -> logits`` of shape ``[*B, M]`` (or ``[*B, M, 1]``), e.g.
            ``reasoner.scorer``.
        tau: softmax temperature; use the reasoner's (0.7).
        mode: ``"expectation"`` or ``"sample"``.
        estimator: optional :class:`~mpcot_rl.losses.PathRewardEstimator` run (on a shallow copy)
            when the advantage is missing.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over states (``"none"`` gives ``[*B]``).

    Examples:
        >>> from tensordict import TensorDict
        >>> scorer = torch.nn.Linear(8, 1)
        >>> loss = PathSelectionLoss(scorer)
        >>> td = TensorDict({"paths": TensorDict({
        ...     "z": torch.randn(4, 3, 8), "advantage": torch.randn(4, 3)}, [4, 3])}, [4])
        >>> out = loss(td)
        >>> sorted(out.keys())
        ['loss_rl', 'path_consistency', 'path_entropy']
        >>> out["loss_rl"].backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the loss; remap with ``set_keys``.

        Attributes:
            z: refined path states ``[*B, M, d]``.
            advantage: per-path advantages ``[*B, M]``.
        """

        z: NestedKey = ("paths", "z")
        advantage: NestedKey = ("paths", "advantage")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_rl", "path_entropy", "path_consistency"]

    def __init__(
        self,
        scorer: Callable[[Tensor], Tensor] | nn.Module,
        *,
        tau: float = 0.7,
        mode: Literal["expectation", "sample"] = "expectation",
        estimator: Callable[[TensorDictBase], TensorDictBase] | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        super().__init__()
        if tau <= 0:
            raise ValueError(f"tau must be > 0, got {tau}")
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        self.scorer = scorer
        self.tau = float(tau)
        self.mode = mode
        self.estimator = estimator
        self.reduction = reduction

    @property
    def functional(self) -> bool:
        # The scorer is used in place (it is shared with the policy), not copied into params.
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.z, self.tensor_keys.advantage]

    def logits(self, z: Tensor) -> Tensor:
        """Scorer logits on detached path states: ``[*B, M, d] -> [*B, M]``."""
        s = self.scorer(z.detach())
        if s.shape == (*z.shape[:-1], 1):
            s = s.squeeze(-1)
        if s.shape != z.shape[:-1]:
            raise ValueError(f"scorer returned {tuple(s.shape)} for z {tuple(z.shape)}")
        return s

    def per_state(self, z: Tensor, advantage: Tensor) -> tuple[Tensor, Tensor]:
        """Per-state loss ``[*B]`` and recomputed logits ``[*B, M]``."""
        logits = self.logits(z)  # (*B, M)
        logp = torch.log_softmax(logits / self.tau, dim=-1)  # (*B, M)
        adv = advantage.detach().to(logp.dtype)
        if self.mode == "expectation":
            weights = logp.detach().exp()
            loss = -(weights * adv * logp).sum(-1)
        else:
            idx = torch.distributions.Categorical(logits=logp.detach()).sample().unsqueeze(-1)
            loss = -(adv.gather(-1, idx) * logp.gather(-1, idx)).squeeze(-1)
        return loss, logits

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``loss_rl`` and diagnostics; ``tensordict`` is not modified."""
        k = self.tensor_keys
        advantage = tensordict.get(k.advantage, None)
        if advantage is None:
            if self.estimator is None:
                raise KeyError(f"{k.advantage!r} is missing and no estimator was given")
            work = tensordict.copy()
            self.estimator(work)
            advantage = work.get(k.advantage)
        z = tensordict.get(k.z)
        loss, logits = self.per_state(z, advantage)
        return TensorDict(
            {
                "loss_rl": self._reduce_loss(loss),
                "path_entropy": F.path_entropy(logits.detach(), tau=self.tau).mean(),
                "path_consistency": F.path_consistency(logits.detach(), advantage).mean(),
            },
            batch_size=[],
        )
