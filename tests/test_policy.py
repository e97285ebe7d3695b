"""MPCoTPolicy: keys, units, branch decoding, gradients, checkpoints, chunked execution."""

from __future__ import annotations

import json

import pytest
import torch
from tensordict import NonTensorData, TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from mpcot_rl import ActionNormalizer, AdaptiveBudget, MPCoTPolicy, PolicyConfig
from mpcot_rl.policy import build_policy_from_config

S, A, H, D = 6, 3, 4, 16


def _config(**kw) -> PolicyConfig:
    base = dict(state_dim=S, dim=D, backbone_hidden=16, horizon=H, action_dim=A, head_hidden=16)
    return PolicyConfig(**{**base, **kw})


def _normalizer() -> ActionNormalizer:
    return ActionNormalizer(A, loc=[0.5, -1.0, 0.0], scale=[2.0, 0.5, 1.0])


def _policy(**kw) -> MPCoTPolicy:
    torch.manual_seed(0)
    return MPCoTPolicy(_config(**kw), normalizer=_normalizer())


def _td(batch: tuple[int, ...] = (2,), instruction: str = "push the cube") -> TensorDict:
    g = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            "observation": {"state": torch.randn(*batch, S, generator=g)},
            "language_instruction": instruction,
        },
        batch_size=batch,
    )


# --------------------------------------------------------------------------------------- config
@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"backbone": "cnn"}, "backbone must be one of"),
        ({"state_dim": 0}, "state_dim must be an integer >= 1, got 0"),
        ({"dim": -4}, "dim must be an integer >= 1, got -4"),
        ({"train_budget": (-1, 2)}, "K must be an integer >= 0, got -1"),
        ({"inference_budget": (5, 40)}, r"M must be an integer in \[1, max_width=16\], got 40"),
        ({"tau": 0.0}, "tau must be > 0, got 0.0"),
        ({"aggregation": "max"}, "aggregation must be one of .*got 'max'"),
        ({"normalization": "zscore"}, "got 'zscore'"),
        ({"dropout": 1.5}, r"dropout must be in \[0, 1\), got 1.5"),
    ],
)
def test_config_validation_quotes_bad_values(kwargs, message) -> None:
    with pytest.raises(ValueError, match=message):
        _config(**kwargs)


def test_config_round_trips_through_json() -> None:
    config = _config(backbone="vision_language", cameras=("image",), conv_channels=(8, 8))
    again = PolicyConfig.from_dict(json.loads(json.dumps(config.to_dict())))
    assert again == config
    with pytest.raises(ValueError, match="unknown PolicyConfig fields \\['depth'\\]"):
        PolicyConfig.from_dict({**config.to_dict(), "depth": 3})


# -------------------------------------------------------------------------------------- forward
def test_training_forward_writes_all_keys_in_env_units() -> None:
    policy = _policy().train()
    td = policy(_td((2, 3)))  # [B, T]
    assert td["context"].shape == (2, 3, D) and td["latent"].shape == (2, 3, D)
    assert td["paths"].batch_size == torch.Size([2, 3, 2])  # training budget (3, 2)
    for key in ("code", "z"):
        assert td["paths", key].shape == (2, 3, 2, D)
    for key in ("logits", "probs", "weight"):
        assert td["paths", key].shape == (2, 3, 2)
    assert td["vla_action", "chunk"].shape == (2, 3, H, A)
    assert td["paths", "chunk"].shape == (2, 3, 2, H, A)
    # env units: the head's normalised output mapped through the normaliser
    head, norm = policy.head, policy.normalizer
    torch.testing.assert_close(
        td["vla_action", "chunk"], norm.denormalize(head.decode(td["latent"]))
    )
    torch.testing.assert_close(
        td["paths", "chunk"], norm.denormalize(head.decode(td["paths", "z"]))
    )


def test_branch_decoding_is_switchable_and_off_in_eval() -> None:
    policy = _policy().eval()
    td = policy(_td())
    assert ("paths", "chunk") not in td.keys(include_nested=True)
    assert td["paths"].batch_size == torch.Size([2, 2])
    policy.decode_paths = True
    assert policy(_td())["paths", "chunk"].shape == (2, 2, H, A)
    policy.decode_paths = False
    assert ("paths", "chunk") not in policy.train()(_td()).keys(include_nested=True)


