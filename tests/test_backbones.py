"""Backbones and the instruction encoder: keys, shapes, batching, determinism, LoRA, gradients."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest
import torch
from tensordict import NonTensorData, NonTensorStack, TensorDict

from mpcot_rl import InstructionEncoder, StateBackbone, VisionLanguageBackbone, VLMBackbone
from mpcot_rl.backbones import instruction_strings


# ------------------------------------------------------------------------------- instructions
def test_instruction_forms_and_batching() -> None:
    assert instruction_strings("a", (2, 2)) == ["a"] * 4
    assert instruction_strings(NonTensorData("pick"), (3,)) == ["pick"] * 3
    assert instruction_strings(NonTensorStack("a", "b"), (2,)) == ["a", "b"]
    td = TensorDict({"l": NonTensorStack("a", "b")}, [2])
    stacked = torch.stack([td, td])  # [2, 2]
    assert instruction_strings(stacked.get("l"), (2, 2)) == ["a", "b", "a", "b"]
    assert instruction_strings(td["l"], (2,)) == ["a", "b"]  # LinkedList from __getitem__
    with pytest.raises(ValueError, match="got 2 instructions for a batch of shape \\(3,\\)"):
        instruction_strings(["a", "b"], (3,))
    with pytest.raises(TypeError, match="int"):
        instruction_strings(3, (1,))


def test_instruction_encoder_embeds_distinct_strings_distinctly() -> None:
    torch.manual_seed(0)
    enc = InstructionEncoder(16)
    out = enc(["pick the cube", "push the cube", "pick the cube"])
    assert out.shape == (3, 16)
    torch.testing.assert_close(out[0], out[2])
    assert not torch.allclose(out[0], out[1])
    assert enc("stack", batch_shape=(2, 3)).shape == (2, 3, 16)
    assert enc("", batch_shape=(1,)).shape == (1, 16)  # empty instruction still embeds
    out.sum().backward()
    assert enc.embedding.weight.grad is not None and enc.embedding.weight.grad.abs().sum() > 0


def test_instruction_ids_identical_across_processes() -> None:
    enc = InstructionEncoder(8, num_buckets=1000)
    text = "Stack the red cube on the green cube"
    here = enc.token_ids(text).tolist()
    code = (
        "from mpcot_rl import InstructionEncoder;"
        f"print(InstructionEncoder(8, num_buckets=1000).token_ids({text!r}).tolist())"
    )
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    there = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    ).stdout.strip()
    assert there == str(here)
    assert len(set(here)) > 10  # words + bigrams + character trigrams


# --------------------------------------------------------------------------------------- state
def _state_td(state: torch.Tensor, instruction="pick up the cube") -> TensorDict:
    return TensorDict(
        {"observation": {"state": state}, "language_instruction": instruction},
        batch_size=state.shape[:-1],
    )


def test_state_backbone_shapes_standardisation_and_instruction() -> None:
    torch.manual_seed(0)
    bb = StateBackbone(5, 12, hidden=16)
    assert bb.in_keys == [("observation", "state"), "language_instruction"]
    assert bb(_state_td(torch.randn(2, 3, 5)))["context"].shape == (2, 3, 12)
    assert bb(_state_td(torch.randn(5)))["context"].shape == (12,)
    s = torch.randn(4, 5)
    a = bb(_state_td(s, "pick"))["context"]
    b = bb(_state_td(s, "push"))["context"]
    assert not torch.allclose(a, b)  # conditioned on the instruction
    bb.set_state_statistics(torch.full((5,), 2.0), torch.full((5,), 3.0))
    torch.testing.assert_close(bb(_state_td(2 + 3 * s, "pick"))["context"], a)
    assert "state_norm.mean" in bb.state_dict()
    with pytest.raises(ValueError, match="last dim 5"):
        bb(_state_td(torch.randn(2, 4)))
    plain = StateBackbone(5, 12, use_instruction=False)
    assert plain.in_keys == [("observation", "state")]
    td = TensorDict({"observation": {"state": torch.randn(2, 5)}}, [2])
    assert plain(td)["context"].shape == (2, 12)


# -------------------------------------------------------------------------------------- vision
def _vl_td(batch: tuple[int, ...], size: int = 64) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    img = lambda: torch.randint(0, 256, (*batch, 3, size, size), generator=g, dtype=torch.uint8)  # noqa: E731
    return TensorDict(
        {
            "observation": {"image": img(), "wrist_image": img(), "state": torch.randn(*batch, 9)},
            "language_instruction": "pick up the cube",
        },
        batch_size=batch,
    )


def test_vision_language_backbone_trains_and_batches() -> None:
    torch.manual_seed(0)
    bb = VisionLanguageBackbone(9, 32, channels=(8, 16, 16), hidden=32)
    assert bb.in_keys == [
        ("observation", "image"),
        ("observation", "wrist_image"),
        ("observation", "state"),
        "language_instruction",
    ]
    td = _vl_td((2,))
    ctx = bb(td)["context"]
    assert ctx.shape == (2, 32)
    ctx.pow(2).sum().backward()
    for enc in bb.encoders:
        assert enc.convs[0].weight.grad.abs().sum() > 0
        assert enc.films[0].weight.grad.abs().sum() > 0  # FiLM is driven by the instruction
    assert bb(_vl_td((2, 3)))["context"].shape == (2, 3, 32)
    # each camera matters
    td2 = td.clone()
    td2["observation", "wrist_image"] = torch.zeros_like(td2["observation", "wrist_image"])
    assert not torch.allclose(bb(td2)["context"], bb(td.clone())["context"])
    with pytest.raises(ValueError, match=r"\[\*B, 3, H, W\]"):
        td3 = td.clone()
        td3["observation", "image"] = torch.zeros(2, 1, 64, 64, dtype=torch.uint8)
        bb(td3)


def test_vision_language_backbone_resizes() -> None:
    bb = VisionLanguageBackbone(9, 16, channels=(8, 8), hidden=16, image_size=32)
    assert bb(_vl_td((1,), size=80))["context"].shape == (1, 16)


# ----------------------------------------------------------------------------------------- VLM
def _tiny_qwen3_vl():
    transformers = pytest.importorskip("transformers")
    cfg = transformers.Qwen3VLConfig(
        text_config=dict(
            hidden_size=64,
            intermediate_size=128,
            num_hidden_layers=2,
            num_attention_heads=4,
            num_key_value_heads=2,
            head_dim=16,
            vocab_size=256,
            max_position_embeddings=512,
            rope_scaling={
                "rope_type": "default",
                "mrope_section": [2, 3, 3],
                "mrope_interleaved": True,
            },
        ),
        vision_config=dict(
            depth=2,
            hidden_size=32,
            intermediate_size=64,
            num_heads=2,
            out_hidden_size=64,
            patch_size=8,
            spatial_merge_size=2,
            temporal_patch_size=2,
            num_position_embeddings=64,
            deepstack_visual_indexes=[0],
        ),
        image_token_id=250,
        video_token_id=251,
        vision_start_token_id=252,
        vision_end_token_id=253,
    )
    torch.manual_seed(0)
    return transformers.Qwen3VLForConditionalGeneration(cfg)


def _vlm_td(batch: int = 2, text_len: int = 5) -> TensorDict:
    # one 32x32 image per sample: a 4x4 grid of 8-px patches, merged 2x2 into 4 image tokens
    g = torch.Generator().manual_seed(0)
    image_tokens = torch.tensor([252, 250, 250, 250, 250, 253])
    ids = torch.cat(
        [image_tokens.expand(batch, -1), torch.randint(0, 200, (batch, text_len), generator=g)], 1
    )
    mask = torch.ones_like(ids)
    mask[0, -2:] = 0  # right padding on the first sample
    return TensorDict(
        {
            "observation": {
                "input_ids": ids,
                "attention_mask": mask,
                "pixel_values": torch.randn(batch, 16, 3 * 2 * 8 * 8, generator=g),
                "image_grid_thw": torch.tensor([[[1, 4, 4]]] * batch),
            }
        },
        batch_size=[batch],
    )


@pytest.mark.slow
def test_vlm_backbone_with_lora_trains_adapters_only(tmp_path) -> None:
    pytest.importorskip("peft")
    model = _tiny_qwen3_vl()
    bb = VLMBackbone(model, 24, lora_rank=32)
    td = _vlm_td()
    ctx = bb(td)["context"]
    assert ctx.shape == (2, 24)
    trainable = {n for n, p in bb.named_parameters() if p.requires_grad}
    assert trainable and all("lora_" in n or n.startswith("proj.") for n in trainable)
    lora_a = [m for n, m in bb.model.named_modules() if n.endswith("lora_A.default")]
    assert len(lora_a) > 10 and all(m.out_features == 32 for m in lora_a)  # rank 32, all linear
    ctx.sum().backward()
    # B starts at zero (so the adapted model starts as the base model): its gradient is not zero
    grads = [p.grad for n, p in bb.named_parameters() if "lora_B" in n]
    assert any(g is not None and g.abs().sum() > 0 for g in grads)
    # padding is ignored by the "last" pooling: sample 0 pools its last attended token
    td2 = td.clone()
    td2["observation", "input_ids"][0, -2:] = 7
    torch.testing.assert_close(bb(td2)["context"][0], bb(td.clone())["context"][0])


@pytest.mark.slow
def test_vlm_backbone_frozen_without_lora_and_loads_local_folder(tmp_path) -> None:
    model = _tiny_qwen3_vl()
    model.save_pretrained(tmp_path / "vlm")
    bb = VLMBackbone.from_pretrained(tmp_path / "vlm", 16, pooling="mean")
    assert {n for n, p in bb.named_parameters() if p.requires_grad} == {
        "proj.0.weight",
        "proj.0.bias",
        "proj.1.weight",
        "proj.1.bias",
    }
    assert bb(_vlm_td(batch=1))["context"].shape == (1, 16)
    with pytest.raises(FileNotFoundError, match="no download"):
        VLMBackbone.from_pretrained(tmp_path / "missing", 16)
    with pytest.raises(KeyError, match="input_ids"):
        bb(TensorDict({}, []))


@pytest.mark.slow
def test_vlm_policy_round_trip_with_lora(tmp_path) -> None:
    from mpcot_rl import MPCoTPolicy, PolicyConfig

    _tiny_qwen3_vl().save_pretrained(tmp_path / "vlm")
    config = PolicyConfig(
        backbone="vlm", vlm_path=str(tmp_path / "vlm"), lora_rank=32, dim=16, horizon=4,
        action_dim=3,
    )  # fmt: skip
    torch.manual_seed(0)
    policy = MPCoTPolicy(config).eval()
    with torch.no_grad():  # move the zero-initialised LoRA B and the rest off their init
        for p in policy.parameters():
            p.add_(0.01 * torch.randn_like(p))
    expected = policy(_vlm_td())["vla_action", "chunk"]
    assert expected.shape == (2, 4, 3)
    loaded = MPCoTPolicy.from_pretrained(policy.save_pretrained(tmp_path / "policy"))
    loaded.set_budget(policy.reasoner.depth, policy.reasoner.width)
    assert torch.equal(loaded(_vlm_td())["vla_action", "chunk"], expected)


def test_random_shift_is_a_whole_pixel_shift_in_training_only() -> None:
    from mpcot_rl.backbones import random_shift

    torch.manual_seed(0)
    x = torch.rand(64, 3, 8, 8)
    y = random_shift(x, 2)
    assert y.shape == x.shape and not torch.equal(x, y)
    padded = torch.nn.functional.pad(x, (2, 2, 2, 2), mode="replicate")
    for i in range(64):  # each output is one 8x8 crop of its padded input
        crops = [padded[i, :, a : a + 8, b : b + 8] for a in range(5) for b in range(5)]
        assert any(torch.equal(y[i], c) for c in crops)
    backbone = VisionLanguageBackbone(0, 8, channels=(4,), hidden=8, image_shift=3)
    images = torch.randint(0, 256, (4, 3, 16, 16), dtype=torch.uint8)
    backbone.eval()
    a, b = backbone._prepare(images), backbone._prepare(images)
    assert torch.equal(a, b)  # evaluation: no shift
    backbone.train()
    assert not torch.equal(backbone._prepare(images), a)
    with pytest.raises(ValueError, match="image_shift must be >= 0"):
        VisionLanguageBackbone(0, 8, image_shift=-1)
