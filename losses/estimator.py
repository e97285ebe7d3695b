"""Per-path rewards, returns and advantages as a TensorDict module (DESIGN.md point 6).

The branch reward is a list of terms, each a ``(name, function, beta)``
(:class:`RewardTerm`): the estimator evaluates every term with a non-zero beta on the same
:class:`RewardInputs`, writes it at ``("paths", "reward_<name>")`` and sums ``beta * r``. The
paper's terms are registered under ``"act"``, ``"prog"`` and ``"end"`` (plus ``"grip"``, the
gripper scored apart in physical units); :func:`default_reward_terms` lists them. A new reward is
one function (``register_reward_term("name")``) and one entry of ``reward_terms`` (in the
training config: ``loss.reward_terms: [{name: ..., beta: ...}]``).
"""

from __future__ import annotations

import importlib
import logging
import math
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor

from mpcot_rl import functional as F

__all__ = [
    "DEFAULT_GAMMA",
    "REWARD_FUNCTIONS",
    "PathRewardEstimator",
    "RewardFn",
    "RewardInputs",
    "RewardTerm",
    "action_consistency_term",
    "default_reward_terms",
    "endpoint_consistency_term",
    "gripper_consistency_term",
    "progress_term",
    "register_reward_term",
]

logger = logging.getLogger(__name__)

#: Return discount. The paper does not state gamma. Path codes are held fixed over a training
#: sequence, so path m is the same hypothesis at every control step and its return should credit
#: it for staying consistent with the expert over the next few chunks. 0.9 gives an effective
#: horizon of 1 / (1 - 0.9) = 10 control steps = 80 env steps at H = 8, about one PickCube
#: demonstration (78 steps on average, PLATFORM.md), while keeping the current step's reward
#: dominant (weight 1 against 0.9**l for step t + l). ``gamma=0`` trains on immediate rewards.
DEFAULT_GAMMA = 0.9


# ------------------------------------------------------------------------------ reward terms
@dataclass(frozen=True)
class RewardInputs:
    """What a reward term sees: one batch of decoded branches and its expert chunks.

    Attributes:
        candidates: compared candidate chunks ``[*B, M, H, A']``: after the estimator's
            ``action_transform`` and, with ``action_scale``, in physical units with the
            zero-scale dimensions (e.g. the gripper) left out.
        expert: the expert chunks in the same units ``[*B, H, A']``.
        pad: padded expert steps ``[*B, H]`` (``True`` = padded; all ``False`` when the batch has
            no mask).
        raw_candidates: candidates after ``action_transform`` only, every dimension
            ``[*B, M, H, A]`` (the gripper term reads its dimension here).
        raw_expert: the expert chunks after ``action_transform`` only ``[*B, H, A]``.
        tensordict: the estimator's input, for terms that read other entries (progress,
            privileged state); a term must not write into it.
        estimator: the estimator evaluating the term, for its settings (``cumulative``,
            ``endpoint_scale``, ``gripper_index``) and :meth:`PathRewardEstimator.read_progress`.
    """

    candidates: Tensor
    expert: Tensor
    pad: Tensor
    raw_candidates: Tensor
    raw_expert: Tensor
    tensordict: TensorDictBase
    estimator: PathRewardEstimator

    @property
    def path_shape(self) -> torch.Size:
        """``[*B, M]``: the shape every term returns."""
        return self.candidates.shape[:-2]


#: A reward term's function: ``fn(inputs) -> [*B, M]`` per-path rewards, or ``None`` when the term
#: does not apply to the batch (it is then written as zeros and left out of the sum).
RewardFn = Callable[[RewardInputs], Tensor | None]


class RewardTerm(NamedTuple):
    """One term of the composite branch reward, ``beta * fn(inputs)``.

    Attributes:
        name: the term's name; it is written at ``("paths", f"reward_{name}")``.
        fn: a :data:`RewardFn`, or the name of a registered one (:data:`REWARD_FUNCTIONS`), or a
            ``"module:function"`` import path.
        beta: the term's weight; 0 switches it off (its function is then not called).
    """

    name: str
    fn: RewardFn | str
    beta: float = 1.0


