"""On-disk demonstration sets: a TorchRL memmap storage plus a metadata JSON.

A demonstration set is a folder::

    <root>/
      metadata.json      format tag, task, modes, counts, action/state statistics, seeds, versions
      storage/           TensorDict.memmap_ of every recorded step, flat batch [N]
      episodes/          (collection only) one memmap folder per finished episode, used to resume

``storage/`` holds one row per control step, episodes back to back in seed order, with the keys

======================================  ===================  ======================================
key                                     dtype / shape        meaning
======================================  ===================  ======================================
``"episode"``                           int64 []             0-based episode id (``SliceSampler``)
``"frame"``                             int64 []             step index inside the episode
``"seed"``                              int64 []             the episode's reset seed
``("observation", "state")``            float32 [S]          state vector (proprioception for rgb)
``("observation", "image")``            uint8 [3, H, W]      front camera (rgb only)
``("observation", "wrist_image")``      uint8 [3, H, W]      wrist camera (rgb only)
``"language_instruction"``              str (NonTensor)      the task's instruction
``"action"``                            float32 [A]          action taken at this step
``"is_init"``                           bool [1]             first step of an episode
``("next", "reward")``                  float32 [1]          reward of the transition
``("next", "success")``                 bool [1]             task success after the action
``("next", "terminated")``              bool [1]             last step of a (successful) demo
``("next", "truncated")``               bool [1]             always False (demos are never cut)
``("next", "done")``                    bool [1]             terminated or truncated
``("privileged", "sim_state")``         float32 [D]          flattened ``get_state()`` before the
                                                             action (restorable with ``set_state``)
``("privileged", ...)``                 see CONTRACTS.md     tcp/object/goal poses, is_grasped when
                                                             the recording env provides them
======================================  ===================  ======================================

Observations are those *before* the action of the row; the observation after the final action is
not stored (behaviour cloning does not need it). ``("next", "done")`` marks the demo's last step,
so ``ActionChunkTransform`` pads chunks there.

Examples:
    >>> import tempfile, torch
    >>> from tensordict import TensorDict
    >>> steps = TensorDict(
    ...     {
    ...         "episode": torch.tensor([0, 0, 0, 1, 1]),
    ...         "action": torch.randn(5, 2),
    ...         ("next", "done"): torch.tensor([[False], [False], [True], [False], [True]]),
    ...     },
    ...     batch_size=[5],
    ... )
    >>> root = tempfile.mkdtemp()
    >>> _ = write_demo_set(root, steps, {"task": "Toy", "num_episodes": 2})
    >>> storage, meta = load_demos(root)
    >>> len(storage), meta["task"]
    (5, 'Toy')
    >>> rb = make_demo_replay_buffer(storage, seq_len=2, num_sequences=3)
    >>> batch = rb.sample()
    >>> batch.shape
    torch.Size([3, 2])
    >>> bool((batch["episode"][:, 0] == batch["episode"][:, 1]).all())
    True
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import re
import shutil
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage

from mpcot_rl.metrics import write_json

__all__ = [
    "DEMO_FORMAT",
    "DEMO_FORMAT_VERSION",
    "DemoFormatError",
    "action_state_statistics",
    "environment_versions",
    "finalize_demo_set",
    "load_demos",
    "make_demo_replay_buffer",
    "pool_statistics",
    "read_metadata",
    "tensor_statistics",
    "write_demo_set",
    "write_json_atomic",
]

logger = logging.getLogger(__name__)

#: Value of ``metadata["format"]`` in every demo set this module writes.
DEMO_FORMAT = "mpcot-demos"
#: Layout version; bumped when keys or folder structure change incompatibly.
DEMO_FORMAT_VERSION = 1

METADATA_FILE = "metadata.json"
STORAGE_DIR = "storage"
EPISODES_DIR = "episodes"
CONFIG_FILE = "config.json"
_EP_RE = re.compile(r"^ep_(\d+)$")
_FAILED_RE = re.compile(r"^failed_(\d+)\.json$")


class DemoFormatError(ValueError):
    """A folder exists but is not a demonstration set this module can read."""


def write_json_atomic(path: str | os.PathLike[str], data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON so that readers see the old file or the new one, never half of it.

    Args:
        path: destination file.
        data: JSON-serialisable mapping.
    """
    write_json(path, data)


