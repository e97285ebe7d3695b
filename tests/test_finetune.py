"""Online path RL: the path index as a categorical action, PPO with TorchRL, resumable runs."""

from __future__ import annotations

import csv
import json

import pytest
import torch

from mpcot_rl.finetune import (
    AGREEMENT_COLUMNS,
    ONLINE_RL_COLUMNS,
    FinetuneConfig,
    _parse_overrides,
    _select_chunk,
    build_actor_critic,
    finetune,
    make_finetune_env,
)
from mpcot_rl.policy import MPCoTPolicy
from tests.test_evaluation import tiny_checkpoint


def test_config_is_checked() -> None:
    with pytest.raises(ValueError, match=r"M >= 2.*got \(5, 1\)"):
        FinetuneConfig(budget=(5, 1))
    with pytest.raises(ValueError, match="train must be one of"):
        FinetuneConfig(train="head")
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        FinetuneConfig(frames=100, frames_per_batch=30)
    with pytest.raises(ValueError, match="must divide frames_per_batch"):
        FinetuneConfig(frames=60, frames_per_batch=30, minibatch=7)
    cfg = _parse_overrides(
        ["budget=3,2", "frames=64", "frames_per_batch=32", "minibatch=16", "lr=0.01"]
    )
    assert cfg.budget == (3, 2) and cfg.batches == 2 and cfg.lr == 0.01
    with pytest.raises(ValueError, match="key=value with key in"):
        _parse_overrides(["frame=3"])
    with pytest.raises(ValueError, match=r"lambda_chunk_anchor must be >= 0, got -0.5"):
        FinetuneConfig(lambda_chunk_anchor=-0.5)
    assert _parse_overrides(["lambda_chunk_anchor=2"]).lambda_chunk_anchor == 2.0


def test_cli_names_a_missing_checkpoint(tmp_path, capsys) -> None:
    from mpcot_rl.cli import main

    assert main(["finetune", str(tmp_path / "nope"), "frames=500", "--out", str(tmp_path)]) == 2
    assert "is not an exported checkpoint folder (no config.json)" in capsys.readouterr().out


def test_select_chunk_takes_the_sampled_branch() -> None:
    chunks = torch.arange(2 * 3 * 2 * 1, dtype=torch.float32).reshape(2, 3, 2, 1)  # [B, M, H, A]
    out = _select_chunk(torch.tensor([2, 0]), chunks)
    assert torch.equal(out, torch.stack([chunks[0, 2], chunks[1, 0]]))


def test_actor_samples_a_path_and_acts_with_its_chunk(tmp_path) -> None:
    from tensordict import TensorDict

    policy = MPCoTPolicy.from_pretrained(tiny_checkpoint(tmp_path / "p")).eval()
    actor, collector_policy, _ = build_actor_critic(policy, (3, 2))
    td = TensorDict(
        {"observation": {"state": torch.randn(5, 42)}, "language_instruction": "pick"},
        batch_size=[5],
    )
    out = collector_policy(td)
    index = out["paths", "index"]
    assert index.shape == (5,) and set(index.tolist()) <= {0, 1}
    assert out["paths", "logits"].shape == (5, 2) and out["paths", "chunk"].shape == (5, 2, 8, 4)
    assert torch.equal(out["action"], _select_chunk(index, out["paths", "chunk"]))
    dist = actor.get_dist(out)
    torch.testing.assert_close(dist.log_prob(index), out["paths", "index_log_prob"])
    tau = policy.reasoner.tau
    with policy.budget(3, 2):
        ref = policy(td.select("observation", "language_instruction").copy())
    torch.testing.assert_close(out["paths", "logits"], ref["paths", "logits"] / tau)


