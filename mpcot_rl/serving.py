"""Deployment: an HTTP policy server, its client, and asynchronous chunk execution.

The server (``mpcot serve CKPT``) loads any folder written by
:meth:`~mpcot_rl.MPCoTPolicy.save_pretrained` and answers JSON over HTTP (Starlette + uvicorn, the
``serve`` extra; no pickle anywhere):

- ``GET /health`` -> ``{"status": "ok"}`` once the policy is loaded;
- ``GET /metadata`` -> task, instruction, observation keys (shape, dtype), action dimension,
  chunk horizon, control mode, default and admissible budgets, normalisation statistics; what the
  folder does not record (no ``task.json`` next to it) is ``null``;
- ``POST /act`` with ``{"observation": {...}, "instruction": "...", "budget": [K, M]}`` ->
  ``{"chunk": [[...] x H], "paths": {"probs": [...], "weight": [...]}, "budget": [K, M],
  "latency_ms": ..., "batch_size": ...}``; optional ``"selection": "coherent"`` (or the server's
  ``--selection coherent``) with ``"previous_chunk"`` ([H, A], the chunk just executed) and
  ``"executed_steps"`` returns the path that continues that chunk and names it (``"path"``);
- ``GET /stats`` -> requests, forward passes and the histogram of batch sizes.

``latency_ms`` is the server's time from parsing the request to the reply (queueing and the
forward pass included). ``mpcot bench-serve CKPT`` starts ``mpcot serve`` in a subprocess and
measures the round trip on loopback (median, p90, throughput) at 1, 4 and 16 concurrent clients
against the in-process policy call; ``--delay-ms`` injects a delay into every forward pass and
``--control-hz`` adds a fixed-rate control loop, synchronous vs asynchronous chunk execution.

Observations: ``state`` is a list of ``S`` numbers. A checkpoint trained with
``state_history=True`` reads ``[s_{t-1}; s_t]``: send either ``state_history`` (``2S`` numbers,
what TorchRL's ``CatFrames(N=2)`` writes) or ``state`` plus an optional ``previous_state``; without
``previous_state`` the previous state is the current one, which is what ``CatFrames`` does at an
episode start. The server keeps no per-client state (a coherent request carries its own previous
chunk). Images (``image``, ``wrist_image``) are base64
PNG strings or nested lists of uint8 in the env's layout ``[3, H, W]`` (``[H, W, 3]`` is also
accepted). Bad requests get a 4xx with ``{"error": "..."}`` naming the bad value and what is
allowed; the server keeps serving.

Concurrent ``/act`` requests are batched: a queue feeds one worker that takes every request
waiting (up to ``max_batch``, optionally waiting ``max_wait_ms`` for more), groups them by budget
(image size and selection) and runs one forward pass per group in a worker thread, so requests
keep being parsed while the policy runs.

:class:`PolicyClient` is the client (standard library only, one keep-alive connection), and
:meth:`PolicyClient.as_module` turns it into a TensorDict module that reads what the policy reads
and writes ``("vla_action", "chunk")``, so it runs under the project's chunked execution.
:class:`AsyncChunkExecutor` is LeRobot's asynchronous scheme: an action queue that asks for the
next chunk when it falls below a threshold, so inference overlaps execution.

Example (in one process; ``mpcot serve`` runs the same service from the command line):
    >>> import torch
    >>> from mpcot_rl import MPCoTPolicy, PolicyConfig
    >>> policy = MPCoTPolicy(PolicyConfig(state_dim=4, dim=16, backbone_hidden=16, horizon=3,
    ...                                   action_dim=2)).eval()
    >>> service = PolicyService(policy, task="PickCube")
    >>> with ServerThread(service) as server, PolicyClient(server.url) as client:
    ...     client.health()["status"], client.metadata()["control_mode"]
    ...     client.act({"state": torch.zeros(4)}, budget=(2, 3)).shape
    ('ok', 'pd_ee_delta_pos')
    torch.Size([3, 2])
"""

from __future__ import annotations

import argparse
import asyncio
import base64
import binascii
import collections
import concurrent.futures
import contextlib
import dataclasses
import http.client
import io
import itertools
import json
import logging
import math
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
from tensordict import TensorDict

from mpcot_rl.backbones import INSTRUCTION_KEY

# the client side lives in mpcot_rl.client, the served-policy evaluation in mpcot_rl.evaluation;
# both are re-exported here (public names stay importable from mpcot_rl.serving)
from mpcot_rl.client import (
    DEFAULT_PORT,
    AsyncChunkExecutor,
    PolicyClient,
    RemotePolicy,
    ServerError,
    encode_png,
    remote_chunked_actor,
)
from mpcot_rl.evaluation import evaluate_server
from mpcot_rl.policy import CHUNK_SELECTIONS

__all__ = [
    "DEFAULT_PORT",
    "AsyncChunkExecutor",
    "PolicyClient",
    "PolicyService",
    "RemotePolicy",
    "RequestError",
    "ServerError",
    "ServerThread",
    "build_app",
    "closed_loop_through_server",
    "encode_png",
    "evaluate_server",
    "free_port",
    "remote_chunked_actor",
]

logger = logging.getLogger(__name__)

SERVE_FORMAT = "mpcot-rl/serve"
MAX_DEPTH = 64
_TOP_KEYS = (
    "observation",
    "instruction",
    "budget",
    "selection",
    "previous_chunk",
    "executed_steps",
)


# ------------------------------------------------------------------------------- the service
class RequestError(ValueError):
    """A request the server refuses: ``status`` (4xx) and a message for ``{"error": ...}``."""

    def __init__(self, message: str, status: int = 422) -> None:
        super().__init__(message)
        self.status = status


@dataclasses.dataclass
class _Act:
    """One parsed ``/act`` request waiting for its batch."""

    observation: dict[str, torch.Tensor]
    instruction: str
    budget: tuple[int, int]
    received: float
    future: asyncio.Future | None = None
    selection: str = "aggregate"
    previous_chunk: torch.Tensor | None = None
    executed_steps: int | None = None

    @property
    def group(self) -> tuple:
        shapes = tuple(sorted((k, tuple(v.shape)) for k, v in self.observation.items()))
        coherence = (self.selection, self.previous_chunk is not None, self.executed_steps)
        return (self.budget, shapes, coherence)