def test_budget_and_bypass_through_the_policy() -> None:
    policy = _policy().eval()
    with policy.budget(0, 1):
        td = policy(_td())
        assert torch.equal(td["latent"], td["context"])
    with policy.budget(5, 4):
        assert policy(_td())["paths"].batch_size == torch.Size([2, 4])
    assert (policy.reasoner.depth, policy.reasoner.width) == (3, 2)
    report = policy.parameter_overhead()
    assert report.extra == sum(p.numel() for p in policy.reasoner.parameters())
    assert report.backbone == sum(p.numel() for p in policy.backbone.parameters())


def test_gradients_reach_every_part_through_l1_bc() -> None:
    policy = _policy().train()
    td = policy(_td((4,)))
    target = torch.randn(4, H, A)
    norm = policy.normalizer
    loss = (norm.normalize(td["vla_action", "chunk"]) - norm.normalize(target)).abs().mean()
    loss.backward()
    parts = {
        "refiner": policy.reasoner.refiner,
        "scorer": policy.reasoner.scorer,  # through the soft aggregation weights
        "head": policy.head,
        "backbone MLP": policy.backbone.mlp,
        "instruction embedding": policy.backbone.instruction,
    }
    for name, module in parts.items():
        grads = [p.grad for p in module.parameters() if p.requires_grad]
        assert grads and all(g is not None for g in grads), name
        assert sum(g.abs().sum() for g in grads) > 0, name
    assert all(b.grad is None for b in policy.normalizer.buffers())


def test_vision_language_policy_forward_and_gradients() -> None:
    torch.manual_seed(0)
    config = _config(backbone="vision_language", conv_channels=(8, 8), backbone_hidden=16)
    policy = MPCoTPolicy(config).train()
    g = torch.Generator().manual_seed(0)
    img = lambda: torch.randint(0, 256, (2, 3, 32, 32), generator=g, dtype=torch.uint8)  # noqa: E731
    td = _td()
    td["observation", "image"], td["observation", "wrist_image"] = img(), img()
    out = policy(td)
    assert out["vla_action", "chunk"].shape == (2, H, A)
    out["vla_action", "chunk"].abs().mean().backward()
    assert policy.backbone.encoders[0].convs[0].weight.grad.abs().sum() > 0
    assert policy.reasoner.scorer.net[1].weight.grad.abs().sum() > 0


