"""The issue-9 diagnostic scripts: what they compute is checked on small inputs."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import torch
from tensordict import TensorDict

from tests.test_evaluation import tiny_checkpoint

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _script(name: str):
    spec = importlib.util.spec_from_file_location(f"{name}_script", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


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
