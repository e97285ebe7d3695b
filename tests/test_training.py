"""The training recipe: config errors, data errors, learning, exact resume, NaN stop, DDP.

The demonstration sets here are synthetic (no simulator): PickCube-shaped states and actions where
the expert action is a fixed function of the state, so behaviour cloning has something to learn,
plus the privileged keys the progress evaluator reads.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file
from tensordict import TensorDict

from mpcot_rl import training

STATE_DIM, ACTION_DIM = 42, 4


def make_synthetic_demos(root: Path, *, episodes: int = 6, length: int = 40) -> Path:
    from mpcot_rl.bench_train import synthetic_demo_set

    return synthetic_demo_set(root, episodes=episodes, length=length, learnable=True)


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_synthetic_demos(tmp_path_factory.mktemp("demos") / "pick")


def tiny_overrides(demos: Path, out: Path, *extra: str) -> list[str]:
    return [
        "experiment=tiny_cpu",
        f"data.path={demos}",
        f"out_dir={out}",
        "policy.dim=32",
        "policy.backbone_hidden=32",
        "policy.head_hidden=32",
        "policy.instruction_dim=8",
        "optim.batch_size=8",
        "optim.steps=24",
        "optim.decay_steps=24",
        "logger.log_every=4",
        "checkpoint.every=4",
        "eval.episodes=0",
        *extra,
    ]


def _weights(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_file(run_dir / "policy" / "model.safetensors")


# ------------------------------------------------------------------------------ config
def test_config_defaults_follow_table_one() -> None:
    cfg = training.load_config([])
    assert list(cfg.model.train_budget) == [3, 2]
    assert list(cfg.model.inference_budget) == [5, 4]
    assert cfg.reasoner.tau == 0.7
    assert cfg.ablation.lambda_div == 0.05 and cfg.ablation.lambda_rl == 1.0
    assert (cfg.ablation.beta_act, cfg.ablation.beta_prog, cfg.ablation.beta_end) == (1, 1, 1)
    assert cfg.optim.lr == 5e-4 and cfg.optim.lr_final == 5e-5 and cfg.optim.batch_size == 64
    assert cfg.loss.gamma_div is None  # -> d / 4


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["optim.no_such_key=1"], "no_such_key"),
        (["model=no_such_model"], "no_such_model"),
        (["task=no_such_task"], "no_such_task"),
    ],
)
def test_bad_config_is_a_clear_error(overrides: list[str], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        training.load_config(overrides)


def test_every_ablation_and_task_config_composes() -> None:
    folder = training.config_dir()
    for group in ("ablation", "task", "model"):
        for file in sorted((folder / group).glob("*.yaml")):
            cfg = training.load_config([f"{group}={file.stem}"])
            assert cfg[group].name, file
            if group == "task":  # task configs mirror the env registry
                from mpcot_rl.envs import get_task

                spec = get_task(cfg.task.name)
                assert cfg.task.control_mode == spec.default_control_mode, file


# ------------------------------------------------------------------------------ data
def test_missing_or_wrong_dataset(tmp_path: Path) -> None:
    cfg = training.load_config(tiny_overrides(tmp_path / "nothing", tmp_path / "run"))
    with pytest.raises(FileNotFoundError):
        training.train(cfg, show_progress=False)
    not_demos = tmp_path / "not_demos"
    not_demos.mkdir()
    (not_demos / "metadata.json").write_text('{"format": "something-else"}')
    cfg = training.load_config(tiny_overrides(not_demos, tmp_path / "run"))
    with pytest.raises(ValueError):
        training.train(cfg, show_progress=False)


def test_sequences_hold_expert_chunks_of_the_same_episode(demos: Path) -> None:
    from mpcot_rl.collectors.storage import load_demos

    storage, meta = load_demos(demos)
    seqs = training.DemoSequences(
        storage, seq_len=3, stride=8, horizon=8, batch_size=16, instruction=meta["instruction"]
    )
    batch = seqs.sample()
    assert batch.batch_size == torch.Size([16, 3])
    assert batch["vla_action", "chunk"].shape == (16, 3, 8, ACTION_DIM)
    # control steps are `stride` env steps apart inside one episode
    ep, frame = batch["episode"], batch["frame"]
    assert bool((ep == ep[:, :1]).all())
    assert bool(((frame[:, 1:] - frame[:, :-1]) == 8).all())
    # the chunk at a control step is the next H expert actions unless the episode ends
    data = storage[:]
    for b in range(4):
        e, f = int(ep[b, 0]), int(frame[b, 0])
        actions = data["action"][(data["episode"] == e)]
        n = min(8, actions.shape[0] - f)
        torch.testing.assert_close(batch["vla_action", "chunk"][b, 0, :n], actions[f : f + n])
        assert bool(batch["action_is_pad"][b, 0, n:].all())
        assert not bool(batch["action_is_pad"][b, 0, :n].any())
    assert batch["language_instruction"] == meta["instruction"]
    with pytest.raises(ValueError, match="longest episode has 40"):
        training.DemoSequences(storage, seq_len=20, stride=8, horizon=8, batch_size=4)


def test_split_episodes() -> None:
    train_ids, val_ids = training.split_episodes(10, 0.2, seed=0)
    assert len(val_ids) == 2 and len(train_ids) == 8
    assert sorted(train_ids + val_ids) == list(range(10))
    assert training.split_episodes(10, 0.2, seed=0) == (train_ids, val_ids)
    with pytest.raises(ValueError, match="val_fraction"):
        training.split_episodes(10, 1.5, seed=0)


# ------------------------------------------------------------------------------ learning
@pytest.mark.parametrize("model", ["direct", "mpcot"])
def test_training_lowers_the_loss_and_exports_a_policy(
    demos: Path, tmp_path: Path, model: str
) -> None:
    cfg = training.load_config(
        tiny_overrides(
            demos,
            tmp_path / model,
            f"model={model}",
            "optim.steps=60",
            "optim.decay_steps=60",
            "optim.lr=3e-3",
        )
    )
    result = training.train(cfg, show_progress=False)
    assert result.steps == 60
    log = (tmp_path / model / "logs" / "scalars" / "loss_bc.csv").read_text().splitlines()
    values = [float(line.split(",")[1]) for line in log if line.strip()]
    assert values[-1] < 0.8 * values[0], values
    from mpcot_rl.policy import MPCoTPolicy

    policy = MPCoTPolicy.from_pretrained(result.policy_path)
    assert (policy.reasoner.depth, policy.reasoner.width) == tuple(cfg.model.inference_budget)
    for name in ("loss_rl", "loss_div", "path_entropy", "lr", "val/loss_bc"):
        assert (tmp_path / model / "logs" / "scalars" / f"{name}.csv").exists(), name


def test_resume_gives_the_same_weights(demos: Path, tmp_path: Path) -> None:
    straight = training.load_config(tiny_overrides(demos, tmp_path / "straight"))
    training.train(straight, show_progress=False)

    # interrupted after 10 steps: the last checkpoint is at step 8, steps 9-10 are lost
    broken = training.load_config(tiny_overrides(demos, tmp_path / "broken"))
    partial = training.train(broken, stop_after=10, show_progress=False)
    assert partial.steps == 10
    assert not (tmp_path / "broken" / "policy").exists()
    payload = training.load_checkpoint(tmp_path / "broken" / training.CHECKPOINT_NAME)
    assert payload["step"] == 8
    resumed = training.train(broken, show_progress=False)
    assert resumed.steps == 24

    a, b = _weights(tmp_path / "straight"), _weights(tmp_path / "broken")
    assert a.keys() == b.keys()
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


def test_checkpoint_of_another_architecture_is_refused(demos: Path, tmp_path: Path) -> None:
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", "optim.steps=4"))
    training.train(cfg, show_progress=False)
    wider = training.load_config(
        tiny_overrides(demos, tmp_path / "run", "optim.steps=8", "policy.dim=48")
    )
    with pytest.raises(ValueError, match=r"another architecture.*dim"):
        training.train(wider, show_progress=False)
    (tmp_path / "junk").mkdir()
    torch.save({"weights": 1}, tmp_path / "junk" / training.CHECKPOINT_NAME)
    with pytest.raises(ValueError, match="not an mpcot-rl training checkpoint"):
        training.load_checkpoint(tmp_path / "junk" / training.CHECKPOINT_NAME)


class _NaNAfter(torch.nn.Module):
    """Wraps a loss module and makes its BC term NaN from the ``n``-th call on."""

    def __init__(self, loss: torch.nn.Module, n: int) -> None:
        super().__init__()
        self.loss, self.n, self.calls = loss, n, 0

    def forward(self, batch: TensorDict) -> TensorDict:
        self.calls += 1
        out = self.loss(batch)
        if self.calls >= self.n:
            out["loss_bc"] = out["loss_bc"] * float("nan")
        return out


def test_nan_loss_stops_and_keeps_the_last_good_checkpoint(
    demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    build = training.build_loss
    # validation passes also call the loss; they run every 4 steps (logger.log_every)
    monkeypatch.setattr(training, "build_loss", lambda cfg, p: _NaNAfter(build(cfg, p), 12))
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", "checkpoint.every=4"))
    with pytest.raises(training.TrainingDiverged, match="loss became nan") as err:
        training.train(cfg, show_progress=False)
    assert "last good checkpoint" in str(err.value)
    kept = training.load_checkpoint(tmp_path / "run" / training.CHECKPOINT_NAME)
    assert 0 < kept["step"] < 24
    assert all(torch.isfinite(v).all() for v in kept["model"].values() if v.is_floating_point())
    assert not (tmp_path / "run" / "policy").exists()


@pytest.mark.slow
def test_killed_process_resumes_to_the_same_weights(demos: Path, tmp_path: Path) -> None:
    """A real SIGKILL of `mpcot train`, then the same command again."""
    cmd = [sys.executable, "-m", "mpcot_rl.cli", "train", "--no-progress"]
    args = tiny_overrides(demos, tmp_path / "killed", "optim.steps=400", "checkpoint.every=20")
    ckpt = tmp_path / "killed" / training.CHECKPOINT_NAME
    proc = subprocess.Popen([*cmd, *args], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        for _ in range(1200):
            if ckpt.exists() and training.load_checkpoint(ckpt)["step"] >= 40:
                break
            if proc.poll() is not None:
                break
            import time

            time.sleep(0.05)
    finally:
        proc.kill()
        proc.wait()
    assert ckpt.exists() and not (tmp_path / "killed" / "policy").exists(), "killed too late"
    subprocess.run([*cmd, *args], check=True, stdout=subprocess.DEVNULL)
    straight = tiny_overrides(
        demos, tmp_path / "straight", "optim.steps=400", "checkpoint.every=20"
    )
    subprocess.run([*cmd, *straight], check=True, stdout=subprocess.DEVNULL)
    a, b = _weights(tmp_path / "straight"), _weights(tmp_path / "killed")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


@pytest.mark.slow
def test_two_process_ddp_smoke(demos: Path, tmp_path: Path) -> None:
    """The same command under torchrun with two CPU processes (gloo)."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node=2",
        "-m",
        "mpcot_rl.cli",
        "train",
        "--no-progress",
        *tiny_overrides(demos, tmp_path / "ddp", "optim.steps=6"),
    ]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ddp" / "policy" / "model.safetensors").exists()
    payload = training.load_checkpoint(tmp_path / "ddp" / training.CHECKPOINT_NAME)
    assert payload["step"] == 6


@pytest.mark.sim
@pytest.mark.slow
def test_periodic_evaluation_on_validation_seeds_keeps_the_best(
    demos: Path, tmp_path: Path
) -> None:
    cfg = training.load_config(
        tiny_overrides(demos, tmp_path / "run", "optim.steps=8", "eval.every=4", "eval.episodes=2")
    )
    result = training.train(cfg, show_progress=False)
    assert result.eval_summary is not None and result.eval_summary["split"] == "validation"
    rows = (tmp_path / "run" / "logs" / "scalars" / "eval" / "success_once.csv").read_text()
    assert [line.split(",")[0] for line in rows.split()] == ["4", "8"]
    assert (tmp_path / "run" / "policy_best" / "model.safetensors").exists()
    best = json.loads((tmp_path / "run" / "policy_best" / "eval.json").read_text())
    assert best["step"] in (4, 8) and best["episodes"] == 2
