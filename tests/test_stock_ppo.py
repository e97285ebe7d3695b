"""Issue 12: a PPO built only from stock TorchRL parts runs on ``ManiSkillEnv`` unchanged.

The script under test is ``examples/ppo_stock_torchrl.py`` (``examples/`` is not a package, so it
is imported by path). One short training run (3 batches of 1000 PickCube frames) is shared by the
checks below.
"""

from __future__ import annotations

import csv
import math
from pathlib import Path

import pytest
import torch

from tests._scripts import load_script

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "ppo_stock_torchrl.py"
TASK = "PickCube"
FRAMES = 3000
FRAMES_PER_BATCH = 1000


def _load_example():
    return load_script(EXAMPLE, "ppo_stock_torchrl")


@pytest.fixture(scope="module")
def example():
    return _load_example()


@pytest.fixture(scope="module")
def run(example):
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    modules: dict = {}
    try:
        rows = example.train_ppo(TASK, FRAMES, FRAMES_PER_BATCH, seed=0, modules=modules)
    finally:
        torch.set_num_threads(threads)
    return rows, modules


def test_frames_must_be_whole_batches(example) -> None:
    with pytest.raises(ValueError, match="multiple of frames_per_batch"):
        example.train_ppo(TASK, 2500, 1000)
    with pytest.raises(ValueError, match="must divide frames_per_batch"):
        example.train_ppo(TASK, 2000, 1000, minibatch_size=300)


@pytest.mark.sim
def test_collects_exactly_the_requested_frames(run) -> None:
    rows, _ = run
    assert len(rows) == FRAMES // FRAMES_PER_BATCH
    assert [r["batch_frames"] for r in rows] == [FRAMES_PER_BATCH] * len(rows)
    assert [r["frames"] for r in rows] == [FRAMES_PER_BATCH * (i + 1) for i in range(len(rows))]


@pytest.mark.sim
def test_losses_finite_and_actor_trained(run) -> None:
    rows, modules = run
    for r in rows:
        for key in ("loss_objective", "loss_critic", "loss_entropy", "reward_mean"):
            assert math.isfinite(r[key]), (r["batch"], key, r[key])
    actor = modules["actor"]
    init = modules["actor_init"]
    params = dict(actor.named_parameters())
    assert params and set(params) == set(init)
    unchanged = [k for k, p in params.items() if torch.equal(p.detach(), init[k])]
    assert not unchanged, f"actor parameters not updated by PPO: {unchanged}"
    assert all(torch.isfinite(p).all() for p in params.values())


@pytest.mark.sim
def test_step_counts_match_the_env_horizon(run) -> None:
    rows, modules = run
    horizon = modules["max_episode_steps"]
    from mpcot_rl.envs import get_task

    assert horizon == get_task(TASK).eval_horizon
    lengths = [n for r in rows for n in r["episode_lengths"]]
    truncated = [t for r in rows for t in r["episode_truncated"]]
    assert lengths, "no episode ended in 3000 frames with a 100-step horizon"
    for r in rows:
        assert 1 <= r["step_count_max"] <= horizon
    assert all(1 <= n <= horizon for n in lengths)
    # the env truncates exactly at its horizon, and StepCounter agrees
    assert all(n == horizon for n, t in zip(lengths, truncated, strict=True) if t)
    # StepCounter restarts at every reset: the ended episodes plus the unfinished one (shorter
    # than the horizon) account for every collected frame
    assert FRAMES - (horizon - 1) <= sum(lengths) <= FRAMES


@pytest.mark.sim
def test_episode_rewards_finite(run, example, tmp_path) -> None:
    rows, _ = run
    for r in rows:
        assert len(r["episode_returns"]) == r["episodes"]
        assert all(math.isfinite(x) and x >= 0.0 for x in r["episode_returns"])  # dense >= 0
        if r["episodes"]:
            assert math.isfinite(r["episode_reward"])
        else:
            assert math.isnan(r["episode_reward"])
    out = tmp_path / "ppo.csv"
    example.write_csv(rows, out)
    with out.open() as f:
        read = list(csv.DictReader(f))
    assert len(read) == len(rows)
    assert tuple(read[0]) == example.CSV_FIELDS
    assert int(read[-1]["frames"]) == FRAMES
