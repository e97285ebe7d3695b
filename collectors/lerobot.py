"""Convert a local LeRobot dataset folder into a demo set (same storage and loader as ours).

LeRobot's on-disk format (v2.x and v3.x) keeps per-frame columns in Parquet files under
``data/``, camera streams either inside the Parquet files (``"image"`` features: PNG/JPEG bytes)
or as MP4 files under ``videos/`` (``"video"`` features), and metadata under ``meta/``
(``info.json``; tasks in ``tasks.jsonl`` (v2) or ``tasks.parquet`` (v3); per-episode rows in
``episodes.jsonl`` (v2) or ``episodes/*.parquet`` (v3)).

The columns are read with ``pyarrow`` (an optional dependency: ``pip install pyarrow``; TorchRL's
own LeRobot reader needs the ``datasets`` package and a hub snapshot, neither of which is
available offline) and mapped to the canonical VLA keys by TorchRL's
``torchrl.data.datasets.lerobot.lerobot_columns_to_tensordict`` (``observation.state`` ->
``("observation", "state")``, ``task`` -> ``"language_instruction"``, ``episode_index`` ->
``"episode"``, ``frame_index`` -> ``"frame"``, ``next.*`` -> ``("next", ...)``), with the cameras
mapped to ``("observation", "image")`` / ``("observation", "wrist_image")``. Episode ids are
renumbered 0..E-1, and ``("next", "done")`` is derived from the episode ends when the dataset has
none. Videos are decoded with OpenCV's FFmpeg backend (codecs it lacks, e.g. AV1 in some builds,
raise a clear error).

Examples:
    >>> from mpcot_rl.collectors.lerobot import lerobot_camera_map
    >>> cams = lerobot_camera_map(["observation.images.top", "observation.images.wrist"])
    >>> cams["observation.images.top"], cams["observation.images.wrist"]
    (('observation', 'image'), ('observation', 'wrist_image'))
"""

from __future__ import annotations

import json
import logging
import os
import shutil
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tensordict import NonTensorStack, TensorDict

from mpcot_rl.collectors.storage import (
    METADATA_FILE,
    DemoFormatError,
    environment_versions,
    read_metadata,
    write_demo_set,
)

__all__ = ["convert_lerobot", "lerobot_camera_map"]

logger = logging.getLogger(__name__)

_IMAGE_PREFIX = "observation.images."
_WRIST_WORDS = ("wrist", "hand", "gripper", "eye_in_hand")
_DROP = ("index", "task_index")


def lerobot_camera_map(
    cameras: Sequence[str], camera_keys: Mapping[str, str] | None = None
) -> dict[str, tuple[str, str]]:
    """Which LeRobot camera column becomes ``("observation", "image")`` / ``"wrist_image"``.

    Args:
        cameras: LeRobot camera feature names (``observation.images.<name>``).
        camera_keys: explicit mapping ``{feature name: "image" | "wrist_image" | other}``
            (cameras it leaves out keep TorchRL's default ``("observation", "image", <name>)``).
            ``None``: a single camera becomes ``"image"``; of two cameras, the one named like
            a wrist/hand camera becomes ``"wrist_image"`` and the other ``"image"``.

    Returns:
        ``{feature name: ("observation", key)}``.

    Raises:
        ValueError: the cameras cannot be assigned without ``camera_keys``.
    """
    if camera_keys is not None:
        unknown = set(camera_keys) - set(cameras)
        if unknown:
            raise ValueError(f"camera_keys names unknown cameras {sorted(unknown)}; have {cameras}")
        return {name: ("observation", key) for name, key in camera_keys.items()}
    if not cameras:
        return {}
    if len(cameras) == 1:
        return {cameras[0]: ("observation", "image")}
    wrist = [c for c in cameras if any(w in c[len(_IMAGE_PREFIX) :] for w in _WRIST_WORDS)]
    if len(cameras) == 2 and len(wrist) == 1:
        front = next(c for c in cameras if c != wrist[0])
        return {front: ("observation", "image"), wrist[0]: ("observation", "wrist_image")}
    raise ValueError(
        f"cannot tell the front and wrist cameras apart among {list(cameras)}; pass "
        "camera_keys={'observation.images.<name>': 'image' | 'wrist_image', ...}"
    )


