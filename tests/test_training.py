"""The training recipe: config errors, data errors, learning, exact resume, NaN stop, DDP.

The demonstration sets here are synthetic (no simulator): PickCube-shaped states and actions where
the expert action is a fixed function of the state, so behaviour cloning has something to learn,
plus the privileged keys the progress evaluator reads.
"""

from __future__ import annotations

import json
import math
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
            if group == "task":  # task configs mirror the env registry (or name a LIBERO suite)
                from mpcot_rl.envs import get_task, is_libero_suite

                if is_libero_suite(cfg.task.name):
                    continue
                spec = get_task(cfg.task.name)
                assert cfg.task.control_mode == spec.default_control_mode, file


def test_the_libero_experiment_composes_and_refuses_periodic_evaluation(tmp_path: Path) -> None:
    cfg = training.load_config(["experiment=libero_cpu", "task.name=libero_spatial"])
    assert cfg.task.name == "libero_spatial" and cfg.task.control_mode == "libero_osc"
    assert cfg.policy.backbone == "vision_language" and cfg.loss.evaluator == "none"
    cfg = training.load_config(
        ["experiment=libero_cpu", "eval.every=100", "eval.episodes=5", f"data.path={tmp_path}"]
    )
    with pytest.raises(ValueError, match=r"eval.every=100: .* --suite libero_object"):
        training.build_components(cfg, torch.device("cpu"))
    cfg = training.load_config(
        ["task.action_interface=absolute_joint", "data.drop_noops=true", f"data.path={tmp_path}"]
    )
    with pytest.raises(ValueError, match=r"data.drop_noops needs relative .* 'absolute_joint'"):
        training.build_components(cfg, torch.device("cpu"))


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


def test_the_weight_average_is_what_is_exported_and_it_resumes_exactly(
    demos: Path, tmp_path: Path
) -> None:
    ema = "optim.ema_decay=0.9"
    straight = training.load_config(tiny_overrides(demos, tmp_path / "straight", ema))
    training.train(straight, show_progress=False)
    broken = training.load_config(tiny_overrides(demos, tmp_path / "broken", ema))
    training.train(broken, stop_after=10, show_progress=False)
    training.train(broken, show_progress=False)
    a, b = _weights(tmp_path / "straight"), _weights(tmp_path / "broken")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)

    # the export is the average, not the optimised weights (both kept in the checkpoint)
    payload = training.load_checkpoint(tmp_path / "straight" / training.CHECKPOINT_NAME)
    averaged = {k.removeprefix("module."): v for k, v in payload["ema"].items()}
    differs = 0
    for name, exported in a.items():
        torch.testing.assert_close(exported, averaged[name], rtol=0, atol=0, msg=name)
        differs += not torch.equal(exported, payload["model"][name])
    assert differs > 0

    # a checkpoint written without the average cannot resume a run that asks for one
    plain = training.load_config(tiny_overrides(demos, tmp_path / "plain"))
    training.train(plain, stop_after=5, show_progress=False)
    again = training.load_config(tiny_overrides(demos, tmp_path / "plain", ema))
    with pytest.raises(ValueError, match=r"holds no weight average but optim\.ema_decay=0\.9"):
        training.train(again, show_progress=False)
    with pytest.raises(ValueError, match=r"optim.ema_decay must be in \[0, 1\)"):
        training.train(
            training.load_config(tiny_overrides(demos, tmp_path / "bad", "optim.ema_decay=1.5")),
            show_progress=False,
        )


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


