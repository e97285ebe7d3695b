"""Multi-path latent reasoning (MPCoT, DESIGN.md points 2-4, 8, 9).

:class:`LatentReasoner` turns the backbone context ``c`` into ``M`` latent hypotheses, refines them
with ``K`` weight-tied residual steps, scores them and aggregates them into the latent that the
unchanged action head decodes:

.. math::

    z_m^{(0)} = c + e_m + \\epsilon_m, \\qquad
    z_m^{(k)} = z_m^{(k-1)} + F_\\theta([\\mathrm{LN}(z_m^{(k-1)}); c]), \\qquad
    p(m) = \\mathrm{softmax}_m(h_\\omega(z_m^{(K)}) / \\tau), \\qquad
    \\bar z = \\sum_m p(m) z_m^{(K)}.

Paths are a batch dimension: one refiner call per step processes all ``M`` paths.
``(K, M) = (0, 1)`` bypasses the module (``latent`` is the context itself).

:class:`AdaptiveBudget` is the optional deployment controller of the paper's Eq. (adaptive budget):
the previous step's path-distribution uncertainty sets the next step's ``(K, M)``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import re
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = [
    "AGGREGATIONS",
    "AdaptiveBudget",
    "LatentReasoner",
    "ParameterOverhead",
    "PathScorer",
    "ReasonerOutput",
    "Refiner",
    "normalized_entropy",
    "parameter_overhead",
]

logger = logging.getLogger(__name__)

AGGREGATIONS = ("soft", "hard", "uniform")
"""Aggregation rules: learned soft weights (the paper's), argmax, uniform average (ablations)."""

CODE_SCALE_MODES = ("absolute", "relative")
"""How ``code_scale`` is read: the paper's absolute ``sigma_e``, or relative to the context RMS."""

CODE_ENTRIES = ("state", "refiner")
"""Where a path's code enters: the initial path state (the paper's), or the refiner's input."""

INFERENCE_CODE_SEED = 7
"""Seed of the generator that supplies the inference codes (paper, Sec. III-B)."""


def _check_budget(depth: int, width: int, max_width: int) -> tuple[int, int]:
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        raise ValueError(f"depth K must be an integer >= 0, got {depth!r}")
    if isinstance(width, bool) or not isinstance(width, int) or not 1 <= width <= max_width:
        raise ValueError(
            f"width M must be an integer in [1, {max_width}] (the code bank size, "
            f"max_width={max_width}), got {width!r}"
        )
    return depth, width


def parse_grid(text: str | Sequence[str]) -> list[tuple[int, int]]:
    """Parses budgets written ``"K,M K,M ..."`` or ``"KxM,KxM,..."`` (or a list of either).

    The one budget grammar of the command line (``--budget``, ``--grid``).

    Examples:
        >>> parse_grid("0x1,5x4"), parse_grid("0,1 5,4"), parse_grid(["3,2"])
        ([(0, 1), (5, 4)], [(0, 1), (5, 4)], [(3, 2)])

    Raises:
        ValueError: for a malformed entry, ``K < 0`` or ``M < 1``.
    """
    joined = text if isinstance(text, str) else " ".join(text)
    if "x" in joined.lower():
        items = [i for i in re.split(r"[,\s]+", joined.lower()) if i]
        pairs = [i.split("x") for i in items]
    else:
        items = joined.split()
        pairs = [i.replace("(", "").replace(")", "").split(",") for i in items]
    grid = []
    for item, parts in zip(items, pairs, strict=True):
        if len(parts) != 2 or not all(p.strip().lstrip("-").isdigit() for p in parts):
            raise ValueError(f"budget {item!r} is not of the form K,M or KxM (e.g. 5,4 or 5x4)")
        k, m = int(parts[0]), int(parts[1])
        if k < 0 or m < 1:
            raise ValueError(f"budget {item!r}: need K >= 0 and M >= 1")
        grid.append((k, m))
    if not grid:
        raise ValueError("the (K, M) grid is empty")
    return grid


def _check_tau(tau: float) -> float:
    if not isinstance(tau, int | float) or not math.isfinite(tau) or tau <= 0:
        raise ValueError(f"tau must be a finite number > 0, got {tau!r}")
    return float(tau)


def _check_aggregation(aggregation: str) -> str:
    if aggregation not in AGGREGATIONS:
        raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    return aggregation


class Refiner(nn.Module):
    """The shared refinement operator ``F_theta([LN(z); c])`` (returns the residual, not ``z + r``).

    A residual-MLP block: LayerNorm on the path state, a linear layer over the concatenation
    ``[LN(z); c]`` expanding to ``expansion * dim``, GELU, dropout and a projection back to ``dim``.
    The first linear layer is stored as two blocks (``in_z`` acting on ``LN(z)``, ``in_c`` on
    ``c``): that is the same affine map as one linear layer on the concatenation, and it lets the
    reasoner project the context once per call instead of once per step and path.

    Args:
        dim: latent width ``d``.
        expansion: hidden width multiplier (4 in the paper).
        dropout: dropout after the activation (0.1 in the paper).

    Examples:
        >>> refiner = Refiner(8)
        >>> z, c = torch.randn(2, 3, 8), torch.randn(2, 1, 8)
        >>> refiner(z, c).shape
        torch.Size([2, 3, 8])
    """

    def __init__(
        self, dim: int, *, expansion: int = 4, dropout: float = 0.1, code_input: bool = False
    ) -> None:
        super().__init__()
        hidden = expansion * dim
        self.norm = nn.LayerNorm(dim)
        self.in_z = nn.Linear(dim, hidden)
        self.in_c = nn.Linear(dim, hidden, bias=False)
        self.act = nn.GELU()
        self.dropout = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, dim)
        # code_input: a third block of the first layer acting on the path code, zero at
        # initialisation, so every path starts as the refinement of the context itself and
        # the code's influence is learned (LatentReasoner(code_entry="refiner")).
        self.in_e: nn.Linear | None = None
        if code_input:
            self.in_e = nn.Linear(dim, hidden, bias=False)
            nn.init.zeros_(self.in_e.weight)

    def project_context(self, c: torch.Tensor) -> torch.Tensor:
        """The context's part of the first layer, ``W_c c`` (hoisted out of the refinement loop)."""
        return self.in_c(c)  # (*, 4d)

    def project_code(self, e: torch.Tensor) -> torch.Tensor:
        """The code's part of the first layer, ``W_e e`` (only with ``code_input=True``)."""
        if self.in_e is None:
            raise RuntimeError("this Refiner has no code input (built with code_input=False)")
        return self.in_e(e)  # (*, M, 4d)

    def step(self, z: torch.Tensor, c_proj: torch.Tensor) -> torch.Tensor:
        """Residual from a pre-projected context (``c_proj`` broadcastable to ``z``'s hidden).

        Dropout draws one mask per state and shares it across the path axis (dim -2 of ``z``
        [*B, M, d]): in training two paths then differ only by their codes and jitter, as at
        inference, where dropout is off. A mask drawn per path would make the paths differ by
        dropout noise that inference never has.
        """
        h = self.act(self.in_z(self.norm(z)) + c_proj)  # (*B, M, 4d)
        return self.out(self._path_shared_dropout(h))  # (*B, M, d)

    def _path_shared_dropout(self, h: torch.Tensor) -> torch.Tensor:
        p = self.dropout.p
        if not self.training or p == 0.0:
            return h
        if h.ndim < 2:
            return self.dropout(h)
        shape = (*h.shape[:-2], 1, h.shape[-1])  # one mask per state, broadcast over M
        keep = torch.empty(shape, dtype=h.dtype, device=h.device).bernoulli_(1.0 - p)
        return h * keep / (1.0 - p)

    def forward(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        """Return ``F([LN(z); c])`` for ``z`` [..., d] and ``c`` broadcastable to ``z``."""
        return self.step(z, self.project_context(c))


class PathScorer(nn.Module):
    """The path scorer ``h_omega``: a two-layer MLP mapping each path state to one logit.

    The input is layer-normalised first (path states are unnormalised residual sums; the norm
    keeps the logit scale independent of how far refinement moved them).

    Args:
        dim: latent width ``d``.
        hidden: hidden width (defaults to ``dim``).

    Examples:
        >>> PathScorer(8)(torch.randn(2, 3, 8)).shape
        torch.Size([2, 3])
    """

    def __init__(self, dim: int, *, hidden: int | None = None) -> None:
        super().__init__()
        hidden = dim if hidden is None else hidden
        self.net = nn.Sequential(
            nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, 1)
        )

    def forward(self, z: torch.Tensor) -> torch.Tensor:
        """Logits [...] for path states [..., d]."""
        return self.net(z).squeeze(-1)


