"""The PegInsertionSide insertion expert (``scripts/peg_corrector.py``): its rotation sign on the
real controller, its two targets, and the latch of the actor that hands over to it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
from tensordict import TensorDict

from tests._scripts import load_script


def _corrector():
    return load_script("peg_corrector")


def _lined_up_state() -> torch.Tensor:
    """The peg held level on the hole's axis, its head ``STANDOFF`` in front of the mouth."""
    s = torch.zeros(43)
    s[21] = s[28] = s[38] = 1.0  # identity orientations
    s[32], s[33], s[42] = 0.1, 0.02, 0.023  # half length, half width, hole half width
    s[35:38] = torch.tensor([0.5, 0.0, 0.1])  # the hole's centre: mouth at x = 0.4
    s[25:28] = torch.tensor([0.29, 0.0, 0.1])  # peg centre: head at 0.39, 1 cm short
    s[18:21] = s[25:28]  # the TCP on the peg's centre
    return s


def test_the_rotation_sign_matches_the_real_controller() -> None:
    import gymnasium as gym
    import mani_skill.envs  # noqa: F401  (registers the tasks)
    from mani_skill.utils.geometry.rotation_conversions import (
        matrix_to_axis_angle,
        quaternion_to_matrix,
    )

    pc = _corrector()
    env = gym.make("PegInsertionSide-v1", obs_mode="state", control_mode="pd_ee_delta_pose")
    try:
        env.reset(seed=2)
        tcp = env.unwrapped.agent.tcp
        before = quaternion_to_matrix(tcp.pose.q[0])
        action = np.zeros(7, dtype=np.float32)
        action[5], action[6] = pc.ROT_SIGN * 0.5, 1.0  # meant: +z in the world
        for _ in range(3):
            env.step(action)
        turned = matrix_to_axis_angle(quaternion_to_matrix(tcp.pose.q[0]) @ before.T)
    finally:
        env.close()
    assert float(turned[2]) > 0.03 and float(turned[:2].abs().max()) < 0.01, turned


def test_the_expert_lines_up_first_and_pushes_once_lined_up() -> None:
    pc = _corrector()
    s = _lined_up_state()
    push = pc.insertion_action(s)
    assert push[0] > 0.09 and push[1:6].abs().max() < 1e-6 and push[6] == -1.0  # straight in
    off = s.clone()
    off[26] = off[19] = 0.005  # 5 mm off the axis in y: outside the tolerance
    line_up = pc.insertion_action(off)
    assert line_up[1] < -0.05 and abs(float(line_up[0])) < 0.01  # back onto the axis first
    tilted = s.clone()
    tilted[28:32] = torch.tensor([np.cos(0.05), 0.0, 0.0, np.sin(0.05)])  # 0.1 rad yaw
    tilted[21:25] = tilted[28:32]
    assert abs(float(pc.insertion_action(tilted)[5])) > 0.1  # turns before it pushes


class _Zero(torch.nn.Module):
    """The policy side of the hand-over: always the zero action."""

    def forward(self, td):
        td["action"] = torch.zeros(td.batch_size[0], 7)
        return td


def _stepper(actor: torch.nn.Module):
    """``step(state, init=False) -> action [7]``: one control step of ``actor`` at batch 1."""

    def step(state: torch.Tensor, init: bool = False) -> torch.Tensor:
        td = TensorDict(
            {"observation": {"state": state[None]}, "is_init": torch.tensor([[init]])},
            batch_size=[1],
        )
        return actor(td)["action"][0]

    return step


def test_the_retracting_expert_backs_out_of_a_jammed_entry_only() -> None:
    pc = _corrector()
    jammed = _lined_up_state()
    jammed[25] = jammed[18] = 0.302  # head 2 mm into the hole ...
    jammed[26] = jammed[19] = 0.0035  # ... 3.5 mm off the axis (lined up: within 2 mm)
    assert pc.insertion_action(jammed)[0] > 0.05  # the plain expert pushes on
    assert pc.insertion_action(jammed, retract=0.01)[0] < -0.05  # this one backs out
    deeper = jammed.clone()
    deeper[25] = deeper[18] = 0.33  # 3 cm in: the hole guides the peg, the push goes on
    assert pc.insertion_action(deeper, retract=0.01)[0] > 0.05
    aligned = _lined_up_state()
    aligned[25] = aligned[18] = 0.302  # 2 mm in and on the axis: pushed in either way
    assert pc.insertion_action(aligned, retract=0.01)[0] > 0.05