def test_chunk_anchor_holds_every_branch_and_reaches_only_the_refiner(tmp_path) -> None:
    import copy

    from tensordict import TensorDict

    from mpcot_rl.finetune import PathChoice, _anchor_terms

    policy = MPCoTPolicy.from_pretrained(tiny_checkpoint(tmp_path / "p")).eval()
    start = copy.deepcopy(policy)
    td = TensorDict(
        {"observation": {"state": torch.randn(6, 42)}, "language_instruction": "pick"},
        batch_size=[6],
    )
    now, ref = PathChoice(policy, (3, 2)), PathChoice(start, (3, 2))
    kl, chunk_l1 = _anchor_terms(td, now, ref)
    assert float(kl) == pytest.approx(0.0, abs=1e-6) and float(chunk_l1) == 0.0
    with torch.no_grad():  # a refiner that moved: the chunks move, by their mean |difference|
        policy.reasoner.refiner.out.weight.add_(
            0.5 * torch.randn_like(policy.reasoner.refiner.out.weight)
        )
    kl, chunk_l1 = _anchor_terms(td, now, ref)
    chunks = now(td.clone()).get(("paths", "chunk"))
    expected = (chunks - ref(td.clone()).get(("paths", "chunk"))).abs().mean()
    torch.testing.assert_close(chunk_l1, expected)
    assert float(chunk_l1) > 1e-3
    policy.zero_grad()
    chunk_l1.backward()
    assert policy.reasoner.refiner.out.weight.grad.abs().sum() > 0
    assert all(p.grad is None or not p.grad.any() for p in policy.reasoner.scorer.parameters())
    assert all(p.grad is None for p in start.parameters())


@pytest.mark.sim
def test_the_env_executes_a_whole_chunk_per_step() -> None:
    env = make_finetune_env("PickCube")
    try:
        td = env.reset()
        td["action"] = torch.zeros(8, 4)
        out = env.step(td)
        assert out["next", "step_count"].item() == 1
        assert out["next", "reward"].shape == (1,)
        # the inner env ran 8 steps: its elapsed-step counter moved by the chunk length
        assert int(env.base_env._env.unwrapped.elapsed_steps.reshape(-1)[0]) == 8
    finally:
        env.close()


@pytest.mark.sim
def test_group_returns_execute_every_path_from_the_decisions_state() -> None:
    """The executed chunk earns exactly its group entry (the state was restored), identical
    chunks earn identical returns, and the advantage is the entry minus the group mean."""
    from mpcot_rl.finetune import GROUP_RETURNS_KEY, group_advantage

    env = make_finetune_env("PickCube", group_paths=3, seed=0)
    try:
        td = env.reset()
        gen = torch.Generator().manual_seed(0)
        chunks = torch.rand(3, 8, 4, generator=gen) * 2 - 1
        td.set(("paths", "chunk"), chunks)
        td.set(("paths", "index"), torch.tensor(1))
        td.set("action", chunks[1])
        out = env.step(td)
        returns = out.get(GROUP_RETURNS_KEY)
        assert returns.shape == (3,) and len(set(returns.tolist())) == 3
        torch.testing.assert_close(returns[1:2], out["next", "reward"])
        torch.testing.assert_close(group_advantage(out), returns[1:2] - returns.mean())
        # the episode went on from where the executed chunk left it: 8 env steps, not 32
        assert int(env.base_env._env.unwrapped.elapsed_steps.reshape(-1)[0]) == 8
        nxt = out["next"].exclude("group_returns")
        same = chunks[[2, 2, 2]]
        nxt.set(("paths", "chunk"), same)
        nxt.set(("paths", "index"), torch.tensor(0))
        nxt.set("action", same[0])
        again = env.step(nxt).get(GROUP_RETURNS_KEY)
        assert torch.equal(again, again[:1].expand(3))
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_finetune_with_the_group_baseline_runs_end_to_end(tmp_path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "policy")
    cfg = FinetuneConfig(
        task="PickCube",
        budget=(3, 2),
        frames=16,
        frames_per_batch=16,
        minibatch=8,
        epochs=1,
        eval_every=0,
        val_episodes=1,
        test_episodes=1,
        agreement_episodes=0,
        advantage="group",
    )
    out = finetune(ckpt, tmp_path / "ft", cfg, show_progress=False)
    assert out["env_steps"] == 16 * 8
    with pytest.raises(ValueError, match="advantage must be one of"):
        FinetuneConfig(advantage="vtrace")


