"""Pure tensor functions for MPCoT's reward-guided path preference (DESIGN.md points 6-7).

Everything here is a plain function on tensors with any number of leading batch dimensions, in
the spirit of ``torchrl.objectives.value.functional``: the TensorDict modules in
:mod:`mpcot_rl.losses` only gather keys and call these.

Shape conventions (``...`` is any leading batch, e.g. ``[B, T]``):

- candidate chunks ``[..., M, H, A]`` (one per path), expert chunks ``[..., H, A]``,
- pad masks ``[..., H]`` (``True`` = padded step, TorchRL's ``action_is_pad``),
- per-path quantities (rewards, progress, returns, advantages, logits) ``[..., M]``,
- sequences put time on dim ``-2`` and paths on dim ``-1``: ``[..., T, M]``.

Reward quantities are labels: every reward, return and advantage function here returns a
detached tensor (the paper's ``sg``), so none of them can leak gradients into the policy.

Padded expert steps (:func:`masked_action_consistency_reward`,
:func:`masked_endpoint_consistency_reward`): TorchRL's ``ActionChunkTransform`` pads a chunk that
runs past the end of an episode by repeating the last in-episode action. Those steps are not part
of the demonstration, so they are removed from both the candidate and the expert before any
comparison: in the cumulative (relative-action) form their increments are set to zero (the arm is
taken to hold still after the episode ends) and the mean over steps runs over valid steps only; in
the absolute form padded targets are left out of the mean and the endpoint is the last *valid*
target. A chunk with no valid step gets reward 0 for every path (no preference).
"""

from __future__ import annotations

import torch
from torch import Tensor

__all__ = [
    "action_consistency_reward",
    "categorical_entropy",
    "composite_reward",
    "consistency_targets",
    "discounted_returns",
    "diversity_penalty",
    "endpoint_consistency_reward",
    "masked_action_consistency_reward",
    "masked_endpoint_consistency_reward",
    "masked_gripper_consistency_reward",
    "median_pairwise_sq_distance",
    "path_advantages",
    "path_consistency",
    "path_entropy",
    "path_similarity",
    "path_spread",
    "refinement_similarity",
    "standardize_progress",
]


def consistency_targets(chunk: Tensor, *, cumulative: bool = True) -> Tensor:
    """The comparison targets :math:`C_h(a)` of a chunk.

    .. math::
        C_h(a) = \\sum_{q=1}^{h} a_q \\quad\\text{(relative actions)}, \\qquad
        C_h(a) = a_h \\quad\\text{(absolute targets, already normalised: } \\mathcal{N}(a_h))

    Args:
        chunk: ``[..., H, A]`` action chunk.
        cumulative: cumulative sum over the step dim (relative actions, simulation) or the
            targets themselves (absolute joints: the caller passes :math:`\\mathcal{N}(a)`, the
            policy's normalised units).

    Returns:
        ``[..., H, A]`` targets.
    """
    return chunk.cumsum(dim=-2) if cumulative else chunk


def action_consistency_reward(
    candidates: Tensor, expert: Tensor, *, cumulative: bool = True
) -> Tensor:
    """Action-consistency reward of each candidate chunk against the expert chunk (eq. 6).

    .. math::
        r^{act}_m = -\\frac{1}{H} \\sum_{h=1}^{H} \\lVert C_h(a_m) - C_h(a^*) \\rVert_2^2

    Args:
        candidates: ``[..., M, H, A]`` candidate chunks.
        expert: ``[..., H, A]`` expert chunk (broadcast over the M paths).
        cumulative: see :func:`consistency_targets`. With ``cumulative=False`` both inputs must
            already be in the normalised units :math:`\\mathcal{N}(\\cdot)`.

    Returns:
        ``[..., M]`` rewards (<= 0), detached.

    Examples:
        >>> cand = torch.zeros(2, 3, 1)  # M=2, H=3, A=1
        >>> cand[1] = 1.0
        >>> action_consistency_reward(cand, torch.zeros(3, 1))  # C_h = 1, 2, 3 for path 1
        tensor([ 0.0000, -4.6667])
    """
    with torch.no_grad():
        diff = consistency_targets(candidates, cumulative=cumulative) - consistency_targets(
            expert, cumulative=cumulative
        ).unsqueeze(-3)  # (..., M, H, A)
        return 0.0 - diff.pow(2).sum(-1).mean(-1)  # (not -x: avoids -0.0)


