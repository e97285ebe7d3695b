"""The client side of deployment: talk to ``mpcot serve`` and act with the served policy.

:class:`PolicyClient` is the HTTP client (standard library only, one keep-alive connection);
:meth:`PolicyClient.as_module` turns it into a TensorDict module (:class:`RemotePolicy`) that
reads what the policy reads and writes ``("vla_action", "chunk")``, so it runs under the
project's chunked execution and in TorchRL collectors (:func:`remote_chunked_actor`).
:class:`AsyncChunkExecutor` is LeRobot's asynchronous scheme: an action queue that asks for the
next chunk when it falls below a threshold, so inference overlaps execution. The server is
:mod:`mpcot_rl.serving` (which re-exports these names); this module does not import it, nor
anything that loads a checkpoint, so a robot-side process needs only this file's dependencies.

Example:
    >>> from mpcot_rl.client import PolicyClient, encode_png
    >>> import torch
    >>> encode_png(torch.zeros(3, 2, 2, dtype=torch.uint8))[:8]
    'iVBORw0K'
"""

from __future__ import annotations

import base64
import collections
import contextlib
import http.client
import io
import json
import logging
import threading
import time
import urllib.parse
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase

from mpcot_rl.backbones import INSTRUCTION_KEY, instruction_strings

__all__ = [
    "DEFAULT_PORT",
    "AsyncChunkExecutor",
    "PolicyClient",
    "RemotePolicy",
    "ServerError",
    "encode_png",
    "remote_chunked_actor",
]

logger = logging.getLogger(__name__)

DEFAULT_PORT = 8777
"""The port ``mpcot serve`` listens on by default."""


def encode_png(image: torch.Tensor | np.ndarray) -> str:
    """Base64 PNG of a uint8 image ``[3, H, W]`` (or ``[H, W, 3]``), for ``/act`` requests."""
    from PIL import Image

    array = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if array.ndim == 3 and array.shape[0] == 3 and array.shape[-1] != 3:
        array = array.transpose(1, 2, 0)
    buffer = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(array, dtype=np.uint8)).save(buffer, format="PNG")
    return base64.b64encode(buffer.getvalue()).decode("ascii")


