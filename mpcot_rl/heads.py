"""Action heads: decode a d-dimensional latent into an action chunk (DESIGN.md point 5).

:class:`L1ActionHead` is the paper's head: OpenVLA-OFT's L1 regression head, an MLP-ResNet that
decodes all ``H`` steps of the chunk in one pass (parallel decoding). Its outputs are in the
policy's normalised action units; :class:`mpcot_rl.MPCoTPolicy` maps them back to env units.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["L1ActionHead", "MLPResNetBlock"]


class MLPResNetBlock(nn.Module):
    """Pre-norm residual MLP block ``x + ReLU(W LN(x))`` (OpenVLA-OFT's ``MLPResNetBlock``)."""

    def __init__(self, hidden: int) -> None:
        super().__init__()
        self.ffn = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden), nn.ReLU())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.ffn(x)


class L1ActionHead(TensorDictModuleBase):
    """L1-regression action head: MLP-ResNet from a latent [*, d] to a chunk [*, H, A] in one pass.

    The structure follows OpenVLA-OFT's ``L1RegressionActionHead`` (LayerNorm, linear, ReLU,
    ``num_blocks`` pre-norm residual blocks, LayerNorm, linear), with all ``H x A`` outputs
    produced at once. OpenVLA-OFT reads one LLM hidden state per action token; here the single
    aggregated latent is the input, which is what MPCoT hands the unchanged decoder.

    As a TensorDict module it reads ``"latent"`` [*B, d] and writes the chunk in normalised units
    to ``"chunk_normalized"`` [*B, H, A]; with ``decode_paths=True`` it also reads
    ``("paths", "z")`` [*B, M, d] and writes ``("paths", "chunk_normalized")`` [*B, M, H, A],
    decoding the aggregate and every branch in one batched call. :class:`mpcot_rl.MPCoTPolicy`
    calls :meth:`decode` directly.

    Args:
        dim: latent width ``d``.
        horizon: chunk length ``H`` (8 in simulation, 25 for the absolute-joint interface).
        action_dim: action width ``A`` (7 in simulation, 14 for the bimanual interface).

    Keyword Args:
        hidden: MLP width (defaults to ``dim``, as OpenVLA-OFT uses the LLM width).
        num_blocks: residual blocks (2, as OpenVLA-OFT).
        decode_paths: in :meth:`forward`, also decode ``("paths", "z")``.

    Examples:
        >>> head = L1ActionHead(16, horizon=8, action_dim=7)
        >>> head.decode(torch.randn(2, 16)).shape
        torch.Size([2, 8, 7])
        >>> head.decode(torch.randn(2, 4, 16)).shape  # branch latents [B, M, d]
        torch.Size([2, 4, 8, 7])
    """

    def __init__(
        self,
        dim: int,
        horizon: int = 8,
        action_dim: int = 7,
        *,
        hidden: int | None = None,
        num_blocks: int = 2,
        decode_paths: bool = False,
    ) -> None:
        super().__init__()
        for name, value in (("dim", dim), ("horizon", horizon), ("action_dim", action_dim)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        hidden = dim if hidden is None else hidden
        if hidden < 1 or num_blocks < 0:
            raise ValueError(f"need hidden >= 1 and num_blocks >= 0, got {hidden}, {num_blocks}")
        self.dim, self.horizon, self.action_dim = dim, horizon, action_dim
        self.decode_paths = bool(decode_paths)
        self.input = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.ReLU())
        self.blocks = nn.Sequential(*(MLPResNetBlock(hidden) for _ in range(num_blocks)))
        self.output = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, horizon * action_dim))
        self.in_keys = ["latent", ("paths", "z")] if decode_paths else ["latent"]
        self.out_keys = (
            ["chunk_normalized", ("paths", "chunk_normalized")]
            if decode_paths
            else ["chunk_normalized"]
        )

    def decode(self, latent: torch.Tensor) -> torch.Tensor:
        """Decode latents [*, d] into normalised chunks [*, H, A] (any leading dims)."""
        if latent.shape[-1] != self.dim:
            raise ValueError(
                f"latent must have last dim {self.dim}, got shape {tuple(latent.shape)}"
            )
        x = self.blocks(self.input(latent))  # (*, hidden)
        return self.output(x).unflatten(-1, (self.horizon, self.action_dim))  # (*, H, A)

    def decode_with_paths(
        self, latent: torch.Tensor, paths_z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode the aggregate [*B, d] and the branches [*B, M, d] in one batched call."""
        stacked = torch.cat([latent.unsqueeze(-2), paths_z], dim=-2)  # (*B, 1 + M, d)
        chunks = self.decode(stacked)  # (*B, 1 + M, H, A)
        return chunks[..., 0, :, :], chunks[..., 1:, :, :]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent = tensordict.get("latent")
        if self.decode_paths:
            chunk, paths_chunk = self.decode_with_paths(latent, tensordict.get(("paths", "z")))
            tensordict.set(("paths", "chunk_normalized"), paths_chunk)
        else:
            chunk = self.decode(latent)
        tensordict.set("chunk_normalized", chunk)
        return tensordict
