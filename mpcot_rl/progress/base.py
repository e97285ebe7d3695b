"""The progress-evaluator interface: candidates in, ``progress`` in [0, 1] and validity out."""

from __future__ import annotations

import abc
import logging
from collections.abc import Callable, Sequence
from typing import Any

import torch
from tensordict import NonTensorData, NonTensorStack, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

__all__ = [
    "EvaluatorBuilder",
    "EvaluatorInputs",
    "PerStateEvaluator",
    "ProgressEvaluator",
    "build_evaluator",
    "evaluator_names",
    "gather_inputs",
    "register_evaluator",
    "select_state",
]

logger = logging.getLogger(__name__)

#: A flattened view of the keys an evaluator reads: each key maps to a tensor ``[N, ...]`` or,
#: for non-tensor entries (strings such as the instruction), a list of N Python objects.
EvaluatorInputs = dict[NestedKey, Any]


#: ``builder(task, control_mode, path) -> evaluator``: ``path`` is ``loss.evaluator_path``.
EvaluatorBuilder = Callable[[str, str | None, str | None], "ProgressEvaluator | torch.nn.Module"]
_EVALUATORS: dict[str, EvaluatorBuilder] = {}


def register_evaluator(
    name: str, *, overwrite: bool = False
) -> Callable[[EvaluatorBuilder], EvaluatorBuilder]:
    """Decorator: register a progress-evaluator builder as ``loss.evaluator=<name>``.

    Example:
        >>> @register_evaluator("toy")
        ... def _toy(task, control_mode, path):
        ...     return None
        >>> "toy" in evaluator_names()
        True
        >>> _ = _EVALUATORS.pop("toy")

    Raises:
        ValueError: if ``name`` is taken and ``overwrite`` is False.
    """

    def decorate(builder: EvaluatorBuilder) -> EvaluatorBuilder:
        if name in _EVALUATORS and not overwrite:
            raise ValueError(f"progress evaluator {name!r} is already registered")
        _EVALUATORS[name] = builder
        return builder

    return decorate


def evaluator_names() -> tuple[str, ...]:
    """The registered progress evaluators (``loss.evaluator`` also accepts ``none``)."""
    return tuple(_EVALUATORS)


def build_evaluator(
    name: str, task: str, control_mode: str | None = None, path: str | None = None
) -> torch.nn.Module:
    """Builds the registered evaluator ``name`` for ``task``.

    Raises:
        ValueError: naming the unknown evaluator and the registered ones.
    """
    if name not in _EVALUATORS:
        raise ValueError(
            f"loss.evaluator must be one of {[*evaluator_names(), 'none']}, got {name!r}"
        )
    return _EVALUATORS[name](task, control_mode, path)


def _flatten(value: Any, depth: int) -> list[Any]:
    if depth == 0:
        return [value]
    return [x for row in value for x in _flatten(row, depth - 1)]


def gather_inputs(
    td: TensorDictBase, keys: Sequence[NestedKey], batch: torch.Size, *, strict: bool = True
) -> EvaluatorInputs:
    """Read ``keys`` from ``td`` with the leading ``batch`` dims flattened to one dim ``N``.

    Args:
        td: input TensorDict whose batch starts with ``batch``.
        keys: keys to read.
        batch: the state batch shape (``td.batch_size``).
        strict: raise ``KeyError`` for a missing key (else it is left out).

    Returns:
        ``{key: tensor [N, ...] or list of N objects}`` (non-tensor entries, e.g. the
        instruction, become lists).
    """
    batch = torch.Size(batch)
    n = int(batch.numel())
    out: EvaluatorInputs = {}
    for key in keys:
        if key not in td.keys(True):
            if strict:
                raise KeyError(f"progress evaluator input {key!r} is missing")
            continue
        value = td.get(key)
        if isinstance(value, Tensor):
            out[key] = value.reshape(n, *value.shape[len(batch) :])
        elif isinstance(value, str):
            out[key] = [value] * n
        elif isinstance(value, (NonTensorData, NonTensorStack)):
            out[key] = _flatten(value.tolist(), len(batch))
        else:
            out[key] = _flatten(list(value), len(batch)) if len(batch) else [value]
    return out


