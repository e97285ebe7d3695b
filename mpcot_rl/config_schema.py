"""The training config's ``policy`` and ``reasoner`` nodes, typed from :class:`PolicyConfig`.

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

Fields that are not set from these nodes: ``state_dim`` / ``action_dim`` (from the demo set's
statistics), ``train_budget`` / ``inference_budget`` (``model``), ``aggregation``
(``ablation``) and ``decode_paths`` (a runtime switch).

Examples:
    >>> from omegaconf import OmegaConf
    >>> node = OmegaConf.structured(POLICY_NODE)
    >>> node.backbone_hidden, node.cameras
    (256, ['image', 'wrist_image'])
    >>> sorted(REASONER_FIELDS)[:3]
    ['bypass_prob', 'code_scale', 'code_scale_mode']
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Optional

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

TRAIN_SCHEMA = dataclasses.make_dataclass(
    "TrainSchema",
    [
        ("policy", POLICY_NODE, dataclasses.field(default_factory=POLICY_NODE)),
        ("reasoner", REASONER_NODE, dataclasses.field(default_factory=REASONER_NODE)),
    ]
    + [
        # the other nodes stay free-form (their YAML is their definition)
        (key, Any, dataclasses.field(default=None))
        for key in (
            "seed",
            "device",
            "num_threads",
            "out_dir",
            "data",
            "loss",
            "optim",
            "logger",
            "checkpoint",
            "eval",
            "task",
            "model",
            "ablation",
        )
    ],
)
"""The schema ``configs/train.yaml`` extends (registered as :data:`SCHEMA_NAME`)."""


def register_schema() -> None:
    """Registers :data:`TRAIN_SCHEMA` with Hydra's ``ConfigStore`` (idempotent)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=SCHEMA_NAME, node=TRAIN_SCHEMA)
