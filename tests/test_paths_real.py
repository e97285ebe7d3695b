"""Issue 9's mechanism defects, each with a test that would have caught it.

1. dropout masks shared across the path axis; 2. code scale / gamma_div relative to the latent
geometry; 3. path metrics that can see diversity; 5. bypass draws in compute dropout; 6. the
progress evaluator is frozen and never optimised; 7. rewards in physical units with the gripper
apart; 8. no estimator call at M = 1. Plus the winner-takes-all option.
"""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from mpcot_rl import LatentReasoner
from mpcot_rl import functional as F
from mpcot_rl.envs import get_task
from mpcot_rl.losses import DiversityLoss, MPCoTLoss, PathRewardEstimator
from mpcot_rl.policy import ActionNormalizer, MPCoTPolicy, PolicyConfig

D, B, T, H, S = 32, 4, 3, 4, 6


def _policy(action_dim: int = 4, **overrides) -> MPCoTPolicy:
    torch.manual_seed(0)
    config = PolicyConfig(
        state_dim=S, dim=D, backbone_hidden=32, horizon=H, action_dim=action_dim, **overrides
    )
    normalizer = ActionNormalizer.fit(torch.rand(64, action_dim) * 2 - 1)
    return MPCoTPolicy(config, normalizer=normalizer).train()


