"""Expert demonstrations: generation, storage round trip, sampling, resume, replay, errors.

Simulator tests generate PickCube demos in state mode (about 1.5 s per episode after a few
seconds of env creation); the rgb test and the two-worker test are also marked slow.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path
from typing import Any

import pytest
import torch
from tensordict import TensorDict

from mpcot_rl.collectors import (
    DEMO_SEED_START,
    EVAL_SEED_START,
    DemoFormatError,
    NoMotionPlannerError,
    generate_demos,
    load_demos,
    make_demo_replay_buffer,
    write_demo_set,
)
from mpcot_rl.collectors import demos as demos_mod

TASK = "PickCube"


def _toy_steps(lengths: list[int], action_dim: int = 3) -> TensorDict:
    """A flat step TensorDict of len(lengths) episodes (no simulator)."""
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    frame = torch.cat([torch.arange(n) for n in lengths])
    done = torch.cat([torch.arange(n) == n - 1 for n in lengths])[:, None]
    total = sum(lengths)
    return TensorDict(
        {
            "episode": episode,
            "frame": frame,
            "action": torch.randn(total, action_dim),
            ("observation", "state"): torch.randn(total, 5),
            ("next", "done"): done,
        },
        batch_size=[total],
    )


# ------------------------------------------------------------------------------ no simulator
def test_storage_round_trip_without_simulator(tmp_path: Path) -> None:
    steps = _toy_steps([4, 6, 3])
    write_demo_set(tmp_path, steps, {"task": "Toy", "obs_mode": "state"})
    storage, meta = load_demos(tmp_path)
    assert len(storage) == 13
    assert meta["task"] == "Toy"
    assert meta["num_steps"] == 13
    assert meta["num_episodes"] == 3
    assert len(meta["statistics"]["action"]["mean"]) == 3
    assert len(meta["statistics"]["state"]["std"]) == 5
    data = storage[:]
    torch.testing.assert_close(data["action"].clone(), steps["action"])
    assert data["episode"].dtype == torch.int64


def test_sampler_never_crosses_episodes() -> None:
    steps = _toy_steps([5, 9, 3, 12, 7])  # the 3-step episode is shorter than T
    from torchrl.data import TensorStorage

    seq_len = 4
    rb = make_demo_replay_buffer(TensorStorage(steps), seq_len=seq_len, num_sequences=16)
    for _ in range(20):
        batch = rb.sample()
        assert batch.shape == (16, seq_len)
        episode = batch["episode"]
        assert (episode == episode[:, :1]).all()
        assert (batch["frame"].diff(dim=1) == 1).all()
        assert not (episode == 2).any()  # too short for a strict window


def test_action_chunks_from_the_demo_buffer_stop_at_episode_ends() -> None:
    from torchrl.data import TensorStorage
    from torchrl.envs.transforms import ActionChunkTransform

    steps = _toy_steps([6, 9, 7])
    horizon = 3
    rb = make_demo_replay_buffer(
        TensorStorage(steps), seq_len=5, num_sequences=8, transform=ActionChunkTransform(horizon)
    )
    batch = rb.sample()
    chunk, pad = batch["vla_action", "chunk"], batch["action_is_pad"]
    assert chunk.shape == (8, 5, horizon, 3) and pad.shape == (8, 5, horizon)
    torch.testing.assert_close(chunk[:, :, 0], batch["action"])
    frame = batch["frame"]
    length = torch.tensor([6, 9, 7])[batch["episode"]]
    for h in range(horizon):
        # a chunk step past the episode's last step is always padding
        assert pad[..., h][frame + h >= length].all()


def test_missing_path_and_wrong_format(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_demos(tmp_path / "nowhere")
    with pytest.raises(DemoFormatError, match="not a demo set"):
        load_demos(tmp_path)  # empty folder
    (tmp_path / "metadata.json").write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(DemoFormatError, match="does not describe a demo set"):
        load_demos(tmp_path)
    (tmp_path / "metadata.json").write_text("{not json")
    with pytest.raises(DemoFormatError, match="not valid JSON"):
        load_demos(tmp_path)
    write_demo_set(tmp_path, _toy_steps([3]), {"task": "Toy"})
    shutil.rmtree(tmp_path / "storage")
    with pytest.raises(DemoFormatError, match="storage"):
        load_demos(tmp_path)


def test_unknown_task_and_task_without_planner(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="unknown task"):
        generate_demos("NoSuchTask", 1, tmp_path / "x")
    with pytest.raises(NoMotionPlannerError, match="motion-planning"):
        generate_demos("PokeCube", 1, tmp_path / "x")
    with pytest.raises(ValueError, match="control mode"):
        generate_demos(TASK, 1, tmp_path / "x", control_mode="pd_joint_vel_bogus")
    with pytest.raises(ValueError, match="seed_start"):
        generate_demos(TASK, 1, tmp_path / "x", seed_start=EVAL_SEED_START)
    assert not (tmp_path / "x").exists()


def test_cli_reports_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from mpcot_rl import cli

    code = cli.main(["demos", "--task", "PokeCube", "--out", str(tmp_path / "x")])
    assert code == 2
    assert "motion-planning" in capsys.readouterr().err


def test_refuses_foreign_out_folder(tmp_path: Path) -> None:
    (tmp_path / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a demo folder"):
        generate_demos(TASK, 1, tmp_path)
    with pytest.raises(ValueError, match="refusing to overwrite"):
        generate_demos(TASK, 1, tmp_path, overwrite=True)
    assert (tmp_path / "notes.txt").exists()


def test_seed_convention_is_documented() -> None:
    assert DEMO_SEED_START == 0
    assert EVAL_SEED_START == 10_000
    assert "10_000" in demos_mod.__doc__


# ------------------------------------------------------------------------------ simulator
@pytest.fixture(scope="module")
def one_demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One PickCube state-mode demo, generated in this process."""
    out = tmp_path_factory.mktemp("demos") / "pickcube"
    generate_demos(TASK, 1, out, workers=0, progress=False)
    return out


