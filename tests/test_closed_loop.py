"""Closed-loop path diagnostics: the oracle upper bound and the ground-truth-fitted scorer."""

from __future__ import annotations

import pytest
import torch

from mpcot_rl.path_diagnostics import (
    ClosedLoopResult,
    closed_loop_paths,
    fit_scorer_to_ground_truth,
)
from mpcot_rl.policy import MPCoTPolicy
from tests.test_evaluation import tiny_checkpoint


def test_execute_mode_is_checked(tmp_path) -> None:
    with pytest.raises(ValueError, match=r"execute must be one of .*'oracle'.*got 'best'"):
        closed_loop_paths(tmp_path, "PickCube", (3, 2), [5000], execute="best")


def test_merge_keeps_seed_order_and_concatenates_records() -> None:
    a = ClosedLoopResult(
        [{"seed": 3, "success_once": 1, "success_at_end": 0, "steps": 5}],
        {"top1_agreement": [1.0]},
        torch.zeros(1, 2, 4),
        torch.zeros(1, 2),
    )
    b = ClosedLoopResult(
        [{"seed": 1, "success_once": 0, "success_at_end": 0, "steps": 5}],
        {"top1_agreement": [0.0, 1.0]},
        torch.ones(2, 2, 4),
        torch.ones(2, 2),
    )
    m = ClosedLoopResult.merge([a, b])
    assert [e["seed"] for e in m.episodes] == [1, 3]
    assert m.z.shape == (3, 2, 4) and m.progress.shape == (3, 2)
    s = m.summary()
    assert s["successes_once"] == 1 and s["states"] == 3
    assert s["top1_agreement"] == pytest.approx(2 / 3)


@pytest.mark.sim
def test_oracle_executes_the_best_branch_and_records_paths(tmp_path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "policy")
    res = {
        mode: closed_loop_paths(
            ckpt, "PickCube", (3, 2), [5000], execute=mode, record=True, max_control_steps=3
        )
        for mode in ("aggregate", "oracle")
    }
    for r in res.values():
        assert r.z.shape == (3, 2, 16) and r.progress.shape == (3, 2)
        assert r.state_seeds.tolist() == [5000] * 3
        assert len(r.episodes) == 1 and r.episodes[0]["steps"] == 24
        s = r.summary()
        assert s["chance"] >= 0.5 - 1e-6 and s["best_progress"] >= s["mean_progress"]
    # the first state is the same in both modes; after it the oracle follows its best branch
    assert torch.allclose(res["aggregate"].progress[0], res["oracle"].progress[0])
    assert torch.allclose(res["aggregate"].z[0], res["oracle"].z[0])