def _require_pyarrow() -> Any:
    try:
        import pyarrow.parquet as pq
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(
            "reading LeRobot datasets needs pyarrow (`pip install 'pyarrow<22'`; pyarrow 22+ "
            "needs numpy 2, which this project cannot use)"
        ) from err
    return pq


def _read_jsonl(path: Path) -> list[dict[str, Any]]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


class _LocalLeRobot:
    """The pieces of a local LeRobot folder this converter needs."""

    def __init__(self, root: Path) -> None:
        if not root.exists():
            raise FileNotFoundError(f"LeRobot dataset {str(root)!r} does not exist")
        info_path = root / "meta" / "info.json"
        if not info_path.is_file():
            raise DemoFormatError(
                f"{str(root)!r} is not a LeRobot dataset: no meta/info.json (expected the "
                "LeRobot v2.x/v3.x layout with meta/, data/ and optionally videos/)"
            )
        self.pq = _require_pyarrow()
        self.root = root
        self.info = json.loads(info_path.read_text())
        version = str(self.info.get("codebase_version", "v2.0")).lstrip("v")
        self.version = version
        self.major = int(version.split(".")[0])
        self.fps = float(self.info.get("fps", 0) or 0)
        self.features: dict[str, dict[str, Any]] = self.info.get("features", {})
        files = sorted((root / "data").rglob("*.parquet"))
        if not files:
            raise DemoFormatError(f"LeRobot dataset {str(root)!r} has no data/**/*.parquet files")
        import pyarrow as pa

        table = pa.concat_tables([self.pq.read_table(f) for f in files], promote_options="default")
        if "index" in table.column_names:
            table = table.sort_by("index")
        elif {"episode_index", "frame_index"} <= set(table.column_names):
            table = table.sort_by([("episode_index", "ascending"), ("frame_index", "ascending")])
        self.table = table
        self.episodes = self._episodes()
        self.tasks = self._tasks()

    def _episodes(self) -> list[dict[str, Any]]:
        meta = self.root / "meta"
        if (meta / "episodes").is_dir():
            rows: list[dict[str, Any]] = []
            for f in sorted((meta / "episodes").rglob("*.parquet")):
                rows.extend(self.pq.read_table(f).to_pylist())
        elif (meta / "episodes.jsonl").is_file():
            rows = _read_jsonl(meta / "episodes.jsonl")
        else:
            rows = []
        return sorted(rows, key=lambda r: int(r["episode_index"]))

    def _tasks(self) -> dict[int, str]:
        meta = self.root / "meta"
        if (meta / "tasks.parquet").is_file():
            out = {}
            for row in self.pq.read_table(meta / "tasks.parquet").to_pylist():
                text = row.get("task", row.get("__index_level_0__"))
                if row.get("task_index") is not None and isinstance(text, str):
                    out[int(row["task_index"])] = text
            return out
        if (meta / "tasks.jsonl").is_file():
            return {int(r["task_index"]): str(r["task"]) for r in _read_jsonl(meta / "tasks.jsonl")}
        return {}

    def column(self, name: str) -> Any:
        return self.table.column(name)

    def video_frames(self, key: str) -> torch.Tensor:
        """All frames of a video feature in dataset (episode-major) order, uint8 [N, 3, H, W]."""
        template = self.info.get("video_path")
        if not template:
            raise DemoFormatError(f"meta/info.json has no video_path for video feature {key!r}")
        if not self.episodes:
            raise DemoFormatError("video features need the per-episode metadata (meta/episodes)")
        cache: dict[str, np.ndarray] = {}
        chunks = []
        for row in self.episodes:
            ep, length = int(row["episode_index"]), int(row["length"])
            if self.major >= 3:
                path = template.format(
                    video_key=key,
                    chunk_index=int(row[f"videos/{key}/chunk_index"]),
                    file_index=int(row[f"videos/{key}/file_index"]),
                )
                start = round(float(row.get(f"videos/{key}/from_timestamp", 0.0)) * self.fps)
            else:
                chunk = ep // int(self.info.get("chunks_size", 1000))
                path = template.format(episode_chunk=chunk, video_key=key, episode_index=ep)
                start = 0
            if path not in cache:
                cache = {path: _decode_video(self.root / path)}  # keep one file in memory
            frames = cache[path][start : start + length]
            if len(frames) != length:
                raise DemoFormatError(
                    f"{path}: expected {length} frames from frame {start} for episode {ep}, "
                    f"decoded {len(frames)}"
                )
            chunks.append(frames)
        return torch.from_numpy(np.concatenate(chunks)).permute(0, 3, 1, 2).contiguous()