# ----------------------------------------------------------- resumable episode folders (collection)
# One layout for every collector (motion-planned demos, scripted LIBERO demos):
# ``<out>/config.json`` with the settings, ``<out>/episodes/ep_<k>/`` (``steps`` memmap +
# ``outcome.json``) per kept episode and ``<out>/episodes/failed_<k>.json`` per dropped one,
# ``k`` the seed or initial state.
def write_episode_outcome(episodes_dir: Path, outcome: Any, steps: TensorDict | None) -> None:
    """Write one episode's result atomically (a folder renamed into place / a JSON replaced).

    Args:
        episodes_dir: the ``episodes`` folder.
        outcome: a dataclass with a ``seed`` field (stored as ``outcome.json``).
        steps: the episode's steps, or None for a dropped episode (``failed_<seed>.json``).
    """
    record = dataclasses.asdict(outcome)
    if steps is None:
        write_json_atomic(episodes_dir / f"failed_{outcome.seed}.json", record)
        return
    tmp = Path(tempfile.mkdtemp(dir=episodes_dir, prefix=f".tmp_ep_{outcome.seed}."))
    steps.memmap_(tmp / "steps")
    (tmp / "outcome.json").write_text(json.dumps(record, indent=2))
    os.chmod(tmp, 0o755)  # mkdtemp makes it private
    final = episodes_dir / f"ep_{outcome.seed}"
    if final.exists():  # a concurrent duplicate cannot happen, a leftover from a crash can
        shutil.rmtree(final)
    os.replace(tmp, final)


def scan_episodes(
    episodes_dir: Path,
) -> tuple[dict[int, dict[str, Any]], dict[int, dict[str, Any]]]:
    """Kept and dropped episodes found on disk, by seed; removes half-written leftovers."""
    ok: dict[int, dict[str, Any]] = {}
    failed: dict[int, dict[str, Any]] = {}
    for entry in episodes_dir.iterdir():
        if entry.name.startswith(".tmp"):
            shutil.rmtree(entry, ignore_errors=True) if entry.is_dir() else entry.unlink()
            continue
        if (m := _EP_RE.match(entry.name)) and (entry / "outcome.json").is_file():
            ok[int(m.group(1))] = json.loads((entry / "outcome.json").read_text())
        elif m := _FAILED_RE.match(entry.name):
            failed[int(m.group(1))] = json.loads(entry.read_text())
    return ok, failed


def refuse_other_settings(
    config_path: Path, config: Mapping[str, Any], *, made: str, advice: str
) -> None:
    """Resuming into a folder: refuse when its ``config_path`` records other settings.

    Raises:
        ValueError: naming the folder, each differing key as (existing, requested), and
            ``advice``; ``made`` says what the folder holds (e.g. "demos made").
    """
    previous = json.loads(config_path.read_text())
    if previous != dict(config):
        keys = dict.fromkeys([*previous, *config])  # a key either side lacks differs too
        diff = {
            k: (previous.get(k), config.get(k)) for k in keys if previous.get(k) != config.get(k)
        }
        raise ValueError(
            f"{str(config_path.parent)!r} holds {made} with different settings {diff} "
            f"(existing, requested); {advice}"
        )


def prepare_episode_folder(out: Path, config: Mapping[str, Any], overwrite: bool) -> Path:
    """Create ``out`` (or check it, to resume: same ``config``); returns its episodes folder.

    Raises:
        ValueError: ``out`` is not empty and not a collection folder, or holds one made with
            other settings (the differing keys are named).
    """
    config = dict(config)
    config_path = out / CONFIG_FILE
    if out.exists() and overwrite:
        if not config_path.is_file() and any(out.iterdir()):
            raise ValueError(
                f"refusing to overwrite {str(out)!r}: it is not empty and not a demo folder"
            )
        shutil.rmtree(out)
    if out.exists() and any(out.iterdir()):
        if not config_path.is_file():
            raise ValueError(
                f"{str(out)!r} is not empty and not a demo folder (no {CONFIG_FILE}); "
                "choose another output folder (--out)"
            )
        refuse_other_settings(
            config_path,
            config,
            made="demos made",
            advice="use another output folder (--out) or overwrite it (--overwrite)",
        )
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(config_path, config)
    (out / EPISODES_DIR).mkdir(exist_ok=True)
    return out / EPISODES_DIR


