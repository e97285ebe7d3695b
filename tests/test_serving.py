"""The policy server and its client, tested by real HTTP clients on loopback (127.0.0.1)."""

from __future__ import annotations

import http.client
import json
import threading
import time
import urllib.parse
from pathlib import Path

import pytest
import torch
from tensordict import NonTensorData, TensorDict
from torchrl.data import Bounded, Composite, NonTensor, Unbounded
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from mpcot_rl import ActionNormalizer, MPCoTPolicy, PolicyConfig
from mpcot_rl.serving import (
    AsyncChunkExecutor,
    PolicyClient,
    PolicyService,
    ServerError,
    ServerThread,
    encode_png,
    remote_chunked_actor,
)

S, A, H, D = 6, 3, 4, 16
INSTRUCTION = "push the cube"


def _policy(**kw) -> MPCoTPolicy:
    torch.manual_seed(0)
    base = dict(state_dim=S, dim=D, backbone_hidden=16, horizon=H, action_dim=A, head_hidden=16)
    config = PolicyConfig(**{**base, **kw})
    normalizer = ActionNormalizer(A, loc=[0.5, -1.0, 0.0], scale=[2.0, 0.5, 1.0])
    return MPCoTPolicy(config, normalizer=normalizer)


def _checkpoint(path: Path, **kw) -> Path:
    return _policy(**kw).save_pretrained(path)


@torch.no_grad()
def _in_process(path: Path, observation: dict, budget, instruction: str = INSTRUCTION) -> dict:
    policy = MPCoTPolicy.from_pretrained(path)
    policy.decode_paths = False
    td = TensorDict(
        {
            "observation": {k: v.unsqueeze(0) for k, v in observation.items()},
            "language_instruction": instruction,
        },
        batch_size=[1],
    )
    with policy.budget(*budget):
        out = policy(td)
    return {
        "chunk": out["vla_action", "chunk"][0],
        "probs": out["paths", "probs"][0],
        "weight": out["paths", "weight"][0],
    }


def _raw(url: str, method: str, path: str, body: bytes | None = None) -> tuple[int, dict]:
    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    try:
        headers = {"Content-Type": "application/json"} if body is not None else {}
        conn.request(method, path, body=body, headers=headers)
        response = conn.getresponse()
        return response.status, json.loads(response.read())
    finally:
        conn.close()


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return _checkpoint(tmp_path_factory.mktemp("serve") / "policy")


@pytest.fixture(scope="module")
def server(ckpt: Path):
    torch.set_num_threads(1)
    with ServerThread(PolicyService.from_pretrained(ckpt)) as running:
        yield running


@pytest.fixture(scope="module")
def client(server: ServerThread):
    with PolicyClient(server.url) as c:
        yield c


# ------------------------------------------------------------------------- health and metadata
def test_health_and_metadata_of_a_bare_checkpoint(client: PolicyClient, ckpt: Path) -> None:
    assert client.health() == {"status": "ok"}
    meta = client.metadata()
    policy = MPCoTPolicy.from_pretrained(ckpt)
    # save_pretrained alone records no task: what the server cannot know is null
    assert meta["task"] is None and meta["instruction"] is None and meta["control_mode"] is None
    assert meta["instruction_required"] is True
    assert meta["observation"] == {"state": {"shape": [S], "dtype": "float32", "required": True}}
    assert (meta["action_dim"], meta["horizon"]) == (A, H)
    assert meta["budget"]["default"] == list(policy.config.inference_budget)
    assert meta["budget"]["width"] == [1, policy.config.max_width]
    assert meta["normalization"]["action"]["loc"] == pytest.approx([0.5, -1.0, 0.0])
    assert meta["normalization"]["action"]["scale"] == pytest.approx([2.0, 0.5, 1.0])
    assert meta["normalization"]["state"]["mean"] == pytest.approx([0.0] * S)


def test_metadata_uses_task_json(tmp_path: Path) -> None:
    path = _checkpoint(tmp_path / "p")
    (path / "task.json").write_text(json.dumps({"task": "PickCube", "obs_mode": "state"}))
    meta = PolicyService.from_pretrained(path).metadata()
    assert meta["task"] == "PickCube" and meta["control_mode"] == "pd_ee_delta_pos"
    assert meta["instruction"].startswith("pick up the red cube")
    assert meta["instruction_required"] is False and meta["obs_mode"] == "state"
    assert meta["action_reference"] == []
    # a checkpoint trained in another control mode is served in that mode, not the task's
    (path / "task.json").write_text(
        json.dumps({"task": "PickCube", "obs_mode": "state", "control_mode": "pd_joint_pos"})
    )
    assert PolicyService.from_pretrained(path).metadata()["control_mode"] == "pd_joint_pos"