def test_the_actor_hands_over_once_and_stays_handed_over() -> None:
    pc = _corrector()

    step = _stepper(pc.InsertionExpertActor(_Zero()))
    far = _lined_up_state()
    far[25] = far[18] = 0.1  # the head 20 cm short of the mouth: the policy acts
    near = _lined_up_state()
    near[27] = near[20] = 0.1  # lifted (its half width is 0.02, so 8 cm up)
    far[27] = far[20] = 0.1

    assert step(far, init=True).abs().max() == 0
    assert step(near)[0] > 0.05  # handed over: the expert's push
    assert step(far)[0] > 0.05  # latched: still the expert
    assert step(far, init=True).abs().max() == 0  # a new episode: the policy again


def test_a_short_takeover_distance_leaves_the_alignment_to_the_policy() -> None:
    import pytest

    pc = _corrector()

    near = _lined_up_state()  # lifted, head 1 cm short of the mouth
    near[27] = near[20] = 0.1
    inside = near.clone()
    inside[25] = inside[18] = 0.31  # head 1 cm past the mouth
    assert pc.takes_over(near).item() and not pc.takes_over(near, distance=0.005).item()
    assert pc.takes_over(inside, distance=0.0).item()
    step = _stepper(pc.InsertionExpertActor(_Zero(), distance=0.005))

    assert step(near, init=True).abs().max() == 0  # 1 cm short: still the policy
    assert step(inside)[0] > 0.05  # in the mouth: the expert pushes
    with pytest.raises(SystemExit):
        pc.main(["ceiling", "some/ckpt", "--takeover", "-0.01"])
    with pytest.raises(ValueError, match=r"takeover distance must be in \[0, 0.5\] m, got 2.0"):
        pc.ceiling("some/ckpt", 3, distance=2.0)


def test_collect_refuses_seeds_outside_the_training_range(tmp_path: Path) -> None:
    import pytest

    pc = _corrector()
    with pytest.raises(ValueError, match=r"must stay in the training range \[0, 5000\)"):
        pc.collect("unused", 10, tmp_path / "set", seed_start=4995)
    segment = pc.expert_segment(torch.arange(20) >= 4, torch.arange(20) >= 2)
    assert segment is None  # a success before the expert acted is none of its doing


def test_the_report_pairs_each_round_with_the_one_before_per_training_seed(tmp_path: Path) -> None:
    import json

    pc = _corrector()
    outcomes = {
        ("l1_hole_noise0", 0): [1, 0, 0, 0],
        ("l1_hole_dagger", 0): [1, 1, 1, 0],
        ("l1_hole_dagger", 1): [0, 1, 0, 0],
        ("l1_hole_dagger2", 1): [1, 1, 1, 1],
    }
    for (name, seed), once in outcomes.items():
        cell = tmp_path / "cells" / f"{name}-s{seed}"
        cell.mkdir(parents=True)
        summary = {
            "episodes": 4,
            "episode_success_once": once,
            "episode_success_at_end": once,
            "max_episode_steps": 300,
        }
        (cell / "summary.json").write_text(json.dumps(summary))
        run = tmp_path / "runs" / f"design-{name}-s{seed}"
        (run / "policy_best").mkdir(parents=True)
        (run / "policy_best" / "eval.json").write_text(json.dumps({"step": 2000, "episodes": 30}))
        (run / "logs" / "scalars" / "eval").mkdir(parents=True)
        (run / "logs" / "scalars" / "eval" / "success_once.csv").write_text("1000,0.1\n2000,0.2\n")
    # a folder that only looks like a cell is not read
    (tmp_path / "cells" / "l1_hole_dagger-sx").mkdir()
    (tmp_path / "cells" / "l1_hole_dagger-sx" / "summary.json").write_text("{}")
    study = tmp_path / "study" / "direct-s1_K0_M1"
    study.mkdir(parents=True)
    (study / "summary.json").write_text(json.dumps({"episode_success_once": [0, 0, 0, 1]}))
    text = pc.report(tmp_path / "out", tmp_path / "runs", tmp_path / "cells", tmp_path / "study")
    assert "peg-study direct / `l1_hole_dagger`, training seed 1: 1 / 1, p = 1" in text
    assert "peg-study direct / `l1_hole_dagger2`, training seed 1: 0 / 3, p = 0.25" in text
    assert "| `l1_hole_dagger` | demos + expert segments | 0 | 1000:3 2000:6 | 2000 | 3/4" in text
    assert "`l1_hole_noise0` / `l1_hole_dagger`, training seed 0: 0 / 2, p = 0.5" in text
    assert "`l1_hole_dagger` / `l1_hole_dagger2`, training seed 1: 0 / 3, p = 0.25" in text
    assert "training seed 1: 0 / 2" not in text  # no noise0 cell on seed 1: no pair
    assert "`l1_hole_dagger` over 2 training seeds: 4/8" in text
    assert (tmp_path / "out" / "peg_dagger.csv").read_text().count("\n") == 5
    assert (tmp_path / "out" / "peg_dagger.png").stat().st_size > 0
