"""L1ActionHead: parallel chunk decoding, branch decoding in one call, shapes, errors."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from mpcot_rl import L1ActionHead
from mpcot_rl.heads import MLPResNetBlock


def test_decodes_all_steps_in_one_pass_with_configurable_shape() -> None:
    torch.manual_seed(0)
    head = L1ActionHead(16, horizon=25, action_dim=14, hidden=32, num_blocks=3)
    calls = []
    head.output.register_forward_hook(lambda m, i, o: calls.append(o.shape))
    out = head.decode(torch.randn(4, 16))
    assert out.shape == (4, 25, 14)
    assert calls == [torch.Size([4, 25 * 14])]  # one output layer call for all H steps
    assert sum(isinstance(m, MLPResNetBlock) for m in head.modules()) == 3


def test_mlp_resnet_structure_matches_direct_computation() -> None:
    torch.manual_seed(0)
    head = L1ActionHead(8, horizon=2, action_dim=3, hidden=12, num_blocks=2).eval()
    x = torch.randn(5, 8)
    ln_in, fc_in, _ = head.input
    h = torch.relu(fc_in(ln_in(x)))
    for block in head.blocks:
        ln, fc, _ = block.ffn
        h = h + torch.relu(fc(ln(h)))  # pre-norm residual block
    ln_out, fc_out = head.output
    expected = fc_out(ln_out(h)).reshape(5, 2, 3)
    torch.testing.assert_close(head.decode(x), expected)


def test_branches_and_aggregate_are_decoded_in_the_same_call() -> None:
    torch.manual_seed(0)
    head = L1ActionHead(16, horizon=4, action_dim=3)
    calls = []
    head.input.register_forward_hook(lambda m, i, o: calls.append(i[0].shape))
    latent, z = torch.randn(2, 5, 16), torch.randn(2, 5, 3, 16)  # [B, T, d], [B, T, M, d]
    chunk, branches = head.decode_with_paths(latent, z)
    assert calls == [torch.Size([2, 5, 4, 16])]  # 1 + M latents in one batched call
    assert chunk.shape == (2, 5, 4, 3) and branches.shape == (2, 5, 3, 4, 3)
    torch.testing.assert_close(chunk, head.decode(latent))
    torch.testing.assert_close(branches, head.decode(z))


def test_tensordict_forward_and_parameter_count_independent_of_paths() -> None:
    head = L1ActionHead(8, horizon=2, action_dim=3, decode_paths=True)
    n = sum(p.numel() for p in head.parameters())
    for width in (1, 4):
        td = TensorDict(
            {
                "latent": torch.randn(3, 8),
                "paths": TensorDict({"z": torch.randn(3, width, 8)}, [3, width]),
            },
            batch_size=[3],
        )
        head(td)
        assert td["chunk_normalized"].shape == (3, 2, 3)
        assert td["paths", "chunk_normalized"].shape == (3, width, 2, 3)
        assert sum(p.numel() for p in head.parameters()) == n


def test_bad_arguments() -> None:
    with pytest.raises(ValueError, match="horizon must be an integer >= 1, got 0"):
        L1ActionHead(8, horizon=0)
    head = L1ActionHead(8)
    with pytest.raises(ValueError, match="last dim 8"):
        head.decode(torch.randn(2, 9))