class PolicyService:
    """An :class:`~mpcot_rl.MPCoTPolicy` behind request validation and a batching queue.

    Framework-free: :func:`build_app` puts it behind HTTP; :meth:`act_batch` runs one batch
    directly (what the server's worker does).

    Args:
        policy: the policy (switched to evaluation mode, no branch decoding).

    Keyword Args:
        task: registry task name (gives the default instruction and the control mode).
        obs_mode: the observation mode the policy was trained with (default: from the backbone).
        checkpoint: the folder it was loaded from (reported in the metadata).
        control_mode: the control mode the policy was trained in (default: the task's).
        budget: default ``(K, M)`` (default: the policy's current budget).
        max_depth: the largest admissible ``K``.
        max_batch: the most requests in one forward pass.
        max_wait_ms: how long the worker waits for more requests after the first (0: only take
            what is already queued).
        delay_ms: injected delay per forward pass (to measure control-loop jitter).
        image_size: image side reported in the metadata where the config does not fix one.
        selection: the default chunk selection of a request that names none, ``"aggregate"``
            or ``"coherent"`` (:meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`). A coherent
            request may carry ``previous_chunk`` ([H, A], env units: the chunk the robot just
            executed) and ``executed_steps`` (how many of its steps ran before this query,
            default all H); without ``previous_chunk`` it gets the scorer's top path (an
            episode's first query). The reply then names the ``path`` it took.
    """

    def __init__(
        self,
        policy: torch.nn.Module,
        *,
        task: str | None = None,
        obs_mode: str | None = None,
        checkpoint: str | None = None,
        control_mode: str | None = None,
        budget: tuple[int, int] | None = None,
        max_depth: int = MAX_DEPTH,
        max_batch: int = 16,
        max_wait_ms: float = 0.0,
        delay_ms: float = 0.0,
        image_size: int | None = None,
        selection: str = "aggregate",
    ) -> None:
        if selection not in CHUNK_SELECTIONS:
            raise ValueError(f"selection must be one of {CHUNK_SELECTIONS}, got {selection!r}")
        self.default_selection = selection
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch!r}")
        if max_wait_ms < 0 or delay_ms < 0:
            raise ValueError(
                f"max_wait_ms and delay_ms must be >= 0, got {max_wait_ms}, {delay_ms}"
            )
        self.policy = policy.eval()
        self.policy.decode_paths = False
        self.config = policy.config
        self.device = next(policy.parameters()).device
        self.max_width = int(policy.reasoner.max_width)
        self.max_depth = int(max_depth)
        self.max_batch, self.max_wait_ms, self.delay_ms = int(max_batch), max_wait_ms, delay_ms
        self.checkpoint = checkpoint
        self.task, self.spec, self._control_mode = task, None, control_mode
        if task is not None:
            from mpcot_rl.envs import UnknownTaskError, get_task

            try:
                self.spec = get_task(task)
            except UnknownTaskError:
                logger.warning(
                    "task %r is not in the registry: instruction/control mode unknown", task
                )
        needs = self.config.observation_needs()
        self.obs_mode = obs_mode or needs.obs_mode
        self.image_size = self.config.image_size or image_size
        default = budget or (policy.reasoner.depth, policy.reasoner.width)
        self.default_budget = self._check_budget(list(default))
        self.needs_instruction = INSTRUCTION_KEY in list(getattr(policy, "in_keys", []))
        self.history = bool(getattr(policy.backbone, "history", False))
        self.cameras = self.config.observation_needs().cameras
        if self.config.backbone == "vlm":
            raise ValueError("serving a 'vlm' backbone is not supported yet (state and rgb only)")
        self.stats: dict[str, Any] = {
            "requests": 0,
            "forward_passes": 0,
            "batch_sizes": collections.Counter(),
            "bad_requests": 0,
            "failures": 0,
        }
        self._queue: asyncio.Queue[_Act] | None = None
        self._worker: asyncio.Task | None = None
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self.ready = False

    @classmethod
    def from_pretrained(
        cls, path: str | Path, *, device: str = "cpu", task: str | None = None, **kwargs: Any
    ) -> PolicyService:
        """Load a checkpoint folder (``task.json`` next to it, if any, gives task and obs mode)."""
        from mpcot_rl.policy import MPCoTPolicy

        path = Path(path)
        policy = MPCoTPolicy.from_pretrained(path, device=device)
        meta = path / "task.json"
        recorded = json.loads(meta.read_text()) if meta.is_file() else {}
        return cls(
            policy,
            task=task or recorded.get("task"),
            obs_mode=recorded.get("obs_mode"),
            checkpoint=str(path),
            control_mode=recorded.get("control_mode"),
            **kwargs,
        )

    # --------------------------------------------------------------------------- metadata
    def metadata(self) -> dict[str, Any]:
        """What a client needs to build requests (``null`` where the checkpoint does not say)."""
        s, size = self.config.state_dim, self.image_size
        obs: dict[str, Any] = {}
        if s:
            obs["state"] = {"shape": [s], "dtype": "float32", "required": not self.history}
        if self.history:  # one of "state" (+ optional "previous_state") or "state_history"
            obs["state"]["one_of"] = ["state", "state_history"]
            obs["state_history"] = {
                "shape": [2 * s],
                "dtype": "float32",
                "required": False,
                "one_of": ["state", "state_history"],
            }
            obs["previous_state"] = {"shape": [s], "dtype": "float32", "required": False}
        for cam in self.cameras:
            obs[cam] = {
                "shape": [3, size, size],
                "dtype": "uint8",
                "required": True,
                "encodings": ["png_base64", "nested_list"],
            }
        norm = self.policy.normalizer.to_dict()
        state_norm = getattr(self.policy.backbone, "state_norm", None)
        return {
            "format": SERVE_FORMAT,
            "checkpoint": self.checkpoint,
            "task": self.task,
            "instruction": self.spec.instruction if self.spec else None,
            "instruction_required": self.needs_instruction and self.spec is None,
            "obs_mode": self.obs_mode,
            "backbone": self.config.backbone,
            "observation": obs,
            "state_history": self.history,
            "action_dim": self.config.action_dim,
            "horizon": self.config.horizon,
            # the mode the checkpoint was trained in (task.json), else the task's default
            "control_mode": self._control_mode
            or (self.spec.default_control_mode if self.spec else None),
            # state entries added to the first action dims (the chunk is already absolute)
            "action_reference": list(self.config.action_reference),
            "budget": {
                "default": list(self.default_budget),
                "depth": [0, self.max_depth],
                "width": [1, self.max_width],
            },
            "aggregation": self.policy.reasoner.aggregation,
            "selection": {"default": self.default_selection, "allowed": list(CHUNK_SELECTIONS)},
            "normalization": {
                "action": norm,
                "state": None
                if state_norm is None
                else {"mean": state_norm.mean.tolist(), "std": state_norm.std.tolist()},
            },
            "batching": {"max_batch": self.max_batch, "max_wait_ms": self.max_wait_ms},
            "delay_ms": self.delay_ms,
            "device": str(self.device),
        }

    def stats_dict(self) -> dict[str, Any]:
        """Counters: requests, forward passes, batch-size histogram, bad requests, failures."""
        out = dict(self.stats)
        out["batch_sizes"] = {str(k): v for k, v in sorted(self.stats["batch_sizes"].items())}
        return out

    # ------------------------------------------------------------------------- validation
    def _check_budget(self, value: Any) -> tuple[int, int]:
        allowed = f"allowed: [K, M] with K in [0, {self.max_depth}], M in [1, {self.max_width}]"
        if (
            not isinstance(value, list | tuple)
            or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, int) for v in value)
        ):
            raise RequestError(
                f"budget must be a pair of integers [K, M], got {value!r}; {allowed}"
            )
        k, m = int(value[0]), int(value[1])
        if not (0 <= k <= self.max_depth and 1 <= m <= self.max_width):
            raise RequestError(f"budget {[k, m]} is outside the code bank; {allowed}")
        return k, m

    @staticmethod
    def _vector(name: str, value: Any, size: int, prefix: str = "observation.") -> torch.Tensor:
        if not isinstance(value, list):
            raise RequestError(
                f"{prefix}{name} must be a flat list of {size} numbers (float32), got "
                f"{type(value).__name__} {value!r:.60}"
            )
        bad = [v for v in value if isinstance(v, bool) or not isinstance(v, int | float)]
        if bad:
            raise RequestError(
                f"{prefix}{name} must be a flat list of {size} numbers (float32); "
                f"got non-numeric value {bad[0]!r:.60}"
            )
        if len(value) != size:
            raise RequestError(
                f"{prefix}{name} must have shape [{size}] (float32), got shape [{len(value)}]"
            )
        try:
            tensor = torch.tensor(value, dtype=torch.float32)
        except (OverflowError, RuntimeError) as err:  # integers beyond float range
            raise RequestError(f"{prefix}{name} must be finite float32 numbers ({err})") from err
        if not bool(torch.isfinite(tensor).all()):
            raise RequestError(f"{prefix}{name} must be finite numbers, got {value!r}")
        return tensor

    def _image(self, name: str, value: Any) -> torch.Tensor:
        size = self.image_size
        want = f"[3, {size or 'H'}, {size or 'W'}]"
        allowed = f"a base64 PNG string or a nested list of uint8 {want} (or [H, W, 3])"
        if isinstance(value, str):
            array = _decode_png(name, value)
        elif isinstance(value, list):
            try:
                array = np.asarray(value)
            except ValueError as err:  # ragged lists
                raise RequestError(
                    f"observation.{name} is a ragged list; expected {allowed}"
                ) from err
            if array.dtype.kind not in "iu":
                raise RequestError(
                    f"observation.{name} must hold integers 0..255 (uint8), got dtype "
                    f"{array.dtype.name}; expected {allowed}"
                )
            if array.size and (array.min() < 0 or array.max() > 255):
                raise RequestError(
                    f"observation.{name} values must be in 0..255 (uint8), got "
                    f"[{array.min()}, {array.max()}]"
                )
        else:
            raise RequestError(f"observation.{name} must be {allowed}, got {type(value).__name__}")
        if array.ndim == 3 and array.shape[0] != 3 and array.shape[-1] == 3:
            array = array.transpose(2, 0, 1)
        if array.ndim != 3 or array.shape[0] != 3 or min(array.shape) < 1:
            raise RequestError(
                f"observation.{name} must have shape {want} (uint8), got {list(array.shape)}"
            )
        return torch.from_numpy(np.ascontiguousarray(array, dtype=np.uint8))

    def parse(self, body: Any) -> _Act:
        """Validate one decoded ``/act`` body; raises :class:`RequestError` naming the problem."""
        received = time.perf_counter()
        if not isinstance(body, dict):
            raise RequestError(
                f"the body must be a JSON object with keys {list(_TOP_KEYS)}, got "
                f"{type(body).__name__}",
                400,
            )
        unknown = sorted(set(body) - set(_TOP_KEYS))
        if unknown:
            raise RequestError(f"unknown keys {unknown}; allowed: {list(_TOP_KEYS)}")
        obs_in = body.get("observation")
        if not isinstance(obs_in, dict):
            raise RequestError(
                f"'observation' must be an object with keys {list(self.metadata()['observation'])}"
                f", got {type(obs_in).__name__ if obs_in is not None else 'nothing'}"
            )
        obs: dict[str, torch.Tensor] = {}
        s = self.config.state_dim
        if self.history:
            if "state_history" in obs_in:
                obs["state_history"] = self._vector("state_history", obs_in["state_history"], 2 * s)
            elif "state" in obs_in:
                cur = self._vector("state", obs_in["state"], s)
                prev_in = obs_in.get("previous_state")
                prev = cur if prev_in is None else self._vector("previous_state", prev_in, s)
                obs["state_history"] = torch.cat([prev, cur])
            else:
                raise RequestError(
                    "missing observation key 'state' (or 'state_history'); this checkpoint reads "
                    f"[previous_state; state]: send 'state' [{s}] (+ optional 'previous_state' "
                    f"[{s}]) or 'state_history' [{2 * s}]"
                )
        elif s:
            if "state" not in obs_in:
                raise RequestError(f"missing observation key 'state' (float32 [{s}])")
            obs["state"] = self._vector("state", obs_in["state"], s)
        for cam in self.cameras:
            if cam not in obs_in:
                raise RequestError(
                    f"missing observation key {cam!r}; required: {list(self.cameras)}"
                )
            obs[cam] = self._image(cam, obs_in[cam])
        instruction = body.get("instruction")
        if instruction is not None and not isinstance(instruction, str):
            raise RequestError(
                f"instruction must be a string, got {type(instruction).__name__} {instruction!r}"
            )
        if instruction is None:
            if self.spec is not None:
                instruction = self.spec.instruction
            elif self.needs_instruction:
                raise RequestError(
                    "instruction is required: this checkpoint records no task, so there is no "
                    "default instruction"
                )
            else:
                instruction = ""
        raw_budget = body.get("budget")
        budget = self.default_budget if raw_budget is None else self._check_budget(raw_budget)
        selection, previous, executed = self._coherence(body)
        return _Act(
            obs,
            instruction,
            budget,
            received,
            selection=selection,
            previous_chunk=previous,
            executed_steps=executed,
        )

    def _coherence(self, body: dict) -> tuple[str, torch.Tensor | None, int | None]:
        """``selection``, ``previous_chunk`` [H, A] and ``executed_steps`` of a request."""
        selection = body.get("selection", self.default_selection)
        if selection not in CHUNK_SELECTIONS:
            raise RequestError(
                f"selection must be one of {list(CHUNK_SELECTIONS)}, got {selection!r:.60}"
            )
        h, a = int(self.config.horizon), int(self.config.action_dim)
        raw, executed = body.get("previous_chunk"), body.get("executed_steps")
        if selection != "coherent" and (raw is not None or executed is not None):
            raise RequestError(
                "previous_chunk and executed_steps are read only with selection 'coherent', "
                f"got selection {selection!r}"
            )
        if executed is not None and (
            isinstance(executed, bool) or not isinstance(executed, int) or not 1 <= executed <= h
        ):
            raise RequestError(
                f"executed_steps must be an integer from 1 to the chunk length {h}, "
                f"got {executed!r:.60}"
            )
        if raw is None:
            return selection, None, executed
        if not isinstance(raw, list) or len(raw) != h:
            got = f"{len(raw)} rows" if isinstance(raw, list) else type(raw).__name__
            raise RequestError(
                f"previous_chunk must be a list of {h} actions of {a} numbers ([H, A] = "
                f"[{h}, {a}], env units), got {got}"
            )
        rows = [self._vector(f"previous_chunk[{i}]", row, a, "") for i, row in enumerate(raw)]
        return selection, torch.stack(rows), executed

    # ---------------------------------------------------------------------------- forward
    @torch.no_grad()
    def act_batch(self, requests: Sequence[_Act]) -> list[dict[str, Any]]:
        """One forward pass over requests with the same budget and shapes; one reply each."""
        if self.delay_ms:
            time.sleep(self.delay_ms / 1000.0)
        batch = len(requests)
        budget = requests[0].budget
        obs = {
            k: torch.stack([r.observation[k] for r in requests]).to(self.device)
            for k in requests[0].observation
        }
        td = TensorDict(
            {"observation": obs, INSTRUCTION_KEY: [r.instruction for r in requests]},
            batch_size=[batch],
            device=self.device,
        )
        first = requests[0]
        if first.previous_chunk is not None:  # the chunks these clients just executed
            previous = torch.stack([r.previous_chunk for r in requests]).to(self.device)
            td.set("vla_action", TensorDict({"chunk": previous}, [batch], device=self.device))
            td.set("is_init", torch.zeros(batch, 1, dtype=torch.bool, device=self.device))
        before = (self.policy.chunk_selection, self.policy.executed_steps)
        self.policy.set_chunk_selection(first.selection, executed_steps=first.executed_steps)
        try:
            with self.policy.budget(*budget):
                out = self.policy(td)
        finally:
            self.policy.set_chunk_selection(before[0], executed_steps=before[1])
        path = out.get(("vla_action", "path"), None)
        path = None if path is None else path.reshape(batch).tolist()
        chunk = out.get(("vla_action", "chunk")).float().cpu().tolist()
        probs = out.get(("paths", "probs")).float().reshape(batch, -1).cpu().tolist()
        weight = out.get(("paths", "weight")).float().reshape(batch, -1).cpu().tolist()
        self.stats["forward_passes"] += 1
        self.stats["batch_sizes"][batch] += 1
        done = time.perf_counter()
        return [
            {
                "chunk": chunk[i],
                "paths": {"probs": probs[i], "weight": weight[i]},
                "budget": list(budget),
                "latency_ms": (done - r.received) * 1000.0,
                "batch_size": batch,
                **({"path": path[i]} if path is not None else {}),
            }
            for i, r in enumerate(requests)
        ]

    # ---------------------------------------------------------------------------- batching
    async def start(self) -> None:
        """Start the batching worker (inside the server's event loop)."""
        self._queue = asyncio.Queue()
        self._executor = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="mpcot-fwd")
        self._worker = asyncio.create_task(self._work())
        self.ready = True
        logger.info("policy service ready (%s)", self.checkpoint or type(self.policy).__name__)

    async def stop(self) -> None:
        """Stop the worker; requests still queued get an error."""
        self.ready = False
        if self._worker is not None:
            self._worker.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._worker
        while self._queue is not None and not self._queue.empty():
            request = self._queue.get_nowait()
            if request.future is not None and not request.future.done():
                request.future.set_exception(RuntimeError("the server is shutting down"))
        if self._executor is not None:
            self._executor.shutdown(wait=True)

    async def submit(self, request: _Act) -> dict[str, Any]:
        """Queue a parsed request and wait for its reply."""
        if self._queue is None:
            raise RuntimeError("the service is not started")
        request.future = asyncio.get_running_loop().create_future()
        self.stats["requests"] += 1
        await self._queue.put(request)
        return await request.future

    async def _work(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            pending = [await self._queue.get()]
            deadline = loop.time() + self.max_wait_ms / 1000.0
            while len(pending) < self.max_batch:
                if not self._queue.empty():
                    pending.append(self._queue.get_nowait())
                    continue
                remaining = deadline - loop.time()
                if remaining <= 0:
                    break
                try:
                    pending.append(await asyncio.wait_for(self._queue.get(), remaining))
                except TimeoutError:
                    break
            groups: dict[tuple, list[_Act]] = {}
            for r in pending:
                groups.setdefault(r.group, []).append(r)
            for group in groups.values():
                try:
                    replies = await loop.run_in_executor(self._executor, self.act_batch, group)
                except Exception as err:  # never let one batch kill the worker
                    logger.exception("forward pass failed for a batch of %d", len(group))
                    self.stats["failures"] += len(group)
                    for r in group:
                        if r.future is not None and not r.future.done():
                            r.future.set_exception(err)
                    continue
                for r, reply in zip(group, replies, strict=True):
                    if r.future is not None and not r.future.done():
                        r.future.set_result(reply)


def _decode_png(name: str, text: str) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    if text.startswith("data:"):
        text = text.partition(",")[2]
    try:
        raw = base64.b64decode(text, validate=True)
        with Image.open(io.BytesIO(raw)) as image:
            if image.format != "PNG":
                raise RequestError(f"observation.{name} must be a PNG image, got {image.format}")
            return np.asarray(image.convert("RGB"), dtype=np.uint8)  # (H, W, 3)
    except (binascii.Error, ValueError, UnidentifiedImageError, OSError) as err:
        if isinstance(err, RequestError):
            raise
        raise RequestError(
            f"observation.{name} is not a base64-encoded PNG ({type(err).__name__}: {err})"
        ) from err


# ------------------------------------------------------------------------------------ the app
def build_app(service: PolicyService) -> Any:
    """The Starlette application serving ``service`` (``/health``, ``/metadata``, ``/stats``,
    ``/act``); every error is a JSON ``{"error": ...}``."""
    from starlette.applications import Starlette
    from starlette.exceptions import HTTPException
    from starlette.requests import Request
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    def error(status: int, message: str) -> JSONResponse:
        return JSONResponse({"error": message}, status_code=status)

    async def health(request: Request) -> JSONResponse:
        if not service.ready:
            return JSONResponse({"status": "loading"}, status_code=503)
        return JSONResponse({"status": "ok"})

    async def metadata(request: Request) -> JSONResponse:
        return JSONResponse(service.metadata())

    async def stats(request: Request) -> JSONResponse:
        return JSONResponse(service.stats_dict())

    async def act(request: Request) -> JSONResponse:
        raw = await request.body()
        try:
            try:
                body = json.loads(raw)
            except (ValueError, RecursionError) as err:  # JSONDecodeError, bad UTF-8, nesting
                raise RequestError(f"the body is not valid JSON ({err})", 400) from err
            parsed = service.parse(body)
        except RequestError as err:
            service.stats["bad_requests"] += 1
            logger.info("bad /act request (%d): %s", err.status, err)
            return error(err.status, str(err))
        try:
            reply = await service.submit(parsed)
        except Exception as err:
            return error(500, f"the policy failed on this request: {type(err).__name__}: {err}")
        return JSONResponse(reply)

    async def http_error(request: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, HTTPException)
        return error(
            exc.status_code,
            f"{exc.detail} ({request.method} {request.url.path}); "
            "endpoints: GET /health, GET /metadata, GET /stats, POST /act",
        )

    async def server_error(request: Request, exc: Exception) -> JSONResponse:
        logger.exception("unhandled error on %s", request.url.path)
        return error(500, f"internal error: {type(exc).__name__}: {exc}")

    @contextlib.asynccontextmanager
    async def lifespan(app: Any):
        await service.start()
        try:
            yield
        finally:
            await service.stop()

    return Starlette(
        routes=[
            Route("/health", health, methods=["GET"]),
            Route("/metadata", metadata, methods=["GET"]),
            Route("/stats", stats, methods=["GET"]),
            Route("/act", act, methods=["POST"]),
        ],
        exception_handlers={HTTPException: http_error, Exception: server_error},
        lifespan=lifespan,
    )


def _uvicorn_server(service: PolicyService, host: str, port: int) -> Any:
    import uvicorn

    config = uvicorn.Config(
        build_app(service),
        host=host,
        port=port,
        log_level="warning",
        access_log=False,
        lifespan="on",
        loop="asyncio",
        http="h11",
        ws="none",
    )
    return uvicorn.Server(config)


class ServerThread:
    """Run a :class:`PolicyService` behind uvicorn in a background thread (tests, benchmarks).

    Args:
        service: what to serve.
        host: loopback by default.
        port: 0 picks a free port (see :attr:`port` once started).
        timeout: seconds to wait for the server to start.
    """

    def __init__(
        self, service: PolicyService, host: str = "127.0.0.1", port: int = 0, timeout: float = 30.0
    ) -> None:
        self.service, self.host, self.timeout = service, host, timeout
        self.server = _uvicorn_server(service, host, port)
        self.thread = threading.Thread(target=self.server.run, name="mpcot-serve", daemon=True)
        self.port = port

    @property
    def url(self) -> str:
        """``http://host:port`` of the running server."""
        return f"http://{self.host}:{self.port}"

    def start(self) -> ServerThread:
        """Start and wait until the server accepts connections."""
        self.thread.start()
        deadline = time.monotonic() + self.timeout
        while not (self.server.started and self.service.ready):
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError(f"the policy server did not start within {self.timeout} s")
            time.sleep(0.01)
        self.port = self.server.servers[0].sockets[0].getsockname()[1]
        return self

    def stop(self) -> None:
        """Ask the server to exit and wait for its thread."""
        self.server.should_exit = True
        self.thread.join(self.timeout)

    def __enter__(self) -> ServerThread:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port that is free on ``host`` right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind((host, 0))
        return int(sock.getsockname()[1])


# ------------------------------------------------------------------------------------------ CLI
def _budget_arg(text: str) -> tuple[int, int]:
    try:
        k, m = (int(x) for x in text.split(","))
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"budget must be K,M (two integers), got {text!r}"
        ) from err
    return k, m


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot serve`` and ``mpcot bench-serve`` (told apart by ``parser.prog``)."""
    bench = parser.prog.endswith("bench-serve")
    parser.set_defaults(serving_command="bench-serve" if bench else "serve")
    parser.add_argument("checkpoint", help="folder written by MPCoTPolicy.save_pretrained")
    parser.add_argument("--host", default="127.0.0.1", help="bind address (default: 127.0.0.1)")
    parser.add_argument(
        "--port",
        type=int,
        default=0 if bench else DEFAULT_PORT,
        help=f"port (default: {'a free one' if bench else DEFAULT_PORT})",
    )
    parser.add_argument("--device", default="cpu", choices=["cpu", "cuda"], help="policy device")
    parser.add_argument("--budget", type=_budget_arg, default=None, help="default K,M")
    parser.add_argument("--task", default=None, help="registry task (default: task.json's)")
    parser.add_argument("--max-batch", type=int, default=16, help="requests per forward pass")
    parser.add_argument(
        "--max-wait-ms", type=float, default=0.0, help="wait for more requests (default: 0)"
    )
    parser.add_argument(
        "--delay-ms", type=float, default=0.0, help="injected delay per forward pass"
    )
    parser.add_argument("--threads", type=int, default=1, help="torch threads (default: 1)")
    parser.add_argument(
        "--selection",
        choices=list(CHUNK_SELECTIONS),
        default="aggregate",
        help="default chunk selection of a request that names none (coherent: the path that "
        "continues the request's previous_chunk)",
    )
    if bench:
        parser.add_argument(
            "--clients", default="1,4,16", help="concurrency levels (default: 1,4,16)"
        )
        parser.add_argument(
            "--requests", type=int, default=400, help="timed requests per level (default: 400)"
        )
        parser.add_argument("--warmup", type=int, default=20, help="untimed requests per client")
        parser.add_argument(
            "--control-hz",
            type=float,
            default=0.0,
            help="also run a control loop at this rate, synchronous vs asynchronous chunk "
            "execution, and report its jitter (default: off)",
        )
        parser.add_argument(
            "--control-steps", type=int, default=100, help="control-loop steps (default: 100)"
        )
        parser.add_argument(
            "--threshold",
            type=int,
            default=None,
            help="asynchronous execution: ask for a chunk at this many queued actions "
            "(default: H // 2)",
        )
        parser.add_argument(
            "--sim-episodes",
            type=int,
            default=0,
            help="with --control-hz: also run this many simulated episodes (evaluation seeds "
            "10000+) through the server at that rate, synchronous vs asynchronous, and report "
            "their success (default: 0)",
        )
        parser.add_argument(
            "--blend",
            type=float,
            default=1.0,
            help="with --sim-episodes: also run asynchronous execution with chunk smoothing, "
            "a new chunk weighted by this on the steps it shares with the queue (LeRobot: 0.7; "
            "default 1: off)",
        )
        parser.add_argument("--out", default=None, help="also write the rows as JSON here")


def run(args: argparse.Namespace, stream: IO[str] | None = None) -> int:
    """Run ``mpcot serve`` (blocks until interrupted) or ``mpcot bench-serve``."""
    if getattr(args, "serving_command", "serve") == "bench-serve":
        print(_bench(args), file=stream or sys.stdout)
        return 0
    torch.set_num_threads(int(args.threads))
    service = PolicyService.from_pretrained(
        args.checkpoint,
        device=args.device,
        task=args.task,
        budget=args.budget,
        max_batch=args.max_batch,
        max_wait_ms=args.max_wait_ms,
        delay_ms=args.delay_ms,
        selection=args.selection,
    )
    server = _uvicorn_server(service, args.host, args.port)
    logger.info("serving %s at http://%s:%d", args.checkpoint, args.host, args.port)
    server.run()
    return 0


def _percentile(values: Sequence[float], q: float) -> float:
    ordered = sorted(values)
    index = min(len(ordered) - 1, max(0, math.ceil(q * len(ordered)) - 1))
    return ordered[index]


def _example_observation(meta: Mapping[str, Any]) -> dict[str, Any]:
    g = torch.Generator().manual_seed(0)
    obs: dict[str, Any] = {}
    for name, spec in meta["observation"].items():
        if not (spec.get("required") or (name == "state_history" and meta["state_history"])):
            continue
        shape = [d or 128 for d in spec["shape"]]
        if spec["dtype"] == "uint8":
            obs[name] = torch.randint(0, 256, shape, generator=g).to(torch.uint8)
        else:
            obs[name] = torch.randn(shape, generator=g)
    return obs


@torch.no_grad()
def _in_process_ms(policy: Any, obs: Mapping[str, Any], instruction: str, budget, n: int) -> list:
    td = TensorDict(
        {"observation": {k: v.unsqueeze(0) for k, v in obs.items()}, INSTRUCTION_KEY: instruction},
        batch_size=[1],
    )
    times = []
    with policy.budget(*budget):
        for i in range(n + 10):
            start = time.perf_counter()
            policy(td.clone())
            if i >= 10:
                times.append((time.perf_counter() - start) * 1000.0)
    return times


def _bench(args: argparse.Namespace) -> str:
    from mpcot_rl.evaluation import load_policy

    torch.set_num_threads(int(args.threads))
    levels = [int(c) for c in str(args.clients).split(",")]
    port = args.port or free_port(args.host)
    command = [sys.executable, "-m", "mpcot_rl.cli", "--log-level", "WARNING", "serve"]
    command += [str(args.checkpoint), "--host", args.host, "--port", str(port)]
    command += ["--device", args.device, "--max-batch", str(args.max_batch)]
    command += ["--max-wait-ms", str(args.max_wait_ms), "--delay-ms", str(args.delay_ms)]
    command += ["--threads", str(args.threads)]
    if args.budget:
        command += ["--budget", f"{args.budget[0]},{args.budget[1]}"]
    if args.task:
        command += ["--task", args.task]
    if not 0.0 < float(getattr(args, "blend", 1.0)) <= 1.0:
        raise ValueError(f"--blend must be in (0, 1] (1: no smoothing), got {args.blend}")
    url = f"http://{args.host}:{port}"
    proc = subprocess.Popen(command)
    try:
        _wait_healthy(url, proc, timeout=180.0)
        probe = PolicyClient(url)
        meta = probe.metadata()
        budget = tuple(meta["budget"]["default"])
        instruction = meta["instruction"] or "pick up the red cube"
        obs = _example_observation(meta)
        policy = load_policy(args.checkpoint, budget=budget, device=args.device)
        baseline = _in_process_ms(policy, obs, instruction, budget, max(50, args.requests // 2))
        rows = []
        for clients in levels:
            per_client = max(1, math.ceil(args.requests / clients))
            before = probe.stats()
            times, wall = _load(url, clients, per_client, args.warmup, obs, instruction, budget)
            after = probe.stats()
            passes = after["forward_passes"] - before["forward_passes"]
            served = after["requests"] - before["requests"]
            rows.append(
                {
                    "clients": clients,
                    "requests": len(times),
                    "median_ms": statistics.median(times),
                    "p90_ms": _percentile(times, 0.9),
                    "throughput_rps": len(times) / wall,
                    "mean_batch": served / max(passes, 1),
                }
            )
        baseline += _in_process_ms(policy, obs, instruction, budget, max(50, args.requests // 2))
        loops = []
        if args.control_hz > 0:
            threshold = int(meta["horizon"]) // 2 if args.threshold is None else args.threshold
            for mode, level in (("synchronous", 0), ("asynchronous", threshold)):
                with PolicyClient(url) as client:
                    row = _control_jitter(
                        lambda o, c=client: c.act(o, instruction, budget),
                        obs,
                        level,
                        args.control_hz,
                        args.control_steps,
                    )
                loops.append({"mode": mode, "threshold": level, **row})
        sims = []
        if args.control_hz > 0 and args.sim_episodes > 0:
            from mpcot_rl.seeds import episode_seeds

            task = args.task or meta.get("task")
            if not task:
                raise ValueError("--sim-episodes needs a task: pass --task (no task.json)")
            modes = [("synchronous", 0, 1.0), ("asynchronous", threshold, 1.0)]
            if args.blend < 1.0:
                modes.append((f"asynchronous, blend {args.blend:g}", threshold, args.blend))
            for mode, level, blend in modes:
                sim = closed_loop_through_server(
                    url,
                    task,
                    episode_seeds(args.sim_episodes),
                    threshold=level,
                    control_hz=args.control_hz,
                    budget=budget,
                    blend=blend,
                )
                sims.append({"mode": mode, "threshold": level, "blend": blend, "task": task, **sim})
        probe.close()
    finally:
        proc.terminate()
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
    out: list[str] = []
    base_med, base_p90 = statistics.median(baseline), _percentile(baseline, 0.9)
    out.append(
        f"bench-serve {args.checkpoint}: budget {list(budget)}, device {args.device}, "
        f"max_batch {args.max_batch}, max_wait_ms {args.max_wait_ms}, delay_ms {args.delay_ms}; "
        f"in-process policy call (batch 1): median {base_med:.3f} ms, p90 {base_p90:.3f} ms"
    )
    out.append(
        "| clients | requests | median ms | p90 ms | req/s | mean batch | overhead ms | ratio |"
    )
    out.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for r in rows:
        r["in_process_median_ms"] = base_med
        r["overhead_ms"] = r["median_ms"] - base_med
        r["ratio"] = r["median_ms"] / base_med
        out.append(
            f"| {r['clients']} | {r['requests']} | {r['median_ms']:.3f} | {r['p90_ms']:.3f} | "
            f"{r['throughput_rps']:.0f} | {r['mean_batch']:.2f} | {r['overhead_ms']:.3f} | "
            f"{r['ratio']:.1f}x |"
        )
    if loops:
        out.append(
            f"control loop at {args.control_hz:g} Hz ({1000 / args.control_hz:.1f} ms period), "
            f"{args.control_steps} steps, server delay {args.delay_ms:g} ms:"
        )
        out.append(
            "| execution | threshold | period mean ms | period std ms | period max ms | "
            "stalls | stall ms | requests |"
        )
        out.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in loops:
            out.append(
                f"| {r['mode']} | {r['threshold']} | {r['period_mean_ms']:.2f} | "
                f"{r['period_std_ms']:.2f} | {r['period_max_ms']:.2f} | {r['stalls']} | "
                f"{r['stall_ms']:.1f} | {r['requests']} |"
            )
    if sims:
        out.append(
            f"{sims[0]['task']}, {sims[0]['episodes']} simulated episodes per row (evaluation "
            f"seeds) through the server at {args.control_hz:g} Hz, server delay "
            f"{args.delay_ms:g} ms:"
        )
        out.append(
            "| execution | threshold | success_once | success_at_end | period mean ms | "
            "period std ms | period max ms | stalls | requests |"
        )
        out.append("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for r in sims:
            out.append(
                f"| {r['mode']} | {r['threshold']} | {r['successes_once']}/{r['episodes']} | "
                f"{r['successes_at_end']}/{r['episodes']} | {r['period_mean_ms']:.2f} | "
                f"{r['period_std_ms']:.2f} | {r['period_max_ms']:.2f} | {r['stalls']} | "
                f"{r['requests']} |"
            )
    if args.out:
        body = {"rows": rows, "control": loops, "simulated": sims}
        Path(args.out).write_text(json.dumps(body, indent=2) + "\n")
    return "\n".join(out)


def _control_jitter(
    request: Callable[[Any], torch.Tensor],
    obs: Mapping[str, Any],
    threshold: int,
    hz: float,
    steps: int,
) -> dict[str, Any]:
    """A fixed-rate control loop fed by an :class:`AsyncChunkExecutor`; the step periods."""
    period = 1.0 / hz
    executor = AsyncChunkExecutor(request, threshold)
    ticks = []
    next_tick = time.perf_counter()
    try:
        for _ in range(steps):
            executor.step(obs)
            ticks.append(time.perf_counter())
            next_tick = max(next_tick + period, time.perf_counter())
            time.sleep(max(0.0, next_tick - time.perf_counter()))
    finally:
        executor.close()
    periods = [(b - a) * 1000.0 for a, b in itertools.pairwise(ticks)]
    return {
        "period_mean_ms": statistics.fmean(periods),
        "period_std_ms": statistics.pstdev(periods),
        "period_max_ms": max(periods),
        "stalls": executor.stalls,
        "stall_ms": executor.stall_seconds * 1000.0,
        "requests": executor.requests,
    }


def closed_loop_through_server(
    url: str,
    task: str,
    seeds: Sequence[int],
    *,
    threshold: int,
    control_hz: float,
    budget: Sequence[int] | None = None,
    max_episode_steps: int | None = None,
    record_actions: bool = False,
    blend: float = 1.0,
) -> dict[str, Any]:
    """Simulated episodes driven through the server by a fixed-rate control loop.

    A robot does not wait for its policy: here the ManiSkill env is stepped at ``control_hz``
    (sleeping to the next tick), and its actions come from an :class:`AsyncChunkExecutor`
    over ``PolicyClient.act``. ``threshold=0`` is synchronous execution (the loop stalls while
    each chunk is computed, then executes it open loop: the same actions as the in-process
    chunked actor); ``threshold > 0`` asks for the next chunk while actions are still queued,
    so inference overlaps execution and each new chunk replaces the rest of the old one
    (LeRobot's scheme). With a server delay (``mpcot serve --delay-ms``) the two differ in
    control-loop timing (stalls, period jitter) and in which observations the executed actions
    were computed from, so success can differ: this measures both.

    Args:
        url: a running ``mpcot serve``.
        task: registry task the served checkpoint acts in.
        seeds: one episode per seed (success is not terminal, as in evaluation).
        threshold: ask for a chunk when at most this many actions are queued (0: synchronous).
        control_hz: control rate of the loop.
        budget: ``(K, M)`` of every request (default: the server's).
        max_episode_steps: episode length (default: the task's evaluation horizon).
        record_actions: also return every executed action, per episode.
        blend: chunk smoothing of the executor (weight of a new chunk on the steps it shares
            with the queue; 1: replace).

    Returns:
        ``{"episodes", "successes_once", "successes_at_end", "period_mean_ms",
        "period_std_ms", "period_max_ms", "stalls", "stall_ms", "requests", "per_episode"}``
        (``"actions"`` too with ``record_actions``).
    """
    from mpcot_rl.envs import get_task
    from mpcot_rl.evaluation import make_eval_env, step_with_action

    if control_hz <= 0:
        raise ValueError(f"control_hz must be > 0, got {control_hz}")
    seeds = [int(x) for x in seeds]
    period = 1.0 / control_hz
    with PolicyClient(url) as client:
        meta = client.metadata()
        spec = meta["observation"]
        history = bool(meta.get("state_history"))
        names = [k for k in spec if k not in ("previous_state", "state_history")]
        image = spec.get("image")
        env = make_eval_env(
            task,
            seeds,
            obs_mode="rgb" if image else "state",
            image_size=int(image["shape"][-1] or 128) if image else 128,
            max_episode_steps=max_episode_steps,
        )
        horizon = int(max_episode_steps or get_task(task).eval_horizon)
        instruction = meta.get("instruction")

        def request(obs: Mapping[str, Any]) -> torch.Tensor:
            return client.act(obs, instruction, budget)

        executor = AsyncChunkExecutor(request, threshold, blend=blend)
        per_episode, periods, actions = [], [], []
        try:
            for seed in seeds:
                td = env.reset()
                executor.reset()
                previous = td.get(("observation", "state"))
                done, success_once, success = False, False, False
                steps, episode_actions, ticks = 0, [], []
                next_tick = time.perf_counter()
                while not done and steps < horizon:
                    obs = {k: td.get(("observation", k)) for k in names}
                    if history:
                        obs["previous_state"] = previous
                    action = executor.step(obs)
                    ticks.append(time.perf_counter())
                    previous = td.get(("observation", "state"))
                    td, success, done = step_with_action(env, td, action)
                    success_once = success_once or success
                    steps += 1
                    if record_actions:
                        episode_actions.append(action.clone())
                    next_tick = max(next_tick + period, time.perf_counter())
                    time.sleep(max(0.0, next_tick - time.perf_counter()))
                periods += [(b - a) * 1000.0 for a, b in itertools.pairwise(ticks)]
                per_episode.append(
                    {
                        "seed": seed,
                        "success_once": int(success_once),
                        "success_at_end": int(success),
                        "steps": steps,
                    }
                )
                if record_actions:
                    actions.append(torch.stack(episode_actions))
        finally:
            executor.close()
            env.close()
    out: dict[str, Any] = {
        "episodes": len(per_episode),
        "successes_once": sum(e["success_once"] for e in per_episode),
        "successes_at_end": sum(e["success_at_end"] for e in per_episode),
        "period_mean_ms": statistics.fmean(periods) if periods else 0.0,
        "period_std_ms": statistics.pstdev(periods) if periods else 0.0,
        "period_max_ms": max(periods, default=0.0),
        "stalls": executor.stalls,
        "stall_ms": executor.stall_seconds * 1000.0,
        "requests": executor.requests,
        "per_episode": per_episode,
    }
    if record_actions:
        out["actions"] = actions
    return out


def _wait_healthy(url: str, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited with status {proc.returncode}")
        try:
            with PolicyClient(url, timeout=2.0) as client:
                if client.health().get("status") == "ok":
                    return
        except (OSError, ServerError, http.client.HTTPException):
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the server at {url} was not healthy within {timeout:.0f} s")


def _load(
    url: str,
    clients: int,
    per_client: int,
    warmup: int,
    obs: Mapping[str, Any],
    instruction: str,
    budget: Sequence[int],
) -> tuple[list[float], float]:
    """``clients`` threads, each with its own connection, ``per_client`` timed requests each."""
    times: list[list[float]] = [[] for _ in range(clients)]
    barrier = threading.Barrier(clients + 1)
    errors: list[BaseException] = []

    def worker(i: int) -> None:
        try:
            with PolicyClient(url) as client:
                body = client.encode_observation(obs)
                for _ in range(warmup):
                    client.query(body, instruction, budget)
                barrier.wait()
                for _ in range(per_client):
                    start = time.perf_counter()
                    client.query(body, instruction, budget)
                    times[i].append((time.perf_counter() - start) * 1000.0)
        except BaseException as err:
            errors.append(err)
            barrier.abort()

    threads = [threading.Thread(target=worker, args=(i,), daemon=True) for i in range(clients)]
    for t in threads:
        t.start()
    with contextlib.suppress(threading.BrokenBarrierError):
        barrier.wait()
    start = time.perf_counter()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    if errors:
        raise RuntimeError(f"a benchmark client failed: {errors[0]}") from errors[0]
    return [t for row in times for t in row], wall
