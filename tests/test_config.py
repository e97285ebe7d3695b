"""Config truth: PolicyConfig is the schema of the training config's policy / reasoner nodes."""

from __future__ import annotations

import dataclasses

import pytest
import yaml

from mpcot_rl.config_schema import POLICY_NODE, REASONER_NODE
from mpcot_rl.policy import (
    NODE_FIELDS,
    NOT_IN_NODES,
    REASONER_FIELDS,
    PolicyConfig,
    build_policy_from_config,
    policy_config_kwargs,
)
from mpcot_rl.training import config_dir, load_config

DEFAULTS = {f.name: f.default for f in dataclasses.fields(PolicyConfig)}


def _meta(state_dim: int = 5, action_dim: int = 3) -> dict:
    return {
        "statistics": {
            "action": {
                "mean": [0.0] * action_dim,
                "std": [1.0] * action_dim,
                "min": [-1.0] * action_dim,
                "max": [1.0] * action_dim,
            },
            "state": {"mean": [0.0] * state_dim, "std": [1.0] * state_dim},
        }
    }


def test_every_policyconfig_field_has_one_home() -> None:
    fields = {f.name for f in dataclasses.fields(PolicyConfig)}
    assert set(NODE_FIELDS) | set(NOT_IN_NODES) == fields
    assert not set(NODE_FIELDS) & set(NOT_IN_NODES)
    assert {f.name for f in dataclasses.fields(POLICY_NODE)} == set(NODE_FIELDS) - set(
        REASONER_FIELDS
    )
    assert {f.name for f in dataclasses.fields(REASONER_NODE)} == set(REASONER_FIELDS)


def test_composed_nodes_are_the_dataclass_plus_the_recipe() -> None:
    cfg = load_config()
    raw = yaml.safe_load((config_dir() / "train.yaml").read_text())
    for node, group in ((cfg.policy, "policy"), (cfg.reasoner, "reasoner")):
        written = raw[group]
        for key in node:
            value = node[key]
            value = (
                list(value) if hasattr(value, "__len__") and not isinstance(value, str) else value
            )
            default = DEFAULTS[key]
            default = list(default) if isinstance(default, tuple) else default
            if key not in written:
                assert value == default, f"{group}.{key}: {value!r} is not the dataclass default"
            elif not str(written[key]).startswith("${"):
                # a literal line in train.yaml is there because the recipe differs
                assert written[key] != default, f"{group}.{key} restates the dataclass default"


def test_bad_keys_and_types_are_refused_when_composing() -> None:
    with pytest.raises(ValueError, match=r"policy\.backbone_hiden"):
        load_config(["policy.backbone_hiden=64"])
    with pytest.raises(ValueError, match=r"policy\.dim=wide"):
        load_config(["policy.dim=wide"])
    with pytest.raises(ValueError, match=r"reasoner\.tau"):
        load_config(["reasoner.tau=abc"])
    # a field train.yaml does not write is still there to override, without a '+'
    cfg = load_config(["policy.conv_channels=[16,32]", "reasoner.max_width=8"])
    assert list(cfg.policy.conv_channels) == [16, 32] and cfg.reasoner.max_width == 8


def test_the_built_policy_has_exactly_the_composed_settings() -> None:
    cfg = load_config(["experiment=tiny_cpu", "task=stackcube", "reasoner.tau=0.3"])
    policy = build_policy_from_config(cfg, _meta(state_dim=48))  # StackCube's raw state
    for key in NODE_FIELDS:
        group = cfg.reasoner if key in REASONER_FIELDS else cfg.policy
        expected = group[key]
        if hasattr(expected, "__len__") and not isinstance(expected, str):
            expected = tuple(expected)
        assert getattr(policy.config, key) == expected, key
    assert policy.config.tau == 0.3 and policy.config.dim == 128  # override, tiny_cpu
    assert policy.config.state_history  # StackCube's task config asks for it
    assert policy.config.train_budget == tuple(cfg.model.train_budget)
    assert (policy.config.state_dim, policy.config.action_dim) == (48, 3)


def test_plain_mappings_work_and_unknown_keys_are_named() -> None:
    kwargs = policy_config_kwargs({"dim": 16, "cameras": ["image"]}, {"tau": 0.2})
    assert kwargs == {"dim": 16, "cameras": ("image",), "tau": 0.2}
    with pytest.raises(
        ValueError, match=r"policy has keys that are not PolicyConfig fields: \['dimm'\]"
    ):
        policy_config_kwargs({"dimm": 16}, None)
    with pytest.raises(ValueError, match=r"reasoner has keys .*\['dim'\]"):
        policy_config_kwargs(None, {"dim": 16})  # dim lives under policy


# ------------------------------------------------- the other nodes: typed in config_schema
def test_every_node_is_typed_and_train_yaml_writes_no_default_again() -> None:
    """data / loss / optim / ... are dataclasses; train.yaml restates none of their defaults."""
    from omegaconf import OmegaConf

    from mpcot_rl.config_schema import TRAIN_SCHEMA

    schema = OmegaConf.structured(TRAIN_SCHEMA)
    raw = yaml.safe_load((config_dir() / "train.yaml").read_text())
    for group in ("data", "loss", "optim", "logger", "checkpoint", "eval"):
        assert OmegaConf.get_type(schema, group) is not dict, group
        for key, value in (raw.get(group) or {}).items():
            assert key in list(schema[group].keys()), f"{group}.{key} is not in the schema"
            if not str(value).startswith("${") and not OmegaConf.is_missing(schema[group], key):
                assert value != schema[group][key], f"{group}.{key} restates the schema default"
    cfg = load_config()
    assert cfg.loss.lambda_wta == 0.0 and cfg.optim.steps == 150_000 and cfg.eval.budget is None


def test_misspelt_or_mistyped_keys_of_any_node_are_refused(tmp_path) -> None:
    import shutil

    # ("+key=value" is Hydra's explicit "add this key" and stays allowed)
    for bad in ("optim.lrr=1", "optim.steps=many", "loss.lamda_wta=1", "eval.every=soon"):
        with pytest.raises(ValueError, match="bad training config override"):
            load_config([bad])
    # a task recipe with a key the task node does not have is refused too
    folder = tmp_path / "configs"
    shutil.copytree(config_dir(), folder)
    (folder / "task" / "pickcube.yaml").write_text(
        "name: PickCube\ncontrol_mode: pd_ee_delta_pos\nstate_featurs: pickcube_relative\n"
    )
    with pytest.raises(ValueError, match="state_featurs"):
        load_config([], config_path=str(folder))
    # and a minimal recipe gets the node's defaults for everything it does not write
    (folder / "task" / "pickcube.yaml").write_text(
        "name: PickCube\ncontrol_mode: pd_ee_delta_pos\n"
    )
    cfg = load_config([], config_path=str(folder))
    assert cfg.task.obs_mode == "state" and cfg.task.state_features is None
    assert cfg.policy.state_features is None  # the recipe's interpolation reads the task node