def test_adaptive_budget_drives_eval_calls_and_resets_on_is_init() -> None:
    ctrl = AdaptiveBudget(default=(5, 4), k_min=1, k_max=7, m_min=1, m_max=6)
    policy = MPCoTPolicy(_config(), adaptive_budget=ctrl).eval()
    td = _td()
    td["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    out = policy(td)
    assert out["paths"].batch_size[-1] == 4  # default budget at t = 0
    u = ctrl.uncertainty
    assert u is not None
    td2 = _td()
    out2 = policy(td2)
    assert out2["paths"].batch_size[-1] == ctrl.budget_for(u)[1]
    assert (policy.reasoner.depth, policy.reasoner.width) == (3, 2)  # not changed permanently
    out3 = policy(td)  # episode start again: the default budget
    assert out3["paths"].batch_size[-1] == 4


# ---------------------------------------------------------------------------------- checkpoints
def test_save_load_round_trip_gives_identical_actions(tmp_path) -> None:
    policy = _policy(inference_budget=(4, 3))
    policy.backbone.set_state_statistics(torch.full((S,), 0.5), torch.full((S,), 2.0))
    # move the weights off their initialisation so the round trip is meaningful
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    policy.eval().set_budget(4, 3)
    expected = policy(_td())
    path = policy.save_pretrained(tmp_path / "ckpt")
    meta = json.loads((path / "config.json").read_text())
    assert meta["normalizer"]["scale"] == [2.0, 0.5, 1.0]
    assert meta["config"]["dim"] == D
    loaded = MPCoTPolicy.from_pretrained(path)
    assert not loaded.training
    assert (loaded.reasoner.depth, loaded.reasoner.width) == (4, 3)
    got = loaded(_td())
    assert torch.equal(got["vla_action", "chunk"], expected["vla_action", "chunk"])
    assert torch.equal(loaded.normalizer.loc, policy.normalizer.loc)
    assert torch.equal(loaded.backbone.state_norm.std, policy.backbone.state_norm.std)


def test_loading_another_architecture_is_a_clear_error(tmp_path) -> None:
    path = _policy().save_pretrained(tmp_path / "a")
    meta = json.loads((path / "config.json").read_text())
    meta["config"]["dim"] = 32  # weights of a d=16 model under a d=32 config
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="do not fit the architecture"):
        MPCoTPolicy.from_pretrained(path)
    meta["config"]["dim"] = D
    meta["config"]["head_blocks"] = 3  # an extra block: missing weights
    (path / "config.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="missing"):
        MPCoTPolicy.from_pretrained(path)
    other = tmp_path / "hf"
    other.mkdir()
    (other / "config.json").write_text(json.dumps({"model_type": "qwen3_vl"}))
    (other / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="is not an MPCoTPolicy checkpoint"):
        MPCoTPolicy.from_pretrained(other)
    with pytest.raises(FileNotFoundError, match="no MPCoT policy checkpoint"):
        MPCoTPolicy.from_pretrained(tmp_path / "nothing")


def test_build_policy_from_training_config_and_demo_statistics() -> None:
    cfg = {
        "policy": {
            "backbone": "state",
            "dim": D,
            "horizon": H,
            "backbone_hidden": 16,
            "backbone_layers": 1,
            "head_hidden": 16,
            "head_blocks": 1,
            "instruction_dim": 8,
        },
        "reasoner": {"tau": 0.5, "jitter_scale": 0.01, "compute_dropout": True},
        "model": {"train_budget": [3, 2], "inference_budget": [5, 4]},
        "ablation": {"aggregation": "hard"},
    }
    meta = {
        "statistics": {
            "action": {
                "mean": [0.0] * A,
                "std": [1.0] * A,
                "min": [-2.0, -1.0, 0.0],
                "max": [2.0, 1.0, 0.0],
            },
            "state": {"mean": [1.0] * S, "std": [3.0] * S, "min": [0] * S, "max": [1] * S},
        }
    }
    policy = build_policy_from_config(cfg, meta)
    assert policy.config.state_dim == S and policy.config.action_dim == A
    assert policy.reasoner.aggregation == "hard" and policy.reasoner.tau == 0.5
    assert policy.reasoner.compute_dropout
    torch.testing.assert_close(policy.normalizer.scale, torch.tensor([2.0, 1.0, 1.0]))
    torch.testing.assert_close(policy.backbone.state_norm.mean, torch.ones(S))


# ---------------------------------------------------------------------------- chunked execution
class _MockEnv(EnvBase):
    """State observations, an instruction, and a record of every action it executes."""

    def __init__(self, batch_size: tuple[int, ...] = ()) -> None:
        super().__init__(batch_size=torch.Size(batch_size))
        bs = self.batch_size
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded((*bs, S)), shape=bs),
            language_instruction=NonTensor(shape=bs, example_data="push the cube"),
            shape=bs,
        )
        self.action_spec = Bounded(-10.0, 10.0, (*bs, A))
        self.reward_spec = Unbounded((*bs, 1))
        self.executed: list[torch.Tensor] = []

    def _obs(self) -> TensorDict:
        bs = self.batch_size
        td = TensorDict(
            {
                "observation": {"state": torch.randn(*bs, S)},
                "done": torch.zeros(*bs, 1, dtype=torch.bool),
                "terminated": torch.zeros(*bs, 1, dtype=torch.bool),
            },
            bs,
        )
        td.set("language_instruction", NonTensorData("push the cube", batch_size=bs))
        return td

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        return self._obs()

    def _step(self, tensordict) -> TensorDict:
        action = tensordict["action"]
        if action.shape != self.action_spec.shape:
            raise ValueError(f"action shape {tuple(action.shape)} != {self.action_spec.shape}")
        self.executed.append(action.clone())
        out = self._obs()
        out["reward"] = torch.zeros(*self.batch_size, 1)
        return out

    def _set_seed(self, seed):
        return seed


