"""Image demonstrations rendered from state demonstrations (``mpcot demos --render-from``).

The simulator tests generate two PickCube state demos (robot ``panda``) and render them with the
rgb robot (``panda_wristcam``, same state size) at 32 px; short truncated copies of the set keep
the resume, error and CLI tests quick.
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
    RenderMismatchError,
    generate_demos,
    load_demos,
    render_demos,
    write_demo_set,
)
from mpcot_rl.collectors import demos as demos_mod
from mpcot_rl.collectors import render as render_mod

TASK = "PickCube"
SIZE = 32
CAMERAS = ("image", "wrist_image")


# ------------------------------------------------------------------------------ no simulator
def test_normalize_cameras() -> None:
    assert render_mod.normalize_cameras(["wrist_image", "image", "image"]) == CAMERAS
    assert render_mod.normalize_cameras("wrist_image") == ("wrist_image",)
    with pytest.raises(ValueError, match="unknown camera"):
        render_mod.normalize_cameras(["image", "depth"])
    with pytest.raises(ValueError, match="at least one camera"):
        render_mod.normalize_cameras([])


def test_episode_bounds() -> None:
    assert render_mod.episode_bounds(torch.tensor([3, 3, 1, 1, 1, 2])) == [(0, 2), (2, 5), (5, 6)]
    assert render_mod.episode_bounds(torch.tensor([], dtype=torch.int64)) == []
    with pytest.raises(ValueError, match="contiguous"):
        render_mod.episode_bounds(torch.tensor([0, 1, 0]))


def test_state_layout_follows_maniskill_flattening() -> None:
    from mani_skill.utils.common import flatten_state_dict

    obs = {
        "agent": {"qpos": torch.randn(1, 9), "qvel": torch.randn(1, 9)},
        "extra": {"is_grasped": torch.ones(1, dtype=torch.bool), "goal_pos": torch.randn(1, 3)},
        "empty": {},
    }
    layout = render_mod.state_layout(obs)
    assert layout == [
        ("agent/qpos", 0, 9),
        ("agent/qvel", 9, 18),
        ("extra/is_grasped", 18, 19),
        ("extra/goal_pos", 19, 22),
    ]
    flat = flatten_state_dict(obs, use_torch=True)
    assert flat.shape[-1] == layout[-1][2]
    torch.testing.assert_close(flat[0, 19:22], obs["extra"]["goal_pos"][0])


def test_cli_options() -> None:
    parser = argparse.ArgumentParser()
    demos_mod.add_arguments(parser)
    args = parser.parse_args(["--render-from", "a", "--out", "b", "--image-size", "64"])
    assert args.render_from == Path("a") and args.image_size == 64
    assert args.cameras == list(CAMERAS) and not args.allow_robot_mismatch
    args = parser.parse_args(["--out", "b", "--cameras", "wrist_image"])
    assert args.render_from is None and args.cameras == ["wrist_image"]


def _toy_set(root: Path, extra: dict | None = None) -> Path:
    steps = TensorDict(
        {
            "episode": torch.zeros(3, dtype=torch.int64),
            "seed": torch.zeros(3, dtype=torch.int64),
            "action": torch.zeros(3, 4),
            ("observation", "state"): torch.zeros(3, 42),
            **(extra or {}),
        },
        batch_size=[3],
    )
    write_demo_set(root, steps, {"task": TASK, "obs_mode": "state", "robot_uids": "panda"})
    return root


def test_refuses_sets_without_states_and_bad_targets(tmp_path: Path) -> None:
    src = _toy_set(tmp_path / "nostate")
    with pytest.raises(ValueError, match="sim_state"):
        render_demos(src, tmp_path / "out", progress=False)
    src = _toy_set(tmp_path / "toy", {("privileged", "sim_state"): torch.zeros(3, 70)})
    with pytest.raises(ValueError, match="must differ"):
        render_demos(src, src, progress=False)
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(ValueError, match="not a rendered demo set"):
        render_demos(src, foreign, allow_robot_mismatch=True, progress=False)
    with pytest.raises(ValueError, match="image_size"):
        render_demos(src, tmp_path / "out", image_size=8, progress=False)
    # the recording's robot (panda) is not the rgb robot (panda_wristcam): refused by default
    with pytest.raises(ValueError, match="allow_robot_mismatch"):
        render_demos(src, tmp_path / "out", progress=False)


# ------------------------------------------------------------------------------ simulator
@pytest.fixture(scope="module")
def state_demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two PickCube state-mode demos, generated in this process."""
    out = tmp_path_factory.mktemp("render") / "pickcube_state"
    generate_demos(TASK, 2, out, workers=0, progress=False)
    return out