def _decode_video(path: Path) -> np.ndarray:
    import cv2

    if not path.is_file():
        raise DemoFormatError(f"video file {str(path)!r} is missing")
    cap = cv2.VideoCapture(str(path))
    frames = []
    try:
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            frames.append(cv2.cvtColor(frame, cv2.COLOR_BGR2RGB))
    finally:
        cap.release()
    if not frames:
        raise DemoFormatError(
            f"OpenCV decoded no frame from {str(path)!r} (codec unsupported by its FFmpeg build, "
            "e.g. AV1? re-encode the videos with H.264)"
        )
    return np.stack(frames)


def _decode_images(values: list[Any], root: Path) -> torch.Tensor:
    import cv2

    frames = []
    for value in values:
        data = value.get("bytes") if isinstance(value, dict) else value
        if data is None and isinstance(value, dict) and value.get("path"):
            data = (root / value["path"]).read_bytes()
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise DemoFormatError("an image cell could not be decoded (expected PNG/JPEG bytes)")
        frames.append(cv2.cvtColor(image, cv2.COLOR_BGR2RGB))
    return torch.from_numpy(np.stack(frames)).permute(0, 3, 1, 2).contiguous()


def _numeric(column: Any, dtype: str | None) -> torch.Tensor:
    array = np.asarray(column.to_pylist())
    if dtype in ("float32", "float64", "float16"):
        array = array.astype(np.float32)
    elif dtype == "bool":
        array = array.astype(bool)
    return torch.from_numpy(np.ascontiguousarray(array))