def tensor_statistics(x: torch.Tensor) -> dict[str, list[float]]:
    """Per-dimension mean / std / min / max of a ``[N, D]`` tensor, as JSON-ready lists.

    Args:
        x: samples on the first dimension.

    Returns:
        ``{"mean": [...], "std": [...], "min": [...], "max": [...]}`` with ``D`` floats each
        (population std).

    Examples:
        >>> tensor_statistics(torch.tensor([[0.0, 1.0], [2.0, 1.0]]))["mean"]
        [1.0, 1.0]
    """
    x = x.detach().double().reshape(x.shape[0], -1)
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0, unbiased=False).tolist(),
        "min": x.min(0).values.tolist(),
        "max": x.max(0).values.tolist(),
    }


def action_state_statistics(steps: TensorDictBase) -> dict[str, Any]:
    """Statistics of ``"action"`` and ``("observation", "state")`` over all steps.

    Args:
        steps: flat ``[N]`` step TensorDict.

    Returns:
        ``{"action": {...}, "state": {...}}`` (a key is absent when the entry is).
    """
    out: dict[str, Any] = {}
    for name, key in (("action", "action"), ("state", ("observation", "state"))):
        value = steps.get(key, None)
        if value is not None:
            out[name] = tensor_statistics(value)
    return out


def pool_statistics(parts: Sequence[tuple[Mapping[str, Sequence[float]], int]]) -> dict:
    """The :func:`tensor_statistics` of several sets pooled, from each set's and its size.

    Args:
        parts: ``(statistics, number of samples)`` per set, all of the same width.

    Examples:
        >>> a = tensor_statistics(torch.tensor([[0.0], [2.0]]))
        >>> b = tensor_statistics(torch.tensor([[4.0], [6.0], [8.0]]))
        >>> pooled = pool_statistics([(a, 2), (b, 3)])
        >>> whole = tensor_statistics(torch.tensor([[0.0], [2.0], [4.0], [6.0], [8.0]]))
        >>> [round(pooled[k][0], 9) == round(whole[k][0], 9) for k in ("mean", "std", "min", "max")]
        [True, True, True, True]
    """
    n = torch.tensor([float(k) for _, k in parts], dtype=torch.float64)[:, None]  # (P, 1)
    mean = torch.tensor([list(st["mean"]) for st, _ in parts], dtype=torch.float64)  # (P, D)
    std = torch.tensor([list(st["std"]) for st, _ in parts], dtype=torch.float64)
    total = n.sum(0)
    pooled_mean = (n * mean).sum(0) / total
    # E[x^2] pooled minus the pooled mean squared (population variance)
    second = (n * (std**2 + mean**2)).sum(0) / total
    pooled_std = (second - pooled_mean**2).clamp_min(0.0).sqrt()
    low = torch.tensor([list(st["min"]) for st, _ in parts], dtype=torch.float64).min(0).values
    high = torch.tensor([list(st["max"]) for st, _ in parts], dtype=torch.float64).max(0).values
    return {
        "mean": pooled_mean.tolist(),
        "std": pooled_std.tolist(),
        "min": low.tolist(),
        "max": high.tolist(),
    }


