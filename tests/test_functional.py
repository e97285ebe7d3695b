"""mpcot_rl.functional against naive Python-loop implementations on random inputs."""

from __future__ import annotations

import math
import random

import pytest
import torch

from mpcot_rl import functional as F

torch.manual_seed(0)
B, T, M, H, A, D = 2, 3, 4, 5, 3, 6


def _cum(chunk: list[list[float]], cumulative: bool) -> list[list[float]]:
    if not cumulative:
        return [list(x) for x in chunk]
    out, run = [], [0.0] * len(chunk[0])
    for step in chunk:
        run = [r + s for r, s in zip(run, step, strict=True)]
        out.append(list(run))
    return out


def _naive_act(cand, exp, pad, cumulative):
    """Loop version of the (masked) action-consistency reward for one path."""
    if pad is None:
        pad = [False] * len(exp)
    cand = (
        [c if not p else [0.0] * len(c) for c, p in zip(cand, pad, strict=True)]
        if cumulative
        else cand
    )
    exp = (
        [e if not p else [0.0] * len(e) for e, p in zip(exp, pad, strict=True)]
        if cumulative
        else exp
    )
    cc, ce = _cum(cand, cumulative), _cum(exp, cumulative)
    total, n = 0.0, 0
    for h in range(len(exp)):
        if pad[h]:
            continue
        total += sum((a - b) ** 2 for a, b in zip(cc[h], ce[h], strict=True))
        n += 1
    return -total / n if n else 0.0


def _naive_end(cand, exp, pad, cumulative, scale):
    if pad is None:
        pad = [False] * len(exp)
    if all(pad):
        return 0.0
    cand = (
        [c if not p else [0.0] * len(c) for c, p in zip(cand, pad, strict=True)]
        if cumulative
        else cand
    )
    exp = (
        [e if not p else [0.0] * len(e) for e, p in zip(exp, pad, strict=True)]
        if cumulative
        else exp
    )
    cc, ce = _cum(cand, cumulative), _cum(exp, cumulative)
    last = max(h for h in range(len(exp)) if not pad[h])
    err = math.sqrt(sum((a - b) ** 2 for a, b in zip(cc[last], ce[last], strict=True)))
    return math.exp(-err / scale)


@pytest.mark.parametrize("cumulative", [True, False])
def test_action_and_endpoint_rewards_match_loops(cumulative: bool) -> None:
    cand = torch.randn(B, T, M, H, A, dtype=torch.float64) * 0.05
    exp = torch.randn(B, T, H, A, dtype=torch.float64) * 0.05
    r_act = F.action_consistency_reward(cand, exp, cumulative=cumulative)
    r_end = F.endpoint_consistency_reward(cand, exp, scale=0.05, cumulative=cumulative)
    assert r_act.shape == r_end.shape == (B, T, M)
    for b in range(B):
        for t in range(T):
            for m in range(M):
                c, e = cand[b, t, m].tolist(), exp[b, t].tolist()
                assert r_act[b, t, m].item() == pytest.approx(_naive_act(c, e, None, cumulative))
                assert r_end[b, t, m].item() == pytest.approx(
                    _naive_end(c, e, None, cumulative, 0.05)
                )


@pytest.mark.parametrize("cumulative", [True, False])
def test_masked_rewards_match_loops(cumulative: bool) -> None:
    cand = torch.randn(B, T, M, H, A, dtype=torch.float64) * 0.05
    exp = torch.randn(B, T, H, A, dtype=torch.float64) * 0.05
    n_valid = torch.randint(0, H + 1, (B, T))  # includes fully padded chunks
    pad = torch.arange(H) >= n_valid.unsqueeze(-1)  # (B, T, H): trailing padding
    pad[0, 0] = torch.tensor([False, True, False, True, True])  # an interior pattern too
    r_act = F.masked_action_consistency_reward(cand, exp, pad, cumulative=cumulative)
    r_end = F.masked_endpoint_consistency_reward(cand, exp, pad, scale=0.05, cumulative=cumulative)
    for b in range(B):
        for t in range(T):
            p = pad[b, t].tolist()
            for m in range(M):
                c, e = cand[b, t, m].tolist(), exp[b, t].tolist()
                assert r_act[b, t, m].item() == pytest.approx(_naive_act(c, e, p, cumulative))
                assert r_end[b, t, m].item() == pytest.approx(_naive_end(c, e, p, cumulative, 0.05))


