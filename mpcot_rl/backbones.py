"""Backbones: observation + instruction -> context ``c`` [*B, d] (DESIGN.md point 1).

Every backbone is a TensorDict module that reads TorchRL's VLA keys and writes ``"context"``:

- :class:`StateBackbone`: an MLP over ``("observation", "state")`` and the instruction embedding
  (state-only runs, the fastest CPU path);
- :class:`VisionLanguageBackbone`: a small FiLM-conditioned CNN per camera (front
  ``("observation", "image")`` and wrist ``("observation", "wrist_image")``, uint8 [*B, 3, H, W])
  plus proprioception plus instruction, small enough to train on CPU at 64-128 px;
- :class:`VLMBackbone`: a transformers vision-language model whose last hidden states are pooled
  into the context, with optional LoRA (peft, rank 32 on all linear modules, as in Table I).

Backbones are picked by name from a registry (:func:`register_backbone`): a new backbone is its
class, one registered builder from a :class:`~mpcot_rl.PolicyConfig` next to it, and the name
in ``policy.backbone``.

Instructions are encoded by :class:`InstructionEncoder`, hashed word and character n-grams into a
learned embedding bag: no tokenizer, no download, and the same ids in every process.
"""

from __future__ import annotations

import hashlib
import itertools
import logging
import math
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

__all__ = [
    "IMAGE_KEY",
    "INSTRUCTION_KEY",
    "STATE_KEY",
    "WRIST_IMAGE_KEY",
    "BackboneEntry",
    "InstructionEncoder",
    "StateBackbone",
    "VLMBackbone",
    "VisionLanguageBackbone",
    "backbone_entry",
    "backbone_names",
    "instruction_strings",
    "random_shift",
    "register_backbone",
]

logger = logging.getLogger(__name__)

IMAGE_KEY: tuple[str, str] = ("observation", "image")
WRIST_IMAGE_KEY: tuple[str, str] = ("observation", "wrist_image")
STATE_KEY: tuple[str, str] = ("observation", "state")
HISTORY_KEY: tuple[str, str] = ("observation", "state_history")
INSTRUCTION_KEY = "language_instruction"


# --------------------------------------------------------------------------------- instructions
def _flatten(value: Any) -> list[str]:
    if isinstance(value, str):
        return [value]
    if isinstance(value, NonTensorData):
        return _flatten(value.data)
    if isinstance(value, NonTensorStack):
        return _flatten(value.tolist())
    if isinstance(value, list | tuple):
        return [s for item in value for s in _flatten(item)]
    raise TypeError(
        f"instructions must be a str, a list of str, NonTensorData or NonTensorStack, "
        f"got {type(value).__name__}"
    )


def instruction_strings(value: Any, batch_shape: Sequence[int] | torch.Size) -> list[str]:
    """Flatten instructions to a list of ``prod(batch_shape)`` strings (a single one broadcasts).

    Accepts a ``str``, a (nested) list of ``str``, a ``NonTensorData`` or a ``NonTensorStack``.

    Examples:
        >>> instruction_strings("pick the cube", (2,))
        ['pick the cube', 'pick the cube']
        >>> instruction_strings([["a", "b"], ["c", "d"]], (2, 2))
        ['a', 'b', 'c', 'd']
    """
    n = math.prod(batch_shape)
    strings = _flatten(value)
    if len(strings) == 1 and n != 1:
        return strings * n
    if len(strings) != n:
        raise ValueError(
            f"got {len(strings)} instructions for a batch of shape {tuple(batch_shape)} "
            f"({n} samples); pass one instruction or one per sample"
        )
    return strings


def _stable_hash(token: str) -> int:
    # blake2b, not Python's salted hash(): the same bucket in every process and on every run.
    return int.from_bytes(hashlib.blake2b(token.encode("utf-8"), digest_size=8).digest(), "little")


