"""The issue-9 diagnostic scripts: what they compute is checked on small inputs."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from tests._scripts import load_script
from tests.test_evaluation import tiny_checkpoint

_script = load_script


def _observation() -> TensorDict:
    g = torch.Generator().manual_seed(3)
    return TensorDict(
        {
            "observation": {"state": torch.randn(1, 42, generator=g)},
            "language_instruction": "pick the cube",
        },
        batch_size=(1,),
    )


def _chunk(actor: torch.nn.Module, budget: tuple[int, int]) -> torch.Tensor:
    from mpcot_rl.policy import MPCoTPolicy

    policy = next(m for m in actor.modules() if isinstance(m, MPCoTPolicy))
    with torch.no_grad(), policy.budget(*budget):
        return policy(_observation())["vla_action", "chunk"]


def test_refine_scale_interpolates_between_the_bypass_and_the_trained_decoding(tmp_path) -> None:
    from mpcot_rl.evaluation import _checkpoint_actor

    module = _script("refine_scale")
    ckpt = str(tiny_checkpoint(tmp_path / "policy"))
    plain = _chunk(_checkpoint_actor(ckpt, (3, 2), None), (3, 2))
    bypass = _chunk(_checkpoint_actor(ckpt, (0, 1), None), (0, 1))
    assert not torch.allclose(plain, bypass)  # the refinement moves this policy's chunk
    # alpha = 0 decodes the context itself: the bypass, bit for bit; alpha = 1 is untouched
    assert torch.equal(_chunk(module.scaled_actor(ckpt, (3, 2), 0.0), (3, 2)), bypass)
    assert torch.equal(_chunk(module.scaled_actor(ckpt, (3, 2), 1.0), (3, 2)), plain)
    half = _chunk(module.scaled_actor(ckpt, (3, 2), 0.5), (3, 2))
    assert not torch.allclose(half, plain) and not torch.allclose(half, bypass)


def _trajectory(grasped: list[int], success: list[int], obj_goal: float) -> TensorDict:
    steps = len(grasped)
    state = torch.zeros(steps, 42)
    state[:, 18] = torch.tensor(grasped, dtype=torch.float32)
    state[:, 19:22] = torch.tensor([0.0, 0.0, 0.1])  # tcp
    state[:, 29:32] = torch.tensor([0.0, 0.0, 0.13])  # cube, 3 cm from the tcp
    state[:, 26:29] = state[:, 29:32] + torch.tensor([obj_goal, 0.0, 0.0])  # goal
    action = torch.zeros(steps, 4)
    action[:, 0] = 0.3
    return TensorDict(
        {
            "observation": {"state": state},
            "action": action,
            "next": {"success": torch.tensor(success, dtype=torch.bool)[:, None]},
        },
        batch_size=(steps,),
    )


def test_pick_failures_reads_the_phase_and_timing_of_an_episode() -> None:
    module = _script("pick_failures")
    row = module.episode_row(_trajectory([0, 0, 1, 1, 0, 1], [0, 0, 0, 0, 0, 1], 0.01))
    assert row["phase"] == "success" and row["first_grasp_step"] == 2
    assert row["success_step"] == 5 and row["grasp_losses"] == 1
    assert abs(row["reach_min_m"] - 0.03) < 1e-4 and abs(row["mean_action_norm"] - 0.3) < 1e-4
    assert abs(row["end_obj_goal_m"] - 0.01) < 1e-4
    assert module.episode_row(_trajectory([0] * 4, [0] * 4, 0.1))["phase"] == "never_grasped"
    assert module.episode_row(_trajectory([0, 1, 1, 0], [0] * 4, 0.1))["phase"] == "dropped"
    carried = module.episode_row(_trajectory([0, 1, 1, 1], [0] * 4, 0.04))
    assert carried["phase"] == "carried_not_placed" and carried["success_step"] == -1


def test_refine_scale_report_pairs_each_alpha_with_the_bypass_on_the_same_seeds() -> None:
    module = _script("refine_scale")

    def row(ckpt, alpha, outcomes):
        return {
            "checkpoint": f"runs/{ckpt}/policy_best",
            "K": "5",
            "M": "4",
            "alpha": str(alpha),
            "split": "validation",
            "episodes": str(len(outcomes)),
            "successes_once": str(outcomes.count("1")),
            "outcomes": outcomes,
        }

    rows = [row("a-s0", 0.0, "1100"), row("a-s0", 1.0, "0110"), row("a-s1", 0.0, "1111")]
    rows.append(row("a-s1", 1.0, "0000"))
    text = "\n".join(module.report_lines(rows, "cmd"))
    # pooled: 6/8 at alpha 0, 2/8 at alpha 1; 5 episodes only alpha 0 solved, 1 only alpha 1
    assert "| (5, 4) | 1 | validation | 2/4 | 0/4 | 2/8 (" in text
    assert "| 5 / 1, p = 0.219 |" in text
    assert "| (5, 4) | 0 | validation | 2/4 | 4/4 | 6/8 (" in text


def test_dagger_expert_solves_pickcube_from_a_reset_in_the_simulator() -> None:
    """The relabelling expert is a real controller: alone it picks and places the cube."""
    from mpcot_rl.envs import ManiSkillEnv

    module = _script("dagger_carry")
    env = ManiSkillEnv("PickCube", control_mode="pd_ee_delta_pos", terminate_on_success=False)
    try:
        for seed in (1000, 1001):
            env.set_seed(seed)
            td, solved, held = env.reset(), False, False
            for _ in range(100):
                held |= bool(td["observation", "state"][18] > 0.5)
                td.set("action", module.expert_action(td["observation", "state"]))
                nxt = env.step(td)["next"]
                if bool(nxt["success"]):
                    solved = True
                    break
                td = nxt
            assert held and solved, f"seed {seed}: grasped {held}, solved {solved}"
    finally:
        env.close()


def test_dagger_carry_relabels_a_rollout_into_a_demo_set_that_training_samples(tmp_path) -> None:
    from mpcot_rl.collectors.storage import load_demos, write_demo_set
    from mpcot_rl.data import DemoSequences

    module = _script("dagger_carry")
    steps = 60
    traj = _trajectory([0] * 10 + [1] * 30 + [0] * 20, [0] * steps, 0.05)
    traj["next", "reward"] = torch.rand(steps, 1)
    traj["episode_seed"] = torch.full((steps, 1), 1003)
    seg = module.carry_segment(traj["observation", "state"][:, 18] > 0.5, torch.zeros(steps).bool())
    assert seg == (10, 60)  # from the grasp to the end, the drop at 40 included
    rows = module.relabelled_steps(traj, *seg, episode=0, instruction="pick")
    state = traj["observation", "state"][10:]
    assert torch.equal(rows["action"], module.expert_action(state))
    assert (rows["action"][:30, 3] == -1).all() and torch.equal(rows["observation", "state"], state)
    assert torch.equal(rows["privileged", "obj_pose"], state[:, 29:36])
    assert (
        rows["privileged", "is_grasped"][:30].all()
        and not rows["privileged", "is_grasped"][30:].any()
    )
    assert int(rows["seed"][0]) == 1003 and rows["next", "done"].sum() == 1
    write_demo_set(tmp_path / "dagger", rows.exclude("language_instruction"), {"task": "PickCube"})
    storage, meta = load_demos(tmp_path / "dagger")
    assert meta["num_episodes"] == 1 and meta["num_steps"] == 50
    batch = DemoSequences(storage, seq_len=4, stride=8, horizon=8, batch_size=3).sample()
    assert batch["vla_action", "chunk"].shape == (3, 4, 8, 4)  # relabelled expert chunks
    assert not batch["action_is_pad"].any()  # each window lies inside the one segment
    assert module.carry_segment(torch.tensor([0, 1, 1]).bool(), torch.zeros(3).bool()) is None


def test_dagger_carry_expert_actor_takes_over_from_the_first_grasp_until_the_reset() -> None:
    module = _script("dagger_carry")

    class Constant(torch.nn.Module):
        def forward(self, td):
            td["action"] = torch.full((1, 4), 0.5)
            return td

    actor = module.CarryExpertActor(Constant())

    def act(grasped: float, init: bool) -> torch.Tensor:
        state = torch.zeros(1, 42)
        state[0, 18] = grasped
        td = TensorDict(
            {"observation": {"state": state}, "is_init": torch.tensor([[init]])}, batch_size=[1]
        )
        return actor(td)["action"][0]

    policy = torch.full((4,), 0.5)
    assert torch.equal(act(0.0, True), policy)
    assert act(1.0, False)[3] == -1  # held: the carry expert
    assert not torch.equal(act(0.0, False), policy)  # dropped: still the expert (re-grasp)
    assert torch.equal(act(0.0, True), policy)  # a new episode: the policy again


def test_dagger_carry_report_pools_the_cells_and_pairs_them_on_the_same_seeds(tmp_path) -> None:
    from mpcot_rl.metrics import EpisodeRecord, write_records_csv

    module = _script("dagger_carry")

    def cell(name: str, outcomes: str) -> None:
        records = [
            EpisodeRecord("PickCube", i, 10000 + i, x == "1", x == "1", 100)
            for i, x in enumerate(outcomes)
        ]
        write_records_csv(tmp_path / name / "episodes.csv", records)

    cell("mpcot-bypassbc_dagger-s0_K5_M4", "1110")
    cell("mpcot-bypassbc_dagger-s0_K0_M1", "1000")
    cell("mpcot-bypassbc_dagger-s1_K5_M4", "0111")
    cell("mpcot-bypassbc_dagger-s1_K0_M1", "0000")  # seed 1: 3 episodes only (5, 4) solved
    text = module.comparison_report((0, 1), "cmd", cells=tmp_path)
    assert "| MPCoT bypass-anchored + DAgger | (5, 4) | 3/4 | 3/4 | 6/8 |" in text
    assert "| MPCoT bypass-anchored + DAgger | (0, 1) | 1/4 | 0/4 | 1/8 |" in text
    assert "| direct | (0, 1) | -- | -- | -- | |" in text  # a missing cell stays visible
    # pooled pairs: 5 episodes only (5, 4) solved, none only (0, 1): p = 2 / 2**5
    assert (
        "| mpcot-bypassbc_dagger (5, 4) | mpcot-bypassbc_dagger (0, 1) | 6/8 | 1/8 | 5 / 0 | 0.0625"
        in text
    )
    # the figure draws a round only where every seed's cell exists, and nothing without cells
    assert module.plot_rounds((0, 1), tmp_path / "rounds.png", "abc", cells=tmp_path)
    assert (tmp_path / "rounds.png").stat().st_size > 0
    assert not module.plot_rounds((0, 1), tmp_path / "none.png", "abc", cells=tmp_path / "x")
    assert not (tmp_path / "none.png").exists()


def test_dagger_carry_refuses_rollout_seeds_outside_the_training_range(tmp_path, capsys) -> None:
    import pytest

    module = _script("dagger_carry")
    policy = tiny_checkpoint(tmp_path / "policy")
    argv = ["collect", str(policy), "--seed-start", "4990", "--seeds-per-run", "16"]
    with pytest.raises(SystemExit):
        module.main([*argv, "--out", str(tmp_path / "set")])
    err = capsys.readouterr().err
    assert "4990..5005" in err and "[0, 5000)" in err
    assert not (tmp_path / "set").exists()  # nothing rolled out, nothing written


def test_dagger_carry_control_refuses_a_data_path_that_is_not_a_demo_set(tmp_path, capsys) -> None:
    import pytest

    module = _script("dagger_carry")
    with pytest.raises(SystemExit):
        module.main(["control", "--data", str(tmp_path / "nothing")])
    err = capsys.readouterr().err
    assert f"{tmp_path / 'nothing'}' is not a demo set (no metadata.json)" in err
    with pytest.raises(ValueError, match="at least one DAgger set"):
        module.train_direct_control([], (0,), 100)


def test_path_oracle_runs_a_unit_and_pairs_it_with_the_checkpoints_own_cell(tmp_path) -> None:
    from mpcot_rl.metrics import EpisodeRecord, write_records_csv

    module = _script("path_oracle")
    run = tmp_path / "runs" / "design-bypassbc_dagger2-s0"
    ckpt = str(tiny_checkpoint(run / "policy_best"))
    assert module.cell_name(ckpt, (3, 2)) == "mpcot-bypassbc_dagger2-s0_K3_M2"
    seeds = [10000, 10001]
    rows = module.oracle_rows(ckpt, "PickCube", (3, 2), 1, seeds, workers=1, max_control_steps=2)
    assert [r["seed"] for r in rows] == seeds and set(rows[0]) == set(module.COLUMNS)
    assert 0.0 <= rows[0]["top1_agreement"] <= 1.0 and 0.0 < rows[0]["chance"] <= 1.0
    # the checkpoint's own cell on the same seeds: it solved the first, the oracle (made up
    # here) the second: one discordant pair each way
    cells = tmp_path / "cells"
    own = [EpisodeRecord("PickCube", i, s, i == 0, i == 0, 100) for i, s in enumerate(seeds)]
    write_records_csv(cells / "mpcot-bypassbc_dagger2-s0_K3_M2" / "episodes.csv", own)
    bypass = [EpisodeRecord("PickCube", i, s, True, True, 100) for i, s in enumerate(seeds)]
    write_records_csv(cells / "mpcot-bypassbc_dagger2-s0_K0_M1" / "episodes.csv", bypass)
    rows = [{**r, "success_once": int(r["seed"] == 10001)} for r in rows]
    text = module.report(rows, cells, "cmd", "abc")
    # oracle 1/2; soft 1/2 (1 / 1 discordant); the bypass solved both (1 / 0)
    unit = "| design-bypassbc_dagger2-s0 | (3, 2) | 1 | 1/2 | 1/2 | 1 / 1 | 1 | 2/2 | 1 / 0 | 1 |"
    assert unit in text
    assert "| (3, 2) | 1 | 1/2 | [0.09, 0.91] | 1/2 | 1 / 1 | 1 | 2/2 | 1 / 0 | 1 |" in text


def test_path_oracle_fits_only_the_scorer_to_lookahead_ground_truth_and_reports_it(
    tmp_path,
) -> None:
    import json

    from safetensors.torch import load_file

    from mpcot_rl.metrics import EpisodeRecord, write_records_csv

    module = _script("path_oracle")
    run = tmp_path / "runs" / "design-x-s0"
    ckpt = str(tiny_checkpoint(run / "policy_best"))
    out, stats = module.fit_scorer(ckpt, "PickCube", (3, 2), 2, 6, workers=1, max_control_steps=3)
    assert out == run / "policy_la2_M2_scorer" and stats["informative"] >= 10
    assert stats["collection_seeds"] == [20000, 20005]  # collection seeds, never 5000+ / 10000+
    before = load_file(Path(ckpt) / "model.safetensors")
    after = load_file(out / "model.safetensors")
    # only the scorer may change (the epoch of best held-out agreement is kept: 0 = unchanged)
    assert set(before) == set(after) and any("scorer" in k for k in before)
    assert all(torch.equal(before[k], after[k]) for k in before if "scorer" not in k)
    assert stats["val_agreement"] >= stats["val_agreement_before"]
    assert json.loads((out / "FIT.json").read_text())["lookahead"] == 2
    src = Path(ckpt) / "task.json"
    assert (out / "task.json").read_text() == src.read_text()  # the task it was trained in
    assert module.fit_scorer(ckpt, "PickCube", (3, 2), 2, 6)[1] == stats  # reused, not refitted
    # the report pairs the fitted checkpoint with the original's soft cell and bypass
    cells = tmp_path / "cells"
    for name, x in (("mpcot-x-s0_K3_M2", "01"), ("mpcot-x-s0_K0_M1", "11")):
        recs = [EpisodeRecord("PickCube", i, 10000 + i, c == "1", c == "1", 9)
                for i, c in enumerate(x)]  # fmt: skip
        write_records_csv(cells / name / "episodes.csv", recs)
    fit = {"val_agreement_before": 0.3, "val_agreement": 0.6, "val_chance": 0.5}
    rows = [
        {"checkpoint": ckpt, "K": 3, "M": 2, "lookahead": 2, "aggregation": "hard",
         "seed": 10000 + i, "success_once": 1, **fit}
        for i in range(2)
    ]  # fmt: skip
    text = module.fit_report(rows, cells, "cmd", "abc")
    assert "| (3, 2) | 2 | hard | 2/2 |" in text and "0.30 -> 0.60 (0.50)" in text
    assert "| 1/2 | 0 / 1 | 1 | 2/2 | 0 / 0 | 1 |" in text
    assert "Along the width" not in text  # one width: nothing to pair along M
    wider = [{**r, "M": 4, "success_once": int(r["seed"] == 10000)} for r in rows]
    text = module.fit_report(rows + wider, cells, "cmd", "abc")
    assert "| 2 | hard | (3, 2) -> (3, 4) | 2/2 | 1 / 0 | 1 | 1/2 |" in text


def test_study_scripts_name_cells_through_the_one_layout(tmp_path):
    """The LIBERO and suite scripts name cells with `metrics.cell_dir`: the names on disk of
    earlier runs (run, budget, then the instruction tag for the language ablation) still hold."""
    heldout = _script("libero_heldout").Plan(quick=True, task_id=0, seed=0)
    assert heldout.cell_dir("mpcot", 5, 4).name == "libero_object0-mpcot-s0_K5_M4"
    multitask = _script("libero_multitask").Plan(
        tasks=[0, 1], demos=5, held_out=5, steps=10, seed=0, quick=True
    )
    assert multitask.cell_dir("mpcot", 5, 4, "own").name == "libero_object0-1x2-mpcot-s0_K5_M4"
    assert multitask.cell_dir("direct", 0, 1, "wrong").name.endswith("direct-s0_K0_M1_wrong")
    suite = _script("maniskill_suite").Plan(suite="maniskill6", seeds=[0], episodes=5, quick=True)
    own = suite.cell_dir("mpcot", 1, "PickCube", 5, 8, "own")
    assert own.name == "maniskill6-rgb32-mpcot-s1_PickCube_K5_M8"
    wrong = suite.cell_dir("mpcot", 1, "PickCube", 5, 8, "wrong")
    assert wrong == own.with_name(own.name + "_wrong")
    # a longer recipe trains and evaluates under its own names, with its overrides
    longer = _script("maniskill_suite").Plan("maniskill6", [0], 5, True, steps=12000, ema=0.999)
    assert longer.policy_name("direct", 0) == "maniskill6-rgb32-steps12000-ema0.999-direct-s0"
    assert longer.recipe_overrides() == [
        "optim.steps=12000",
        "optim.decay_steps=12000",
        "optim.ema_decay=0.999",
    ]
    assert suite.recipe_overrides() == []
    # another suite: its own control mode, run names and report, beside the first suite's
    pos = _script("maniskill_suite").Plan("maniskill4_pos", [0], 5, False, steps=12000, ema=0.999)
    assert pos.control_mode == "pd_ee_delta_pos"
    assert pos.tasks == ["PickCube", "PushCube", "PullCube", "StackCube"]
    assert pos.policy_name("direct", 0) == "maniskill4_pos-rgb64-steps12000-ema0.999-direct-s0"
    assert pos.rgb_set("PushCube").name == "PushCube-pd_ee_delta_pos-rgb64"
    assert (pos.report_stem, suite.report_stem) == (
        "vision_language_suite_maniskill4_pos",
        "vision_language_suite",
    )
    assert pos.next_task("PushCube") == "PullCube"  # the pair that shares a scene


def test_maniskill_suite_refuses_unknown_stages_and_recipes(capsys):
    import pytest

    module = _script("maniskill_suite")
    for argv, message in (
        (["--stages", "data,plot"], "--stages must name some of data,train,eval, got 'data,plot'"),
        (["--variants", ","], "--variants must name some of direct,mpcot"),
        (["--steps", "0"], "--steps must be a positive number of training steps, got 0"),
        (["--ema", "1.0"], "--ema must be in [0, 1)"),
        (["--suite", "libero9"], "--suite must name one of maniskill4_pos,maniskill6"),
    ):
        with pytest.raises(SystemExit) as err:
            module.main(["--report-only", *argv])
        assert err.value.code == 2
        assert message in capsys.readouterr().err


def test_validated_selection_names_its_arms_or_refuses(capsys):
    import pytest

    module = _script("validated_selection")
    for bad in ("bogus", "mpcot,critic", ","):
        with pytest.raises(SystemExit) as err:
            module.main(["--report-only", "--arms", bad])
        assert err.value.code == 2
        assert "--arms must name some of direct, mpcot" in capsys.readouterr().err


def test_single_path_codes_pools_cells_and_zeroes_the_codes(tmp_path):
    from mpcot_rl.metrics import EpisodeRecord, cell_dir, write_records_csv
    from mpcot_rl.policy import load_policy

    module = _script("single_path_codes")
    assert module.cell_tag(Path("runs/design-branchbc-s2")) == "mpcot-branchbc-s2"
    assert module.cell_tag(Path("runs/mpcot-s0")) == "mpcot-s0"
    assert module.family("mpcot-branchbc-s2") == "mpcot-branchbc"
    # the zero-code copy decodes its one path from the context itself
    copy = module.zero_code_copy(tiny_checkpoint(tmp_path / "ckpt"))
    assert copy.name.endswith("_zerocode")
    assert load_policy(copy).reasoner.inference_codes(2).abs().max() == 0

    cells, runs = tmp_path / "cells", []
    outcomes = {  # (code or budget) -> successes over 10 episodes, per training seed
        "7": (2, 3),
        "1": (5, 6),
        "zero": (8, 9),
        "redraw": (4, 4),
        (0, 1): (9, 9),
        (5, 4): (7, 7),
        (5, 8): (8, 8),
    }
    for seed in (0, 1):
        run = tmp_path / "runs" / f"design-x-s{seed}"
        (run / "policy_best").mkdir(parents=True)
        runs.append(str(run))
        for key, wins in outcomes.items():
            if isinstance(key, tuple):
                cell = cell_dir(cells, f"mpcot-x-s{seed}", key)
            else:
                cell = module.code_cell(cells, f"mpcot-x-s{seed}", (5, 1), key)
            write_records_csv(
                cell / "episodes.csv",
                [
                    EpisodeRecord("PickCube", i, 10000 + i, i < wins[seed], False, 50, 0.0)
                    for i in range(10)
                ],
            )
    out = tmp_path / "report" / "codes"
    args = [*runs, "--cells", str(cells), "--code-seeds", "7,1", "--out", str(out)]
    assert module.main([*args, "--report-only", "--redraw"]) == 0
    md = (out.with_suffix(".md")).read_text()
    assert "| mpcot-x-s0 | 2 | 5 | 8 | 4 | 9 | 7 | 8 |" in md
    assert "| (5, 1) codes redrawn every chunk | 8/20" in md
    assert "(5, 1) code 7 vs redraw | 0 / 3, p = 0.25 |" in md
    assert module.code_cell(cells, "t", (5, 1), "redraw").name == "t_K5_M1_coderedraw"
    assert "| (5, 1) zero code | 17/20" in md and "| bypass (0, 1) | 18/20" in md
    assert "| (5, 1) code 7 | 5/20" in md
    assert "(5, 1) code 7 vs zero | 0 / 12, p = 0.000488 |" in md
    rows = (out.with_suffix(".csv")).read_text().splitlines()
    assert rows[0] == "checkpoint,K,M,code,episodes,successes_once" and len(rows) == 1 + 2 * 4
    import pytest

    with pytest.raises(SystemExit):
        module.main([*args, "--budget", "5,4", "--report-only"])


def test_validated_selection_width_plot_draws_the_direct_level(tmp_path):
    import json
    import types

    module = _script("validated_selection")
    cells = tmp_path / "cells"

    def cell_of(arm, k, m, seed):
        return cells / f"{arm}-s{seed}_K{k}_M{m}"

    for arm, k, m, rate in (("mpcot", 5, 1, 0.2), ("mpcot", 5, 8, 0.3), ("direct", 0, 1, 0.4)):
        cell_of(arm, k, m, 0).mkdir(parents=True)
        (cell_of(arm, k, m, 0) / "summary.json").write_text(json.dumps({"success_once": rate}))
    plan = types.SimpleNamespace(
        seeds=(0,), head="l1", cell_dir=cell_of, episodes=100, report_dir=tmp_path,
        setting=types.SimpleNamespace(name="PickCube-25"), suffix="_x",
    )  # fmt: skip
    assert module._plot_width(plan, "abc1234")
    assert (tmp_path / "validated_selection_x_width.png").stat().st_size > 0


def test_int8_closed_loop_report_pairs_the_two_precisions_per_seed(
    tmp_path: Path, monkeypatch
) -> None:
    from mpcot_rl.metrics import EpisodeRecord, read_rows_csv, write_records_csv

    mod = _script("int8_closed_loop")
    monkeypatch.setattr(mod, "CELLS", tmp_path / "cells")
    monkeypatch.setattr(mod, "OUT", tmp_path / "docs")
    monkeypatch.setattr(mod, "RUNS", {"mcl_balanced_60-s0": None, "mcl_balanced_60-s1": None})
    outcomes = {"default": [1, 1, 1, 0], "int8": [1, 0, 0, 0]}  # int8 loses two, gains none
    for run in mod.RUNS:
        for precision, wins in outcomes.items():
            records = [
                EpisodeRecord("PickCubeObstacle", i, 10000 + i, bool(w), False, 50, 0.0)
                for i, w in enumerate(wins)
            ]
            write_records_csv(mod.cell(run, precision) / "episodes.csv", records)
    md = mod.report()
    assert "| mcl_balanced_60-s0 | 3 / 4 | 1 / 4 | 2 / 0, p = 0.5 |" in md
    assert "| pooled | 6 / 8" in md and "2 / 8" in md and "4 / 0, p = 0.125 |" in md
    rows = read_rows_csv(tmp_path / "docs" / "int8_closed_loop.csv")
    assert [(r["train_seed"], r["precision"], r["successes_once"]) for r in rows] == [
        ("0", "fp32", "3"), ("0", "int8", "1"), ("1", "fp32", "3"), ("1", "int8", "1")
    ]  # fmt: skip
    assert (tmp_path / "docs" / "int8_closed_loop.md").read_text() == md