def endpoint_consistency_reward(
    candidates: Tensor, expert: Tensor, *, scale: float = 0.05, cumulative: bool = True
) -> Tensor:
    """Endpoint-consistency reward (eq. 9).

    .. math::
        e_m = \\lVert C_H(a_m) - C_H(a^*) \\rVert_2, \\qquad r^{end}_m = \\exp(-e_m / s)

    Args:
        candidates: ``[..., M, H, A]`` candidate chunks.
        expert: ``[..., H, A]`` expert chunk.
        scale: :math:`s` (0.05 in the paper; dimensionless in the absolute form).
        cumulative: see :func:`consistency_targets`.

    Returns:
        ``[..., M]`` rewards in (0, 1], detached.

    Examples:
        >>> cand = torch.zeros(2, 4, 2)
        >>> cand[1, :, 0] = 0.01  # drifts 4 cm in total
        >>> endpoint_consistency_reward(cand, torch.zeros(4, 2))
        tensor([1.0000, 0.4493])
    """
    with torch.no_grad():
        end_c = consistency_targets(candidates, cumulative=cumulative)[..., -1, :]  # (..., M, A)
        end_e = consistency_targets(expert, cumulative=cumulative)[..., -1, :]  # (..., A)
        err = torch.linalg.vector_norm(end_c - end_e.unsqueeze(-2), dim=-1)
        return torch.exp(-err / scale)


def _masked_targets(
    candidates: Tensor, expert: Tensor, pad_mask: Tensor, cumulative: bool
) -> tuple[Tensor, Tensor, Tensor]:
    valid = ~pad_mask.bool()  # (..., H)
    v = valid.unsqueeze(-1).to(candidates.dtype)  # (..., H, 1)
    if cumulative:
        # zero the padded increments, then accumulate: C_h freezes after the episode end
        cand_t = (candidates * v.unsqueeze(-3)).cumsum(-2)  # (..., M, H, A)
        exp_t = (expert * v).cumsum(-2)  # (..., H, A)
    else:
        cand_t, exp_t = candidates, expert
    return cand_t, exp_t, valid


def masked_action_consistency_reward(
    candidates: Tensor, expert: Tensor, pad_mask: Tensor, *, cumulative: bool = True
) -> Tensor:
    """:func:`action_consistency_reward` with padded expert steps removed.

    See the module docstring for how padded steps enter: their increments are zeroed in the
    cumulative form, and the mean over steps runs over the ``n_valid`` valid steps only:

    .. math::
        r^{act}_m = -\\frac{1}{n_{valid}} \\sum_{h\\ valid} \\lVert C_h(a_m) - C_h(a^*) \\rVert^2

    Args:
        candidates: ``[..., M, H, A]``.
        expert: ``[..., H, A]``.
        pad_mask: ``[..., H]`` bool, ``True`` where the expert step is padding.
        cumulative: see :func:`consistency_targets`.

    Returns:
        ``[..., M]`` detached rewards; 0 where the chunk has no valid step. Equal to
        :func:`action_consistency_reward` when nothing is padded.
    """
    with torch.no_grad():
        cand_t, exp_t, valid = _masked_targets(candidates, expert, pad_mask, cumulative)
        sq = (cand_t - exp_t.unsqueeze(-3)).pow(2).sum(-1)  # (..., M, H)
        v = valid.unsqueeze(-2).to(sq.dtype)  # (..., 1, H)
        n_valid = v.sum(-1)  # (..., 1)
        return 0.0 - (sq * v).sum(-1) / n_valid.clamp_min(1.0)