# ------------------------------------------------------------------ the loss (issue 11)
def _build_loss_before_issue_11(cfg, policy: torch.nn.Module) -> torch.nn.Module:
    """``training.build_loss`` as it was: the estimator settings and the aggregation passed to
    the loss constructor (deprecated), kept to prove the new builder gives the same losses."""
    from mpcot_rl.losses import MPCoTLoss

    abl = cfg.ablation
    beta_prog = float(abl.beta_prog) if cfg.loss.evaluator != "none" else 0.0
    rl_on = float(abl.lambda_rl) > 0
    evaluator = training.build_progress_evaluator(cfg) if (rl_on and beta_prog > 0) else None
    if evaluator is not None:
        evaluator.requires_grad_(False)
        evaluator.eval()
    gamma_div = cfg.loss.gamma_div
    if gamma_div is not None and str(gamma_div) != "median":
        gamma_div = float(gamma_div)
    action_scale, gripper_index = None, None
    if bool(cfg.loss.get("physical_units", False)):
        from mpcot_rl.envs import get_task

        convention = get_task(cfg.task.name).action_convention(cfg.task.control_mode)
        action_scale, gripper_index = convention.physical_scale(), convention.gripper_index
        if action_scale is not None and len(action_scale) != policy.config.action_dim:
            action_scale, gripper_index = None, None
    with pytest.warns(DeprecationWarning) as record:
        loss = MPCoTLoss(
            policy,
            lambda_rl=float(abl.lambda_rl),
            lambda_div=float(abl.lambda_div),
            gamma_div=gamma_div,
            lambda_bc=float(cfg.loss.get("lambda_bc", 1.0)),
            lambda_wta=float(cfg.loss.get("lambda_wta", 0.0)),
            action_scale=action_scale,
            gripper_index=gripper_index,
            beta_grip=float(cfg.loss.get("beta_grip", 1.0)),
            rl_mode={"exact": "expectation", "reinforce": "sample"}[str(cfg.loss.rl_objective)],
            gamma=float(cfg.loss.gamma),
            beta_act=float(abl.beta_act),
            beta_prog=beta_prog,
            beta_end=float(abl.beta_end),
            cumulative=cfg.task.action_interface == "relative_ee",
            progress_evaluator=evaluator,
            aggregation=str(abl.aggregation),
        )
    messages = [str(w.message) for w in record]
    assert any("make_value_estimator" in m for m in messages), messages
    assert any("aggregation is the policy's" in m for m in messages), messages
    return loss


_LOSS_CONFIGS = [
    ("ablation=full",),
    ("ablation=hard_argmax",),
    ("ablation=bc_only",),
    (
        "ablation=action_only",
        "loss.physical_units=false",
        "loss.rl_objective=reinforce",
        "loss.gamma_div=median",
        "loss.lambda_wta=0.5",
    ),
]


@pytest.mark.parametrize("overrides", _LOSS_CONFIGS, ids=lambda o: o[0].split("=")[1])
def test_build_loss_gives_the_old_constructors_losses(
    demos: Path, tmp_path: Path, overrides: tuple[str, ...]
) -> None:
    """The new API (make_value_estimator, aggregation set on the policy) against the old kwargs
    on the same policy and batch: every loss term and diagnostic, and the gradients, are equal."""
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", *overrides))
    torch.manual_seed(0)
    parts = training.build_components(cfg, torch.device("cpu"))
    policy, new = parts.policy, parts.loss
    assert policy.reasoner.aggregation == cfg.ablation.aggregation  # set by build_loss
    old = _build_loss_before_issue_11(cfg, policy)
    assert policy.reasoner.aggregation == cfg.ablation.aggregation
    assert repr(new.estimator) == repr(old.estimator)
    assert (new.lambda_rl, new.lambda_div, new.lambda_bc, new.lambda_wta, new.rl_mode) == (
        old.lambda_rl,
        old.lambda_div,
        old.lambda_bc,
        old.lambda_wta,
        old.rl_mode,
    )
    batch = parts.train_data.sample()
    results = []
    for loss in (new, old):
        policy.zero_grad(set_to_none=True)
        torch.manual_seed(1)  # compute dropout, jitter, codes and REINFORCE draws
        out = loss(batch)
        training.total_loss(out).backward()
        grads = {n: p.grad.clone() for n, p in policy.named_parameters() if p.grad is not None}
        results.append((out.detach(), grads))
    (a, grads_a), (b, grads_b) = results
    assert set(a.keys()) == set(b.keys()) and any(k.startswith("loss_") for k in a.keys())  # noqa: SIM118
    for key in a.keys():  # noqa: SIM118 - a TensorDict iterates over its batch
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
    assert grads_a.keys() == grads_b.keys()
    for name in grads_a:
        torch.testing.assert_close(grads_a[name], grads_b[name], rtol=0, atol=0, msg=name)