# ---------------------------------------------------------------------------------- the client
class ServerError(RuntimeError):
    """The server answered with an error: ``status`` and its ``{"error": ...}`` message."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(f"HTTP {status}: {message}")
        self.status, self.message = status, message


def _to_list(value: Any) -> Any:
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


class PolicyClient:
    """Client of ``mpcot serve`` (standard library only; one keep-alive connection, thread-safe).

    Args:
        url: the server, e.g. ``http://127.0.0.1:8777``.

    Keyword Args:
        timeout: seconds per request.
        image_format: how images are sent: ``"png"`` (base64 PNG) or ``"list"`` (nested uint8).
    """

    def __init__(
        self,
        url: str = f"http://127.0.0.1:{DEFAULT_PORT}",
        *,
        timeout: float = 30.0,
        image_format: str = "png",
    ) -> None:
        parts = urllib.parse.urlsplit(url)
        if parts.scheme != "http" or not parts.hostname:
            raise ValueError(f"url must look like http://HOST:PORT, got {url!r}")
        if image_format not in ("png", "list"):
            raise ValueError(f"image_format must be 'png' or 'list', got {image_format!r}")
        self.url = url.rstrip("/")
        self.host, self.port = parts.hostname, parts.port or 80
        self.timeout, self.image_format = timeout, image_format
        self._conn: http.client.HTTPConnection | None = None
        self._lock = threading.Lock()
        self._metadata: dict[str, Any] | None = None

    # ---------------------------------------------------------------------------- transport
    def _request(self, method: str, path: str, body: Any = None) -> dict[str, Any]:
        data = None if body is None else json.dumps(body).encode()
        headers = {"Content-Type": "application/json"} if data is not None else {}
        with self._lock:
            for attempt in (0, 1):
                if self._conn is None:
                    self._conn = http.client.HTTPConnection(
                        self.host, self.port, timeout=self.timeout
                    )
                try:
                    self._conn.request(method, path, body=data, headers=headers)
                    response = self._conn.getresponse()
                    raw = response.read()
                    break
                except (http.client.HTTPException, ConnectionError, BrokenPipeError):
                    # a kept-alive connection the server closed: reconnect once
                    self._conn.close()
                    self._conn = None
                    if attempt:
                        raise
        try:
            payload = json.loads(raw) if raw else {}
        except json.JSONDecodeError:
            payload = {"error": raw.decode(errors="replace")}
        if response.status >= 400:
            raise ServerError(response.status, str(payload.get("error", payload)))
        return payload

    def close(self) -> None:
        """Close the connection."""
        with self._lock:
            if self._conn is not None:
                self._conn.close()
                self._conn = None

    def __del__(self) -> None:  # a client owned by a collector's actor is never closed by hand
        with contextlib.suppress(Exception):
            if self._conn is not None:
                self._conn.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------------------ calls
    def health(self) -> dict[str, Any]:
        """``GET /health``."""
        return self._request("GET", "/health")

    def metadata(self) -> dict[str, Any]:
        """``GET /metadata`` (fetched once, then cached)."""
        if self._metadata is None:
            self._metadata = self._request("GET", "/metadata")
        return self._metadata

    def stats(self) -> dict[str, Any]:
        """``GET /stats``: requests, forward passes, batch sizes."""
        return self._request("GET", "/stats")

    def encode_observation(self, observation: Mapping[str, Any]) -> dict[str, Any]:
        """JSON-ready observation: vectors as lists, images as base64 PNG or nested lists."""
        out: dict[str, Any] = {}
        for key, value in observation.items():
            if isinstance(value, torch.Tensor | np.ndarray) and value.ndim == 3:
                out[key] = encode_png(value) if self.image_format == "png" else _to_list(value)
            else:
                out[key] = _to_list(value)
        return out

    def query(
        self,
        observation: Mapping[str, Any],
        instruction: str | None = None,
        budget: Sequence[int] | None = None,
        *,
        selection: str | None = None,
        previous_chunk: Any = None,
        executed_steps: int | None = None,
    ) -> dict[str, Any]:
        """``POST /act``: the whole reply (chunk, paths, budget, latency_ms, batch_size; with
        coherent selection the ``path`` taken). Arguments as :meth:`act`."""
        body: dict[str, Any] = {"observation": self.encode_observation(observation)}
        if instruction is not None:
            body["instruction"] = instruction
        if budget is not None:
            body["budget"] = [int(b) for b in budget]
        if selection is not None:
            body["selection"] = selection
        if previous_chunk is not None:
            body["previous_chunk"] = _to_list(previous_chunk)
        if executed_steps is not None:
            body["executed_steps"] = int(executed_steps)
        return self._request("POST", "/act", body)

    def act(
        self,
        observation: Mapping[str, Any],
        instruction: str | None = None,
        budget: Sequence[int] | None = None,
        *,
        selection: str | None = None,
        previous_chunk: Any = None,
        executed_steps: int | None = None,
    ) -> torch.Tensor:
        """The action chunk ``[H, A]`` (float32) for one observation.

        Args:
            observation: ``{"state": [S], "image": uint8 [3, H, W], ...}`` (tensors, arrays or
                lists); a state-history checkpoint also takes ``previous_state`` or
                ``state_history``.
            instruction: the language instruction (default: the task's, if the server knows it).
            budget: ``(K, M)`` (default: the server's).
            selection: ``"aggregate"`` or ``"coherent"`` (default: the server's;
                :meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`).
            previous_chunk: with coherent selection, the chunk ``[H, A]`` just executed (env
                units); None at an episode's first query (the scorer's top path).
            executed_steps: how many steps of ``previous_chunk`` ran (default: all H).

        Raises:
            ServerError: the server refused the request (its message says why).
        """
        reply = self.query(
            observation,
            instruction,
            budget,
            selection=selection,
            previous_chunk=previous_chunk,
            executed_steps=executed_steps,
        )
        return torch.tensor(reply["chunk"], dtype=torch.float32)

    def as_module(
        self, budget: Sequence[int] | None = None, *, selection: str | None = None
    ) -> RemotePolicy:
        """This client as a TensorDict module that stands in for the policy."""
        return RemotePolicy(self, budget=budget, selection=selection)


class RemotePolicy(TensorDictModuleBase):
    """A served policy as a TensorDict module: reads what the policy reads, writes
    ``("vla_action", "chunk")`` [*B, H, A] (one ``/act`` request per batch element).

    With ``selection="coherent"`` each query past an episode's first also sends the chunk just
    executed (``("vla_action", "chunk")``, where TorchRL's ``MultiStepActorWrapper`` caches it)
    as ``previous_chunk``, so the server picks the path that continues it, as the in-process
    policy does (:meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`).

    Args:
        client: the server's client.
        budget: ``(K, M)`` for every query (default: the server's).
        selection: ``"aggregate"`` or ``"coherent"`` (default: the server's).
        executed_steps: steps of each chunk executed before the next query (the replan
            interval; default: all H).
    """

    def __init__(
        self,
        client: PolicyClient,
        *,
        budget: Sequence[int] | None = None,
        selection: str | None = None,
        executed_steps: int | None = None,
    ) -> None:
        super().__init__()
        self.client, self.budget = client, None if budget is None else tuple(budget)
        self.selection, self.executed_steps = selection, executed_steps
        meta = client.metadata()
        self.horizon, self.action_dim = int(meta["horizon"]), int(meta["action_dim"])
        obs = meta["observation"]
        names = [k for k in obs if k != "previous_state"]
        if meta.get("state_history"):
            names = [k for k in names if k != "state"]  # the env's CatFrames writes the history
        self.obs_names = names
        self.in_keys = [("observation", k) for k in names] + [INSTRUCTION_KEY]
        self.out_keys = [("vla_action", "chunk")]
        default = (meta.get("selection") or {}).get("default", "aggregate")
        self.coherent = (selection or default) == "coherent"

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        shape = tensordict.batch_size
        flat = tensordict.reshape(-1) if len(shape) else tensordict.unsqueeze(0)
        n = flat.batch_size[0]
        raw = flat.get(INSTRUCTION_KEY, None)
        instructions = instruction_strings(raw, (n,)) if raw is not None else [None] * n
        previous = flat.get(("vla_action", "chunk"), None) if self.coherent else None
        if previous is not None and previous.shape[:1] != (n,):
            previous = None
        is_init = flat.get("is_init", None)
        chunks = []
        for i in range(n):
            obs = {k: flat.get(("observation", k))[i] for k in self.obs_names}
            fresh = previous is None or (is_init is not None and bool(is_init[i].any()))
            chunks.append(
                self.client.act(
                    obs,
                    instructions[i],
                    self.budget,
                    selection=self.selection,
                    previous_chunk=None if fresh else previous[i],
                    executed_steps=None if fresh else self.executed_steps,
                )
            )
        chunk = torch.stack(chunks).reshape(*shape, self.horizon, self.action_dim)
        vla_action = tensordict.get("vla_action", None)
        if vla_action is None or vla_action.batch_size != shape:
            vla_action = TensorDict({}, batch_size=shape, device=tensordict.device)
            tensordict.set("vla_action", vla_action)
        vla_action.set("chunk", chunk.to(tensordict.device) if tensordict.device else chunk)
        return tensordict

    def as_chunked_actor(
        self, n_steps: int | None = None, *, replan_interval: int | None = None
    ) -> TensorDictModuleBase:
        """Under TorchRL's ``MultiStepActorWrapper``, like
        :meth:`mpcot_rl.MPCoTPolicy.as_chunked_actor` (predict H, execute H steps)."""
        from mpcot_rl.envs import chunked_actor

        n = self.horizon if n_steps is None else n_steps
        return chunked_actor(self, n, replan_interval=replan_interval)


def remote_chunked_actor(
    url: str, budget: Sequence[int] | None = None, selection: str | None = None
) -> TensorDictModuleBase:
    """The served policy at ``url`` under chunked execution: a picklable actor factory for
    collector workers (``functools.partial(remote_chunked_actor, url)``), in the place of a
    checkpoint's ``policy.as_chunked_actor()``; ``selection`` as :class:`RemotePolicy`."""
    return PolicyClient(url).as_module(budget, selection=selection).as_chunked_actor()


# ------------------------------------------------------------------- asynchronous execution
class AsyncChunkExecutor:
    """LeRobot's asynchronous chunk execution: an action queue refilled in the background.

    Each control step calls :meth:`step` with the current observation and gets one action. When
    at most ``threshold`` actions are queued (and no request is in flight), a request for the next
    chunk starts in a background thread with the current observation, so inference overlaps the
    execution of the actions still queued. A chunk computed from the observation of step ``t0``
    holds the actions of steps ``t0, t0 + 1, ...``: when it arrives, the actions of the steps
    executed meanwhile are dropped and the rest replace the queue. :meth:`step` waits only when
    the queue is dry (a *stall*). ``threshold=0`` is synchronous execution (predict H, execute H).

    Chunk smoothing: with ``blend < 1`` the steps the new chunk shares with the actions still
    queued get ``blend * new + (1 - blend) * old`` instead of the new action alone (LeRobot's
    weighted-average aggregation, which uses 0.7 for the new chunk); steps only the new chunk
    covers are taken as they are. ``blend=1`` replaces the queue.

    Args:
        request: ``observation -> chunk [H, A]`` (e.g. ``PolicyClient(url).act``).
        threshold: ask for the next chunk when at most this many actions remain queued.
        clock: time source (seconds) for the stall statistics.
        blend: weight of the new chunk on the steps it shares with the queue, in (0, 1].

    Example:
        >>> ex = AsyncChunkExecutor(lambda t: torch.arange(4.0).add(t).unsqueeze(-1), 2)
        >>> [float(ex.step(t)) for t in range(6)]  # the chunk of step t0 holds steps t0, t0+1..
        [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
        >>> ex.close()
    """

    def __init__(
        self,
        request: Callable[[Any], torch.Tensor],
        threshold: int,
        *,
        clock: Callable[[], float] = time.perf_counter,
        blend: float = 1.0,
    ) -> None:
        if isinstance(threshold, bool) or not isinstance(threshold, int) or threshold < 0:
            raise ValueError(f"threshold must be an integer >= 0, got {threshold!r}")
        if not 0.0 < float(blend) <= 1.0:
            raise ValueError(f"blend must be in (0, 1] (1: replace the queue), got {blend!r}")
        self.blend = float(blend)
        self.request, self.threshold, self.clock = request, threshold, clock
        self.queue: collections.deque[tuple[int, torch.Tensor]] = collections.deque()
        self.t = 0
        self.episode = 0
        self.stalls = 0
        self.stall_seconds = 0.0
        self.requests = 0
        self._cond = threading.Condition()
        self._in_flight = False
        self._error: BaseException | None = None
        self._threads: list[threading.Thread] = []

    def _fetch(self, observation: Any, t0: int, episode: int) -> None:
        try:
            chunk = self.request(observation)
            error = None
        except Exception as err:  # re-raised by step()
            chunk, error = None, err
        with self._cond:
            self._in_flight = False
            if error is not None:
                self._error = error
            elif episode == self.episode:  # a chunk of a previous episode is dropped
                old = dict(self.queue) if self.blend < 1.0 else {}
                w = self.blend
                self.queue = collections.deque(
                    (t0 + i, w * a + (1.0 - w) * old[t0 + i] if t0 + i in old else a)
                    for i, a in enumerate(chunk)
                    if t0 + i >= self.t
                )
            self._cond.notify_all()

    def _launch(self, observation: Any) -> None:
        self._in_flight = True
        self.requests += 1
        thread = threading.Thread(
            target=self._fetch, args=(observation, self.t, self.episode), daemon=True
        )
        self._threads = [t for t in self._threads if t.is_alive()]
        self._threads.append(thread)
        thread.start()

    def step(self, observation: Any) -> torch.Tensor:
        """The action of the current step; may start a request, waits only if the queue is dry.

        Raises:
            Exception: whatever the request function raised.
        """
        with self._cond:
            if self._error is not None:
                raise self._error
            if not self._in_flight and len(self.queue) <= self.threshold:
                self._launch(observation)
            if not self.queue:
                self.stalls += 1
                start = self.clock()
                while not self.queue:
                    if self._error is not None:
                        raise self._error
                    if not self._in_flight:  # the chunk came back stale: ask again
                        self._launch(observation)
                    self._cond.wait(1.0)
                self.stall_seconds += self.clock() - start
            step, action = self.queue.popleft()
            if step != self.t:  # pragma: no cover - an invariant, kept cheap
                raise RuntimeError(f"queued action of step {step} at step {self.t}")
            self.t += 1
            return action

    def reset(self) -> None:
        """A new episode: forget queued actions; a chunk still in flight is dropped on arrival."""
        with self._cond:
            self.queue.clear()
            self.t = 0
            self.episode += 1

    def close(self, timeout: float = 10.0) -> None:
        """Wait (at most ``timeout`` s each) for requests still in flight."""
        for thread in self._threads:
            thread.join(timeout)