def _batch(action_dim: int = 4) -> TensorDict:
    g = torch.Generator().manual_seed(3)
    td = TensorDict(
        {
            "observation": {"state": torch.randn(B, T, S, generator=g)},
            "vla_action": {"chunk": torch.rand(B, T, H, action_dim, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(B, T, H, dtype=torch.bool),
            "next": {"done": torch.zeros(B, T, 1, dtype=torch.bool)},
        },
        [B, T],
    )
    td.set_non_tensor("language_instruction", "pick up the red cube")
    return td


# ------------------------------------------------------------------ 1. dropout across paths
def test_identical_codes_give_identical_paths_in_training_mode() -> None:
    reasoner = LatentReasoner(D, depth=3, width=4, dropout=0.5, jitter_scale=0.0).train()
    context = torch.randn(5, D)
    codes = torch.randn(1, D).expand(4, D) * 0.3  # the same code for all four paths
    z = reasoner.reason(context, codes=codes).z  # (5, 4, D)
    torch.testing.assert_close(z, z[:, :1].expand_as(z), rtol=0, atol=0)
    # dropout is still on: the training output differs from the evaluation-mode refinement
    reasoner.eval()
    with torch.no_grad():
        c = context.unsqueeze(-2)
        z_eval = c + codes
        for _ in range(3):
            z_eval = z_eval + reasoner.refiner(z_eval, c)
    assert not torch.allclose(z, z_eval)


def test_dropout_mask_differs_between_states_and_keeps_expectation() -> None:
    torch.manual_seed(1)
    from mpcot_rl.reasoning import Refiner

    refiner = Refiner(8, dropout=0.5).train()
    h = torch.ones(4000, 3, 32)
    out = refiner._path_shared_dropout(h)
    assert torch.equal(out[:, 0], out[:, 1]) and torch.equal(out[:, 1], out[:, 2])
    assert not torch.equal(out[0], out[1])  # another state, another mask
    assert abs(out.mean().item() - 1.0) < 0.02  # inverted dropout keeps E[h]


def test_training_path_distance_is_not_inflated_by_dropout() -> None:
    """Before the fix, d = 128: squared distance 8.7 in training vs 0.1 in evaluation mode."""
    torch.manual_seed(2)
    reasoner = LatentReasoner(128, depth=3, width=2, jitter_scale=0.0)
    context = torch.nn.functional.layer_norm(torch.randn(256, 128), (128,))
    codes = reasoner.inference_codes(2)
    sq = {}
    for mode in ("train", "eval"):
        reasoner.train(mode == "train")
        with torch.no_grad():
            z = reasoner.reason(context, codes=codes).z
        sq[mode] = (z[:, 0] - z[:, 1]).pow(2).sum(-1).mean().item()
    assert sq["train"] < 3 * sq["eval"], sq


# --------------------------------------------------------------- 2. geometry-relative scales
def test_relative_code_scale_is_a_norm_ratio_to_the_context() -> None:
    reasoner = LatentReasoner(D, width=3, code_scale=0.5, code_scale_mode="relative").eval()
    for scale in (0.1, 10.0):
        context = torch.randn(64, D) * scale
        out = reasoner.reason(context)
        with reasoner.budget(0, 3):
            z0 = reasoner.reason(context).z  # K = 0: z = c + e
        ratio = (z0 - context.unsqueeze(-2)).norm(dim=-1) / context.norm(dim=-1, keepdim=True)
        assert 0.3 < ratio.mean().item() < 0.7, (scale, ratio.mean())
        assert torch.isfinite(out.latent).all()
    with pytest.raises(ValueError, match="code_scale_mode must be one of"):
        LatentReasoner(D, code_scale_mode="per-path")


def test_median_gamma_gives_the_diversity_term_a_pull() -> None:
    """At the paper's code scale, d / 4 leaves the kernel at ~1 with almost no gradient."""
    torch.manual_seed(3)
    c = torch.nn.functional.layer_norm(torch.randn(64, 1, 128), (128,))
    z = (c + 0.02 * torch.randn(64, 2, 128)).requires_grad_(True)
    grads = {}
    for gamma in (None, "median"):
        z.grad = None
        loss = DiversityLoss(gamma_div=gamma)(TensorDict({"paths": {"z": z}}, [64]))["loss_div"]
        loss.backward()
        grads[gamma] = (z.grad.norm().item(), loss.item())
    assert grads[None][1] > 0.99  # kernel saturated
    assert grads["median"][1] < 0.6  # near exp(-1)
    assert grads["median"][0] > 50 * grads[None][0], grads
    with pytest.raises(ValueError, match="'median'"):
        DiversityLoss(gamma_div="mean")


# -------------------------------------------------------------------- 3. metrics that see
def test_refinement_similarity_and_spread_see_what_raw_cosine_hides() -> None:
    torch.manual_seed(4)
    reasoner = LatentReasoner(128, width=4).eval()  # untrained, the paper's code scale
    context = torch.nn.functional.layer_norm(torch.randn(32, 128), (128,))
    with reasoner.budget(0, 4):  # z_m = c + e_m: the paths differ by independent codes only
        z0 = reasoner.reason(context).z
    assert F.path_similarity(z0).mean() > 0.99  # the old metric: "identical"
    assert F.refinement_similarity(z0, context).mean().abs() < 0.1  # independent hypotheses
    assert 0 < F.path_spread(z0).mean() < 0.1
    # untrained refinement adds nearly the same residual to every path: the new metric says so
    z = reasoner.reason(context).z
    assert F.refinement_similarity(z, context).mean() > 0.9
    same = context.unsqueeze(-2).expand(32, 4, 128)
    assert F.path_spread(same).abs().max() == 0


# ------------------------------------------------------------------- 5. bypass in training
def test_compute_dropout_draws_the_bypass_with_its_probability() -> None:
    torch.manual_seed(5)
    reasoner = LatentReasoner(D, depth=3, width=2, compute_dropout=True, bypass_prob=0.25)
    reasoner.train()
    context = torch.randn(3, D)
    draws = [reasoner.reason(context) for _ in range(400)]
    bypass = [o for o in draws if o.z.shape[-2] == 1 and torch.equal(o.latent, context)]
    assert 60 < len(bypass) < 140  # 100 expected
    always = LatentReasoner(D, depth=3, width=2, compute_dropout=True, bypass_prob=1.0).train()
    assert torch.equal(always.reason(context).latent, context)
    with pytest.raises(ValueError, match="bypass_prob must be in"):
        LatentReasoner(D, bypass_prob=1.5)


def test_code_seed_gives_other_prefix_stable_codes_and_restores() -> None:
    reasoner = LatentReasoner(D, max_width=8)
    base = reasoner.inference_codes(4).clone()
    with reasoner.code_seed_context(11):
        other = reasoner.inference_codes(4).clone()
        assert torch.equal(reasoner.inference_codes(2), other[:2])
    assert not torch.allclose(base, other)
    assert torch.equal(reasoner.inference_codes(4), base)


# -------------------------------------------------------------- 6. the evaluator is frozen
def test_training_freezes_the_progress_evaluator(monkeypatch) -> None:
    from mpcot_rl import training

    class Evaluator(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.big = nn.Linear(8, 8)

        def forward(self, td):
            return td

    evaluator = Evaluator()
    monkeypatch.setattr(training, "build_progress_evaluator", lambda cfg: evaluator)
    cfg = training.load_config(["experiment=tiny_cpu"])
    policy = _policy()
    loss = training.build_loss(cfg, policy)
    assert not any(p.requires_grad for p in evaluator.parameters())
    assert any(p is evaluator.big.weight for p in loss.parameters())  # held by the loss module
    trainable = {id(p) for p in loss.parameters() if p.requires_grad}
    assert trainable == {id(p) for p in policy.parameters()}


# -------------------------------------------------------------- 7. physical units, gripper
def test_rewards_in_metres_with_the_gripper_apart() -> None:
    convention = get_task("PickCube").action_convention("pd_ee_delta_pos")
    scale, grip = convention.physical_scale(), convention.gripper_index
    assert scale == (0.1, 0.1, 0.1, 0.0) and grip == 3
    est = PathRewardEstimator(beta_prog=0.0, action_scale=scale, gripper_index=grip)
    expert = torch.zeros(H, 4)
    cand = torch.zeros(3, H, 4)
    cand[1, :, 3] = 2.0  # gripper on the other side at every step, no translation error
    cand[2, :, 0] = 0.05  # 0.05 units = 5 mm per step: 2 cm at the end of H = 4 steps
    td = est(TensorDict({"paths": {"chunk": cand}, "vla_action": {"chunk": expert}}, []))
    r_end, r_grip = td["paths", "reward_end"], td["paths", "reward_grip"]
    assert r_end[0] == r_end[1] == 1.0  # the gripper does not enter the endpoint distance
    torch.testing.assert_close(r_end[2], torch.tensor(math.exp(-0.02 / 0.05)))
    torch.testing.assert_close(r_grip, torch.tensor([0.0, -1.0, 0.0]))
    torch.testing.assert_close(
        td["paths", "reward"], td["paths", "reward_act"] + r_end + r_grip, rtol=0, atol=1e-6
    )
    with pytest.raises(ValueError, match="action_scale has 4 entries"):
        est(
            TensorDict(
                {
                    "paths": {"chunk": torch.zeros(2, H, 7)},
                    "vla_action": {"chunk": torch.zeros(H, 7)},
                },
                [],
            )
        )


# ---------------------------------------------------------- 8. no estimator at one path
def test_one_path_runs_neither_estimator_nor_evaluator() -> None:
    calls = []

    def evaluator(td):
        calls.append(td.batch_size)
        return td

    policy = _policy(train_budget=(0, 1), inference_budget=(0, 1))
    out = MPCoTLoss(policy).make_value_estimator(progress_evaluator=evaluator)(_batch())
    assert calls == []
    assert out["loss_rl"].item() == 0.0
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    two = _policy()
    MPCoTLoss(two).make_value_estimator(progress_evaluator=evaluator)(_batch())
    assert len(calls) == 1  # the same evaluator is called once M = 2


# ---------------------------------------------------------------- winner-takes-all option
def test_winner_takes_all_pulls_only_the_best_branch() -> None:
    policy = _policy(train_budget=(2, 3))
    td = _batch()
    loss = MPCoTLoss(policy, lambda_wta=1.0, lambda_bc=0.0, lambda_rl=0.0)
    loss.make_value_estimator(beta_prog=0.0)
    loss.policy.reasoner.compute_dropout = False
    codes = policy.reasoner.sample_codes((B, 1), 3).expand(B, T, 3, D)
    td["paths", "code"] = codes
    torch.manual_seed(9)
    out = loss(td)
    assert "loss_bc" not in out.keys() and "bc_l1" in out.keys()  # noqa: SIM118
    assert {k for k in out.keys() if k.startswith("loss_")} == {  # noqa: SIM118
        "loss_wta",
        "loss_winner",
        "loss_div",
    }
    # recompute: L1 (normalised units) of every branch, minimum over branches
    torch.manual_seed(9)
    work = policy(td.copy())
    branches = policy.head.decode(work["paths", "z"])
    target = policy.normalizer.normalize(td["vla_action", "chunk"]).unsqueeze(-3)
    per_path = (branches - target).abs().mean((-2, -1))
    torch.testing.assert_close(out["loss_wta"], per_path.min(-1).values.mean())
    assert 0.0 <= out["winner_accuracy"] <= 1.0
    out["loss_winner"].backward()
    assert all(p.grad is None for p in policy.head.parameters())  # CE reaches only the scorer
    assert any(p.grad is not None for p in policy.reasoner.scorer.parameters())
    with pytest.raises(ValueError, match="lambda_wta must be >= 0"):
        MPCoTLoss(policy, lambda_wta=-1.0)


# ---------------------------------------------------------------- bypass anchor option
def test_bypass_anchor_is_the_heads_bc_loss_on_the_context_and_skips_the_reasoner() -> None:
    policy = _policy(train_budget=(2, 3))
    td = _batch()
    loss = MPCoTLoss(policy, lambda_bypass=0.5, lambda_rl=0.0, lambda_div=0.0)
    loss.policy.reasoner.compute_dropout = False
    torch.manual_seed(9)
    out = loss(td)
    assert {k for k in out.keys() if k.startswith("loss_")} == {"loss_bc", "loss_bypass"}  # noqa: SIM118
    assert loss.out_keys == ["loss_bc", "loss_bypass"]
    assert "out_keys=['loss_bc', 'loss_bypass']" in repr(loss)  # the module prints
    # recompute: L1 in normalised units of the context decoded directly, the (0, 1) path
    torch.manual_seed(9)
    work = policy(td.copy())
    direct = policy.head.decode(work["context"])
    target = policy.normalizer.normalize(td["vla_action", "chunk"])
    torch.testing.assert_close(out["loss_bypass"], 0.5 * (direct - target).abs().mean())
    assert not torch.allclose(out["loss_bypass"] / 0.5, out["loss_bc"])  # the paths differ
    policy.zero_grad()
    out["loss_bypass"].backward()
    assert all(p.grad is None for p in policy.reasoner.parameters())  # head and backbone only
    assert any(p.grad is not None for p in policy.head.parameters())
    with pytest.raises(ValueError, match="lambda_bypass must be >= 0"):
        MPCoTLoss(policy, lambda_bypass=-1.0)


# ---------------------------------------------------------------- every-branch BC option
def test_branch_bc_is_the_mean_of_every_branchs_own_loss() -> None:
    policy = _policy(train_budget=(2, 3))
    td = _batch()
    loss = MPCoTLoss(policy, lambda_branch=0.5, lambda_wta=1.0, lambda_rl=0.0, lambda_div=0.0)
    loss.policy.reasoner.compute_dropout = False
    td["paths", "code"] = policy.reasoner.sample_codes((B, 1), 3).expand(B, T, 3, D)
    torch.manual_seed(9)
    out = loss(td)
    assert loss.out_keys == ["loss_bc", "loss_wta", "loss_winner", "loss_branch"]
    assert "lambda_branch=0.5" in loss.extra_repr()
    # recompute: L1 (normalised units) of every branch, mean (not min) over branches
    torch.manual_seed(9)
    work = policy(td.copy())
    branches = policy.head.decode(work["paths", "z"])
    target = policy.normalizer.normalize(td["vla_action", "chunk"]).unsqueeze(-3)
    per_path = (branches - target).abs().mean((-2, -1))  # (B, T, M)
    torch.testing.assert_close(out["loss_branch"], 0.5 * per_path.mean())
    torch.testing.assert_close(out["loss_wta"], per_path.min(-1).values.mean())
    assert out["loss_branch"] / 0.5 > out["loss_wta"]  # the branches differ: mean > min
    policy.zero_grad()
    out["loss_branch"].backward()
    assert any(p.grad is not None for p in policy.reasoner.refiner.parameters())
    assert all(p.grad is None for p in policy.reasoner.scorer.parameters())  # not the scorer
    with pytest.raises(ValueError, match="lambda_branch must be >= 0"):
        MPCoTLoss(policy, lambda_branch=-1.0)


def test_branch_bc_is_wired_from_the_config() -> None:
    from mpcot_rl.training import build_loss, load_config

    cfg = load_config(["experiment=tiny_cpu", "loss.lambda_branch=0.25", "loss.evaluator=none"])
    assert build_loss(cfg, _policy()).lambda_branch == 0.25
    assert load_config(["experiment=tiny_cpu"]).loss.lambda_branch == 0.0


# ------------------------------------------------------------------ code entry
def test_refiner_code_entry_starts_with_identical_paths_and_learns_the_code() -> None:
    reasoner = LatentReasoner(D, depth=3, width=4, code_entry="refiner").eval()
    assert reasoner.refiner.in_e is not None
    context = torch.randn(5, D)
    with torch.no_grad():
        z = reasoner.reason(context).z  # (5, 4, D)
        c = context.unsqueeze(-2)
        z_ref = c
        for _ in range(3):  # the refinement of the context itself, no code anywhere
            z_ref = z_ref + reasoner.refiner(z_ref, c)
    # zero-initialised code input: every path is the code-free refinement of c
    torch.testing.assert_close(z, z_ref.expand_as(z), rtol=0, atol=1e-6)
    # the code's block gets a gradient although it starts at zero
    reasoner.train()
    codes = reasoner.sample_codes((), 4)
    out = reasoner.reason(context, codes=codes)
    out.z.var(dim=-2).sum().backward()  # any loss that depends on how paths differ
    out2 = reasoner.reason(context, codes=codes)
    (out2.latent.pow(2).sum()).backward()
    assert reasoner.refiner.in_e.weight.grad.abs().sum() > 0
    # once the code has a use the paths differ, and at K = 0 they are all the context
    with torch.no_grad():
        reasoner.refiner.in_e.weight.normal_()
    reasoner.eval()
    with torch.no_grad():
        z = reasoner.reason(context).z
        assert (z[:, 0] - z[:, 1]).abs().max() > 1e-3
        reasoner.set_budget(0, 4)
        z0 = reasoner.reason(context).z
    torch.testing.assert_close(z0, context.unsqueeze(-2).expand_as(z0), rtol=0, atol=0)


def test_code_entry_is_checked_and_wired_from_the_config() -> None:
    from mpcot_rl.policy import policy_config_kwargs
    from mpcot_rl.training import load_config

    with pytest.raises(ValueError, match=r"code_entry must be one of \('state', 'refiner'\)"):
        LatentReasoner(D, code_entry="context")
    with pytest.raises(ValueError, match="code_entry must be one of"):
        PolicyConfig(state_dim=S, dim=D, code_entry="both")
    assert _policy().reasoner.refiner.in_e is None  # the paper's entry builds no extra block
    assert _policy(code_entry="refiner").reasoner.refiner.in_e is not None
    cfg = load_config(["experiment=tiny_cpu", "reasoner.code_entry=refiner"])
    assert policy_config_kwargs(cfg.policy, cfg.reasoner)["code_entry"] == "refiner"
    assert load_config(["experiment=tiny_cpu"]).reasoner.code_entry == "state"


def _coherent_policy(**overrides) -> MPCoTPolicy:
    policy = _policy(code_scale=2.0, **overrides).eval()
    policy.set_budget(2, 4)
    return policy


def _obs(batch: int = 3) -> TensorDict:
    td = TensorDict(
        {
            "observation": {
                "state": torch.randn(batch, S, generator=torch.Generator().manual_seed(1))
            }
        },
        [batch],
    )
    td.set_non_tensor("language_instruction", "pick up the red cube")
    return td


def test_coherent_selection_keeps_to_the_path_that_continues_the_previous_chunk() -> None:
    """At an episode's start the scorer's top path; later the path nearest the executed chunk."""
    policy = _coherent_policy()
    policy.set_chunk_selection("coherent")
    first = policy(_obs())
    paths = first["paths", "chunk"]  # (B, M, H, A), env units
    top = first["paths", "logits"].argmax(-1)
    assert torch.equal(first["vla_action", "path"], top)
    torch.testing.assert_close(first["vla_action", "chunk"], paths[torch.arange(3), top])
    assert paths.std(dim=1).mean() > 1e-3  # the paths differ, so the choice matters
    # a previous chunk whose last step is the first step of a path other than the top one
    want = (top + 1) % paths.shape[1]
    previous = paths.clone()[torch.arange(3), want]  # (B, H, A)
    previous[:, -1] = paths[torch.arange(3), want, 0]
    td = _obs()
    td["vla_action"] = TensorDict({"chunk": previous}, [3])
    td["is_init"] = torch.tensor([[False], [False], [True]])
    out = policy(td)
    assert out["vla_action", "path"][:2].tolist() == want[:2].tolist()
    assert out["vla_action", "path"][2] == top[2]  # a new episode: the scorer's choice again
    torch.testing.assert_close(out["vla_action", "chunk"][0], paths[0, want[0]])
    # the aggregate selection ignores the previous chunk
    policy.set_chunk_selection("aggregate")
    with_previous = _obs()
    with_previous["vla_action"] = TensorDict({"chunk": previous}, [3])
    with_previous["is_init"] = torch.zeros(3, 1, dtype=torch.bool)
    plain = policy(with_previous)
    assert plain.get(("vla_action", "path"), None) is None
    torch.testing.assert_close(plain["vla_action", "chunk"], policy(_obs())["vla_action", "chunk"])


def test_coherent_selection_compares_the_unexecuted_tail_when_replanning_early() -> None:
    policy = _coherent_policy()
    policy.set_chunk_selection("coherent", executed_steps=1)
    paths = policy(_obs())["paths", "chunk"]
    want = torch.tensor([1, 2, 3])
    previous = torch.zeros(3, H, paths.shape[-1])
    previous[:, 1:] = paths[torch.arange(3), want, : H - 1]  # its tail is the new path's head
    previous[:, 0] = 50.0  # the executed step is far from every path: it must not count
    td = _obs()
    td["vla_action"] = TensorDict({"chunk": previous}, [3])
    td["is_init"] = torch.zeros(3, 1, dtype=torch.bool)
    assert policy(td)["vla_action", "path"].tolist() == want.tolist()
    for bad in (0, H + 1, 1.5, True):
        with pytest.raises(ValueError, match=rf"executed_steps must be an integer from 1 to .*{H}"):
            policy.set_chunk_selection("coherent", executed_steps=bad)
    with pytest.raises(ValueError, match=r"one of \('aggregate', 'coherent'\), got 'best'"):
        policy.set_chunk_selection("best")


def test_coherent_selection_under_torchrls_chunk_wrapper_sees_each_executed_chunk() -> None:
    """Through ``as_chunked_actor``: each re-query reads the chunk the wrapper just executed and
    emits the path whose first step is nearest that chunk's last."""
    policy = _coherent_policy()
    policy.set_chunk_selection("coherent")
    actor = policy.as_chunked_actor()
    queries: list[dict] = []

    def before(module, args):
        previous = args[0].get(("vla_action", "chunk"), None)
        queries.append({"previous": None if previous is None else previous.clone()})

    def after(module, args, output):
        queries[-1].update(
            paths=output["paths", "chunk"].clone(), path=output["vla_action", "path"]
        )

    hooks = [policy.register_forward_pre_hook(before), policy.register_forward_hook(after)]
    td = _obs()
    td["is_init"] = torch.ones(3, 1, dtype=torch.bool)
    executed = []
    g = torch.Generator().manual_seed(5)
    for _ in range(3 * H):
        td = actor(td)
        executed.append(td["action"].clone())
        td = td.exclude("action")
        td["is_init"] = torch.zeros(3, 1, dtype=torch.bool)
        td["observation", "state"] = torch.randn(3, S, generator=g)  # the world moves on
    for hook in hooks:
        hook.remove()
    assert len(queries) == 3 and queries[0]["previous"] is None  # one query per chunk of H
    norm = policy.normalizer.normalize
    for q in (1, 2):
        previous = queries[q]["previous"]
        # the wrapper's cache is exactly the chunk it executed over the last H steps
        torch.testing.assert_close(previous, torch.stack(executed[(q - 1) * H : q * H], dim=1))
        gap = (norm(queries[q]["paths"][:, :, 0]) - norm(previous[:, None, -1])).abs().mean(-1)
        assert queries[q]["path"].tolist() == gap.argmin(-1).tolist()