def test_training_logs_are_those_of_the_old_loss(
    demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Same config and seed: the logged scalars of a run are byte-identical."""
    extra = ("optim.steps=8", "logger.log_every=2")
    training.train(
        training.load_config(tiny_overrides(demos, tmp_path / "new", *extra)), show_progress=False
    )
    monkeypatch.setattr(training, "build_loss", _build_loss_before_issue_11)
    training.train(
        training.load_config(tiny_overrides(demos, tmp_path / "old", *extra)), show_progress=False
    )
    logs = {
        run: {
            f.relative_to(tmp_path / run).as_posix(): f.read_text()
            for f in (tmp_path / run / "logs").rglob("*.csv")
        }
        for run in ("new", "old")
    }
    assert (
        "logs/scalars/loss_rl.csv" in logs["new"] and "logs/scalars/reward_mean.csv" in logs["new"]
    )
    assert logs["new"] == logs["old"]


def test_build_loss_takes_reward_terms_from_the_config(
    demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A new reward is one registered function and one config line."""
    from mpcot_rl.losses import REWARD_FUNCTIONS

    def first_path_bonus(inputs) -> torch.Tensor:
        bonus = torch.zeros(inputs.path_shape)
        bonus[..., 0] = 1.0
        return bonus

    monkeypatch.setitem(REWARD_FUNCTIONS, "first_path_bonus", first_path_bonus)
    line = (
        "+loss.reward_terms=[{name:first_path_bonus,beta:0.5},"
        "{name:act_again,fn:'mpcot_rl.losses.estimator:action_consistency_term',beta:0.25}]"
    )
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", line))
    parts = training.build_components(cfg, torch.device("cpu"))
    est = parts.loss.estimator
    assert est.betas == {
        "act": 1.0,
        "prog": 1.0,
        "end": 1.0,
        "grip": 1.0,
        "first_path_bonus": 0.5,
        "act_again": 0.25,
    }
    batch = parts.train_data.sample()
    candidates = torch.randn(*batch.batch_size, 2, *batch["vla_action", "chunk"].shape[-2:])
    batch.set(("paths", "chunk"), candidates)
    out = est(batch)
    assert bool((out["paths", "reward_first_path_bonus"][..., 0] == 1.0).all())
    torch.testing.assert_close(out["paths", "reward_act_again"], out["paths", "reward_act"])
    with pytest.raises(ValueError, match="no reward function registered as 'nope'"):
        training.build_loss(
            training.load_config(
                tiny_overrides(demos, tmp_path / "run", "+loss.reward_terms=[{name:nope}]")
            ),
            parts.policy,
        )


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


def _torchrun_train(overrides: list[str]) -> subprocess.CompletedProcess:
    """``mpcot train OVERRIDES`` under torchrun with two CPU processes (gloo)."""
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
        *overrides,
    ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=600)


@pytest.mark.slow
def test_two_process_ddp_smoke(demos: Path, tmp_path: Path) -> None:
    """The same command under torchrun with two CPU processes (gloo)."""
    proc = _torchrun_train(tiny_overrides(demos, tmp_path / "ddp", "optim.steps=6"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "ddp" / "policy" / "model.safetensors").exists()
    payload = training.load_checkpoint(tmp_path / "ddp" / training.CHECKPOINT_NAME)
    assert payload["step"] == 6


@pytest.mark.slow
def test_an_add_on_reasoner_trains_under_two_process_ddp(demos: Path, tmp_path: Path) -> None:
    """Backbone and head frozen under torchrun: no rank meets a graph-free bypass step (which
    would leave the other rank waiting in its gradient all-reduce)."""
    training.train(
        training.load_config(tiny_overrides(demos, tmp_path / "direct", "model=direct")),
        show_progress=False,
    )
    extra = (
        f"init.from_policy={tmp_path / 'direct' / 'policy'}",
        "init.freeze=[backbone,head]",
        "reasoner.code_entry=refiner",
        "reasoner.bypass_prob=0.5",  # drawn at most steps, were it not switched off
        "loss.evaluator=none",
        "optim.steps=8",
    )
    proc = _torchrun_train(tiny_overrides(demos, tmp_path / "ddp", *extra))
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert training.load_checkpoint(tmp_path / "ddp" / training.CHECKPOINT_NAME)["step"] == 8
    before, after = _weights(tmp_path / "direct"), _weights(tmp_path / "ddp")
    for key, value in before.items():
        if key.startswith(("backbone.", "head.")):
            assert torch.equal(after[key], value), key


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


# ------------------------------------------------- library schedule, RNG, logger (issue 11)
def _lr_csv(run_dir: Path) -> dict[int, float]:
    """``logs/scalars/lr.csv`` as ``{step: lr}`` (a resumed run rewrites lost steps: last wins)."""
    rows = (run_dir / "logs" / "scalars" / "lr.csv").read_text().split()
    return {int(step): float(value) for step, value in (row.split(",") for row in rows)}


def _old_schedule(cfg, steps: int) -> list[float]:
    """The rates of the hand-written schedule: ``LambdaLR`` over ``training.lr_lambda``."""
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=float(cfg.optim.lr))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, training.lr_lambda(cfg))
    rates = []
    for _ in range(steps):
        rates.append(sched.get_last_lr()[0])
        opt.step()
        sched.step()
    return rates


