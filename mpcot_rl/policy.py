"""The MPCoT policy: backbone -> latent reasoner -> action head as one TensorDict module.

:class:`MPCoTPolicy` reads TorchRL's VLA keys and writes ``("vla_action", "chunk")`` [*B, H, A]
in env action units, so it runs under TorchRL's ``MultiStepActorWrapper`` (predict H, execute H)
and in TorchRL collectors. In training mode (or with ``decode_paths=True``) the same head also
decodes every branch into ``("paths", "chunk")`` [*B, M, H, A] for the path rewards. The head works
in normalised action units; :class:`ActionNormalizer` (saved with the checkpoint) maps them back.

:class:`PolicyConfig` describes the architecture; :meth:`MPCoTPolicy.save_pretrained` writes it
as ``config.json`` (with the normalisation statistics) next to ``model.safetensors``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_model, save_model
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from mpcot_rl.backbones import HISTORY_KEY, STATE_KEY, backbone_entry, backbone_names
from mpcot_rl.data import state_reference
from mpcot_rl.heads import HEADS, build_head
from mpcot_rl.reasoning import (
    AGGREGATIONS,
    CODE_ENTRIES,
    CODE_SCALE_MODES,
    AdaptiveBudget,
    LatentReasoner,
    ParameterOverhead,
    parameter_overhead,
)

__all__ = [
    "BACKBONES",
    "CHECKPOINT_FORMAT",
    "CHUNK_SELECTIONS",
    "NODE_FIELDS",
    "NORMALIZATIONS",
    "NOT_IN_NODES",
    "REASONER_FIELDS",
    "ActionNormalizer",
    "AdaptiveBudgetPolicy",
    "MPCoTPolicy",
    "ObservationNeeds",
    "PolicyConfig",
    "build_policy_from_config",
    "load_policy",
    "policy_config_kwargs",
]

logger = logging.getLogger(__name__)

BACKBONES = backbone_names()
"""The built-in backbones (:func:`mpcot_rl.backbones.register_backbone` adds more)."""
NORMALIZATIONS = ("min_max", "mean_std")
CHUNK_SELECTIONS = ("aggregate", "coherent")
"""How an evaluation-mode policy picks the chunk it emits (:meth:`MPCoTPolicy.set_chunk_selection`):
``"aggregate"`` decodes the reasoner's aggregate latent; ``"coherent"`` decodes every path and
keeps to the path whose chunk continues the one just executed."""
CHECKPOINT_FORMAT = "mpcot-rl/policy"
CHECKPOINT_VERSION = 1
CONFIG_FILE = "config.json"
WEIGHTS_FILE = "model.safetensors"


# ------------------------------------------------------------------------------ normalisation
class ActionNormalizer(nn.Module):
    """Per-dimension affine action normalisation ``x = (a - loc) / scale`` and its inverse.

    ``mode="min_max"`` (default) maps the demonstrations' per-dimension range onto [-1, 1]
    (``loc`` = mid-range, ``scale`` = half-range). It is the default because the regression
    targets stay bounded whatever the action units, and a +-1 gripper command keeps exactly the
    values +-1 (its range is [-1, 1]), so the L1 loss weighs it like any other dimension.
    ``mode="mean_std"`` standardises instead. A dimension with no spread (scale below ``eps``)
    gets scale 1, so it is only shifted.

    Keyword Args:
        loc: per-dimension offset [A] (zeros: identity).
        scale: per-dimension scale [A] (ones: identity).
        mode: how ``loc``/``scale`` were obtained (recorded in the checkpoint).

    Examples:
        >>> actions = torch.tensor([[0.0, -1.0], [2.0, 1.0]])
        >>> norm = ActionNormalizer.fit(actions)
        >>> norm.normalize(actions)
        tensor([[-1., -1.],
                [ 1.,  1.]])
        >>> torch.allclose(norm.denormalize(norm.normalize(actions)), actions)
        True
    """

    def __init__(
        self,
        action_dim: int,
        *,
        loc: torch.Tensor | Sequence[float] | None = None,
        scale: torch.Tensor | Sequence[float] | None = None,
        mode: str = "min_max",
    ) -> None:
        super().__init__()
        if mode not in NORMALIZATIONS:
            raise ValueError(f"normalization mode must be one of {NORMALIZATIONS}, got {mode!r}")
        loc_t = torch.zeros(action_dim) if loc is None else torch.as_tensor(loc).float()
        scale_t = torch.ones(action_dim) if scale is None else torch.as_tensor(scale).float()
        if loc_t.shape != (action_dim,) or scale_t.shape != (action_dim,):
            raise ValueError(
                f"loc and scale must have shape [{action_dim}], got {tuple(loc_t.shape)} and "
                f"{tuple(scale_t.shape)}"
            )
        if not (torch.isfinite(loc_t).all() and torch.isfinite(scale_t).all()):
            raise ValueError("loc and scale must be finite")
        if (scale_t <= 0).any():
            raise ValueError(f"scale must be > 0, got {scale_t.tolist()}")
        self.action_dim, self.mode = action_dim, mode
        self.register_buffer("loc", loc_t.clone())
        self.register_buffer("scale", scale_t.clone())

    @classmethod
    def from_statistics(
        cls, stats: Mapping[str, Sequence[float]], *, mode: str = "min_max", eps: float = 1e-6
    ) -> ActionNormalizer:
        """Build from per-dimension statistics ``{"min", "max"}`` or ``{"mean", "std"}``."""
        if mode == "min_max":
            low = torch.as_tensor(stats["min"], dtype=torch.float64)
            high = torch.as_tensor(stats["max"], dtype=torch.float64)
            loc, scale = (high + low) / 2, (high - low) / 2
        elif mode == "mean_std":
            loc = torch.as_tensor(stats["mean"], dtype=torch.float64)
            scale = torch.as_tensor(stats["std"], dtype=torch.float64)
        else:
            raise ValueError(f"normalization mode must be one of {NORMALIZATIONS}, got {mode!r}")
        scale = torch.where(scale > eps, scale, torch.ones_like(scale))
        return cls(loc.numel(), loc=loc.float(), scale=scale.float(), mode=mode)

    @classmethod
    def fit(cls, actions: torch.Tensor, *, mode: str = "min_max") -> ActionNormalizer:
        """Fit to actions [..., A] (all leading dims are samples)."""
        flat = actions.detach().double().reshape(-1, actions.shape[-1])
        stats = {
            "min": flat.min(0).values,
            "max": flat.max(0).values,
            "mean": flat.mean(0),
            "std": flat.std(0, unbiased=False),
        }
        return cls.from_statistics(stats, mode=mode)

    def normalize(self, actions: torch.Tensor) -> torch.Tensor:
        """Env units [..., A] -> normalised units."""
        return (actions - self.loc) / self.scale

    def denormalize(self, normalized: torch.Tensor) -> torch.Tensor:
        """Normalised units [..., A] -> env units."""
        return normalized * self.scale + self.loc

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (mode, loc, scale)."""
        return {"mode": self.mode, "loc": self.loc.tolist(), "scale": self.scale.tolist()}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ActionNormalizer:
        """Inverse of :meth:`to_dict`."""
        loc = torch.tensor(data["loc"], dtype=torch.float32)
        return cls(loc.numel(), loc=loc, scale=data["scale"], mode=data.get("mode", "min_max"))

    def extra_repr(self) -> str:
        return f"action_dim={self.action_dim}, mode={self.mode!r}"


