"""Action heads: decode a d-dimensional latent into an action chunk (DESIGN.md point 5).

:class:`L1ActionHead` is the paper's head: OpenVLA-OFT's L1 regression head, an MLP-ResNet that
decodes all ``H`` steps of the chunk in one pass (parallel decoding). :class:`FlowActionHead` is
the generative option: a conditional flow-matching head (rectified flow, Euler integration) that
can fit multimodal demonstrations where regression averages the modes; at inference it decodes
the aggregate and every branch from the *same fixed noise*, so candidates are deterministic and
differ only by their latents. Outputs are in the policy's normalised action units;
:class:`mpcot_rl.MPCoTPolicy` maps them back to env units. ``HEADS`` names the heads a
:class:`~mpcot_rl.PolicyConfig` can ask for (``head="l1" | "flow"``).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

if TYPE_CHECKING:  # pragma: no cover
    from mpcot_rl.policy import PolicyConfig

__all__ = ["HEADS", "FlowActionHead", "L1ActionHead", "MLPResNetBlock", "build_head"]


def _check_sizes(
    dim: int, horizon: int, action_dim: int, hidden: int | None, num_blocks: int, **more: int
) -> int:
    """Validate a head's sizes (positive integers); returns the MLP width (``dim`` if None)."""
    for name, value in (
        ("dim", dim),
        ("horizon", horizon),
        ("action_dim", action_dim),
        *more.items(),
    ):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    hidden = dim if hidden is None else hidden
    if hidden < 1 or num_blocks < 0:
        raise ValueError(f"need hidden >= 1 and num_blocks >= 0, got {hidden}, {num_blocks}")
    return hidden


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
        hidden = _check_sizes(dim, horizon, action_dim, hidden, num_blocks)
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


FLOW_NOISE_SEED = 11
"""Seed of the generator that draws the flow head's fixed inference noise."""


