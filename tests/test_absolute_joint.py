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
from tensordict import TensorDict

from mpcot_rl.evaluation import _checkpoint_control_mode
from mpcot_rl.features import feature_matrix, feature_names
from mpcot_rl.policy import ActionNormalizer, MPCoTPolicy, PolicyConfig
from tests._scripts import load_script

ARM = (0, 1, 2, 3, 4, 5, 6)  # qpos 0:7 lead ManiSkill's Panda state vector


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


def _pair(head: str = "l1") -> tuple[MPCoTPolicy, MPCoTPolicy]:
    """The same weights without and with the joint reference (state 12-D, actions 8-D)."""
    kwargs = dict(state_dim=12, dim=16, backbone_hidden=16, horizon=3, action_dim=8, head=head)
    torch.manual_seed(0)
    norm = ActionNormalizer(8, loc=torch.linspace(-0.2, 0.2, 8), scale=torch.full((8,), 0.3))
    plain = MPCoTPolicy(PolicyConfig(**kwargs), normalizer=norm)
    residual = MPCoTPolicy(PolicyConfig(**kwargs, action_reference=ARM), normalizer=norm)
    residual.load_state_dict(plain.state_dict())
    return plain, residual


def _batch(seed: int = 1) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict(
        {
            "observation": {"state": torch.randn(5, 12, generator=g)},
            "language_instruction": "pick",
            "vla_action": {"chunk": torch.randn(5, 3, 8, generator=g)},
        },
        batch_size=[5],
    )


def test_a_joint_reference_adds_the_current_joints_to_every_chunk_step() -> None:
    plain, residual = _pair()
    batch = _batch()
    joints = batch["observation", "state"][:, :7]
    for policy in (plain, residual):
        policy.eval()
    with plain.decoding_paths(), residual.decoding_paths():
        a, b = plain(batch.copy()), residual(batch.copy())
    offset = torch.zeros(5, 8)
    offset[:, :7] = joints
    torch.testing.assert_close(b["vla_action", "chunk"], a["vla_action", "chunk"] + offset[:, None])
    torch.testing.assert_close(b["paths", "chunk"], a["paths", "chunk"] + offset[:, None, None])
    torch.testing.assert_close(b["vla_action", "reference"], offset)
    # the gripper (dim 7) has no reference; with state history the current half is read
    history = torch.cat([torch.zeros(5, 12), batch["observation", "state"]], -1)
    td = TensorDict({"observation": {"state_history": history}}, [5])
    torch.testing.assert_close(residual.action_reference(td), offset)


@pytest.mark.parametrize("head", ["l1", "flow"])
def test_the_loss_of_a_referenced_policy_is_the_loss_of_its_residual_targets(head: str) -> None:
    """BC, winner-takes-all and the flow target all see ``expert - reference``."""
    from mpcot_rl.losses import MPCoTLoss

    plain, residual = _pair(head)
    batch = _batch()
    offset = torch.zeros(5, 8)
    offset[:, :7] = batch["observation", "state"][:, :7]
    shifted = batch.copy()
    shifted["vla_action", "chunk"] = batch["vla_action", "chunk"] - offset[:, None]
    losses = []
    for policy, data in ((residual, batch), (plain, shifted)):
        policy.train()
        loss = MPCoTLoss(policy, lambda_rl=0.0, lambda_div=0.0, lambda_wta=0.5)
        torch.manual_seed(3)  # the same dropout, jitter and flow noise for both
        losses.append(loss(data.copy()))
    for key in ("loss_bc", "loss_wta", "loss_winner"):
        torch.testing.assert_close(losses[0][key], losses[1][key])


