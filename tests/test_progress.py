"""mpcot_rl.progress: interface, cache, privileged / VLM / ground-truth evaluators, ranking."""

from __future__ import annotations

import argparse
import json
import math

import pytest
import torch
from tensordict import TensorDict
from torch import Tensor

from mpcot_rl.losses import PathRewardEstimator
from mpcot_rl.progress import (
    CachedEvaluator,
    PerStateEvaluator,
    PrivilegedProgressEvaluator,
    ProgressEvaluator,
    build_user_prompt,
    hash_value,
    parse_progress,
    rank_report,
    spearman,
    top1_agreement,
)
from mpcot_rl.progress.vlm import (
    ANCHORS,
    QwenVLInputBuilder,
    VLMProgressEvaluator,
    build_system_prompt,
    format_ee_delta_trajectory,
    format_robot_state,
)

M, H, A = 3, 8, 4


class ConstEvaluator(ProgressEvaluator):
    """Scores candidate m of every state with values[m]; counts calls and candidates seen."""

    state_keys = (("observation", "state"),)

    def __init__(self, values: list[float]) -> None:
        super().__init__()
        self.values = torch.tensor(values)
        self.calls = 0
        self.seen = 0

    def score(self, inputs):
        cand = inputs[self.candidates_key]
        self.calls += 1
        self.seen += cand.shape[0] * cand.shape[1]
        # candidate-dependent score so the cache's bookkeeping is visible
        return cand[..., 0, 0] * 0 + self.values[: cand.shape[1]], torch.ones(
            cand.shape[:2], dtype=torch.bool
        )


class Boom(ProgressEvaluator):
    def score(self, inputs):
        raise RuntimeError("model server down")


class FailOnSecondState(PerStateEvaluator):
    state_keys = (("observation", "state"),)

    def score_state(self, inputs):
        if float(inputs[("observation", "state")][0, 0]) == 1.0:
            raise ValueError("bad state")
        return torch.full((inputs[self.candidates_key].shape[1],), 0.5), torch.ones(
            M, dtype=torch.bool
        )