def masked_endpoint_consistency_reward(
    candidates: Tensor,
    expert: Tensor,
    pad_mask: Tensor,
    *,
    scale: float = 0.05,
    cumulative: bool = True,
) -> Tensor:
    """:func:`endpoint_consistency_reward` at the last *valid* expert step.

    Args:
        candidates: ``[..., M, H, A]``.
        expert: ``[..., H, A]``.
        pad_mask: ``[..., H]`` bool, ``True`` where the expert step is padding.
        scale: endpoint scale (0.05).
        cumulative: see :func:`consistency_targets`.

    Returns:
        ``[..., M]`` detached rewards; 0 where the chunk has no valid step.
    """
    with torch.no_grad():
        cand_t, exp_t, valid = _masked_targets(candidates, expert, pad_mask, cumulative)
        horizon = valid.shape[-1]
        steps = torch.arange(horizon, device=valid.device)
        # index of the last valid step (0 when none: masked out below)
        last = torch.where(valid, steps, torch.zeros_like(steps)).amax(-1)  # (...)
        idx_e = last[..., None, None].expand(*last.shape, 1, exp_t.shape[-1])
        end_e = exp_t.gather(-2, idx_e).squeeze(-2)  # (..., A)
        m = cand_t.shape[-3]
        idx_c = last[..., None, None, None].expand(*last.shape, m, 1, cand_t.shape[-1])
        end_c = cand_t.gather(-2, idx_c).squeeze(-2)  # (..., M, A)
        err = torch.linalg.vector_norm(end_c - end_e.unsqueeze(-2), dim=-1)
        reward = torch.exp(-err / scale)
        return torch.where(valid.any(-1, keepdim=True), reward, torch.zeros_like(reward))


def standardize_progress(
    progress: Tensor, valid: Tensor | None = None, *, eps: float = 1e-6
) -> Tensor:
    """Within-state standardisation of progress scores (eq. 8).

    .. math::
        r^{prog}_m = \\frac{p_m - \\mu}{\\sigma + \\epsilon}, \\qquad
        \\mu = \\frac{1}{|V|} \\sum_{j \\in V} p_j, \\quad
        \\sigma = \\sqrt{\\frac{1}{|V|} \\sum_{j \\in V} (p_j - \\mu)^2}

    over the valid candidates ``V`` of the same state (the last dim). Invalid entries are left out
    of :math:`\\mu` and :math:`\\sigma` and get reward 0, as do all entries of a state with no valid
    score. A single valid score, or all-equal scores, standardise to 0.

    Args:
        progress: ``[..., M]`` scores (values at invalid entries are ignored, even NaN).
        valid: ``[..., M]`` bool; ``None`` means all valid.
        eps: added to the population standard deviation.

    Returns:
        ``[..., M]`` detached rewards.

    Examples:
        >>> standardize_progress(torch.tensor([0.2, 0.4, 0.9]), torch.tensor([True, True, False]))
        tensor([-1.0000,  1.0000,  0.0000])
    """
    with torch.no_grad():
        if valid is None:
            valid = torch.ones_like(progress, dtype=torch.bool)
        valid = valid.bool()
        p = torch.where(valid, progress, torch.zeros_like(progress))
        n = valid.sum(-1, keepdim=True).to(p.dtype)
        mean = p.sum(-1, keepdim=True) / n.clamp_min(1.0)
        centred = torch.where(valid, p - mean, torch.zeros_like(p))
        std = (centred.pow(2).sum(-1, keepdim=True) / n.clamp_min(1.0)).sqrt()
        return torch.where(valid, centred / (std + eps), torch.zeros_like(p))


def composite_reward(
    reward_act: Tensor | None = None,
    reward_prog: Tensor | None = None,
    reward_end: Tensor | None = None,
    *,
    beta_act: float = 1.0,
    beta_prog: float = 1.0,
    beta_end: float = 1.0,
) -> Tensor:
    """Composite branch reward (eq. 10).

    .. math::
        r_m = \\beta_a r^{act}_m + \\beta_p r^{prog}_m + \\beta_s r^{end}_m

    A term whose beta is 0 or whose tensor is ``None`` is skipped (reward ablations); at least one
    tensor must be given to fix the shape.

    Args:
        reward_act: ``[..., M]`` action consistency, or ``None``.
        reward_prog: ``[..., M]`` standardised progress, or ``None``.
        reward_end: ``[..., M]`` endpoint consistency, or ``None``.
        beta_act: :math:`\\beta_a`.
        beta_prog: :math:`\\beta_p`.
        beta_end: :math:`\\beta_s`.

    Returns:
        ``[..., M]`` detached reward.

    Examples:
        >>> r_act, r_end = torch.tensor([-1.0, 0.0]), torch.tensor([0.5, 1.0])
        >>> composite_reward(r_act, None, r_end, beta_end=2.0)
        tensor([0., 2.])
    """
    parts = [(reward_act, beta_act), (reward_prog, beta_prog), (reward_end, beta_end)]
    given = [t for t, _ in parts if t is not None]
    if not given:
        raise ValueError("composite_reward needs at least one reward tensor")
    with torch.no_grad():
        total = torch.zeros_like(given[0])
        for t, beta in parts:
            if t is not None and beta != 0:
                total = total + beta * t
        return total


