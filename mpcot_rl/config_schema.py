"""The training config's schema: every node typed; ``policy`` and ``reasoner`` from PolicyConfig.

:class:`~mpcot_rl.policy.PolicyConfig` is the one place the policy's settings and their defaults
are written down. This module derives Hydra structured-config nodes from it (same names, same
defaults, OmegaConf-checkable types) and registers them with Hydra's ``ConfigStore`` as the
schema ``mpcot_train_schema``, which ``configs/train.yaml`` extends. So:

- a key of ``policy`` / ``reasoner`` that is not a ``PolicyConfig`` field is refused when the
  config is composed, and a value of the wrong type too (``policy.dim=wide``);
- ``train.yaml`` writes only where the training recipe *differs* from the dataclass (each such
  line says so), and every other key still exists with the dataclass default, so that
  ``policy.conv_channels=[16,32]`` works as an override without a ``+``;
- :func:`~mpcot_rl.policy.build_policy_from_config` reads every field from the composed nodes,
  with no defaults of its own.

The other nodes (``data``, ``loss``, ``optim``, ``logger``, ``checkpoint``, ``eval`` and the
group nodes ``task``, ``model``, ``ablation``) are dataclasses here with their defaults, so a
misspelt override (``optim.lrr=1e-3``) or a wrong type (``optim.steps=many``) is refused, and code
reads ``cfg.loss.lambda_wta`` with no fallback of its own.

Fields that are not set from these nodes: ``state_dim`` / ``action_dim`` (from the demo set's
statistics), ``train_budget`` / ``inference_budget`` (``model``), ``aggregation``
(``ablation``) and ``decode_paths`` (a runtime switch).

Examples:
    >>> from omegaconf import OmegaConf
    >>> node = OmegaConf.structured(POLICY_NODE)
    >>> node.backbone_hidden, node.cameras
    (256, ['image', 'wrist_image'])
    >>> sorted(REASONER_FIELDS)[:3]
    ['bypass_prob', 'code_entry', 'code_scale']
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Optional

from omegaconf import MISSING

from mpcot_rl.policy import (  # the field split lives with the dataclass
    NODE_FIELDS,
    NOT_IN_NODES,
    REASONER_FIELDS,
    PolicyConfig,
    policy_config_kwargs,
)

__all__ = [
    "NOT_IN_NODES",
    "POLICY_NODE",
    "REASONER_FIELDS",
    "REASONER_NODE",
    "SCHEMA_NAME",
    "TRAIN_SCHEMA",
    "AblationNode",
    "CheckpointNode",
    "DataNode",
    "EvalNode",
    "InitNode",
    "LoggerNode",
    "LossNode",
    "ModelNode",
    "OptimNode",
    "TaskNode",
    "policy_config_kwargs",
    "register_schema",
]

SCHEMA_NAME = "mpcot_train_schema"


def _omegaconf_type(hint: Any) -> Any:
    """``X | None`` -> ``Optional[X]``, ``tuple[T, ...]`` -> ``list[T]`` (what OmegaConf checks)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        inner = _omegaconf_type(args[0]) if len(args) == 1 else Any
        return Optional[inner]  # noqa: UP045 - OmegaConf reads typing.Optional
    if origin is tuple:
        args = [a for a in typing.get_args(hint) if a is not Ellipsis]
        return list[args[0]] if len(set(args)) == 1 else list[Any]
    return hint


