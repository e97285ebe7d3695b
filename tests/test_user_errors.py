"""Errors a user sees name the file or the mismatch and what would be accepted (issue 11).

Broken checkpoint folders (a cut-off ``model.safetensors``, a malformed ``config.json``), a
checkpoint evaluated on a task with another state width, and ``mpcot demos`` workers that must
not outlive a killed or terminated main process.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from mpcot_rl import evaluation
from mpcot_rl.policy import ActionNormalizer, MPCoTPolicy, PolicyConfig

S, A, D = 6, 3, 16
PICKCUBE_STATE_DIM = 42  # ("observation", "state") of PickCube in state mode; StackCube has 48


def _save_tiny_policy(
    path: Path, *, state_dim: int = S, task: str | None = None, action_dim: int = A
) -> Path:
    torch.manual_seed(0)
    config = PolicyConfig(
        state_dim=state_dim,
        dim=D,
        backbone_hidden=16,
        instruction_dim=8,
        horizon=4,
        action_dim=action_dim,
        head_hidden=16,
        head_blocks=1,
        inference_budget=(1, 1),
    )
    normalizer = ActionNormalizer(
        action_dim, loc=torch.zeros(action_dim), scale=torch.ones(action_dim)
    )
    MPCoTPolicy(config, normalizer=normalizer).save_pretrained(path)
    if task is not None:
        (path / "task.json").write_text(json.dumps({"task": task, "obs_mode": "state"}))
    return path


# ---------------------------------------------------------------------------- checkpoint files
def test_truncated_weights_name_the_file(tmp_path: Path) -> None:
    path = _save_tiny_policy(tmp_path / "ckpt")
    weights = path / "model.safetensors"
    with weights.open("r+b") as f:
        f.truncate(weights.stat().st_size // 2)
    with pytest.raises(ValueError, match="is not a readable safetensors file") as info:
        MPCoTPolicy.from_pretrained(path)
    message = str(info.value)
    assert str(weights) in message and "re-export the checkpoint" in message
    assert "\n" not in message


def test_loading_onto_a_missing_gpu_names_the_device_not_the_weights(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``mpcot serve CKPT --device cuda`` on a CPU-only machine used to report weights that
    "do not fit the architecture" (a pinned-memory error from the loader)."""
    path = _save_tiny_policy(tmp_path / "ckpt")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="'cuda' asked for, but no CUDA device") as info:
        MPCoTPolicy.from_pretrained(path, device="cuda")
    assert "do not fit" not in str(info.value)


def test_malformed_config_json_names_the_file_line_and_column(tmp_path: Path) -> None:
    path = _save_tiny_policy(tmp_path / "ckpt")
    config = path / "config.json"
    config.write_text('{\n  "format": "mpcot-rl/policy",\n  architecture: "MPCoTPolicy"\n}\n')
    with pytest.raises(ValueError, match="is not valid JSON") as info:
        MPCoTPolicy.from_pretrained(path)
    message = str(info.value)
    assert str(config) in message and "line 3, column 3" in message
    config.write_text("[1, 2]\n")
    with pytest.raises(ValueError, match=r"config\.json holds a JSON list, expected an object"):
        MPCoTPolicy.from_pretrained(path)


# ------------------------------------------------------------------- checkpoint on another task
@pytest.mark.sim
def test_evaluating_on_a_task_with_another_state_width_names_both(tmp_path: Path) -> None:
    path = _save_tiny_policy(tmp_path / "ckpt", state_dim=PICKCUBE_STATE_DIM, task="PickCube")
    with pytest.raises(ValueError) as info:
        evaluation.evaluate_checkpoint(
            path, task="StackCube", episodes=1, workers=1, latency=False, show_progress=False
        )
    assert str(info.value) == (
        f"checkpoint {path} was trained on PickCube (state dim {PICKCUBE_STATE_DIM}); StackCube "
        "gives state dim 48: evaluate it with --task PickCube"
    )