# ------------------------------------------------------------------------------------- config
def _positive_int(name: str, value: Any, *, minimum: int = 1) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name} must be an integer >= {minimum}, got {value!r}")


@dataclass
class PolicyConfig:
    """Architecture of an :class:`MPCoTPolicy` (everything its weights depend on, plus budgets).

    Validated in ``__post_init__``: a bad value raises ``ValueError`` quoting it.

    Examples:
        >>> PolicyConfig(backbone="state", state_dim=10, dim=64).dim
        64
        >>> PolicyConfig(backbone="cnn")
        Traceback (most recent call last):
        ...
        ValueError: backbone must be one of ('state', 'vision_language', 'vlm'), got 'cnn'
    """

    # --- backbone
    backbone: str = "state"
    """"state" (MLP over the state vector), "vision_language" (CNN per camera), "vlm"."""
    state_dim: int = 0
    """State / proprioception width S (>= 1 for "state"; 0 = no proprioception otherwise)."""
    backbone_hidden: int = 256
    """Hidden width of the state MLP / the vision-language fusion MLP."""
    backbone_layers: int = 2
    """Hidden layers of the state MLP."""
    use_instruction: bool = True
    """Condition the state backbone on the instruction."""
    state_features: str | None = None
    """Task-relative feature set of the state backbone (:mod:`mpcot_rl.features`; None: raw)."""
    state_history: bool = False
    """State backbone also sees the change since the previous env step (needs CatFrames(N=2))."""
    input_noise: float = 0.0
    """Training-time Gaussian noise std on the standardised state input."""
    instruction_dim: int = 64
    """Width of the hashed n-gram instruction embedding."""
    instruction_buckets: int = 4096
    """Hash buckets of the instruction embedding."""
    cameras: tuple[str, ...] = ("image", "wrist_image")
    """Camera names under "observation" (vision-language backbone)."""
    conv_channels: tuple[int, ...] = (32, 64, 128, 128)
    """Conv channels per stride-2 stage (vision-language backbone)."""
    image_size: int | None = None
    """Resize camera images to this square size (None: as they come)."""
    image_shift: int = 0
    """Random-shift augmentation in training, in pixels (vision-language backbone; 0: off)."""
    vlm_path: str | None = None
    """Local folder with the transformers VLM weights ("vlm" backbone)."""
    lora_rank: int | None = 32
    """LoRA rank on all linear modules of the VLM (None or 0: no LoRA)."""
    vlm_pooling: str = "last"
    """How VLM hidden states are pooled: "last" attended token or "mean"."""
    # --- latent
    dim: int = 512
    """Latent width d (context, paths, latent)."""
    # --- head
    horizon: int = 8
    """Action chunk length H."""
    action_dim: int = 7
    """Action width A."""
    head_hidden: int | None = None
    """MLP-ResNet width of the L1 head (None: d)."""
    head_blocks: int = 2
    """Residual blocks of the head."""
    head: str = "l1"
    """Action head: "l1" (the paper's L1 regression) or "flow" (flow matching, fixed noise)."""
    flow_steps: int = 10
    """Euler steps of the flow head when decoding."""
    # --- reasoner
    train_budget: tuple[int, int] = (3, 2)
    """(K, M) set at construction (Table I training candidates)."""
    inference_budget: tuple[int, int] = (5, 4)
    """(K, M) set by :meth:`MPCoTPolicy.from_pretrained` (Table I main inference)."""
    tau: float = 0.7
    """Path softmax temperature."""
    code_scale: float = 0.02
    """Scale sigma_e of the path codes (absolute, or relative to the context RMS)."""
    code_scale_mode: str = "absolute"
    """"absolute" (the paper's sigma_e) or "relative" (codes scaled by the context's RMS)."""
    bypass_prob: float = 0.0
    """Probability that a compute-dropout training call is the (0, 1) bypass."""
    min_train_width: int = 2
    """Smallest M_hat compute dropout draws: 2, or 1 to also train single refined paths."""
    code_entry: str = "state"
    """Where path codes enter: "state" (z_0 = c + e, the paper's) or "refiner" (learned input)."""
    jitter_scale: float | None = None
    """Per-step training jitter std (None: code_scale / 2, see LatentReasoner)."""
    aggregation: str = "soft"
    """"soft", "hard" or "uniform"."""
    dropout: float = 0.1
    """Refiner dropout."""
    max_width: int = 16
    """Size of the inference code bank (largest admissible M)."""
    compute_dropout: bool = False
    """Training draws K_hat <= K, M_hat <= M per call."""
    expansion: int = 4
    """Refiner hidden-width multiplier."""
    scorer_hidden: int | None = None
    """Scorer hidden width (None: d)."""
    # --- actions
    normalization: str = "min_max"
    """Action normalisation: "min_max" (to [-1, 1]) or "mean_std"."""
    state_pad: bool = False
    """Zero-pad a narrower state to ``state_dim`` (one multi-task policy over tasks whose states
    differ in width: their leading proprioceptive entries line up, the rest is padded)."""
    action_reference: tuple[int, ...] = ()
    """State entries the first action dims are predicted relative to (``()``: none; ``-1``: that
    dim has none, e.g. a gripper between two arms).

    With ``(0, ..., 6)`` and ManiSkill's ``pd_joint_pos`` (qpos 0:7 lead the state vector) the
    head predicts each chunk's 7 arm joint targets as offsets from the joints at the chunk's
    first step, and the policy adds the joints back: absolute targets at the interface,
    residuals inside (the normaliser is fit to the residuals)."""
    decode_paths: bool | None = None
    """Decode every branch into ("paths", "chunk"): None = in training mode only."""

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.conv_channels = tuple(int(c) for c in self.conv_channels)
        self.train_budget = tuple(self.train_budget)  # type: ignore[assignment]
        self.action_reference = tuple(self.action_reference)
        self.inference_budget = tuple(self.inference_budget)  # type: ignore[assignment]
        if self.lora_rank == 0:
            self.lora_rank = None
        entry = backbone_entry(self.backbone)  # names the registered ones if unknown
        _positive_int("state_dim", self.state_dim, minimum=1 if entry.needs_state else 0)
        for name in ("backbone_hidden", "backbone_layers", "instruction_dim"):
            _positive_int(name, getattr(self, name))
        _positive_int("instruction_buckets", self.instruction_buckets)
        if self.head not in HEADS:
            raise ValueError(f"head must be one of {sorted(HEADS)}, got {self.head!r}")
        _positive_int("flow_steps", self.flow_steps)
        for name in ("dim", "horizon", "action_dim", "head_blocks", "max_width", "expansion"):
            _positive_int(name, getattr(self, name), minimum=0 if name == "head_blocks" else 1)
        if int(self.image_shift) < 0:
            raise ValueError(f"image_shift must be >= 0 pixels, got {self.image_shift}")
        for name in ("head_hidden", "scorer_hidden", "image_size", "lora_rank"):
            if getattr(self, name) is not None:
                _positive_int(name, getattr(self, name))
        if entry.reads_cameras:
            if not self.cameras:
                raise ValueError(f"cameras must name at least one camera, got {self.cameras!r}")
            if not self.conv_channels or min(self.conv_channels) < 1:
                raise ValueError(f"conv_channels must be positive, got {self.conv_channels!r}")
        if self.vlm_pooling not in ("last", "mean"):
            raise ValueError(f"vlm_pooling must be 'last' or 'mean', got {self.vlm_pooling!r}")
        for name in ("train_budget", "inference_budget"):
            budget = getattr(self, name)
            if len(budget) != 2:
                raise ValueError(f"{name} must be a pair (K, M), got {budget!r}")
            k, m = budget
            if isinstance(k, bool) or not isinstance(k, int) or k < 0:
                raise ValueError(f"{name}: K must be an integer >= 0, got {k!r}")
            if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= self.max_width:
                raise ValueError(
                    f"{name}: M must be an integer in [1, max_width={self.max_width}], got {m!r}"
                )
        if not (isinstance(self.tau, int | float) and self.tau > 0):
            raise ValueError(f"tau must be > 0, got {self.tau!r}")
        if not self.code_scale >= 0:
            raise ValueError(f"code_scale must be >= 0, got {self.code_scale!r}")
        if self.jitter_scale is not None and not self.jitter_scale >= 0:
            raise ValueError(f"jitter_scale must be >= 0, got {self.jitter_scale!r}")
        if self.code_scale_mode not in CODE_SCALE_MODES:
            raise ValueError(
                f"code_scale_mode must be one of {CODE_SCALE_MODES}, got {self.code_scale_mode!r}"
            )
        if not 0.0 <= self.bypass_prob <= 1.0:
            raise ValueError(f"bypass_prob must be in [0, 1], got {self.bypass_prob!r}")
        if self.min_train_width not in (1, 2):
            raise ValueError(f"min_train_width must be 1 or 2, got {self.min_train_width!r}")
        if self.code_entry not in CODE_ENTRIES:
            raise ValueError(f"code_entry must be one of {CODE_ENTRIES}, got {self.code_entry!r}")
        if self.aggregation not in AGGREGATIONS:
            raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {self.aggregation!r}")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout!r}")
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(
                f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}"
            )
        self._check_action_reference()
        if self.state_pad and self.state_features is not None:
            raise ValueError(
                f"state_pad pads the raw state; state_features={self.state_features!r} reads one "
                "task's fixed layout: use state_features=None with state_pad"
            )

    def _check_action_reference(self) -> None:
        ref = self.action_reference
        if not ref:
            return
        if len(ref) > self.action_dim:
            raise ValueError(
                f"action_reference names {len(ref)} state entries for {self.action_dim} action "
                f"dims; it may name at most action_dim of them, got {ref!r}"
            )
        bad = [i for i in ref if isinstance(i, bool) or not isinstance(i, int) or i < -1]
        if bad or (self.state_dim and max(ref) >= self.state_dim):
            raise ValueError(
                f"action_reference entries must be state indices in [0, {self.state_dim}) or -1 "
                f"(no reference), got {ref!r}"
            )
        if self.state_dim == 0:
            raise ValueError("action_reference needs a state input (state_dim >= 1), got 0")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples become lists)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PolicyConfig:
        """Inverse of :meth:`to_dict`; unknown fields raise ``ValueError``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(
                f"unknown PolicyConfig fields {unknown}; known fields: {sorted(known)}"
            )
        return cls(**dict(data))

    def observation_needs(self) -> ObservationNeeds:
        """What an environment must give this policy (the one place that works it out).

        Examples:
            >>> PolicyConfig(state_dim=9, state_history=True).observation_needs()
            ObservationNeeds(obs_mode='state', image_size=128, state_history=True, cameras=())
            >>> PolicyConfig(backbone="vision_language", image_size=64).observation_needs().cameras
            ('image', 'wrist_image')
        """
        entry = backbone_entry(self.backbone)
        return ObservationNeeds(
            obs_mode="rgb" if entry.pixels else "state",
            image_size=int(self.image_size or 128),
            state_history=bool(self.state_history) and not entry.pixels,
            cameras=tuple(self.cameras) if entry.reads_cameras else (),
        )


@dataclass(frozen=True)
class ObservationNeeds:
    """The observation a checkpoint reads (:meth:`PolicyConfig.observation_needs`).

    Attributes:
        obs_mode: ``"state"`` or ``"rgb"`` (ManiSkill's observation mode to build the env with).
        image_size: side of the square camera images of an rgb env (128 when unset).
        state_history: the env must add ``("observation", "state_history")``
            (:func:`mpcot_rl.evaluation.history_transform`).
        cameras: camera names under ``"observation"`` the backbone reads.
    """

    obs_mode: str
    image_size: int
    state_history: bool
    cameras: tuple[str, ...]


# ------------------------------------------------------------------------------------- policy
def build_backbone(config: PolicyConfig) -> nn.Module:
    """The backbone a config describes, from the backbone registry (``config.backbone``)."""
    return backbone_entry(config.backbone).build(config)


class MPCoTPolicy(TensorDictModuleBase):
    """Backbone -> :class:`~mpcot_rl.LatentReasoner` -> action head (``config.head``: the L1 head
    :class:`~mpcot_rl.L1ActionHead`, or :class:`~mpcot_rl.FlowActionHead`).

    Reads the backbone's keys (``("observation", "state")`` and ``"language_instruction"`` for the
    state backbone; plus ``("observation", "image")``, ``("observation", "wrist_image")`` for the
    vision-language one), optionally ``("paths", "code")`` in training. Writes ``"context"``
    [*B, d], the ``"paths"`` sub-TensorDict [*B, M] (``code``, ``z``, ``logits``, ``probs``,
    ``weight``), ``"latent"`` [*B, d] and ``("vla_action", "chunk")`` [*B, H, A] in env action
    units; with branch decoding on (training mode by default, see ``decode_paths``) also
    ``("paths", "chunk")`` [*B, M, H, A] in env units, decoded in the same head call as the
    aggregate.

    The reasoner starts with ``config.train_budget``; :meth:`from_pretrained` sets
    ``config.inference_budget`` and evaluation mode. :meth:`set_budget` / :meth:`budget` change
    ``(K, M)`` at any time. With an :class:`~mpcot_rl.AdaptiveBudget` the budget of each
    evaluation-mode call comes from the controller (reset whenever ``"is_init"`` is all true).

    Args:
        config: the architecture.

    Keyword Args:
        backbone: a prebuilt backbone module (e.g. a :class:`~mpcot_rl.VLMBackbone` around a model
            already in memory); by default it is built from ``config``.
        normalizer: action normalisation (identity by default; fit it to the demonstrations).
        adaptive_budget: optional uncertainty-driven budget controller (evaluation mode only);
            the same as wrapping the policy in :class:`AdaptiveBudgetPolicy`.

    Examples:
        >>> from tensordict import TensorDict
        >>> config = PolicyConfig(state_dim=6, dim=32, backbone_hidden=32, horizon=4, action_dim=3)
        >>> policy = MPCoTPolicy(config).eval()
        >>> td = TensorDict(
        ...     {"observation": {"state": torch.randn(2, 6)}, "language_instruction": "push"},
        ...     batch_size=[2],
        ... )
        >>> with policy.budget(5, 4):
        ...     out = policy(td)
        >>> out["vla_action", "chunk"].shape, out["paths"].batch_size
        (torch.Size([2, 4, 3]), torch.Size([2, 4]))
    """

    def __init__(
        self,
        config: PolicyConfig,
        *,
        backbone: nn.Module | None = None,
        normalizer: ActionNormalizer | None = None,
        adaptive_budget: AdaptiveBudget | None = None,
    ) -> None:
        super().__init__()
        self.config = config
        self.backbone = build_backbone(config) if backbone is None else backbone
        self.reasoner = LatentReasoner(
            config.dim,
            depth=config.train_budget[0],
            width=config.train_budget[1],
            tau=config.tau,
            code_scale=config.code_scale,
            aggregation=config.aggregation,
            dropout=config.dropout,
            jitter_scale=config.jitter_scale,
            max_width=config.max_width,
            compute_dropout=config.compute_dropout,
            code_scale_mode=config.code_scale_mode,
            bypass_prob=config.bypass_prob,
            min_train_width=config.min_train_width,
            code_entry=config.code_entry,
            expansion=config.expansion,
            scorer_hidden=config.scorer_hidden,
        )
        self.head = build_head(config)
        if normalizer is None:
            normalizer = ActionNormalizer(config.action_dim, mode=config.normalization)
        if normalizer.action_dim != config.action_dim:
            raise ValueError(
                f"normalizer has action_dim {normalizer.action_dim}, config {config.action_dim}"
            )
        self.normalizer = normalizer
        self.adaptive_budget = adaptive_budget
        self.decode_paths: bool | None = config.decode_paths
        self.chunk_selection = "aggregate"
        self.executed_steps: int | None = None
        self.in_keys = list(getattr(self.backbone, "in_keys", []))
        self.out_keys = [
            "context",
            ("paths", "code"),
            ("paths", "z"),
            ("paths", "logits"),
            ("paths", "probs"),
            ("paths", "weight"),
            "latent",
            ("vla_action", "chunk"),
            ("paths", "chunk"),
            *([("vla_action", "reference")] if config.action_reference else []),
        ]

    # ----------------------------------------------------------------------------- budget
    def set_budget(self, depth: int, width: int) -> None:
        """Set the reasoner's ``(K, M)``."""
        self.reasoner.set_budget(depth, width)

    @contextlib.contextmanager
    def budget(self, depth: int, width: int) -> Iterator[MPCoTPolicy]:
        """Temporarily run with ``(K, M)``; the previous budget is restored on exit."""
        with self.reasoner.budget(depth, width):
            yield self

    @contextlib.contextmanager
    def decoding_paths(self, on: bool | None = True) -> Iterator[MPCoTPolicy]:
        """Temporarily decode every branch into ``("paths", "chunk")`` (``on=True``), never
        (``False``), or as the mode says (``None``: in training mode only); restored on exit.

        Examples:
            >>> policy = MPCoTPolicy(PolicyConfig(state_dim=3, dim=8, action_dim=2)).eval()
            >>> with policy.decoding_paths():
            ...     policy.decode_paths
            True
            >>> policy.decode_paths is None
            True
        """
        previous = self.decode_paths
        self.decode_paths = on
        try:
            yield self
        finally:
            self.decode_paths = previous

    def set_chunk_selection(self, selection: str, *, executed_steps: int | None = None) -> None:
        """Choose how an evaluation-mode call picks its chunk (training decodes the aggregate).

        ``"aggregate"`` (the default) decodes the reasoner's aggregate latent (soft, hard or
        uniform, :meth:`LatentReasoner.set_aggregation`). ``"coherent"`` decodes all M paths
        and, at an episode's first query (``"is_init"`` true, or no previous chunk in the
        input), emits the scorer's top path; at every later query it emits the path whose chunk
        best continues the one just executed (the previous chunk, which TorchRL's
        ``MultiStepActorWrapper`` keeps at ``("vla_action", "chunk")``): the mean absolute
        difference, in normalised action units, between the new chunk's first ``H - e`` steps
        and the previous chunk's unexecuted last ``H - e`` (``e = executed_steps``, receding
        horizon), or, when the whole chunk was executed, between the new first step and the
        last executed one. This is the backward-coherence criterion of bidirectional decoding
        (Liu et al., 2024) over the M paths: a policy whose paths hold different modes keeps
        to one mode instead of switching between chunks. The chosen index is written to
        ``("vla_action", "path")``.

        Args:
            selection: one of :data:`CHUNK_SELECTIONS`.
            executed_steps: steps of each chunk executed before the next query (the replan
                interval); None: the whole chunk of H.

        Examples:
            >>> config = PolicyConfig(state_dim=3, dim=8, action_dim=2, horizon=4)
            >>> policy = MPCoTPolicy(config).eval()
            >>> policy.set_budget(2, 3)
            >>> policy.set_chunk_selection("coherent")
            >>> obs = {"observation": {"state": torch.randn(5, 3)}, "language_instruction": "go"}
            >>> td = TensorDict(obs, [5])
            >>> first = policy(td)
            >>> top = first["paths", "logits"].argmax(-1)
            >>> bool((first["vla_action", "path"] == top).all())  # no previous chunk: the scorer's
            True
            >>> td["is_init"] = torch.zeros(5, 1, dtype=torch.bool)
            >>> nxt = policy(td)  # the previous chunk is in td: the path that continues it
            >>> nxt["vla_action", "chunk"].shape
            torch.Size([5, 4, 2])
            >>> policy.set_chunk_selection("nearest")
            Traceback (most recent call last):
            ...
            ValueError: chunk selection must be one of ('aggregate', 'coherent'), got 'nearest'
        """
        if selection not in CHUNK_SELECTIONS:
            raise ValueError(
                f"chunk selection must be one of {CHUNK_SELECTIONS}, got {selection!r}"
            )
        horizon = int(self.config.horizon)
        if executed_steps is not None and (
            isinstance(executed_steps, bool)
            or not isinstance(executed_steps, int)
            or not 1 <= executed_steps <= horizon
        ):
            raise ValueError(
                f"executed_steps must be an integer from 1 to the chunk length {horizon} "
                f"(or None: the whole chunk), got {executed_steps!r}"
            )
        self.chunk_selection = selection
        self.executed_steps = executed_steps

    def _coherent(self) -> bool:
        return self.chunk_selection == "coherent" and not self.training

    def _coherent_choice(
        self, tensordict: TensorDictBase, previous: torch.Tensor | None
    ) -> torch.Tensor:
        """The path index [*B] :meth:`set_chunk_selection` describes for ``"coherent"``."""
        choice = tensordict.get(("paths", "logits")).argmax(-1)  # (*B,)
        if previous is None:
            return choice
        paths = self.normalizer.normalize(tensordict.get(("paths", "chunk")))  # (*B, M, H, A)
        prev = self.normalizer.normalize(previous).unsqueeze(-3)  # (*B, 1, H, A)
        horizon = paths.shape[-2]
        executed = horizon if self.executed_steps is None else self.executed_steps
        if executed < horizon:  # the unexecuted tail of the previous chunk vs the new head
            gap = (paths[..., : horizon - executed, :] - prev[..., executed:, :]).abs()
            distance = gap.mean(dim=(-1, -2))
        else:  # the new first step vs the last one executed
            distance = (paths[..., 0, :] - prev[..., -1, :]).abs().mean(-1)
        near = distance.argmin(-1)  # (*B,)
        is_init = tensordict.get("is_init", None)
        if is_init is None:
            return near
        return torch.where(is_init.reshape(choice.shape), choice, near)

    def parameter_overhead(self) -> ParameterOverhead:
        """Parameters the reasoner adds, relative to the backbone (the paper reports 2.7%)."""
        return parameter_overhead(self.reasoner, self.backbone)

    # ---------------------------------------------------------------------------- forward
    def _decode_paths(self) -> bool:
        if self._coherent():
            return True
        return self.training if self.decode_paths is None else bool(self.decode_paths)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.adaptive_budget is not None and not self.training:
            # the constructor's adaptive_budget= is AdaptiveBudgetPolicy around this policy
            return _adaptive_call(self._forward, self, self.adaptive_budget, tensordict)
        return self._forward(tensordict)

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """backbone -> reasoner -> head, at the current budget."""
        previous = None
        if self._coherent():
            # the chunk just executed, where MultiStepActorWrapper caches it (None: none yet)
            previous = tensordict.get(("vla_action", "chunk"), None)
            if previous is not None and previous.shape[:-2] != tensordict.batch_size:
                previous = None
        if self.config.state_pad:
            # the backbone reads a padded copy; the caller's observation is left as it came
            padded = pad_state_entries(tensordict.copy(), self.config.state_dim)
            tensordict.set("context", self.backbone(padded).get("context"))
        else:
            self.backbone(tensordict)
        self.reasoner(tensordict)
        latent = tensordict.get("latent")  # (*B, d)
        # a generative head learns from its flow loss on the latent, not from a decoded chunk:
        # in training its chunks are only sampled (no graph), the aggregate and the branches
        # together so that they share their noise
        sample_only = (
            getattr(self.head, "generative", False) and self.training and torch.is_grad_enabled()
        )
        reference = self.action_reference(tensordict)
        with torch.no_grad() if sample_only else contextlib.nullcontext():
            chunk = self._decode(latent, tensordict, reference)
        vla_action = tensordict.get("vla_action", None)
        if vla_action is None or vla_action.batch_size != tensordict.batch_size:
            # a stale entry of another batch shape (e.g. the chunk cache that TorchRL's
            # MultiStepActorWrapper keeps, re-indexed with the env's is_init mask) is replaced
            vla_action = TensorDict({}, batch_size=tensordict.batch_size, device=latent.device)
            tensordict.set("vla_action", vla_action)
        if self._coherent():
            index = self._coherent_choice(tensordict, previous)  # (*B,)
            paths_chunk = tensordict.get(("paths", "chunk"))  # (*B, M, H, A)
            gather = index[..., None, None, None].expand(*index.shape, 1, *paths_chunk.shape[-2:])
            vla_action.set("chunk", paths_chunk.gather(-3, gather).squeeze(-3))
            vla_action.set("path", index)
        else:
            vla_action.set("chunk", self._to_env_units(chunk, reference))
        if reference is not None:
            vla_action.set("reference", reference)
        return tensordict

    def action_reference(self, tensordict: TensorDictBase) -> torch.Tensor | None:
        """What ``config.action_reference`` adds to each chunk step, [*B, A] (None: nothing).

        :func:`mpcot_rl.data.state_reference` of the current raw state
        (``("observation", "state")``, else the current half of
        ``("observation", "state_history")``).

        Examples:
            >>> config = PolicyConfig(state_dim=3, dim=8, action_dim=2, action_reference=(2,))
            >>> policy = MPCoTPolicy(config)
            >>> td = TensorDict({"observation": {"state": torch.tensor([[1.0, 2.0, 3.0]])}}, [1])
            >>> policy.action_reference(td)
            tensor([[3., 0.]])
        """
        indices = self.config.action_reference
        if not indices:
            return None
        state = tensordict.get(STATE_KEY, None)
        if state is None:
            history = tensordict.get(HISTORY_KEY, None)
            if history is None:
                raise KeyError(
                    f"action_reference={indices} needs {STATE_KEY} or {HISTORY_KEY} in the input"
                )
            state = history[..., history.shape[-1] // 2 :]
        return state_reference(state, indices, self.config.action_dim)

    def _to_env_units(
        self, normalized: torch.Tensor, reference: torch.Tensor | None
    ) -> torch.Tensor:
        """Normalised chunks [*B, (M,) H, A] -> env units (plus the reference, if there is one)."""
        chunk = self.normalizer.denormalize(normalized)
        if reference is None:
            return chunk
        extra = chunk.dim() - reference.dim()  # 1 for [*B, H, A], 2 for [*B, M, H, A]
        return chunk + reference.reshape(*reference.shape[:-1], *([1] * extra), -1)

    def _decode(
        self,
        latent: torch.Tensor,
        tensordict: TensorDictBase,
        reference: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The aggregate's chunk (normalised units); also ``("paths", "chunk")`` when on."""
        if not self._decode_paths():
            return self.head.decode(latent)  # (*B, H, A)
        paths_z = tensordict.get(("paths", "z"))  # (*B, M, d)
        if self.training and torch.is_grad_enabled():
            # The candidate chunks only feed the detached branch rewards, never a gradient
            # (BC uses the aggregate): decode all M branches in one batched no-grad call and
            # keep the backward pass to the aggregate. This halves the training cost of a
            # small policy at (3, 2); the values are identical to the joint call.
            chunk = self.head.decode(latent)  # (*B, H, A)
            with torch.no_grad():
                paths_chunk = self.head.decode(paths_z)  # (*B, M, H, A)
        else:
            chunk, paths_chunk = self.head.decode_with_paths(latent, paths_z)
        tensordict.set(("paths", "chunk"), self._to_env_units(paths_chunk, reference))
        return chunk

    def as_chunked_actor(
        self,
        n_steps: int | None = None,
        *,
        replan_interval: int | None = None,
        instruction: str | None = None,
    ) -> TensorDictModuleBase:
        """This policy under TorchRL's ``MultiStepActorWrapper`` (predict H, execute H steps).

        The wrapper caches ``("vla_action", "chunk")`` and writes one step to ``"action"`` per env
        step, re-querying the policy when the cache is spent (or every ``replan_interval``
        steps) and when ``"is_init"`` (TorchRL's ``InitTracker``) marks an episode start. The
        returned module also handles unbatched envs (batch size ``[]``, e.g. one ManiSkill CPU
        env): ``MultiStepActorWrapper`` alone re-indexes them to batch ``[1]`` and then writes
        ``[1, A]`` actions; here they are run as a batch of one and squeezed back. Acting
        needs no gradients, so the returned module runs under ``torch.no_grad()`` (envs such
        as ManiSkill convert actions to numpy). A policy on a GPU is queried from CPU env
        TensorDicts (:func:`mpcot_rl.device.on_device`).

        Args:
            n_steps: steps executed per query (defaults to the chunk length H).
            replan_interval: re-query after this many steps (None: after all ``n_steps``).
            instruction: query the policy with this instruction instead of the env's (the
                language ablation: :class:`InstructionOverride`).
        """
        return _chunked_actor(self, self, n_steps, replan_interval, instruction)

    # ------------------------------------------------------------------------ checkpoints
    def save_pretrained(self, path: str | Path) -> Path:
        """Write ``config.json`` (architecture, normalisation, budget) and ``model.safetensors``."""
        path = Path(path)
        path.mkdir(parents=True, exist_ok=True)
        from mpcot_rl._version import __version__

        meta = {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "architecture": type(self).__name__,
            "mpcot_rl_version": __version__,
            "config": self.config.to_dict(),
            "normalizer": self.normalizer.to_dict(),
            "budget": [self.reasoner.depth, self.reasoner.width],
        }
        save_model(self, str(path / WEIGHTS_FILE))
        (path / CONFIG_FILE).write_text(json.dumps(meta, indent=2) + "\n")
        logger.info("saved %s to %s", type(self).__name__, path)
        return path

    @classmethod
    def from_pretrained(
        cls,
        path: str | Path,
        *,
        device: str | torch.device = "cpu",
        backbone: nn.Module | None = None,
    ) -> MPCoTPolicy:
        """Load a policy written by :meth:`save_pretrained` (evaluation mode, inference budget).

        Raises:
            FileNotFoundError: no checkpoint files at ``path``.
            ValueError: the folder holds another kind of checkpoint, a ``config.json`` that is
                not valid JSON, a truncated or corrupt ``model.safetensors``, weights that do
                not fit the saved configuration, or a ``device`` this machine does not have.
        """
        from mpcot_rl.device import resolve_device

        device = resolve_device(device)  # "cuda" without a GPU is this error, not a load error
        path = Path(path)
        config_file, weights_file = path / CONFIG_FILE, path / WEIGHTS_FILE
        if not config_file.is_file() or not weights_file.is_file():
            raise FileNotFoundError(
                f"no MPCoT policy checkpoint at {path}: expected {CONFIG_FILE} and {WEIGHTS_FILE}"
            )
        meta = read_checkpoint_json(config_file)
        if meta.get("format") != CHECKPOINT_FORMAT or meta.get("architecture") != cls.__name__:
            raise ValueError(
                f"{config_file} is not an {cls.__name__} checkpoint (format "
                f"{meta.get('format')!r}, architecture {meta.get('architecture')!r}; expected "
                f"{CHECKPOINT_FORMAT!r}, {cls.__name__!r})"
            )
        if int(meta.get("format_version", 0)) > CHECKPOINT_VERSION:
            raise ValueError(
                f"{config_file} has format_version {meta['format_version']}; this mpcot-rl "
                f"reads up to {CHECKPOINT_VERSION}"
            )
        config = PolicyConfig.from_dict(meta["config"])
        policy = cls(
            config, backbone=backbone, normalizer=ActionNormalizer.from_dict(meta["normalizer"])
        )
        try:
            missing, unexpected = load_model(
                policy, str(weights_file), strict=False, device=str(device)
            )
        except SafetensorError as err:  # a cut-off copy or a file that is not safetensors
            raise ValueError(
                f"{weights_file} is not a readable safetensors file (truncated or corrupt: "
                f"{err}); re-export the checkpoint"
            ) from err
        except RuntimeError as err:  # shape mismatches
            raise ValueError(
                f"weights in {weights_file} do not fit the architecture in {config_file}: {err}"
            ) from err
        if missing or unexpected:
            raise ValueError(
                f"weights in {weights_file} do not fit the architecture in {config_file}: "
                f"missing {sorted(missing)[:8]}, unexpected {sorted(unexpected)[:8]}"
            )
        policy.to(device)
        policy.set_budget(*config.inference_budget)
        return policy.eval()


def _chunked_actor(
    module: TensorDictModuleBase,
    policy: MPCoTPolicy,
    n_steps: int | None,
    replan_interval: int | None,
    instruction: str | None,
) -> TensorDictModuleBase:
    """``module`` (the policy, or a wrapper around ``policy``) under chunked execution."""
    from mpcot_rl.device import on_device
    from mpcot_rl.envs import chunked_actor

    n = policy.config.horizon if n_steps is None else n_steps
    # a policy on a GPU is fed from the env's CPU TensorDicts (the chunk cache stays there)
    inner = on_device(module, next(policy.parameters()).device)
    if instruction is not None:
        inner = InstructionOverride(inner, instruction)
    return chunked_actor(inner, n, replan_interval=replan_interval)


def pad_state_entries(tensordict: TensorDictBase, width: int) -> TensorDictBase:
    """Zero-pads ``("observation", "state")`` [*B, w] to ``width`` (and each half of
    ``("observation", "state_history")``), in place; wider states are an error.

    Examples:
        >>> td = TensorDict({"observation": {"state": torch.ones(1, 2)}}, [1])
        >>> pad_state_entries(td, 3)["observation", "state"]
        tensor([[1., 1., 0.]])
    """
    state = tensordict.get(STATE_KEY, None)
    if state is not None:
        tensordict.set(STATE_KEY, _pad_last(state, width))
    history = tensordict.get(HISTORY_KEY, None)
    if history is not None:
        prev, cur = history.chunk(2, dim=-1)
        tensordict.set(HISTORY_KEY, torch.cat([_pad_last(prev, width), _pad_last(cur, width)], -1))
    return tensordict


def _pad_last(x: torch.Tensor, width: int) -> torch.Tensor:
    if x.shape[-1] > width:
        raise ValueError(
            f"{STATE_KEY} has {x.shape[-1]} entries; this policy reads at most {width} "
            "(state_pad pads narrower states only)"
        )
    return torch.nn.functional.pad(x, (0, width - x.shape[-1]))


class InstructionOverride(TensorDictModuleBase):
    """Runs ``module`` with ``"language_instruction"`` replaced by a fixed text.

    For the language ablation: a multi-task policy evaluated on one task with another task's
    instruction (or a blank one) shows how much it reads the instruction. The module sees the
    new text; the caller's TensorDict gets the env's instruction back afterwards.

    Args:
        module: a TensorDict module that reads ``"language_instruction"``.
        instruction: the text it gets instead.

    Examples:
        >>> policy = MPCoTPolicy(PolicyConfig(state_dim=3, dim=8, action_dim=2)).eval()
        >>> td = TensorDict({"observation": {"state": torch.zeros(1, 3)}}, [1])
        >>> _ = td.set_non_tensor("language_instruction", "pick")
        >>> out = InstructionOverride(policy, "push")(td)
        >>> out.get_non_tensor("language_instruction"), out["vla_action", "chunk"].shape
        ('pick', torch.Size([1, 8, 2]))
    """

    def __init__(self, module: TensorDictModuleBase, instruction: str) -> None:
        super().__init__()
        if not isinstance(instruction, str):
            raise TypeError(f"instruction must be a str, got {type(instruction).__name__}")
        self.module, self.instruction = module, instruction
        self.in_keys = list(getattr(module, "in_keys", []))
        self.out_keys = list(getattr(module, "out_keys", []))

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        original = tensordict.get("language_instruction", None)
        tensordict.set_non_tensor("language_instruction", self.instruction)
        try:
            return self.module(tensordict)
        finally:
            if original is None:
                tensordict.del_("language_instruction")
            else:
                tensordict.set("language_instruction", original)


def load_policy(
    path: str | Path,
    *,
    budget: tuple[int, int] | None = None,
    aggregation: str | None = None,
    device: str = "cpu",
) -> MPCoTPolicy:
    """Loads a checkpoint for evaluation (eval mode, no branch decoding) at a given budget.

    Also importable as ``mpcot_rl.evaluation.load_policy``.
    """
    policy = MPCoTPolicy.from_pretrained(path, device=device)
    if budget is not None:
        policy.set_budget(*budget)
    if aggregation is not None:
        policy.reasoner.set_aggregation(aggregation)
    policy.decode_paths = False
    return policy


def read_checkpoint_json(path: str | Path) -> dict[str, Any]:
    """Read a checkpoint's JSON file (``config.json``, ``task.json``) as a dict.

    Raises:
        ValueError: the file is not valid JSON (the message names the file, line and column)
            or does not hold a JSON object.
    """
    try:
        data = json.loads(Path(path).read_text())
    except json.JSONDecodeError as err:
        raise ValueError(
            f"{path} is not valid JSON (line {err.lineno}, column {err.colno}: {err.msg}); "
            "fix or re-export the checkpoint"
        ) from err
    except UnicodeDecodeError as err:
        raise ValueError(
            f"{path} is not a text JSON file ({err}); re-export the checkpoint"
        ) from err
    if not isinstance(data, dict):
        raise ValueError(
            f"{path} holds a JSON {type(data).__name__}, expected an object; "
            "re-export the checkpoint"
        )
    return data


def _adaptive_call(
    forward: Any, policy: MPCoTPolicy, controller: AdaptiveBudget, tensordict: TensorDictBase
) -> TensorDictBase:
    """One query at the controller's budget; the controller then sees the path distribution."""
    is_init = tensordict.get("is_init", None)
    if is_init is not None and bool(is_init.all()):
        controller.reset()
    with policy.budget(*controller.next_budget()):
        forward(tensordict)
    controller.observe(tensordict.get(("paths", "probs")))
    return tensordict


class AdaptiveBudgetPolicy(TensorDictModuleBase):
    """An :class:`MPCoTPolicy` whose ``(K, M)`` follows an :class:`~mpcot_rl.AdaptiveBudget`.

    Each query in evaluation mode runs at the controller's budget for that step (the paper's
    Eq. 17, from the previous step's path entropy; the default budget after ``"is_init"``), and
    the policy's own budget is unchanged afterwards. In training mode it is the plain policy.
    The wrapped policy's ``forward`` stays backbone -> reasoner -> head.

    Args:
        policy: the policy to drive.
        controller: the budget controller (one per env: it keeps the previous step's entropy).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from mpcot_rl import AdaptiveBudget
        >>> policy = MPCoTPolicy(PolicyConfig(state_dim=3, dim=8, action_dim=2)).eval()
        >>> adaptive = AdaptiveBudgetPolicy(policy, AdaptiveBudget(default=(2, 3)))
        >>> td = TensorDict({("observation", "state"): torch.zeros(1, 3),
        ...                  "language_instruction": ["stack"]}, batch_size=[1])
        >>> adaptive(td)["paths", "probs"].shape  # the default budget at the first step
        torch.Size([1, 3])
    """

    def __init__(self, policy: MPCoTPolicy, controller: AdaptiveBudget) -> None:
        super().__init__()
        if not isinstance(controller, AdaptiveBudget):
            raise TypeError(f"controller must be an AdaptiveBudget, got {type(controller)}")
        self.policy, self.controller = policy, controller
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.policy.training:
            return self.policy(tensordict)
        return _adaptive_call(self.policy._forward, self.policy, self.controller, tensordict)

    def as_chunked_actor(
        self,
        n_steps: int | None = None,
        *,
        replan_interval: int | None = None,
        instruction: str | None = None,
    ) -> TensorDictModuleBase:
        """Chunked execution, as :meth:`MPCoTPolicy.as_chunked_actor`."""
        return _chunked_actor(self, self.policy, n_steps, replan_interval, instruction)


# ------------------------------------------------------------------------ training-recipe glue
REASONER_FIELDS: tuple[str, ...] = (
    "tau",
    "code_scale",
    "code_scale_mode",
    "jitter_scale",
    "dropout",
    "compute_dropout",
    "bypass_prob",
    "min_train_width",
    "code_entry",
    "max_width",
    "expansion",
    "scorer_hidden",
)
"""``PolicyConfig`` fields under the config's ``reasoner`` node (the others: ``policy``)."""

NOT_IN_NODES: dict[str, str] = {
    "state_dim": "the demo set's state statistics",
    "action_dim": "the demo set's action statistics",
    "train_budget": "model.train_budget",
    "inference_budget": "model.inference_budget",
    "aggregation": "ablation.aggregation",
    "decode_paths": "a runtime switch (MPCoTPolicy.decode_paths)",
}
"""``PolicyConfig`` fields set from elsewhere, and where from."""


NODE_FIELDS: tuple[str, ...] = tuple(
    f.name for f in dataclasses.fields(PolicyConfig) if f.name not in NOT_IN_NODES
)
"""``PolicyConfig`` fields set from the training config's ``policy`` / ``reasoner`` nodes."""


def policy_config_kwargs(policy_node: Any, reasoner_node: Any) -> dict[str, Any]:
    """``PolicyConfig`` keyword arguments from the composed ``policy`` and ``reasoner`` nodes.

    A node may be a DictConfig, a mapping or ``None``; a field it lacks keeps the dataclass
    default (there is no other default). A key that is not a field of its node raises.

    Raises:
        ValueError: for a key that is not a ``PolicyConfig`` field of that node.
    """
    from omegaconf import DictConfig, OmegaConf

    out: dict[str, Any] = {}
    for node, allowed, where in (
        (policy_node, set(NODE_FIELDS) - set(REASONER_FIELDS), "policy"),
        (reasoner_node, set(REASONER_FIELDS), "reasoner"),
    ):
        if node is None:
            continue
        values = (
            OmegaConf.to_container(node, resolve=True) if isinstance(node, DictConfig) else node
        )
        unknown = sorted(set(values) - allowed)
        if unknown:
            raise ValueError(
                f"{where} has keys that are not PolicyConfig fields: {unknown}; "
                f"allowed: {sorted(allowed)}"
            )
        for key, value in values.items():
            out[key] = tuple(value) if isinstance(value, list) else value
    return out


def _get(node: Any, name: str, default: Any = None) -> Any:
    if node is None:
        return default
    if isinstance(node, Mapping):
        return node.get(name, default)
    return getattr(node, name, default)


def build_policy_from_config(cfg: Any, meta: Mapping[str, Any]) -> MPCoTPolicy:
    """Build a policy from the training config (Hydra ``cfg``) and a demo set's metadata.

    ``cfg.policy`` gives the architecture, ``cfg.reasoner`` the reasoner settings,
    ``cfg.model.train_budget`` / ``inference_budget`` the budgets and ``cfg.ablation.aggregation``
    the aggregation rule. ``meta["statistics"]`` (``collectors.storage``) gives the state and
    action widths, the state standardisation and the action normalisation (min-max).
    """
    pol, rea, model = _get(cfg, "policy"), _get(cfg, "reasoner"), _get(cfg, "model")
    stats = meta.get("statistics", {})
    action_stats, state_stats = stats.get("action"), stats.get("state")
    if action_stats is None:
        raise ValueError("the demo metadata has no action statistics (meta['statistics'])")
    kwargs = policy_config_kwargs(pol, rea)  # no defaults here: PolicyConfig's apply
    if kwargs.get("lora_rank") == 0:
        kwargs["lora_rank"] = None  # the config's "0 disables LoRA"
    for name, where in (("train_budget", model), ("inference_budget", model)):
        value = _get(where, name, None)
        if value is not None:
            kwargs[name] = tuple(int(x) for x in value)
    aggregation = _get(_get(cfg, "ablation"), "aggregation", None)
    if aggregation is not None:
        kwargs["aggregation"] = str(aggregation)
    config = PolicyConfig(
        state_dim=len(state_stats["mean"]) if state_stats else 0,
        action_dim=len(action_stats["mean"]),
        **kwargs,
    )
    normalizer = ActionNormalizer.from_statistics(action_stats, mode=config.normalization)
    policy = MPCoTPolicy(config, normalizer=normalizer)
    plain_state = config.state_features is None and not config.state_history
    if state_stats and plain_state and hasattr(policy.backbone, "set_state_statistics"):
        policy.backbone.set_state_statistics(
            torch.tensor(state_stats["mean"]), torch.tensor(state_stats["std"])
        )
    return policy