def discounted_returns(rewards: Tensor, *, gamma: float, done: Tensor | None = None) -> Tensor:
    """Discounted returns over the sampled sequence, stopping at episode boundaries (eq. 11).

    .. math::
        R_{t,m} = r_{t,m} + \\gamma (1 - d_t) R_{t+1,m}, \\qquad R_{T+1,m} = 0

    i.e. :math:`R_{t,m} = \\sum_{l=t}^{T} \\gamma^{l-t} r_{l,m}` within an episode, truncated at
    the end of the sampled sequence with no bootstrap (the paper's sum runs to T).

    Args:
        rewards: ``[..., T, M]`` per-step, per-path rewards (time on dim -2).
        gamma: discount in [0, 1].
        done: ``[..., T, 1]`` or ``[..., T, M]`` bool, ``True`` where step ``t`` is the last of its
            episode (``("next", "done")``); rewards after it do not flow back into ``R_t``.

    Returns:
        ``[..., T, M]`` detached returns.

    Examples:
        >>> r = torch.ones(3, 1)
        >>> discounted_returns(r, gamma=0.5).squeeze(-1)
        tensor([1.7500, 1.5000, 1.0000])
        >>> done = torch.tensor([[True], [False], [False]])
        >>> discounted_returns(r, gamma=0.5, done=done).squeeze(-1)
        tensor([1.0000, 1.5000, 1.0000])
    """
    with torch.no_grad():
        if done is None:
            not_done = torch.ones_like(rewards)
        else:
            not_done = (~done.bool()).to(rewards.dtype).expand_as(rewards)
        horizon = rewards.shape[-2]
        out = torch.empty_like(rewards)
        running = torch.zeros_like(rewards[..., 0, :])  # (..., M)
        for t in range(horizon - 1, -1, -1):
            running = rewards[..., t, :] + gamma * not_done[..., t, :] * running
            out[..., t, :] = running
        return out


def path_advantages(returns: Tensor) -> Tensor:
    """Path-average baseline advantages (eq. 11).

    .. math::
        b = \\frac{1}{M} \\sum_j R_j, \\qquad A_m = R_m - b

    Args:
        returns: ``[..., M]`` returns.

    Returns:
        ``[..., M]`` detached advantages (sum to 0 over paths).

    Examples:
        >>> path_advantages(torch.tensor([1.0, 2.0, 6.0]))
        tensor([-2., -1.,  3.])
    """
    with torch.no_grad():
        return returns - returns.mean(-1, keepdim=True)


def diversity_penalty(z: Tensor, *, gamma_div: float) -> Tensor:
    """Pairwise RBF similarity of the refined paths (eq. 13), differentiable in ``z``.

    .. math::
        L_{div} = \\frac{1}{M(M-1)} \\sum_{m \\ne j}
        \\exp\\left(-\\frac{\\lVert z_m - z_j \\rVert_2^2}{\\gamma_{div}}\\right)

    Args:
        z: ``[..., M, d]`` path states :math:`z^{(K)}`.
        gamma_div: kernel scale (``d / 4`` in the paper).

    Returns:
        ``[...]`` penalty in [0, 1]; exactly 0 for ``M = 1``.

    Examples:
        >>> z = torch.zeros(2, 4, requires_grad=True)
        >>> diversity_penalty(z, gamma_div=1.0)  # identical paths: maximal penalty
        tensor(1., grad_fn=<DivBackward0>)
    """
    m = z.shape[-2]
    if m < 2:
        return z.sum((-2, -1)) * 0.0
    diff = z.unsqueeze(-2) - z.unsqueeze(-3)  # (..., M, M, d)
    kernel = torch.exp(-diff.pow(2).sum(-1) / gamma_div)  # (..., M, M)
    off_diag = kernel.sum((-2, -1)) - kernel.diagonal(dim1=-2, dim2=-1).sum(-1)
    return off_diag / (m * (m - 1))