@pytest.mark.sim
def test_generate_one_episode(one_demo: Path) -> None:
    storage, meta = load_demos(one_demo)
    from mpcot_rl.envs import get_task

    spec = get_task(TASK)
    counts = meta["counts"]
    assert counts["requested"] == 1 and counts["stored"] == 1
    assert counts["planned_ok"] >= 1
    assert counts["attempted"] == counts["stored"] + counts["dropped"]
    assert meta["control_mode"] == spec.default_control_mode == "pd_ee_delta_pos"
    assert meta["obs_mode"] == "state"
    assert meta["seeds"] == [DEMO_SEED_START]  # PickCube's seed 0 plans fine
    assert meta["recorder"] == "mpcot_rl.envs.ManiSkillEnv"
    assert set(meta["versions"]) >= {"mani-skill", "torchrl", "tensordict"}

    data = storage[:]
    n = len(storage)
    assert n == meta["num_steps"] == meta["episode_length"]["max"]
    assert data["episode"].dtype == torch.int64 and (data["episode"] == 0).all()
    assert torch.equal(data["frame"], torch.arange(n))
    assert data["action"].dtype == torch.float32 and data["action"].shape == (n, 4)
    assert data["action"].abs().max() <= 1.0
    assert data["observation", "state"].shape == (n, meta["state_dim"]) == (n, 42)
    assert data["privileged", "sim_state"].dtype == torch.float32
    for key in ("tcp_pose", "obj_pose", "goal_pose"):
        assert data["privileged", key].shape == (n, 7)
    assert data["privileged", "is_grasped"].dtype == torch.bool
    done = data["next", "done"].squeeze(-1)
    assert done.dtype == torch.bool and done[-1] and not done[:-1].any()
    assert data["next", "success"][-1].item()
    assert data["next", "reward"].shape == (n, 1)
    assert data["is_init"].squeeze(-1).tolist() == [True] + [False] * (n - 1)
    assert set(data.get("language_instruction").tolist()) == {spec.instruction}
    stats = meta["statistics"]["action"]
    assert len(stats["mean"]) == 4 and stats["max"][3] == 1.0