def _node(name: str, fields: list[str]) -> type:
    hints = typing.get_type_hints(PolicyConfig)
    defaults = {f.name: f for f in dataclasses.fields(PolicyConfig)}
    spec = []
    for field in fields:
        default = defaults[field].default
        typ = _omegaconf_type(hints[field])
        if isinstance(default, tuple):
            spec.append((field, typ, dataclasses.field(default_factory=lambda d=default: list(d))))
        else:
            spec.append((field, typ, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(name, spec)


POLICY_NODE = _node("PolicyNode", [f for f in NODE_FIELDS if f not in REASONER_FIELDS])
"""Structured ``policy`` node: the architecture fields of ``PolicyConfig``."""
REASONER_NODE = _node("ReasonerNode", [f for f in NODE_FIELDS if f in REASONER_FIELDS])
"""Structured ``reasoner`` node: the reasoner fields of ``PolicyConfig``."""


@dataclasses.dataclass
class DataNode:
    """``data``: how the demonstration set is cut into training sequences."""

    path: str = MISSING  # folder written by `mpcot demos` (train.yaml: data/<task>-<mode>)
    seq_len: int = 4  # T control steps per training sequence (returns run over these)
    stride: int = 8  # env steps between consecutive control steps (= executed chunk length)
    val_fraction: float = 0.1  # episodes held out for the validation loss (never eval seeds)
    max_episodes: Optional[int] = None  # noqa: UP045 - first N demonstrations only; None: all
    trim_after_success: Optional[int] = None  # noqa: UP045 - keep N steps after first success
    drop_noops: bool = False  # drop steps with no motion and an unchanged gripper (OpenVLA's)
    # more demo sets (other tasks) for one multi-task policy; each keeps its own instruction
    extra_paths: list[str] = dataclasses.field(default_factory=list)
    # first N episodes of each extra_paths set; None: data.max_episodes, the same N as data.path
    extra_max_episodes: Optional[int] = None  # noqa: UP045


@dataclasses.dataclass
class LossNode:
    """``loss``: the terms of :class:`~mpcot_rl.losses.MPCoTLoss` that ``ablation`` does not set."""

    gamma_div: Any = None  # None -> d / 4 (paper) | "median" (of pairwise sq. distances) | float
    lambda_bc: float = 1.0  # L1 BC on the decoded aggregate
    lambda_wta: float = 0.0  # winner-takes-all: L1 of the best branch + scorer CE (0: off)
    lambda_bypass: float = 0.0  # BC of the head on the context c at every step (0: off)
    lambda_branch: float = 0.0  # BC of every decoded branch on its own, mean over M (0: off)
    physical_units: bool = True  # action/endpoint rewards in m (rad); the gripper apart
    beta_grip: float = 1.0  # weight of the gripper reward (with physical_units)
    gamma: float = 0.9  # return discount over the T control steps (unstated in the paper)
    rl_objective: str = "exact"  # exact expectation over the M paths | reinforce (one path)
    evaluator: str = "privileged"  # a registered progress evaluator | none (reward off)
    evaluator_path: Optional[str] = None  # noqa: UP045 - vlm evaluator: local model folder
    reward_terms: Optional[list[Any]] = None  # noqa: UP045 - extra {name, fn, beta} rewards


@dataclasses.dataclass
class OptimNode:
    """``optim``: AdamW with a linear learning-rate decay (Table I)."""

    lr: float = 5.0e-4
    lr_final: float = 5.0e-5
    decay_steps: int = 100_000  # linear decay from lr to lr_final (Table I: 100K)
    steps: int = 150_000
    batch_size: int = 64  # sequences per step
    weight_decay: float = 0.0
    grad_clip: float = 1.0
    # exponential moving average of the weights (torch.optim.swa_utils.AveragedModel): the
    # exported and evaluated policy is the average; 0 turns it off (the optimised weights)
    ema_decay: float = 0.0


@dataclasses.dataclass
class LoggerNode:
    """``logger``: a TorchRL logger (csv | tensorboard | wandb | mlflow | trackio)."""

    backend: Optional[str] = "csv"  # noqa: UP045 - None: csv
    log_every: int = 50


@dataclasses.dataclass
class CheckpointNode:
    """``checkpoint``: atomic checkpoints and resumption."""

    every: int = 1000  # steps between checkpoints
    resume: bool = True  # continue from out_dir/checkpoint.pt when it exists


@dataclasses.dataclass
class EvalNode:
    """``eval``: closed-loop evaluation on validation seeds during and after training."""

    every: int = 0  # steps between evaluations during training (0: only at the end)
    episodes: int = 50
    workers: int = 2
    budget: Optional[list[int]] = None  # noqa: UP045 - (K, M); None -> model.inference_budget


@dataclasses.dataclass
class TaskNode:
    """``task`` (``configs/task/<name>.yaml``): the task's recipe; unset keys keep these."""

    name: str = MISSING  # registry name (mpcot_rl.envs.tasks)
    obs_mode: str = "state"
    control_mode: str = MISSING  # mirrors the registry's default control mode
    num_demos: int = 100
    action_interface: str = "relative_ee"  # relative_ee (cumulative) | absolute_joint
    state_features: Optional[str] = None  # noqa: UP045 - a feature set of the task's TaskSpec
    state_history: bool = False
    input_noise: float = 0.0
    trim_after_success: Optional[int] = None  # noqa: UP045
    normalization: str = "min_max"
    # evaluation episode length, recorded in the checkpoint's task.json (None: the registry's
    # eval_horizon); for demonstrations longer than the usual horizon
    max_episode_steps: Optional[int] = None  # noqa: UP045


@dataclasses.dataclass
class InitNode:
    """``init``: start from an exported policy and freeze parts of it (an add-on reasoner)."""

    from_policy: Optional[str] = None  # noqa: UP045 - exported policy folder (save_pretrained)
    # which parts to copy from it: any of backbone, head, reasoner (the normaliser goes with head)
    load: list[str] = dataclasses.field(default_factory=lambda: ["backbone", "head"])
    # parts whose parameters are not optimised: any of backbone, head, refiner, scorer
    freeze: list[str] = dataclasses.field(default_factory=list)


@dataclasses.dataclass
class ModelNode:
    """``model`` (``configs/model``): the variant and its budgets."""

    name: str = MISSING  # direct | latent_cot | mpcot
    train_budget: list[int] = MISSING  # (K, M) at training
    inference_budget: list[int] = MISSING  # (K, M) of the exported policy


@dataclasses.dataclass
class AblationNode:
    """``ablation`` (``configs/ablation``): reward weights, RL and diversity, aggregation."""

    name: str = MISSING
    suffix: str = ""
    beta_act: float = 1.0
    beta_prog: float = 1.0
    beta_end: float = 1.0
    lambda_rl: float = 1.0
    lambda_div: float = 0.05
    aggregation: Optional[str] = "soft"  # noqa: UP045 - soft | hard | uniform


def _sub(name: str, node: type) -> tuple[str, type, Any]:
    return (name, node, dataclasses.field(default_factory=node))


TRAIN_SCHEMA = dataclasses.make_dataclass(
    "TrainSchema",
    [
        ("seed", int, dataclasses.field(default=0)),
        ("device", str, dataclasses.field(default="auto")),
        ("num_threads", int, dataclasses.field(default=1)),
        ("out_dir", str, dataclasses.field(default=MISSING)),
        _sub("policy", POLICY_NODE),
        _sub("reasoner", REASONER_NODE),
        _sub("data", DataNode),
        _sub("loss", LossNode),
        _sub("optim", OptimNode),
        _sub("logger", LoggerNode),
        _sub("checkpoint", CheckpointNode),
        _sub("init", InitNode),
        _sub("eval", EvalNode),
        _sub("task", TaskNode),
        _sub("model", ModelNode),
        _sub("ablation", AblationNode),
    ],
)
"""The schema ``configs/train.yaml`` extends (registered as :data:`SCHEMA_NAME`)."""


def register_schema() -> None:
    """Registers :data:`TRAIN_SCHEMA` with Hydra's ``ConfigStore`` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=TRAIN_SCHEMA)