def test_reference_residuals_are_taken_against_the_chunks_first_state() -> None:
    from mpcot_rl.data import reference_residuals

    action = torch.tensor([[1.0, 9.0], [3.0, 9.0], [6.0, 9.0], [0.0, 9.0]])
    state = torch.tensor([[0.5], [2.0], [5.0], [0.0]])
    episode = torch.tensor([0, 0, 0, 1])
    out = reference_residuals(action, state, episode, [0], horizon=2)
    # h = 0: a_t - s_t; h = 1: a_{t+1} - s_t within an episode (never across 2 -> 3)
    torch.testing.assert_close(out[:, 0], torch.tensor([0.5, 1.0, 1.0, 0.0, 2.5, 4.0]))
    torch.testing.assert_close(out[:, 1], torch.full((6,), 9.0))  # the gripper is untouched


def test_a_bad_action_reference_is_refused_with_what_is_allowed() -> None:
    with pytest.raises(ValueError, match=r"state indices in \[0, 12\) or -1 .*got \(0, 12\)"):
        PolicyConfig(state_dim=12, action_dim=8, action_reference=(0, 12))
    with pytest.raises(ValueError, match="at most action_dim"):
        PolicyConfig(state_dim=12, action_dim=2, action_reference=(0, 1, 2))


@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("residual", [False, True], ids=["absolute", "residual"])
def test_a_joint_policy_trains_on_planner_actions_and_is_evaluated_in_joint_mode(
    tmp_path: Path, residual: bool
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
            *(["policy.action_reference=[0,1,2,3,4,5,6]"] if residual else []),
        ]
    )
    result = train(cfg, show_progress=False)
    policy = load_policy(result.policy_path)
    assert (policy.config.action_dim, policy.config.horizon) == (8, 25)
    assert policy.config.action_reference == (ARM if residual else ())
    # Panda's joint 4 works near -2 rad: the absolute normaliser is centred there; the residual
    # one was fit to targets minus the chunk's first joints (radians of motion, near 0)
    if residual:
        assert policy.normalizer.loc[:7].abs().max() < 0.5
    else:
        assert policy.normalizer.loc[3] < -1.0
    record = json.loads((result.policy_path / "task.json").read_text())
    assert record["control_mode"] == "pd_joint_pos"
    summary = evaluate_checkpoint(
        result.policy_path, episodes=1, workers=1, latency=False, show_progress=False
    )
    assert summary["control_mode"] == "pd_joint_pos"
    assert summary["episodes"] == 1 and 0.0 <= summary["success_once"] <= 1.0
    if not residual:
        # the diagnostics' rollouts run in the checkpoint's own mode too (8-D joint targets)
        from mpcot_rl.evaluation import checkpoint_trajectories

        records, kept = checkpoint_trajectories(result.policy_path, (0, 1), [7], workers=1)
        assert [r.seed for r in records] == [7] and kept[7]["action"].shape[-1] == 8
        assert kept[7].shape[0] == records[0].steps


def test_a_checkpoint_in_the_wrong_control_mode_is_a_clear_error(tmp_path: Path) -> None:
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.policy import MPCoTPolicy, PolicyConfig

    policy = MPCoTPolicy(PolicyConfig(state_dim=42, dim=8, action_dim=4, backbone_hidden=8))
    policy.save_pretrained(tmp_path / "p")
    (tmp_path / "p" / "task.json").write_text(json.dumps({"task": "PickCube"}))
    with pytest.raises(ValueError, match=r"acts in 4-D, but control mode 'pd_joint_pos' takes 8-D"):
        evaluate_checkpoint(tmp_path / "p", episodes=1, control_mode="pd_joint_pos")