def _batch(batch=(2,), seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    td = TensorDict(
        {
            "observation": {
                "state": torch.arange(float(math.prod(batch))).reshape(*batch, 1).expand(*batch, 5)
            },
            "paths": TensorDict({"chunk": torch.randn(*batch, M, H, A, generator=g)}, [*batch, M]),
        },
        list(batch),
    )
    return td


# --------------------------------------------------------------------------- interface
def test_clipping_nan_and_shapes() -> None:
    ev = ConstEvaluator([-0.5, 0.4, 1.7])
    td = ev(_batch((2, 3)))
    p, v = td["paths", "progress"], td["paths", "progress_valid"]
    assert p.shape == v.shape == (2, 3, M)
    assert torch.equal(p[0, 0], torch.tensor([0.0, 0.4, 1.0]))
    assert v.all()
    nan = ConstEvaluator([float("nan"), 0.3, float("inf")])
    td = nan(_batch(()))
    assert td["paths", "progress_valid"].tolist() == [False, True, False]
    assert td["paths", "progress"].tolist() == pytest.approx([0.0, 0.3, 0.0])
    assert nan.num_invalid == 2 and nan.num_scored == 3


def test_errors_never_crash_and_are_counted() -> None:
    ev = Boom()
    td = ev(_batch((2, 3)))
    assert not td["paths", "progress_valid"].any()
    assert ev.num_errors == 1 and ev.num_invalid == 2 * 3 * M
    # inside training: the estimator gets invalid entries -> reward_prog 0, no exception
    td.set(("vla_action", "chunk"), torch.randn(2, 3, H, A))
    td.exclude(("paths", "progress"), ("paths", "progress_valid"), inplace=True)
    PathRewardEstimator(progress_evaluator=ev)(td)
    assert torch.equal(td["paths", "reward_prog"], torch.zeros(2, 3, M))
    assert ev.num_errors == 2
    # a per-state evaluator loses only the failing state
    per = FailOnSecondState()
    td = per(_batch((3,)))
    assert td["paths", "progress_valid"].tolist() == [[True] * M, [False] * M, [True] * M]
    assert per.num_errors == 1 and per.stats()["invalid"] == M
    # a missing input key is an error too, not a crash
    missing = ConstEvaluator([0.1, 0.2, 0.3])
    td = missing(_batch((2,)).exclude(("observation", "state")))
    assert missing.num_errors == 1 and not td["paths", "progress_valid"].any()


# ------------------------------------------------------------------------------- cache
def test_cache_scores_each_pair_once() -> None:
    inner = ConstEvaluator([0.1, 0.2, 0.3])
    ev = CachedEvaluator(inner)
    td = _batch((2,))
    first = ev(td.clone())["paths", "progress"]
    assert (ev.hits, ev.misses, inner.seen) == (0, 2 * M, 2 * M)
    again = ev(td.clone())["paths", "progress"]
    assert (ev.hits, ev.misses, inner.seen) == (2 * M, 2 * M, 2 * M)
    torch.testing.assert_close(first, again)
    # float noise below the rounding resolution still hits
    noisy = td.clone()
    noisy["paths", "chunk"] += 1e-7
    ev(noisy)
    assert inner.seen == 2 * M
    # one new candidate: only it is scored
    changed = td.clone()
    changed["paths", "chunk"][1, 2] += 1.0
    ev(changed)
    assert inner.seen == 2 * M + 1 and ev.misses == 2 * M + 1
    # same candidates in another state: scored again
    other = td.clone()
    other["observation", "state"] += 10.0
    ev(other)
    assert inner.seen == 4 * M + 1
    assert len(ev) == 4 * M + 1


def test_cache_does_not_store_errors() -> None:
    class Flaky(ConstEvaluator):
        fail = True

        def score(self, inputs):
            if Flaky.fail:
                raise RuntimeError("transient")
            return super().score(inputs)

    inner = Flaky([0.5, 0.5, 0.5])
    ev = CachedEvaluator(inner)
    td = _batch((1,))
    assert not ev(td.clone())["paths", "progress_valid"].any()
    assert ev.num_errors == 1 and len(ev) == 0
    Flaky.fail = False
    assert ev(td.clone())["paths", "progress_valid"].all()
    assert len(ev) == M


def test_hash_value() -> None:
    x = torch.tensor([0.12344, 1.0])
    assert hash_value(x) == hash_value(x + 1e-6)
    assert hash_value(x) != hash_value(x + 1e-3)
    assert hash_value(x) != hash_value(x.reshape(2, 1))
    assert hash_value(["a", x]) != hash_value(["b", x])
    img = torch.randint(0, 255, (3, 4, 4), dtype=torch.uint8)
    img2 = img.clone()
    img2[0, 0, 0] ^= 1
    assert hash_value(img) != hash_value(img2)


# -------------------------------------------------------------------------- privileged
def _pose(x, y, z) -> Tensor:
    return torch.tensor([x, y, z, 1.0, 0.0, 0.0, 0.0])


def _priv_td(tcp, obj, goal, grasped, chunks) -> TensorDict:
    return TensorDict(
        {
            "privileged": {
                "tcp_pose": tcp,
                "obj_pose": obj,
                "goal_pose": goal,
                "is_grasped": torch.tensor([grasped]),
            },
            "paths": TensorDict({"chunk": torch.stack(chunks)}, [len(chunks)]),
        },
        [],
    )


def _move(dx=0.0, dy=0.0, dz=0.0, grip=1.0, h=H) -> Tensor:
    c = torch.zeros(h, 4)
    c[:, 0], c[:, 1], c[:, 2], c[:, 3] = dx, dy, dz, grip
    return c


def test_privileged_pick_phases() -> None:
    ev = PrivilegedProgressEvaluator("PickCube-v1")
    cube, goal = _pose(0.0, 0.0, 0.02), _pose(0.0, 0.0, 0.2)
    # reach phase: down toward the cube beats up; closing on the cube (grasp) beats both
    tcp = _pose(0.0, 0.0, 0.10)
    down, up = _move(dz=-0.08), _move(dz=0.1)  # 8 steps x 8 mm = 6.4 cm down
    grasp = _move(dz=-0.1)  # 8 cm down: at the cube
    grasp[-1, 3] = -1.0
    p = ev(_priv_td(tcp, cube, goal, False, [down, up, grasp]))["paths", "progress"]
    assert p[2] > p[0] > p[1]
    # carry phase: holding the cube, lifting toward the goal with the gripper closed wins;
    # opening the gripper drops it
    tcp = _pose(0.0, 0.0, 0.02)
    lift = _move(dz=0.2, grip=-1.0)  # 16 cm up: cube within 2 cm of the goal -> success
    half = _move(dz=0.1, grip=-1.0)
    drop = _move(dz=0.2, grip=1.0)
    p = ev(_priv_td(tcp, cube, goal, True, [lift, half, drop]))["paths", "progress"]
    assert p[0] == 1.0 and 1.0 > p[1] > p[2]
    assert ev.family == "pick_place"


def test_privileged_stack_and_push() -> None:
    stack = PrivilegedProgressEvaluator("StackCube")
    cube_b = _pose(0.0, 0.1, 0.02)
    tcp = _pose(0.0, 0.0, 0.06)  # holding cube A 4 cm above the table
    cube_a = _pose(0.0, 0.0, 0.06)
    over = _move(dy=0.125, grip=-1.0)  # 10 cm sideways: A right above B
    release = over.clone()
    release[-1, 3] = 1.0
    p = stack(_priv_td(tcp, cube_a, cube_b, True, [over, release]))["paths", "progress"]
    assert p[1] == 1.0 and p[0] <= 0.9
    push = PrivilegedProgressEvaluator("PushCube")
    cube, goal = _pose(0.0, 0.0, 0.02), _pose(0.3, 0.0, 0.0)
    tcp = _pose(-0.03, 0.0, 0.02)  # behind the cube, low
    forward = _move(dx=0.3)  # pushes 24 cm along +x
    sideways = _move(dy=0.3)
    backward = _move(dx=-0.3)
    p = push(_priv_td(tcp, cube, goal, False, [forward, sideways, backward]))["paths", "progress"]
    assert p[0] == 1.0 and p[1] < 1.0 and p[2] < 1.0
    assert p[0] > p[1] and p[0] > p[2]


def test_privileged_joint_mode_uses_kinematics() -> None:
    ev = PrivilegedProgressEvaluator("PickCube", control_mode="pd_joint_pos")
    q = torch.tensor([0.0, 0.4, 0.0, -1.9, 0.0, 2.3, 0.8])
    tcp_pos = ev.kinematics.forward_kinematics(q)[0]
    chunk = torch.cat([q.expand(H, 7), torch.ones(H, 1)], -1)  # hold the pose, gripper open
    cube = torch.cat([tcp_pos, torch.tensor([1.0, 0.0, 0.0, 0.0])])
    p = ev(_priv_td(cube, cube, _pose(0, 0, 0.3), False, [chunk]))["paths", "progress"]
    # the TCP stays at the cube: reach = 1, nothing grasped: (1 + 0 + 0 + 0) / 4
    assert p.item() == pytest.approx(0.25, abs=1e-4)


def test_privileged_rejects_unknown_tasks() -> None:
    with pytest.raises(ValueError, match="no privileged scoring"):
        PrivilegedProgressEvaluator("PegInsertionSide")
    assert (
        PrivilegedProgressEvaluator("PegInsertionSide", family="pick_place").family == "pick_place"
    )


# --------------------------------------------------------------------------- VLM prompt
def test_prompt_contents() -> None:
    system = build_system_prompt("relative end-effector translation")
    for value, text in ANCHORS:
        assert f"{value:g} = {text}" in system
    for word in (
        "metres",
        "radians",
        "-1 = close",
        "1 = open",
        "not the size of the motion",
        "grasp",
    ):
        assert word in system
    assert '{"progress": <number between 0.0 and 1.0>}' in system
    user = build_user_prompt("pick up the cube.", "cube near goal", "tcp here", "step 1")
    fields = [
        "TASK INSTRUCTION: pick up the cube.",
        "SUCCESS CONDITION: cube near goal.",
        "CURRENT ROBOT STATE: tcp here.",
        "CANDIDATE TRAJECTORY: step 1.",
    ]
    positions = [user.index(f) for f in fields]
    assert positions == sorted(positions)
    assert user.endswith('Return only: {"progress": <number between 0.0 and 1.0>}.')
    assert "attached current observation images" in user
    traj = format_ee_delta_trajectory(
        torch.tensor([[0.5, 0.0, -1.0, 0.1, 0.0, 0.0, 1.0], [0.5, 0.2, 0.0, 0.0, 0.0, -1.0, -1.0]]),
        layout=("dx", "dy", "dz", "droll", "dpitch", "dyaw", "gripper"),
        translation_scale=0.1,
        rotation_scale=0.1,
    )
    assert "cumulative_translation = [+0.1000, +0.0200, -0.1000] m" in traj
    assert "final_gripper_state = -1 (close)" in traj
    assert "[+0.0500, +0.0000, -0.1000, +0.0100, +0.0000, +0.0000, +1]" in traj  # denormalised
    state = format_robot_state(torch.tensor([0.1, 0.2, 0.3, 1.0, 0.0, 0.0, 0.0]), 0.0)
    assert "[+0.1000, +0.2000, +0.3000] m" in state and "gripper closed" in state


@pytest.mark.parametrize(
    ("text", "expected"),
    [
        ('{"progress": 0.35}', 0.35),
        ('  {"progress": 1}\n', 1.0),
        ('{"progress": 1.4}', 1.0),
        ('{"progress": -0.2}', 0.0),
        ('{"progress": "0.5"}', None),
        ('{"progress": true}', None),
        ('{"progress": NaN}', None),
        ('{"progress": 0.5, "why": "close"}', None),
        ("The progress is about 0.5.", None),
        ('Answer: {"progress": 0.5}', None),
        ("", None),
        ("{", None),
    ],
)
def test_parse_progress(text: str, expected: float | None) -> None:
    assert parse_progress(text) == expected


# ------------------------------------------------------------- tiny random Qwen3-VL model
SPECIALS = [
    "<|endoftext|>",
    "<|im_start|>",
    "<|im_end|>",
    "<|vision_start|>",
    "<|vision_end|>",
    "<|image_pad|>",
    "<|video_pad|>",
]


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    transformers = pytest.importorskip("transformers")
    tokenizers = pytest.importorskip("tokenizers")
    from tokenizers import decoders, models, pre_tokenizers, trainers

    tok = tokenizers.Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    corpus = [
        build_system_prompt(),
        build_user_prompt("pick", "near", "state", "step"),
        '{"progress": 0.75}',
    ]
    trainer = trainers.BpeTrainer(
        vocab_size=600,
        special_tokens=SPECIALS,
        initial_alphabet=pre_tokenizers.ByteLevel.alphabet(),
    )
    tok.train_from_iterator(corpus * 5, trainer)
    fast = transformers.PreTrainedTokenizerFast(
        tokenizer_object=tok, eos_token="<|im_end|>", pad_token="<|endoftext|>"
    )
    ids = {t: fast.convert_tokens_to_ids(t) for t in SPECIALS}
    cfg = transformers.Qwen3VLConfig(
        text_config={
            "vocab_size": len(fast),
            "hidden_size": 64,
            "intermediate_size": 128,
            "num_hidden_layers": 2,
            "num_attention_heads": 4,
            "num_key_value_heads": 2,
            "head_dim": 16,
            "max_position_embeddings": 4096,
            "rope_scaling": {
                "rope_type": "default",
                "mrope_section": [2, 3, 3],
                "mrope_interleaved": True,
            },
            "eos_token_id": ids["<|im_end|>"],
            "pad_token_id": ids["<|endoftext|>"],
        },
        vision_config={
            "depth": 2,
            "hidden_size": 32,
            "intermediate_size": 64,
            "num_heads": 2,
            "out_hidden_size": 64,
            "patch_size": 16,
            "spatial_merge_size": 2,
            "temporal_patch_size": 2,
            "deepstack_visual_indexes": [0, 1],
            "num_position_embeddings": 64,
        },
        image_token_id=ids["<|image_pad|>"],
        video_token_id=ids["<|video_pad|>"],
        vision_start_token_id=ids["<|vision_start|>"],
        vision_end_token_id=ids["<|vision_end|>"],
    )
    torch.manual_seed(0)
    model = transformers.Qwen3VLForConditionalGeneration(cfg).eval()
    image_processor = transformers.Qwen2VLImageProcessorPil(
        patch_size=16, merge_size=2, temporal_patch_size=2, min_pixels=32 * 32, max_pixels=64 * 64
    )
    folder = tmp_path_factory.mktemp("tiny_qwen3vl")
    model.save_pretrained(folder)
    fast.save_pretrained(folder)
    image_processor.save_pretrained(folder)
    return folder, fast


def _vlm_td(n_states=1) -> TensorDict:
    g = torch.Generator().manual_seed(1)
    td = TensorDict(
        {
            "observation": {
                "image": torch.randint(
                    0, 255, (n_states, 3, 64, 64), dtype=torch.uint8, generator=g
                ),
                "wrist_image": torch.randint(
                    0, 255, (n_states, 3, 64, 64), dtype=torch.uint8, generator=g
                ),
                "state": torch.randn(n_states, 29, generator=g),
            },
            "paths": TensorDict(
                {"chunk": torch.rand(n_states, 2, H, 4, generator=g) * 2 - 1}, [n_states, 2]
            ),
        },
        [n_states],
    )
    td.set_non_tensor(
        "language_instruction", "pick up the red cube and move it to the goal position"
    )
    return td


@pytest.mark.slow
def test_vlm_evaluator_runs_tiny_model_from_local_folder(tiny_vlm) -> None:
    folder, _ = tiny_vlm
    ev = VLMProgressEvaluator.from_pretrained(folder, task="PickCube", batch_size=2)
    generate, new_tokens = ev.model.generate, []

    def recording_generate(**kwargs):
        out = generate(**kwargs)
        new_tokens.append(out.shape[1] - kwargs["input_ids"].shape[1])
        return out

    ev.model.generate = recording_generate
    td = ev(_vlm_td(2))
    assert td["paths", "progress"].shape == (2, 2)
    assert ev.num_errors == 0, ev.stats()
    assert len(new_tokens) == 2 and max(new_tokens) <= 32  # one batch per state, <= 32 tokens
    # a random model answers garbage: whatever it says, validity follows the parser
    answers = ev.last_answers
    assert len(answers) == 2
    expected_valid = [parse_progress(a) is not None for a in answers]
    assert td["paths", "progress_valid"][1].tolist() == expected_valid
    with pytest.raises(FileNotFoundError):
        VLMProgressEvaluator.from_pretrained(folder / "missing", task="PickCube")


class _ScriptedModel(torch.nn.Module):
    """Stand-in generator appending a fixed answer (the parse path, with the real tokenizer)."""

    def __init__(self, answer_ids: Tensor) -> None:
        super().__init__()
        self.dummy = torch.nn.Parameter(torch.zeros(1))
        self.answer_ids = answer_ids
        self.kwargs = None

    def generate(self, input_ids, **kwargs):
        self.kwargs = kwargs
        self.n_images = int(kwargs["image_grid_thw"].shape[0])
        return torch.cat([input_ids, self.answer_ids.expand(input_ids.shape[0], -1)], -1)


def test_vlm_prompts_batching_and_parsing(tiny_vlm) -> None:
    import transformers

    folder, fast = tiny_vlm
    answer = torch.tensor([fast('{"progress": 0.75}', add_special_tokens=False).input_ids])
    model = _ScriptedModel(answer)
    builder = QwenVLInputBuilder(
        transformers.AutoTokenizer.from_pretrained(folder, local_files_only=True),
        transformers.Qwen2VLImageProcessorPil.from_pretrained(folder, local_files_only=True),
    )
    ev = VLMProgressEvaluator(model, builder, task="PickCube", batch_size=8)
    td = _vlm_td(1)
    td.set(("privileged", "tcp_pose"), torch.tensor([[0.1, 0.0, 0.2, 0.0, 1.0, 0.0, 0.0]]))
    out = ev(td)
    assert out["paths", "progress"].tolist() == [[0.75, 0.75]]
    assert out["paths", "progress_valid"].all()
    assert model.kwargs["do_sample"] is False and model.kwargs["max_new_tokens"] == 32
    assert model.n_images == 2 * 2  # front + wrist for each of the 2 candidates, one batch
    prompts = ev.prompts(ev.gather(td))
    assert len(prompts) == 2 and prompts[0] != prompts[1]
    assert prompts[0].startswith("TASK INSTRUCTION: pick up the red cube")
    assert "within 0.025 m" in prompts[0]  # the registry's success condition
    assert "[+0.1000, +0.0000, +0.2000] m" in prompts[0]  # the privileged TCP pose
    assert "cumulative_translation" in prompts[0] and "final_gripper_state" in prompts[0]


# ----------------------------------------------------------------------------- ranking
def test_spearman_and_top1() -> None:
    scipy_stats = pytest.importorskip("scipy.stats")
    g = torch.Generator().manual_seed(0)
    for _ in range(10):
        x = torch.randint(0, 4, (7,), generator=g).double()  # with ties
        y = torch.randn(7, generator=g, dtype=torch.float64)
        assert spearman(x, y) == pytest.approx(
            scipy_stats.spearmanr(x.numpy(), y.numpy()).statistic
        )
    assert math.isnan(spearman(torch.ones(3), torch.arange(3.0)))
    scores = torch.tensor([[0.9, 0.1], [0.1, 0.9], [0.5, 0.5]])
    ref = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    assert top1_agreement(scores, ref) == pytest.approx(2 / 3)
    rep = rank_report(scores, ref, valid=torch.tensor([[True, True], [True, True], [True, False]]))
    assert rep["states"] == 2 and rep["top1_agreement"] == 0.5
    assert rep["spearman_mean"] == 0.0 and rep["reference_constant_fraction"] == 0.0


# ------------------------------------------------------------------ simulator (ManiSkill)
@pytest.mark.sim
def test_ground_truth_restores_and_executes() -> None:
    from mpcot_rl.envs import ManiSkillEnv
    from mpcot_rl.progress import GroundTruthProgressEvaluator

    env = ManiSkillEnv("PickCube", reward_mode="normalized_dense", terminate_on_success=False)
    gt = GroundTruthProgressEvaluator(env=env)
    try:
        env.set_seed(3)
        td = env.reset()
        state = td["privileged", "sim_state"].clone()
        g = torch.Generator().manual_seed(0)
        chunks = torch.rand(3, H, 4, generator=g) * 2 - 1
        # direct execution in the same env from the same state
        direct = []
        for m in range(3):
            cur = env.set_sim_state(state)
            for h in range(H):
                cur.set("action", chunks[m, h])
                cur = env.step(cur)["next"]
            direct.append(float(cur["reward"].clamp(0, 1)))
        batch = TensorDict(
            {"privileged": {"sim_state": state}, "paths": TensorDict({"chunk": chunks}, [3])}, []
        )
        p1 = gt(batch.clone())["paths", "progress"]
        p2 = gt(batch.clone())["paths", "progress"]
        assert torch.equal(p1, p2)  # restoring makes execution repeatable
        assert p1.tolist() == pytest.approx(direct, abs=1e-5)
        assert gt.num_errors == 0
        # a fresh env seeded like the recording one restores the state to the same outcome
        # (what `mpcot rank-evaluators` relies on)
        fresh = ManiSkillEnv("PickCube", reward_mode="normalized_dense", terminate_on_success=False)
        try:
            fresh.set_seed(3)
            fresh.reset()
            p3 = GroundTruthProgressEvaluator(env=fresh)(batch.clone())["paths", "progress"]
            assert p3.tolist() == pytest.approx(direct, abs=1e-5)
        finally:
            fresh.close()
        # a corrupt state is an invalid entry, not a crash
        bad = batch.clone()
        bad["privileged", "sim_state"] = torch.zeros(5)
        assert not gt(bad)["paths", "progress_valid"].any() and gt.num_errors == 1
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_rank_evaluators_command(tmp_path) -> None:
    from mpcot_rl.progress import ranking

    parser = argparse.ArgumentParser()
    ranking.add_arguments(parser)
    out = tmp_path / "report.json"
    args = parser.parse_args(["--states", "3", "--candidates", "3", "--output", str(out)])
    assert ranking.run(args) == 0
    report = json.loads(out.read_text())
    assert report["states"] == 3 and report["evaluator_errors"] == 0
    assert -1.0 <= report["spearman_pooled"] <= 1.0


def test_vlm_joint_mode_prompt_uses_forward_kinematics(tiny_vlm) -> None:
    import transformers

    from mpcot_rl.kinematics import ArmKinematics

    folder, fast = tiny_vlm
    builder = QwenVLInputBuilder(
        transformers.AutoTokenizer.from_pretrained(folder, local_files_only=True),
        transformers.Qwen2VLImageProcessorPil.from_pretrained(folder, local_files_only=True),
    )
    model = _ScriptedModel(
        torch.tensor([fast('{"progress": 0.2}', add_special_tokens=False).input_ids])
    )
    with pytest.raises(ValueError, match="kinematics"):
        VLMProgressEvaluator(model, builder, task="PickCube", control_mode="pd_joint_pos")
    kin = ArmKinematics(gripper_index=7)
    ev = VLMProgressEvaluator(
        model, builder, task="PickCube", control_mode="pd_joint_pos", kinematics=kin
    )
    td = _vlm_td(1)
    q = torch.tensor([0.0, 0.4, 0.0, -1.9, 0.0, 2.3, 0.8])
    chunk = torch.cat([q.expand(H, 7), -torch.ones(H, 1)], -1)
    td.set(("paths", "chunk"), torch.stack([chunk, chunk]).unsqueeze(0))
    td.set(("privileged", "tcp_poses"), torch.randn(1, 2, 7))  # two arms: both described
    prompt = ev.prompts(ev.gather(td))[0]
    pos = kin.forward_kinematics(q)[0].tolist()
    assert "arm 1: step 1: position [" + ", ".join(f"{v:+.4f}" for v in pos) + "] m" in prompt
    assert "gripper -1.00" in prompt
    assert "arm 1 end-effector position" in prompt and "arm 2 end-effector position" in prompt
    assert ev(td)["paths", "progress"].tolist() == [[pytest.approx(0.2)] * 2]


@pytest.mark.sim
@pytest.mark.slow
def test_rank_evaluators_through_the_cli(tmp_path, capsys) -> None:
    from mpcot_rl.cli import main

    out = tmp_path / "r.json"
    assert (
        main(["rank-evaluators", "--states", "2", "--candidates", "3", "--output", str(out)]) == 0
    )
    assert json.loads(out.read_text())["states"] == 2
    assert '"top1_agreement"' in capsys.readouterr().out


@pytest.mark.sim
def test_collect_states_mixes_reset_and_stepped_states() -> None:
    from mpcot_rl.envs import ManiSkillEnv
    from mpcot_rl.progress.ranking import collect_states

    env = ManiSkillEnv("PickCube", terminate_on_success=False)
    try:
        batch = collect_states(env, states=2, candidates=3, horizon=4, warmups=[0, 3])
        assert batch.batch_size == (2,)
        assert batch["paths", "chunk"].shape == (2, 3, 4, 4)
        assert batch["paths", "chunk"].abs().max() <= 1.0
        tcp = batch["privileged", "tcp_pose"]
        assert not torch.allclose(tcp[0], tcp[1])
    finally:
        env.close()
    with pytest.raises(ValueError, match="end-effector delta"):
        joint_env = ManiSkillEnv("PickCube", control_mode="pd_joint_pos")
        try:
            collect_states(joint_env, states=1, candidates=1, horizon=2)
        finally:
            joint_env.close()