class FlowActionHead(TensorDictModuleBase):
    """Conditional flow-matching head: a velocity MLP-ResNet integrated from noise to a chunk.

    Rectified flow (Lipman et al. 2023; Liu et al. 2023, as in pi0's action expert): with noise
    ``e ~ N(0, I)`` [H, A], a target chunk ``a`` in normalised units and ``t ~ U(0, 1)``, the point
    ``x_t = (1 - t) e + t a`` moves with velocity ``a - e``; the network ``v(x_t, t, z)`` is
    trained to predict it (:meth:`flow_loss`, mean squared error) and decoding integrates
    ``dx/dt = v`` from ``x_0 = e`` to ``t = 1`` in ``steps`` Euler steps. The latent ``z`` and
    the flattened ``x_t`` enter the first layer together with a sinusoidal embedding of ``t``.

    Noise: in training mode each call draws fresh noise per state, shared across the path axis
    when the policy decodes the aggregate and the branches together; in evaluation mode every
    state uses one fixed draw (generator seeded with ``FLOW_NOISE_SEED``), so a checkpoint is a
    deterministic map, as with the L1 head, and the M branches of a state differ only by their
    latents (DESIGN.md point 5).

    Args:
        dim: latent width ``d``.
        horizon: chunk length ``H``.
        action_dim: action width ``A``.

    Keyword Args:
        hidden: MLP width (defaults to ``dim``).
        num_blocks: residual blocks.
        steps: Euler steps when decoding (>= 1).
        time_dim: width of the sinusoidal time embedding (even).

    Examples:
        >>> head = FlowActionHead(16, horizon=4, action_dim=3, steps=5).eval()
        >>> head.decode(torch.randn(2, 16)).shape
        torch.Size([2, 4, 3])
        >>> z = torch.randn(2, 16)
        >>> bool(torch.equal(head.decode(z), head.decode(z)))  # fixed noise at inference
        True
        >>> head.flow_loss(torch.randn(2, 16), torch.randn(2, 4, 3)).shape  # per state
        torch.Size([2])
    """

    generative = True
    """Trained by :meth:`flow_loss`, not by a loss on the decoded chunk."""

    def __init__(
        self,
        dim: int,
        horizon: int = 8,
        action_dim: int = 7,
        *,
        hidden: int | None = None,
        num_blocks: int = 2,
        steps: int = 10,
        time_dim: int = 32,
    ) -> None:
        super().__init__()
        hidden = _check_sizes(dim, horizon, action_dim, hidden, num_blocks, steps=steps)
        if time_dim < 2 or time_dim % 2:
            raise ValueError(f"time_dim must be an even integer >= 2, got {time_dim!r}")
        self.dim, self.horizon, self.action_dim = dim, horizon, action_dim
        self.steps, self.time_dim = steps, time_dim
        flat = horizon * action_dim
        self.latent_norm = nn.LayerNorm(dim)
        self.input = nn.Sequential(nn.Linear(dim + flat + time_dim, hidden), nn.ReLU())
        self.blocks = nn.Sequential(*(MLPResNetBlock(hidden) for _ in range(num_blocks)))
        self.output = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, flat))
        gen = torch.Generator().manual_seed(FLOW_NOISE_SEED)
        self.register_buffer(
            "fixed_noise", torch.randn(horizon, action_dim, generator=gen), persistent=False
        )
        self.in_keys = ["latent"]
        self.out_keys = ["chunk_normalized"]

    # ------------------------------------------------------------------------- pieces
    def _time_embedding(self, t: torch.Tensor) -> torch.Tensor:
        half = self.time_dim // 2
        freqs = torch.exp(
            -math.log(1000.0) * torch.arange(half, device=t.device, dtype=t.dtype) / half
        )
        angles = t.unsqueeze(-1) * 1000.0 * freqs  # (*, half)
        return torch.cat([angles.sin(), angles.cos()], dim=-1)

    def velocity(self, x: torch.Tensor, t: torch.Tensor, latent: torch.Tensor) -> torch.Tensor:
        """``v(x_t, t, z)``: x [*, H, A], t [*] in [0, 1], latent [*, d] -> [*, H, A]."""
        if latent.shape[-1] != self.dim:
            raise ValueError(
                f"latent must have last dim {self.dim}, got shape {tuple(latent.shape)}"
            )
        shape = torch.broadcast_shapes(x.shape[:-2], t.shape, latent.shape[:-1])
        h = torch.cat(
            [
                self.latent_norm(latent).expand(*shape, self.dim),
                x.flatten(-2).expand(*shape, self.horizon * self.action_dim),
                self._time_embedding(t).expand(*shape, self.time_dim),
            ],
            dim=-1,
        )
        out = self.output(self.blocks(self.input(h)))
        return out.unflatten(-1, (self.horizon, self.action_dim))

    def sample_noise(self, batch_shape: torch.Size | tuple[int, ...]) -> torch.Tensor:
        """Initial noise [*batch_shape, H, A]: fresh in training mode, the fixed draw otherwise."""
        if self.training:
            return torch.randn(
                *batch_shape, self.horizon, self.action_dim, device=self.fixed_noise.device
            )
        return self.fixed_noise.expand(*batch_shape, self.horizon, self.action_dim)

    # ------------------------------------------------------------------------- decoding
    def decode(self, latent: torch.Tensor, noise: torch.Tensor | None = None) -> torch.Tensor:
        """Integrate from ``noise`` (broadcastable to [*, H, A]; default :meth:`sample_noise`)
        to a normalised chunk [*, H, A], for latents [*, d] with any leading dims (the latent's
        width is checked by :meth:`velocity`)."""
        x = self.sample_noise(latent.shape[:-1]) if noise is None else noise
        x = x.expand(*latent.shape[:-1], self.horizon, self.action_dim)
        dt = 1.0 / self.steps
        for i in range(self.steps):
            t = torch.full(latent.shape[:-1], i * dt, device=latent.device, dtype=latent.dtype)
            x = x + dt * self.velocity(x, t, latent)
        return x

    def decode_with_paths(
        self, latent: torch.Tensor, paths_z: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Decode the aggregate [*B, d] and the branches [*B, M, d] from the same noise."""
        noise = self.sample_noise(latent.shape[:-1]).unsqueeze(-3)  # (*B, 1, H, A)
        stacked = torch.cat([latent.unsqueeze(-2), paths_z], dim=-2)  # (*B, 1 + M, d)
        chunks = self.decode(stacked, noise)
        return chunks[..., 0, :, :], chunks[..., 1:, :, :]

    # ------------------------------------------------------------------------- training
    def flow_loss(
        self,
        latent: torch.Tensor,
        target: torch.Tensor,
        valid: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Flow-matching loss per latent: ``mean ||v(x_t, t, z) - (a - e)||^2`` over valid steps.

        Args:
            latent: [*L, d]; the leading dims broadcast with the target's.
            target: normalised chunks [*T, H, A]. Noise and ``t`` are drawn once per *target*
                (``[*T]``), so latents that share a target (the M branches of a state, given a
                target [*B, 1, H, A]) are scored on the same noisy point.
            valid: [*T, H] boolean mask of real (not padded) steps, or None.

        Returns:
            The loss per broadcast leading index [*].
        """
        target = target.detach()
        noise = torch.randn_like(target)
        t = torch.rand(target.shape[:-2], device=target.device, dtype=target.dtype)
        x_t = (1.0 - t)[..., None, None] * noise + t[..., None, None] * target
        err = (self.velocity(x_t, t, latent) - (target - noise)).pow(2).mean(-1)  # (*, H)
        if valid is None:
            return err.mean(-1)
        v = valid.to(err.dtype).expand_as(err)
        return (err * v).sum(-1) / v.sum(-1).clamp_min(1.0)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict.set("chunk_normalized", self.decode(tensordict.get("latent")))
        return tensordict

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, horizon={self.horizon}, action_dim={self.action_dim}, "
            f"steps={self.steps}"
        )


HEADS: dict[str, type[nn.Module]] = {"l1": L1ActionHead, "flow": FlowActionHead}
"""Action heads by the name :class:`~mpcot_rl.PolicyConfig` uses (``head=``)."""


def build_head(config: PolicyConfig) -> nn.Module:
    """The action head a :class:`~mpcot_rl.PolicyConfig` describes.

    Examples:
        >>> from mpcot_rl import PolicyConfig
        >>> type(build_head(PolicyConfig(state_dim=3, dim=8, head="flow"))).__name__
        'FlowActionHead'
    """
    if config.head not in HEADS:
        raise ValueError(f"head must be one of {sorted(HEADS)}, got {config.head!r}")
    kwargs = {"hidden": config.head_hidden, "num_blocks": config.head_blocks}
    if config.head == "flow":
        kwargs["steps"] = config.flow_steps
    return HEADS[config.head](config.dim, config.horizon, config.action_dim, **kwargs)