@pytest.mark.sim
def test_a_bimanual_joint_policy_holds_both_arms_with_a_zero_residual() -> None:
    """TwoRobotStackCube in pd_joint_pos: 2 x (7 joints + gripper) absolute targets.

    With each arm's chunk predicted relative to its own joints (``action_reference`` with -1 on
    the grippers), a head that outputs zero residuals commands "stay where you are": after a
    chunk the arms have barely moved; the same weights without the reference command 0 rad on
    every joint and the arms swing away.
    """
    from mpcot_rl.envs import get_task, make_env

    spec = get_task("TwoRobotStackCube")
    env = make_env("TwoRobotStackCube", control_mode="pd_joint_pos", max_episode_steps=20)
    try:
        env.set_seed(0)
        td = env.reset()
        state = td["observation", "state"]
        agents = env.base_env._agents
        # ManiSkill flattens each agent's qpos (9) and qvel (9) in agent order: arm 2 at 18:25
        qpos = [a.robot.get_qpos()[0, :7] for a in agents]
        torch.testing.assert_close(state[0:7], qpos[0])
        torch.testing.assert_close(state[18:25], qpos[1])
        reference = (*range(7), -1, *range(18, 25), -1)
        moved = {}
        for name, ref in (("residual", reference), ("absolute", ())):
            config = PolicyConfig(
                state_dim=state.shape[-1],
                dim=16,
                backbone_hidden=16,
                horizon=8,
                action_dim=spec.action_dim(),
                action_reference=ref,
            )
            policy = MPCoTPolicy(config).eval()
            for p in policy.head.parameters():
                torch.nn.init.zeros_(p)  # every chunk step decodes to 0 (normalised = env units)
            actor = policy.as_chunked_actor()
            env.set_seed(0)
            traj = env.rollout(8, actor, auto_reset=True)
            start = torch.cat(
                [traj[0]["observation", "state"][i] for i in (slice(0, 7), slice(18, 25))]
            )
            end_td = traj[-1]["next", "observation", "state"]
            end = torch.cat([end_td[0:7], end_td[18:25]])
            moved[name] = (end - start).abs().max().item()
        assert moved["residual"] < 0.05, moved  # radians: held in place
        assert moved["absolute"] > 0.2, moved  # driven towards the 0-rad pose
    finally:
        env.close()


def test_the_study_script_gives_each_task_and_length_its_own_report(tmp_path: Path) -> None:
    # scripts/absolute_joint.py --task StackCube must not overwrite PickCube's report
    module = load_script("absolute_joint")
    names = {
        (task, steps): module.Plan(task, 100, quick=False, steps=steps).report_name
        for task in ("PickCube", "StackCube")
        for steps in (module.DEFAULT_STEPS, 8000)
    }
    assert names == {
        ("PickCube", module.DEFAULT_STEPS): "absolute_joint",
        ("PickCube", 8000): "absolute_joint_steps8000",
        ("StackCube", module.DEFAULT_STEPS): "absolute_joint_StackCube",
        ("StackCube", 8000): "absolute_joint_StackCube_steps8000",
    }
    stack = module.Plan("StackCube", 100, quick=False)
    assert stack.run_dir("delta_ee", 0).name == "StackCube-100-delta_ee-s0"
    # the joint-space feature interface reads its own set; the report keeps the rows of runs
    # that are not on this disk
    pick = module.Plan("PickCube", 100, quick=False, steps=8000)
    ik = pick.overrides("joint_res_ik_h8", 0)
    assert "task.state_features=pickcube_joint_ik" in ik
    assert "policy.action_reference=[0,1,2,3,4,5,6]" in ik
    assert "task.state_features=pickcube_joint" in pick.overrides("joint_res_h8", 0)
    # StackCube's offsets, with and without the joint angles beside them
    assert "task.state_features=stackcube_joint_ik" in stack.overrides("joint_res_ik_h8", 0)
    relik = stack.overrides("joint_res_relik_h8", 0)
    assert "task.state_features=stackcube_relative_ik" in relik
    assert "policy.action_reference=[0,1,2,3,4,5,6]" in relik
    both = stack.overrides("joint_res_relikyaw_h8", 0)
    assert "task.state_features=stackcube_relative_ik_yaw" in both
    assert feature_names("stackcube_relative_ik_yaw") == [
        *feature_names("stackcube_relative_ik"),
        "grasp_yaw",
    ]
    yaw = stack.overrides("joint_res_relyaw_h8", 0)
    assert "task.state_features=stackcube_relative_yaw" in yaw
    assert feature_names("stackcube_relative_yaw") == [
        *feature_names("stackcube_relative"),
        "grasp_yaw",
    ]
    assert feature_names("stackcube_relative_ik") == (
        feature_names("stackcube_relative") + feature_names("stackcube_joint_ik")[-14:]
    )
    pick.report_dir = tmp_path
    (tmp_path / "absolute_joint_steps8000.csv").write_text(
        ",".join(module.COLUMNS) + "\n"
        "PickCube,100,delta_ee,pd_ee_delta_pos,8,0,1000,49,100,98,96\n"
        "PickCube,100,joint_res_h8,pd_joint_pos,8,0,4500,43,100,81,57\n"
    )
    (tmp_path / "absolute_joint_steps8000.md").write_text(
        "| interface | control mode | H | train seed | a | b | c | d |\n"
        "|---|---|---|---|---|---|---|---|\n"
        "| delta_ee | pd_ee_delta_pos | 8 | 0 | 1000 (49/50) | 98/100 | 96/100 | - |\n"
        "| joint_res_h8 | pd_joint_pos | 8 | 0 | 4500 (43/50) | 81/100 | 57/100 | 19 / 2 |\n"
        "| delta_ee | 2 | 196/200 | 98-98 |\n"
    )
    rows, lines = module._committed(pick, [0, 1], {("delta_ee", 0)})
    assert [(r["interface"], r["train_seed"]) for r in rows] == [("joint_res_h8", "0")]
    assert [module._line_key(line) for line in lines] == [("joint_res_h8", 0)]


