"""Demonstration data for training: sequence sampling, the training view, episode splits.

:class:`DemoSequences` samples ``[B, T]`` sequences of control steps with their expert chunks
from a demonstration storage (:func:`mpcot_rl.collectors.storage.load_demos`) through TorchRL's
replay buffer and ``ActionChunkTransform``; :func:`split_episodes` makes the train/validation
split of a run. Training, the sweep's fallback path statistics and the path diagnostics all
read demonstrations through this module.

Example:
    >>> from mpcot_rl.data import split_episodes
    >>> split_episodes(10, 0.2, seed=0)[1]  # validation episode ids
    [1, 4]
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

__all__ = [
    "DemoSequences",
    "MultiTaskSequences",
    "noop_steps",
    "reference_residuals",
    "split_episodes",
    "state_reference",
]


class DemoSequences:
    """Samples training sequences ``[B, T]`` of control steps with their expert chunks.

    Args:
        storage: a demonstration storage (:func:`mpcot_rl.collectors.storage.load_demos`).
        seq_len: ``T`` control steps per sequence.
        stride: env steps between consecutive control steps.
        horizon: ``H``, the action chunk length.
        batch_size: ``B`` sequences per sample.
        episodes: if given, only these episode ids are sampled (train/validation split).
        instruction: the set's instruction (default: the first step's, if stored).
        trim_after_success: cut each episode this many steps after its first success.
        drop_noops: drop the no-op steps of each episode (:func:`noop_steps`).
        state_width: zero-pad ``("observation", "state")`` to this width (a multi-task run
            whose sets differ in state width, with ``PolicyConfig.state_pad``).
    """

    def __init__(
        self,
        storage: Any,
        *,
        seq_len: int,
        stride: int,
        horizon: int,
        batch_size: int,
        episodes: Sequence[int] | None = None,
        instruction: str | None = None,
        trim_after_success: int | None = None,
        drop_noops: bool = False,
        state_width: int | None = None,
    ) -> None:
        from torchrl.envs.transforms import ActionChunkTransform

        from mpcot_rl.collectors.storage import make_demo_replay_buffer

        for name, value in (("seq_len", seq_len), ("stride", stride), ("horizon", horizon)):
            if value < 1:
                raise ValueError(f"data.{name} must be >= 1, got {value}")
        self.seq_len, self.stride, self.horizon = seq_len, stride, horizon
        self.window = (seq_len - 1) * stride + horizon
        if instruction is None:  # older sets keep it per step only
            first = storage[:1]
            if "language_instruction" in first:
                instruction = first[0]["language_instruction"]
        storage = _training_view(
            storage,
            episodes,
            trim_after_success=trim_after_success,
            drop_noops=drop_noops,
            state_width=state_width,
        )
        self.storage = storage
        longest = int(torch.bincount(storage[:]["episode"]).max())
        if longest < self.window:
            raise ValueError(
                f"sequences of seq_len={seq_len} control steps, stride={stride} and horizon "
                f"{horizon} span {self.window} env steps, but the longest episode has {longest}: "
                "lower data.seq_len or data.stride"
            )
        self.buffer = make_demo_replay_buffer(
            storage, seq_len=self.window, num_sequences=batch_size
        )
        self.chunker = ActionChunkTransform(horizon)
        self._steps = torch.arange(seq_len) * stride  # control-step offsets inside the window
        self.instruction = instruction

    def sample(self) -> TensorDictBase:
        """One batch ``[B, T]`` with the expert chunk [B, T, H, A] and ``action_is_pad``."""
        window = self.buffer.sample()  # (B, window)
        window = self.chunker(
            window.to_tensordict() if hasattr(window, "to_tensordict") else window
        )
        batch = window[:, self._steps]
        if self.instruction is not None:
            batch.set_non_tensor("language_instruction", self.instruction)
        return batch

    def column(self, key: Any) -> torch.Tensor:
        """One entry over every step this sampler draws from, ``[N, ...]`` (for statistics)."""
        return self.storage[:].get(key)


class MultiTaskSequences:
    """Samples ``[B, T]`` sequences from several demonstration sets, each with its instruction.

    One :class:`DemoSequences` per set; every batch holds a fixed share of each set (largest
    remainders of ``B`` over the sets' step counts, at least one sequence each), concatenated
    on the batch dimension with a ``[B, T]`` ``"language_instruction"`` stack, so that one
    language-conditioned policy learns every task (LIBERO's multi-task suites, a ManiSkill
    suite). The sets must agree on the entries they hold.

    Args:
        parts: one sampler per set (built with ``batch_size`` = its share, see :meth:`shares`).

    Examples:
        >>> MultiTaskSequences.shares([300, 100], batch_size=8)
        [6, 2]
    """

    def __init__(self, parts: Sequence[DemoSequences]) -> None:
        if not parts:
            raise ValueError("MultiTaskSequences needs at least one demonstration set")
        missing = [i for i, p in enumerate(parts) if p.instruction is None]
        if missing:
            raise ValueError(
                f"demonstration sets {missing} record no instruction; a multi-task policy tells "
                "its tasks apart by the instruction"
            )
        self.parts = list(parts)
        self._keep: list | None = None  # the entries every set's batches share (first sample)

    @staticmethod
    def shares(sizes: Sequence[int], batch_size: int) -> list[int]:
        """How many of ``batch_size`` sequences each set gives (proportional, each >= 1)."""
        if batch_size < len(sizes):
            raise ValueError(
                f"optim.batch_size={batch_size} is smaller than the {len(sizes)} demonstration "
                "sets of a multi-task run: every batch holds at least one sequence of each"
            )
        total = float(sum(sizes))
        spare = batch_size - len(sizes)
        raw = [spare * n / total for n in sizes]
        out = [1 + math.floor(r) for r in raw]
        order = sorted(range(len(sizes)), key=lambda i: raw[i] - math.floor(raw[i]), reverse=True)
        for i in order[: batch_size - sum(out)]:
            out[i] += 1
        return out

    def sample(self) -> TensorDictBase:
        """One batch ``[B, T]`` of every set's share, instructions per sequence."""
        from tensordict import NonTensorStack

        batches, texts = [], []
        for part in self.parts:
            batch = part.sample()
            batch = batch.exclude("language_instruction")
            batches.append(batch)
            texts += [[part.instruction] * batch.shape[1]] * batch.shape[0]
        keep = self._shared_keys(batches)
        out = torch.cat([b.select(*keep) for b in batches], 0)
        out.set("language_instruction", NonTensorStack.from_list(texts))
        return out

    def _shared_keys(self, batches: Sequence[TensorDictBase]) -> list:
        """Leaf keys every set has with the same per-step shape (task-specific entries such as
        each task's own source state vector, ``("privileged", "state")``, are left out)."""
        if self._keep is None:
            first = batches[0]
            keep = []
            for key in first.keys(include_nested=True, leaves_only=True):
                shape = first.get(key).shape[2:]
                if all(
                    key in b.keys(True, True) and b.get(key).shape[2:] == shape for b in batches
                ):
                    keep.append(key)
            self._keep = keep
        return self._keep

    def column(self, key: Any) -> torch.Tensor:
        """One entry over every set's steps, ``[N, ...]``; episode ids are made distinct."""
        values = [p.column(key) for p in self.parts]
        if key == "episode":
            offset, shifted = 0, []
            for v in values:
                shifted.append(v + offset)
                offset += int(v.max()) + 1
            values = shifted
        return torch.cat(values, 0)


def noop_steps(action: torch.Tensor, episode: torch.Tensor, tol: float = 1e-4) -> torch.Tensor:
    """Which steps are no-ops: no arm motion and the same gripper command as the step before.

    OpenVLA's filter for its LIBERO data (a policy cloned from demonstrations that pause, e.g.
    while the gripper closes, sees the same observation for several steps followed by different
    actions and can stall there for ever): a step is a no-op when the norm of its arm dimensions
    (all but the last, the gripper) is below ``tol`` and its gripper command equals the
    previous step's in the same episode. The first and the last step of an episode are never
    no-ops (the last one carries the episode's end). For single-arm relative (delta) actions
    with the gripper last.

    Args:
        action: ``[N, A]`` actions of consecutive steps.
        episode: ``[N]`` episode ids of the steps.
        tol: largest arm-action norm of a no-op.

    Examples:
        >>> a = torch.tensor([[0.5, -1.0], [0.0, 1.0], [0.0, 1.0], [0.0, 1.0], [0.3, 1.0]])
        >>> noop_steps(a, torch.zeros(5, dtype=torch.long)).tolist()
        [False, False, True, True, False]
    """
    still = action[:, :-1].norm(dim=-1) < tol
    same_gripper = torch.zeros_like(still)
    same_gripper[1:] = (action[1:, -1] == action[:-1, -1]) & (episode[1:] == episode[:-1])
    not_last = torch.zeros_like(still)
    not_last[:-1] = episode[1:] == episode[:-1]
    return still & same_gripper & not_last


def state_reference(state: torch.Tensor, indices: Sequence[int], action_dim: int) -> torch.Tensor:
    """The per-dimension action reference ``[*B, A]`` read from raw states ``[*B, S]``.

    Action dim ``i < len(indices)`` gets ``state[..., indices[i]]``; an index of ``-1`` and the
    dims past ``len(indices)`` get 0 (no reference: the gripper, say).

    Examples:
        >>> state_reference(torch.tensor([[1.0, 2.0, 3.0]]), [2, -1, 0], action_dim=4)
        tensor([[3., 0., 1., 0.]])
    """
    state = state.float()
    reference = state.new_zeros(*state.shape[:-1], action_dim)
    for dim, index in enumerate(indices):
        if index >= 0:
            reference[..., dim] = state[..., index]
    return reference


def reference_residuals(
    action: torch.Tensor,
    state: torch.Tensor,
    episode: torch.Tensor,
    indices: Sequence[int],
    horizon: int,
) -> torch.Tensor:
    """Every chunk step's action relative to the chunk's first state, [N', A].

    For each step ``t`` and offset ``h < horizon`` inside the same episode: ``a_{t+h}`` minus
    :func:`state_reference` of ``s_t`` (the targets of a policy with
    ``PolicyConfig.action_reference``; the normaliser is fit to these).

    Args:
        action: actions [N, A], episodes stored one after another.
        state: raw states [N, S] of the same steps.
        episode: episode id per step [N].
        indices: the state entry per leading action dim (``-1``: none).
        horizon: the chunk length H.

    Examples:
        >>> a = torch.tensor([[1.0], [2.0], [5.0]])
        >>> s = torch.tensor([[0.5], [1.5], [4.0]])
        >>> reference_residuals(a, s, torch.tensor([0, 0, 1]), [0], horizon=2).squeeze(-1)
        tensor([0.5000, 0.5000, 1.0000, 1.5000])
    """
    if horizon < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    reference = state_reference(state, indices, action.shape[-1])
    out = []
    for h in range(horizon):
        same = episode[h:] == episode[: episode.numel() - h]  # (N - h,) steps t with t + h valid
        out.append((action[h:].float() - reference[: action.shape[0] - h])[same])
    return torch.cat(out)


def _training_view(
    storage: Any,
    episodes: Sequence[int] | None,
    *,
    trim_after_success: int | None = None,
    drop_noops: bool = False,
    state_width: int | None = None,
) -> Any:
    """The rows to sample from, without per-step strings, in memory unless they hold images.

    Instructions are constant per demonstration set and come from its metadata: indexing a
    stack of per-step strings costs more than the whole model step on CPU. State-only sets are
    small (kilobytes per episode) and are copied out of the memmap, which makes indexing cheap;
    sets with images stay memory-mapped. ``("observation", "state_history")`` ``[s_{t-1}; s_t]``
    is added (``s_{-1} = s_0``, as TorchRL's ``CatFrames`` pads at a reset). With
    ``trim_after_success=n`` each episode is cut ``n`` steps after its first success; with
    ``drop_noops`` the :func:`noop_steps` are removed (before the history is built, so that
    ``s_{t-1}`` is the previous kept step).
    """
    from torchrl.data import TensorStorage

    data = storage[:] if not isinstance(storage, TensorDictBase) else storage
    data = data.exclude("language_instruction")
    if episodes is not None:
        data = data[torch.isin(data["episode"], torch.as_tensor(list(episodes)))]
    keys = data.keys(include_nested=True, leaves_only=True)
    if not any(k in keys for k in (("observation", "image"), ("observation", "wrist_image"))):
        data = data.to_tensordict()
    if trim_after_success is not None:
        data = _trim_after_success(data, int(trim_after_success))
    if drop_noops:
        data = data[~noop_steps(data["action"], data["episode"])]
    if ("observation", "state") in keys:
        state = data["observation", "state"]
        if state_width is not None and state.shape[-1] < state_width:
            state = torch.nn.functional.pad(state, (0, state_width - state.shape[-1]))
            data["observation", "state"] = state
        first = torch.ones(data.shape[0], dtype=torch.bool)
        first[1:] = data["episode"][1:] != data["episode"][:-1]
        prev = torch.where(first.unsqueeze(-1), state, state.roll(1, dims=0))
        data["observation", "state_history"] = torch.cat([prev, state], dim=-1)
    return TensorStorage(data)


def _trim_after_success(data: TensorDictBase, n: int) -> TensorDictBase:
    """Drops the steps more than ``n`` after each episode's first success; marks the new end."""
    if n < 0:
        raise ValueError(f"data.trim_after_success must be >= 0 or null, got {n}")
    episode, frame = data["episode"], data["frame"]
    success = data["next", "success"].reshape(-1)
    keep = torch.ones_like(success)
    last = torch.zeros_like(success)
    for ep in torch.unique(episode):
        rows = (episode == ep).nonzero().squeeze(-1)
        hits = rows[success[rows]]
        if hits.numel():
            cut = int(frame[hits[0]]) + n
            keep[rows] = frame[rows] <= cut
            last[rows[frame[rows] == min(cut, int(frame[rows].max()))]] = True
    data = data[keep]
    done = data["next", "done"] | last[keep].unsqueeze(-1)
    data["next", "done"] = done
    data["next", "terminated"] = data["next", "terminated"] | last[keep].unsqueeze(-1)
    return data


def split_episodes(num_episodes: int, val_fraction: float, seed: int) -> tuple[list, list]:
    """Splits episode ids into train and validation sets (validation never empty if possible)."""
    if not 0.0 <= val_fraction < 1.0:
        raise ValueError(f"data.val_fraction must be in [0, 1), got {val_fraction}")
    ids = torch.randperm(num_episodes, generator=torch.Generator().manual_seed(seed)).tolist()
    n_val = min(num_episodes - 1, math.ceil(val_fraction * num_episodes)) if val_fraction else 0
    return sorted(ids[n_val:]), sorted(ids[:n_val])