@pytest.mark.sim
def test_another_task_of_the_same_state_width_only_warns(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, caplog: pytest.LogCaptureFixture
) -> None:
    # recorded as trained on StackCube, but with PickCube's width: PickCube is evaluated
    # (4-D actions: PickCube's pd_ee_delta_pos, so the control-mode width check passes)
    path = _save_tiny_policy(
        tmp_path / "ckpt", state_dim=PICKCUBE_STATE_DIM, task="StackCube", action_dim=4
    )

    class Reached(Exception):
        pass

    def no_rollouts(*args, **kwargs):
        raise Reached

    monkeypatch.setattr(evaluation, "rollout_episodes", no_rollouts)
    with caplog.at_level(logging.WARNING, logger="mpcot_rl.evaluation"), pytest.raises(Reached):
        evaluation.evaluate_checkpoint(
            path, task="PickCube", episodes=1, workers=1, latency=False, show_progress=False
        )
    assert "was trained on StackCube, not PickCube" in caplog.text


def test_the_recorded_task_under_its_maniskill_id_is_not_checked(tmp_path: Path) -> None:
    path = _save_tiny_policy(tmp_path / "ckpt", task="PickCube")
    # no env is built (no simulator needed): "PickCube-v1" is the same task
    evaluation._check_trained_task(path, S, "PickCube-v1", "state", 128)
    evaluation._check_trained_task(tmp_path, S, "StackCube", "state", 128)  # no task.json


# ----------------------------------------------------------------------- demo worker processes
_PARENT = textwrap.dedent(
    """
    import os, sys, time, types
    from pathlib import Path

    # Runs in the parent and in every spawned worker (which imports this file as __mp_main__):
    # a stand-in episode maker, so that no simulator starts; each episode takes "forever".
    class ExpertEpisodeMaker:
        def __init__(self, *args, **kwargs):
            ready = Path(sys.argv[1]) / f"ready_{os.getpid()}"
            ready.write_text("")

        def make(self, seed):
            time.sleep(600)

        def close(self):
            pass

    fake = types.ModuleType("mpcot_rl.collectors.expert")
    fake.ExpertEpisodeMaker = ExpertEpisodeMaker
    sys.modules["mpcot_rl.collectors.expert"] = fake

    if __name__ == "__main__":
        from mpcot_rl.collectors import demos

        config = demos.DemoConfig(
            task="Fake", env_id="Fake-v1", obs_mode="state", control_mode="pd_joint_pos",
            image_size=16, robot_uids="panda", reward_mode="none",
        )
        seeds = iter(range(100))
        try:
            demos._run_pool(
                config, Path(sys.argv[1]), 2, 10, lambda: 0, lambda: next(seeds), lambda r: None
            )
        except KeyboardInterrupt as err:
            print(type(err).__name__, flush=True)
            sys.exit(143)
    """
)


def _alive(pid: int) -> bool:
    """True while ``pid`` runs (a zombie, dead but not yet reaped, counts as gone)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError, IndexError):
        return False


def _start_pool_parent(tmp_path: Path) -> tuple[subprocess.Popen, list[int]]:
    """A parent process running ``_run_pool`` with two workers; waits until both are set up."""
    script = tmp_path / "parent.py"
    script.write_text(_PARENT)
    work = tmp_path / "episodes"
    work.mkdir()
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    parent = subprocess.Popen(
        [sys.executable, str(script), str(work)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=env,
    )
    deadline = time.monotonic() + 120  # two spawned interpreters import torch on a busy machine
    while len(ready := list(work.glob("ready_*"))) < 2:
        if parent.poll() is not None:
            pytest.fail(f"the parent exited early: {parent.communicate()}")
        if time.monotonic() > deadline:
            parent.kill()
            pytest.fail("the workers did not start within 120 s")
        time.sleep(0.2)
    return parent, [int(p.name.removeprefix("ready_")) for p in ready]


def _wait_gone(pids: list[int], timeout: float = 10.0) -> list[int]:
    deadline = time.monotonic() + timeout
    while (alive := [p for p in pids if _alive(p)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    return alive


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["sigkill", "sigterm"])
def test_demo_workers_do_not_outlive_their_parent(tmp_path: Path, sig: signal.Signals) -> None:
    parent, workers = _start_pool_parent(tmp_path)
    try:
        parent.send_signal(sig)
        out, err = parent.communicate(timeout=30)
        survivors = _wait_gone(workers)
        assert not survivors, f"worker processes {survivors} outlived the parent"
        if sig == signal.SIGTERM:  # the main process stops its workers and unwinds cleanly
            assert parent.returncode == 143, err
            assert out.strip() == "Terminated"
        else:
            assert parent.returncode == -signal.SIGKILL
    finally:
        parent.kill()
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)