@pytest.mark.sim
def test_open_loop_replay_reproduces_success(one_demo: Path) -> None:
    from mpcot_rl.envs import ManiSkillEnv

    storage, meta = load_demos(one_demo)
    data = storage[:]
    env = ManiSkillEnv(TASK, max_episode_steps=1000, terminate_on_success=False)
    try:
        env.set_seed(meta["seeds"][0])
        td = env.reset()
        torch.testing.assert_close(td["observation", "state"], data["observation", "state"][0])
        torch.testing.assert_close(
            td["privileged", "sim_state"], data["privileged", "sim_state"][0]
        )
        for t, action in enumerate(data["action"]):
            td["action"] = action.clone()
            td = env.step(td)["next"]
            if t + 1 < len(data):  # every stored observation is the replay's
                torch.testing.assert_close(
                    td["observation", "state"], data["observation", "state"][t + 1]
                )
        assert td["success"].item()
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_resume_with_two_workers_plans_only_new_seeds(one_demo: Path, tmp_path: Path) -> None:
    out = tmp_path / "pickcube"
    shutil.copytree(one_demo, out)
    first = out / "episodes" / "ep_0"
    first_mtime = (first / "outcome.json").stat().st_mtime_ns
    # leftovers of an interrupted run: a half-written episode and no consolidated storage
    (out / "episodes" / ".tmp_ep_7.abc").mkdir()
    shutil.rmtree(out / "storage")
    (out / "metadata.json").unlink()

    meta = generate_demos(TASK, 3, out, workers=2, progress=False)
    assert meta["last_run"]["new_attempts"] == 2 + meta["counts"]["dropped"]
    assert meta["counts"]["stored"] == 3
    assert (first / "outcome.json").stat().st_mtime_ns == first_mtime  # seed 0 not re-planned
    assert not (out / "episodes" / ".tmp_ep_7.abc").exists()
    storage, meta = load_demos(out)
    data = storage[:]
    assert data["episode"].unique().tolist() == [0, 1, 2]
    assert sorted(set(data["seed"].tolist())) == meta["seeds"]
    # episodes are contiguous blocks, each ending with done
    ends = data["next", "done"].squeeze(-1).nonzero().squeeze(-1)
    assert ends.tolist() == [int((data["episode"] <= e).nonzero().max()) for e in range(3)]
    rb = make_demo_replay_buffer(storage, seq_len=8, num_sequences=32)
    batch = rb.sample()
    assert (batch["episode"] == batch["episode"][:, :1]).all()

    # asking again for no more episodes plans nothing, and settings must match
    again = generate_demos(TASK, 2, out, workers=0, progress=False)
    assert again["last_run"]["new_attempts"] == 0 and again["counts"]["stored"] == 2
    with pytest.raises(ValueError, match="different settings"):
        generate_demos(TASK, 2, out, control_mode="pd_ee_delta_pose", workers=0)


