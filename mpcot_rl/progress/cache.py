"""A cache so that each (state, candidate) pair is scored once."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from typing import Any

import torch
from torch import Tensor

from .base import EvaluatorInputs, ProgressEvaluator, select_state

__all__ = ["CachedEvaluator", "hash_value"]


def hash_value(value: Any, *, decimals: int = 4) -> bytes:
    """A stable digest of a tensor (rounded to ``decimals``), a string or a nested list of them.

    Floating tensors are rounded to ``decimals`` decimal places first, so two values that differ
    by float noise below that resolution hash the same; integer and bool tensors (e.g. uint8
    images) are hashed exactly. Shape and dtype are part of the digest.
    """
    h = hashlib.blake2b(digest_size=16)

    def feed(v: Any) -> None:
        if isinstance(v, Tensor):
            t = v.detach().cpu()
            if t.is_floating_point():
                t = torch.round(t.double() * 10**decimals).to(torch.int64)
            t = t.contiguous()
            h.update(f"{tuple(t.shape)}{t.dtype}".encode())
            h.update(t.numpy().tobytes())
        elif isinstance(v, (list, tuple)):
            h.update(b"[")
            for x in v:
                feed(x)
            h.update(b"]")
        else:
            h.update(repr(v).encode())

    feed(value)
    return h.digest()


class CachedEvaluator(ProgressEvaluator):
    """Wraps an evaluator so that a (state, candidate) pair is scored once.

    The state is identified by the wrapped evaluator's ``state_keys`` (its inputs other than the
    candidates), the candidate by its chunk, both through :func:`hash_value` on rounded values.
    Only the candidates a state has not seen are passed on, one state at a time. Results of
    calls that raised are not cached (the entries are invalid and counted, as for any
    evaluator); deterministic invalid answers (unparsable text) are cached like valid ones.

    Args:
        evaluator: the evaluator to wrap.
        decimals: rounding applied before hashing floating tensors.
        max_entries: least-recently-used entries beyond this are dropped.

    Attributes:
        hits: entries answered from the cache.
        misses: entries passed to the wrapped evaluator.

    Examples:
        >>> from tensordict import TensorDict
        >>> from mpcot_rl.progress import PrivilegedProgressEvaluator
        >>> ev = CachedEvaluator(PrivilegedProgressEvaluator("PickCube"))
        >>> pose = torch.tensor([0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0])
        >>> td = TensorDict({
        ...     "privileged": {"tcp_pose": pose, "obj_pose": pose, "goal_pose": pose,
        ...                    "is_grasped": torch.tensor([False])},
        ...     "paths": TensorDict({"chunk": torch.zeros(2, 8, 4)}, [2]),
        ... }, [])
        >>> _ = ev(td); _ = ev(td)
        >>> ev.hits, ev.misses
        (2, 2)
    """

    def __init__(
        self, evaluator: ProgressEvaluator, *, decimals: int = 4, max_entries: int = 100_000
    ) -> None:
        self.state_keys = tuple(evaluator.state_keys)
        self.optional_keys = tuple(evaluator.optional_keys)
        super().__init__(
            candidates_key=evaluator.candidates_key,
            progress_key=evaluator.progress_key,
            valid_key=evaluator.valid_key,
        )
        self.evaluator = evaluator
        self.decimals = int(decimals)
        self.max_entries = int(max_entries)
        self._cache: OrderedDict[bytes, tuple[float, bool]] = OrderedDict()
        self.hits = 0
        self.misses = 0

    def __len__(self) -> int:
        return len(self._cache)

    def clear(self) -> None:
        """Forget every cached score."""
        self._cache.clear()

    def _state_hash(self, inputs: EvaluatorInputs) -> bytes:
        keys = [*self.state_keys, *self.optional_keys]
        return hash_value([(k, inputs[k]) for k in keys if k in inputs], decimals=self.decimals)

    def score(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        cand = inputs[self.candidates_key]  # (N, M, H, A)
        n, m = cand.shape[:2]
        progress = torch.zeros(n, m)
        valid = torch.zeros(n, m, dtype=torch.bool)
        for i in range(n):
            one = select_state(inputs, i)
            s_hash = self._state_hash(one)
            keys = [s_hash + hash_value(cand[i, j], decimals=self.decimals) for j in range(m)]
            missing = []
            for j, key in enumerate(keys):
                hit = self._cache.get(key)
                if hit is None:
                    missing.append(j)
                else:
                    self._cache.move_to_end(key)
                    progress[i, j], valid[i, j] = hit
            self.hits += m - len(missing)
            if not missing:
                continue
            self.misses += len(missing)
            sub = dict(one)
            sub[self.candidates_key] = cand[i, missing].unsqueeze(0)  # (1, M', H, A)
            errors_before = self.evaluator.num_errors
            p, v = self.evaluator.evaluate(sub)  # clipped, never raises
            failed = self.evaluator.num_errors > errors_before
            self.num_errors += self.evaluator.num_errors - errors_before
            for col, j in enumerate(missing):
                progress[i, j], valid[i, j] = p[0, col], v[0, col]
                if not failed:
                    self._cache[keys[j]] = (float(p[0, col]), bool(v[0, col]))
            while len(self._cache) > self.max_entries:
                self._cache.popitem(last=False)
        return progress, valid