@pytest.fixture(scope="module")
def rendered(state_demos: Path) -> Path:
    out = state_demos.parent / "pickcube_rgb"
    render_demos(
        state_demos, out, image_size=SIZE, workers=0, allow_robot_mismatch=True, progress=False
    )
    return out


def _subset(src: Path, dst: Path, frames: int, change: Any = None) -> Path:
    """A copy of ``src`` with each episode cut to its first ``frames`` steps."""
    storage, meta = load_demos(src)
    data = storage[:]
    keep = data["frame"] < frames
    steps = data[keep].clone()
    if change is not None:
        steps = change(steps)
    write_demo_set(dst, steps, {k: v for k, v in meta.items() if k != "num_episodes"})
    return dst


@pytest.mark.sim
@pytest.mark.slow
def test_rendered_set_matches_the_recording(state_demos: Path, rendered: Path) -> None:
    from mpcot_rl.envs import ManiSkillEnv

    src_storage, src_meta = load_demos(state_demos)
    storage, meta = load_demos(rendered)
    src, data = src_storage[:], storage[:]
    n = len(src)
    assert len(storage) == n == meta["num_steps"]
    assert meta["num_episodes"] == src_meta["num_episodes"] == 2
    assert data["episode"].unique().tolist() == [0, 1]
    # every key of the source, plus the two cameras and the source's state-mode vector; the
    # policy's state is the rgb-mode one: PickCube's qpos, qvel, is_grasped, TCP pose and goal
    # position, the first 29 of the 42 state-mode entries (checked below against an rgb env)
    assert set(meta["keys"]) == set(src_meta["keys"]) | {f"observation/{c}" for c in CAMERAS} | {
        "privileged/state"
    }
    for key in src.keys(include_nested=True, leaves_only=True):
        if key != ("observation", "state"):
            assert torch.equal(data[key], src[key]), key
    assert torch.equal(data["privileged", "state"], src["observation", "state"])
    assert torch.equal(data["observation", "state"], src["observation", "state"][:, :29])
    assert meta["state_dim"] == meta["render"]["visual_state_dim"] == 29
    assert len(meta["statistics"]["state"]["mean"]) == 29
    assert data.get("language_instruction").tolist() == src.get("language_instruction").tolist()
    for camera in CAMERAS:
        image = data["observation", camera]
        assert image.dtype == torch.uint8 and image.shape == (n, 3, SIZE, SIZE)
        assert (image.flatten(1).float().std(1) > 0).all()  # no constant frame
        assert not torch.equal(image[0], image[-1])  # the scene moves
    assert not torch.equal(data["observation", "image"], data["observation", "wrist_image"])
    assert meta["obs_mode"] == "rgb" and meta["state_obs_mode"] == "rgb"
    assert meta["image_size"] == SIZE and meta["cameras"] == list(CAMERAS)
    assert meta["rendered_from"]["path"] == str(state_demos.resolve())
    assert meta["rendered_from"]["robot_uids"] == "panda"
    assert meta["robot_uids"] == "panda_wristcam" and meta["render"]["robot_mismatch"]
    check = meta["render"]["restore_check"]
    assert check["max_abs_diff"] <= 1e-4 and check["not_compared"] == ["extra/is_grasped"]
    assert not (rendered / "episodes").exists()  # consolidated

    # independently: the restored state observation equals the stored one at every step, and
    # an rgb evaluation env shows the same pixels at the same state
    state_env = ManiSkillEnv(TASK, robot_uids="panda_wristcam", max_episode_steps=1000)
    rgb_env = ManiSkillEnv(TASK, obs_mode="rgb", image_size=SIZE, max_episode_steps=1000)
    grasp = 18  # PickCube's extra/is_grasped: from contact forces, which set_state cannot restore
    others = torch.arange(src["observation", "state"].shape[-1]) != grasp
    try:
        for t in range(n):
            if data["frame"][t] == 0:
                for env in (state_env, rgb_env):
                    env.set_seed(int(data["seed"][t]))
                    env.reset()
            sim_state = src["privileged", "sim_state"][t]
            obs = state_env.set_sim_state(sim_state)["observation", "state"]
            torch.testing.assert_close(
                obs[others], src["observation", "state"][t][others], atol=1e-4, rtol=0
            )
            if t % 8 == 0:
                td = rgb_env.set_sim_state(sim_state)
                for camera in CAMERAS:
                    assert torch.equal(td["observation", camera], data["observation", camera][t])
                torch.testing.assert_close(rgb_env.get_sim_state(), sim_state)
                # PickCube's rgb-mode state (qpos, qvel, is_grasped, TCP pose, goal position) is
                # the first 29 entries of the stored state-mode vector
                rgb_state = td["observation", "state"]
                assert rgb_state.shape == data["observation", "state"][t].shape == (29,)
                torch.testing.assert_close(
                    rgb_state[others[:29]], obs[:29][others[:29]], atol=1e-4, rtol=0
                )
                torch.testing.assert_close(
                    rgb_state[others[:29]],
                    data["observation", "state"][t][others[:29]],
                    atol=1e-4,
                    rtol=0,
                )
    finally:
        state_env.close()
        rgb_env.close()


