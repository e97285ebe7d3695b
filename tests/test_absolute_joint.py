"""The absolute-joint interface (issue 13): pd_joint_pos demos -> training -> evaluation.

A checkpoint remembers the control mode it was trained in (``task.json``), and evaluation runs
the env in that mode: an 8-D absolute joint policy must never be stepped in the task's default
delta-EE mode.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from mpcot_rl.evaluation import _checkpoint_control_mode
from mpcot_rl.features import feature_matrix, feature_names


def test_joint_feature_sets_add_the_seven_arm_joint_angles() -> None:
    for task_set, joint_set, state_dim in (
        ("pickcube_relative", "pickcube_joint", 42),
        ("stackcube_relative", "stackcube_joint", 48),
    ):
        names = feature_names(joint_set)
        assert names[: len(feature_names(task_set))] == feature_names(task_set)
        assert names[-7:] == [f"q{i}" for i in range(1, 8)]
        w = feature_matrix(joint_set, state_dim)
        state = torch.zeros(state_dim)
        state[:7] = torch.arange(1.0, 8.0)  # qpos of the 7 arm joints come first in the state
        torch.testing.assert_close((w @ state)[-7:], torch.arange(1.0, 8.0))


def test_the_recorded_control_mode_is_read_back(tmp_path: Path) -> None:
    assert _checkpoint_control_mode(tmp_path) is None  # nothing recorded: the task's default
    (tmp_path / "task.json").write_text(json.dumps({"task": "PickCube", "obs_mode": "state"}))
    assert _checkpoint_control_mode(tmp_path) is None  # a checkpoint from before the field
    (tmp_path / "task.json").write_text(
        json.dumps({"task": "PickCube", "obs_mode": "state", "control_mode": "pd_joint_pos"})
    )
    assert _checkpoint_control_mode(tmp_path) == "pd_joint_pos"


@pytest.mark.sim
@pytest.mark.slow
def test_a_joint_policy_trains_on_planner_actions_and_is_evaluated_in_joint_mode(
    tmp_path: Path,
) -> None:
    from mpcot_rl.collectors import generate_demos
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.policy import load_policy
    from mpcot_rl.training import load_config, train

    demos = tmp_path / "PickCube-pd_joint_pos"
    generate_demos("PickCube", 2, demos, control_mode="pd_joint_pos", workers=0, progress=False)
    cfg = load_config(
        [
            "experiment=tiny_cpu",
            "model=direct",
            f"data.path={demos}",
            "task.control_mode=pd_joint_pos",
            "task.action_interface=absolute_joint",
            "task.state_features=pickcube_joint",
            "policy.horizon=25",
            "data.val_fraction=0",
            "data.seq_len=1",
            "optim.steps=4",
            "optim.batch_size=4",
            "eval.episodes=0",
            f"out_dir={tmp_path / 'run'}",
        ]
    )
    result = train(cfg, show_progress=False)
    policy = load_policy(result.policy_path)
    assert (policy.config.action_dim, policy.config.horizon) == (8, 25)
    record = json.loads((result.policy_path / "task.json").read_text())
    assert record["control_mode"] == "pd_joint_pos"
    summary = evaluate_checkpoint(
        result.policy_path, episodes=1, workers=1, latency=False, show_progress=False
    )
    assert summary["control_mode"] == "pd_joint_pos"
    assert summary["episodes"] == 1 and 0.0 <= summary["success_once"] <= 1.0


def test_a_checkpoint_in_the_wrong_control_mode_is_a_clear_error(tmp_path: Path) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.policy import MPCoTPolicy, PolicyConfig

    policy = MPCoTPolicy(PolicyConfig(state_dim=42, dim=8, action_dim=4, backbone_hidden=8))
    policy.save_pretrained(tmp_path / "p")
    (tmp_path / "p" / "task.json").write_text(json.dumps({"task": "PickCube"}))
    with pytest.raises(ValueError, match=r"acts in 4-D, but control mode 'pd_joint_pos' takes 8-D"):
        evaluate_checkpoint(tmp_path / "p", episodes=1, control_mode="pd_joint_pos")