def path_similarity(z: Tensor) -> Tensor:
    """Mean pairwise cosine similarity between paths (a detached diagnostic).

    Args:
        z: ``[..., M, d]``.

    Returns:
        ``[...]`` mean over ordered pairs ``m != j`` of ``cos(z_m, z_j)``; 1 for ``M = 1``.
    """
    with torch.no_grad():
        m = z.shape[-2]
        if m < 2:
            return torch.ones(z.shape[:-2], dtype=z.dtype, device=z.device)
        unit = torch.nn.functional.normalize(z, dim=-1)
        cos = unit @ unit.transpose(-1, -2)  # (..., M, M)
        off = cos.sum((-2, -1)) - cos.diagonal(dim1=-2, dim2=-1).sum(-1)
        return off / (m * (m - 1))


def refinement_similarity(z: Tensor, context: Tensor) -> Tensor:
    """Mean pairwise cosine similarity of what the paths add to the context, ``z_m - c``.

    :func:`path_similarity` compares the path states themselves, which all contain the same
    context ``c``: it reads ~1 even when the paths differ by a lot in absolute terms (0.9997 for
    an untrained reasoner). Subtracting ``c`` compares the hypotheses' own parts (code plus
    refinement): ~0 for independent random codes, 1 when every path moved the same way.

    Args:
        z: ``[..., M, d]`` refined path states.
        context: ``[..., d]`` backbone context.

    Returns:
        ``[...]`` in [-1, 1]; 1 for ``M = 1``.

    Examples:
        >>> c = torch.ones(4)
        >>> z = torch.stack([c + torch.tensor([1.0, 0, 0, 0]), c + torch.tensor([0, 1.0, 0, 0])])
        >>> refinement_similarity(z, c).item(), round(path_similarity(z).item(), 2)
        (0.0, 0.86)
    """
    return path_similarity(z - context.unsqueeze(-2))


def path_spread(z: Tensor) -> Tensor:
    """Mean pairwise path distance relative to the aggregate's norm (a detached diagnostic).

    .. math::
        \\mathrm{spread} = \\frac{1}{M(M-1)} \\sum_{m \\ne j}
        \\frac{\\lVert z_m - z_j \\rVert}{\\lVert \\bar z \\rVert},
        \\qquad \\bar z = \\frac{1}{M} \\sum_m z_m

    Args:
        z: ``[..., M, d]``.

    Returns:
        ``[...]`` >= 0; 0 for ``M = 1`` or identical paths.

    Examples:
        >>> path_spread(torch.tensor([[1.0, 0.0], [1.0, 1.0]])).item()  # |dz| 1, |z_bar| ~1.118
        0.8944271802902222
    """
    with torch.no_grad():
        m = z.shape[-2]
        if m < 2:
            return torch.zeros(z.shape[:-2], dtype=z.dtype, device=z.device)
        dist = torch.cdist(z, z)  # (..., M, M), zero diagonal
        mean_dist = dist.sum((-2, -1)) / (m * (m - 1))
        return mean_dist / torch.linalg.vector_norm(z.mean(-2), dim=-1).clamp_min(1e-12)


def branch_action_spread(chunks: Tensor) -> Tensor:
    """Mean pairwise L1 (per action entry) between decoded branch chunks ``[..., M, H, A]``.

    Returns ``[...]``; 0 for ``M = 1``.

    Examples:
        >>> chunks = torch.zeros(2, 3, 4, 2)  # [B, M, H, A]
        >>> chunks[:, 1] = 1.0
        >>> [round(x, 4) for x in branch_action_spread(chunks).tolist()]  # pairs: 1, 0, 1
        [0.6667, 0.6667]
    """
    with torch.no_grad():
        m = chunks.shape[-3]
        if m < 2:
            return chunks.new_zeros(chunks.shape[:-3])
        i, j = torch.triu_indices(m, m, offset=1, device=chunks.device)
        diff = (chunks[..., i, :, :] - chunks[..., j, :, :]).abs().mean((-2, -1))  # (..., pairs)
        return diff.mean(-1)


def median_pairwise_sq_distance(z: Tensor) -> Tensor:
    """Median of ``||z_m - z_j||^2`` over all path pairs of all states (detached scalar).

    The median heuristic for an RBF kernel's scale: with ``gamma_div`` set to it, the
    diversity kernel sits near ``exp(-1)`` where its gradient is largest, whatever the latent
    geometry, instead of at ~1 (no pull) as ``d / 4`` does when paths are close.

    Examples:
        >>> median_pairwise_sq_distance(torch.tensor([[[0.0], [1.0], [3.0]]])).item()
        4.0
    """
    with torch.no_grad():
        m = z.shape[-2]
        if m < 2:
            return z.new_ones(())
        i, j = torch.triu_indices(m, m, offset=1, device=z.device)
        sq = (z[..., i, :] - z[..., j, :]).pow(2).sum(-1)  # (..., pairs)
        return sq.median().clamp_min(1e-8)