@pytest.mark.sim
@pytest.mark.slow
def test_second_call_renders_nothing_and_settings_must_match(
    state_demos: Path, rendered: Path
) -> None:
    before = (rendered / "storage").stat().st_mtime_ns
    meta = render_demos(
        state_demos, rendered, image_size=SIZE, workers=0, allow_robot_mismatch=True
    )
    assert meta["render"]["last_run"]["new_episodes"] == 0
    assert meta["render"]["last_run"]["frames"] == 0
    assert meta["num_steps"] == len(load_demos(state_demos)[0])
    assert (rendered / "storage").stat().st_mtime_ns == before  # not rebuilt
    with pytest.raises(ValueError, match="different settings"):
        render_demos(state_demos, rendered, image_size=64, allow_robot_mismatch=True)


@pytest.mark.sim
@pytest.mark.slow
def test_interrupted_render_resumes_per_episode(
    state_demos: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    src = _subset(state_demos, tmp_path / "short", frames=6)
    out = tmp_path / "short_rgb"
    original = render_mod._EpisodeRenderer.render_episode
    calls: list[int] = []
    interrupt_at = [2]  # Ctrl-C while rendering the second episode

    def interrupted(self: Any, seed: int, *args: Any) -> Any:
        calls.append(seed)
        if len(calls) == interrupt_at[0]:
            raise KeyboardInterrupt
        return original(self, seed, *args)

    monkeypatch.setattr(render_mod._EpisodeRenderer, "render_episode", interrupted)
    with pytest.raises(KeyboardInterrupt):
        render_demos(src, out, image_size=SIZE, workers=0, allow_robot_mismatch=True)
    first = out / "episodes" / f"ep_{calls[0]}"
    assert (first / "record.json").is_file() and not (out / "storage").exists()
    calls.clear()
    interrupt_at[0] = -1  # the wrapper now only counts
    meta = render_demos(src, out, image_size=SIZE, workers=0, allow_robot_mismatch=True)
    assert meta["render"]["last_run"]["new_episodes"] == 1
    assert len(calls) == 1 and calls[0] != int(first.name[3:])  # only the missing episode
    assert meta["num_steps"] == 12 and meta["num_episodes"] == 2
    assert meta["render"]["episodes"][first.name[3:]]["frames"] == 6
    data = load_demos(out)[0][:]
    assert data["observation", "image"].shape == (12, 3, SIZE, SIZE)


@pytest.mark.sim
@pytest.mark.slow
def test_size_and_restore_mismatches_are_errors(state_demos: Path, tmp_path: Path) -> None:
    def pad(steps: TensorDict) -> TensorDict:
        sim_state = steps["privileged", "sim_state"]
        steps["privileged", "sim_state"] = torch.cat([sim_state, sim_state[:, :1]], dim=-1)
        return steps

    src = _subset(state_demos, tmp_path / "padded", frames=3, change=pad)
    with pytest.raises(RenderMismatchError, match=r"71 entries .* has 70"):
        render_demos(src, tmp_path / "a", image_size=SIZE, workers=0, allow_robot_mismatch=True)

    def corrupt(steps: TensorDict) -> TensorDict:
        steps["observation", "state"][2, 0] += 0.01  # qpos of joint 1 at the third step
        return steps

    src = _subset(state_demos, tmp_path / "corrupt", frames=3, change=corrupt)
    with pytest.raises(RenderMismatchError, match="step 2: the restored state observation"):
        render_demos(src, tmp_path / "b", image_size=SIZE, workers=0, allow_robot_mismatch=True)

    def reseed(steps: TensorDict) -> TensorDict:
        steps["seed"] += 1000  # another seed: another cube and goal position
        return steps

    src = _subset(state_demos, tmp_path / "reseeded", frames=3, change=reseed)
    with pytest.raises(RenderMismatchError, match=r"another scene .* outside the robot"):
        render_demos(src, tmp_path / "c", image_size=SIZE, workers=0, allow_robot_mismatch=True)


@pytest.mark.sim
@pytest.mark.slow
def test_the_recording_robot_needs_no_flag_but_has_no_wrist_camera(
    state_demos: Path, tmp_path: Path
) -> None:
    src = _subset(state_demos, tmp_path / "short", frames=3)
    meta = render_demos(
        src, tmp_path / "a", image_size=SIZE, cameras=("image",), robot_uids="panda", workers=0
    )
    assert not meta["render"]["robot_mismatch"] and meta["cameras"] == ["image"]
    with pytest.raises(ValueError, match=r"no camera for \['wrist_image'\]"):
        render_demos(src, tmp_path / "b", image_size=SIZE, robot_uids="panda", workers=0)


@pytest.mark.sim
@pytest.mark.slow
def test_cli_renders_only_the_cameras_asked_for(
    state_demos: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    src = _subset(state_demos, tmp_path / "short", frames=4)
    out = tmp_path / "front_only"
    parser = argparse.ArgumentParser()
    demos_mod.add_arguments(parser)
    argv = ["--render-from", str(src), "--out", str(out), "--image-size", str(SIZE)]
    argv += ["--cameras", "image", "--workers", "0", "--no-progress", "--allow-robot-mismatch"]
    assert demos_mod.run(parser.parse_args(argv)) == 0
    assert "2 episodes (8 steps) with image at 32 px" in capsys.readouterr().out
    _, meta = load_demos(out)
    assert "observation/image" in meta["keys"] and "observation/wrist_image" not in meta["keys"]
    assert json.loads((out / "render.json").read_text())["cameras"] == ["image"]
    shutil.rmtree(out)
    from mpcot_rl.cli import main

    assert main(["demos", "--render-from", str(src), "--out", str(out), "--no-progress"]) == 2
    assert "allow_robot_mismatch" in capsys.readouterr().err


def test_recording_robot_is_checked() -> None:
    with pytest.raises(ValueError, match="robot_uids must be a ManiSkill robot name"):
        generate_demos(TASK, 1, "/nonexistent/never", robot_uids="", progress=False)


@pytest.mark.sim
@pytest.mark.slow
def test_state_set_recorded_with_the_rgb_robot_renders_without_mismatch(tmp_path: Path) -> None:
    src = tmp_path / "state_wristcam"
    meta = generate_demos(TASK, 1, src, workers=0, robot_uids="panda_wristcam", progress=False)
    assert meta["robot_uids"] == "panda_wristcam" and meta["obs_mode"] == "state"
    out = tmp_path / "rgb"
    render_demos(src, out, image_size=SIZE, workers=0, progress=False)  # no mismatch flag
    rmeta = load_demos(out)[1]
    assert rmeta["rendered_from"]["robot_uids"] == "panda_wristcam"
    assert not rmeta["render"]["robot_mismatch"]
    assert rmeta["render"]["restore_check"]["max_abs_diff"] <= 1e-4


@pytest.mark.sim
@pytest.mark.slow
def test_rendered_state_is_what_an_rgb_env_gives_on_tasks_that_read_the_parsed_mode(
    tmp_path: Path,
) -> None:
    """PushCube (like PullCube, LiftPegUpright) asks ``obs_mode_struct.use_state``, not the
    mode string, whether to add the cube and goal poses: the rendered state must still be the
    25 entries an rgb env gives (it was the 35 state-mode ones, which ``policy.state_pad``
    then zero-padded at evaluation without a word)."""
    from mpcot_rl.envs import ManiSkillEnv

    src = tmp_path / "push_state"
    generate_demos("PushCube", 1, src, workers=0, robot_uids="panda_wristcam", progress=False)
    out = tmp_path / "push_rgb"
    render_demos(src, out, image_size=SIZE, workers=0, progress=False, cameras=["image"])
    storage, meta = load_demos(out)
    data = storage[:]
    rgb_env = ManiSkillEnv("PushCube", obs_mode="rgb", image_size=SIZE, cameras=["image"])
    try:
        rgb_env.set_seed(int(data["seed"][0]))
        rgb_env.reset()
        for t in (0, len(data) // 2, len(data) - 1):
            rgb_state = rgb_env.set_sim_state(data["privileged", "sim_state"][t])[
                "observation", "state"
            ]
            assert rgb_state.shape == data["observation", "state"][t].shape == (25,)
            torch.testing.assert_close(
                rgb_state, data["observation", "state"][t], atol=1e-4, rtol=0
            )
    finally:
        rgb_env.close()
    assert meta["state_dim"] == meta["render"]["visual_state_dim"] == 25
    assert data["privileged", "state"].shape[-1] == 35  # the state-mode vector stays privileged


@pytest.mark.sim
@pytest.mark.slow
def test_a_pixel_policy_trains_on_the_rendered_set_and_runs_in_an_rgb_env(
    rendered: Path, tmp_path: Path
) -> None:
    """The pixel path end to end: rendered set -> `mpcot train` (vision_language) -> rgb eval."""
    from mpcot_rl.evaluation import evaluate_checkpoint
    from mpcot_rl.policy import load_policy
    from mpcot_rl.training import load_config, train

    cfg = load_config(
        [
            "experiment=tiny_cpu",
            f"data.path={rendered}",
            "task.obs_mode=rgb",
            "policy.backbone=vision_language",
            f"policy.image_size={SIZE}",
            "policy.conv_channels=[8,8]",
            "policy.image_shift=2",
            "policy.state_features=null",
            "policy.state_history=false",
            "data.val_fraction=0",
            "optim.steps=4",
            "optim.batch_size=4",
            "eval.episodes=0",
            f"out_dir={tmp_path / 'run'}",
        ]
    )
    result = train(cfg, show_progress=False)
    policy = load_policy(result.policy_path)
    assert policy.config.backbone == "vision_language" and policy.config.image_shift == 2
    assert policy.config.state_dim == 29  # PickCube's rgb-mode state, as an rgb env gives it
    assert policy.config.observation_needs().obs_mode == "rgb"
    summary = evaluate_checkpoint(
        result.policy_path, episodes=1, workers=1, latency=False, show_progress=False
    )
    assert summary["episodes"] == 1 and 0.0 <= summary["success_once"] <= 1.0