def action_consistency_term(inputs: RewardInputs) -> Tensor:
    """``r_act``: :func:`~mpcot_rl.functional.masked_action_consistency_reward`."""
    return F.masked_action_consistency_reward(
        inputs.candidates, inputs.expert, inputs.pad, cumulative=inputs.estimator.cumulative
    )


def progress_term(inputs: RewardInputs) -> Tensor | None:
    """``r_prog``: standardised progress (:func:`~mpcot_rl.functional.standardize_progress`).

    Progress is read from the input or produced by the estimator's ``progress_evaluator``; with
    neither, the term does not apply (``None``).
    """
    progress = inputs.estimator.read_progress(inputs.tensordict, inputs.path_shape)
    if progress is None:
        return None
    scores, valid = progress
    return F.standardize_progress(scores.to(inputs.candidates.dtype), valid)


def endpoint_consistency_term(inputs: RewardInputs) -> Tensor:
    """``r_end``: :func:`~mpcot_rl.functional.masked_endpoint_consistency_reward`."""
    est = inputs.estimator
    return F.masked_endpoint_consistency_reward(
        inputs.candidates,
        inputs.expert,
        inputs.pad,
        scale=est.endpoint_scale,
        cumulative=est.cumulative,
    )


def gripper_consistency_term(inputs: RewardInputs) -> Tensor | None:
    """``r_grip``: :func:`~mpcot_rl.functional.masked_gripper_consistency_reward` on the
    estimator's ``gripper_index`` dimension (``None`` without one)."""
    g = inputs.estimator.gripper_index
    if g is None:
        return None
    return F.masked_gripper_consistency_reward(
        inputs.raw_candidates[..., g], inputs.raw_expert[..., g], inputs.pad
    )


#: Reward functions by name, for :class:`RewardTerm` entries (and config lines) that name them.
REWARD_FUNCTIONS: dict[str, RewardFn] = {
    "act": action_consistency_term,
    "prog": progress_term,
    "end": endpoint_consistency_term,
    "grip": gripper_consistency_term,
}


def register_reward_term(
    name: str, fn: RewardFn | None = None, *, replace: bool = False
) -> RewardFn | Callable[[RewardFn], RewardFn]:
    """Register a reward function under ``name`` (directly or as a decorator).

    Args:
        name: the name :class:`RewardTerm` entries and config lines use.
        fn: the function; omitted, a decorator is returned.
        replace: allow replacing a function already registered under ``name``.

    Returns:
        ``fn`` (or the decorator).

    Raises:
        ValueError: ``name`` is taken by another function and ``replace`` is ``False``.

    Examples:
        >>> @register_reward_term("doc_bonus", replace=True)
        ... def doc_bonus(inputs):
        ...     return torch.ones(inputs.path_shape)
        >>> REWARD_FUNCTIONS["doc_bonus"] is doc_bonus
        True
    """

    def add(f: RewardFn) -> RewardFn:
        known = REWARD_FUNCTIONS.get(name)
        if known is not None and known is not f and not replace:
            raise ValueError(f"a reward function is already registered as {name!r}: {known!r}")
        REWARD_FUNCTIONS[name] = f
        return f

    return add if fn is None else add(fn)


def default_reward_terms(
    *,
    beta_act: float = 1.0,
    beta_prog: float = 1.0,
    beta_end: float = 1.0,
    beta_grip: float = 1.0,
) -> list[RewardTerm]:
    """The paper's terms (eq. 10) plus the gripper term, in their summation order.

    ``grip`` only applies when the estimator has a ``gripper_index``.

    Examples:
        >>> [(t.name, t.beta) for t in default_reward_terms(beta_prog=0.0)]
        [('act', 1.0), ('prog', 0.0), ('end', 1.0), ('grip', 1.0)]
    """
    return [
        RewardTerm("act", action_consistency_term, float(beta_act)),
        RewardTerm("prog", progress_term, float(beta_prog)),
        RewardTerm("end", endpoint_consistency_term, float(beta_end)),
        RewardTerm("grip", gripper_consistency_term, float(beta_grip)),
    ]


