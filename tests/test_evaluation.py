"""Evaluation, the (K, M) sweep, the quickstart, rollouts and the training benchmark.

Simulator tests use a tiny *untrained* state policy: what is checked is the machinery (seeds,
records, determinism, caching, reports), not success rates.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
from pathlib import Path

import pytest
import torch

from mpcot_rl import evaluation, sweep
from mpcot_rl.metrics import read_records_csv
from mpcot_rl.policy import ActionNormalizer, MPCoTPolicy, PolicyConfig


def tiny_checkpoint(root: Path, *, action_dim: int = 4, **task_record) -> Path:
    """A small untrained PickCube state checkpoint; ``task_record`` adds keys to its
    ``task.json`` (e.g. ``control_mode``, ``max_episode_steps``)."""
    torch.manual_seed(0)
    config = PolicyConfig(
        state_dim=42,
        dim=16,
        backbone_hidden=16,
        instruction_dim=8,
        horizon=8,
        action_dim=action_dim,
        head_hidden=16,
        head_blocks=1,
        inference_budget=(3, 2),
    )
    normalizer = ActionNormalizer(
        action_dim, loc=torch.zeros(action_dim), scale=torch.full((action_dim,), 0.5)
    )
    policy = MPCoTPolicy(config, normalizer=normalizer).eval()
    policy.save_pretrained(root)
    record = {"task": "PickCube", "obs_mode": "state", **task_record}
    (root / "task.json").write_text(json.dumps(record))
    return root


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "policy")


@pytest.mark.sim
def test_bench_eval_times_both_worker_counts_on_the_same_seeds(checkpoint: Path, capsys) -> None:
    from mpcot_rl import bench_eval

    rows = bench_eval.benchmark_workers(checkpoint, episodes=2, workers=(1, 2))
    assert [r["workers"] for r in rows] == [1, 2]
    assert rows[0]["speedup"] == pytest.approx(1.0)
    for r in rows:
        assert r["wall_s"] > 0 and r["episodes_per_min"] > 0
        assert r["same_outcomes"] is True  # seeded episodes do not depend on the worker count
    parser = argparse.ArgumentParser()
    bench_eval.add_arguments(parser)
    with pytest.raises(SystemExit):
        parser.parse_args([str(checkpoint), "--workers", "0,2"])
    assert "must list counts >= 1" in capsys.readouterr().err
    # ManiSkill's per-reset gc.collect() with and without the frozen heap: same outcomes
    rows = bench_eval.benchmark_workers(
        checkpoint, episodes=2, workers=(1,), gc_freeze=(False, True)
    )
    assert [r["gc_freeze"] for r in rows] == [False, True]
    assert all(r["same_outcomes"] for r in rows)
    assert "MPCOT_GC_FREEZE" not in os.environ  # restored after the runs


def test_seed_splits_are_disjoint() -> None:
    ev = evaluation.episode_seeds(100)
    val = evaluation.episode_seeds(100, split="validation")
    assert ev[0] == 10_000 and val[0] == 5_000
    assert not set(ev) & set(val)
    from mpcot_rl.collectors.demos import EVAL_SEED_START

    assert EVAL_SEED_START == evaluation.EVAL_SEED_START
    with pytest.raises(ValueError, match="unknown seed split"):
        evaluation.episode_seeds(3, split="test")
    with pytest.raises(ValueError, match="episodes"):
        evaluation.episode_seeds(0)


@pytest.mark.sim
def test_episode_seeds_transform_starts_each_episode_from_its_seed() -> None:
    from mpcot_rl.envs import ManiSkillEnv

    env = evaluation.make_eval_env("PickCube", [10_003, 10_004], max_episode_steps=4)
    ref = ManiSkillEnv("PickCube", max_episode_steps=4, reconfiguration_freq=1)
    try:
        for seed in (10_003, 10_004):
            td = env.reset()
            assert int(td["episode_seed"]) == seed
            ref.set_seed(seed)
            torch.testing.assert_close(
                td["observation", "state"], ref.reset()["observation", "state"]
            )
        assert int(env.reset()["episode_seed"]) == -1  # the list is used up
        td = env.rand_step(env.reset())
        assert int(td["next", "episode_seed"]) == -1
    finally:
        env.close()
        ref.close()


@pytest.mark.sim
@pytest.mark.slow
def test_evaluation_is_reproducible_and_writes_records(checkpoint: Path, tmp_path: Path) -> None:
    kwargs = dict(task="PickCube", episodes=3, workers=2, latency=False, show_progress=False)
    first = evaluation.evaluate_checkpoint(checkpoint, out_dir=tmp_path / "a", **kwargs)
    second = evaluation.evaluate_checkpoint(checkpoint, out_dir=tmp_path / "b", **kwargs)
    recs_a = read_records_csv(tmp_path / "a" / "episodes.csv")
    recs_b = read_records_csv(tmp_path / "b" / "episodes.csv")
    assert [r.seed for r in recs_a] == [10_000, 10_001, 10_002]
    assert recs_a == recs_b  # same seeds, same results on the CPU simulator
    assert all(r.steps == 100 for r in recs_a)  # the full PickCube evaluation horizon
    summary = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert summary["episodes"] == 3 and (summary["K"], summary["M"]) == (3, 2)
    assert first["success_once"] == second["success_once"]
    low, high = summary["success_once_ci"]
    assert 0.0 <= low <= summary["success_once"] <= high <= 1.0


def test_the_device_bridge_runs_the_policy_there_and_writes_back_on_the_callers_device() -> None:
    from tensordict import TensorDict

    from mpcot_rl.device import DeviceBridge, on_device

    config = PolicyConfig(state_dim=4, dim=8, backbone_hidden=8, horizon=2, action_dim=3)
    policy = MPCoTPolicy(config).eval()
    assert on_device(policy, "cpu") is policy  # nothing to bridge
    td = TensorDict({"observation": {"state": torch.randn(2, 4)}, "language_instruction": "x"}, [2])
    bridged = DeviceBridge(policy, torch.device("cpu"))
    out = bridged(td)
    assert out is td  # the caller's TensorDict carries the outputs (the chunk cache's home)
    expected = policy(td.copy())["vla_action", "chunk"]
    torch.testing.assert_close(td["vla_action", "chunk"], expected)
    assert bridged.out_keys == policy.out_keys


def test_the_language_ablation_queries_the_policy_with_the_given_instruction(
    checkpoint: Path,
) -> None:
    from tensordict import TensorDict

    from mpcot_rl.policy import InstructionOverride

    policy = evaluation.load_policy(checkpoint)
    td = TensorDict({"observation": {"state": torch.randn(1, 42)}}, [1])
    td.set_non_tensor("language_instruction", "pick up the red cube")
    other = td.copy()
    other.set_non_tensor("language_instruction", "stack the green cube")
    out = InstructionOverride(policy, "stack the green cube")(td.copy())
    torch.testing.assert_close(out["vla_action", "chunk"], policy(other)["vla_action", "chunk"])
    assert not torch.allclose(out["vla_action", "chunk"], policy(td.copy())["vla_action", "chunk"])
    assert out.get_non_tensor("language_instruction") == "pick up the red cube"  # the env's back
    summary = evaluation.evaluate_checkpoint(
        checkpoint,
        episodes=1,
        workers=1,
        latency=False,
        show_progress=False,
        instruction="stack the green cube",
    )
    assert summary["instruction"] == "stack the green cube"


@pytest.mark.sim
def test_a_multi_task_or_padded_checkpoint_is_evaluated_on_its_other_tasks(tmp_path: Path) -> None:
    from mpcot_rl.evaluation import _check_trained_task

    path = tmp_path / "p"
    path.mkdir()
    (path / "task.json").write_text(json.dumps({"task": "StackCube"}))
    # a 48-D StackCube checkpoint on PickCube (42-D): refused, unless it pads narrower states
    with pytest.raises(ValueError, match=r"trained on StackCube \(state dim 48\); PickCube gives"):
        _check_trained_task(path, 48, "PickCube", "state", 128)
    _check_trained_task(path, 48, "PickCube", "state", 128, state_pad=True)
    # a multi-task checkpoint's own tasks are never questioned
    record = {"task": "StackCube", "tasks": [{"task": "StackCube"}, {"task": "PickCube"}]}
    (path / "task.json").write_text(json.dumps(record))
    _check_trained_task(path, 48, "PickCube", "state", 128)
    # ... but a padded checkpoint's own task must give the width its demo set had: a PushCube
    # set rendered with the state-mode poses (35 entries) against the 25 an rgb env gives
    record["tasks"] = [
        {"task": "PickCube", "path": "c", "state_dim": 29},
        {"task": "PushCube", "path": "d", "state_dim": 35},
    ]
    (path / "task.json").write_text(json.dumps(record))
    _check_trained_task(path, 35, "PickCube", "rgb", 32, state_pad=True)
    with pytest.raises(ValueError, match=r"PushCube's demo set d with a 35-entry state, but a "):
        _check_trained_task(path, 35, "PushCube", "rgb", 32, state_pad=True)
    record["task"] = "PushCube"  # the trained task itself is held to its set's width too
    (path / "task.json").write_text(json.dumps(record))
    with pytest.raises(ValueError, match=r"PushCube's demo set d with a 35-entry state, but a "):
        _check_trained_task(path, 35, "PushCube", "rgb", 32, state_pad=True)


def test_evaluation_on_a_missing_gpu_is_a_clear_error(checkpoint: Path) -> None:
    if torch.cuda.is_available():  # a GPU machine runs the same evaluation there
        summary = evaluation.evaluate_checkpoint(
            checkpoint, episodes=1, workers=1, latency=False, show_progress=False, device="cuda"
        )
        assert summary["device"].startswith("cuda") and summary["episodes"] == 1
        return
    with pytest.raises(ValueError, match="no CUDA device is available here"):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, device="cuda")
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, device="tpu")


@pytest.mark.sim
@pytest.mark.slow
def test_sweep_produces_every_cell_and_skips_cached_ones(
    checkpoint: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    grid = [(0, 1), (1, 1), (3, 2)]
    kwargs = dict(grid=grid, episodes=2, workers=2, latency_iters=5, show_progress=False)
    results = sweep.sweep_checkpoint(checkpoint, tmp_path, **kwargs)
    assert [(r["K"], r["M"]) for r in results] == grid
    assert all(r["latency_ms"] > 0 for r in results)
    table = (tmp_path / "sweep.md").read_text()
    assert "| Multi-path Latent CoT | (3,2) | Soft |" in table
    assert (tmp_path / "success_vs_latency.png").stat().st_size > 5_000

    calls = []
    real = evaluation.evaluate_checkpoint
    monkeypatch.setattr(
        evaluation, "evaluate_checkpoint", lambda *a, **k: calls.append(k) or real(*a, **k)
    )
    again = sweep.sweep_checkpoint(checkpoint, tmp_path, **kwargs)
    assert calls == [] and all(r["cached"] for r in again)
    more = sweep.sweep_checkpoint(checkpoint, tmp_path, **{**kwargs, "grid": [*grid, (5, 4)]})
    assert len(calls) == 1 and calls[0]["budget"] == (5, 4)
    assert [r["cached"] for r in more] == [True, True, True, False]


def test_path_statistics_on_demo_states(checkpoint: Path, tmp_path: Path) -> None:
    from mpcot_rl.bench_train import synthetic_demo_set

    demos = synthetic_demo_set(tmp_path / "demos", episodes=3, length=20)
    policy = evaluation.load_policy(checkpoint)
    stats = evaluation.path_statistics(policy, demos, [(3, 1), (3, 4)], sequences=32)
    assert stats[(3, 1)]["path_consistency"] == 1.0  # one path is always the best one
    assert 0.0 <= stats[(3, 4)]["path_consistency"] <= 1.0
    assert -1.0 <= stats[(3, 4)]["path_similarity"] <= 1.0
    assert policy.decode_paths is False  # restored
    assert "input_sensitivity" not in stats[(3, 4)]  # only when asked for
    # the input sensitivity grows with the state noise
    small, large = (
        evaluation.path_statistics(
            policy, demos, [(0, 1), (3, 4)], sequences=32, sensitivity_sigma=sigma
        )
        for sigma in (1e-4, 0.5)
    )
    for budget in ((0, 1), (3, 4)):
        assert 0.0 <= small[budget]["input_sensitivity"] < large[budget]["input_sensitivity"]
        assert small[budget]["aggregate_l1"] == large[budget]["aggregate_l1"]  # the same states


@pytest.mark.sim
@pytest.mark.slow
def test_rollout_of_the_expert_succeeds_and_renders(tmp_path: Path) -> None:
    from mpcot_rl import rollout

    out = tmp_path / "strip.png"
    args = argparse.Namespace(
        task="PickCube",
        policy="expert",
        seed=10_000,
        max_steps=None,
        out=str(out),
        video=None,
        frames=4,
    )
    assert rollout.run(args) == 0
    import imageio.v2 as imageio

    strip = imageio.imread(out)
    assert strip.shape[1] == 4 * strip.shape[0]  # four square frames side by side
    assert strip.std() > 10  # not blank


@pytest.mark.sim
def test_rollout_of_a_checkpoint(checkpoint: Path) -> None:
    from mpcot_rl.rollout import rollout

    result = rollout("PickCube", str(checkpoint), seed=10_001, max_steps=12, render_size=64)
    assert result["steps"] == 12
    assert result["frames"].shape == (13, 64, 64, 3)


@pytest.mark.sim
@pytest.mark.slow
def test_quickstart_smoke(tmp_path: Path) -> None:
    from mpcot_rl import quickstart

    plan = quickstart.QuickstartPlan.default(smoke=True)
    summary = quickstart.run_quickstart(plan, tmp_path, smoke=True)
    rows = [(r["variant"], r["K"], r["M"]) for r in summary["results"]]
    assert rows[0] == ("Direct baseline (own checkpoint)", 0, 1)
    assert (tmp_path / "sweep.md").exists() and (tmp_path / "success_vs_latency.png").exists()
    assert json.loads((tmp_path / "quickstart.json").read_text())["smoke"] is True
    # a rerun resumes everything: demos, checkpoints and sweep cells
    again = quickstart.run_quickstart(plan, tmp_path, smoke=True)
    assert again["seconds"]["total"] < summary["seconds"]["total"]
    assert all(r.get("cached") for r in again["results"])


def test_bench_train_reports_both_variants(tmp_path: Path) -> None:
    from mpcot_rl.bench_train import benchmark, synthetic_demo_set

    demos = synthetic_demo_set(tmp_path, episodes=3, length=40)
    rows = benchmark(demos, warmup=1, iters=2, extra=["optim.batch_size=8"])
    assert [r["variant"] for r in rows] == ["direct", "mpcot"]
    assert rows[0]["time_ratio"] == 1.0 and rows[1]["samples_per_s"] > 0


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.skipif(
    importlib.util.find_spec("ray") is None,
    reason="Ray is not installed (optional: pip install 'mpcot-rl[ray]'); the Ray collector "
    "path of evaluation is not exercised",
)
def test_ray_collector_evaluation(checkpoint: Path) -> None:
    import functools

    import ray

    ray.init(num_cpus=2, include_dashboard=False)
    try:
        records, _ = evaluation.rollout_episodes(
            "PickCube",
            functools.partial(evaluation._checkpoint_actor, str(checkpoint), (3, 2), "soft"),
            evaluation.episode_seeds(2),
            workers=2,
            max_episode_steps=16,
            backend="ray",
            show_progress=False,
        )
    finally:
        ray.shutdown()
    assert [r.seed for r in records] == [10_000, 10_001]
    local, _ = evaluation.rollout_episodes(
        "PickCube",
        functools.partial(evaluation._checkpoint_actor, str(checkpoint), (3, 2), "soft"),
        evaluation.episode_seeds(2),
        workers=2,
        max_episode_steps=16,
        show_progress=False,
    )
    # the same episodes as with local processes: the backend changes where, not what
    assert [(r.seed, r.steps, r.success_once) for r in records] == [
        (r.seed, r.steps, r.success_once) for r in local
    ]


def test_receding_horizon_execution_requeries_the_policy_every_replan_interval(
    checkpoint: Path,
) -> None:
    from tensordict import TensorDict

    def queries(replan_interval):
        actor = evaluation._checkpoint_actor(
            str(checkpoint), (3, 2), None, "cpu", None, replan_interval
        )
        policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
        calls = []
        policy.register_forward_hook(lambda *_: calls.append(1))
        td = TensorDict(
            {"observation": {"state": torch.randn(42)}, "language_instruction": "pick the cube"},
            batch_size=[],
        )
        for t in range(6):  # six env steps of one episode, chunk length H = 8
            td["is_init"] = torch.tensor([t == 0])
            td = actor(td)
        return len(calls)

    assert [queries(r) for r in (None, 2, 1)] == [1, 3, 6]
    with pytest.raises(ValueError, match="replan_interval must be between 1 and the chunk"):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, replan_interval=9, latency=False)


def test_code_seed_redraws_the_inference_codes_of_the_evaluated_actor(checkpoint: Path) -> None:
    def codes(code_seed):
        actor = evaluation._checkpoint_actor(
            str(checkpoint), (3, 2), None, "cpu", None, None, code_seed
        )
        policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
        return policy.reasoner.code_seed, policy.reasoner.inference_codes(2)

    default_seed, default = codes(None)
    seed, other = codes(3)
    assert default_seed == 7 and seed == 3
    assert not torch.allclose(default, other)
    torch.testing.assert_close(codes(7)[1], default)  # seed 7 is the checkpoint's own bank
    with pytest.raises(ValueError, match=r"code_seed must be an integer or None, got 1\.5"):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, code_seed=1.5, latency=False)


def test_code_redraw_gives_fresh_reproducible_codes_at_every_query(checkpoint: Path) -> None:
    from tensordict import TensorDict

    def chunks(code_redraw):
        actor = evaluation._checkpoint_actor(
            str(checkpoint), (3, 2), None, "cpu", None, None, None, code_redraw
        )
        policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
        assert policy.reasoner.code_redraw is code_redraw
        td = TensorDict(
            {"observation": {"state": torch.randn(42, generator=torch.Generator().manual_seed(0))},
             "language_instruction": "pick the cube"},
            batch_size=[],
        )  # fmt: skip
        with torch.no_grad():
            return [policy(td.clone())["paths", "code"] for _ in range(3)]

    fixed, fresh, again = chunks(False), chunks(True), chunks(True)
    assert all(torch.equal(c, fixed[0]) for c in fixed)  # the bank: one set for the episode
    assert not torch.allclose(fresh[0], fresh[1]) and not torch.allclose(fresh[1], fresh[2])
    assert all(torch.equal(a, b) for a, b in zip(fresh, again, strict=True))  # seeded draws


def test_selection_reaches_the_worker_actor_and_bad_values_are_named(checkpoint: Path) -> None:
    actor = evaluation._checkpoint_actor(
        str(checkpoint), (3, 2), None, "cpu", None, 4, None, False, "coherent"
    )
    policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
    assert (policy.chunk_selection, policy.executed_steps) == ("coherent", 4)
    with pytest.raises(ValueError, match=r"selection must be one of .*coherent.*got 'smooth'"):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, selection="smooth", latency=False)
    with pytest.raises(ValueError, match=r"got 'smooth'"):
        evaluation.checkpoint_trajectories(checkpoint, (3, 2), [1], selection="smooth")
    parser = argparse.ArgumentParser()
    evaluation.add_arguments(parser)
    assert parser.parse_args(["ckpt", "--selection", "coherent"]).selection == "coherent"
    assert parser.parse_args(["ckpt"]).selection == "aggregate"


@pytest.mark.sim
def test_coherent_selection_evaluates_and_is_recorded(checkpoint: Path, tmp_path: Path) -> None:
    summary = evaluation.evaluate_checkpoint(
        checkpoint, episodes=2, workers=1, selection="coherent", latency=False, show_progress=False
    )
    assert summary["selection"] == "coherent" and summary["episodes"] == 2
    assert "chunk selection coherent" in evaluation.format_summary(summary)
    plain = evaluation.evaluate_checkpoint(
        checkpoint, episodes=1, workers=1, latency=False, show_progress=False
    )
    assert plain["selection"] == "aggregate"
    assert "chunk selection" not in evaluation.format_summary(plain)


@pytest.mark.sim
def test_int8_precision_runs_in_the_closed_loop_and_is_recorded(checkpoint: Path) -> None:
    actor = evaluation._checkpoint_actor(
        str(checkpoint), (3, 2), None, "cpu", None, None, None, False, "aggregate", "int8"
    )
    policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
    linears = [m for m in policy.modules() if type(m).__name__ == "Linear"]
    assert linears and all(type(m).__module__.startswith("torch.ao.nn.quantized") for m in linears)
    summary = evaluation.evaluate_checkpoint(
        checkpoint, episodes=1, workers=1, precision="int8", show_progress=False
    )
    assert summary["precision"] == "int8" and summary["latency_ms"] > 0
    assert "precision int8" in evaluation.format_summary(summary)
    with pytest.raises(
        ValueError, match=r"precision must be one of \['default', 'int8'\], got 'fp8'"
    ):
        evaluation.evaluate_checkpoint(checkpoint, episodes=1, precision="fp8", latency=False)