class InstructionEncoder(nn.Module):
    """Hashed n-gram instruction encoder: no tokenizer, no download, deterministic across processes.

    An instruction is lower-cased and split into words; its features are the words, the word
    bigrams and the character trigrams of each word (with boundary marks). Each feature is hashed
    with BLAKE2b into one of ``num_buckets`` rows of a learned ``nn.EmbeddingBag`` (mean), and the
    bag is layer-normalised. Token ids are cached per distinct string, and each distinct string in
    a batch is embedded once.

    Args:
        dim: embedding width.

    Keyword Args:
        num_buckets: hash buckets (rows of the embedding table).

    Examples:
        >>> encoder = InstructionEncoder(8)
        >>> encoder(["pick up the cube", "push the cube"]).shape
        torch.Size([2, 8])
        >>> encoder("stack", batch_shape=(2, 3)).shape
        torch.Size([2, 3, 8])
        >>> encoder.token_ids("Pick cube").tolist() == encoder.token_ids("pick  cube").tolist()
        True
    """

    _CACHE_SIZE = 4096

    def __init__(self, dim: int, *, num_buckets: int = 4096) -> None:
        super().__init__()
        if dim < 1 or num_buckets < 1:
            raise ValueError(f"need dim >= 1 and num_buckets >= 1, got {dim}, {num_buckets}")
        self.dim, self.num_buckets = dim, num_buckets
        self.embedding = nn.EmbeddingBag(num_buckets, dim, mode="mean")
        nn.init.normal_(self.embedding.weight, std=0.1)
        self.norm = nn.LayerNorm(dim)
        self._cache: dict[str, list[int]] = {}

    @staticmethod
    def features(text: str) -> list[str]:
        """The hashed features of one instruction (words, word bigrams, character trigrams)."""
        words = re.findall(r"[a-z0-9]+", text.lower())
        if not words:
            return ["<empty>"]
        feats = [f"w:{w}" for w in words]
        feats += [f"b:{a}_{b}" for a, b in itertools.pairwise(words)]
        for w in words:
            padded = f"<{w}>"
            feats += [f"c:{padded[i : i + 3]}" for i in range(len(padded) - 2)]
        return feats

    def _ids(self, text: str) -> list[int]:
        ids = self._cache.get(text)
        if ids is None:
            ids = [_stable_hash(f) % self.num_buckets for f in self.features(text)]
            if len(self._cache) >= self._CACHE_SIZE:
                self._cache.clear()
            self._cache[text] = ids
        return ids

    def token_ids(self, text: str) -> torch.Tensor:
        """Bucket ids of one instruction's features."""
        return torch.tensor(self._ids(text), dtype=torch.long)

    def forward(
        self, instructions: Any, batch_shape: Sequence[int] | torch.Size | None = None
    ) -> torch.Tensor:
        """Embed instructions into [*batch_shape, dim].

        Args:
            instructions: a str, a (nested) list of str, NonTensorData or NonTensorStack.
            batch_shape: output batch shape; defaults to ``(len(list),)`` for a flat list and to
                ``()`` for a single string.
        """
        if batch_shape is None:
            flat = _flatten(instructions)
            batch_shape = () if isinstance(instructions, str) else (len(flat),)
        strings = instruction_strings(instructions, batch_shape)
        unique = list(dict.fromkeys(strings))
        index = {s: i for i, s in enumerate(unique)}
        ids = [self._ids(s) for s in unique]
        device = self.embedding.weight.device
        flat_ids = torch.tensor([i for row in ids for i in row], dtype=torch.long, device=device)
        lengths = torch.tensor([len(row) for row in ids], device=device)
        offsets = torch.cumsum(lengths, 0) - lengths
        bags = self.norm(self.embedding(flat_ids, offsets))  # (U, dim)
        inverse = torch.tensor([index[s] for s in strings], dtype=torch.long, device=device)
        return bags[inverse].reshape(*batch_shape, self.dim)  # (*B, dim)