def segment_steps(
    traj: TensorDictBase,
    start: int,
    end: int,
    *,
    episode: int,
    instruction: str,
    action: torch.Tensor | None = None,
    extra: Mapping[str, Any] | None = None,
) -> TensorDict:
    """The demo-set rows (this module's keys) of steps ``[start, end)`` of one rollout.

    For intervention data (HG-DAgger) cut from a closed-loop rollout such as those of
    :func:`mpcot_rl.evaluation.checkpoint_trajectories`: the segment is a demonstration of its
    own, so its frames count from 0 and its last step is terminal.

    Args:
        traj: one episode's ``[T]`` rollout with ``("observation", "state")``, ``"action"``,
            ``("next", "reward")``, ``("next", "success")`` and ``"episode_seed"`` (or
            ``"seed"``).
        start: the segment's first step.
        end: one past its last step (``start < end <= T``).
        episode: the segment's episode id in the set being written.
        instruction: the task's instruction.
        action: ``[end - start, A]`` actions to record instead of the executed ones (an expert's
            relabelling).
        extra: more entries of ``[end - start, ...]`` (e.g. ``{"privileged": {...}}``).

    Returns:
        A flat ``[end - start]`` TensorDict.

    Raises:
        ValueError: for an empty or out-of-range segment.

    Examples:
        >>> T = 6
        >>> traj = TensorDict({
        ...     "observation": {"state": torch.arange(T * 2.0).reshape(T, 2)},
        ...     "action": torch.ones(T, 3), "episode_seed": torch.full((T,), 7),
        ...     "next": {"reward": torch.zeros(T, 1), "success": torch.arange(T)[:, None] > 3},
        ... }, batch_size=[T])
        >>> rows = segment_steps(traj, 2, 5, episode=4, instruction="go")
        >>> rows["frame"].tolist(), rows["episode"].tolist(), rows["seed"].tolist()
        ([0, 1, 2], [4, 4, 4], [7, 7, 7])
        >>> rows["next", "done"].reshape(-1).tolist(), rows["observation", "state"][0].tolist()
        ([False, False, True], [4.0, 5.0])
        >>> segment_steps(traj, 5, 5, episode=0, instruction="go")
        Traceback (most recent call last):
        ...
        ValueError: segment [5, 5) of a 6-step rollout: need 0 <= start < end <= 6
    """
    from tensordict import NonTensorStack

    length = int(traj.shape[0])
    if not 0 <= start < end <= length:
        raise ValueError(
            f"segment [{start}, {end}) of a {length}-step rollout: need 0 <= start < end <= "
            f"{length}"
        )
    n = end - start
    state = traj["observation", "state"].reshape(length, -1)[start:end]
    executed = traj["action"].reshape(length, -1)[start:end].float()
    seeds = traj.get("episode_seed", None)
    seed = int((seeds if seeds is not None else traj["seed"]).reshape(-1)[0])
    last = torch.zeros(n, 1, dtype=torch.bool)
    last[-1] = True
    rows = TensorDict(
        {
            "frame": torch.arange(n, dtype=torch.int64),
            "seed": torch.full((n,), seed, dtype=torch.int64),
            "episode": torch.full((n,), episode, dtype=torch.int64),
            "action": (executed if action is None else action).clone(),
            "is_init": torch.arange(n)[:, None] == 0,
            "observation": {"state": state.clone()},
            "next": {
                "reward": traj["next", "reward"].reshape(length, 1)[start:end].float(),
                "success": traj["next", "success"].reshape(length, 1)[start:end].bool(),
                "terminated": last.clone(),
                "truncated": torch.zeros(n, 1, dtype=torch.bool),
                "done": last.clone(),
            },
        },
        batch_size=[n],
    )
    if extra:
        rows.update(TensorDict(dict(extra), batch_size=[n]))
    rows.set("language_instruction", NonTensorStack.from_list([instruction] * n))
    return rows


def write_demo_set(
    root: str | os.PathLike[str], steps: TensorDictBase, metadata: Mapping[str, Any]
) -> Path:
    """Write a flat ``[N]`` step TensorDict and its metadata as a demo set under ``root``.

    The storage is first written next to its final place and then renamed, so an interrupted
    write leaves either the previous storage or the new one. ``metadata`` is completed with the
    format tag, the number of steps and the action/state statistics.

    Args:
        root: the demo-set folder (created if missing).
        steps: flat step TensorDict with at least ``"episode"`` (int64 [N]).
        metadata: task, modes, counts and anything else worth keeping (JSON-serialisable).

    Returns:
        The storage folder.
    """
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    if steps.batch_dims != 1 or steps.get("episode", None) is None:
        raise ValueError("steps must be a flat [N] TensorDict with an 'episode' entry")
    tmp = Path(tempfile.mkdtemp(dir=root, prefix=f".{STORAGE_DIR}."))
    try:
        steps = steps.memmap(tmp, existsok=True)
        finalize_demo_set(root, tmp, steps, metadata)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return root / STORAGE_DIR


