"""LatentReasoner and AdaptiveBudget: each equation against a direct re-computation."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from mpcot_rl import AdaptiveBudget, LatentReasoner
from mpcot_rl.reasoning import normalized_entropy, parameter_overhead

D = 16


def _td(context: torch.Tensor, **extra: torch.Tensor) -> TensorDict:
    td = TensorDict({"context": context}, batch_size=context.shape[:-1])
    for key, value in extra.items():
        td.set(tuple(key.split("__")) if "__" in key else key, value)
    return td


def _reasoner(**kwargs) -> LatentReasoner:
    torch.manual_seed(0)
    return LatentReasoner(D, **kwargs)


def _reference(reasoner: LatentReasoner, c: torch.Tensor, codes: torch.Tensor, depth: int):
    """Eqs. (2)-(5) written out with the module's own refiner and scorer."""
    z = c.unsqueeze(-2) + codes  # z^(0) = c + e_m
    for _ in range(depth):
        z = z + reasoner.refiner(z, c.unsqueeze(-2))  # z^(k) = z^(k-1) + F([LN(z); c])
    logits = reasoner.scorer(z)  # s_m = h(z_m^(K))
    probs = torch.softmax(logits / reasoner.tau, dim=-1)  # p(m)
    latent = (probs.unsqueeze(-1) * z).sum(-2)  # z_bar
    return z, logits, probs, latent


@pytest.mark.parametrize(("depth", "width"), [(1, 1), (3, 2), (5, 4)])
def test_eval_forward_matches_equations(depth: int, width: int) -> None:
    reasoner = _reasoner(depth=depth, width=width, tau=0.5).eval()
    c = torch.randn(3, D)
    out = reasoner(_td(c))
    codes = reasoner.inference_codes(width)
    z, logits, probs, latent = _reference(reasoner, c, codes, depth)
    torch.testing.assert_close(out["paths", "code"], codes.expand(3, width, D))
    torch.testing.assert_close(out["paths", "z"], z)
    torch.testing.assert_close(out["paths", "logits"], logits)
    torch.testing.assert_close(out["paths", "probs"], probs)
    torch.testing.assert_close(out["latent"], latent)
    assert out["paths"].batch_size == torch.Size([3, width])
    torch.testing.assert_close(out["paths", "probs"].sum(-1), torch.ones(3))


def test_training_uses_given_codes_without_jitter() -> None:
    reasoner = _reasoner(depth=2, width=3, jitter_scale=0.0, dropout=0.0).train()
    c = torch.randn(2, 4, D)
    codes = reasoner.sample_codes((2, 1), 3).expand(2, 4, 3, D)  # one set per sequence
    out = reasoner(_td(c, paths__code=codes))
    z, logits, _, latent = _reference(reasoner, c, codes, 2)
    torch.testing.assert_close(out["paths", "code"], codes)
    torch.testing.assert_close(out["paths", "z"], z)
    torch.testing.assert_close(out["paths", "logits"], logits)
    torch.testing.assert_close(out["latent"], latent)
    # the given codes set the width, whatever the budget says
    out = reasoner(_td(c, paths__code=codes[..., :2, :]))
    assert out["paths"].batch_size == torch.Size([2, 4, 2])


def test_refiner_is_F_of_concatenation_and_broadcasts_context() -> None:
    reasoner = _reasoner().eval()
    f = reasoner.refiner
    z, c = torch.randn(2, 3, D), torch.randn(2, 1, D)
    # one linear layer on [LN(z); c], GELU, linear: the stored blocks are that layer split in two
    w1 = torch.cat([f.in_z.weight, f.in_c.weight], dim=1)  # (4d, 2d)
    x = torch.cat(
        [torch.nn.functional.layer_norm(z, (D,), f.norm.weight, f.norm.bias), c.expand_as(z)],
        dim=-1,
    )
    h = torch.nn.functional.gelu(x @ w1.T + f.in_z.bias)
    expected = h @ f.out.weight.T + f.out.bias
    torch.testing.assert_close(f(z, c), expected)
    torch.testing.assert_close(f(z, c), f(z, c.expand_as(z)))
    assert f.in_z.out_features == 4 * D  # expansion 4


