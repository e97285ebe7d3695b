"""mpcot_rl.losses: estimator, path selection, diversity and the composite MPCoT loss."""

from __future__ import annotations

import math
from typing import ClassVar

import pytest
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

from mpcot_rl import functional as F
from mpcot_rl.losses import (
    REWARD_FUNCTIONS,
    DiversityLoss,
    MPCoTLoss,
    PathRewardEstimator,
    PathSelectionLoss,
    RewardInputs,
    RewardTerm,
    default_reward_terms,
    register_reward_term,
)

B, T, M, H, A, S, D = 2, 3, 2, 4, 7, 5, 8


# --------------------------------------------------------------------------------------------
# Test double: NOT the real policy. A minimal module honouring notes/CONTRACTS.md's policy
# contract (reads ("observation", "state"), writes context / paths / latent / chunks, has
# .normalizer and .reasoner.scorer), so the losses can be tested independently of mpcot_rl.policy.
# --------------------------------------------------------------------------------------------
class _DoubleNormalizer(nn.Module):
    def __init__(self, a: int) -> None:
        super().__init__()
        self.register_buffer("loc", torch.linspace(-0.2, 0.2, a))
        self.register_buffer("scale", torch.linspace(0.5, 2.0, a))

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale

    def denormalize(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.scale + self.loc


class _DoubleReasoner(nn.Module):
    def __init__(self, d: int, m: int) -> None:
        super().__init__()
        self.refiner_net = nn.Linear(2 * d, d)
        self.scorer = nn.Sequential(nn.Linear(d, 16), nn.GELU(), nn.Linear(16, 1))
        self.register_buffer("codes", 0.5 * torch.randn(m, d))
        self.tau = 0.7
        self.aggregation = "soft"

    def refiner(self, z: torch.Tensor, c: torch.Tensor) -> torch.Tensor:
        return self.refiner_net(
            torch.cat([nn.functional.layer_norm(z, z.shape[-1:]), c.expand_as(z)], -1)
        )

    def set_aggregation(self, aggregation: str) -> None:
        self.aggregation = aggregation


class ContractPolicyDouble(TensorDictModuleBase):
    """Test double of MPCoTPolicy (contract only; no claim to be the method's model)."""

    in_keys: ClassVar[list] = [("observation", "state")]
    out_keys: ClassVar[list] = [
        "context",
        ("paths", "code"),
        ("paths", "z"),
        ("paths", "logits"),
        ("paths", "probs"),
        ("paths", "chunk"),
        "latent",
        ("vla_action", "chunk"),
    ]

    def __init__(self) -> None:
        super().__init__()
        self.backbone = nn.Linear(S, D)
        self.reasoner = _DoubleReasoner(D, M)
        self.head = nn.Linear(D, H * A)
        self.normalizer = _DoubleNormalizer(A)

    def _decode(self, x: torch.Tensor) -> torch.Tensor:
        return self.normalizer.denormalize(self.head(x).unflatten(-1, (H, A)))

    def forward(self, td: TensorDictBase) -> TensorDictBase:
        c = self.backbone(td.get(("observation", "state")))  # (*B, d)
        codes = self.reasoner.codes.expand(*c.shape[:-1], M, D)  # (*B, M, d)
        z = c.unsqueeze(-2) + codes
        for _ in range(2):
            z = z + self.reasoner.refiner(z, c.unsqueeze(-2))
        logits = self.reasoner.scorer(z).squeeze(-1)  # (*B, M)
        probs = torch.softmax(logits / self.reasoner.tau, -1)
        if self.reasoner.aggregation == "soft":
            w = probs
        elif self.reasoner.aggregation == "uniform":
            w = torch.full_like(probs, 1.0 / M)
        else:
            w = nn.functional.one_hot(probs.argmax(-1), M).to(probs.dtype)
        latent = (w.unsqueeze(-1) * z).sum(-2)
        td.set("context", c)
        td.set(
            "paths",
            TensorDict(
                {"code": codes, "z": z, "logits": logits, "probs": probs, "chunk": self._decode(z)},
                batch_size=z.shape[:-1],
            ),
        )
        td.set("latent", latent)
        td.set(("vla_action", "chunk"), self._decode(latent))
        return td


def _make_batch(seed: int = 0, *, with_progress: bool = False) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    pad = torch.zeros(B, T, H, dtype=torch.bool)
    pad[0, 1, 2:] = True  # the chunk at step 1 of sequence 0 runs past its episode end,
    done = torch.zeros(B, T, 1, dtype=torch.bool)
    done[0, 1] = True  # and a new episode starts at step 2
    td = TensorDict(
        {
            "observation": {"state": torch.randn(B, T, S, generator=g)},
            "vla_action": {"chunk": torch.randn(B, T, H, A, generator=g) * 0.3},
            "action_is_pad": pad,
            "next": {"done": done},
        },
        [B, T],
    )
    if with_progress:
        td.set(
            "paths",
            TensorDict(
                {
                    "progress": torch.rand(B, T, M, generator=g),
                    "progress_valid": torch.rand(B, T, M, generator=g) > 0.2,
                },
                [B, T, M],
            ),
        )
    return td


def _grads(module: nn.Module) -> float:
    return sum(p.grad.abs().sum().item() for p in module.parameters() if p.grad is not None)


def _zero(policy: nn.Module) -> None:
    for p in policy.parameters():
        p.grad = None


def _assert_same(a: TensorDictBase, b: TensorDictBase) -> None:
    assert set(a.keys(True, True)) == set(b.keys(True, True))
    for key in a.keys(True, True):
        assert torch.equal(a.get(key), b.get(key)), key


def _loss(policy: nn.Module, **kwargs) -> MPCoTLoss:
    """The loss with its default estimator minus progress (the batches carry none)."""
    return MPCoTLoss(policy, **kwargs).make_value_estimator(beta_prog=0.0)


# ------------------------------------------------------------------------------ estimator
def test_estimator_matches_functional() -> None:
    td = _make_batch(with_progress=True)
    cand = torch.randn(B, T, M, H, A) * 0.3
    td.set(("paths", "chunk"), cand)
    est = PathRewardEstimator(gamma=0.8)
    est(td)
    pad, exp = td["action_is_pad"], td["vla_action", "chunk"]
    r_act = F.masked_action_consistency_reward(cand, exp, pad)
    r_end = F.masked_endpoint_consistency_reward(cand, exp, pad)
    r_prog = F.standardize_progress(td["paths", "progress"], td["paths", "progress_valid"])
    reward = r_act + r_prog + r_end
    ret = F.discounted_returns(reward, gamma=0.8, done=td["next", "done"])
    torch.testing.assert_close(td["paths", "reward_act"], r_act)
    torch.testing.assert_close(td["paths", "reward_prog"], r_prog)
    torch.testing.assert_close(td["paths", "reward_end"], r_end)
    torch.testing.assert_close(td["paths", "reward"], reward)
    torch.testing.assert_close(td["paths", "return"], ret)
    torch.testing.assert_close(td["paths", "advantage"], ret - ret.mean(-1, keepdim=True))
    for key in est.out_keys:
        assert not td.get(key).requires_grad
    # the episode boundary of sequence 0 sits at step 1: return == reward there
    torch.testing.assert_close(td["paths", "return"][0, 1], reward[0, 1])
    assert not torch.allclose(td["paths", "return"][1, 1], reward[1, 1])


def test_estimator_betas_and_evaluator_calls() -> None:
    calls = []

    def evaluator(td: TensorDictBase) -> TensorDictBase:
        calls.append(td.batch_size)
        td.set(("paths", "progress"), torch.linspace(0, 1, M).expand(B, T, M).clone())
        td.set(("paths", "progress_valid"), torch.ones(B, T, M, dtype=torch.bool))
        return td

    td = _make_batch()
    td.set(("paths", "chunk"), torch.randn(B, T, M, H, A))
    PathRewardEstimator(beta_act=0.0, beta_end=0.0, progress_evaluator=evaluator)(td)
    assert len(calls) == 1
    torch.testing.assert_close(td["paths", "reward"], td["paths", "reward_prog"])
    assert torch.equal(td["paths", "reward_act"], torch.zeros(B, T, M))
    torch.testing.assert_close(
        td["paths", "reward_prog"][..., -1], torch.ones(B, T), atol=1e-4, rtol=0
    )
    # progress already present: the evaluator is not called again
    PathRewardEstimator(progress_evaluator=evaluator)(td)
    assert len(calls) == 1
    # beta_prog = 0: never called
    td2 = _make_batch()
    td2.set(("paths", "chunk"), torch.randn(B, T, M, H, A))
    PathRewardEstimator(beta_prog=0.0, progress_evaluator=evaluator)(td2)
    assert len(calls) == 1
    assert torch.equal(td2["paths", "reward_prog"], torch.zeros(B, T, M))


def test_estimator_set_keys_and_transform() -> None:
    td = _make_batch()
    cand = torch.randn(B, T, M, H, A)
    td.set(("branches", "chunk"), cand)
    td.rename_key_(("vla_action", "chunk"), "expert_chunk")
    est = PathRewardEstimator(beta_prog=0.0, cumulative=False, action_transform=lambda x: 2.0 * x)
    est.set_keys(candidates=("branches", "chunk"), expert="expert_chunk", advantage="adv")
    assert ("branches", "chunk") in est.in_keys and "adv" in est.out_keys
    est(td)
    expected = F.masked_action_consistency_reward(
        2 * cand, 2 * td["expert_chunk"], td["action_is_pad"], cumulative=False
    )
    torch.testing.assert_close(td["paths", "reward_act"], expected)
    assert "adv" in td.keys()  # noqa: SIM118 - a TensorDict iterates over its batch
    with pytest.raises(ValueError):
        est.set_keys(not_a_key="x")


def test_estimator_custom_reward_term_shifts_the_advantage(monkeypatch) -> None:
    """A new reward is one registered function and one (name, function, beta) entry."""
    from mpcot_rl.losses import estimator as estimator_module

    monkeypatch.setattr(estimator_module, "REWARD_FUNCTIONS", dict(REWARD_FUNCTIONS))

    @register_reward_term("const")
    def const(inputs: RewardInputs) -> torch.Tensor:  # 1 for every path
        return torch.ones(inputs.path_shape)

    @register_reward_term("first")
    def first(inputs: RewardInputs) -> torch.Tensor:  # 1 for path 0, 0 for the others
        bonus = torch.zeros(inputs.path_shape)
        bonus[..., 0] = 1.0
        return bonus

    assert estimator_module.REWARD_FUNCTIONS["const"] is const
    with pytest.raises(ValueError, match="already registered"):
        register_reward_term("const", first)
    td = _make_batch(with_progress=True)
    td.set(("paths", "chunk"), torch.randn(B, T, M, H, A) * 0.3)
    base = PathRewardEstimator(gamma=0.8)(td.clone())
    # a constant shared by all paths moves rewards and returns, never the advantage
    terms = [*default_reward_terms(), RewardTerm("const", "const", 2.0)]
    shifted = PathRewardEstimator(gamma=0.8, reward_terms=terms)(td.clone())
    assert torch.equal(shifted["paths", "reward_const"], torch.ones(B, T, M))
    torch.testing.assert_close(shifted["paths", "reward"], base["paths", "reward"] + 2.0)
    torch.testing.assert_close(shifted["paths", "advantage"], base["paths", "advantage"])
    # a per-path bonus of beta on path 0: its discounted return, minus the path mean
    terms = [*default_reward_terms(), ("first", "first", 0.5)]
    est = PathRewardEstimator(gamma=0.8, reward_terms=terms)
    assert est.betas == {"act": 1.0, "prog": 1.0, "end": 1.0, "grip": 1.0, "first": 0.5}
    assert ("paths", "reward_first") in est.out_keys
    out = est(td.clone())
    bonus = torch.zeros(B, T, M)
    bonus[..., 0] = 0.5
    bonus_ret = F.discounted_returns(bonus, gamma=0.8, done=td["next", "done"])
    expected = base["paths", "advantage"] + bonus_ret - bonus_ret.mean(-1, keepdim=True)
    torch.testing.assert_close(out["paths", "advantage"], expected)
    assert (out["paths", "advantage"][..., 0] > base["paths", "advantage"][..., 0]).all()
    # the default terms are untouched by the extra one
    for name in ("act", "prog", "end", "grip"):
        key = ("paths", f"reward_{name}")
        torch.testing.assert_close(out[key], base[key], rtol=0, atol=0)
    # beta 0: the function is not called at all
    called = []
    PathRewardEstimator(reward_terms=[("spy", lambda x: called.append(1), 0.0)])(td.clone())
    assert called == []


def test_estimator_reward_terms_are_checked() -> None:
    td = _make_batch()
    td.set(("paths", "chunk"), torch.randn(B, T, M, H, A))
    with pytest.raises(ValueError, match="beta_\\* arguments weigh the default terms"):
        PathRewardEstimator(reward_terms=default_reward_terms(), beta_end=2.0)
    with pytest.raises(ValueError, match="unique"):
        PathRewardEstimator(reward_terms=[*default_reward_terms(), ("act", "end", 1.0)])
    with pytest.raises(ValueError, match="no reward function registered as 'nope'"):
        PathRewardEstimator(reward_terms=[("nope", "nope", 1.0)])
    with pytest.raises(ValueError, match="identifier"):
        PathRewardEstimator(reward_terms=[("a b", "act", 1.0)])
    bad = PathRewardEstimator(reward_terms=[("flat", lambda x: torch.zeros(M), 1.0)])
    with pytest.raises(ValueError, match="reward term 'flat' returned"):
        bad(td)
    # a "module:function" path resolves like a registered name
    by_path = PathRewardEstimator(
        reward_terms=[("act", "mpcot_rl.losses.estimator:action_consistency_term", 1.0)]
    )
    assert by_path.reward_terms[0].fn is REWARD_FUNCTIONS["act"]


# ------------------------------------------------------------------------- path selection
def test_path_selection_expectation_gradient_is_analytic() -> None:
    logits = torch.randn(B, M, dtype=torch.float64, requires_grad=True)
    adv = torch.randn(B, M, dtype=torch.float64)
    scorer = lambda z: logits  # noqa: E731 - the "scorer" returns fixed logits
    loss = PathSelectionLoss(scorer, tau=0.7, reduction="sum")
    td = TensorDict(
        {"paths": TensorDict({"z": torch.zeros(B, M, 3), "advantage": adv}, [B, M])}, [B]
    )
    loss(td)["loss_rl"].backward()
    p = torch.softmax(logits.detach() / 0.7, -1)
    # d/dl of -sum_m sg(p_m) A_m log p_m = -(1/tau) (p * A - p * sum_j p_j A_j)
    expected = -(p * adv - p * (p * adv).sum(-1, keepdim=True)) / 0.7
    torch.testing.assert_close(logits.grad, expected)


def test_path_selection_sample_mode_and_detached_inputs() -> None:
    torch.manual_seed(3)
    scorer = nn.Linear(D, 1)
    z = torch.randn(50, M, D, requires_grad=True)
    adv = torch.randn(50, M)
    td = TensorDict({"paths": TensorDict({"z": z, "advantage": adv}, [50, M])}, [50])
    per_state = PathSelectionLoss(scorer, mode="sample", reduction="none")(td)["loss_rl"]
    logp = torch.log_softmax(scorer(z).squeeze(-1) / 0.7, -1).detach()
    candidates = -(adv * logp)  # (50, M): the loss of each possible draw
    hit = (per_state.detach().unsqueeze(-1) - candidates).abs().min(-1).values
    assert per_state.shape == (50,) and hit.max() < 1e-5
    per_state.sum().backward()
    assert z.grad is None  # path states are detached: the term reaches the scorer only
    assert _grads(scorer) > 0
    with pytest.raises(ValueError):
        PathSelectionLoss(scorer, mode="bogus")


def test_path_selection_set_keys_reduction_and_estimator() -> None:
    scorer = nn.Linear(D, 1)
    z, adv = torch.randn(B, T, M, D), torch.randn(B, T, M)
    td = TensorDict({"zz": z, "aa": adv}, [B, T])
    loss = PathSelectionLoss(scorer, reduction="none")
    loss.set_keys(z="zz", advantage="aa")
    before = td.clone()
    none = loss(td)["loss_rl"]
    _assert_same(td, before)
    assert none.shape == (B, T)
    loss.reduction = "mean"
    torch.testing.assert_close(loss(td)["loss_rl"], none.mean())
    loss.reduction = "sum"
    torch.testing.assert_close(loss(td)["loss_rl"], none.sum())
    # missing advantage without estimator is an error; with one, the estimator fills it in
    batch = _make_batch()
    batch.set(("paths", "z"), z)
    batch.set(("paths", "chunk"), torch.randn(B, T, M, H, A))
    with pytest.raises(KeyError):
        PathSelectionLoss(scorer)(batch)
    out = PathSelectionLoss(scorer, estimator=PathRewardEstimator(beta_prog=0.0))(batch)
    assert ("paths", "advantage") not in batch.keys(True)
    assert torch.isfinite(out["loss_rl"])


# ------------------------------------------------------------------------------ diversity
def test_diversity_loss() -> None:
    z = torch.randn(B, T, M, D, requires_grad=True)
    td = TensorDict({"paths": TensorDict({"z": z}, [B, T, M])}, [B, T])
    out = DiversityLoss()(td)
    torch.testing.assert_close(out["loss_div"], F.diversity_penalty(z, gamma_div=D / 4).mean())
    assert not out["path_similarity"].requires_grad
    out["loss_div"].backward()
    assert z.grad.abs().sum() > 0
    custom = DiversityLoss(gamma_div=0.5, reduction="none")
    custom.set_keys(z="zz")
    per = custom(TensorDict({"zz": z.detach()}, [B, T]))["loss_div"]
    torch.testing.assert_close(per, F.diversity_penalty(z.detach(), gamma_div=0.5))
    one = DiversityLoss()(TensorDict({"paths": TensorDict({"z": z[:, :, :1]}, [B, T, 1])}, [B, T]))
    assert one["loss_div"].item() == 0.0


# ------------------------------------------------------------------------------ MPCoTLoss
def test_mpcot_loss_outputs_and_input_unchanged() -> None:
    torch.manual_seed(0)
    policy = ContractPolicyDouble()
    loss = MPCoTLoss(policy)
    for with_progress in (False, True):
        td = _make_batch(with_progress=with_progress)
        before = td.clone()
        out = loss(td)
        _assert_same(td, before)  # nothing written, not even the prediction over the expert
        losses = {k for k in out.keys() if k.startswith("loss_")}  # noqa: SIM118
        assert losses == {"loss_bc", "loss_rl", "loss_div"}
        for key in losses:
            assert out[key].requires_grad and out[key].shape == ()
        for key in ("path_entropy", "path_consistency", "path_similarity", "reward_mean"):
            assert not out[key].requires_grad, key
        assert 0.0 <= out["path_entropy"] <= math.log(M) + 1e-6
        assert 0.0 <= out["path_consistency"] <= 1.0
    assert out["progress_valid_fraction"] == before["paths", "progress_valid"].float().mean()


def test_mpcot_bc_value_in_normalised_units_with_mask() -> None:
    torch.manual_seed(1)
    policy = ContractPolicyDouble()
    td = _make_batch()
    out = MPCoTLoss(policy, lambda_rl=0.0, lambda_div=0.0)(td)
    assert set(out.keys()) == {
        "loss_bc",
        "path_entropy",
        "path_similarity",
        "path_similarity_raw",
        "path_spread",
    }
    pred = policy(td.copy())["vla_action", "chunk"]
    norm = policy.normalizer.normalize
    err = (norm(pred) - norm(td["vla_action", "chunk"])).abs()  # (B, T, H, A)
    valid = ~td["action_is_pad"]
    expected = err[valid].mean()
    torch.testing.assert_close(out["loss_bc"], expected)
    none = MPCoTLoss(policy, lambda_rl=0.0, reduction="none")(td)
    assert none["loss_bc"].shape == (B, T) and none["loss_div"].shape == (B, T)
    torch.testing.assert_close(none["loss_bc"][0, 1], err[0, 1, :2].mean())


def test_rl_term_reaches_only_the_scorer_and_bc_reaches_all() -> None:
    torch.manual_seed(2)
    policy = ContractPolicyDouble()
    td = _make_batch()
    parts = {
        "backbone": policy.backbone,
        "refiner": policy.reasoner.refiner_net,
        "scorer": policy.reasoner.scorer,
        "head": policy.head,
    }
    out = _loss(policy)(td)
    out["loss_rl"].backward()
    rl = {name: _grads(m) for name, m in parts.items()}
    assert rl["scorer"] > 0
    assert rl["backbone"] == rl["refiner"] == rl["head"] == 0.0
    _zero(policy)
    _loss(policy)(td)["loss_bc"].backward()
    bc = {name: _grads(m) for name, m in parts.items()}
    assert all(v > 0 for v in bc.values()), bc
    _zero(policy)
    _loss(policy)(td)["loss_div"].backward()
    div = {name: _grads(m) for name, m in parts.items()}
    assert div["refiner"] > 0 and div["scorer"] == 0.0 and div["head"] == 0.0


def test_mpcot_uses_given_advantage_and_estimator_when_missing() -> None:
    torch.manual_seed(3)
    policy = ContractPolicyDouble()

    class Spy(PathRewardEstimator):
        calls = 0

        def forward(self, td: TensorDictBase) -> TensorDictBase:
            Spy.calls += 1
            # the estimator must see the expert chunk, not the policy's prediction
            assert torch.equal(td["vla_action", "chunk"], batch["vla_action", "chunk"])
            return super().forward(td)

    batch = _make_batch()
    loss = MPCoTLoss(policy, estimator=Spy(beta_prog=0.0))
    loss(batch)
    assert Spy.calls == 1
    adv = torch.zeros(B, T, M)
    adv[..., 0] = 1.0
    adv[..., 1] = -1.0
    batch.set(("paths", "advantage"), adv)
    out = loss(batch)
    assert Spy.calls == 1  # precomputed advantage: no estimator call
    # the per-state loss with these advantages, recomputed by hand
    z = policy(batch.copy())["paths", "z"]
    logp = torch.log_softmax(policy.reasoner.scorer(z).squeeze(-1) / 0.7, -1)
    expected = -(logp.exp() * adv * logp).sum(-1).mean()
    torch.testing.assert_close(out["loss_rl"], expected)
    # lambda_rl=0 (BC only): no RL term and no estimator call
    MPCoTLoss(policy, estimator=Spy(), lambda_rl=0.0)(_make_batch())
    assert Spy.calls == 1


def test_mpcot_lambdas_and_set_keys() -> None:
    torch.manual_seed(4)
    policy = ContractPolicyDouble()
    td = _make_batch()
    base = _loss(policy, rl_mode="expectation")(td)
    scaled = _loss(policy, lambda_rl=2.0, lambda_div=0.1)(td)
    torch.testing.assert_close(scaled["loss_rl"], 2.0 * base["loss_rl"])
    torch.testing.assert_close(scaled["loss_div"], 2.0 * base["loss_div"])
    # remapped expert and pad keys, set before the estimator is built: forwarded to it
    remapped = td.clone()
    remapped.rename_key_(("vla_action", "chunk"), ("demo", "chunk"))
    remapped.rename_key_("action_is_pad", "pad")
    loss = MPCoTLoss(policy)
    loss.set_keys(expert=("demo", "chunk"), pad_mask="pad", done=("next", "ended"))
    loss.make_value_estimator(beta_prog=0.0)
    remapped.rename_key_(("next", "done"), ("next", "ended"))
    assert loss.estimator.tensor_keys.expert == ("demo", "chunk")
    assert loss.estimator.tensor_keys.done == ("next", "ended")
    out = loss(remapped)
    torch.testing.assert_close(out["loss_bc"], base["loss_bc"])
    torch.testing.assert_close(out["loss_rl"], base["loss_rl"])
    assert set(remapped.keys(True, True)) == set(
        td.clone()
        .rename_key_(("vla_action", "chunk"), ("demo", "chunk"))
        .rename_key_("action_is_pad", "pad")
        .rename_key_(("next", "done"), ("next", "ended"))
        .keys(True, True)
    )


def test_mpcot_reduction_sum_and_none_consistent() -> None:
    torch.manual_seed(5)
    policy = ContractPolicyDouble()
    td = _make_batch()
    td.set(("paths", "advantage"), torch.randn(B, T, M))
    none = MPCoTLoss(policy, reduction="none")(td)
    mean = MPCoTLoss(policy, reduction="mean")(td)
    total = MPCoTLoss(policy, reduction="sum")(td)
    for key in ("loss_rl", "loss_div"):
        assert none[key].shape == (B, T)
        torch.testing.assert_close(mean[key], none[key].mean())
        torch.testing.assert_close(total[key], none[key].sum())


def test_mpcot_rejects_policy_without_scorer() -> None:
    with pytest.raises(TypeError):
        MPCoTLoss(nn.Linear(2, 2))


# ------------------------------------------------------- MPCoTLoss: the TorchRL-style API
_LEGACY_SETTINGS = [
    {"beta_prog": 0.0},
    {"gamma": 0.5, "beta_act": 0.5, "beta_end": 2.0, "beta_prog": 0.0},
    {"gamma": 0.8},  # with progress in the batch: all three rewards
    {"beta_prog": 0.0, "action_scale": (0.1,) * 3 + (0.0,) * 4, "gripper_index": 6},
    {"beta_prog": 0.0, "action_scale": (0.1,) * 6 + (0.0,), "gripper_index": 6, "beta_grip": 0.5},
    {"beta_prog": 0.0, "cumulative": False, "action_scale": (1.0,) * 7},  # scale dropped
]


@pytest.mark.parametrize("settings", _LEGACY_SETTINGS)
def test_old_kwargs_and_new_api_give_the_same_loss(settings: dict) -> None:
    """Deprecated constructor settings build the estimator make_value_estimator builds."""
    torch.manual_seed(10)
    policy = ContractPolicyDouble()
    td = _make_batch(with_progress="beta_prog" not in settings)
    with pytest.warns(DeprecationWarning, match="make_value_estimator"):
        old = MPCoTLoss(policy, lambda_div=0.1, **settings)
    new_settings = dict(settings)
    if not new_settings.get("cumulative", True):
        new_settings.pop("action_scale")  # the old constructor ignored it for absolute actions
    new = MPCoTLoss(policy, lambda_div=0.1).make_value_estimator(**new_settings)
    explicit = MPCoTLoss(
        policy,
        lambda_div=0.1,
        estimator=PathRewardEstimator(
            **new_settings,
            action_transform=None
            if settings.get("cumulative", True)
            else policy.normalizer.normalize,
        ),
    )
    assert repr(old.estimator) == repr(new.estimator) == repr(explicit.estimator)
    a, b, c = old(td), new(td), explicit(td)
    assert set(a.keys()) == set(b.keys()) == set(c.keys())
    assert {"loss_bc", "loss_rl", "loss_div", "reward_mean"} <= set(a.keys())
    for key in a.keys():  # noqa: SIM118 - a TensorDict iterates over its batch
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
        torch.testing.assert_close(a[key], c[key], rtol=0, atol=0, msg=key)
    # and the estimators write the same rewards, returns and advantages
    est_in = td.clone()
    est_in.set(("paths", "chunk"), torch.randn(B, T, M, H, A) * 0.3)
    ra, rb = old.estimator(est_in.clone()), new.estimator(est_in.clone())
    for key in old.estimator.out_keys:
        torch.testing.assert_close(ra[key], rb[key], rtol=0, atol=0, msg=str(key))


def test_use_rewards_is_deprecated_for_lambda_rl() -> None:
    torch.manual_seed(11)
    policy = ContractPolicyDouble()
    td = _make_batch()
    with pytest.warns(DeprecationWarning, match="lambda_rl=0.0"):
        old = MPCoTLoss(policy, use_rewards=False)
    assert old.lambda_rl == 0.0
    a, b = old(td), MPCoTLoss(policy, lambda_rl=0.0)(td)
    assert "loss_rl" not in a.keys() and set(a.keys()) == set(b.keys())  # noqa: SIM118
    for key in a.keys():  # noqa: SIM118
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    with pytest.warns(DeprecationWarning, match="use_rewards"):
        assert MPCoTLoss(policy, use_rewards=True).lambda_rl == 1.0


def test_aggregation_is_checked_never_set() -> None:
    policy = ContractPolicyDouble()
    assert policy.reasoner.aggregation == "soft"
    with pytest.raises(ValueError, match=r"policy\.reasoner\.set_aggregation\('uniform'\)"):
        MPCoTLoss(policy, aggregation="uniform")
    assert policy.reasoner.aggregation == "soft"  # not mutated
    with pytest.raises(ValueError, match="aggregation must be one of"):
        MPCoTLoss(policy, aggregation="max")
    with pytest.warns(DeprecationWarning, match="aggregation is the policy's"):
        MPCoTLoss(policy, aggregation="soft")  # the same rule: redundant, accepted for now
    policy.reasoner.set_aggregation("uniform")  # the way to change it
    td = _make_batch()
    out = _loss(policy)(td)
    assert policy.reasoner.aggregation == "uniform"
    assert torch.isfinite(out["loss_rl"])


def test_make_value_estimator_follows_torchrl_conventions() -> None:
    from torchrl.objectives import ValueEstimators

    torch.manual_seed(12)
    policy = ContractPolicyDouble()
    loss = MPCoTLoss(policy)
    assert loss.value_type is PathRewardEstimator
    # no estimator given: the default is built on first use, with the paper's settings
    assert loss.estimator is loss.value_estimator
    assert repr(loss.estimator) == repr(PathRewardEstimator())
    assert loss.make_value_estimator(gamma=0.3, beta_prog=0.0) is loss  # chaining
    assert loss.estimator.gamma == 0.3 and loss.estimator.betas["prog"] == 0.0
    # absolute actions: compared in the policy's normalised units
    loss.make_value_estimator(cumulative=False)
    assert loss.estimator.action_transform == policy.normalizer.normalize
    # an instance is used as it is, and its keys follow the loss's
    loss.set_keys(done=("next", "ended"))
    est = PathRewardEstimator(gamma=0.7)
    assert loss.make_value_estimator(est).estimator is est
    assert est.tensor_keys.done == ("next", "ended")
    loss.set_keys(advantage="adv")
    assert est.tensor_keys.advantage == "adv"
    with pytest.raises(ValueError, match="with an estimator instance"):
        loss.make_value_estimator(est, gamma=0.5)
    with pytest.raises(NotImplementedError, match="value network"):
        loss.make_value_estimator(ValueEstimators.GAE)
    with pytest.raises(TypeError):
        loss.make_value_estimator(gamma=0.5, no_such_setting=1.0)
    with pytest.raises(ValueError, match="both given"):
        MPCoTLoss(policy, estimator=est, gamma=0.5)
    with pytest.raises(TypeError, match="unexpected keyword"):
        MPCoTLoss(policy, lambda_rll=1.0)
    # the estimator is a submodule, as TorchRL's value estimators are
    assert dict(loss.named_modules())["_value_estimator"] is est


# ---------------------------------------------------------------------- with the real MPCoTPolicy
def _real_policy(**overrides):
    from mpcot_rl.policy import ActionNormalizer, MPCoTPolicy, PolicyConfig

    config = PolicyConfig(
        state_dim=S, dim=16, backbone_hidden=32, horizon=H, action_dim=A, **overrides
    )
    normalizer = ActionNormalizer.fit(torch.randn(64, A) * 0.5)
    return MPCoTPolicy(config, normalizer=normalizer).train()


def _real_batch() -> TensorDict:
    td = _make_batch()
    td.set_non_tensor("language_instruction", "pick up the red cube")
    return td


def test_real_policy_loss_terms_and_input_unchanged() -> None:
    torch.manual_seed(6)
    policy = _real_policy()
    td = _real_batch()
    before = td.clone()
    out = _loss(policy)(td)
    _assert_same(td, before)
    assert td.get_non_tensor("language_instruction") == "pick up the red cube"
    assert {k for k in out.keys() if k.startswith("loss_")} == {"loss_bc", "loss_rl", "loss_div"}  # noqa: SIM118
    assert all(torch.isfinite(v) for v in out.values())
    assert MPCoTLoss(policy).path_selection.tau == policy.reasoner.tau


def test_real_policy_rl_reaches_only_the_scorer() -> None:
    torch.manual_seed(7)
    policy = _real_policy()
    td = _real_batch()
    parts = {
        "backbone": policy.backbone,
        "refiner": policy.reasoner.refiner,
        "scorer": policy.reasoner.scorer,
        "head": policy.head,
    }
    loss = _loss(policy)
    loss(td)["loss_rl"].backward()
    rl = {name: _grads(m) for name, m in parts.items()}
    assert rl["scorer"] > 0, rl
    assert rl["backbone"] == rl["refiner"] == rl["head"] == 0.0, rl
    _zero(policy)
    loss(td)["loss_bc"].backward()
    bc = {name: _grads(m) for name, m in parts.items()}
    assert all(v > 0 for v in bc.values()), bc
    _zero(policy)
    out = loss(td)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    assert all(p.grad is not None for p in policy.reasoner.scorer.parameters())


def test_real_policy_aggregation_is_the_policys() -> None:
    policy = _real_policy()
    with pytest.raises(ValueError, match=r"policy\.reasoner\.set_aggregation\('hard'\)"):
        MPCoTLoss(policy, aggregation="hard")
    assert policy.reasoner.aggregation == "soft"  # the loss never changes the model
    policy.reasoner.set_aggregation("hard")
    out = _loss(policy)(_real_batch())
    assert torch.isfinite(out["loss_rl"])
    assert policy.reasoner.aggregation == "hard"


def test_real_policy_with_privileged_progress_evaluator() -> None:
    """The training path: MPCoTLoss -> estimator -> privileged evaluator on a [B, T] batch."""
    from mpcot_rl.policy import MPCoTPolicy, PolicyConfig
    from mpcot_rl.progress import PrivilegedProgressEvaluator

    torch.manual_seed(8)
    config = PolicyConfig(state_dim=S, dim=16, backbone_hidden=32, horizon=H, action_dim=4)
    policy = MPCoTPolicy(config).train()
    evaluator = PrivilegedProgressEvaluator("PickCube")  # pd_ee_delta_pos: 4-D actions
    td = _real_batch()
    td.set(("vla_action", "chunk"), torch.randn(B, T, H, 4).clamp(-1, 1))
    pose = torch.tensor([0.0, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0]).expand(B, T, 7)
    td.set(
        "privileged",
        TensorDict(
            {
                "tcp_pose": pose,
                "obj_pose": pose - torch.tensor([0.0, 0.0, 0.08, 0.0, 0.0, 0.0, 0.0]),
                "goal_pose": pose + torch.tensor([0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 0.0]),
                "is_grasped": torch.zeros(B, T, 1, dtype=torch.bool),
            },
            [B, T],
        ),
    )
    before = td.clone()
    out = MPCoTLoss(policy).make_value_estimator(progress_evaluator=evaluator)(td)
    _assert_same(td, before)
    assert out["progress_valid_fraction"] == 1.0
    assert evaluator.num_scored == B * T * M and evaluator.num_errors == 0
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
