"""Diversity regulariser on the refined path states (eq. 13)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar, Literal

from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor
from torchrl.objectives import LossModule

from mpcot_rl import functional as F

__all__ = ["DiversityLoss"]


class DiversityLoss(LossModule):
    """Mean pairwise RBF similarity of the refined paths, pushing hypotheses apart.

    .. math::
        \\mathcal{L}_{div} = \\frac{1}{M(M-1)} \\sum_{m \\ne j}
        \\exp\\left(-\\frac{\\lVert z_m - z_j \\rVert_2^2}{\\gamma_{div}}\\right),
        \\qquad \\gamma_{div} = d / 4

    Zero (with a zero gradient) for M = 1. Gradients flow into ``("paths", "z")``, i.e. into the
    refiner, codes and backbone that produced it.

    Keys read: ``("paths", "z")`` ``[*B, M, d]``. Output: ``loss_div`` and the detached
    ``path_similarity`` (mean pairwise cosine similarity).

    Args:
        gamma_div: kernel scale; ``None`` (default) uses ``d / 4`` from the input's last dim (the
            paper's); ``"median"`` uses the batch's median pairwise squared path distance
            (:func:`~mpcot_rl.functional.median_pairwise_sq_distance`, detached), which keeps the
            kernel in its sensitive range whatever the latent scale.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"`` over states.

    Examples:
        >>> import torch
        >>> z = torch.randn(5, 2, 16, requires_grad=True)
        >>> td = TensorDict({"paths": TensorDict({"z": z}, [5, 2])}, [5])
        >>> out = DiversityLoss()(td)
        >>> out["loss_div"].backward()
        >>> z.grad.abs().sum() > 0
        tensor(True)
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the loss; remap with ``set_keys``.

        Attributes:
            z: refined path states ``[*B, M, d]``.
        """

        z: NestedKey = ("paths", "z")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    out_keys: ClassVar[list[str]] = ["loss_div", "path_similarity"]

    def __init__(
        self,
        *,
        gamma_div: float | Literal["median"] | None = None,
        reduction: Literal["mean", "sum", "none"] = "mean",
    ) -> None:
        super().__init__()
        if isinstance(gamma_div, str):
            if gamma_div != "median":
                raise ValueError(
                    f"gamma_div must be a number > 0, 'median' or None, got {gamma_div!r}"
                )
        elif gamma_div is not None and not gamma_div > 0:
            raise ValueError(f"gamma_div must be > 0, got {gamma_div}")
        self.gamma_div = gamma_div
        self.reduction = reduction

    @property
    def functional(self) -> bool:
        return False

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.tensor_keys.z]

    def per_state(self, z: Tensor) -> Tensor:
        """Per-state penalty ``[*B]`` for path states ``[*B, M, d]``."""
        if self.gamma_div == "median":
            gamma_div = F.median_pairwise_sq_distance(z)
        elif self.gamma_div is None:
            gamma_div = z.shape[-1] / 4.0
        else:
            gamma_div = self.gamma_div
        return F.diversity_penalty(z, gamma_div=gamma_div)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Compute ``loss_div`` and ``path_similarity``; ``tensordict`` is not modified."""
        z = tensordict.get(self.tensor_keys.z)
        return TensorDict(
            {
                "loss_div": self._reduce_loss(self.per_state(z)),
                "path_similarity": F.path_similarity(z.detach()).mean(),
            },
            batch_size=[],
        )