def test_training_jitter_has_configured_scale_and_codes_are_fixed() -> None:
    reasoner = LatentReasoner(512, depth=0, width=4, jitter_scale=0.05).train()
    c = torch.zeros(8, 512)
    codes = reasoner.sample_codes((8,), 4)
    torch.manual_seed(1)
    out1 = reasoner(_td(c, paths__code=codes))
    out2 = reasoner(_td(c, paths__code=codes))
    noise = out1["paths", "z"] - codes  # K = 0: z = c + e + eps
    assert abs(noise.std().item() - 0.05) < 0.005
    assert not torch.equal(out1["paths", "z"], out2["paths", "z"])  # fresh jitter per step
    torch.testing.assert_close(out1["paths", "code"], out2["paths", "code"])
    # default jitter is half the code scale; evaluation has none
    assert LatentReasoner(8).jitter_scale == pytest.approx(0.01)
    reasoner.eval()
    out3 = reasoner(_td(c))
    torch.testing.assert_close(out3["paths", "z"], reasoner.inference_codes(4).expand(8, 4, 512))


def test_training_draws_one_code_set_per_call_when_none_given() -> None:
    reasoner = _reasoner(depth=1, width=2).train()
    c = torch.randn(3, D)
    a = reasoner(_td(c))["paths", "code"]
    b = reasoner(_td(c))["paths", "code"]
    assert a.shape == (3, 2, D)
    torch.testing.assert_close(a[0], a[2])  # shared by the batch
    assert not torch.equal(a, b)  # fresh per call
    codes = reasoner.sample_codes((4000,), 2)
    assert codes.shape == (4000, 2, D)
    assert abs(codes.std().item() - 0.02) < 0.001


def test_weight_tying_parameter_count_independent_of_budget() -> None:
    reasoner = _reasoner(depth=3, width=2, max_width=8)
    params = {name: p for name, p in reasoner.named_parameters()}
    count = sum(p.numel() for p in params.values())
    c = torch.randn(2, D)
    for depth, width in [(0, 1), (1, 1), (3, 2), (7, 6), (2, 8)]:
        with reasoner.budget(depth, width):
            reasoner(_td(c))
        assert {n: p for n, p in reasoner.named_parameters()}.keys() == params.keys()
        assert sum(p.numel() for p in reasoner.parameters()) == count
    other = LatentReasoner(D, depth=7, width=6, max_width=8)
    assert sum(p.numel() for p in other.parameters()) == count
    assert all(not name.startswith("code") for name in params)  # codes are never optimised


def test_paths_are_one_batched_refiner_call_per_step() -> None:
    reasoner = _reasoner().eval()
    calls: list[tuple[int, ...]] = []
    step = reasoner.refiner.step

    def counting(z, c_proj):
        calls.append(tuple(z.shape))
        return step(z, c_proj)

    reasoner.refiner.step = counting  # type: ignore[method-assign]
    c = torch.randn(2, D)
    for width in (1, 4, 8):
        calls.clear()
        with reasoner.budget(5, width):
            reasoner(_td(c))
        assert calls == [(2, width, D)] * 5


def test_inference_codes_prefix_stable_seeded_and_moving() -> None:
    reasoner = LatentReasoner(512, max_width=16)
    torch.testing.assert_close(reasoner.inference_codes(2), reasoner.inference_codes(6)[:2])
    small = LatentReasoner(512, max_width=3)  # code m does not depend on the bank size
    torch.testing.assert_close(small.inference_codes(3), reasoner.inference_codes(3))
    gen = torch.Generator().manual_seed(7)
    first = torch.randn(512, generator=gen) * 0.02
    torch.testing.assert_close(reasoner.inference_codes(1)[0], first)
    assert abs(reasoner.inference_codes(16).std().item() - 0.02) < 0.002
    assert "code_bank" in dict(reasoner.named_buffers())
    assert reasoner.to(torch.float64).inference_codes(2).dtype == torch.float64
    # in a full forward, path m keeps its code when M grows
    r = _reasoner(depth=2).eval()
    c = torch.randn(2, D)
    with r.budget(2, 2):
        z2 = r(_td(c))["paths", "z"]
    with r.budget(2, 5):
        z5 = r(_td(c))["paths", "z"]
    torch.testing.assert_close(z5[:, :2], z2)