@pytest.mark.sim
def test_cli_run_on_a_finished_set(one_demo: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "pickcube"
    shutil.copytree(one_demo, out)
    parser = argparse.ArgumentParser()
    demos_mod.add_arguments(parser)
    args = parser.parse_args(
        ["--task", TASK, "--num-episodes", "1", "--out", str(out), "--workers", "0"]
    )
    assert demos_mod.run(args) == 0
    assert "stored 1/1 episodes" in capsys.readouterr().out


@pytest.mark.sim
@pytest.mark.slow
def test_rgb_episode_has_front_and_wrist_images(tmp_path: Path) -> None:
    meta = generate_demos(
        TASK, 1, tmp_path, obs_mode="rgb", image_size=32, progress=False, workers=0
    )
    assert meta["robot_uids"] == "panda_wristcam"
    storage, _ = load_demos(tmp_path)
    data = storage[:]
    n = len(storage)
    for key in ("image", "wrist_image"):
        image = data["observation", key]
        assert image.dtype == torch.uint8 and image.shape == (n, 3, 32, 32)
        assert image.float().std() > 0
    assert not torch.equal(data["observation", "image"], data["observation", "wrist_image"])
    assert data["next", "success"][-1].item()


# ------------------------------------------------------------------------------ LeRobot
def _write_lerobot(
    root: Path,
    *,
    version: str,
    lengths: list[int],
    cameras: tuple[str, str] = ("front", "wrist"),
    state_dim: int = 3,
    action_dim: int = 2,
    tasks: tuple[str, str] = ("pick up the cube", "push the cube"),
) -> dict[str, torch.Tensor]:
    """A tiny LeRobot dataset in the documented on-disk layout (v2.1 or v3.0).

    ``cameras`` names the (PNG-in-parquet, MP4) camera features ``observation.images.<name>``.

    v2.1: one parquet per episode, a PNG "image" feature in the parquet, an MP4 "video" feature
    (one file per episode), tasks.jsonl / episodes.jsonl. v3.0: one parquet for all episodes,
    one MP4 for all episodes, tasks.parquet and episodes/*.parquet with video timestamps.
    """
    pa = pytest.importorskip("pyarrow")
    pq = pytest.importorskip("pyarrow.parquet")
    import cv2
    import numpy as np

    fps, side = 10, 16
    total = sum(lengths)
    gen = torch.Generator().manual_seed(0)
    state = torch.randn(total, state_dim, generator=gen)
    action = torch.randn(total, action_dim, generator=gen)
    front = torch.randint(0, 255, (total, side, side, 3), dtype=torch.uint8, generator=gen)
    wrist_level = torch.arange(total) * 7 % 250  # flat grey frames survive lossy coding
    episode = torch.cat([torch.full((n,), i) for i, n in enumerate(lengths)])
    frame = torch.cat([torch.arange(n) for n in lengths])
    tasks = list(tasks)
    front_key, wrist_key = (f"observation.images.{c}" for c in cameras)
    task_index = episode % 2
    features = {
        "observation.state": {"dtype": "float32", "shape": [state_dim]},
        "action": {"dtype": "float32", "shape": [action_dim]},
        front_key: {"dtype": "image", "shape": [side, side, 3]},
        wrist_key: {"dtype": "video", "shape": [side, side, 3]},
        "timestamp": {"dtype": "float32", "shape": [1]},
        "frame_index": {"dtype": "int64", "shape": [1]},
        "episode_index": {"dtype": "int64", "shape": [1]},
        "index": {"dtype": "int64", "shape": [1]},
        "task_index": {"dtype": "int64", "shape": [1]},
    }

    def rows(sel: torch.Tensor) -> Any:
        return pa.table(
            {
                "observation.state": state[sel].tolist(),
                "action": action[sel].tolist(),
                front_key: [
                    {"bytes": cv2.imencode(".png", f.numpy()[..., ::-1])[1].tobytes(), "path": None}
                    for f in front[sel]
                ],
                "timestamp": (frame[sel].float() / fps).tolist(),
                "frame_index": frame[sel].tolist(),
                "episode_index": episode[sel].tolist(),
                "index": torch.nonzero(sel).squeeze(-1).tolist(),
                "task_index": task_index[sel].tolist(),
            }
        )

    def write_video(path: Path, levels: torch.Tensor) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (side, side))
        for level in levels.tolist():
            writer.write(np.full((side, side, 3), level, np.uint8))
        writer.release()

    (root / "meta").mkdir(parents=True)
    info = {"codebase_version": version, "fps": fps, "robot_type": "toy", "features": features}
    if version.startswith("v2"):
        info["chunks_size"] = 1000
        info["data_path"] = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
        info["video_path"] = (
            "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"
        )
        for i in range(len(lengths)):
            sel = episode == i
            path = root / f"data/chunk-000/episode_{i:06d}.parquet"
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(rows(sel), path)
            write_video(
                root / f"videos/chunk-000/{wrist_key}/episode_{i:06d}.mp4",
                wrist_level[sel],
            )
        (root / "meta/tasks.jsonl").write_text(
            "".join(json.dumps({"task_index": i, "task": t}) + "\n" for i, t in enumerate(tasks))
        )
        (root / "meta/episodes.jsonl").write_text(
            "".join(
                json.dumps({"episode_index": i, "tasks": [tasks[i % 2]], "length": n}) + "\n"
                for i, n in enumerate(lengths)
            )
        )
    else:
        info["data_path"] = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
        info["video_path"] = "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
        path = root / "data/chunk-000/file-000.parquet"
        path.parent.mkdir(parents=True)
        pq.write_table(rows(torch.ones(total, dtype=torch.bool)), path)
        write_video(root / f"videos/{wrist_key}/chunk-000/file-000.mp4", wrist_level)
        pq.write_table(
            pa.table({"task_index": [0, 1]}).append_column("__index_level_0__", [tasks]),
            root / "meta/tasks.parquet",
        )
        starts = torch.tensor([0, *lengths]).cumsum(0)[:-1]
        key = f"videos/{wrist_key}"
        (root / "meta/episodes/chunk-000").mkdir(parents=True)
        pq.write_table(
            pa.table(
                {
                    "episode_index": list(range(len(lengths))),
                    "length": lengths,
                    f"{key}/chunk_index": [0] * len(lengths),
                    f"{key}/file_index": [0] * len(lengths),
                    f"{key}/from_timestamp": (starts.float() / fps).tolist(),
                }
            ),
            root / "meta/episodes/chunk-000/file-000.parquet",
        )
    (root / "meta/info.json").write_text(json.dumps(info))
    return {"state": state, "action": action, "front": front, "wrist": wrist_level, "ep": episode}


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_convert_local_lerobot_dataset(tmp_path: Path, version: str) -> None:
    from mpcot_rl.collectors import convert_lerobot

    lengths = [5, 7, 4]
    truth = _write_lerobot(tmp_path / "lerobot", version=version, lengths=lengths)
    meta = convert_lerobot(tmp_path / "lerobot", tmp_path / "demos", control_mode="toy_delta")
    assert meta["source"] == "lerobot" and meta["num_episodes"] == 3
    assert meta["obs_mode"] == "rgb" and meta["image_size"] == 16
    assert meta["control_mode"] == "toy_delta"
    storage, meta = load_demos(tmp_path / "demos")  # the same loader as generated demos
    data = storage[:]
    assert len(storage) == sum(lengths)
    assert torch.equal(data["episode"], truth["ep"])
    torch.testing.assert_close(data["observation", "state"].clone(), truth["state"])
    torch.testing.assert_close(data["action"].clone(), truth["action"])
    # PNG is lossless; the MP4 frames are flat grey levels, recovered up to coding noise
    assert torch.equal(data["observation", "image"], truth["front"].permute(0, 3, 1, 2))
    wrist = data["observation", "wrist_image"].float().mean(dim=(1, 2, 3))
    assert (wrist - truth["wrist"].float()).abs().max() < 6
    done = data["next", "done"].squeeze(-1)
    assert done.nonzero().squeeze(-1).tolist() == [4, 11, 15]
    texts = data.get("language_instruction").tolist()
    assert texts[0] == "pick up the cube" and texts[5] == "push the cube"
    rb = make_demo_replay_buffer(storage, seq_len=4, num_sequences=8)
    batch = rb.sample()
    assert (batch["episode"] == batch["episode"][:, :1]).all()
    # the command line does the same; an existing set needs --overwrite
    args = ["--from-lerobot", str(tmp_path / "lerobot"), "--out", str(tmp_path / "demos")]
    parser = argparse.ArgumentParser()
    demos_mod.add_arguments(parser)
    with pytest.raises(ValueError, match="overwrite"):
        demos_mod.run(parser.parse_args(args))
    assert demos_mod.run(parser.parse_args([*args, "--overwrite"])) == 0