def masked_gripper_consistency_reward(
    candidates: Tensor, expert: Tensor, pad_mask: Tensor | None = None
) -> Tensor:
    """Agreement of the gripper commands with the expert's, over the valid steps.

    .. math::
        r^{grip}_m = -\\frac{1}{n_{valid}} \\sum_{h\\ valid} \\frac{|g_{m,h} - g^*_h|}{2}

    With commands in [-1, 1] this is minus the fraction of steps whose command is on the other
    side, in [-1, 0]. It is kept apart from the translation rewards: a gripper command is a
    switch, not a distance, and summing it into a norm in metres would let it dominate.

    Args:
        candidates: ``[..., M, H]`` gripper commands.
        expert: ``[..., H]``.
        pad_mask: ``[..., H]`` bool, ``True`` where the expert step is padding.

    Returns:
        ``[..., M]`` detached rewards.

    Examples:
        >>> masked_gripper_consistency_reward(torch.tensor([[1.0, 1.0], [1.0, -1.0]]),
        ...                                   torch.tensor([1.0, 1.0]))
        tensor([ 0.0000, -0.5000])
    """
    with torch.no_grad():
        err = (candidates - expert.unsqueeze(-2)).abs() / 2.0  # (..., M, H)
        if pad_mask is None:
            return 0.0 - err.mean(-1)
        v = (~pad_mask.bool()).unsqueeze(-2).to(err.dtype)  # (..., 1, H)
        return 0.0 - (err * v).sum(-1) / v.sum(-1).clamp_min(1.0)


def path_entropy(logits: Tensor, *, tau: float = 1.0) -> Tensor:
    """Entropy of the path distribution ``softmax(logits / tau)`` (detached diagnostic).

    Args:
        logits: ``[..., M]``.
        tau: temperature.

    Returns:
        ``[...]`` entropy in nats, in ``[0, log M]``.
    """
    with torch.no_grad():
        return categorical_entropy(logits=logits / tau)


def categorical_entropy(*, probs: Tensor | None = None, logits: Tensor | None = None) -> Tensor:
    """Entropy in nats of categorical distributions over the last dim (``probs`` or ``logits``).

    The one entropy of the package: ``torch.distributions.Categorical`` for logits,
    ``torch.special.entr`` for probabilities (exact zeros: a one-hot distribution has entropy 0).

    Examples:
        >>> round(categorical_entropy(probs=torch.tensor([0.5, 0.5, 0.0])).item(), 4)
        0.6931
    """
    if (probs is None) == (logits is None):
        raise ValueError("give exactly one of probs or logits")
    if probs is not None:
        return torch.special.entr(probs).sum(-1)
    return torch.distributions.Categorical(logits=logits, validate_args=False).entropy()


def path_consistency(scores: Tensor, returns: Tensor) -> Tensor:
    """Top-1 agreement between the scorer and the path returns, per state.

    Defined as the indicator that the scorer's preferred path (``argmax_m scores``) attains the
    best return of its state:

    .. math::
        c = \\mathbb{1}\\left[ R_{\\hat m} = \\max_j R_j \\right], \\qquad
        \\hat m = \\arg\\max_m s_m

    Ties in the returns count as agreement (any best path is a correct pick). Its mean over states
    is the fraction of states where the scorer picks a best-return path; for M = 2 with random
    scores it is about 0.5. Because the baseline is shared by the paths of a state, advantages
    may be passed instead of returns.

    Args:
        scores: ``[..., M]`` scorer logits or probabilities.
        returns: ``[..., M]`` returns (or advantages).

    Returns:
        ``[...]`` float tensor of 0/1, detached.

    Examples:
        >>> scores = torch.tensor([[0.1, 0.9], [0.8, 0.2]])
        >>> path_consistency(scores, torch.tensor([[0.0, 1.0], [0.0, 1.0]]))
        tensor([1., 0.])
    """
    with torch.no_grad():
        pick = scores.argmax(-1, keepdim=True)  # (..., 1)
        picked = returns.gather(-1, pick).squeeze(-1)
        return (picked >= returns.amax(-1)).to(returns.dtype)