@pytest.mark.parametrize(
    ("lr", "lr_final", "decay_steps"),
    [
        (1e-3, 1e-4, 100),  # decay shorter than the 300 steps, then flat
        (5e-4, 5e-5, 100000),  # decay longer than training (the paper's setting)
        (5e-4, 5e-5, 300),  # decay ends on the last step
        (1e-3, 1e-4, 0),  # degenerate: counts as one step
        (1e-4, 1e-3, 50),  # a rising schedule
        (3e-4, 3e-4, 20),  # flat
    ],
)
def test_scheduler_gives_the_hand_written_schedules_rates(
    lr: float, lr_final: float, decay_steps: int
) -> None:
    cfg = training.load_config(
        [f"optim.lr={lr}", f"optim.lr_final={lr_final}", f"optim.decay_steps={decay_steps}"]
    )
    steps = 300
    params = [torch.nn.Parameter(torch.zeros(2))]
    opt = torch.optim.AdamW(params, lr=float(cfg.optim.lr))
    sched = training.make_scheduler(cfg, opt)
    assert isinstance(sched, torch.optim.lr_scheduler.LinearLR)
    new, in_optimiser = [], []
    for _ in range(steps):
        new.append(sched.get_last_lr()[0])
        in_optimiser.append(opt.param_groups[0]["lr"])
        params[0].grad = torch.ones(2)
        opt.step()
        sched.step()
    fn = training.lr_lambda(cfg)
    formula = [lr * fn(t) for t in range(steps)]
    expected = torch.tensor(formula, dtype=torch.float64)
    torch.testing.assert_close(torch.tensor(new, dtype=torch.float64), expected, rtol=1e-9, atol=0)
    torch.testing.assert_close(
        torch.tensor(in_optimiser, dtype=torch.float64), expected, rtol=1e-9, atol=0
    )
    old = torch.tensor(_old_schedule(cfg, steps), dtype=torch.float64)
    torch.testing.assert_close(old, expected, rtol=1e-12, atol=0)
    assert new[0] == pytest.approx(lr, rel=1e-12) and new[-1] == pytest.approx(
        formula[-1], rel=1e-9
    )


def test_bad_learning_rates_are_a_clear_error() -> None:
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))])
    for override in ("optim.lr=0", "optim.lr_final=-1e-5"):
        cfg = training.load_config([override])
        with pytest.raises(ValueError, match="must be > 0"):
            training.make_scheduler(cfg, opt)
        with pytest.raises(ValueError, match="must be > 0"):
            training.lr_lambda(cfg)