def finalize_demo_set(
    root: str | os.PathLike[str],
    written: str | os.PathLike[str],
    steps: TensorDictBase,
    metadata: Mapping[str, Any],
) -> dict[str, Any]:
    """Move an already memmapped step folder into place as ``<root>/storage`` and write metadata.

    Args:
        root: the demo-set folder.
        written: a folder inside ``root`` holding ``steps`` as a memmap TensorDict.
        steps: the memmapped steps (for the statistics).
        metadata: metadata to complete (format tag, step count, statistics, keys).

    Returns:
        The completed metadata, as written to ``metadata.json``.
    """
    root = Path(root)
    meta = _complete_metadata(steps, metadata)
    os.chmod(written, 0o755)  # mkdtemp makes it private
    (root / METADATA_FILE).unlink(missing_ok=True)  # never pair new metadata with old steps
    _replace_dir(Path(written), root / STORAGE_DIR)
    write_json_atomic(root / METADATA_FILE, meta)
    return meta


def environment_versions() -> dict[str, str]:
    """Versions of the packages that shape the recorded data."""
    from importlib import metadata as importlib_metadata

    out = {}
    for name in ("mpcot-rl", "mani-skill", "sapien", "torch", "torchrl", "tensordict", "numpy"):
        try:
            out[name] = importlib_metadata.version(name)
        except importlib_metadata.PackageNotFoundError:
            out[name] = "not installed"
    return out


def _complete_metadata(steps: TensorDictBase, metadata: Mapping[str, Any]) -> dict[str, Any]:
    meta = dict(metadata)
    meta["format"] = DEMO_FORMAT
    meta["format_version"] = DEMO_FORMAT_VERSION
    meta["num_steps"] = int(steps.shape[0])
    episodes = steps.get("episode")
    meta.setdefault("num_episodes", int(episodes.unique().numel()) if len(episodes) else 0)
    meta["statistics"] = action_state_statistics(steps)
    meta["keys"] = sorted(
        "/".join(k) if isinstance(k, tuple) else k
        for k in steps.keys(include_nested=True, leaves_only=True)
    )
    return meta