def test_paired_tests_reach_runs_that_are_no_longer_on_disk(tmp_path: Path, monkeypatch) -> None:
    # the report commits per-episode outcomes, so a later session's run is paired with them
    from mpcot_rl.metrics import EpisodeRecord, write_records_csv

    monkeypatch.setenv("MPCOT_JOINT_OUT", str(tmp_path / "out"))
    module = load_script("absolute_joint")
    pick = module.Plan("PickCube", 100, quick=False, steps=8000)
    pick.report_dir = tmp_path / "report"

    def evaluated(interface: str, solved: list[int]) -> None:
        best = pick.run_dir(interface, 0) / "policy_best"
        best.mkdir(parents=True)
        (best / "eval.json").write_text(json.dumps({"step": 500, "success_once": 0.5}))
        cell = pick.cell_dir(interface, 0)
        cell.mkdir(parents=True)
        records = [
            EpisodeRecord("PickCube", i, 10000 + i, bool(x), bool(x), 50, 0.0)
            for i, x in enumerate(solved)
        ]
        write_records_csv(cell / "episodes.csv", records)
        summary = {"episodes": len(solved), "success_once": sum(solved) / len(solved)}
        (cell / "summary.json").write_text(json.dumps(summary | {"success_at_end": 0.0}))

    evaluated("delta_ee", [1, 1, 1, 1])
    evaluated("joint_res_ik_h8", [1, 1, 0, 0])
    module.report(pick, [0])
    committed = (pick.report_dir / "absolute_joint_steps8000_episodes.csv").read_text()
    header = "interface,train_seed,episode_seed,success_once,success_at_end"
    assert committed.splitlines()[0] == header
    assert "joint_res_ik_h8,0,10002,0,0" in committed and len(committed.splitlines()) == 9
    # a new machine: only the new interface's evaluation is on disk
    import shutil

    shutil.rmtree(tmp_path / "out")
    evaluated("joint_res_ik_h4", [0, 1, 1, 1])
    text = module.report(pick, [0])
    assert "| joint_res_ik_h4 | pd_joint_pos | 4 | 0 | 500 (25/50) | 3/4" in text
    assert "| 1 / 0, p = 1 |" in text  # against the committed delta-EE episodes, same seeds
    assert "- joint_res_ik_h4 / joint_res_ik_h8 (only joint_res_ik_h4 / only" in text
    assert "solved): seed 0: 2 / 1, p = 1" in text
    # a run of another seed alone keeps every committed row
    module.report(pick, [3])
    kept = (pick.report_dir / "absolute_joint_steps8000.csv").read_text().splitlines()[1:]
    assert sorted(line.split(",")[2] for line in kept) == [
        "delta_ee",
        "joint_res_ik_h4",
        "joint_res_ik_h8",
    ]