def test_convert_lerobot_errors(tmp_path: Path) -> None:
    from mpcot_rl.collectors import convert_lerobot

    with pytest.raises(FileNotFoundError):
        convert_lerobot(tmp_path / "nowhere", tmp_path / "out")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFormatError, match="not a LeRobot dataset"):
        convert_lerobot(tmp_path / "empty", tmp_path / "out")


@pytest.mark.sim
@pytest.mark.slow
def test_failed_plans_are_dropped_counted_and_not_retried(tmp_path: Path) -> None:
    # PegInsertionSide's planner fails on seeds 0 and 1 (and succeeds on seed 2) on physx_cpu
    from mpcot_rl.collectors.demos import NoDemonstrationsError

    with pytest.raises(NoDemonstrationsError, match=r"2 seeds dropped: \{'plan_failed': 2\}"):
        generate_demos("PegInsertionSide", 1, tmp_path, workers=0, max_attempts=2, progress=False)
    for seed in (0, 1):
        failed = json.loads((tmp_path / "episodes" / f"failed_{seed}.json").read_text())
        assert failed["reason"] == "plan_failed" and not failed["ok"]
    stamp = (tmp_path / "episodes" / "failed_0.json").stat().st_mtime_ns
    # a resumed run counts the earlier attempts: no budget left, nothing is planned again
    with pytest.raises(NoDemonstrationsError):
        generate_demos("PegInsertionSide", 1, tmp_path, workers=0, max_attempts=2, progress=False)
    assert (tmp_path / "episodes" / "failed_0.json").stat().st_mtime_ns == stamp
    assert not (tmp_path / "storage").exists()