class ReasonerOutput(NamedTuple):
    """Tensors produced by :meth:`LatentReasoner.reason` (``*B`` are the context's batch dims)."""

    code: torch.Tensor  # (*B, M, d)  e_m (zeros on the bypass)
    z: torch.Tensor  # (*B, M, d)     z_m^(K)
    logits: torch.Tensor  # (*B, M)   s_m
    probs: torch.Tensor  # (*B, M)    p(m) = softmax(s / tau)
    weights: torch.Tensor  # (*B, M)  aggregation weights actually used
    latent: torch.Tensor  # (*B, d)   z_bar


class LatentReasoner(TensorDictModuleBase):
    """Multi-path latent reasoner: ``M`` hypotheses, ``K`` weight-tied refinement steps, soft vote.

    Reads ``"context"`` [*B, d] and writes ``"latent"`` [*B, d] and the ``"paths"`` sub-TensorDict
    (batch size [*B, M]): ``("paths", "code")`` and ``("paths", "z")`` [*B, M, d],
    ``("paths", "logits")``, ``("paths", "probs")`` and ``("paths", "weight")`` (the aggregation
    weights used: ``probs`` for "soft", one-hot for "hard", ``1/M`` for "uniform") [*B, M].

    Codes. Training mode: if the input holds ``("paths", "code")`` [*B, M, d] (per-sequence codes
    the training loop drew with :meth:`sample_codes` and broadcast over time) it is used, and its
    width ``M`` overrides the budget's; otherwise one fresh set [M, d] is drawn per call and shared
    by the whole batch. A fresh jitter ``eps ~ N(0, jitter_scale^2)`` is added at every call (every
    control step). Evaluation mode: no jitter, and the codes are :meth:`inference_codes` (the first
    ``M`` rows of a bank drawn from a generator seeded with 7), whatever the input holds.

    Default ``jitter_scale = 0.5 * code_scale`` (0.01): the paper leaves it unstated. Per-step
    jitter should perturb a path without erasing its per-sequence identity, so it is kept below the
    code scale; at half of it two codes stay distinguishable (their expected distance is twice the
    jitter's) while the refiner still sees fresh noise every step.

    Compute dropout (``compute_dropout=True``, training only): each call draws one
    ``K_hat ~ U{1..K}`` (``K_hat = 0`` when ``K = 0``) and ``M_hat ~ U{min(m0, M)..M}`` for the
    whole batch (paths stay one batched call), ``m0 = min_train_width``. By default ``m0 = 2``:
    with a single path the path-average advantage and the diversity term are identically zero,
    so such a call gives the scorer no training signal. ``m0 = 1`` also trains single refined
    paths (behaviour cloning only on those calls), so that ``(K, 1)`` is a budget the head has
    decoded in training rather than one it meets first at deployment. Only the first ``M_hat``
    codes are used. With
    probability ``bypass_prob`` a call is instead the bypass ``(K_hat, M_hat) = (0, 1)``, so that
    the head also learns to decode the unrefined context and the same checkpoint can run at
    ``(0, 1)`` as a direct-decoding baseline (without it the head only ever sees refined latents).

    Code scale. ``code_scale_mode="absolute"`` (the paper's) uses ``e_m = code_scale * u_m``.
    ``"relative"`` scales the codes by each context's RMS, ``e_m = code_scale * rms(c) * u_m``
    (``rms(c) = ||c|| / sqrt(d)``, detached), so ``code_scale`` is the code-to-context norm ratio
    whatever the backbone's output scale: the paper's ``0.02`` on a LayerNorm-ed context moves a
    path by 2 % of the context's norm, too little for the paths to decode different actions.

    Code entry. ``code_entry="state"`` (the paper's) starts path ``m`` at ``z_m^0 = c + e_m``: the
    code is an offset on the context that the refiner must undo or use, and a single path carries
    it for the whole episode. ``"refiner"`` starts every path at ``z_m^0 = c`` and feeds the code
    to each refinement step through a third block of the refiner's first layer,
    ``F([LN(z); c; e_m])``, that is zero at initialisation: the paths are identical until training
    gives the code a use, and how far a code moves a path is learned rather than fixed by
    ``code_scale``. At ``K = 0`` every path is the context (the bypass, whatever ``M``).

    Args:
        dim: latent width ``d`` (the backbone's context width).

    Keyword Args:
        depth: refinement steps ``K`` (training budget; 3 in Table I).
        width: paths ``M`` (training budget; 2 in Table I).
        tau: softmax temperature of the path distribution (0.7).
        code_scale: ``sigma_e`` of the path codes (0.02, never optimised).
        aggregation: "soft" (default), "hard" (argmax path) or "uniform".
        dropout: dropout inside the refiner (0.1).
        jitter_scale: standard deviation of the per-step training jitter (see above).
        max_width: size of the inference code bank, the largest admissible ``M``.
        compute_dropout: draw ``K_hat <= K``, ``M_hat <= M`` per training call.
        expansion: refiner hidden-width multiplier (4).
        scorer_hidden: scorer hidden width (defaults to ``dim``).
        check_inputs: validate the context (width, NaN/inf) on every call.
        code_scale_mode: "absolute" (the paper's) or "relative" (see "Code scale" above).
        bypass_prob: probability that a compute-dropout call is the (0, 1) bypass.
        code_seed: seed of the inference code bank (7, the paper's); other seeds give other,
            equally valid code sets (used to average path diagnostics over code draws).
        min_train_width: smallest ``M_hat`` compute dropout draws (2, or 1: see above).
        code_entry: "state" (the paper's: ``z_m^0 = c + e_m``) or "refiner" (see "Code entry").

    Examples:
        >>> from tensordict import TensorDict
        >>> reasoner = LatentReasoner(16).eval()
        >>> td = TensorDict({"context": torch.randn(2, 16)}, batch_size=[2])
        >>> with reasoner.budget(5, 4):
        ...     out = reasoner(td)
        >>> out["paths"].batch_size, out["latent"].shape
        (torch.Size([2, 4]), torch.Size([2, 16]))
        >>> with reasoner.budget(0, 1):
        ...     bool((reasoner(td)["latent"] == td["context"]).all())
        True
    """

    def __init__(
        self,
        dim: int,
        *,
        depth: int = 3,
        width: int = 2,
        tau: float = 0.7,
        code_scale: float = 0.02,
        aggregation: str = "soft",
        dropout: float = 0.1,
        jitter_scale: float | None = None,
        max_width: int = 16,
        compute_dropout: bool = False,
        expansion: int = 4,
        scorer_hidden: int | None = None,
        check_inputs: bool = True,
        code_scale_mode: str = "absolute",
        bypass_prob: float = 0.0,
        code_seed: int = INFERENCE_CODE_SEED,
        min_train_width: int = 2,
        code_entry: str = "state",
    ) -> None:
        super().__init__()
        if code_entry not in CODE_ENTRIES:
            raise ValueError(f"code_entry must be one of {CODE_ENTRIES}, got {code_entry!r}")
        if code_scale_mode not in CODE_SCALE_MODES:
            raise ValueError(
                f"code_scale_mode must be one of {CODE_SCALE_MODES}, got {code_scale_mode!r}"
            )
        if not 0.0 <= bypass_prob <= 1.0:
            raise ValueError(f"bypass_prob must be in [0, 1], got {bypass_prob!r}")
        if min_train_width not in (1, 2):
            raise ValueError(f"min_train_width must be 1 or 2, got {min_train_width!r}")
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ValueError(f"dim must be an integer >= 1, got {dim!r}")
        if isinstance(max_width, bool) or not isinstance(max_width, int) or max_width < 1:
            raise ValueError(f"max_width must be an integer >= 1, got {max_width!r}")
        if not code_scale >= 0:
            raise ValueError(f"code_scale must be >= 0, got {code_scale!r}")
        jitter_scale = 0.5 * code_scale if jitter_scale is None else jitter_scale
        if not jitter_scale >= 0:
            raise ValueError(f"jitter_scale must be >= 0, got {jitter_scale!r}")
        if not 0 <= dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {dropout!r}")
        self.dim = dim
        self.max_width = max_width
        self.depth, self.width = _check_budget(depth, width, max_width)
        self.tau = _check_tau(tau)
        self.aggregation = _check_aggregation(aggregation)
        self.code_scale = float(code_scale)
        self.jitter_scale = float(jitter_scale)
        self.compute_dropout = bool(compute_dropout)
        self.check_inputs = bool(check_inputs)
        self.code_scale_mode = code_scale_mode
        self.bypass_prob = float(bypass_prob)
        self.min_train_width = int(min_train_width)
        self.code_entry = code_entry
        self.refiner = Refiner(
            dim, expansion=expansion, dropout=dropout, code_input=code_entry == "refiner"
        )
        self.scorer = PathScorer(dim, hidden=scorer_hidden)
        # Inference codes: row m is drawn by the m-th call on a generator seeded with 7, so row m
        # is the same whatever the bank size (prefix-stable in M). Not persistent: it is a pure
        # function of (dim, max_width, code_scale), so checkpoints do not pin the bank size.
        self.code_seed = int(code_seed)
        self.register_buffer(
            "code_bank", self._make_bank(self.code_seed), persistent=False
        )  # (M_max, d)
        # evaluation codes drawn afresh at every call from this generator (set_code_redraw)
        self._redraw_generator: torch.Generator | None = None
        self.in_keys = ["context"]
        self.out_keys = [
            ("paths", "code"),
            ("paths", "z"),
            ("paths", "logits"),
            ("paths", "probs"),
            ("paths", "weight"),
            "latent",
        ]

    # ------------------------------------------------------------------ budget
    def set_budget(self, depth: int, width: int) -> None:
        """Set the refinement depth ``K`` (>= 0) and the number of paths ``M`` in [1, max_width]."""
        self.depth, self.width = _check_budget(depth, width, self.max_width)

    @contextlib.contextmanager
    def budget(self, depth: int, width: int) -> Iterator[LatentReasoner]:
        """Temporarily use ``(K, M) = (depth, width)``; the previous budget is restored on exit."""
        previous = (self.depth, self.width)
        self.set_budget(depth, width)
        try:
            yield self
        finally:
            self.depth, self.width = previous

    def set_tau(self, tau: float) -> None:
        """Set the path-distribution temperature (> 0)."""
        self.tau = _check_tau(tau)

    def set_aggregation(self, aggregation: str) -> None:
        """Switch between "soft", "hard" and "uniform" aggregation."""
        self.aggregation = _check_aggregation(aggregation)

    # ------------------------------------------------------------------- codes
    def _make_bank(self, seed: int) -> torch.Tensor:
        gen = torch.Generator().manual_seed(int(seed))
        bank = torch.stack([torch.randn(self.dim, generator=gen) for _ in range(self.max_width)])
        return bank * self.code_scale

    def set_code_seed(self, seed: int) -> None:
        """Redraw the inference code bank from another seed (7 is the paper's and the default)."""
        bank = self._make_bank(int(seed))
        self.code_bank = bank.to(device=self.code_bank.device, dtype=self.code_bank.dtype)
        self.code_seed = int(seed)

    def set_code_redraw(self, enabled: bool = True) -> None:
        """Evaluation codes redrawn at every call instead of read from the bank.

        In closed loop a call is a chunk, so a path then carries a fresh offset at each query
        (noise) instead of one offset for the whole episode (drift). The draws ``code_scale * u``,
        ``u ~ N(0, I)`` of shape [M, d], are shared by the batch and come from a generator seeded
        with ``code_seed`` (the one set when this is called): a run is reproducible given the
        order of its calls. Training mode is unchanged.

        Examples:
            >>> from tensordict import TensorDict
            >>> reasoner = LatentReasoner(8, depth=2, width=3).eval()
            >>> td = TensorDict({"context": torch.randn(1, 8)}, batch_size=[1])
            >>> reasoner.set_code_redraw()
            >>> a, b = reasoner(td.clone())["paths", "code"], reasoner(td.clone())["paths", "code"]
            >>> bool(torch.allclose(a, b))
            False
        """
        self._redraw_generator = torch.Generator().manual_seed(self.code_seed) if enabled else None

    @property
    def code_redraw(self) -> bool:
        """Whether evaluation codes are redrawn at every call (:meth:`set_code_redraw`)."""
        return self._redraw_generator is not None

    @contextlib.contextmanager
    def code_seed_context(self, seed: int) -> Iterator[LatentReasoner]:
        """Temporarily use the inference codes drawn from ``seed``."""
        previous = self.code_seed
        self.set_code_seed(seed)
        try:
            yield self
        finally:
            self.set_code_seed(previous)

    def inference_codes(self, width: int) -> torch.Tensor:
        """The first ``width`` inference codes [M, d] (``code_scale``, seed 7, prefix-stable)."""
        _check_budget(0, width, self.max_width)
        return self.code_bank[:width]

    def sample_codes(
        self,
        batch_shape: Sequence[int] | torch.Size = (),
        width: int | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> torch.Tensor:
        """Draw training codes ``e = code_scale * u``, ``u ~ N(0, I)``, shape [*batch_shape, M, d].

        Draw one set per training sequence (``batch_shape=(B, 1)``) and expand it over the time
        dimension so that the codes stay fixed across the sequence's control steps.
        """
        width = self.width if width is None else width
        _check_budget(0, width, self.max_width)
        bank = self.code_bank
        # drawn where the generator lives (a CPU generator on a GPU reasoner), then moved
        device = bank.device if generator is None else generator.device
        u = torch.randn((*batch_shape, width, self.dim), generator=generator, device=device)
        return u.to(device=bank.device, dtype=bank.dtype) * self.code_scale

    # ------------------------------------------------------------------- maths
    def _check_context(self, context: torch.Tensor) -> None:
        if context.ndim < 1 or context.shape[-1] != self.dim:
            raise ValueError(
                f"context must have shape [*B, {self.dim}] (last dim = reasoner dim {self.dim}), "
                f"got {tuple(context.shape)}"
            )
        if not torch.isfinite(context).all():
            raise ValueError("context contains NaN or inf values; expected finite values")

    def _effective_budget(self) -> tuple[int, int]:
        depth, width = self.depth, self.width
        if self.training and self.compute_dropout:
            if self.bypass_prob > 0 and float(torch.rand(())) < self.bypass_prob:
                return 0, 1
            if depth > 0:
                depth = int(torch.randint(1, depth + 1, ()).item())
            low = min(self.min_train_width, width)
            width = int(torch.randint(low, width + 1, ()).item())
        return depth, width

    def aggregation_weights(self, logits: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Return ``(probs, weights)`` for logits [*B, M] under the current aggregation rule."""
        probs = torch.softmax(logits / self.tau, dim=-1)  # (*B, M)
        if self.aggregation == "soft":
            weights = probs
        elif self.aggregation == "hard":
            index = logits.argmax(dim=-1, keepdim=True)  # (*B, 1)
            weights = torch.zeros_like(probs).scatter_(-1, index, 1.0)
        else:  # uniform
            weights = torch.full_like(probs, 1.0 / probs.shape[-1])
        return probs, weights

    def reason(self, context: torch.Tensor, *, codes: torch.Tensor | None = None) -> ReasonerOutput:
        """Run MPCoT on a context tensor [*B, d] (the tensor-level core of :meth:`forward`).

        Args:
            context: backbone context ``c`` [*B, d].
            codes: training codes [*B, M, d] or [M, d] (used in training mode only; drawn when
                omitted). Evaluation mode always uses :meth:`inference_codes`.
        """
        if self.check_inputs:
            self._check_context(context)
        batch_shape = context.shape[:-1]
        depth, width = self._effective_budget()
        if self.training and codes is not None:
            if codes.ndim < 2 or codes.shape[-1] != self.dim:
                raise ValueError(
                    f"codes must have shape [*B, M, {self.dim}], got {tuple(codes.shape)}"
                )
            if self.compute_dropout:
                width = min(width, codes.shape[-2])
                codes = codes[..., :width, :]
            else:
                width = codes.shape[-2]
            _check_budget(depth, width, self.max_width)

        if depth == 0 and width == 1:
            # (K, M) = (0, 1): bypass. The latent is the context itself, bit for bit.
            z = context.unsqueeze(-2)  # (*B, 1, d)
            ones = context.new_ones((*batch_shape, 1))
            return ReasonerOutput(
                code=torch.zeros_like(z),
                z=z,
                logits=context.new_zeros((*batch_shape, 1)),
                probs=ones,
                weights=ones,
                latent=context,
            )

        if self.training:
            if codes is None:
                codes = self.sample_codes((), width)  # (M, d), one set per call
            codes = codes.to(context.dtype).expand(*batch_shape, width, self.dim)
        elif self._redraw_generator is not None:  # (M, d), fresh per call
            codes = self.sample_codes((), width, generator=self._redraw_generator)
            codes = codes.to(context.dtype).expand(*batch_shape, width, self.dim)
        else:
            codes = self.inference_codes(width).to(context.dtype)
            codes = codes.expand(*batch_shape, width, self.dim)  # (*B, M, d)

        c = context.unsqueeze(-2)  # (*B, 1, d)
        if self.code_scale_mode == "relative":
            rms = c.detach().pow(2).mean(-1, keepdim=True).sqrt()  # (*B, 1, 1)
            codes = codes * rms
        # (*B, M, d): "refiner" starts every path at c, "state" offsets each by its code
        z = c.expand(*batch_shape, width, self.dim) if self.code_entry == "refiner" else c + codes
        if self.training and self.jitter_scale > 0:
            z = z + self.jitter_scale * torch.randn_like(z)
        if depth > 0:
            c_proj = self.refiner.project_context(c)  # (*B, 1, 4d), once per call
            if self.code_entry == "refiner":
                c_proj = c_proj + self.refiner.project_code(codes)  # (*B, M, 4d)
            for _ in range(depth):  # K weight-tied steps; all M paths in one call
                z = z + self.refiner.step(z, c_proj)  # (*B, M, d)
        logits = self.scorer(z)  # (*B, M)
        probs, weights = self.aggregation_weights(logits)
        if self.aggregation == "hard":
            index = logits.argmax(dim=-1)[..., None, None].expand(*batch_shape, 1, self.dim)
            latent = z.gather(-2, index).squeeze(-2)  # (*B, d)
        else:
            latent = (weights.unsqueeze(-1) * z).sum(dim=-2)  # (*B, d)
        return ReasonerOutput(codes, z, logits, probs, weights, latent)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Read ``"context"`` (and, in training, ``("paths", "code")``); write paths and latent."""
        context = tensordict.get("context")
        codes = tensordict.get(("paths", "code"), None) if self.training else None
        out = self.reason(context, codes=codes)
        batch_shape = context.shape[:-1]
        paths = TensorDict(
            {
                "code": out.code,
                "z": out.z,
                "logits": out.logits,
                "probs": out.probs,
                "weight": out.weights,
            },
            batch_size=(*batch_shape, out.z.shape[-2]),
            device=context.device,
        )
        # Replace the whole sub-TensorDict: its width may differ from the input's (budget change,
        # compute dropout), and stale per-path entries of another width must not survive.
        tensordict.set("paths", paths)
        tensordict.set("latent", out.latent)
        return tensordict

    def extra_repr(self) -> str:
        return (
            f"dim={self.dim}, depth={self.depth}, width={self.width}, tau={self.tau}, "
            f"aggregation={self.aggregation!r}, max_width={self.max_width}, "
            f"code_scale={self.code_scale} ({self.code_scale_mode}), code_entry={self.code_entry}"
        )


def normalized_entropy(probs: torch.Tensor) -> torch.Tensor:
    """Entropy of path distributions [..., M] divided by ``log M``: in [0, 1] (0 when M = 1).

    Examples:
        >>> normalized_entropy(torch.tensor([0.25, 0.25, 0.25, 0.25])).item()
        1.0
    """
    from mpcot_rl.functional import categorical_entropy

    width = probs.shape[-1]
    if width <= 1:
        return probs.new_zeros(probs.shape[:-1])
    return (categorical_entropy(probs=probs) / math.log(width)).clamp(0.0, 1.0)


class AdaptiveBudget:
    """Optional uncertainty-driven compute allocation (DESIGN.md point 8, the paper's Eq. 17).

    ``K_t = min(K_max, K_min + floor(beta_K u_{t-1}))`` and
    ``M_t = min(M_max, M_min + floor(beta_M u_{t-1}))``, where ``u_{t-1}`` is the normalised
    entropy (:func:`normalized_entropy`, in [0, 1]) of the previous step's path distribution
    ``("paths", "probs")``. At ``t = 0`` (after :meth:`reset`, once per episode) the default
    budget is used. In a batch the budget is shared (paths are one batched call), so the most
    uncertain sample sets it (``u`` is the maximum over the batch).

    Keyword Args:
        default: ``(K, M)`` at t = 0 (the paper's main inference budget, (5, 4)).
        k_min, k_max, m_min, m_max: budget bounds (the paper's largest test budget is (7, 6)).
        beta_k, beta_m: gains (4 and 3 in Table I).

    Examples:
        >>> controller = AdaptiveBudget(k_min=1, k_max=7, m_min=1, m_max=6)
        >>> controller.next_budget()
        (5, 4)
        >>> controller.observe(torch.tensor([0.5, 0.5]))  # u = 1
        >>> controller.next_budget()
        (5, 4)
        >>> controller.observe(torch.tensor([1.0, 0.0]))  # u = 0
        >>> controller.next_budget()
        (1, 1)
        >>> controller.reset(); controller.next_budget()
        (5, 4)
    """

    def __init__(
        self,
        *,
        default: tuple[int, int] = (5, 4),
        k_min: int = 1,
        k_max: int = 7,
        m_min: int = 1,
        m_max: int = 6,
        beta_k: float = 4.0,
        beta_m: float = 3.0,
    ) -> None:
        if not 0 <= k_min <= k_max:
            raise ValueError(f"need 0 <= k_min <= k_max, got k_min={k_min}, k_max={k_max}")
        if not 1 <= m_min <= m_max:
            raise ValueError(f"need 1 <= m_min <= m_max, got m_min={m_min}, m_max={m_max}")
        if beta_k < 0 or beta_m < 0:
            raise ValueError(f"beta_k and beta_m must be >= 0, got {beta_k}, {beta_m}")
        _check_budget(default[0], default[1], max(m_max, default[1]))
        self.default = (int(default[0]), int(default[1]))
        self.k_min, self.k_max, self.m_min, self.m_max = k_min, k_max, m_min, m_max
        self.beta_k, self.beta_m = float(beta_k), float(beta_m)
        self.uncertainty: float | None = None

    def reset(self) -> None:
        """Forget the previous step (call at every episode start)."""
        self.uncertainty = None

    def observe(self, probs: torch.Tensor) -> None:
        """Record the path distribution(s) [..., M] of the step just taken."""
        u = normalized_entropy(probs.detach().float())
        self.uncertainty = float(u.max()) if u.numel() else 0.0

    def budget_for(self, uncertainty: float) -> tuple[int, int]:
        """``(K_t, M_t)`` for an uncertainty ``u`` in [0, 1]."""
        if not 0.0 <= uncertainty <= 1.0:
            raise ValueError(f"uncertainty must be in [0, 1], got {uncertainty!r}")
        depth = min(self.k_max, self.k_min + math.floor(self.beta_k * uncertainty))
        width = min(self.m_max, self.m_min + math.floor(self.beta_m * uncertainty))
        return depth, width

    def next_budget(self) -> tuple[int, int]:
        """The budget for the coming step: the default at t = 0, else from the last ``u``."""
        if self.uncertainty is None:
            return self.default
        return self.budget_for(self.uncertainty)


@dataclass(frozen=True)
class ParameterOverhead:
    """Extra parameters of the reasoning module relative to the backbone."""

    extra: int
    backbone: int

    @property
    def percent(self) -> float:
        """``100 * extra / backbone`` (inf for an empty backbone)."""
        return 100.0 * self.extra / self.backbone if self.backbone else math.inf

    def __str__(self) -> str:
        return (
            f"{self.extra:,} extra parameters = {self.percent:.2f}% of the backbone's "
            f"{self.backbone:,}"
        )


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())  # tied weights are counted once


def parameter_overhead(reasoner: nn.Module, backbone: nn.Module) -> ParameterOverhead:
    """Count the reasoner's parameters (refiner + scorer) relative to the backbone's.

    Examples:
        >>> overhead = parameter_overhead(LatentReasoner(8), nn.Linear(8, 8))
        >>> overhead.extra > 0, overhead.backbone
        (True, 72)
    """
    return ParameterOverhead(extra=_count(reasoner), backbone=_count(backbone))