@pytest.fixture(scope="module")
def straight_run(demos: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An uninterrupted run of ``tiny_overrides`` (24 steps, checkpoints every 4)."""
    out = tmp_path_factory.mktemp("straight") / "run"
    training.train(training.load_config(tiny_overrides(demos, out)), show_progress=False)
    return out


def test_resume_restores_the_scheduler(demos: Path, tmp_path: Path, straight_run: Path) -> None:
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "broken"))
    training.train(cfg, stop_after=10, show_progress=False)
    payload = training.load_checkpoint(tmp_path / "broken" / training.CHECKPOINT_NAME)
    assert payload["format"] == training.CHECKPOINT_FORMAT
    assert payload["step"] == 8 and payload["sched"]["last_epoch"] == 8
    assert payload["sched"]["total_iters"] == 24  # a LinearLR's state
    training.train(cfg, show_progress=False)
    resumed, straight = _lr_csv(tmp_path / "broken"), _lr_csv(straight_run)
    assert resumed == straight and sorted(straight) == list(range(4, 25, 4))
    fn = training.lr_lambda(cfg)  # logged after step t's update: the rate of step t
    for step, value in straight.items():
        assert value == pytest.approx(float(cfg.optim.lr) * fn(step), rel=1e-9), step
    a, b = _weights(straight_run), _weights(tmp_path / "broken")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


def test_format_1_checkpoint_with_a_lambdalr_state_still_resumes(
    demos: Path, tmp_path: Path, straight_run: Path
) -> None:
    """A checkpoint written when the schedule was ``LambdaLR(optim, lr_lambda(cfg))``."""
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "old"))
    training.train(cfg, stop_after=10, show_progress=False)
    ckpt = tmp_path / "old" / training.CHECKPOINT_NAME
    payload = torch.load(ckpt, weights_only=False)
    # what the old code saved at step 8: LambdaLR's state, the optimiser at the formula's rate
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=float(cfg.optim.lr))
    sched = torch.optim.lr_scheduler.LambdaLR(opt, training.lr_lambda(cfg))
    for _ in range(payload["step"]):
        opt.step()
        sched.step()
    payload["format"] = "mpcot-rl/train-checkpoint/1"
    payload["sched"] = sched.state_dict()
    for group in payload["optim"]["param_groups"]:
        group["lr"], group["initial_lr"] = opt.param_groups[0]["lr"], float(cfg.optim.lr)
    torch.save(payload, ckpt)
    assert "lr_lambdas" in torch.load(ckpt, weights_only=False)["sched"]

    loaded = training.load_checkpoint(ckpt)
    assert loaded["format"] == training.CHECKPOINT_FORMAT and "lr_lambdas" not in loaded["sched"]
    assert training.train(cfg, show_progress=False).steps == 24
    resumed, straight = _lr_csv(tmp_path / "old"), _lr_csv(straight_run)
    assert resumed.keys() == straight.keys()
    for step in straight:
        assert resumed[step] == pytest.approx(straight[step], rel=1e-9), step
    a, b = _weights(straight_run), _weights(tmp_path / "old")
    for name in a:
        torch.testing.assert_close(a[name], b[name], msg=name)

    torch.save({**payload, "format": "mpcot-rl/train-checkpoint/0"}, ckpt)
    with pytest.raises(ValueError, match=r"not an mpcot-rl training checkpoint.*checkpoint/0"):
        training.load_checkpoint(ckpt)


def _draws() -> tuple[float, float, float]:
    import random

    import numpy as np

    return float(torch.rand(())), random.random(), float(np.random.random())


def test_validation_does_not_move_the_training_rng(demos: Path, tmp_path: Path) -> None:
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run"))
    parts = training.build_components(cfg, torch.device("cpu"))
    assert parts.val_data is not None
    training.seed_everything(3)
    undisturbed = _draws()
    training.seed_everything(3)
    parts.val_data.sample()  # validation does draw from the global torch RNG ...
    assert _draws() != undisturbed
    training.seed_everything(3)
    metrics = training._validate(parts.loss, parts.val_data, parts.policy, torch.device("cpu"))
    assert metrics and all(key.startswith("val/") for key in metrics)
    assert _draws() == undisturbed  # ... but inside a forked RNG
    assert parts.policy.training  # and the policy's mode is restored

    training.seed_everything(3)
    with pytest.raises(RuntimeError, match="boom"), training._global_rng_untouched():
        _draws()
        raise RuntimeError("boom")
    assert _draws() == undisturbed


def test_periodic_evaluation_does_not_move_the_training_rng(
    demos: Path, tmp_path: Path, straight_run: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """An in-process evaluation that draws random numbers leaves the weights as without it."""
    calls = []

    def evaluate(cfg, policy_path: Path, budget: tuple[int, ...]) -> dict:
        calls.append(_draws())
        return {"success_once": 0.5, "success_at_end": 0.25, "episodes": 2, "split": "validation"}

    monkeypatch.setattr(training, "_evaluate", evaluate)
    cfg = training.load_config(
        tiny_overrides(demos, tmp_path / "run", "eval.every=8", "eval.episodes=2")
    )
    training.train(cfg, show_progress=False)
    assert len(calls) == 3  # steps 8 and 16, then the final policy
    a, b = _weights(straight_run), _weights(tmp_path / "run")
    for name in a:
        torch.testing.assert_close(a[name], b[name], rtol=0, atol=0, msg=name)


def test_logger_comes_from_the_torchrl_factory_with_the_same_layout(tmp_path: Path) -> None:
    from torchrl.record.loggers import CSVLogger

    cfg = training.load_config([])
    assert cfg.logger.backend == "csv"
    direct = CSVLogger(exp_name="logs", log_dir=str(tmp_path / "direct"))  # the old make_logger
    made = training.make_logger(cfg, tmp_path / "made")
    assert isinstance(made, CSVLogger)
    unset = training.make_logger(training.load_config(["logger.backend=null"]), tmp_path / "unset")
    assert isinstance(unset, CSVLogger)
    for log in (direct, made, unset):
        log.log_scalar("loss_bc", 0.5, step=4)
        log.log_scalar("loss_bc", 0.25, step=8)
        log.log_scalar("val/loss_bc", 1.5, step=4)

    def tree(root: Path) -> dict[str, str | None]:
        return {
            f.relative_to(root).as_posix(): f.read_text() if f.is_file() else None
            for f in sorted(root.rglob("*"))
        }

    assert tree(tmp_path / "made") == tree(tmp_path / "direct") == tree(tmp_path / "unset")
    scalars = tmp_path / "made" / "logs" / "scalars"
    assert (scalars / "loss_bc.csv").read_text() == "4,0.5\n8,0.25\n"
    assert (scalars / "val" / "loss_bc.csv").read_text() == "4,1.5\n"
    with pytest.raises(ValueError, match=r"logger\.backend must be a TorchRL logger type"):
        training.make_logger(training.load_config(["logger.backend=nope"]), tmp_path / "x")


def test_training_writes_its_logs_under_out_dir_logs_scalars(straight_run: Path) -> None:
    scalars = straight_run / "logs" / "scalars"
    for name in ("loss_total", "loss_bc", "lr", "val/loss_bc"):
        rows = (scalars / f"{name}.csv").read_text().split()
        assert [int(row.split(",")[0]) for row in rows] == list(range(4, 25, 4)), name


def test_no_global_seeding_outside_seed_everything() -> None:
    """Library code draws from generators or forks the RNG; only the entry point seeds."""
    import ast
    import inspect

    seeding = {
        "torch.manual_seed",
        "torch.seed",
        "torch.cuda.manual_seed",
        "torch.cuda.manual_seed_all",
        "random.seed",
        "np.random.seed",
        "numpy.random.seed",
    }
    tree = ast.parse(inspect.getsource(training))
    allowed = {
        id(node)
        for fn in ast.walk(tree)
        if isinstance(fn, ast.FunctionDef) and fn.name == "seed_everything"
        for node in ast.walk(fn)
    }
    found = []
    for node in ast.walk(tree):
        call = isinstance(node, ast.Call) and ast.unparse(node.func) in seeding
        if call and id(node) not in allowed:
            found.append(f"line {node.lineno}: {ast.unparse(node)}")
    assert not found, found


def test_a_single_refined_path_trains_with_finite_losses(demos: Path, tmp_path: Path) -> None:
    """reasoner.min_train_width=1: a (K_hat >= 1, M_hat = 1) call has no path-average advantage
    and no diversity pair, but behaviour cloning still trains the refiner and head through it."""
    cfg = training.load_config(
        tiny_overrides(
            demos,
            tmp_path / "run",
            "reasoner.min_train_width=1",
            "reasoner.code_scale=0.5",
            "reasoner.code_scale_mode=relative",
            "loss.gamma_div=median",
            "loss.lambda_wta=1.0",
            "loss.evaluator=none",
        )
    )
    parts = training.build_components(cfg, torch.device("cpu"))
    policy, loss = parts.policy, parts.loss
    assert policy.reasoner.min_train_width == 1
    policy.train()
    policy.reasoner.set_budget(3, 1)  # compute dropout can then only draw M_hat = 1, K_hat >= 1
    policy.reasoner.bypass_prob = 0.0
    torch.manual_seed(0)
    out = loss(parts.train_data.sample())
    total = training.total_loss(out)
    assert torch.isfinite(total)
    total.backward()
    grads = [p.grad for p in policy.reasoner.refiner.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
    assert any(g.abs().sum() > 0 for g in grads)


# ------------------------------------------------------------------------- multi-task training
def _second_task(root: Path, instruction: str, *, state_dim: int = STATE_DIM) -> Path:
    """A synthetic set of another 'task': other actions (scaled), its own instruction."""
    from mpcot_rl.bench_train import synthetic_demo_set
    from mpcot_rl.collectors.storage import METADATA_FILE

    path = synthetic_demo_set(root, episodes=6, length=40, learnable=True, state_dim=state_dim)
    meta_file = path / METADATA_FILE
    meta = json.loads(meta_file.read_text())
    meta["instruction"] = instruction
    meta_file.write_text(json.dumps(meta))
    return path


def test_a_multi_task_batch_holds_each_set_with_its_instruction(
    demos: Path, tmp_path: Path
) -> None:
    other = _second_task(tmp_path / "push", "push the cube to the goal")
    cfg = training.load_config(
        tiny_overrides(demos, tmp_path / "run", f"data.extra_paths=[{other}]", "optim.batch_size=7")
    )
    parts = training.build_components(cfg, torch.device("cpu"))
    data = parts.train_data
    assert isinstance(data, training.MultiTaskSequences)
    batch = data.sample()
    texts = batch.get("language_instruction").tolist()
    first = [row[0] for row in texts]
    assert all(len(set(row)) == 1 for row in texts)  # one instruction per sequence
    pick = "pick up the red cube and move it to the goal position"
    assert first.count(pick) == 4 and first.count("push the cube to the goal") == 3  # 7 = 4 + 3
    assert batch.batch_size[0] == 7
    assert [t["instruction"] for t in parts.tasks] == [pick, "push the cube to the goal"]
    # episode ids of the two sets stay apart in the pooled columns (residuals, statistics)
    episodes = data.column("episode")
    assert episodes.unique().numel() == sum(
        p.column("episode").unique().numel() for p in data.parts
    )


def test_a_multi_task_run_trains_and_records_its_tasks(demos: Path, tmp_path: Path) -> None:
    other = _second_task(tmp_path / "push", "push the cube to the goal")
    cfg = training.load_config(
        tiny_overrides(demos, tmp_path / "run", f"data.extra_paths=[{other}]")
    )
    result = training.train(cfg, show_progress=False)
    record = json.loads((result.policy_path / "task.json").read_text())
    assert [t["path"] for t in record["tasks"]] == [str(demos), str(other)]
    # each set's own state width, which evaluation holds a padded policy's env to
    assert [t["state_dim"] for t in record["tasks"]] == [42, 42]
    assert math.isfinite(result.final_loss)


def test_multi_task_sets_of_different_widths_are_refused(demos: Path, tmp_path: Path) -> None:
    from mpcot_rl.policy import PolicyConfig

    with pytest.raises(ValueError, match="state_pad pads the raw state"):
        PolicyConfig(state_dim=42, state_pad=True, state_features="pickcube_relative")
    other = _second_task(tmp_path / "wide", "another task", state_dim=STATE_DIM + 6)
    cfg = training.load_config(
        tiny_overrides(demos, tmp_path / "run", f"data.extra_paths=[{other}]")
    )
    with pytest.raises(ValueError, match=r"one state width for every demo set; got .*: 42, .*: 48"):
        training.build_components(cfg, torch.device("cpu"))


def test_state_pad_trains_one_policy_over_sets_of_different_state_widths(
    demos: Path, tmp_path: Path
) -> None:
    from tensordict import TensorDict

    other = _second_task(tmp_path / "wide", "another task", state_dim=STATE_DIM + 6)
    cfg = training.load_config(
        tiny_overrides(
            demos,
            tmp_path / "run",
            f"data.extra_paths=[{other}]",
            "policy.state_pad=true",
            "task.state_features=null",  # raw states: a feature set reads one task's layout
        )
    )
    parts = training.build_components(cfg, torch.device("cpu"))
    policy = parts.policy
    assert policy.config.state_dim == STATE_DIM + 6 and policy.config.state_pad
    # the narrow set's states were padded with zeros in its training view
    narrow = parts.train_data.parts[0].column(("observation", "state"))
    assert narrow.shape[-1] == STATE_DIM + 6 and narrow[:, STATE_DIM:].abs().max() == 0
    from mpcot_rl.policy import load_policy

    policy = load_policy(training.train(cfg, show_progress=False).policy_path)
    state = torch.randn(2, STATE_DIM)

    def obs(s: torch.Tensor) -> TensorDict:  # the current state and its history [s; s]
        td = TensorDict({"observation": {"state": s, "state_history": torch.cat([s, s], -1)}}, [2])
        td.set_non_tensor("language_instruction", "another task")
        return td

    out = policy(obs(state))
    assert out["observation", "state"].shape[-1] == STATE_DIM  # the caller's input untouched
    padded = obs(torch.cat([state, torch.zeros(2, 6)], -1))
    torch.testing.assert_close(out["vla_action", "chunk"], policy(padded)["vla_action", "chunk"])


def test_a_multi_task_run_over_other_tasks_refuses_a_one_task_progress_evaluator(
    demos: Path, tmp_path: Path
) -> None:
    from mpcot_rl.collectors.storage import METADATA_FILE

    other = _second_task(tmp_path / "push", "push the cube to the goal")
    meta = json.loads((other / METADATA_FILE).read_text())
    meta["task"] = "PushCube"
    (other / METADATA_FILE).write_text(json.dumps(meta))
    overrides = tiny_overrides(demos, tmp_path / "run", f"data.extra_paths=[{other}]")
    cfg = training.load_config([*overrides, "loss.evaluator=privileged"])
    with pytest.raises(ValueError, match=r"mixes \['PickCube', 'PushCube'\]: use loss.evaluator"):
        training.build_components(cfg, torch.device("cpu"))
    cfg = training.load_config([*overrides, "loss.evaluator=none"])
    assert training.build_components(cfg, torch.device("cpu")).tasks[1]["task"] == "PushCube"


# ------------------------------------------------------------------------- init from a policy
def test_an_add_on_reasoner_starts_at_the_loaded_policy_and_trains_only_itself(
    demos: Path, tmp_path: Path
) -> None:
    """init.from_policy + init.freeze: the loaded backbone and head stay bit for bit; at step 0
    every budget decodes the loaded policy's chunk (the fresh refiner's output is zeroed)."""
    from mpcot_rl.policy import MPCoTPolicy

    training.train(
        training.load_config(tiny_overrides(demos, tmp_path / "direct", "model=direct")),
        show_progress=False,
    )
    source = tmp_path / "direct" / "policy"
    extra = (
        f"init.from_policy={source}",
        "init.freeze=[backbone,head]",
        "reasoner.code_entry=refiner",
        "loss.evaluator=none",
    )
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "addon", *extra))
    parts = training.build_components(cfg, torch.device("cpu"))
    loaded = MPCoTPolicy.from_pretrained(source).eval()
    policy = parts.policy.eval()
    batch = parts.train_data.sample()[:, 0]
    with torch.no_grad():
        want = loaded(batch.clone())["vla_action", "chunk"]
        for k, m in ((0, 1), (3, 2), (5, 4)):
            with policy.budget(k, m):
                got = policy(batch.clone())["vla_action", "chunk"]
            torch.testing.assert_close(got, want, rtol=0, atol=1e-6)
    assert not any(p.requires_grad for p in policy.backbone.parameters())
    assert not any(p.requires_grad for p in policy.head.parameters())
    # a bypass step would train nothing (and leave a DDP rank without a graph): never drawn
    assert cfg.reasoner.bypass_prob > 0 and policy.reasoner.bypass_prob == 0.0
    only_backbone = training.load_config(
        tiny_overrides(demos, tmp_path / "b", *extra[:1], "init.freeze=[backbone]", *extra[2:])
    )
    kept = training.build_components(only_backbone, torch.device("cpu")).policy.reasoner
    assert kept.bypass_prob == cfg.reasoner.bypass_prob  # the head still learns on the bypass
    training.train(cfg, show_progress=False)
    before = {k: v for k, v in _weights(tmp_path / "direct").items()}
    after = _weights(tmp_path / "addon")
    for key, value in before.items():  # backbone and head unchanged, bit for bit
        if key.startswith(("backbone.", "head.")):
            assert torch.equal(after[key], value), key
    assert not torch.equal(
        after["reasoner.refiner.out.weight"], torch.zeros_like(after["reasoner.refiner.out.weight"])
    )  # the refiner learned


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        (("init.freeze=[decoder]",), r"init.freeze: \['decoder'\] not in"),
        (("init.from_policy=/nonexistent/policy",), "init.from_policy='/nonexistent/policy'"),
        (("init.from_policy=SRC", "init.load=[critic]"), r"init.load: \['critic'\] not in"),
    ],
)
def test_bad_init_is_a_clear_error(demos: Path, tmp_path: Path, extra, match) -> None:
    from tests.test_evaluation import tiny_checkpoint

    src = tiny_checkpoint(tmp_path / "src")
    extra = tuple(e.replace("SRC", str(src)) for e in extra)
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", *extra))
    with pytest.raises(ValueError, match=match):
        training.build_components(cfg, torch.device("cpu"))


def test_init_from_a_policy_of_another_width_names_the_tensor(demos: Path, tmp_path: Path) -> None:
    from tests.test_evaluation import tiny_checkpoint

    src = tiny_checkpoint(tmp_path / "src")  # dim 16, this run's is 32
    cfg = training.load_config(tiny_overrides(demos, tmp_path / "run", f"init.from_policy={src}"))
    with pytest.raises(ValueError, match=r"backbone\.\S+ has shape .* the backbone must be built"):
        training.build_components(cfg, torch.device("cpu"))