# ------------------------------------------------------------------------------------- helpers
class _Standardize(nn.Module):
    """Per-dimension ``(x - mean) / std`` with buffers saved in the checkpoint."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.register_buffer("mean", torch.zeros(size))
        self.register_buffer("std", torch.ones(size))

    def set_statistics(self, mean: torch.Tensor, std: torch.Tensor, *, eps: float = 1e-6) -> None:
        mean = torch.as_tensor(mean, dtype=self.mean.dtype).reshape(self.mean.shape)
        std = torch.as_tensor(std, dtype=self.std.dtype).reshape(self.std.shape)
        self.mean.copy_(mean)
        self.std.copy_(torch.where(std > eps, std, torch.ones_like(std)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.mean) / self.std


def _mlp(sizes: Sequence[int]) -> nn.Sequential:
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers += [nn.LayerNorm(b), nn.GELU()]
    return nn.Sequential(*layers)


def _check_state(state: torch.Tensor, state_dim: int) -> None:
    if state.shape[-1] != state_dim:
        raise ValueError(
            f"{STATE_KEY} must have last dim {state_dim}, got shape {tuple(state.shape)}"
        )


# -------------------------------------------------------------------------------- state backbone
class StateBackbone(TensorDictModuleBase):
    """MLP over the state vector and the instruction embedding: ``c = LN(MLP([x_norm; f_l(l)]))``.

    Reads ``("observation", "state")`` [*B, S] and (if ``use_instruction``)
    ``"language_instruction"``; writes ``"context"`` [*B, d]. The input ``x`` is the state, or a
    task-relative feature set ``f = W s`` of it (``features``, see :mod:`mpcot_rl.features`;
    with the set's derived features after the linear ones where it has them);
    with ``history`` it also holds the change since the previous env step,
    ``x = [f_t; f_t - f_{t-1}]``, read from ``("observation", "state_history")`` [*B, 2S]
    (``[s_{t-1}; s_t]``, as TorchRL's ``CatFrames(N=2)`` writes it). ``x`` is standardised with
    statistics stored as buffers (:meth:`set_state_statistics` / :meth:`fit_input_statistics`;
    identity until set), and in training mode Gaussian noise of std ``input_noise`` is added to
    the standardised input (an augmentation against compounding errors).

    Args:
        state_dim: state width ``S``.
        dim: context width ``d``.

    Keyword Args:
        hidden: MLP width.
        num_layers: hidden layers.
        instruction_dim: instruction-embedding width.
        num_buckets: instruction hash buckets.
        use_instruction: condition on the instruction.
        features: name of a feature set in :mod:`mpcot_rl.features` (None: the raw state).
        history: also feed the change since the previous env step.
        input_noise: training-time noise std on the standardised input.

    Examples:
        >>> from tensordict import TensorDict
        >>> backbone = StateBackbone(5, 16, hidden=32)
        >>> td = TensorDict(
        ...     {"observation": {"state": torch.randn(2, 5)}, "language_instruction": "pick"},
        ...     batch_size=[2],
        ... )
        >>> backbone(td)["context"].shape
        torch.Size([2, 16])
    """

    def __init__(
        self,
        state_dim: int,
        dim: int,
        *,
        hidden: int = 256,
        num_layers: int = 2,
        instruction_dim: int = 64,
        num_buckets: int = 4096,
        use_instruction: bool = True,
        features: str | None = None,
        history: bool = False,
        input_noise: float = 0.0,
    ) -> None:
        super().__init__()
        if state_dim < 1 or dim < 1 or hidden < 1 or num_layers < 1:
            raise ValueError(
                f"need state_dim, dim, hidden, num_layers >= 1, got {state_dim}, {dim}, "
                f"{hidden}, {num_layers}"
            )
        if not input_noise >= 0:
            raise ValueError(f"input_noise must be >= 0, got {input_noise}")
        self.state_dim, self.dim, self.use_instruction = state_dim, dim, use_instruction
        self.history, self.input_noise = bool(history), float(input_noise)
        self._derived = None  # the set's derived features (mpcot_rl.features), if any
        if features is not None:
            from mpcot_rl.features import DERIVED_FEATURES, feature_matrix

            self.register_buffer("feature_matrix", feature_matrix(features, state_dim))
            if features in DERIVED_FEATURES:
                names, self._derived = DERIVED_FEATURES[features]
        else:
            self.feature_matrix = None
        width = state_dim if features is None else self.feature_matrix.shape[0]
        if self._derived is not None:
            width += len(names)
        self.input_dim = width * (2 if self.history else 1)
        self.state_norm = _Standardize(self.input_dim)
        self.instruction = (
            InstructionEncoder(instruction_dim, num_buckets=num_buckets)
            if use_instruction
            else None
        )
        in_dim = self.input_dim + (instruction_dim if use_instruction else 0)
        self.mlp = _mlp([in_dim, *([hidden] * num_layers), dim])
        self.out_norm = nn.LayerNorm(dim)
        self.state_key = HISTORY_KEY if self.history else STATE_KEY
        self.in_keys = [self.state_key, INSTRUCTION_KEY] if use_instruction else [self.state_key]
        self.out_keys = ["context"]

    def set_state_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the input standardisation (per-dimension mean and std; std ~ 0 -> 1)."""
        self.state_norm.set_statistics(mean, std)

    @torch.no_grad()
    def fit_input_statistics(self, state: torch.Tensor) -> None:
        """Standardise with the mean/std of :meth:`inputs` over ``state`` [N, S] (or [N, 2S])."""
        x = self.inputs(state)
        self.state_norm.set_statistics(x.mean(0), x.std(0, unbiased=False).clamp_min(1e-3))

    def inputs(self, state: torch.Tensor) -> torch.Tensor:
        """The unstandardised input ``x`` [*B, F or 2F] from a state (or state history)."""
        state = state.float()
        if self.history:
            _check_state(state, 2 * self.state_dim)
            prev, cur = state.split(self.state_dim, dim=-1)  # (*B, S) each
        else:
            _check_state(state, self.state_dim)
            prev, cur = None, state
        f = self._features(cur)  # (*B, F)
        if prev is None:
            return f
        return torch.cat([f, f - self._features(prev)], dim=-1)  # (*B, 2F)

    def _features(self, state: torch.Tensor) -> torch.Tensor:
        """``f = [W s; derived(s)]`` (the raw state without a feature set)."""
        w = self.feature_matrix
        if w is None:
            return state
        f = state @ w.T
        return f if self._derived is None else torch.cat([f, self._derived(state)], dim=-1)

    def encode(self, state: torch.Tensor, instructions: Any = None) -> torch.Tensor:
        """Context [*B, d] from a state [*B, S] and instructions (str, list, NonTensor*)."""
        x = self.state_norm(self.inputs(state))  # (*B, F)
        if self.training and self.input_noise > 0:
            x = x + self.input_noise * torch.randn_like(x)
        feats = [x]
        if self.instruction is not None:
            if instructions is None:
                raise ValueError(f"this backbone needs {INSTRUCTION_KEY!r} (use_instruction=True)")
            feats.append(self.instruction(instructions, state.shape[:-1]))  # (*B, E)
        return self.out_norm(self.mlp(torch.cat(feats, dim=-1)))  # (*B, d)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        instructions = tensordict.get(INSTRUCTION_KEY) if self.use_instruction else None
        tensordict.set("context", self.encode(tensordict.get(self.state_key), instructions))
        return tensordict


# ----------------------------------------------------------------------- vision-language backbone
def random_shift(images: torch.Tensor, pad: int) -> torch.Tensor:
    """Shift each image [N, C, H, W] by a random whole number of pixels in [-pad, pad] per axis.

    The image is padded by repeating its edge pixels and cropped back to H x W at a random
    offset (the augmentation of DrQ, which keeps pixel policies from keying on exact pixel
    positions).

    Example:
        >>> x = torch.arange(16.0).reshape(1, 1, 4, 4)
        >>> random_shift(x, 0).equal(x), random_shift(x, 2).shape
        (True, torch.Size([1, 1, 4, 4]))
    """
    if pad <= 0:
        return images
    n, _, h, w = images.shape
    padded = F.pad(images, (pad, pad, pad, pad), mode="replicate")
    dx, dy = torch.randint(0, 2 * pad + 1, (2, n)).tolist()
    return torch.stack(
        [padded[i, :, y : y + h, x : x + w] for i, (x, y) in enumerate(zip(dx, dy, strict=True))]
    )


class SpatialSoftmax(nn.Module):
    """Expected 2-D keypoint per channel (soft-argmax over H x W), as in robomimic's encoders."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h, w = x.shape[-2:]
        attn = torch.softmax(x.flatten(2), dim=-1)  # (N, C, HW)
        ys = torch.linspace(-1.0, 1.0, h, device=x.device, dtype=x.dtype)
        xs = torch.linspace(-1.0, 1.0, w, device=x.device, dtype=x.dtype)
        grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
        coords = torch.stack([grid_x.flatten(), grid_y.flatten()], dim=-1)  # (HW, 2)
        return (attn @ coords).flatten(1)  # (N, 2C)


class FiLMConvEncoder(nn.Module):
    """Small CNN whose every stage is FiLM-modulated by the instruction embedding.

    Stage ``i``: conv (stride 2) -> GroupNorm -> ``x * (1 + gamma_i(l)) + beta_i(l)`` -> GELU.
    The output concatenates global average pooling and spatial-softmax keypoints of the last stage.
    """

    def __init__(self, channels: Sequence[int], cond_dim: int) -> None:
        super().__init__()
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        self.films = nn.ModuleList()
        in_ch = 3
        for i, ch in enumerate(channels):
            k = 5 if i == 0 else 3
            self.convs.append(nn.Conv2d(in_ch, ch, k, stride=2, padding=k // 2))
            self.norms.append(nn.GroupNorm(min(8, ch), ch))
            film = nn.Linear(cond_dim, 2 * ch)
            nn.init.zeros_(film.weight)  # start as an unconditioned CNN
            nn.init.zeros_(film.bias)
            self.films.append(film)
            in_ch = ch
        self.keypoints = SpatialSoftmax()
        self.out_dim = 3 * in_ch

    def forward(self, image: torch.Tensor, cond: torch.Tensor) -> torch.Tensor:
        x = image  # (N, 3, H, W)
        for conv, norm, film in zip(self.convs, self.norms, self.films, strict=True):
            gamma, beta = film(cond).chunk(2, dim=-1)  # (N, C) each
            x = norm(conv(x))
            x = F.gelu(x * (1 + gamma[..., None, None]) + beta[..., None, None])  # (N, C, h, w)
        return torch.cat([x.mean(dim=(-2, -1)), self.keypoints(x)], dim=-1)  # (N, 3C)


class VisionLanguageBackbone(TensorDictModuleBase):
    """Front + wrist cameras, proprioception, instruction -> context (CPU-trainable, 64-128 px).

    Each camera has its own :class:`FiLMConvEncoder` (FiLM fusion: the instruction modulates every
    conv stage). Camera features, the standardised proprioception and the instruction embedding
    are concatenated and mapped by an MLP to ``c`` [*B, d] (layer-normalised). Images are uint8
    [*B, 3, H, W] in [0, 255] (float images are taken as [0, 1]); if ``image_size`` is set they
    are resized to it first.

    Reads ``("observation", "image")``, ``("observation", "wrist_image")`` (the ``cameras``),
    ``("observation", "state")`` (if ``state_dim > 0``) and ``"language_instruction"``; writes
    ``"context"``.

    Args:
        state_dim: proprioception width (0: no proprioception).
        dim: context width ``d``.

    Keyword Args:
        cameras: image keys, one encoder each.
        channels: conv channels per stage (each stage halves the resolution).
        hidden: fusion MLP width.
        instruction_dim: instruction-embedding width.
        num_buckets: instruction hash buckets.
        image_size: resize images to this square size (None: use them as they come).
        image_shift: random-shift augmentation in training mode (DrQ's): each image is padded
            by this many pixels (edge pixels repeated) and cropped back at a random offset, a
            shift of up to +/- ``image_shift`` pixels per axis; 0 turns it off. Evaluation mode
            never shifts.

    Examples:
        >>> from tensordict import TensorDict
        >>> backbone = VisionLanguageBackbone(4, 16, channels=(8, 8), hidden=32)
        >>> td = TensorDict(
        ...     {
        ...         "observation": {
        ...             "image": torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...             "wrist_image": torch.zeros(2, 3, 32, 32, dtype=torch.uint8),
        ...             "state": torch.zeros(2, 4),
        ...         },
        ...         "language_instruction": "pick",
        ...     },
        ...     batch_size=[2],
        ... )
        >>> backbone(td)["context"].shape
        torch.Size([2, 16])
    """

    def __init__(
        self,
        state_dim: int,
        dim: int,
        *,
        cameras: Sequence[NestedKey] = (IMAGE_KEY, WRIST_IMAGE_KEY),
        channels: Sequence[int] = (32, 64, 128, 128),
        hidden: int = 256,
        instruction_dim: int = 64,
        num_buckets: int = 4096,
        image_size: int | None = None,
        image_shift: int = 0,
    ) -> None:
        super().__init__()
        if image_shift < 0:
            raise ValueError(f"image_shift must be >= 0 pixels, got {image_shift}")
        self.image_shift = int(image_shift)
        if state_dim < 0 or dim < 1 or hidden < 1 or not channels or not cameras:
            raise ValueError(
                f"need state_dim >= 0, dim >= 1, hidden >= 1, channels and cameras non-empty; "
                f"got {state_dim}, {dim}, {hidden}, {channels}, {cameras}"
            )
        self.state_dim, self.dim, self.image_size = state_dim, dim, image_size
        self.cameras = [tuple(k) if not isinstance(k, str) else k for k in cameras]
        self.instruction = InstructionEncoder(instruction_dim, num_buckets=num_buckets)
        self.encoders = nn.ModuleList(
            FiLMConvEncoder(channels, instruction_dim) for _ in self.cameras
        )
        self.state_norm = _Standardize(max(state_dim, 1))
        feat_dim = sum(e.out_dim for e in self.encoders) + instruction_dim + state_dim
        self.fusion = _mlp([feat_dim, hidden, hidden, dim])
        self.out_norm = nn.LayerNorm(dim)
        self.in_keys = [*self.cameras, *([STATE_KEY] if state_dim else []), INSTRUCTION_KEY]
        self.out_keys = ["context"]

    def set_state_statistics(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        """Set the proprioception standardisation (per-dimension mean and std)."""
        self.state_norm.set_statistics(mean, std)

    def _prepare(self, image: torch.Tensor) -> torch.Tensor:
        if image.ndim < 3 or image.shape[-3] != 3:
            raise ValueError(f"images must be [*B, 3, H, W], got shape {tuple(image.shape)}")
        x = image.reshape(-1, *image.shape[-3:])  # (N, 3, H, W)
        x = x.float() / 255.0 if x.dtype == torch.uint8 else x.float()
        if self.image_size is not None and x.shape[-2:] != (self.image_size, self.image_size):
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear")
        if self.training and self.image_shift:
            x = random_shift(x, self.image_shift)
        return x - 0.5

    def encode(
        self, images: Sequence[torch.Tensor], state: torch.Tensor | None, instructions: Any
    ) -> torch.Tensor:
        """Context [*B, d] from one image per camera [*B, 3, H, W], state [*B, S], instructions."""
        if len(images) != len(self.encoders):
            raise ValueError(f"expected {len(self.encoders)} camera images, got {len(images)}")
        batch_shape = images[0].shape[:-3]
        lang = self.instruction(instructions, batch_shape).reshape(-1, self.instruction.dim)
        feats = [
            enc(self._prepare(img), lang) for enc, img in zip(self.encoders, images, strict=True)
        ]  # each (N, 3C)
        if self.state_dim:
            if state is None:
                raise ValueError(f"this backbone needs {STATE_KEY} (state_dim={self.state_dim})")
            _check_state(state, self.state_dim)
            feats.append(self.state_norm(state.float()).reshape(-1, self.state_dim))
        feats.append(lang)
        context = self.out_norm(self.fusion(torch.cat(feats, dim=-1)))  # (N, d)
        return context.reshape(*batch_shape, self.dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        images = [tensordict.get(key) for key in self.cameras]
        state = tensordict.get(STATE_KEY) if self.state_dim else None
        context = self.encode(images, state, tensordict.get(INSTRUCTION_KEY))
        tensordict.set("context", context)
        return tensordict


# ---------------------------------------------------------------------------------- VLM backbone
VLM_KEYS: dict[str, tuple[str, str]] = {
    "input_ids": ("observation", "input_ids"),
    "attention_mask": ("observation", "attention_mask"),
    "pixel_values": ("observation", "pixel_values"),
    "image_grid_thw": ("observation", "image_grid_thw"),
    "mm_token_type_ids": ("observation", "mm_token_type_ids"),
}


class VLMBackbone(TensorDictModuleBase):
    """A transformers vision-language model as the backbone: pooled hidden states -> context.

    The input is **already tokenised** (this module does not run the model's processor): for a
    batch [*B] it reads ``("observation", "input_ids")`` [*B, L] (long),
    ``("observation", "attention_mask")`` [*B, L], and for image inputs
    ``("observation", "pixel_values")`` [*B, P, D] and ``("observation", "image_grid_thw")``
    [*B, I, 3] in the Qwen-VL layout (each sample's P patch rows and I image grids; the batch is
    flattened to the model's [sum P, D] / [sum I, 3]). ``("observation", "mm_token_type_ids")``
    is read if present, else derived from the config's ``image_token_id``. Produce these keys with
    the model's processor in a data transform. The last layer's hidden state at the last
    attended token (``pooling="last"``) or the masked mean (``"mean"``) is projected to
    ``"context"`` [*B, d] (linear + LayerNorm).

    LoRA: ``lora_rank=32`` wraps the model with peft on all linear modules (Table I), with
    ``lora_alpha = min(rank, 16)`` and no LoRA dropout as OpenVLA's fine-tuning script; only the
    adapters (and the projection) train. Without LoRA the model is frozen unless
    ``train_model=True``.

    Args:
        model: a transformers model (e.g. ``Qwen3VLForConditionalGeneration``) built or loaded by
            the caller; use :meth:`from_pretrained` to load one from a local folder.
        dim: context width ``d``.

    Keyword Args:
        lora_rank: LoRA rank (None: no LoRA).
        pooling: "last" or "mean".
        train_model: without LoRA, whether the model's weights train.
    """

    def __init__(
        self,
        model: nn.Module,
        dim: int,
        *,
        lora_rank: int | None = None,
        pooling: str = "last",
        train_model: bool = False,
    ) -> None:
        super().__init__()
        if pooling not in ("last", "mean"):
            raise ValueError(f"pooling must be 'last' or 'mean', got {pooling!r}")
        if lora_rank is not None and lora_rank < 1:
            raise ValueError(f"lora_rank must be >= 1 or None, got {lora_rank!r}")
        config = model.config
        text_config = getattr(config, "text_config", config)
        self.hidden_size = int(text_config.hidden_size)
        self.image_token_id = getattr(config, "image_token_id", None)
        self.dim, self.pooling, self.lora_rank = dim, pooling, lora_rank
        if lora_rank is not None:
            from peft import LoraConfig, get_peft_model

            lora = LoraConfig(
                r=lora_rank,
                lora_alpha=min(lora_rank, 16),
                lora_dropout=0.0,
                target_modules="all-linear",
                init_lora_weights="gaussian",
            )
            model = get_peft_model(model, lora)
        elif not train_model:
            model.requires_grad_(False)
        self.model = model
        self.proj = nn.Sequential(nn.Linear(self.hidden_size, dim), nn.LayerNorm(dim))
        self.in_keys = [VLM_KEYS["input_ids"], VLM_KEYS["attention_mask"]]
        self.out_keys = ["context"]

    @classmethod
    def from_pretrained(cls, path: str | Path, dim: int, **kwargs: Any) -> VLMBackbone:
        """Load the vision-language model from a local folder only (never downloads)."""
        from transformers import AutoModelForImageTextToText

        path = Path(path)
        if not path.is_dir():
            raise FileNotFoundError(f"VLM weights folder not found: {path} (no download is made)")
        model = AutoModelForImageTextToText.from_pretrained(str(path), local_files_only=True)
        return cls(model, dim, **kwargs)

    def encode(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """Context [*B, d] from tokenised inputs (the :data:`VLM_KEYS` fields, batch [*B])."""
        ids = inputs["input_ids"]
        batch_shape, seq = ids.shape[:-1], ids.shape[-1]
        mask = inputs.get("attention_mask")
        mask = torch.ones_like(ids) if mask is None else mask
        kwargs: dict[str, torch.Tensor] = {
            "input_ids": ids.reshape(-1, seq),
            "attention_mask": mask.reshape(-1, seq),
        }
        pixel_values = inputs.get("pixel_values")
        if pixel_values is not None:
            grid = inputs["image_grid_thw"]
            kwargs["pixel_values"] = pixel_values.reshape(-1, pixel_values.shape[-1])
            kwargs["image_grid_thw"] = grid.reshape(-1, grid.shape[-1])
            token_types = inputs.get("mm_token_type_ids")
            if token_types is None and self.image_token_id is not None:
                token_types = (ids == self.image_token_id).int()
            if token_types is not None:
                kwargs["mm_token_type_ids"] = token_types.reshape(-1, seq)
        out = self.model(**kwargs, output_hidden_states=True, return_dict=True)
        hidden = out.hidden_states[-1]  # (N, L, h)
        m = kwargs["attention_mask"].to(hidden.dtype)  # (N, L)
        if self.pooling == "last":
            positions = torch.arange(seq, device=hidden.device).expand_as(m)
            last = (positions * (m > 0)).argmax(dim=-1)  # (N,)
            pooled = hidden[torch.arange(hidden.shape[0], device=hidden.device), last]
        else:
            pooled = (hidden * m.unsqueeze(-1)).sum(1) / m.sum(1, keepdim=True).clamp_min(1.0)
        context = self.proj(pooled.float())  # (N, d)
        return context.reshape(*batch_shape, self.dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        inputs = {
            name: tensordict.get(key)
            for name, key in VLM_KEYS.items()
            if tensordict.get(key, None) is not None
        }
        if "input_ids" not in inputs:
            raise KeyError(
                f"VLMBackbone reads tokenised inputs {VLM_KEYS['input_ids']}; run the model's "
                "processor in a transform first"
            )
        tensordict.set("context", self.encode(inputs))
        return tensordict


# ------------------------------------------------------------------------------------ registry
@dataclass(frozen=True)
class BackboneEntry:
    """A registered backbone: how to build it from a policy config and what it reads.

    Attributes:
        name: the ``policy.backbone`` value.
        build: ``PolicyConfig -> module`` writing ``"context"``.
        pixels: reads camera images (the env must run in ``obs_mode="rgb"``).
        reads_cameras: reads the cameras named in ``PolicyConfig.cameras``.
        needs_state: needs a proprioceptive state (``state_dim >= 1``).
    """

    name: str
    build: Callable[[Any], nn.Module]
    pixels: bool
    reads_cameras: bool = False
    needs_state: bool = False


_BACKBONES: dict[str, BackboneEntry] = {}


def register_backbone(
    name: str,
    *,
    pixels: bool,
    reads_cameras: bool = False,
    needs_state: bool = False,
    overwrite: bool = False,
) -> Callable[[Callable[[Any], nn.Module]], Callable[[Any], nn.Module]]:
    """Decorator: register ``builder(config) -> module`` as backbone ``name``.

    Example:
        >>> @register_backbone("toy_state", pixels=False, needs_state=True)
        ... def _toy(config):
        ...     return StateBackbone(config.state_dim, config.dim)
        >>> "toy_state" in backbone_names()
        True
        >>> _ = _BACKBONES.pop("toy_state")

    Raises:
        ValueError: if ``name`` is taken and ``overwrite`` is False.
    """

    def decorate(builder: Callable[[Any], nn.Module]) -> Callable[[Any], nn.Module]:
        if name in _BACKBONES and not overwrite:
            raise ValueError(f"backbone {name!r} is already registered")
        _BACKBONES[name] = BackboneEntry(name, builder, pixels, reads_cameras, needs_state)
        return builder

    return decorate


def backbone_names() -> tuple[str, ...]:
    """The registered backbone names, in registration order."""
    return tuple(_BACKBONES)


def backbone_entry(name: str) -> BackboneEntry:
    """The registry entry of backbone ``name``.

    Raises:
        ValueError: naming the unknown backbone and the registered ones.
    """
    if name not in _BACKBONES:
        raise ValueError(f"backbone must be one of {backbone_names()}, got {name!r}")
    return _BACKBONES[name]


@register_backbone("state", pixels=False, needs_state=True)
def _build_state(config: Any) -> nn.Module:
    return StateBackbone(
        config.state_dim,
        config.dim,
        hidden=config.backbone_hidden,
        num_layers=config.backbone_layers,
        instruction_dim=config.instruction_dim,
        num_buckets=config.instruction_buckets,
        use_instruction=config.use_instruction,
        features=config.state_features,
        history=config.state_history,
        input_noise=config.input_noise,
    )


@register_backbone("vision_language", pixels=True, reads_cameras=True)
def _build_vision_language(config: Any) -> nn.Module:
    return VisionLanguageBackbone(
        config.state_dim,
        config.dim,
        cameras=[("observation", name) for name in config.cameras],
        channels=config.conv_channels,
        hidden=config.backbone_hidden,
        instruction_dim=config.instruction_dim,
        num_buckets=config.instruction_buckets,
        image_size=config.image_size,
        image_shift=config.image_shift,
    )


@register_backbone("vlm", pixels=True)
def _build_vlm(config: Any) -> nn.Module:
    if config.vlm_path is None:
        raise ValueError("backbone='vlm' needs vlm_path (a local folder) or a backbone= module")
    return VLMBackbone.from_pretrained(
        config.vlm_path, config.dim, lora_rank=config.lora_rank, pooling=config.vlm_pooling
    )