def test_fit_scorer_learns_a_preference_the_paths_carry(tmp_path) -> None:
    ckpt = tiny_checkpoint(tmp_path / "policy")
    torch.manual_seed(0)
    n, m, d = 1500, 2, 16
    z = torch.randn(n, m, d)
    # the branch whose first latent coordinate is larger does better; a third of the states tie
    progress = (z[..., 0] > z[..., 0].flip(-1)).float()
    progress[: n // 3] = 0.5
    out = tmp_path / "fitted"
    stats = fit_scorer_to_ground_truth(ckpt, z, progress, out, epochs=200, lr=1e-2)
    assert stats["informative"] == n - n // 3
    assert stats["val_agreement"] > 0.85 > stats["val_chance"]
    fitted = MPCoTPolicy.from_pretrained(out)
    base = MPCoTPolicy.from_pretrained(ckpt)
    # only the scorer changed
    for (name, a), (_, b) in zip(
        fitted.state_dict().items(), base.state_dict().items(), strict=True
    ):
        same = torch.equal(a, b)
        assert same != name.startswith("reasoner.scorer."), name
    by_episode = fit_scorer_to_ground_truth(
        ckpt, z, progress, tmp_path / "g", groups=torch.arange(n) // 10, epochs=200, lr=1e-2
    )
    assert by_episode["val_agreement"] > 0.85
    with pytest.raises(ValueError, match="at least 2 groups"):
        fit_scorer_to_ground_truth(ckpt, z, progress, out, groups=torch.zeros(n))
    with pytest.raises(ValueError, match="only 0 states"):
        fit_scorer_to_ground_truth(ckpt, z, torch.zeros(n, m), out)


def _rows():
    from mpcot_rl.selection_study import _row
    from mpcot_rl.study import Setting

    st = Setting("StackCube", 25)
    rows = []
    for seed in (0, 1):
        for m in (1, 2, 4, 8):
            once = [1, 0, 1, 0]
            rows.append(
                _row(
                    st,
                    seed,
                    "checkpoint",
                    "standard",
                    5,
                    m,
                    "soft",
                    {"episodes": 4, "successes_once": 2, "successes_at_end": 1},
                    once,
                )
            )
        rows.append(
            _row(
                st,
                seed,
                "gt_fit",
                "standard",
                5,
                4,
                "soft",
                {"episodes": 4, "successes_once": 4, "successes_at_end": 4},
                [1, 1, 1, 1],
            )
        )
        for m in (2, 4, 8):
            s = {
                "episodes": 2,
                "successes_once": 2,
                "successes_at_end": 1,
                "states": 50,
                "top1_agreement": 0.4,
                "chance": 0.3,
            }
            rows.append(_row(st, seed, "oracle", "ground_truth_scored", 5, m, "oracle", s, [1, 1]))
        for m in (2, 4):  # the lookahead oracle: solves the first of its 2 seeds only
            s = {
                "episodes": 2,
                "successes_once": 1,
                "successes_at_end": 1,
                "states": 40,
                "top1_agreement": 0.5,
                "chance": 0.25,
            }
            protocol = "ground_truth_lookahead_3"
            rows.append(_row(st, seed, "oracle", protocol, 5, m, "oracle", s, [1, 0]))
    return rows


def test_selection_report_has_exact_columns_and_paired_tests(tmp_path) -> None:
    import csv

    from mpcot_rl.selection_study import CSV_COLUMNS, write_selection_report

    fits = {
        "StackCube-25/s0": {
            "informative": 120,
            "epoch": 7,
            "val_agreement_before": 0.3,
            "val_agreement": 0.5,
            "val_chance": 0.33,
        },
        "StackCube-25/s1": {"skipped": "only 3 states"},
    }
    md = write_selection_report(_rows(), tmp_path, command="mpcot study", commit="abc", fits=fits)
    with open(tmp_path / "path_selection.csv") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert tuple(reader.fieldnames) == CSV_COLUMNS
    assert len(rows) == 2 * (4 + 1 + 3 + 2)
    oracle = [r for r in rows if r["protocol"] == "ground_truth_scored"]
    assert all(r["top1_agreement"] == "0.4" and r["states"] == "50" for r in oracle)
    ahead = [r for r in rows if r["protocol"] == "ground_truth_lookahead_3"]
    assert all(r["top1_agreement"] == "0.5" and r["states"] == "40" for r in ahead)
    assert all(r["top1_agreement"] == "" for r in rows if r["protocol"] == "standard")
    text = md.read_text()
    # gt_fit solves the 4 episodes per seed the checkpoint failed half of: 4 discordant pairs
    assert (
        "checkpoint vs fitted scorer at (5, 4) soft: 4/8 vs 8/8; only the first solved 0, "
        "only the second 4, McNemar p = 0.125" in text
    )
    assert "checkpoint vs oracle at (5, 4), first 2 evaluation seeds: 2/4 vs 4/4" in text
    assert (
        "checkpoint vs 3-chunk lookahead oracle at (5, 2), first 2 evaluation seeds: 2/4 vs 2/4"
        in text
    )
    assert "| oracle | ground_truth_lookahead_3 | 5 | 4 | oracle | 2 |" in text
    assert "0.500 (0.250), 80 states" in text
    assert "at (5, 4) hard: not run" in text
    assert "not fitted: only 3 states" in text and "| 0.300 | 0.500 | 0.330 |" in text


@pytest.mark.sim
@pytest.mark.parametrize("history", [False, True])
def test_lookahead_value_is_the_policys_own_future(tmp_path, history) -> None:
    """The branch value over L chunks (the branch chunk, then the policy's aggregate) must be
    what the real episode gets when the policy's own aggregate is the branch: the reward after
    L chunks of the deployed policy, state history included."""
    from torchrl.envs.utils import step_mdp

    from mpcot_rl.envs import ManiSkillEnv
    from mpcot_rl.evaluation import load_policy, make_eval_env
    from mpcot_rl.path_diagnostics import _branch_value
    from mpcot_rl.progress import GroundTruthProgressEvaluator

    ckpt = tiny_checkpoint(tmp_path / "policy")
    if history:  # the same tiny architecture reading [f_t; f_t - f_{t-1}]
        import dataclasses

        from mpcot_rl.policy import ActionNormalizer, PolicyConfig

        base = MPCoTPolicy.from_pretrained(ckpt)
        torch.manual_seed(0)
        config = PolicyConfig(**{**dataclasses.asdict(base.config), "state_history": True})
        norm = ActionNormalizer(4, loc=torch.zeros(4), scale=torch.full((4,), 0.5))
        MPCoTPolicy(config, normalizer=norm).eval().save_pretrained(ckpt)
    policy = load_policy(ckpt, budget=(3, 2))
    policy.decode_paths = True
    env = make_eval_env("PickCube", [5000], state_history=history)
    gt_env = ManiSkillEnv(
        "PickCube",
        reward_mode="normalized_dense",
        terminate_on_success=False,
        reconfiguration_freq=1,
        privileged=False,
    )
    gt = GroundTruthProgressEvaluator(env=gt_env)
    try:
        td = env.reset()
        gt_env.set_seed(5000)
        gt_env.reset()
        values, rewards = [], []
        with torch.no_grad():
            for _ in range(4):
                sim = env.base_env.get_sim_state()
                out = policy(td.clone().unsqueeze(0))
                agg, branch = out["vla_action", "chunk"][0], out["paths", "chunk"][0, 0]
                assert _branch_value(gt_env, policy, sim, td, branch, 1) == pytest.approx(
                    gt.execute(sim, branch)[0], abs=1e-6
                )
                values.append(_branch_value(gt_env, policy, sim, td, agg, 2))
                for h in range(agg.shape[0]):
                    td.set("action", agg[h])
                    td = env.step(td)
                    reward = float(td["next", "reward"])
                    td = step_mdp(td)
                rewards.append(reward)
    finally:
        env.close()
        gt.close()
    # value at control step t (2 chunks ahead) = the real reward after chunk t + 1
    assert values[:3] == pytest.approx(rewards[1:], abs=1e-3)
    with pytest.raises(ValueError, match="lookahead must be a positive int"):
        closed_loop_paths(ckpt, "PickCube", (3, 2), [5000], lookahead=0)


@pytest.mark.sim
def test_oracle_runs_in_the_control_mode_and_episode_length_task_json_records(tmp_path) -> None:
    # pd_ee_delta_pose: 6-D pose delta + gripper (PickCube's default mode has 4-D actions)
    ckpt = tiny_checkpoint(
        tmp_path / "policy", action_dim=7, control_mode="pd_ee_delta_pose", max_episode_steps=16
    )
    res = closed_loop_paths(ckpt, "PickCube", (3, 2), [5000], execute="oracle", record=True)
    # two whole chunks of 7-D actions: the recorded mode and length, not PickCube's defaults
    assert res.episodes[0]["steps"] == 16
    assert res.progress.shape == (2, 2)