# ------------------------------------------------------------------------------------ /act
@pytest.mark.parametrize("budget", [None, (0, 1), (3, 2), (7, 6)])
def test_served_chunk_equals_the_in_process_policy(client, ckpt, budget) -> None:
    state = torch.randn(S, generator=torch.Generator().manual_seed(3))
    reply = client.query({"state": state}, INSTRUCTION, budget)
    expected_budget = budget or tuple(client.metadata()["budget"]["default"])
    assert reply["budget"] == list(expected_budget)
    want = _in_process(ckpt, {"state": state}, expected_budget)
    torch.testing.assert_close(torch.tensor(reply["chunk"]), want["chunk"], atol=1e-5, rtol=0)
    torch.testing.assert_close(
        torch.tensor(reply["paths"]["probs"]), want["probs"], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(
        torch.tensor(reply["paths"]["weight"]), want["weight"], atol=1e-5, rtol=0
    )
    assert len(reply["paths"]["probs"]) == expected_budget[1]
    assert reply["latency_ms"] > 0
    tensor = client.act({"state": state.numpy()}, INSTRUCTION, budget)
    assert tensor.shape == (H, A) and tensor.dtype == torch.float32
    torch.testing.assert_close(tensor, want["chunk"], atol=1e-5, rtol=0)


GOOD = [0.1] * S
BAD_REQUESTS = [
    (b"{not json", 400, "not valid JSON"),
    (b"[1, 2]", 400, "JSON object"),
    ({"obs": {"state": GOOD}}, 422, "unknown keys ['obs']"),
    ({"instruction": INSTRUCTION}, 422, "'observation' must be an object"),
    ({"observation": {}, "instruction": INSTRUCTION}, 422, "missing observation key 'state'"),
    ({"observation": {"state": [0.1] * (S + 1)}, "instruction": INSTRUCTION}, 422, "shape [6]"),
    ({"observation": {"state": [[0.1] * S]}, "instruction": INSTRUCTION}, 422, "non-numeric"),
    ({"observation": {"state": ["a", *GOOD[1:]]}, "instruction": INSTRUCTION}, 422, "'a'"),
    ({"observation": {"state": [True, *GOOD[1:]]}, "instruction": INSTRUCTION}, 422, "True"),
    ({"observation": {"state": "0.1"}, "instruction": INSTRUCTION}, 422, "flat list of 6"),
    (b'{"observation": {"state": [NaN, 0, 0, 0, 0, 0]}, "instruction": "x"}', 422, "finite"),
    (b'{"observation": {"state": [1' + b"0" * 400 + b", 0, 0, 0, 0, 0]}}", 422, "finite"),
    (b"[" * 100_000 + b"]" * 100_000, 400, "not valid JSON"),
    (b"\xff\xfe", 400, "not valid JSON"),
    ({"observation": {"state": GOOD}, "instruction": 5}, 422, "instruction must be a string"),
    ({"observation": {"state": GOOD}}, 422, "instruction is required"),
    ({"observation": {"state": GOOD}, "instruction": "x", "budget": [1, 17]}, 422, "code bank"),
    ({"observation": {"state": GOOD}, "instruction": "x", "budget": [-1, 2]}, 422, "code bank"),
    ({"observation": {"state": GOOD}, "instruction": "x", "budget": [1]}, 422, "pair of integers"),
    ({"observation": {"state": GOOD}, "instruction": "x", "budget": ["1", 2]}, 422, "[K, M]"),
    ({"observation": {"state": GOOD}, "instruction": "x", "budget": [1.5, 2]}, 422, "[K, M]"),
    ({"observation": {"state": GOOD}, "instruction": "x", "selection": "best"}, 422, "one of"),
    (
        {"observation": {"state": GOOD}, "instruction": "x", "previous_chunk": [[0.0] * A] * H},
        422,
        "read only with selection 'coherent'",
    ),
    (
        {"observation": {"state": GOOD}, "instruction": "x", "selection": "coherent",
         "previous_chunk": [[0.0] * A] * (H - 1)},
        422,
        f"list of {H} actions of {A} numbers",
    ),
    (
        {"observation": {"state": GOOD}, "instruction": "x", "selection": "coherent",
         "previous_chunk": [[0.0] * A] * (H - 1) + [[0.0] * (A + 1)]},
        422,
        f"previous_chunk[{H - 1}] must have shape [{A}]",
    ),
    (
        {"observation": {"state": GOOD}, "instruction": "x", "selection": "coherent",
         "executed_steps": H + 1},
        422,
        f"executed_steps must be an integer from 1 to the chunk length {H}",
    ),
]  # fmt: skip


@pytest.mark.parametrize(("body", "status", "message"), BAD_REQUESTS)
def test_bad_requests_get_a_4xx_naming_the_problem(server, ckpt, body, status, message) -> None:
    raw = body if isinstance(body, bytes) else json.dumps(body).encode()
    code, reply = _raw(server.url, "POST", "/act", raw)
    assert code == status, reply
    assert set(reply) == {"error"} and message in reply["error"], reply["error"]
    # the server stays healthy and keeps answering correctly
    assert _raw(server.url, "GET", "/health") == (200, {"status": "ok"})
    code, good = _raw(
        server.url,
        "POST",
        "/act",
        json.dumps({"observation": {"state": GOOD}, "instruction": "x"}).encode(),
    )
    assert code == 200
    want = _in_process(ckpt, {"state": torch.tensor(GOOD)}, tuple(good["budget"]), "x")
    torch.testing.assert_close(torch.tensor(good["chunk"]), want["chunk"], atol=1e-5, rtol=0)


@torch.no_grad()
def test_coherent_requests_take_the_path_the_in_process_policy_takes(client, ckpt) -> None:
    """``selection: coherent`` with the chunk just executed: the same path and chunk as
    :meth:`MPCoTPolicy.set_chunk_selection` in process; without one, the scorer's top path."""
    assert client.metadata()["selection"] == {
        "default": "aggregate",
        "allowed": ["aggregate", "coherent"],
    }
    policy = MPCoTPolicy.from_pretrained(ckpt)
    policy.set_budget(3, 4)
    policy.set_chunk_selection("coherent", executed_steps=2)
    g = torch.Generator().manual_seed(11)
    state = torch.randn(S, generator=g)
    td = TensorDict(
        {"observation": {"state": state[None]}, "language_instruction": INSTRUCTION}, [1]
    )
    first = policy(td.clone())
    reply = client.query({"state": state}, INSTRUCTION, (3, 4), selection="coherent")
    assert reply["path"] == int(first["paths", "logits"].argmax())
    for trial in range(4):
        previous = torch.randn(H, A, generator=g) * 2
        td_c = td.clone()
        td_c["vla_action"] = TensorDict({"chunk": previous[None]}, [1])
        td_c["is_init"] = torch.zeros(1, 1, dtype=torch.bool)
        want = policy(td_c)
        got = client.query(
            {"state": state},
            INSTRUCTION,
            (3, 4),
            selection="coherent",
            previous_chunk=previous,
            executed_steps=2,
        )
        assert got["path"] == int(want["vla_action", "path"]), trial
        torch.testing.assert_close(
            torch.tensor(got["chunk"]), want["vla_action", "chunk"][0], atol=1e-5, rtol=0
        )
    # `mpcot serve --selection coherent` makes it the default of a request that names none
    import argparse

    from mpcot_rl import serving

    parser = argparse.ArgumentParser(prog="mpcot serve")
    serving.add_arguments(parser)
    assert parser.parse_args(["ckpt", "--selection", "coherent"]).selection == "coherent"
    with pytest.raises(ValueError, match=r"selection must be one of .*got 'best'"):
        PolicyService(policy, selection="best")
    served = PolicyService(MPCoTPolicy.from_pretrained(ckpt), selection="coherent")
    assert served.parse({"observation": {"state": GOOD}, "instruction": "x"}).selection == (
        "coherent"
    )
    # the aggregate request after them is unchanged: the service restores its selection
    plain = client.query({"state": state}, INSTRUCTION, (3, 4))
    assert "path" not in plain
    want = _in_process(ckpt, {"state": state}, (3, 4))["chunk"]
    torch.testing.assert_close(torch.tensor(plain["chunk"]), want, atol=1e-5, rtol=0)


def test_coherent_remote_policy_acts_as_the_coherent_policy_in_process(client, ckpt) -> None:
    steps = 3 * H
    local_env, remote_env = (TransformedEnv(_MockEnv(), InitTracker()) for _ in range(2))
    policy = MPCoTPolicy.from_pretrained(ckpt)
    policy.set_budget(3, 4)
    policy.set_chunk_selection("coherent")
    local = local_env.rollout(steps, policy.as_chunked_actor())
    remote_actor = client.as_module((3, 4), selection="coherent").as_chunked_actor()
    remote = remote_env.rollout(steps, remote_actor)
    torch.testing.assert_close(remote["action"], local["action"], atol=1e-5, rtol=0)
    aggregate = TransformedEnv(_MockEnv(), InitTracker()).rollout(
        steps, client.as_module((3, 4)).as_chunked_actor()
    )
    assert not torch.allclose(aggregate["action"], local["action"], atol=1e-4)


def test_unknown_routes_and_methods_answer_json(server: ServerThread) -> None:
    code, reply = _raw(server.url, "GET", "/nope")
    assert code == 404 and "POST /act" in reply["error"]
    code, reply = _raw(server.url, "GET", "/act")
    assert code == 405 and "error" in reply


def test_client_raises_the_servers_message(client: PolicyClient) -> None:
    with pytest.raises(ServerError) as err:
        client.act({"state": [0.0] * (S - 1)}, INSTRUCTION)
    assert err.value.status == 422 and "shape [6]" in err.value.message


def test_a_failing_forward_pass_is_a_500_and_the_server_lives_on(ckpt: Path) -> None:
    service = PolicyService.from_pretrained(ckpt)
    real, calls = service.act_batch, []

    def flaky(requests):
        calls.append(len(requests))
        if len(calls) == 1:
            raise RuntimeError("simulated device error")
        return real(requests)

    service.act_batch = flaky  # type: ignore[method-assign]
    with ServerThread(service) as running, PolicyClient(running.url) as c:
        with pytest.raises(ServerError) as err:
            c.act({"state": GOOD}, INSTRUCTION)
        assert err.value.status == 500 and "simulated device error" in err.value.message
        assert c.health() == {"status": "ok"}
        assert c.act({"state": GOOD}, INSTRUCTION).shape == (H, A)
        assert c.stats()["failures"] == 1


# --------------------------------------------------------------------------------- batching
def test_concurrent_requests_are_batched_per_budget(ckpt: Path) -> None:
    service = PolicyService.from_pretrained(ckpt, max_batch=8, max_wait_ms=150.0)
    budgets = [(3, 2)] * 6 + [(5, 4)] * 4
    states = torch.randn(len(budgets), S, generator=torch.Generator().manual_seed(1))
    replies: list[dict | None] = [None] * len(budgets)
    with ServerThread(service) as running:
        barrier = threading.Barrier(len(budgets))

        def worker(i: int) -> None:
            with PolicyClient(running.url) as c:
                barrier.wait(timeout=30)
                replies[i] = c.query({"state": states[i]}, f"task {i % 3}", budgets[i])

        threads = [threading.Thread(target=worker, args=(i,)) for i in range(len(budgets))]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        with PolicyClient(running.url) as c:
            stats = c.stats()
    for i, reply in enumerate(replies):
        assert reply is not None and reply["budget"] == list(budgets[i])
        want = _in_process(ckpt, {"state": states[i]}, budgets[i], f"task {i % 3}")
        torch.testing.assert_close(torch.tensor(reply["chunk"]), want["chunk"], atol=1e-5, rtol=0)
    assert stats["requests"] == len(budgets)
    sizes = {int(k): v for k, v in stats["batch_sizes"].items()}
    assert sum(k * v for k, v in sizes.items()) == len(budgets)
    assert stats["forward_passes"] < len(budgets) and max(sizes) > 1, stats
    # different budgets never share a forward pass
    assert max(sizes) <= 6 and all(
        r["batch_size"] <= budgets.count(tuple(r["budget"])) for r in replies
    )


# ---------------------------------------------------------------- state history and images
def test_state_history_checkpoint(tmp_path: Path) -> None:
    path = _checkpoint(tmp_path / "hist", state_history=True)
    g = torch.Generator().manual_seed(2)
    prev, cur = torch.randn(S, generator=g), torch.randn(S, generator=g)
    with (
        ServerThread(PolicyService.from_pretrained(path)) as running,
        PolicyClient(running.url) as c,
    ):
        meta = c.metadata()
        assert meta["state_history"] is True
        assert meta["observation"]["state_history"]["shape"] == [2 * S]
        budget = tuple(meta["budget"]["default"])
        with_prev = c.act({"state": cur, "previous_state": prev}, INSTRUCTION)
        history = c.act({"state_history": torch.cat([prev, cur])}, INSTRUCTION)
        first = c.act({"state": cur}, INSTRUCTION)  # episode start: previous = current
        want = _in_process(path, {"state_history": torch.cat([prev, cur])}, budget)["chunk"]
        start = _in_process(path, {"state_history": torch.cat([cur, cur])}, budget)["chunk"]
        torch.testing.assert_close(with_prev, want, atol=1e-5, rtol=0)
        torch.testing.assert_close(history, want, atol=1e-5, rtol=0)
        torch.testing.assert_close(first, start, atol=1e-5, rtol=0)
        assert not torch.allclose(first, want)
        with pytest.raises(ServerError, match="previous_state must have shape"):
            c.act({"state": cur, "previous_state": [0.0] * 2}, INSTRUCTION)


def test_vision_language_checkpoint_takes_png_and_nested_lists(tmp_path: Path) -> None:
    path = _checkpoint(tmp_path / "rgb", backbone="vision_language", conv_channels=(4, 4))
    g = torch.Generator().manual_seed(4)
    obs = {
        "state": torch.randn(S, generator=g),
        "image": torch.randint(0, 256, (3, 16, 16), generator=g).to(torch.uint8),
        "wrist_image": torch.randint(0, 256, (3, 16, 16), generator=g).to(torch.uint8),
    }
    service = PolicyService.from_pretrained(path)
    with ServerThread(service) as running:
        budget = tuple(service.default_budget)
        want = _in_process(path, obs, budget)["chunk"]
        with PolicyClient(running.url, image_format="png") as c:
            torch.testing.assert_close(c.act(obs, INSTRUCTION), want, atol=1e-5, rtol=0)
            meta = c.metadata()
            assert meta["observation"]["image"]["dtype"] == "uint8"
        with PolicyClient(running.url, image_format="list") as c:
            torch.testing.assert_close(c.act(obs, INSTRUCTION), want, atol=1e-5, rtol=0)
            hwc = {**obs, "image": obs["image"].permute(1, 2, 0).tolist()}
            torch.testing.assert_close(c.act(hwc, INSTRUCTION), want, atol=1e-5, rtol=0)
            with pytest.raises(ServerError, match=r"integers 0\.\.255"):
                c.act({**obs, "image": obs["image"].float() / 255}, INSTRUCTION)
            with pytest.raises(ServerError, match=r"must have shape \[3, H, W\]"):
                c.act({**obs, "image": obs["image"][:2]}, INSTRUCTION)
            with pytest.raises(ServerError, match="missing observation key 'wrist_image'"):
                c.act({k: v for k, v in obs.items() if k != "wrist_image"}, INSTRUCTION)
            with pytest.raises(ServerError, match="not a base64-encoded PNG"):
                c.act({**obs, "image": "bm90IGEgcG5n"}, INSTRUCTION)
            assert c.health() == {"status": "ok"}
    assert encode_png(obs["image"])  # a str


# --------------------------------------------------------------- under chunked execution
class _MockEnv(EnvBase):
    """State observations, an instruction, and a record of every action it executes."""

    def __init__(self) -> None:
        super().__init__(batch_size=torch.Size([]))
        self.observation_spec = Composite(
            observation=Composite(state=Unbounded((S,))),
            language_instruction=NonTensor(shape=(), example_data=INSTRUCTION),
        )
        self.action_spec = Bounded(-10.0, 10.0, (A,))
        self.reward_spec = Unbounded((1,))
        self.generator = torch.Generator().manual_seed(0)  # the same states for every policy

    def _obs(self) -> TensorDict:
        td = TensorDict(
            {
                "observation": {"state": torch.randn(S, generator=self.generator)},
                "done": torch.zeros(1, dtype=torch.bool),
                "terminated": torch.zeros(1, dtype=torch.bool),
            },
            [],
        )
        td.set("language_instruction", NonTensorData(INSTRUCTION))
        return td

    def _reset(self, tensordict=None, **kwargs) -> TensorDict:
        return self._obs()

    def _step(self, tensordict) -> TensorDict:
        out = self._obs()
        out["reward"] = torch.zeros(1)
        return out

    def _set_seed(self, seed):
        return seed


def test_remote_policy_runs_under_chunked_execution(client: PolicyClient, ckpt: Path) -> None:
    steps = 2 * H + 1
    local_env, remote_env = (TransformedEnv(_MockEnv(), InitTracker()) for _ in range(2))
    local = local_env.rollout(steps, MPCoTPolicy.from_pretrained(ckpt).as_chunked_actor())
    before = client.stats()["requests"]
    remote = remote_env.rollout(steps, remote_chunked_actor(client.url))
    assert client.stats()["requests"] - before == 3  # one query per H steps
    torch.testing.assert_close(remote["observation", "state"], local["observation", "state"])
    torch.testing.assert_close(remote["action"], local["action"], atol=1e-5, rtol=0)
    # a batched TensorDict: one request per element
    module = client.as_module(budget=(2, 2))
    td = TensorDict(
        {"observation": {"state": torch.randn(2, S)}, "language_instruction": [INSTRUCTION] * 2},
        batch_size=[2],
    )
    out = module(td)["vla_action", "chunk"]
    assert out.shape == (2, H, A)
    want = _in_process(ckpt, {"state": td["observation", "state"][1]}, (2, 2))["chunk"]
    torch.testing.assert_close(out[1], want, atol=1e-5, rtol=0)


# ------------------------------------------------------------------ asynchronous execution
def _fake_server(delay_s: float, log: list | None = None):
    """Chunk of step t0 = [t0, t0 + 1, ..., t0 + 9] after ``delay_s`` (the obs is the step)."""

    def request(t0: int) -> torch.Tensor:
        if log is not None:
            log.append(t0)
        time.sleep(delay_s)
        return torch.arange(10.0).add(t0).unsqueeze(-1)

    return request


def _control_loop(executor: AsyncChunkExecutor, steps: int, period_s: float) -> list[float]:
    actions = []
    for t in range(steps):
        tick = time.perf_counter()
        actions.append(float(executor.step(t)))
        time.sleep(max(0.0, period_s - (time.perf_counter() - tick)))  # the "env step"
    executor.close()
    return actions


def test_async_execution_overlaps_inference_with_execution() -> None:
    steps = 30
    ex = AsyncChunkExecutor(_fake_server(0.04), threshold=5)
    actions = _control_loop(ex, steps, period_s=0.02)
    # every executed action is the one planned for that step, whatever the timing
    assert actions == [float(t) for t in range(steps)]
    assert ex.stalls == 1  # only the very first chunk is waited for
    assert ex.requests >= steps // 5 - 1  # requests overlap: a new one every ~5 steps

    sync = AsyncChunkExecutor(_fake_server(0.04), threshold=0)
    actions = _control_loop(sync, steps, period_s=0.02)
    assert actions == [float(t) for t in range(steps)]
    assert sync.stalls == sync.requests == steps // 10  # predict 10, execute 10, wait
    assert sync.stall_seconds >= 0.9 * 0.04 * sync.stalls


def test_async_execution_drops_stale_actions_and_chunks() -> None:
    log: list[int] = []
    ex = AsyncChunkExecutor(_fake_server(0.05, log), threshold=9)
    assert float(ex.step(0)) == 0.0  # waits for the first chunk, immediately asks again at t=1
    time.sleep(0.01)
    assert [float(ex.step(t)) for t in (1, 2)] == [1.0, 2.0]
    time.sleep(0.1)  # the chunk of step 1 arrives; its action for step 1 is stale
    assert float(ex.step(3)) == 3.0
    ex.reset()  # new episode: queue emptied, the in-flight chunk (if any) is dropped
    assert float(ex.step(100)) == 100.0  # the chunk of the new episode's step 0 (obs 100)
    ex.close()
    assert log[:2] == [0, 1]


def test_async_chunk_smoothing_blends_only_the_overlapping_steps() -> None:
    import threading

    gate, hold, calls = threading.Event(), threading.Event(), []

    def request(t0: int) -> torch.Tensor:
        calls.append(t0)
        n = len(calls)
        if n > 1:  # the second chunk arrives when the test says so, later ones after the test
            (gate if n == 2 else hold).wait(5.0)
        return torch.full((10, 1), 10.0 * (n - 1))  # chunk 0: all 0, chunk 1: all 10

    ex = AsyncChunkExecutor(request, threshold=5, blend=0.7)
    got = [float(ex.step(t)) for t in range(6)]  # step 5 launches the next chunk (t0 = 5)
    assert got == [0.0] * 6 and calls == [0, 5]
    gate.set()
    with ex._cond:  # wait for the second chunk to be merged
        ex._cond.wait_for(lambda: not ex._in_flight, timeout=5.0)
    rest = [float(ex.step(t)) for t in range(6, 15)]
    # steps 6-9 were queued from chunk 0: 0.7 * 10 + 0.3 * 0; steps 10-14 only chunk 1 has
    assert rest == pytest.approx([7.0] * 4 + [10.0] * 5)
    hold.set()
    ex.close()
    with pytest.raises(ValueError, match=r"blend must be in \(0, 1\]"):
        AsyncChunkExecutor(request, threshold=1, blend=0.0)


def test_async_execution_reraises_request_errors() -> None:
    def broken(obs):
        raise ConnectionError("server gone")

    ex = AsyncChunkExecutor(broken, threshold=2)
    with pytest.raises(ConnectionError, match="server gone"):
        ex.step(0)
    with pytest.raises(ValueError, match="threshold"):
        AsyncChunkExecutor(broken, threshold=-1)


# ------------------------------------------------------------------------------ the CLIs
@pytest.mark.slow
def test_bench_serve_cli_starts_a_server_and_prints_the_tables(
    ckpt: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from mpcot_rl import cli

    out_json = tmp_path / "bench.json"
    args = ["bench-serve", str(ckpt), "--clients", "1,2", "--requests", "10", "--warmup", "2"]
    args += ["--delay-ms", "5", "--control-hz", "100", "--control-steps", "12"]
    args += ["--task", "PickCube", "--out", str(out_json)]
    assert cli.main(args) == 0
    out = capsys.readouterr().out
    assert "in-process policy call" in out and "delay_ms 5.0" in out
    rows = [line for line in out.splitlines() if line.startswith(("| 1 |", "| 2 |"))]
    assert len(rows) == 2, out
    report = json.loads(out_json.read_text())
    assert [r["clients"] for r in report["rows"]] == [1, 2]
    assert all(r["median_ms"] >= 5.0 for r in report["rows"])  # the injected delay is served
    assert [r["mode"] for r in report["control"]] == ["synchronous", "asynchronous"]
    sync, overlapped = report["control"]
    assert sync["stalls"] == sync["requests"] == 3  # 12 steps, H = 4: waits for every chunk
    assert overlapped["requests"] >= sync["requests"]


@pytest.mark.sim
def test_evaluation_through_the_server_matches_the_in_process_one(tmp_path: Path) -> None:
    """Same seeds, same envs: the same per-episode outcomes and the same executed actions."""
    import json as _json

    from mpcot_rl.evaluation import episode_seeds as seeds_of
    from mpcot_rl.evaluation import evaluate_checkpoint, rollout_episodes
    from mpcot_rl.serving import evaluate_server

    torch.manual_seed(0)
    config = PolicyConfig(state_dim=42, dim=16, backbone_hidden=16, horizon=8, action_dim=4)
    normalizer = ActionNormalizer.fit(torch.rand(64, 4) * 2 - 1)
    path = MPCoTPolicy(config, normalizer=normalizer).eval().save_pretrained(tmp_path / "p")
    (path / "task.json").write_text(_json.dumps({"task": "PickCube", "obs_mode": "state"}))
    local = evaluate_checkpoint(
        path, episodes=2, workers=1, budget=(3, 2), latency=False, show_progress=False
    )
    service = PolicyService.from_pretrained(path)
    with ServerThread(service) as server:
        remote, kept = evaluate_server(
            server.url,
            episodes=2,
            workers=1,
            budget=(3, 2),
            keep=lambda s: True,
            show_progress=False,
        )
        coherent, coherent_kept = evaluate_server(
            server.url,
            episodes=1,
            workers=1,
            budget=(3, 2),
            keep=lambda s: True,
            show_progress=False,
            selection="coherent",
        )
        from mpcot_rl.cli import main

        assert (
            main(
                [
                    "eval",
                    "--server",
                    server.url,
                    "--episodes",
                    "1",
                    "--workers",
                    "1",
                    "--budget",
                    "3,2",
                    "--no-progress",
                    "--out",
                    str(tmp_path / "e"),
                ]
            )
            == 0
        )
    summary = _json.loads((tmp_path / "e" / "summary.json").read_text())
    assert summary["server"] == server.url and summary["episodes"] == 1
    assert summary["episode_success_once"] == local["episode_success_once"][:1]
    assert remote["episode_seeds"] == local["episode_seeds"] == seeds_of(2)
    assert remote["episode_success_once"] == local["episode_success_once"]
    assert remote["mean_steps"] == local["mean_steps"]
    import functools

    from mpcot_rl.evaluation import _checkpoint_actor

    _, local_kept = rollout_episodes(
        "PickCube",
        functools.partial(_checkpoint_actor, str(path), (3, 2), "soft"),
        seeds_of(2),
        workers=1,
        keep=lambda s: True,
        show_progress=False,
    )
    for seed, traj in kept.items():
        torch.testing.assert_close(traj["action"], local_kept[seed]["action"], atol=1e-5, rtol=0)
    # coherent selection through the server: each request carries the chunk just executed
    assert coherent["selection"] == "coherent" and remote["selection"] == "aggregate"
    _, local_coherent = rollout_episodes(
        "PickCube",
        functools.partial(_checkpoint_actor, str(path), (3, 2), None, selection="coherent"),
        seeds_of(1),
        workers=1,
        keep=lambda s: True,
        show_progress=False,
    )
    seed = seeds_of(1)[0]
    torch.testing.assert_close(
        coherent_kept[seed]["action"], local_coherent[seed]["action"], atol=1e-5, rtol=0
    )
    assert not torch.allclose(coherent_kept[seed]["action"], kept[seed]["action"], atol=1e-4)


@pytest.mark.sim
def test_simulated_control_loop_through_the_server(tmp_path: Path) -> None:
    """Synchronous execution through the server at a fixed rate executes exactly the actions of
    the in-process chunked actor; asynchronous execution asks for chunks while actions remain."""
    from torchrl.envs.utils import step_mdp

    from mpcot_rl.evaluation import make_eval_env
    from mpcot_rl.serving import closed_loop_through_server

    torch.manual_seed(0)
    config = PolicyConfig(state_dim=42, dim=16, backbone_hidden=16, horizon=8, action_dim=4)
    normalizer = ActionNormalizer.fit(torch.rand(64, 4) * 2 - 1)
    policy = MPCoTPolicy(config, normalizer=normalizer).eval()
    path = policy.save_pretrained(tmp_path / "p")
    (path / "task.json").write_text(json.dumps({"task": "PickCube", "obs_mode": "state"}))
    steps = 20
    env = make_eval_env("PickCube", [10_000], max_episode_steps=steps)
    actor = MPCoTPolicy.from_pretrained(path).eval().as_chunked_actor()
    td, local = env.reset(), []
    for _ in range(steps):
        td = actor(td)
        local.append(td["action"].clone())
        td = step_mdp(env.step(td))
    env.close()
    with ServerThread(PolicyService.from_pretrained(path)) as server:
        sync = closed_loop_through_server(
            server.url,
            "PickCube",
            [10_000],
            threshold=0,
            control_hz=500.0,
            max_episode_steps=steps,
            record_actions=True,
        )
        overlap = closed_loop_through_server(
            server.url, "PickCube", [10_000], threshold=4, control_hz=500.0, max_episode_steps=steps
        )
    assert sync["episodes"] == 1 and sync["per_episode"][0]["steps"] == steps
    torch.testing.assert_close(sync["actions"][0], torch.stack(local))
    assert sync["requests"] == 3  # 20 steps, H = 8: one request per chunk, waited for each
    assert sync["stalls"] == sync["requests"]
    assert overlap["requests"] >= sync["requests"] and overlap["period_mean_ms"] > 0
    with pytest.raises(ValueError, match="control_hz must be > 0"):
        closed_loop_through_server("http://127.0.0.1:1", "PickCube", [1], threshold=0, control_hz=0)


def test_a_bimanual_absolute_joint_policy_is_served_as_it_acts_in_process(tmp_path: Path) -> None:
    """TwoRobotStackCube's interface through the server: 2 x (7 joints + gripper) absolute
    targets, each arm's predicted relative to its own joints (its qpos at 0:7 and 18:25)."""
    torch.manual_seed(0)
    reference = (*range(7), -1, *range(18, 25), -1)
    config = PolicyConfig(
        state_dim=58,
        dim=D,
        backbone_hidden=16,
        horizon=25,
        action_dim=16,
        action_reference=reference,
    )
    path = MPCoTPolicy(config).save_pretrained(tmp_path / "p")
    record = {"task": "TwoRobotStackCube", "obs_mode": "state", "control_mode": "pd_joint_pos"}
    (path / "task.json").write_text(json.dumps(record))
    state = torch.randn(58)
    with (
        ServerThread(PolicyService.from_pretrained(path)) as running,
        PolicyClient(running.url) as c,
    ):
        meta = c.metadata()
        assert (meta["action_dim"], meta["horizon"], meta["control_mode"]) == (
            16,
            25,
            "pd_joint_pos",
        )
        assert meta["action_reference"] == list(reference)
        chunk = c.act({"state": state}, budget=(0, 1))
    expected = _in_process(path, {"state": state}, (0, 1), instruction=meta["instruction"])
    assert chunk.shape == (25, 16)
    torch.testing.assert_close(chunk, expected["chunk"], atol=1e-5, rtol=1e-5)