@pytest.mark.parametrize("batch", [(), (2,)])
def test_chunked_execution_predicts_h_and_executes_h(batch) -> None:
    env = TransformedEnv(_MockEnv(batch), InitTracker())
    policy = _policy().eval()
    chunks: list[torch.Tensor] = []
    policy.register_forward_hook(lambda m, i, out: chunks.append(out["vla_action", "chunk"]))
    actor = policy.as_chunked_actor()
    rollout = env.rollout(2 * H + 1, actor, break_when_any_done=False)
    assert rollout["action"].shape == (*batch, 2 * H + 1, A)
    assert len(chunks) == 3  # queried at steps 0, H and 2H
    executed = torch.stack(env.base_env.executed, dim=-2)  # (*batch, T, A)
    for q, chunk in enumerate(chunks):
        chunk = chunk.reshape(*batch, H, A)
        steps = executed[..., q * H : (q + 1) * H, :]
        assert torch.equal(steps, chunk[..., : steps.shape[-2], :])
    assert not rollout["action"].requires_grad


@pytest.mark.sim
@pytest.mark.slow
def test_chunked_execution_in_a_maniskill_env() -> None:
    pytest.importorskip("mani_skill")
    from mpcot_rl.envs import make_env

    env = make_env("PickCube", max_episode_steps=3 * 8)
    try:
        state_dim = env.observation_spec["observation", "state"].shape[-1]
        action_dim = env.action_spec.shape[-1]
        torch.manual_seed(0)
        policy = MPCoTPolicy(
            PolicyConfig(state_dim=state_dim, dim=32, backbone_hidden=32, action_dim=action_dim)
        ).eval()
        calls: list[torch.Tensor] = []
        policy.register_forward_hook(lambda m, i, out: calls.append(out["vla_action", "chunk"]))
        rollout = env.rollout(16, policy.as_chunked_actor(), break_when_any_done=False)
        assert rollout["action"].shape == (16, action_dim)
        assert len(calls) == 2
        torch.testing.assert_close(rollout["action"][:8], calls[0].reshape(8, action_dim))
        torch.testing.assert_close(rollout["action"][8:], calls[1].reshape(8, action_dim))
    finally:
        env.close()


def test_adaptive_budget_wrapper_matches_the_constructor_option() -> None:
    from mpcot_rl.policy import AdaptiveBudgetPolicy

    torch.manual_seed(0)
    plain = MPCoTPolicy(_config()).eval()
    kwargs = dict(default=(5, 4), k_min=1, k_max=7, m_min=1, m_max=6)
    wrapped = AdaptiveBudgetPolicy(plain, AdaptiveBudget(**kwargs))
    built = MPCoTPolicy(_config(), adaptive_budget=AdaptiveBudget(**kwargs)).eval()
    built.load_state_dict(plain.state_dict())
    for step in range(3):
        td = _td()
        td["is_init"] = torch.full((2, 1), step == 0, dtype=torch.bool)
        a, b = wrapped(td.clone()), built(td.clone())
        assert a["paths"].batch_size == b["paths"].batch_size
        torch.testing.assert_close(a["vla_action", "chunk"], b["vla_action", "chunk"])
    assert wrapped.controller.uncertainty == built.adaptive_budget.uncertainty
    assert (plain.reasoner.depth, plain.reasoner.width) == (3, 2)  # its own budget is unchanged
    with pytest.raises(TypeError, match="AdaptiveBudget"):
        AdaptiveBudgetPolicy(plain, (5, 4))
    # the wrapper's chunked actor takes the instruction override as the policy's does
    td = _td(instruction="push the cube")
    td["is_init"] = torch.ones(2, 1, dtype=torch.bool)
    actor = AdaptiveBudgetPolicy(plain, AdaptiveBudget(**kwargs)).as_chunked_actor(
        instruction="stack the cube"
    )
    reference = AdaptiveBudgetPolicy(plain, AdaptiveBudget(**kwargs))
    told = _td(instruction="stack the cube")
    told["is_init"] = td["is_init"].clone()
    expected = reference(told)["vla_action", "chunk"][:, 0]
    torch.testing.assert_close(actor(td)["action"], expected)