@pytest.mark.sim
@pytest.mark.slow
def test_finetune_trains_only_the_scorer_writes_rows_and_resumes(tmp_path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "policy")
    cfg = dict(
        task="PickCube",
        budget=(3, 2),
        frames_per_batch=32,
        minibatch=16,
        epochs=2,
        eval_every=0,
        val_episodes=1,
        test_episodes=1,
        agreement_episodes=1,
        lambda_anchor=0.1,
    )
    out = finetune(ckpt, tmp_path / "ft", FinetuneConfig(frames=32, **cfg), show_progress=False)
    assert out["env_steps"] == 32 * 8
    # the scorer checked against the ground truth: the start first, a fraction of the states
    first = out["agreement"][0]
    assert tuple(first) == AGREEMENT_COLUMNS and first["env_steps"] == 0 and first["states"] > 0
    assert 0.0 <= first["top1_agreement"] <= 1.0 and 0.0 < first["chance"] <= 1.0
    assert first["picked_progress"] <= first["best_progress"] + 1e-6
    assert out["agreement"][-1]["env_steps"] == 32 * 8  # and the fine-tuned policy
    assert [c["env_steps"] for c in out["curves"]] == [0, 32 * 8]  # the start's validation
    assert out["curves"][1]["path_entropy"] > 0 and out["curves"][0]["path_entropy"] == ""
    assert out["curves"][1]["val_successes"] != ""  # the last batch's validation, same row
    start = MPCoTPolicy.from_pretrained(ckpt).state_dict()
    state = torch.load(tmp_path / "ft" / "finetune_state.pt", weights_only=False)
    changed = {k for k, v in state["policy"].items() if not torch.equal(v, start[k])}
    assert changed and all(k.startswith("reasoner.scorer.") for k in changed), changed
    with open(tmp_path / "ft" / "online_rl_rows.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == ONLINE_RL_COLUMNS
    assert rows[0]["env_steps"] == "0" and rows[0]["K"] == "3" and rows[0]["M"] == "2"
    assert rows[-1]["env_steps"] == str(32 * 8)  # the last policy, after the batch
    # a second call with more frames resumes after the first batch
    out2 = finetune(ckpt, tmp_path / "ft", FinetuneConfig(frames=64, **cfg), show_progress=False)
    assert out2["env_steps"] == 64 * 8
    history = json.loads((tmp_path / "ft" / "history.json").read_text())
    assert [h["batch"] for h in history if "train_success" in h] == [1, 2]
    scalars = tmp_path / "ft" / "logs" / "finetune" / "scalars"
    for name in ("path_entropy", "kl_to_start", "env_steps_per_s", "train_success"):
        assert (scalars / f"{name}.csv").exists(), name


def test_online_report_merges_rows_by_task_seed_and_steps(tmp_path) -> None:
    from mpcot_rl.finetune import write_online_report

    def row(seed, steps, x):
        return {
            "task": "StackCube",
            "train_seed": seed,
            "env_steps": steps,
            "K": 5,
            "M": 4,
            "episodes": 100,
            "successes_once": x,
        }

    write_online_report([row(0, 0, 40), row(0, 800, 45)], tmp_path, command="c", commit="x")
    md = write_online_report([row(0, 800, 47), row(1, 0, 38)], tmp_path, command="d", commit="y")
    with open(tmp_path / "online_rl.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == ONLINE_RL_COLUMNS
    assert [(r["train_seed"], r["env_steps"], r["successes_once"]) for r in rows] == [
        ("0", "0", "40"),
        ("0", "800", "47"),  # replaced, not duplicated
        ("1", "0", "38"),
    ]
    text = md.read_text()
    assert "| StackCube | 0 | 800 | (5, 4) | 47/100 = 47 %" in text
    # each run keeps its own command line (the later one replaced seed 0's, added seed 1's)
    assert "- StackCube seed 0: `d` (commit `y`)" in text
    assert "- StackCube seed 1: `d` (commit `y`)" in text
    write_online_report([row(2, 0, 30)], tmp_path, command="e", commit="z")
    text = md.read_text()
    assert "- StackCube seed 1: `d` (commit `y`)" in text
    assert "- StackCube seed 2: `e` (commit `z`)" in text
    # the scorer's agreement merges by (task, seed, env_steps); a run's curves replace its own
    agree = dict.fromkeys(AGREEMENT_COLUMNS, 0.5) | {"task": "StackCube", "train_seed": 2}
    curve = {"task": "StackCube", "train_seed": 2, "train_success": 0.25, "path_entropy": 1.3}
    curve |= {"kl_to_start": 0.01, "val_successes": "", "val_episodes": ""}
    curves = [curve | {"env_steps": 0}, curve | {"env_steps": 400}]
    agreement = [agree | {"env_steps": 0, "states": 90}, agree | {"env_steps": 400}]
    write_online_report([], tmp_path, command="e", commit="z", agreement=agreement, curves=curves)
    md = write_online_report(
        [], tmp_path, command="e", commit="z", agreement=agreement[1:], curves=curves[1:]
    )
    with open(tmp_path / "online_rl_agreement.csv") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == AGREEMENT_COLUMNS
        assert [r["env_steps"] for r in reader] == ["0", "400"]
    with open(tmp_path / "online_rl_curves.csv") as f:
        assert [r["env_steps"] for r in csv.DictReader(f)] == ["400"]
    text = md.read_text()
    assert "| StackCube | 2 | 0 | (0.5, 0.5) | 0.5 | 90 | 0.500 | 0.500 |" in text
    assert "![training curves](online_rl_curves.png)" in text
    assert (tmp_path / "online_rl_curves.png").stat().st_size > 0


def test_online_report_pairs_each_policy_with_the_offline_checkpoint_on_the_same_seeds(
    tmp_path,
) -> None:
    from mpcot_rl.finetune import EPISODE_COLUMNS, write_online_report

    def eps(seed, steps, outcomes, first=10000):
        head = {"task": "PickCube", "train_seed": seed, "env_steps": steps}
        return [
            head | {"episode_seed": first + i, "success_once": x} for i, x in enumerate(outcomes)
        ]

    # seed 0: 10 episodes only the fine-tuned policy solved, none the reverse -> p = 2 / 2^10
    before = [0] * 10 + [1] * 5
    write_online_report([], tmp_path, command="c", commit="x", episodes=eps(0, 0, before))
    md = write_online_report([], tmp_path, command="c", commit="x", episodes=eps(0, 800, [1] * 15))
    text = md.read_text()
    assert "| PickCube | 0 | 800 | 5/15 | 15/15 | 0 / 10 | 0.00195 |" in text
    # a second run: 2 lost, 1 gained; the pooled row counts every (run, seed) pair once
    run1 = eps(1, 0, [1, 1, 0, 0]) + eps(1, 400, [0, 0, 1, 0]) + eps(1, 800, [0, 1, 1, 0])
    md = write_online_report([], tmp_path, command="c", commit="x", episodes=run1)
    text = md.read_text()
    assert "| PickCube | 1 | 400 | 2/4 | 1/4 | 2 / 1 | 1 |" in text
    assert "| PickCube | 2 | 7/19 | 17/19 | 1 / 11 | 0.00635 |" in text
    with open(tmp_path / "online_rl_episodes.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == EPISODE_COLUMNS and len(rows) == 15 + 15 + 12
    # a re-evaluated policy replaces its own rows, not the run's others
    md = write_online_report([], tmp_path, command="c", commit="x", episodes=eps(1, 800, [1] * 4))
    assert "| PickCube | 1 | 800 | 2/4 | 4/4 | 0 / 2 | 0.5 |" in md.read_text()
    assert "| PickCube | 1 | 400 | 2/4 | 1/4 | 2 / 1 | 1 |" in md.read_text()


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.skipif(
    __import__("importlib").util.find_spec("ray") is None,
    reason="Ray is not installed (pip install 'mpcot-rl[ray]'; scripts/setup.sh installs it)",
)
def test_finetune_collects_with_torchrls_ray_collector(tmp_path) -> None:
    import ray

    ckpt = tiny_checkpoint(tmp_path / "policy")
    cfg = FinetuneConfig(
        task="PickCube",
        budget=(3, 2),
        frames=64,
        frames_per_batch=32,
        minibatch=16,
        epochs=1,
        eval_every=0,
        val_episodes=1,
        test_episodes=1,
        agreement_episodes=0,
        workers=2,
        backend="ray",
    )
    try:
        out = finetune(ckpt, tmp_path / "ft", cfg, show_progress=False)
    finally:
        ray.shutdown()
    assert out["env_steps"] == 64 * 8
    history = json.loads((tmp_path / "ft" / "history.json").read_text())
    assert [h["batch"] for h in history if "train_success" in h] == [1, 2]
    start = MPCoTPolicy.from_pretrained(ckpt).state_dict()
    state = torch.load(tmp_path / "ft" / "finetune_state.pt", weights_only=False)
    assert any(not torch.equal(v, start[k]) for k, v in state["policy"].items())
    with pytest.raises(ValueError, match="backend must be one of"):
        FinetuneConfig(backend="slurm")