def test_masked_equals_unmasked_without_padding() -> None:
    cand, exp = torch.randn(T, M, H, A), torch.randn(T, H, A)
    no_pad = torch.zeros(T, H, dtype=torch.bool)
    torch.testing.assert_close(
        F.masked_action_consistency_reward(cand, exp, no_pad),
        F.action_consistency_reward(cand, exp),
    )
    torch.testing.assert_close(
        F.masked_endpoint_consistency_reward(cand, exp, no_pad),
        F.endpoint_consistency_reward(cand, exp),
    )


def test_padded_steps_do_not_change_reward() -> None:
    """Whatever sits at padded expert/candidate steps is ignored."""
    cand, exp = torch.randn(M, H, A), torch.randn(H, A)
    pad = torch.tensor([False, False, True, True, True])
    cand2, exp2 = cand.clone(), exp.clone()
    cand2[:, 2:] = 100.0
    exp2[2:] = -7.0
    for fn in (F.masked_action_consistency_reward, F.masked_endpoint_consistency_reward):
        torch.testing.assert_close(fn(cand, exp, pad), fn(cand2, exp2, pad))


def test_rewards_are_detached_and_ordered() -> None:
    exp = torch.randn(H, A)
    cand = torch.stack([exp, exp + 0.01, exp + 0.1]).requires_grad_(True)  # (3, H, A)
    r_act = F.action_consistency_reward(cand, exp)
    r_end = F.endpoint_consistency_reward(cand, exp)
    assert not r_act.requires_grad and not r_end.requires_grad
    assert r_act[0] == 0 and r_act[0] > r_act[1] > r_act[2]
    assert r_end[0] == pytest.approx(1.0) and r_end[0] > r_end[1] > r_end[2]


def _naive_standardize(p, v, eps):
    idx = [i for i, ok in enumerate(v) if ok]
    if not idx:
        return [0.0] * len(p)
    mu = sum(p[i] for i in idx) / len(idx)
    sd = math.sqrt(sum((p[i] - mu) ** 2 for i in idx) / len(idx))
    return [(p[i] - mu) / (sd + eps) if v[i] else 0.0 for i in range(len(p))]


def test_standardize_progress_matches_loop() -> None:
    p = torch.rand(B, T, M, dtype=torch.float64)
    v = torch.rand(B, T, M) > 0.3
    p_nan = torch.where(v, p, torch.full_like(p, float("nan")))  # invalid values are ignored
    out = F.standardize_progress(p_nan, v)
    for b in range(B):
        for t in range(T):
            ref = _naive_standardize(p[b, t].tolist(), v[b, t].tolist(), 1e-6)
            assert out[b, t].tolist() == pytest.approx(ref)
    # valid=None is "all valid"
    torch.testing.assert_close(
        F.standardize_progress(p), F.standardize_progress(p, torch.ones_like(v))
    )


def test_standardize_progress_edge_cases() -> None:
    eq = F.standardize_progress(torch.full((M,), 0.4))
    assert torch.equal(eq, torch.zeros(M))  # all equal
    one = F.standardize_progress(torch.tensor([0.1, 0.9, 0.5]), torch.tensor([False, True, False]))
    assert torch.equal(one, torch.zeros(3))  # one valid
    none = F.standardize_progress(torch.tensor([0.1, 0.9]), torch.tensor([False, False]))
    assert torch.equal(none, torch.zeros(2))  # none valid
    two = F.standardize_progress(torch.tensor([0.0, 1.0]))
    torch.testing.assert_close(two, torch.tensor([-1.0, 1.0]), atol=1e-5, rtol=0)  # unit pop. std


def _naive_returns(r, d, gamma):
    out = [0.0] * len(r)
    run = 0.0
    for t in reversed(range(len(r))):
        run = r[t] + (0.0 if d[t] else gamma * run)
        out[t] = run
    return out


@pytest.mark.parametrize("gamma", [0.0, 0.9, 1.0])
def test_discounted_returns_match_loop(gamma: float) -> None:
    r = torch.randn(B, T + 3, M, dtype=torch.float64)
    done = torch.rand(B, T + 3, 1) > 0.6
    out = F.discounted_returns(r, gamma=gamma, done=done)
    for b in range(B):
        for m in range(M):
            ref = _naive_returns(r[b, :, m].tolist(), done[b, :, 0].tolist(), gamma)
            assert out[b, :, m].tolist() == pytest.approx(ref)
    no_done = F.discounted_returns(r, gamma=gamma)
    for b in range(B):
        ref = _naive_returns(r[b, :, 0].tolist(), [False] * (T + 3), gamma)
        assert no_done[b, :, 0].tolist() == pytest.approx(ref)