class ProgressEvaluator(TensorDictModuleBase, abc.ABC):
    """Scores each candidate chunk's expected task progress, without rollout.

    Subclasses implement :meth:`score` on flattened inputs. Calling the evaluator on a TensorDict
    of batch ``[*B]`` reads ``candidates_key`` ``[*B, M, H, A]`` and the subclass's
    :attr:`state_keys`, and writes ``("paths", "progress")`` (float in [0, 1]) and
    ``("paths", "progress_valid")`` (bool), both ``[*B, M]``, in place. Scores are clipped to
    [0, 1]; non-finite scores are invalid. An exception raised by :meth:`score` never propagates:
    the affected entries become invalid, and ``num_errors`` / ``num_invalid`` count what happened
    (training goes on; the estimator gives invalid entries progress reward 0).

    Attributes:
        state_keys: the keys that describe the current state (what the cache hashes).
        optional_keys: further state keys read when present.
        num_errors: exceptions caught so far.
        num_invalid: candidate entries marked invalid so far (errors and unparsable answers).
        num_scored: candidate entries processed so far.

    Args:
        candidates_key: where the candidate chunks are.
        progress_key: where to write progress.
        valid_key: where to write validity.
    """

    state_keys: tuple[NestedKey, ...] = ()
    optional_keys: tuple[NestedKey, ...] = ()

    def __init__(
        self,
        *,
        candidates_key: NestedKey = ("paths", "chunk"),
        progress_key: NestedKey = ("paths", "progress"),
        valid_key: NestedKey = ("paths", "progress_valid"),
    ) -> None:
        super().__init__()
        self.candidates_key = candidates_key
        self.progress_key = progress_key
        self.valid_key = valid_key
        self.in_keys = [candidates_key, *self.state_keys, *self.optional_keys]
        self.out_keys = [progress_key, valid_key]
        self.num_errors = 0
        self.num_invalid = 0
        self.num_scored = 0

    @abc.abstractmethod
    def score(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        """Score flattened states.

        Args:
            inputs: :func:`gather_inputs` of :attr:`in_keys`; ``inputs[candidates_key]`` is
                ``[N, M, H, A]``.

        Returns:
            ``(progress [N, M] float, valid [N, M] bool)``; progress need not be clipped.
        """

    def gather(self, tensordict: TensorDictBase) -> EvaluatorInputs:
        """The flattened inputs of ``tensordict`` (required keys strictly, optional ones if set)."""
        batch = tensordict.batch_size
        inputs = gather_inputs(tensordict, [self.candidates_key, *self.state_keys], batch)
        inputs.update(gather_inputs(tensordict, self.optional_keys, batch, strict=False))
        return inputs

    def _record_error(self, err: BaseException, what: str) -> None:
        self.num_errors += 1
        logger.warning("%s failed (%s: %s); its entries are invalid", what, type(err).__name__, err)

    def evaluate(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        """:meth:`score` with clipping, validity of non-finite scores, and error isolation."""
        cand = inputs[self.candidates_key]
        n, m = cand.shape[:2]
        try:
            progress, valid = self.score(inputs)
            progress = torch.as_tensor(progress, dtype=torch.float32).reshape(n, m)
            valid = torch.as_tensor(valid, dtype=torch.bool).reshape(n, m)
        except Exception as err:  # evaluators never crash training
            self._record_error(err, type(self).__name__)
            progress = torch.zeros(n, m)
            valid = torch.zeros(n, m, dtype=torch.bool)
        valid = valid & torch.isfinite(progress)
        progress = torch.where(
            valid, progress.nan_to_num(0.0).clamp(0.0, 1.0), torch.zeros_like(progress)
        )
        self.num_invalid += int((~valid).sum())
        self.num_scored += valid.numel()
        return progress, valid

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write progress and validity for every candidate of every state of ``tensordict``."""
        batch = tensordict.batch_size
        cand = tensordict.get(self.candidates_key)
        n_paths = cand.shape[len(batch)]
        try:
            inputs = self.gather(tensordict)
        except Exception as err:
            self._record_error(err, f"{type(self).__name__} input gathering")
            n = int(batch.numel())
            self.num_invalid += n * n_paths
            self.num_scored += n * n_paths
            progress = torch.zeros(*batch, n_paths, device=cand.device)
            tensordict.set(self.progress_key, progress)
            tensordict.set(self.valid_key, torch.zeros_like(progress, dtype=torch.bool))
            return tensordict
        progress, valid = self.evaluate(inputs)
        tensordict.set(self.progress_key, progress.reshape(*batch, n_paths).to(cand.device))
        tensordict.set(self.valid_key, valid.reshape(*batch, n_paths).to(cand.device))
        return tensordict

    def stats(self) -> dict[str, int]:
        """Counters: ``errors``, ``invalid``, ``scored``."""
        return {"errors": self.num_errors, "invalid": self.num_invalid, "scored": self.num_scored}


def select_state(inputs: EvaluatorInputs, i: int) -> EvaluatorInputs:
    """State ``i`` of flattened inputs as a batch of one."""
    return {k: v[i : i + 1] if isinstance(v, Tensor) else [v[i]] for k, v in inputs.items()}


class PerStateEvaluator(ProgressEvaluator):
    """An evaluator that scores one state at a time (a VLM call, a simulator restore).

    Subclasses implement :meth:`score_state`; an exception there invalidates only that state's
    candidates (and is counted).
    """

    @abc.abstractmethod
    def score_state(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        """Score the ``M`` candidates of one state (inputs with ``N = 1``): ``([M], [M])``."""

    def score(self, inputs: EvaluatorInputs) -> tuple[Tensor, Tensor]:
        cand = inputs[self.candidates_key]
        n, m = cand.shape[:2]
        progress = torch.zeros(n, m)
        valid = torch.zeros(n, m, dtype=torch.bool)
        for i in range(n):
            try:
                p, v = self.score_state(select_state(inputs, i))
                progress[i] = torch.as_tensor(p, dtype=torch.float32).reshape(m)
                valid[i] = torch.as_tensor(v, dtype=torch.bool).reshape(m)
            except Exception as err:
                self._record_error(err, f"{type(self).__name__} on state {i}")
        return progress, valid