def _replace_dir(src: Path, dst: Path) -> None:
    """Move ``src`` to ``dst``, replacing an existing ``dst`` with two renames."""
    old = None
    if dst.exists():
        old = dst.with_name(f".{dst.name}.old")
        if old.exists():
            shutil.rmtree(old)
        os.replace(dst, old)
    os.replace(src, dst)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def read_metadata(root: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and validate ``metadata.json`` of a demo set.

    Args:
        root: the demo-set folder.

    Returns:
        The metadata dictionary.

    Raises:
        FileNotFoundError: ``root`` does not exist.
        DemoFormatError: ``root`` is not a demo set of a supported format version.
    """
    root = Path(root)
    if not root.exists():
        raise FileNotFoundError(f"demo set {str(root)!r} does not exist")
    meta_path = root / METADATA_FILE
    if not root.is_dir() or not meta_path.is_file():
        raise DemoFormatError(
            f"{str(root)!r} is not a demo set: expected a folder with {METADATA_FILE} and "
            f"{STORAGE_DIR}/ (written by `mpcot demos` or mpcot_rl.collectors.convert_lerobot)"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise DemoFormatError(f"{str(meta_path)!r} is not valid JSON: {err}") from err
    if not isinstance(meta, dict) or meta.get("format") != DEMO_FORMAT:
        raise DemoFormatError(
            f"{str(meta_path)!r} does not describe a demo set (format tag "
            f"{meta.get('format') if isinstance(meta, dict) else None!r}, "
            f"expected {DEMO_FORMAT!r})"
        )
    if meta.get("format_version") != DEMO_FORMAT_VERSION:
        raise DemoFormatError(
            f"demo set {str(root)!r} has format version {meta.get('format_version')!r}; "
            f"this code reads version {DEMO_FORMAT_VERSION}"
        )
    return meta


def load_demos(path: str | os.PathLike[str]) -> tuple[TensorStorage, dict[str, Any]]:
    """Open a demo set as a TorchRL ``TensorStorage`` (memory-mapped, nothing is copied).

    Args:
        path: the demo-set folder (the ``--out`` of ``mpcot demos``).

    Returns:
        ``(storage, metadata)``: a ``TensorStorage`` over the flat ``[N]`` steps, ready for
        :func:`make_demo_replay_buffer` or any TorchRL replay buffer, and the metadata dict.

    Raises:
        FileNotFoundError: ``path`` does not exist.
        DemoFormatError: ``path`` is not a demo set (no/invalid metadata, missing storage,
            missing ``"episode"`` entry, or a step count that disagrees with the metadata).
    """
    root = Path(path)
    meta = read_metadata(root)
    storage_dir = root / STORAGE_DIR
    if not (storage_dir / "meta.json").is_file():
        raise DemoFormatError(f"demo set {str(root)!r} has no {STORAGE_DIR}/ memmap TensorDict")
    try:
        data = TensorDict.load_memmap(storage_dir)
    except Exception as err:  # tensordict raises several types for damaged folders
        raise DemoFormatError(f"cannot read {str(storage_dir)!r}: {err}") from err
    if data.get("episode", None) is None:
        raise DemoFormatError(f"{str(storage_dir)!r} has no 'episode' entry")
    if data.shape[0] != meta.get("num_steps"):
        raise DemoFormatError(
            f"{str(storage_dir)!r} holds {data.shape[0]} steps but the metadata says "
            f"{meta.get('num_steps')}"
        )
    return TensorStorage(data), meta


def make_demo_replay_buffer(
    storage: TensorStorage,
    *,
    seq_len: int,
    num_sequences: int,
    strict_length: bool = True,
    transform: Any = None,
    prefetch: int | None = None,
) -> TensorDictReplayBuffer:
    """A replay buffer that samples ``num_sequences`` windows of ``seq_len`` consecutive steps.

    Windows come from ``SliceSampler(slice_len=seq_len, traj_key="episode")`` and never cross an
    episode boundary; with ``strict_length=True`` (default) episodes shorter than ``seq_len`` are
    never sampled. ``sample()`` returns a ``[num_sequences, seq_len]`` TensorDict (TorchRL's
    sampler works on flat batches; the reshape happens after it, together with the sampler's own
    ``("next", "truncated")`` marks), then ``transform`` runs on the ``[B, T]`` batch, so an
    ``ActionChunkTransform`` sees whole windows.

    Args:
        storage: from :func:`load_demos`.
        seq_len: T, control steps per sequence.
        num_sequences: B, sequences per batch.
        strict_length: never return windows shorter than ``seq_len`` (a non-strict buffer
            cannot reshape and returns flat ``[<= B * T]`` batches).
        transform: optional TorchRL transform (or callable) applied to each ``[B, T]`` batch.
        prefetch: batches prefetched by a background thread.

    Returns:
        A ``TensorDictReplayBuffer``.
    """
    if seq_len < 1 or num_sequences < 1:
        raise ValueError(f"seq_len and num_sequences must be >= 1, got {seq_len}, {num_sequences}")
    return _SequenceReplayBuffer(
        storage=storage,
        sampler=SliceSampler(slice_len=seq_len, traj_key="episode", strict_length=strict_length),
        batch_size=seq_len * num_sequences,
        prefetch=prefetch,
        seq_shape=(num_sequences, seq_len) if strict_length else None,
        sequence_transform=transform,
    )


class _SequenceReplayBuffer(TensorDictReplayBuffer):
    """``TensorDictReplayBuffer`` whose samples are reshaped to ``[B, T]`` windows."""

    def __init__(
        self,
        *,
        seq_shape: tuple[int, int] | None,
        sequence_transform: Any = None,
        **kwargs: Any,
    ) -> None:
        super().__init__(**kwargs)
        self._seq_shape = seq_shape
        self._sequence_transform = sequence_transform

    def sample(self, *args: Any, **kwargs: Any) -> Any:
        out = super().sample(*args, **kwargs)
        info = None
        if isinstance(out, tuple):  # return_info=True
            out, info = out
        if self._seq_shape is not None and out.numel() == self._seq_shape[0] * self._seq_shape[1]:
            out = out.reshape(*self._seq_shape)
        if self._sequence_transform is not None:
            out = self._sequence_transform(out)
        return (out, info) if info is not None else out