def _resolve(fn: RewardFn | str) -> RewardFn:
    if not isinstance(fn, str):
        if not callable(fn):
            raise TypeError(f"a reward term's function must be callable, got {fn!r}")
        return fn
    if fn in REWARD_FUNCTIONS:
        return REWARD_FUNCTIONS[fn]
    if ":" in fn:
        module, _, attr = fn.partition(":")
        return getattr(importlib.import_module(module), attr)
    raise ValueError(
        f"no reward function registered as {fn!r} (registered: {sorted(REWARD_FUNCTIONS)}); "
        "register one with register_reward_term or give a 'module:function' path"
    )


def _as_terms(terms: Iterable[RewardTerm | tuple]) -> tuple[RewardTerm, ...]:
    out: list[RewardTerm] = []
    for term in terms:
        name, fn, beta = RewardTerm(*term)
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"a reward term's name must be an identifier, got {name!r}")
        if not math.isfinite(float(beta)):
            raise ValueError(f"reward term {name!r} has a non-finite beta {beta}")
        out.append(RewardTerm(name, _resolve(fn), float(beta)))
    names = [t.name for t in out]
    if len(set(names)) != len(names):
        raise ValueError(f"reward term names must be unique, got {names}")
    return tuple(out)


# ------------------------------------------------------------------------------ the estimator
class PathRewardEstimator(TensorDictModuleBase):
    """Scores every decoded branch and turns the scores into returns and advantages.

    For each state of a ``[*B, T]`` batch of sequences and each path m:

    .. math::
        r_{t,m} &= \\sum_i \\beta_i r^{(i)}_{t,m}
        \\quad \\text{(default: } \\beta_a r^{act} + \\beta_p r^{prog} + \\beta_s r^{end}
        \\text{)} \\\\
        R_{t,m} &= \\sum_{l \\ge t} \\gamma^{l-t} r_{l,m} \\ \\text{(within the episode)}, \\qquad
        A_{t,m} = R_{t,m} - \\frac{1}{M} \\sum_j R_{t,j}

    with the terms of ``reward_terms`` (default :func:`default_reward_terms`:
    :func:`~mpcot_rl.functional.masked_action_consistency_reward`,
    :func:`~mpcot_rl.functional.standardize_progress`,
    :func:`~mpcot_rl.functional.masked_endpoint_consistency_reward` and, with
    ``gripper_index``, :func:`~mpcot_rl.functional.masked_gripper_consistency_reward`).
    Everything written is detached. Like TorchRL's value estimators (``GAE``), it writes into the
    TensorDict it is given and returns it; the last batch dimension is time (a batch with no batch
    dims is one state). :meth:`MPCoTLoss.make_value_estimator
    <mpcot_rl.losses.MPCoTLoss.make_value_estimator>` builds one for a loss.

    Keys read (defaults, remappable with :meth:`set_keys`): ``("paths", "chunk")`` candidates
    ``[*B, M, H, A]`` and ``("vla_action", "chunk")`` expert ``[*B, H, A]`` (env units; see
    ``action_transform``), ``"action_is_pad"`` ``[*B, H]`` (optional), ``("paths", "progress")``
    and ``("paths", "progress_valid")`` ``[*B, M]`` (produced by ``progress_evaluator`` when
    missing), ``("next", "done")`` ``[*B, 1]`` (optional). Keys written under ``"paths"``
    (``[*B, M]``): ``reward_<name>`` for every term (``reward_act``, ``reward_prog``,
    ``reward_end``, ``reward_grip`` by default; zeros for a term that is off or does not apply),
    ``reward``, ``return``, ``advantage``.

    Args:
        gamma: return discount; see :data:`DEFAULT_GAMMA` for the choice of 0.9.
        reward_terms: the reward as ``(name, function, beta)`` entries (:class:`RewardTerm`;
            a function may be named, see :data:`REWARD_FUNCTIONS`), summed in this order.
            ``None`` (default): :func:`default_reward_terms` weighted by the ``beta_*``
            arguments, which must then stay at 1 when the list is given.
        beta_act: weight of action consistency (0 switches it off).
        beta_prog: weight of standardised progress (0 switches it off and skips the evaluator).
        beta_end: weight of endpoint consistency (0 switches it off).
        endpoint_scale: the endpoint scale (0.05).
        cumulative: cumulative-sum targets (relative actions, simulation) or absolute targets
            (``False``: absolute joints, compared in normalised units).
        action_transform: applied to candidates and expert before the consistency rewards, e.g.
            the policy's ``normalizer.normalize`` for the absolute-joint form :math:`\\mathcal{N}`.
        progress_evaluator: a :class:`~mpcot_rl.progress.ProgressEvaluator` called when progress
            is missing from the input; without one, missing progress gives ``reward_prog = 0``.
        action_scale: per-action-dimension factors to physical units (metres per unit of a
            translation dimension, radians per unit of a rotation dimension, 0 for dimensions
            left out), applied to candidates and expert before the action and endpoint rewards;
            e.g. ``(0.1, 0.1, 0.1, 0.0)`` for ManiSkill's ``pd_ee_delta_pos`` (see
            :meth:`mpcot_rl.envs.ActionConvention.physical_scale`). ``None``: the rewards compare
            env action units, every dimension included (the paper's formula read literally).
        gripper_index: the gripper command's dimension; with it, the ``grip`` term weighs
            :func:`~mpcot_rl.functional.masked_gripper_consistency_reward` (the gripper is then
            scored apart from the translation, in [-1, 0]).
        beta_grip: weight of the gripper reward (used only with ``gripper_index``).

    Examples:
        >>> from tensordict import TensorDict
        >>> B, T, M, H, A = 2, 3, 2, 4, 7
        >>> td = TensorDict({  # chunks of 0.1-sized relative actions
        ...     "paths": TensorDict({"chunk": 0.1 * torch.randn(B, T, M, H, A)}, [B, T, M]),
        ...     "vla_action": {"chunk": 0.1 * torch.randn(B, T, H, A)},
        ...     "action_is_pad": torch.zeros(B, T, H, dtype=torch.bool),
        ...     "next": {"done": torch.zeros(B, T, 1, dtype=torch.bool)},
        ... }, [B, T])
        >>> td = PathRewardEstimator(beta_prog=0.0)(td)
        >>> td["paths", "advantage"].shape
        torch.Size([2, 3, 2])
        >>> torch.allclose(td["paths", "advantage"].sum(-1), torch.zeros(B, T), atol=1e-5)
        True

        A custom term is one function and one list entry:

        >>> def first_path_bonus(inputs):  # reward 1 for path 0, 0 for the others
        ...     bonus = torch.zeros(inputs.path_shape)
        ...     bonus[..., 0] = 1.0
        ...     return bonus
        >>> terms = [*default_reward_terms(beta_prog=0.0), ("bonus", first_path_bonus, 0.5)]
        >>> td = PathRewardEstimator(reward_terms=terms)(td)
        >>> td["paths", "reward_bonus"][0, 0]
        tensor([1., 0.])
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the estimator (see the class docstring); remap with ``set_keys``.

        A term without an entry here writes ``reward_<name>`` beside ``reward``.
        """

        candidates: NestedKey = ("paths", "chunk")
        expert: NestedKey = ("vla_action", "chunk")
        pad_mask: NestedKey = "action_is_pad"
        progress: NestedKey = ("paths", "progress")
        progress_valid: NestedKey = ("paths", "progress_valid")
        done: NestedKey = ("next", "done")
        reward_act: NestedKey = ("paths", "reward_act")
        reward_prog: NestedKey = ("paths", "reward_prog")
        reward_end: NestedKey = ("paths", "reward_end")
        reward_grip: NestedKey = ("paths", "reward_grip")
        reward: NestedKey = ("paths", "reward")
        path_return: NestedKey = ("paths", "return")
        advantage: NestedKey = ("paths", "advantage")

    default_keys = _AcceptedKeys

    def __init__(
        self,
        *,
        gamma: float = DEFAULT_GAMMA,
        reward_terms: Sequence[RewardTerm | tuple] | None = None,
        beta_act: float = 1.0,
        beta_prog: float = 1.0,
        beta_end: float = 1.0,
        endpoint_scale: float = 0.05,
        cumulative: bool = True,
        action_transform: Callable[[Tensor], Tensor] | None = None,
        progress_evaluator: Callable[[TensorDictBase], TensorDictBase] | None = None,
        action_scale: Sequence[float] | None = None,
        gripper_index: int | None = None,
        beta_grip: float = 1.0,
    ) -> None:
        super().__init__()
        if not 0.0 <= gamma <= 1.0:
            raise ValueError(f"gamma must be in [0, 1], got {gamma}")
        if endpoint_scale <= 0:
            raise ValueError(f"endpoint_scale must be > 0, got {endpoint_scale}")
        betas = {
            "beta_act": beta_act,
            "beta_prog": beta_prog,
            "beta_end": beta_end,
            "beta_grip": beta_grip,
        }
        if reward_terms is None:
            reward_terms = default_reward_terms(**betas)
        elif any(float(b) != 1.0 for b in betas.values()):
            raise ValueError(
                f"the beta_* arguments weigh the default terms; with reward_terms give each "
                f"term's beta in the list (got {betas})"
            )
        self.reward_terms = _as_terms(reward_terms)
        self.gamma = float(gamma)
        self.endpoint_scale = float(endpoint_scale)
        self.cumulative = bool(cumulative)
        self.action_transform = action_transform
        self.progress_evaluator = progress_evaluator
        if action_scale is not None:
            action_scale = torch.as_tensor([float(x) for x in action_scale])
            if not bool((action_scale >= 0).all()) or not bool((action_scale > 0).any()):
                raise ValueError(
                    f"action_scale must be >= 0 with at least one positive entry, got "
                    f"{action_scale.tolist()}"
                )
        self.action_scale = action_scale
        self.gripper_index = None if gripper_index is None else int(gripper_index)
        self._warned_no_progress = False
        self.tensor_keys = self._AcceptedKeys()
        self._refresh_keys()

    @property
    def betas(self) -> dict[str, float]:
        """Each term's weight by name."""
        return {term.name: term.beta for term in self.reward_terms}

    def reward_key(self, name: str) -> NestedKey:
        """Where the term ``name`` is written: its accepted key, else beside ``reward``."""
        field = f"reward_{name}"
        if field in self._AcceptedKeys.__dataclass_fields__:
            return getattr(self.tensor_keys, field)
        reward = self.tensor_keys.reward
        if isinstance(reward, str):
            return field
        return (*reward[:-1], field)

    def _refresh_keys(self) -> None:
        k = self.tensor_keys
        self.in_keys = [k.candidates, k.expert, k.pad_mask, k.progress, k.progress_valid, k.done]
        term_keys = [self.reward_key(t.name) for t in self.reward_terms]
        fixed = [k.reward_act, k.reward_prog, k.reward_end, k.reward_grip]
        self.out_keys = [
            *fixed,
            *(key for key in term_keys if key not in fixed),
            k.reward,
            k.path_return,
            k.advantage,
        ]

    def set_keys(self, **kwargs: NestedKey | None) -> None:
        """Remap tensordict keys (``None`` restores a default), as in TorchRL's losses."""
        for name, value in kwargs.items():
            if name not in self._AcceptedKeys.__dataclass_fields__:
                raise ValueError(
                    f"{name!r} is not an accepted key; accepted: "
                    f"{sorted(self._AcceptedKeys.__dataclass_fields__)}"
                )
            setattr(
                self.tensor_keys,
                name,
                getattr(self.default_keys(), name) if value is None else value,
            )
        self._refresh_keys()

    def read_progress(self, td: TensorDictBase, shape: torch.Size) -> tuple[Tensor, Tensor] | None:
        """``(progress, valid)`` reshaped to ``shape`` (``[*B, M]``), or ``None`` when missing.

        Runs ``progress_evaluator`` (which writes into ``td``) when the batch has no progress.
        """
        k = self.tensor_keys
        if k.progress not in td.keys(True) and self.progress_evaluator is not None:
            self.progress_evaluator(td)
        if k.progress not in td.keys(True):
            if not self._warned_no_progress:
                logger.warning(
                    "no %s in the batch and no progress evaluator: reward_prog is 0", k.progress
                )
                self._warned_no_progress = True
            return None
        progress = td.get(k.progress).reshape(shape)
        valid = td.get(k.progress_valid, None)
        if valid is None:
            valid = torch.isfinite(progress)
        return progress, valid.reshape(shape).bool()

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write the per-path rewards, returns and advantages into ``tensordict`` and return it."""
        k = self.tensor_keys
        candidates = tensordict.get(k.candidates)  # (*B, M, H, A)
        expert = tensordict.get(k.expert)  # (*B, H, A)
        if candidates.shape[:-3] != expert.shape[:-2] or candidates.shape[-2:] != expert.shape[-2:]:
            raise ValueError(
                f"candidates {tuple(candidates.shape)} and expert {tuple(expert.shape)} do not "
                "match as [*B, M, H, A] and [*B, H, A]"
            )
        pad = tensordict.get(k.pad_mask, None)
        if pad is None:
            pad = torch.zeros(expert.shape[:-1], dtype=torch.bool, device=expert.device)
        if self.action_transform is not None:
            candidates = self.action_transform(candidates)
            expert = self.action_transform(expert)
        raw_candidates = candidates.detach()  # (*B, M, H, A)
        raw_expert = expert.detach()  # (*B, H, A)
        if self.gripper_index is not None:
            g = self.gripper_index
            if not -expert.shape[-1] <= g < expert.shape[-1]:
                raise ValueError(
                    f"gripper_index {g} is outside the action's {expert.shape[-1]} dimensions"
                )
        candidates, expert = raw_candidates, raw_expert
        if self.action_scale is not None:
            scale = self.action_scale.to(device=expert.device, dtype=expert.dtype)
            if scale.numel() != expert.shape[-1]:
                raise ValueError(
                    f"action_scale has {scale.numel()} entries, the actions {expert.shape[-1]}"
                )
            keep = scale > 0
            candidates = candidates[..., keep] * scale[keep]  # (*B, M, H, A')
            expert = expert[..., keep] * scale[keep]  # (*B, H, A')
        inputs = RewardInputs(
            candidates=candidates,
            expert=expert,
            pad=pad,
            raw_candidates=raw_candidates,
            raw_expert=raw_expert,
            tensordict=tensordict,
            estimator=self,
        )

        zeros = torch.zeros(inputs.path_shape, dtype=candidates.dtype, device=candidates.device)
        reward = zeros  # (*B, M); summed in the terms' order, as functional.composite_reward
        terms: dict[str, Tensor] = {}
        for name, fn, beta in self.reward_terms:
            value = fn(inputs) if beta != 0 else None
            if value is None:
                terms[name] = zeros
                continue
            if value.shape != inputs.path_shape:
                raise ValueError(
                    f"reward term {name!r} returned {tuple(value.shape)}, expected "
                    f"{tuple(inputs.path_shape)}"
                )
            value = value.detach().to(zeros.dtype)
            terms[name] = value
            reward = reward + beta * value

        if reward.ndim >= 2:
            done = tensordict.get(k.done, None)
            if done is not None:
                done = done.reshape(*reward.shape[:-1], -1)  # (*B, 1)
            returns = F.discounted_returns(reward, gamma=self.gamma, done=done)  # (*B, M)
        else:  # a single state: no time dimension
            returns = reward
        advantage = F.path_advantages(returns)

        for field in ("act", "prog", "end", "grip"):  # always written, zeros when not a term
            tensordict.set(self.reward_key(field), terms.pop(field, zeros))
        for name, value in terms.items():
            tensordict.set(self.reward_key(name), value)
        tensordict.set(k.reward, reward)
        tensordict.set(k.path_return, returns)
        tensordict.set(k.advantage, advantage)
        return tensordict

    def extra_repr(self) -> str:
        terms = ", ".join(f"{t.name}={t.beta:g}" for t in self.reward_terms)
        return (
            f"gamma={self.gamma}, terms=({terms}), "
            f"endpoint_scale={self.endpoint_scale}, cumulative={self.cumulative}, "
            f"physical_units={self.action_scale is not None}, gripper_index={self.gripper_index}"
        )