@pytest.mark.parametrize("version", ["v2.1", "v3.0"])
def test_convert_a_libero_set_in_lerobot_format(tmp_path: Path, version: str) -> None:
    """LIBERO's LeRobot layout: ``observation.images.image`` (agent view) and
    ``observation.images.wrist_image``, the 8-D state, 7-D delta-EE actions, task strings; the
    converted set has the keys and widths :class:`mpcot_rl.envs.LiberoEnv` gives."""
    from mpcot_rl.collectors import convert_lerobot

    tasks = (
        "pick up the alphabet soup and place it in the basket",
        "pick up the cream cheese and place it in the basket",
    )
    truth = _write_lerobot(
        tmp_path / "libero",
        version=version,
        lengths=[6, 3],
        cameras=("image", "wrist_image"),
        state_dim=8,
        action_dim=7,
        tasks=tasks,
    )
    meta = convert_lerobot(
        tmp_path / "libero", tmp_path / "demos", task="libero_object", control_mode="libero_osc"
    )
    assert meta["num_episodes"] == 2 and meta["obs_mode"] == "rgb"
    assert meta["task"] == "libero_object" and meta["control_mode"] == "libero_osc"
    data = load_demos(tmp_path / "demos")[0][:]
    assert data["observation", "state"].shape == (9, 8) and data["action"].shape == (9, 7)
    torch.testing.assert_close(data["action"].clone(), truth["action"])
    # the agent view is "image", the wrist camera "wrist_image", as LiberoEnv names them
    assert torch.equal(data["observation", "image"], truth["front"].permute(0, 3, 1, 2))
    wrist = data["observation", "wrist_image"].float().mean(dim=(1, 2, 3))
    assert (wrist - truth["wrist"].float()).abs().max() < 6
    texts = data.get("language_instruction").tolist()
    assert texts[0] == tasks[0] and texts[6] == tasks[1]
    assert data["next", "done"].squeeze(-1).nonzero().squeeze(-1).tolist() == [5, 8]


def test_a_policy_trains_on_a_libero_set_and_fits_the_protocol_runner(tmp_path: Path) -> None:
    """``mpcot train experiment=libero_cpu`` on a converted LIBERO set: the loss reads LIBERO's
    OSC action convention (no ManiSkill registry entry), and the checkpoint is one the LIBERO
    protocol runner accepts (8-D state, 7-D actions, both cameras, no state history)."""
    from mpcot_rl import training
    from mpcot_rl.collectors import convert_lerobot
    from mpcot_rl.libero_eval import _load_actor

    _write_lerobot(
        tmp_path / "libero",
        version="v3.0",
        lengths=[20, 18, 19],
        cameras=("image", "wrist_image"),
        state_dim=8,
        action_dim=7,
        tasks=(
            "pick up the alphabet soup and place it in the basket",
            "pick up the cream cheese and place it in the basket",
        ),
    )
    convert_lerobot(
        tmp_path / "libero", tmp_path / "demos", task="libero_object", control_mode="libero_osc"
    )
    cfg = training.load_config(
        [
            "experiment=libero_cpu",
            f"data.path={tmp_path / 'demos'}",
            f"out_dir={tmp_path / 'run'}",
            "optim.steps=2",
            "optim.decay_steps=2",
            "optim.batch_size=4",
            "checkpoint.every=2",
            "policy.dim=16",
            "policy.backbone_hidden=16",
            "policy.head_hidden=16",
            "policy.conv_channels=[4,8]",
            "num_threads=1",
        ]
    )
    result = training.train(cfg, show_progress=False)
    _, needs = _load_actor(str(result.policy_path), None, None)
    assert needs == {"image_size": 64, "wrist": True}
    task = json.loads((result.policy_path / "task.json").read_text())
    assert task["task"] == "libero_object" and task["control_mode"] == "libero_osc"