@pytest.mark.parametrize("mode", ["eval", "train"])
def test_bypass_is_exact(mode: str) -> None:
    reasoner = _reasoner(depth=0, width=1)
    reasoner.train(mode == "train")
    c = torch.randn(4, D) * 3
    out = reasoner(_td(c))
    assert torch.equal(out["latent"], c)
    assert out["paths"].batch_size == torch.Size([4, 1])
    assert torch.equal(out["paths", "probs"], torch.ones(4, 1))
    with reasoner.budget(2, 1):  # single-path refinement is not a bypass
        assert not torch.allclose(reasoner(_td(c))["latent"], c)


def test_aggregation_variants() -> None:
    c = torch.randn(5, D)
    soft = _reasoner(depth=2, width=4).eval()
    out = soft(_td(c.clone()))
    z, logits = out["paths", "z"], out["paths", "logits"]
    soft.set_aggregation("hard")
    hard = soft(_td(c.clone()))
    best = logits.argmax(-1)
    assert torch.equal(hard["latent"], z[torch.arange(5), best])
    assert torch.equal(hard["paths", "weight"].argmax(-1), best)
    torch.testing.assert_close(hard["paths", "probs"], out["paths", "probs"])
    soft.set_aggregation("uniform")
    uni = soft(_td(c.clone()))
    torch.testing.assert_close(uni["latent"], z.mean(-2))
    torch.testing.assert_close(uni["paths", "weight"], torch.full((5, 4), 0.25))
    assert not torch.allclose(uni["latent"], out["latent"])
    with pytest.raises(ValueError, match="'vote'"):
        soft.set_aggregation("vote")
    with pytest.raises(ValueError, match="soft"):
        LatentReasoner(D, aggregation="max")


def test_budget_context_manager_restores_even_on_error() -> None:
    reasoner = _reasoner(depth=3, width=2)
    with reasoner.budget(7, 6):
        assert (reasoner.depth, reasoner.width) == (7, 6)
    assert (reasoner.depth, reasoner.width) == (3, 2)
    with pytest.raises(RuntimeError), reasoner.budget(1, 1):
        raise RuntimeError("boom")
    assert (reasoner.depth, reasoner.width) == (3, 2)
    reasoner.set_budget(5, 4)
    assert (reasoner.depth, reasoner.width) == (5, 4)


def test_compute_dropout_draws_smaller_budgets_in_training_only() -> None:
    reasoner = _reasoner(depth=3, width=4, compute_dropout=True)
    depths: list[int] = []
    step = reasoner.refiner.step
    reasoner.refiner.step = lambda z, c: (depths.append(1), step(z, c))[1]  # type: ignore[method-assign]
    c = torch.randn(2, D)
    widths, ks = set(), set()
    torch.manual_seed(0)
    for _ in range(40):
        depths.clear()
        widths.add(reasoner.train()(_td(c))["paths"].batch_size[-1])
        ks.add(len(depths))
    assert widths == {2, 3, 4}
    assert ks == {1, 2, 3}
    depths.clear()
    assert reasoner.eval()(_td(c))["paths"].batch_size[-1] == 4
    assert len(depths) == 3


def test_min_train_width_one_also_trains_single_refined_paths() -> None:
    reasoner = _reasoner(depth=3, width=4, compute_dropout=True, min_train_width=1)
    depths: list[int] = []
    step = reasoner.refiner.step
    reasoner.refiner.step = lambda z, c: (depths.append(1), step(z, c))[1]  # type: ignore[method-assign]
    c = torch.randn(2, D)
    refined_widths = set()
    torch.manual_seed(0)
    for _ in range(60):
        depths.clear()
        width = reasoner.train()(_td(c))["paths"].batch_size[-1]
        if depths:  # a refined call (K_hat >= 1)
            refined_widths.add(width)
    assert refined_widths == {1, 2, 3, 4}
    with pytest.raises(ValueError, match=r"min_train_width must be 1 or 2, got 0"):
        _reasoner(min_train_width=0)