def convert_lerobot(
    src: str | os.PathLike[str],
    out: str | os.PathLike[str],
    *,
    task: str | None = None,
    control_mode: str | None = None,
    instruction: str | None = None,
    camera_keys: Mapping[str, str] | None = None,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Convert the LeRobot dataset folder ``src`` into a demo set at ``out``.

    The result loads with :func:`mpcot_rl.collectors.load_demos` and samples with
    :func:`mpcot_rl.collectors.make_demo_replay_buffer` exactly like generated demos.

    Args:
        src: local LeRobot dataset folder (``meta/info.json``, ``data/``, ``videos/``).
        out: demo-set folder to write.
        task: task name for the metadata (default: the dataset's first task text).
        control_mode: what the actions mean, for the metadata (default ``"unknown"``).
        instruction: override the per-frame instruction (default: the dataset's task text).
        camera_keys: ``{"observation.images.<name>": "image" | "wrist_image" | ...}``
            (default: see :func:`lerobot_camera_map`).
        overwrite: replace an existing demo set at ``out``.

    Returns:
        The written metadata.

    Raises:
        FileNotFoundError: ``src`` does not exist.
        DemoFormatError: ``src`` is not a LeRobot dataset, or its videos cannot be decoded.
        ImportError: pyarrow is not installed.
        ValueError: ``out`` holds something else, or the cameras cannot be assigned.
    """
    from torchrl.data.datasets.lerobot import lerobot_columns_to_tensordict

    src, out = Path(src), Path(out)
    ds = _LocalLeRobot(src)
    _prepare(out, overwrite)

    names = ds.table.column_names
    cameras = [
        k
        for k, f in ds.features.items()
        if f.get("dtype") in ("image", "video") and (k in names or f.get("dtype") == "video")
    ]
    key_map: dict[str, Any] = dict(lerobot_camera_map(cameras, camera_keys))
    columns: dict[str, Any] = {}
    for name in names:
        if name in _DROP:
            continue
        feature = ds.features.get(name, {})
        dtype = feature.get("dtype")
        if dtype == "image":
            columns[name] = _decode_images(ds.column(name).to_pylist(), src)
        elif dtype == "string" or name == "task":
            columns[name] = [str(v) for v in ds.column(name).to_pylist()]
        else:
            columns[name] = _numeric(ds.column(name), dtype)
    for name in cameras:
        if ds.features[name].get("dtype") == "video":
            columns[name] = ds.video_frames(name)
    n = ds.table.num_rows
    if instruction is not None:
        columns["task"] = [instruction] * n
    elif "task" not in columns and "task_index" in names and ds.tasks:
        columns["task"] = [ds.tasks[int(i)] for i in ds.column("task_index").to_pylist()]
    for required in ("action", "episode_index"):
        if required not in columns:
            raise DemoFormatError(f"LeRobot dataset {str(src)!r} has no {required!r} column")

    td = lerobot_columns_to_tensordict(columns, key_map=key_map)
    td = _complete(td)
    texts = td.get("language_instruction").tolist() if "task" in columns else []
    images = [k for k in (("observation", "image"), ("observation", "wrist_image")) if k in td]
    state = td.get(("observation", "state"), None)
    lengths = torch.bincount(td.get("episode")).tolist()
    num_episodes = len(lengths)
    meta = {
        "source": "lerobot",
        "lerobot": {
            "root": str(src.resolve()),
            "codebase_version": ds.info.get("codebase_version"),
            "robot_type": ds.info.get("robot_type"),
            "fps": ds.fps,
            "cameras": {k: "/".join(v) for k, v in key_map.items()},
        },
        "task": task or (texts[0] if texts else src.name),
        "instruction": texts[0] if texts else None,
        "obs_mode": "rgb" if images else "state",
        "control_mode": control_mode or "unknown",
        "image_size": int(td.get(images[0]).shape[-1]) if images else None,
        "state_dim": int(state.shape[-1]) if state is not None else None,
        "action_dim": int(td.get("action").shape[-1]),
        "num_episodes": num_episodes,
        "counts": {
            "requested": num_episodes,
            "stored": num_episodes,
            "attempted": num_episodes,
            "planned_ok": num_episodes,
            "dropped": 0,
            "dropped_by_reason": {},
        },
        "seeds": [],
        "episode_length": {
            "mean": sum(lengths) / num_episodes,
            "min": min(lengths),
            "max": max(lengths),
        },
        "versions": environment_versions(),
    }
    write_demo_set(out, td, meta)
    return read_metadata(out)


def _prepare(out: Path, overwrite: bool) -> None:
    if not out.exists() or not any(out.iterdir()):
        return
    if not (out / METADATA_FILE).is_file():
        raise ValueError(f"{str(out)!r} is not empty and not a demo set; choose another out")
    if not overwrite:
        raise ValueError(f"{str(out)!r} already holds a demo set; pass overwrite=True to replace")
    read_metadata(out)  # only ever delete one of ours
    shutil.rmtree(out)


def _complete(td: TensorDict) -> TensorDict:
    """Contiguous episode ids, int64 frames, float32 actions, done flags, ``is_init``."""
    n = td.shape[0]
    episode = td.get("episode").reshape(n).long()
    _, episode = torch.unique_consecutive(episode, return_inverse=True)
    td.set("episode", episode)
    frame = td.get("frame", None)
    if frame is None:
        starts = torch.ones(n, dtype=torch.bool)
        starts[1:] = episode[1:] != episode[:-1]
        index = torch.arange(n)
        first = torch.cummax(torch.where(starts, index, torch.zeros_like(index)), 0).values
        frame = index - first
    td.set("frame", frame.reshape(n).long())
    td.set("action", td.get("action").float())
    state = td.get(("observation", "state"), None)
    if state is not None:
        td.set(("observation", "state"), state.float())
    last = torch.ones(n, 1, dtype=torch.bool)
    last[:-1, 0] = episode[1:] != episode[:-1]
    done = td.get(("next", "done"), None)
    done = last if done is None else done.reshape(n, 1).bool() | last
    td.set(("next", "done"), done)
    if td.get(("next", "terminated"), None) is None:
        td.set(("next", "terminated"), done.clone())
    if td.get(("next", "truncated"), None) is None:
        td.set(("next", "truncated"), torch.zeros(n, 1, dtype=torch.bool))
    reward = td.get(("next", "reward"), None)
    if reward is not None:
        td.set(("next", "reward"), reward.reshape(n, 1).float())
    td.set("is_init", (td.get("frame") == 0)[:, None])
    instruction = td.get("language_instruction", None)
    if instruction is not None and not isinstance(instruction, NonTensorStack):
        td.set("language_instruction", NonTensorStack.from_list(list(instruction.tolist())))
    return td
