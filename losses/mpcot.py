"""The composite MPCoT objective: behaviour cloning + path selection + diversity (eq. 14)."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl.objectives import LossModule, ValueEstimators
from torchrl.objectives.value import ValueEstimatorBase

from mpcot_rl import functional as F
from mpcot_rl.reasoning import AGGREGATIONS

from .diversity import DiversityLoss
from .estimator import PathRewardEstimator
from .path_selection import PathSelectionLoss

__all__ = ["MPCoTLoss"]

#: Estimator settings the constructor accepted before ``make_value_estimator`` (deprecated there).
_LEGACY_ESTIMATOR_KWARGS = (
    "gamma",
    "beta_act",
    "beta_prog",
    "beta_end",
    "cumulative",
    "progress_evaluator",
    "action_scale",
    "gripper_index",
    "beta_grip",
)


class MPCoTLoss(LossModule):
    """MPCoT's training objective around an :class:`~mpcot_rl.MPCoTPolicy`.

    .. math::
        \\mathcal{L} = \\lambda_{BC} \\mathcal{L}_{BC} + \\lambda_{RL} \\mathcal{L}_{RL}
        + \\lambda_{div} \\mathcal{L}_{div}, \\qquad
        \\mathcal{L}_{BC} = \\frac{1}{|V|} \\sum_{(h, a) \\in V}
        \\left| \\mathcal{N}(\\hat a_{h})_a - \\mathcal{N}(a^*_{h})_a \\right|

    One policy forward (on a shallow copy of the input, so the prediction it writes at
    ``("vla_action", "chunk")`` never overwrites the expert target) feeds all three terms:

    - ``loss_bc``: L1 between the aggregate chunk and the expert chunk in the policy's normalised
      action units (``policy.normalizer.normalize`` when the policy has one), padded steps
      (``"action_is_pad"``) masked out. It keeps gradients through the aggregation weights and
      the branches, so it reaches backbone, refiner, scorer and head. This is TorchRL's ``BCLoss``
      with ``loss_function="l1"`` and ``pad_mask="action_is_pad"`` (same masked mean via
      ``LossModule._reduce_loss``); ``BCLoss`` itself is not used because it runs its own actor
      forward and compares env units at a single key, while here one forward is shared by the three
      terms and BC is in normalised units.
    - ``loss_rl``: ``lambda_rl`` times :class:`PathSelectionLoss` on the policy's fresh
      ``("paths", "z")`` (detached inside), so it updates only ``policy.reasoner.scorer``. The
      advantages are read from the input or, when missing, computed by the loss's value
      estimator (a :class:`PathRewardEstimator`) from the policy's decoded branches
      ``("paths", "chunk")`` and the input's expert chunk, as TorchRL's ``ReinforceLoss`` calls
      its value estimator.
    - ``loss_div``: ``lambda_div`` times :class:`DiversityLoss` on ``("paths", "z")``.

    Terms with a zero coefficient are not computed and not output. Detached diagnostics:
    ``path_entropy``, ``path_consistency``, ``path_similarity``, ``reward_mean`` and
    ``advantage_abs`` (mean |A|), ``progress_valid_fraction`` (when progress was scored).

    The loss owns its own terms; the rewards, the discount and the progress evaluator belong to
    the estimator, given as ``estimator=`` or built with :meth:`make_value_estimator` (without
    either, a default :class:`PathRewardEstimator` is built on first use, as TorchRL's losses
    build their default value estimator). The loss never changes the model: the aggregation rule
    ("soft" | "hard" | "uniform") is the policy's, set with
    ``policy.reasoner.set_aggregation(...)``.

    Ablation switches: ``lambda_rl=0`` is BC only (with the diversity term unless
    ``lambda_div=0``); the estimator's ``beta_act`` / ``beta_prog`` / ``beta_end`` = 0 (or its
    ``reward_terms``) switch single rewards off; ``lambda_div=0`` drops diversity.

    Args:
        policy: a TensorDict module honouring the policy contract of ``notes/CONTRACTS.md``
            (writes ``("vla_action", "chunk")``, ``("paths", "z"|"logits"|"chunk")``; has
            ``reasoner.scorer`` and optionally ``normalizer`` and ``reasoner.tau``).

    Keyword Args:
        estimator: the reward estimator (a :class:`PathRewardEstimator`, or a TensorDict module
            writing the same keys); its keys are remapped to the loss's. ``None``: build one with
            :meth:`make_value_estimator`, or the default is built on first use.
        lambda_rl: weight of the path-selection term (1.0).
        lambda_div: weight of the diversity term (0.05).
        gamma_div: diversity scale; ``None`` is ``d / 4`` (the paper's), ``"median"`` the median
            pairwise squared path distance of the batch (see :class:`DiversityLoss`).
        rl_mode: ``"expectation"`` (exact over paths) or ``"sample"`` (REINFORCE).
        tau: path temperature; ``None`` uses ``policy.reasoner.tau`` (0.7 if it has none).
        lambda_bc: weight of the BC term on the aggregate (1.0).
        lambda_wta: weight of the winner-takes-all terms (0: off). ``loss_wta`` is the L1 to the
            expert of the best decoded branch only (multiple-choice learning: each branch is
            pulled towards the demonstrations it already fits best, so branches can specialise
            instead of all being pulled to one answer through the aggregate), and
            ``loss_winner`` the cross-entropy of the scorer (on detached paths) against the
            winning branch, so the scorer learns to predict which branch fits.
        lambda_branch: weight of the every-branch BC term (0: off). ``loss_branch`` is the mean
            over the M branches of each decoded branch's loss to the expert (the L1 of its chunk,
            or a generative head's flow-matching loss), so every refined path is trained to be
            a good chunk on its own, not only their aggregate (``lambda_bc``) or the best of them
            (``lambda_wta``): what a hard choice among paths, or a scorer, needs.
        lambda_bypass: weight of the bypass anchor (0: off). ``loss_bypass`` is the BC loss of
            the head on the unrefined context ``c`` (the (0, 1) path: L1 of its decoded chunk,
            or the flow-matching loss of a generative head) at *every* step, whatever budget
            compute dropout drew. The backbone and head then get the direct policy's full
            training signal, so the checkpoint holds a direct policy as good as a separately
            trained one (its (0, 1) cell) and refinement has to improve on it; without it the
            bypass is trained only on ``bypass_prob`` of the steps.
        reduction: ``"mean"`` | ``"sum"`` | ``"none"``. ``"none"`` returns per-state ``[*B]``
            terms (BC as the masked mean over a state's valid steps).
        aggregation: deprecated and never applied: it only checks the policy's rule. A value
            other than ``policy.reasoner.aggregation`` raises a ``ValueError`` (set it on the
            policy); the same value gives a ``DeprecationWarning``.
        **deprecated: accepted for one release with a ``DeprecationWarning``: ``use_rewards``
            (``False`` is ``lambda_rl=0``) and the estimator settings ``gamma``, ``beta_act``,
            ``beta_prog``, ``beta_end``, ``cumulative``, ``progress_evaluator``,
            ``action_scale``, ``gripper_index``, ``beta_grip``, which build the same estimator
            as ``make_value_estimator(**settings)`` (``action_scale`` dropped when
            ``cumulative=False``, as before).

    Raises:
        TypeError: the policy has no ``reasoner.scorer``, or an unknown keyword argument.
        ValueError: a negative weight, an aggregation differing from the policy's, or both
            ``estimator`` and deprecated estimator settings.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModuleBase
        >>> class TinyPolicy(TensorDictModuleBase):  # a stand-in honouring the contract
        ...     in_keys, out_keys = [("observation", "state")], []
        ...     def __init__(self, s=5, d=8, m=2, h=4, a=3):
        ...         super().__init__()
        ...         self.enc, self.codes = torch.nn.Linear(s, d), torch.randn(m, d)
        ...         self.reasoner = torch.nn.Module()
        ...         self.reasoner.scorer = torch.nn.Linear(d, 1)
        ...         self.head, self.h, self.a = torch.nn.Linear(d, h * a), h, a
        ...     def forward(self, td):
        ...         c = self.enc(td["observation", "state"])  # (*B, d)
        ...         z = c.unsqueeze(-2) + self.codes  # (*B, M, d)
        ...         p = torch.softmax(self.reasoner.scorer(z).squeeze(-1) / 0.7, -1)
        ...         dec = lambda x: self.head(x).unflatten(-1, (self.h, self.a))
        ...         td["paths"] = TensorDict({"z": z, "chunk": dec(z)}, z.shape[:-1])
        ...         td["vla_action", "chunk"] = dec((p.unsqueeze(-1) * z).sum(-2))
        ...         return td
        >>> B, T = 2, 3
        >>> data = TensorDict({
        ...     "observation": {"state": torch.randn(B, T, 5)},
        ...     "vla_action": {"chunk": torch.randn(B, T, 4, 3)},
        ...     "action_is_pad": torch.zeros(B, T, 4, dtype=torch.bool),
        ...     "next": {"done": torch.zeros(B, T, 1, dtype=torch.bool)},
        ... }, [B, T])
        >>> loss = MPCoTLoss(TinyPolicy(), lambda_div=0.05)
        >>> loss = loss.make_value_estimator(gamma=0.9, beta_prog=0.0)
        >>> out = loss(data)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_bc', 'loss_div', 'loss_rl']
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys of the loss; remap with ``set_keys``.

        Attributes:
            expert: expert chunk ``[*B, H, A]`` (env units).
            prediction: where the policy writes its aggregate chunk (env units); the same key as
                ``expert`` by default (the copy keeps the two apart).
            pad_mask: padded expert steps ``[*B, H]``.
            z: refined path states written by the policy ``[*B, M, d]``.
            latent: the aggregated latent ``[*B, d]`` (read when the head is generative).
            candidates: decoded branch chunks written by the policy ``[*B, M, H, A]``.
            advantage: precomputed per-path advantages ``[*B, M]`` (optional).
            reward: per-path rewards written by the estimator ``[*B, M]`` (diagnostic).
            progress: progress scores ``[*B, M]`` (read by the estimator when present).
            progress_valid: progress validity ``[*B, M]``.
            done: episode ends ``[*B, 1]`` (read by the estimator).
        """

        expert: NestedKey = ("vla_action", "chunk")
        prediction: NestedKey = ("vla_action", "chunk")
        pad_mask: NestedKey = "action_is_pad"
        z: NestedKey = ("paths", "z")
        latent: NestedKey = "latent"
        candidates: NestedKey = ("paths", "chunk")
        advantage: NestedKey = ("paths", "advantage")
        reward: NestedKey = ("paths", "reward")
        progress: NestedKey = ("paths", "progress")
        progress_valid: NestedKey = ("paths", "progress_valid")
        done: NestedKey = ("next", "done")

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys
    #: built by :meth:`make_value_estimator` when no estimator is given (TorchRL's convention)
    default_value_estimator = PathRewardEstimator

    def __init__(
        self,
        policy: nn.Module,
        *,
        estimator: Callable[[TensorDictBase], TensorDictBase] | None = None,
        lambda_rl: float = 1.0,
        lambda_div: float = 0.05,
        gamma_div: float | Literal["median"] | None = None,
        rl_mode: Literal["expectation", "sample"] = "expectation",
        tau: float | None = None,
        lambda_bc: float = 1.0,
        lambda_wta: float = 0.0,
        lambda_bypass: float = 0.0,
        lambda_branch: float = 0.0,
        reduction: Literal["mean", "sum", "none"] = "mean",
        aggregation: str | None = None,
        **deprecated: Any,
    ) -> None:
        super().__init__()
        unknown = sorted(set(deprecated) - {"use_rewards", *_LEGACY_ESTIMATOR_KWARGS})
        if unknown:
            raise TypeError(f"MPCoTLoss got unexpected keyword arguments {unknown}")
        if "use_rewards" in deprecated:
            use_rewards = bool(deprecated.pop("use_rewards"))
            warnings.warn(
                "MPCoTLoss(use_rewards=...) is deprecated and will be removed in the next "
                "release: use lambda_rl=0.0 for the BC-only ablation",
                DeprecationWarning,
                stacklevel=2,
            )
            if not use_rewards:
                lambda_rl = 0.0
        for name, value in (
            ("lambda_rl", lambda_rl),
            ("lambda_div", lambda_div),
            ("lambda_bc", lambda_bc),
            ("lambda_wta", lambda_wta),
            ("lambda_bypass", lambda_bypass),
            ("lambda_branch", lambda_branch),
        ):
            if not value >= 0:
                raise ValueError(f"{name} must be >= 0, got {value}")
        reasoner = getattr(policy, "reasoner", None)
        if reasoner is None or not hasattr(reasoner, "scorer"):
            raise TypeError("policy must expose reasoner.scorer (see notes/CONTRACTS.md)")
        if aggregation is not None:
            _check_aggregation(reasoner, aggregation)
        if tau is None:
            tau = float(getattr(reasoner, "tau", 0.7))
        self.policy = policy
        self.lambda_rl = float(lambda_rl)
        self.lambda_div = float(lambda_div)
        self.lambda_bc = float(lambda_bc)
        self.lambda_wta = float(lambda_wta)
        self.lambda_bypass = float(lambda_bypass)
        self.lambda_branch = float(lambda_branch)
        head = getattr(policy, "head", None)
        self._generative = bool(getattr(head, "generative", False))
        if self.lambda_wta > 0 and not hasattr(head, "decode"):
            raise TypeError("lambda_wta > 0 needs a policy with head.decode(z) (the L1 head)")
        if self.lambda_bypass > 0 and not hasattr(head, "decode"):
            raise TypeError("lambda_bypass > 0 needs a policy with head.decode(z)")
        if self.lambda_branch > 0 and not hasattr(head, "decode"):
            raise TypeError("lambda_branch > 0 needs a policy with head.decode(z)")
        self.rl_mode = rl_mode
        self.reduction = reduction
        normalizer = getattr(policy, "normalizer", None)
        self._normalize: Callable[[Tensor], Tensor] | None = (
            normalizer.normalize if normalizer is not None else None
        )
        self.path_selection = PathSelectionLoss(
            reasoner.scorer, tau=tau, mode=rl_mode, reduction=reduction
        )
        self.diversity = DiversityLoss(gamma_div=gamma_div, reduction=reduction)
        self._forward_value_estimator_keys()
        if deprecated:  # only estimator settings are left
            if estimator is not None:
                raise ValueError(
                    f"estimator= and the estimator settings {sorted(deprecated)} were both given; "
                    "set them on the estimator"
                )
            warnings.warn(
                f"MPCoTLoss({', '.join(f'{k}=...' for k in sorted(deprecated))}) is deprecated "
                "and will be removed in the next release: the settings belong to the estimator; "
                "call loss.make_value_estimator(gamma=..., beta_act=..., ...) or pass "
                "estimator=PathRewardEstimator(...)",
                DeprecationWarning,
                stacklevel=2,
            )
            if not deprecated.get("cumulative", True):
                deprecated["action_scale"] = None  # absolute joints: compared normalised
            self.make_value_estimator(**deprecated)
        elif estimator is not None:
            self.make_value_estimator(estimator)

    @property
    def functional(self) -> bool:
        # The policy is trained in place (no functional parameter copies, no target networks).
        return False

    @property
    def estimator(self) -> Callable[[TensorDictBase], TensorDictBase]:
        """The reward estimator (TorchRL's :attr:`value_estimator`; the default on first use)."""
        return self.value_estimator

    def make_value_estimator(
        self,
        value_type: type[PathRewardEstimator]
        | Callable[[TensorDictBase], TensorDictBase]
        | None = None,
        **hyperparams: Any,
    ) -> MPCoTLoss:
        """Build (or set) the estimator of the per-path rewards, returns and advantages.

        The TorchRL convention (``ReinforceLoss.make_value_estimator``): the loss keeps its own
        terms and the estimator its own settings; the estimator's keys follow the loss's
        (:meth:`set_keys`, before or after this call).

        Args:
            value_type: ``None`` or :class:`PathRewardEstimator` (or a subclass), built from
                ``hyperparams``; or an estimator instance, used as it is. TorchRL's
                :class:`~torchrl.objectives.ValueEstimators` need a value network, which MPCoT
                does not have.
            **hyperparams: the :class:`PathRewardEstimator` arguments: ``gamma``,
                ``reward_terms`` (``(name, function, beta)`` entries) or ``beta_act`` /
                ``beta_prog`` / ``beta_end`` / ``beta_grip`` for the default terms,
                ``endpoint_scale``, ``cumulative``, ``progress_evaluator``, ``action_scale``,
                ``gripper_index`` and ``action_transform`` (default: the policy's
                ``normalizer.normalize`` when ``cumulative=False``). ``device`` (passed by
                TorchRL's default construction) is ignored: the estimator holds no parameters.

        Returns:
            The loss itself, for chaining.

        Raises:
            NotImplementedError: a TorchRL value estimator type.
            ValueError: hyperparameters given with an estimator instance.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from tensordict.nn import TensorDictModuleBase
            >>> class OnePolicy(TensorDictModuleBase):  # contract stand-in: 2 paths, 4 x 3 chunks
            ...     in_keys, out_keys = [("observation", "state")], []
            ...     def __init__(self):
            ...         super().__init__()
            ...         self.reasoner = torch.nn.Module()
            ...         self.reasoner.scorer = torch.nn.Linear(6, 1)
            ...         self.head = torch.nn.Linear(6, 12)
            ...     def forward(self, td):
            ...         z = td["observation", "state"].unsqueeze(-2).expand(*td.shape, 2, 6) * 1.0
            ...         z = z + torch.tensor([[0.0], [0.1]])  # (*B, M, d)
            ...         chunk = self.head(z).unflatten(-1, (4, 3))  # (*B, M, H, A)
            ...         td["paths"] = TensorDict({"z": z, "chunk": chunk}, z.shape[:-1])
            ...         td["vla_action", "chunk"] = chunk.mean(-3)
            ...         return td
            >>> data = TensorDict({
            ...     "observation": {"state": torch.randn(2, 3, 6)},
            ...     "vla_action": {"chunk": torch.randn(2, 3, 4, 3)},
            ... }, [2, 3])
            >>> loss = MPCoTLoss(OnePolicy()).make_value_estimator(
            ...     gamma=0.5, beta_prog=0.0, endpoint_scale=0.1
            ... )
            >>> loss.estimator.gamma, loss.estimator.betas["prog"]
            (0.5, 0.0)
            >>> out = loss(data)
            >>> out["loss_rl"].backward()
        """
        if value_type is None:
            value_type = self.default_value_estimator
        hyperparams.pop("device", None)
        if isinstance(value_type, ValueEstimators) or (
            isinstance(value_type, ValueEstimatorBase)
            or (isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase))
        ):
            raise NotImplementedError(
                f"{value_type} needs a value network; MPCoTLoss estimates per-path advantages "
                "with PathRewardEstimator (make_value_estimator(gamma=..., ...))"
            )
        if isinstance(value_type, type):
            if not issubclass(value_type, PathRewardEstimator):
                raise TypeError(f"value_type must be a PathRewardEstimator type, got {value_type}")
            if not hyperparams.get("cumulative", True):
                # the absolute-joint form compares targets in the policy's normalised units
                hyperparams.setdefault("action_transform", self._normalize)
            estimator = value_type(**hyperparams)
        elif callable(value_type):
            if hyperparams:
                raise ValueError(
                    f"hyperparameters {sorted(hyperparams)} were given with an estimator "
                    "instance; pass them to its constructor"
                )
            estimator = value_type
        else:
            raise TypeError(f"value_type must be an estimator or its type, got {value_type!r}")
        if "_value_estimator" in self._modules and not isinstance(estimator, nn.Module):
            del self._modules["_value_estimator"]
        self._value_estimator = estimator
        self.value_type = type(estimator)
        self._forward_value_estimator_keys()
        return self

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        k = self.tensor_keys
        if getattr(self, "path_selection", None) is not None:
            self.path_selection.set_keys(z=k.z, advantage=k.advantage)
            self.diversity.set_keys(z=k.z)
        estimator = getattr(self, "_value_estimator", None)
        if estimator is not None and hasattr(estimator, "set_keys"):
            estimator.set_keys(
                expert=k.expert,
                pad_mask=k.pad_mask,
                candidates=k.candidates,
                advantage=k.advantage,
                reward=k.reward,
                progress=k.progress,
                progress_valid=k.progress_valid,
                done=k.done,
            )

    @property
    def out_keys(self) -> list[str]:
        """The ``loss_*`` terms this configuration writes (diagnostics come beside them)."""
        keys = ["loss_bc"] if self.lambda_bc > 0 else []
        keys += ["loss_wta", "loss_winner"] if self.lambda_wta > 0 else []
        keys += ["loss_bypass"] if self.lambda_bypass > 0 else []
        keys += ["loss_branch"] if self.lambda_branch > 0 else []
        keys += ["loss_rl"] if self.lambda_rl > 0 else []
        return keys + (["loss_div"] if self.lambda_div > 0 else [])

    @property
    def in_keys(self) -> list[NestedKey]:
        k = self.tensor_keys
        return [*getattr(self.policy, "in_keys", []), k.expert, k.pad_mask]

    def _bc(
        self, pred: Tensor, expert: Tensor, pad: Tensor | None, *, normalized: bool = False
    ) -> Tensor:
        """Masked L1 of ``pred`` to ``expert`` in normalised units (``normalized``: ``pred``
        is already in them, as a head's ``decode`` output is)."""
        if self._normalize is not None:
            expert = self._normalize(expert)
            pred = pred if normalized else self._normalize(pred)
        err = (pred - expert.detach()).abs()  # (*B, H, A)
        valid = (
            torch.ones(err.shape[:-1], dtype=torch.bool, device=err.device)
            if pad is None
            else ~pad.bool()
        )
        if self.reduction == "none":
            v = valid.unsqueeze(-1).to(err.dtype).expand_as(err)
            return (err * v).sum((-2, -1)) / v.sum((-2, -1)).clamp_min(1.0)  # (*B)
        return self._reduce_loss(err, mask=valid)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Run the policy on a copy of ``tensordict`` and return the loss terms and diagnostics."""
        k = self.tensor_keys
        expert = tensordict.get(k.expert)  # (*B, H, A)
        pad = tensordict.get(k.pad_mask, None)  # (*B, H)
        work = self.policy(tensordict.copy())
        pred = work.get(k.prediction)
        if pred is expert:
            raise RuntimeError(f"the policy did not write its prediction at {k.prediction!r}")
        reference = work.get(("vla_action", "reference"), None)  # (*B, A) or None
        if reference is not None:
            # a policy that predicts relative to a state reference (PolicyConfig.action_reference)
            # is normalised in residual units: the targets lose the same reference
            reference = reference.unsqueeze(-2)  # (*B, 1, A)
            expert, pred = expert - reference, pred - reference

        out: dict[str, Tensor] = {}
        if self._generative:
            # a generative head learns from its flow-matching loss on the aggregated latent;
            # the L1 of its sampled chunk stays as a diagnostic comparable with the L1 head's
            bc = self._flow(work.get(k.latent), expert, pad)
            out["bc_l1"] = self._bc(pred.detach(), expert, pad).detach()
        else:
            bc = self._bc(pred, expert, pad)
        if self.lambda_bc > 0:
            out["loss_bc"] = self.lambda_bc * bc
        else:
            out["bc_l1"] = bc.detach()
        z = work.get(k.z)  # (*B, M, d)
        width = z.shape[-2]
        per_path = (
            self._per_branch(z, expert, pad)
            if self.lambda_wta > 0 or self.lambda_branch > 0
            else None
        )  # (*B, M), with grad: one decode serves both terms
        if self.lambda_wta > 0:
            out.update(self._winner_takes_all(z, per_path))
        if self.lambda_bypass > 0:
            out["loss_bypass"] = self.lambda_bypass * self._bypass(work, expert, pad)
        if self.lambda_branch > 0:
            out["loss_branch"] = self.lambda_branch * self._reduce_loss(per_path.mean(-1))

        if self.lambda_rl > 0 and width == 1:
            # One path (the direct model, or a (0, 1) compute-dropout draw): the path-average
            # advantage is identically 0, so neither the estimator nor the evaluator is run.
            out["loss_rl"] = self.lambda_rl * self._reduce_loss(z.sum((-2, -1)) * 0.0)
            logits = self.path_selection.logits(z)
        elif self.lambda_rl > 0:
            advantage = tensordict.get(k.advantage, None)
            if advantage is None:
                # the estimator needs the *expert* chunk: give it the input's entries plus the
                # policy's (detached) branch chunks, never the prediction
                est_td = tensordict.copy()
                est_td.set(k.candidates, work.get(k.candidates).detach())
                self.value_estimator(est_td)
                advantage = est_td.get(k.advantage)
                out["reward_mean"] = est_td.get(k.reward).mean()
                valid = est_td.get(k.progress_valid, None)
                if valid is not None:
                    out["progress_valid_fraction"] = valid.float().mean()
            rl, logits = self.path_selection.per_state(z, advantage)
            out["loss_rl"] = self.lambda_rl * self._reduce_loss(rl)
            out["path_consistency"] = F.path_consistency(logits.detach(), advantage).mean()
            out["advantage_abs"] = advantage.detach().abs().mean()
        else:
            logits = self.path_selection.logits(z)
        out["path_entropy"] = F.path_entropy(logits.detach(), tau=self.path_selection.tau).mean()

        if self.lambda_div > 0:
            out["loss_div"] = self.lambda_div * self._reduce_loss(self.diversity.per_state(z))
        zd = z.detach()
        context = work.get("context", None)
        if context is not None and context.shape == zd.shape[:-2] + zd.shape[-1:]:
            # similarity of what the paths add to the context (the raw cosine reads ~1 always)
            out["path_similarity"] = F.refinement_similarity(zd, context.detach()).mean()
        else:
            out["path_similarity"] = F.path_similarity(zd).mean()
        out["path_similarity_raw"] = F.path_similarity(zd).mean()
        out["path_spread"] = F.path_spread(zd).mean()
        return TensorDict(out, batch_size=[])

    def _flow(self, latent: Tensor, expert: Tensor, pad: Tensor | None) -> Tensor:
        """The generative head's flow-matching loss (per state with ``reduction="none"``)."""
        target = self._normalize(expert) if self._normalize is not None else expert
        valid = None if pad is None else ~pad.bool()
        per_state = self.policy.head.flow_loss(latent, target, valid)  # (*B)
        return per_state if self.reduction == "none" else self._reduce_loss(per_state)

    def _bypass(self, work: TensorDictBase, expert: Tensor, pad: Tensor | None) -> Tensor:
        """The head's BC loss on the context itself, the (0, 1) path (``loss_bypass``)."""
        context = work.get("context", None)
        if context is None:
            raise RuntimeError("lambda_bypass > 0 needs a policy that writes 'context'")
        if self._generative:
            return self._flow(context, expert, pad)
        return self._bc(self.policy.head.decode(context), expert, pad, normalized=True)

    def _per_branch(self, z: Tensor, expert: Tensor, pad: Tensor | None) -> Tensor:
        """Each branch's own loss to the expert, ``(*B, M)``, with grad.

        The L1 (normalised units, masked mean over valid steps) of its decoded chunk for the L1
        head; for a generative head the flow-matching loss, every branch of a state on the same
        noisy point.
        """
        target = self._normalize(expert) if self._normalize is not None else expert
        target = target.detach().unsqueeze(-3)  # (*B, 1, H, A)
        if self._generative:
            valid = None if pad is None else (~pad.bool()).unsqueeze(-2)  # (*B, 1, H)
            per_path = self.policy.head.flow_loss(z, target, valid)  # (*B, M)
        else:
            branches = self.policy.head.decode(z)  # (*B, M, H, A), normalised units, with grad
            err = (branches - target).abs().mean(-1)  # (*B, M, H)
            if pad is None:
                per_path = err.mean(-1)
            else:
                v = (~pad.bool()).unsqueeze(-2).to(err.dtype)  # (*B, 1, H)
                per_path = (err * v).sum(-1) / v.sum(-1).clamp_min(1.0)  # (*B, M)
        return per_path

    def _winner_takes_all(self, z: Tensor, per_path: Tensor) -> dict[str, Tensor]:
        """``loss_wta`` (the best branch's loss) and ``loss_winner`` (scorer CE to the winner)."""
        best, winner = per_path.min(-1)  # (*B,)
        logits = self.path_selection.logits(z)  # scorer on detached paths
        ce = torch.nn.functional.cross_entropy(
            (logits / self.path_selection.tau).flatten(0, -2), winner.flatten(), reduction="none"
        ).reshape(winner.shape)
        return {
            "loss_wta": self.lambda_wta * self._reduce_loss(best),
            "loss_winner": self.lambda_wta * self._reduce_loss(ce),
            "winner_accuracy": (logits.detach().argmax(-1) == winner).float().mean(),
        }

    def extra_repr(self) -> str:
        return (
            f"lambda_rl={self.lambda_rl}, lambda_div={self.lambda_div}, "
            f"lambda_bc={self.lambda_bc}, lambda_wta={self.lambda_wta}, "
            f"lambda_bypass={self.lambda_bypass}, lambda_branch={self.lambda_branch}, "
            f"rl_mode={self.rl_mode!r}, reduction={self.reduction!r}"
        )


def _check_aggregation(reasoner: nn.Module, aggregation: str) -> None:
    """The deprecated ``aggregation=`` argument: a check against the policy, never a change."""
    if aggregation not in AGGREGATIONS:
        raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    current = getattr(reasoner, "aggregation", None)
    if current != aggregation:
        raise ValueError(
            f"MPCoTLoss(aggregation={aggregation!r}) no longer changes the policy, whose "
            f"aggregation is {current!r}: set it on the policy with "
            f"policy.reasoner.set_aggregation({aggregation!r}) before building the loss"
        )
    warnings.warn(
        "MPCoTLoss(aggregation=...) is deprecated and will be removed in the next release: the "
        "aggregation is the policy's (policy.reasoner.set_aggregation(...)); drop the argument",
        DeprecationWarning,
        stacklevel=3,
    )