def test_batch_shapes() -> None:
    reasoner = _reasoner(depth=1, width=3).eval()
    out = reasoner(_td(torch.randn(D)))
    assert out["paths"].batch_size == torch.Size([3]) and out["latent"].shape == (D,)
    out = reasoner(_td(torch.randn(2, 5, D)))
    assert out["paths"].batch_size == torch.Size([2, 5, 3])
    assert out["paths", "z"].shape == (2, 5, 3, D)


def test_bad_input_raises_value_error_naming_value_and_range() -> None:
    reasoner = _reasoner(max_width=6)
    with pytest.raises(ValueError, match=r"K must be an integer >= 0, got -1"):
        reasoner.set_budget(-1, 2)
    with pytest.raises(ValueError, match=r"\[1, 6\].*got 0"):
        reasoner.set_budget(3, 0)
    with pytest.raises(ValueError, match=r"\[1, 6\].*got 7"):
        reasoner.set_budget(3, 7)
    with pytest.raises(ValueError, match=r"\[1, 6\].*got 9"):
        reasoner.inference_codes(9)
    with pytest.raises(ValueError, match=r"tau must be .*> 0, got 0"):
        LatentReasoner(D, tau=0)
    with pytest.raises(ValueError, match=r"got -0.5"):
        reasoner.set_tau(-0.5)
    with pytest.raises(ValueError, match=r"\[\*B, 16\].*\(2, 8\)"):
        reasoner(_td(torch.randn(2, 8)))
    bad = torch.randn(2, D)
    bad[1, 3] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        reasoner(_td(bad))
    with pytest.raises(ValueError, match=r"\[1, 6\].*got 8"), reasoner.budget(1, 8):
        pass
    assert (reasoner.depth, reasoner.width) == (3, 2)


def test_adaptive_budget_follows_the_equation() -> None:
    ctrl = AdaptiveBudget(default=(5, 4), k_min=1, k_max=7, m_min=2, m_max=6, beta_k=4, beta_m=3)
    assert ctrl.next_budget() == (5, 4)  # t = 0
    for u in (0.0, 0.3, 0.5, 0.74, 1.0):
        expected = (min(7, 1 + math.floor(4 * u)), min(6, 2 + math.floor(3 * u)))
        assert ctrl.budget_for(u) == expected
    ctrl.observe(torch.tensor([[1.0, 0.0, 0.0], [1 / 3, 1 / 3, 1 / 3]]))  # most uncertain wins
    assert ctrl.uncertainty == pytest.approx(1.0)
    assert ctrl.next_budget() == (5, 5)
    ctrl.observe(torch.tensor([0.9, 0.1]))
    u = normalized_entropy(torch.tensor([0.9, 0.1])).item()
    assert u == pytest.approx(-(0.9 * math.log(0.9) + 0.1 * math.log(0.1)) / math.log(2))
    assert ctrl.next_budget() == (1 + math.floor(4 * u), 2 + math.floor(3 * u))
    ctrl.reset()
    assert ctrl.next_budget() == (5, 4)
    assert normalized_entropy(torch.ones(3, 1)).tolist() == [0.0, 0.0, 0.0]
    with pytest.raises(ValueError, match="k_min"):
        AdaptiveBudget(k_min=3, k_max=2)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        ctrl.budget_for(1.5)


def test_parameter_overhead_reports_count_and_percent() -> None:
    reasoner = LatentReasoner(D)
    backbone = torch.nn.Linear(100, 100)
    report = parameter_overhead(reasoner, backbone)
    assert report.extra == sum(p.numel() for p in reasoner.parameters())
    assert report.backbone == 100 * 100 + 100
    assert report.percent == pytest.approx(100 * report.extra / report.backbone)
    assert f"{report.percent:.2f}%" in str(report)
