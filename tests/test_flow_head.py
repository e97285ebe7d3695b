"""The generative action head (DESIGN.md point 5): flow matching, fixed noise, shared by paths.

What it must do that the L1 head cannot: fit a bimodal expert (L1 regression averages two modes
into an action neither demonstration took); and what MPCoT needs from it: every branch of a state
decoded from the same noise, deterministic at inference, so branches differ only by their latents.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from tensordict import TensorDict

from mpcot_rl import FlowActionHead, L1ActionHead, MPCoTPolicy, PolicyConfig
from mpcot_rl.heads import HEADS, build_head
from mpcot_rl.losses import MPCoTLoss

D, H, A = 16, 4, 2


def _fit(head: torch.nn.Module, steps: int = 400) -> None:
    """Train on a state-independent bimodal expert: every chunk is all +0.8 or all -0.8."""
    torch.manual_seed(0)
    opt = torch.optim.Adam(head.parameters(), lr=3e-3)
    latent = torch.zeros(256, D)
    for _ in range(steps):
        sign = (torch.rand(256) < 0.5).float() * 2 - 1
        target = sign[:, None, None].expand(256, H, A) * 0.8
        if isinstance(head, FlowActionHead):
            loss = head.flow_loss(latent, target).mean()
        else:
            loss = (head.decode(latent) - target).abs().mean()
        opt.zero_grad()
        loss.backward()
        opt.step()


def test_flow_head_fits_both_modes_where_the_l1_head_averages_them() -> None:
    flow, l1 = FlowActionHead(D, H, A, hidden=64, steps=10), L1ActionHead(D, H, A, hidden=64)
    _fit(flow)
    _fit(l1)
    with torch.no_grad():
        # L1: the conditional median of a 50/50 mixture is any point between the modes, so the
        # regressed chunk lands between them, away from what either demonstration did
        l1_out = l1.decode(torch.zeros(1, D))
        assert (l1_out.abs() - 0.8).abs().mean() > 0.25, l1_out
        flow.train()  # fresh noise per sample: the learned distribution
        torch.manual_seed(1)
        samples = flow.decode(torch.zeros(400, D)).mean((-2, -1))  # (400,)
    near_mode = ((samples.abs() - 0.8).abs() < 0.25).float().mean()
    assert near_mode > 0.85, samples
    share_positive = (samples > 0).float().mean()
    assert 0.2 < share_positive < 0.8, share_positive  # both modes, not one


def test_inference_noise_is_fixed_and_shared_by_the_aggregate_and_every_branch() -> None:
    head = FlowActionHead(D, H, A, steps=4).eval()
    latent = torch.randn(3, D)
    same = latent.unsqueeze(-2).expand(3, 5, D)  # five branches equal to the aggregate
    chunk, paths = head.decode_with_paths(latent, same)
    torch.testing.assert_close(paths, chunk.unsqueeze(-3).expand_as(paths), rtol=0, atol=1e-6)
    torch.testing.assert_close(head.decode(latent), chunk, rtol=0, atol=1e-6)  # deterministic
    # in training mode the noise is fresh per call, but still shared across the path axis
    head.train()
    chunk, paths = head.decode_with_paths(latent, same)
    torch.testing.assert_close(paths, chunk.unsqueeze(-3).expand_as(paths), rtol=0, atol=1e-6)
    assert not torch.allclose(head.decode(latent), head.decode(latent))
    # different latents decode different chunks from that same noise
    head.eval()
    _, paths = head.decode_with_paths(latent, torch.randn(3, 5, D))
    assert (paths[:, 0] - paths[:, 1]).abs().max() > 1e-3


def test_flow_loss_shares_noise_across_branches_and_honours_the_pad_mask() -> None:
    head = FlowActionHead(D, H, A, steps=2)
    z = torch.randn(3, 1, D).expand(3, 4, D)  # four identical branches
    target = torch.randn(3, 1, H, A)
    torch.manual_seed(0)
    per_path = head.flow_loss(z, target)  # (3, 4)
    assert per_path.shape == (3, 4)
    torch.testing.assert_close(per_path, per_path[:, :1].expand_as(per_path))
    # a padded step's error does not count (the padded target still enters x_t, as the chunk
    # is one input; what is masked is its term of the loss): the mean over the valid steps
    valid = torch.ones(3, 1, H, dtype=torch.bool)
    valid[..., -1] = False
    torch.manual_seed(0)
    masked = head.flow_loss(z, target, valid)
    torch.manual_seed(0)
    noise = torch.randn_like(target)
    t = torch.rand(target.shape[:-2])
    x_t = (1 - t)[..., None, None] * noise + t[..., None, None] * target
    err = (head.velocity(x_t, t, z) - (target - noise)).pow(2).mean(-1)  # (3, 4, H)
    torch.testing.assert_close(masked, err[..., :-1].mean(-1))
    torch.testing.assert_close(per_path, err.mean(-1))


def _policy(head: str) -> MPCoTPolicy:
    torch.manual_seed(0)
    config = PolicyConfig(
        state_dim=5, dim=D, backbone_hidden=32, horizon=H, action_dim=A, head=head,
        train_budget=(3, 4), flow_steps=3,
    )  # fmt: skip
    return MPCoTPolicy(config).train()


def _batch() -> TensorDict:
    g = torch.Generator().manual_seed(2)
    td = TensorDict(
        {
            "observation": {"state": torch.randn(6, 5, generator=g)},
            "vla_action": {"chunk": torch.rand(6, H, A, generator=g) * 2 - 1},
            "action_is_pad": torch.zeros(6, H, dtype=torch.bool),
        },
        [6],
    )
    td.set_non_tensor("language_instruction", "stack the cubes")
    return td


def test_mpcot_loss_trains_a_flow_policy_through_its_flow_loss() -> None:
    policy = _policy("flow")
    loss = MPCoTLoss(policy, lambda_wta=1.0).make_value_estimator(gamma=0.9, beta_prog=0.0)
    out = loss(_batch())
    assert {"loss_bc", "loss_wta", "loss_winner", "bc_l1"} <= set(out.keys())
    assert not out["bc_l1"].requires_grad  # a diagnostic of the sampled chunk
    policy.zero_grad()
    out["loss_bc"].backward()
    head_grad = sum(p.grad.abs().sum() for p in policy.head.parameters() if p.grad is not None)
    refiner_grad = sum(
        p.grad.abs().sum() for p in policy.reasoner.refiner.parameters() if p.grad is not None
    )
    assert head_grad > 0 and refiner_grad > 0
    # the flow loss is what falls when a few steps are taken, not only the sampled L1
    opt = torch.optim.Adam(policy.parameters(), lr=3e-3)
    first = None
    for _ in range(60):
        out = loss(_batch())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        first = out["loss_bc"].item() if first is None else first
        opt.zero_grad()
        total.backward()
        opt.step()
    assert out["loss_bc"].item() < 0.7 * first


def test_flow_policy_round_trips_through_a_checkpoint(tmp_path: Path) -> None:
    policy = _policy("flow").eval()
    td = _batch()
    with torch.no_grad(), policy.budget(5, 4):
        before = policy(td.copy())["vla_action", "chunk"]
    policy.save_pretrained(tmp_path / "p")
    loaded = MPCoTPolicy.from_pretrained(tmp_path / "p")
    assert isinstance(loaded.head, FlowActionHead) and loaded.head.steps == 3
    with torch.no_grad(), loaded.budget(5, 4):
        after = loaded(td.copy())["vla_action", "chunk"]
    torch.testing.assert_close(before, after)


def test_head_names_are_checked() -> None:
    assert set(HEADS) == {"l1", "flow"}
    assert isinstance(build_head(PolicyConfig(state_dim=3, dim=8)), L1ActionHead)
    with pytest.raises(ValueError, match=r"head must be one of \['flow', 'l1'\], got 'ddpm'"):
        PolicyConfig(state_dim=3, dim=8, head="ddpm")
    with pytest.raises(ValueError, match="flow_steps"):
        PolicyConfig(state_dim=3, dim=8, head="flow", flow_steps=0)
    with pytest.raises(ValueError, match="time_dim"):
        FlowActionHead(8, time_dim=3)


def test_the_training_recipe_takes_the_flow_head_from_the_config(tmp_path: Path) -> None:
    from mpcot_rl import training
    from mpcot_rl.bench_train import synthetic_demo_set

    demos = synthetic_demo_set(tmp_path / "demos", episodes=4, length=40, learnable=True)
    cfg = training.load_config(
        [
            "experiment=tiny_cpu",
            f"data.path={demos}",
            f"out_dir={tmp_path / 'run'}",
            "policy.dim=16",
            "policy.backbone_hidden=16",
            "policy.head_hidden=16",
            "policy.instruction_dim=8",
            "policy.head=flow",
            "policy.flow_steps=2",
            "optim.batch_size=4",
            "optim.steps=6",
            "optim.decay_steps=6",
            "logger.log_every=2",
            "checkpoint.every=3",
            "eval.episodes=0",
        ]
    )
    result = training.train(cfg, show_progress=False)
    policy = MPCoTPolicy.from_pretrained(result.policy_path)
    assert isinstance(policy.head, FlowActionHead)
    assert (tmp_path / "run" / "logs" / "scalars" / "bc_l1.csv").exists()