def test_discounted_returns_per_path_done_and_detached() -> None:
    r = torch.randn(T, M, requires_grad=True)
    done = torch.zeros(T, M, dtype=torch.bool)
    done[0, 1] = True
    out = F.discounted_returns(r, gamma=0.5, done=done)
    assert not out.requires_grad
    assert out[0, 1] == r[0, 1]
    assert out[0, 0] != r[0, 0]


def test_path_advantages() -> None:
    ret = torch.randn(B, T, M)
    adv = F.path_advantages(ret)
    for b in range(B):
        for t in range(T):
            mean = sum(ret[b, t].tolist()) / M
            assert adv[b, t].tolist() == pytest.approx(
                [x - mean for x in ret[b, t].tolist()], abs=1e-6
            )


def _naive_div(z, gamma_div):
    m = len(z)
    if m == 1:
        return 0.0
    s = 0.0
    for i in range(m):
        for j in range(m):
            if i != j:
                s += math.exp(
                    -sum((a - b) ** 2 for a, b in zip(z[i], z[j], strict=True)) / gamma_div
                )
    return s / (m * (m - 1))


@pytest.mark.parametrize("m", [1, 2, 5])
def test_diversity_penalty_matches_loop(m: int) -> None:
    z = torch.randn(B, m, D, dtype=torch.float64)
    out = F.diversity_penalty(z, gamma_div=D / 4)
    assert out.shape == (B,)
    for b in range(B):
        assert out[b].item() == pytest.approx(_naive_div(z[b].tolist(), D / 4))


def test_diversity_penalty_gradient() -> None:
    z = torch.randn(3, D, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda x: F.diversity_penalty(x, gamma_div=1.5), (z,))
    z1 = torch.randn(1, D, requires_grad=True)
    F.diversity_penalty(z1, gamma_div=1.0).backward()
    assert torch.equal(z1.grad, torch.zeros_like(z1))


def test_path_similarity_and_entropy() -> None:
    z = torch.randn(B, M, D, dtype=torch.float64)
    sim = F.path_similarity(z)
    for b in range(B):
        vals = [
            torch.nn.functional.cosine_similarity(z[b, i], z[b, j], dim=0).item()
            for i in range(M)
            for j in range(M)
            if i != j
        ]
        assert sim[b].item() == pytest.approx(sum(vals) / len(vals))
    assert F.path_similarity(z[:, :1]).tolist() == [1.0, 1.0]
    logits = torch.randn(B, M, dtype=torch.float64)
    ent = F.path_entropy(logits, tau=0.7)
    for b in range(B):
        p = torch.softmax(logits[b] / 0.7, 0).tolist()
        assert ent[b].item() == pytest.approx(-sum(x * math.log(x) for x in p))
    assert F.path_entropy(torch.zeros(M)).item() == pytest.approx(math.log(M))


def test_path_consistency_matches_loop() -> None:
    rng = random.Random(0)
    scores = torch.randn(50, M)
    returns = torch.tensor([[rng.choice([0.0, 1.0, 2.0]) for _ in range(M)] for _ in range(50)])
    out = F.path_consistency(scores, returns)
    for i in range(50):
        s, r = scores[i].tolist(), returns[i].tolist()
        pick = max(range(M), key=lambda j: s[j])
        assert out[i].item() == float(r[pick] == max(r))
    assert 0.0 < out.mean() < 1.0  # both outcomes occur on this random draw
    # advantages give the same result as returns
    torch.testing.assert_close(out, F.path_consistency(scores, F.path_advantages(returns)))


def test_composite_reward() -> None:
    a, p, e = torch.randn(T, M), torch.randn(T, M), torch.rand(T, M)
    torch.testing.assert_close(F.composite_reward(a, p, e), a + p + e)
    torch.testing.assert_close(
        F.composite_reward(a, p, e, beta_act=0.5, beta_prog=0.0, beta_end=2.0), 0.5 * a + 2.0 * e
    )
    torch.testing.assert_close(F.composite_reward(None, p, None), p)
    with pytest.raises(ValueError):
        F.composite_reward()
