"""Policy-query latency over a (K, M) grid (``mpcot latency``), following the paper's protocol.

Protocol: batch 1, 20 warm-up and 100 timed iterations per configuration, the device synchronised
before and after every timed call on GPU, bf16 autocast on GPU and fp32 on CPU, all under
``torch.inference_mode()``. The configurations are timed round-robin (one call of each per
round, :func:`measure_interleaved`), so that load from other processes on a shared machine
slows all of them alike and the ratios measured in one run stay comparable.

For every (K, M) it reports the full policy query (backbone -> reasoner -> head, evaluation
mode, no branch decoding), the reasoner's own time and share of it, and the ratio to the direct
query (K, M) = (0, 1) measured in the same run. A second table times the reasoner alone at each
K with M = 1 and M = ``--scaling-width`` (paths batched: the ratio shows what extra paths cost).

``--variants`` repeats both tables for the CPU options a user would try (:data:`VARIANTS`):
``default`` (fp32 on CPU, bf16 autocast on GPU), ``fp32``, ``bf16`` (autocast), ``int8``
(PyTorch's dynamic int8 quantisation of every ``nn.Linear``; CPU only) and ``compile``
(``torch.compile`` of the reasoner), then prints one summary with each variant's direct
and (5, 4) latency, the (5, 4) overhead, the width ratio and how far its (5, 4) chunk is from
the first variant's on the same input.

Example:
    >>> import argparse
    >>> parser = argparse.ArgumentParser()
    >>> add_arguments(parser)
    >>> args = parser.parse_args(["--backbone", "state", "--dim", "32", "--grid", "0x1,2x2",
    ...                           "--scaling-depths", "1", "--warmup", "1", "--iters", "2"])
    >>> import io
    >>> out = io.StringIO()
    >>> run(args, stream=out)
    0
    >>> "(2, 2)" in out.getvalue()
    True
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import json
import logging
import statistics
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import IO, Any

import torch
from tensordict import TensorDict, TensorDictBase

from mpcot_rl.device import resolve_device
from mpcot_rl.policy import MPCoTPolicy, PolicyConfig
from mpcot_rl.reasoning import LatentReasoner, parse_grid  # parse_grid re-exported

__all__ = [
    "VARIANTS",
    "GridRow",
    "LatencyStats",
    "ScalingRow",
    "add_arguments",
    "apply_variant",
    "benchmark_policy",
    "benchmark_reasoner_scaling",
    "make_benchmark_policy",
    "measure",
    "measure_interleaved",
    "parse_grid",
    "run",
    "synthetic_observation",
    "variant_context",
]


logger = logging.getLogger(__name__)

DEFAULT_GRID = "0x1,1x1,3x1,3x2,5x1,5x4,7x6"

VARIANTS: dict[str, str] = {
    "default": "fp32 on CPU, bf16 autocast on GPU (the paper's protocol)",
    "fp32": "fp32, no autocast",
    "bf16": "bf16 autocast on the device",
    "int8": "dynamic int8 quantisation of every nn.Linear (torch.ao; CPU only)",
    "compile": "torch.compile of the reasoner (one graph per budget; default precision)",
}
"""Inference options ``mpcot latency --variants`` times, with what each one does."""


@dataclass(frozen=True)
class LatencyStats:
    """Timing statistics of one configuration, in milliseconds."""

    mean_ms: float
    std_ms: float
    median_ms: float
    p90_ms: float
    iters: int

    def value(self, statistic: str) -> float:
        """``mean_ms`` or ``median_ms``."""
        return self.mean_ms if statistic == "mean" else self.median_ms


@dataclass(frozen=True)
class GridRow:
    """One (K, M) of the policy grid."""

    depth: int
    width: int
    policy: LatencyStats
    reasoner: LatencyStats
    reasoner_share: float
    """reasoner / policy latency."""
    ratio_vs_direct: float
    """policy latency / policy latency at (0, 1)."""


@dataclass(frozen=True)
class ScalingRow:
    """Reasoner alone at depth K: M = 1 vs M = ``width``."""

    depth: int
    width: int
    single: LatencyStats
    multi: LatencyStats
    ratio: float
    """latency(K, width) / latency(K, 1)."""


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _autocast(device: torch.device) -> contextlib.AbstractContextManager:
    if device.type == "cuda":
        return torch.autocast("cuda", dtype=torch.bfloat16)
    return contextlib.nullcontext()  # fp32 on CPU


def _check_variant(variant: str, device: torch.device) -> None:
    if variant not in VARIANTS:
        raise ValueError(f"unknown latency variant {variant!r}; choose from {sorted(VARIANTS)}")
    if variant == "int8" and device.type != "cpu":
        raise ValueError(f"the int8 variant runs on the CPU only, not on {device}")


def variant_context(variant: str, device: torch.device) -> contextlib.AbstractContextManager:
    """The precision context of a variant (:data:`VARIANTS`) on ``device``.

    Examples:
        >>> variant_context("fp32", torch.device("cpu"))  # doctest: +ELLIPSIS
        <contextlib.nullcontext object at ...>
        >>> variant_context("fp16", torch.device("cpu"))  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: unknown latency variant 'fp16'; choose from ['bf16', 'compile', ...]
    """
    _check_variant(variant, device)
    if variant == "bf16":
        return torch.autocast(device.type, dtype=torch.bfloat16)
    if variant == "fp32":
        return contextlib.nullcontext()
    return _autocast(device)


def apply_variant(module: torch.nn.Module, variant: str, device: torch.device) -> torch.nn.Module:
    """A copy of ``module`` (a policy or a reasoner, on ``device``) prepared for ``variant``.

    ``int8`` replaces every ``nn.Linear`` by PyTorch's dynamically quantised one (weights int8,
    activations quantised per call); ``compile`` wraps each :class:`LatentReasoner`'s
    :meth:`~LatentReasoner.reason` (the K-step loop, scorer and aggregation) in
    ``torch.compile``, one graph per budget, compiled at its first call (in the warm-up). The
    other variants only change the precision context (:func:`variant_context`) and return the
    module itself.

    Examples:
        >>> r = LatentReasoner(16, max_width=4).eval()
        >>> q = apply_variant(r, "int8", torch.device("cpu"))
        >>> type(q.refiner.in_z).__name__, type(r.refiner.in_z).__name__
        ('Linear', 'Linear')
        >>> type(q.refiner.in_z).__module__.startswith("torch.ao.nn.quantized")
        True
    """
    _check_variant(variant, device)
    if variant == "int8":
        import warnings

        with warnings.catch_warnings():  # torch.ao's deprecation notices, once per call
            warnings.simplefilter("ignore")
            return torch.ao.quantization.quantize_dynamic(
                copy.deepcopy(module).cpu(), {torch.nn.Linear}, dtype=torch.qint8
            )
    if variant == "compile":
        import torch._dynamo.config as dynamo_config

        # One graph per (K, M): the grid and the width table need more than dynamo's default 8.
        dynamo_config.recompile_limit = max(dynamo_config.recompile_limit, 64)
        module = copy.deepcopy(module)
        for sub in module.modules():
            if isinstance(sub, LatentReasoner):
                sub.reason = torch.compile(sub.reason, dynamic=False)  # type: ignore[method-assign]
    return module


CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}
"""``wall``: wall-clock time (the paper's protocol). ``cpu``: CPU time of the calling thread,
which leaves out the time the process waits for a core on a loaded, shared machine; it equals
the wall-clock latency of an unloaded core, and is only meaningful with one torch thread."""


def measure(
    fn: Callable[[], Any],
    *,
    device: torch.device,
    warmup: int = 20,
    iters: int = 100,
    clock: str = "wall",
) -> LatencyStats:
    """Time ``fn()``: ``warmup`` untimed calls, then ``iters`` calls each synchronised on GPU."""
    timer = CLOCKS[clock]
    if warmup < 0 or iters < 1:
        raise ValueError(f"need warmup >= 0 and iters >= 1, got {warmup}, {iters}")
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        _sync(device)
        start = timer()
        fn()
        _sync(device)
        times.append((timer() - start) * 1e3)
    return _stats(times)


def measure_interleaved(
    fns: Sequence[Callable[[], Any]],
    *,
    device: torch.device,
    warmup: int = 20,
    iters: int = 100,
    clock: str = "wall",
) -> list[LatencyStats]:
    """Time several callables round-robin: each round calls (and times) every one once.

    Every configuration still gets ``warmup`` untimed and ``iters`` timed calls, but a slow-down
    caused by other processes (a shared CPU) hits all of them alike, so their ratios stay
    meaningful where back-to-back blocks would not.
    """
    if warmup < 0 or iters < 1:
        raise ValueError(f"need warmup >= 0 and iters >= 1, got {warmup}, {iters}")
    timer = CLOCKS[clock]
    for _ in range(warmup):
        for fn in fns:
            fn()
    times: list[list[float]] = [[] for _ in fns]
    for _ in range(iters):
        for fn, bucket in zip(fns, times, strict=True):
            _sync(device)
            start = timer()
            fn()
            _sync(device)
            bucket.append((timer() - start) * 1e3)
    return [_stats(t) for t in times]


def _stats(times: Sequence[float]) -> LatencyStats:
    ordered = sorted(times)
    return LatencyStats(
        mean_ms=statistics.fmean(times),
        std_ms=statistics.pstdev(times),
        median_ms=statistics.median(times),
        p90_ms=ordered[min(len(ordered) - 1, int(0.9 * len(ordered)))],
        iters=len(times),
    )


def synthetic_observation(config: PolicyConfig, *, batch: int = 1, image_size: int = 128):
    """A random observation batch [batch] with the keys and shapes a config's backbone reads."""
    g = torch.Generator().manual_seed(0)
    obs: dict[str, torch.Tensor] = {}
    if config.state_dim:
        obs["state"] = torch.randn(batch, config.state_dim, generator=g)
        if config.state_history:  # [s_{t-1}; s_t], what a history backbone reads instead
            obs["state_history"] = torch.randn(batch, 2 * config.state_dim, generator=g)
    if config.backbone == "vision_language":
        size = config.image_size or image_size
        for name in config.cameras:
            obs[name] = torch.randint(0, 256, (batch, 3, size, size), generator=g).to(torch.uint8)
    elif config.backbone == "vlm":
        raise ValueError(
            "the latency benchmark builds synthetic inputs for 'state' and "
            "'vision_language' backbones only"
        )
    return TensorDict(
        {"observation": obs, "language_instruction": "pick up the red cube"}, batch_size=[batch]
    )


def make_benchmark_policy(
    backbone: str = "vision_language",
    *,
    dim: int = 512,
    state_dim: int = 18,
    action_dim: int = 7,
    horizon: int = 8,
    image_size: int = 128,
    max_width: int = 16,
) -> tuple[MPCoTPolicy, TensorDictBase]:
    """A randomly initialised policy of the given kind and a matching batch-1 observation."""
    config = PolicyConfig(
        backbone=backbone,
        state_dim=state_dim,
        dim=dim,
        action_dim=action_dim,
        horizon=horizon,
        backbone_hidden=dim,
        max_width=max_width,
    )
    with torch.random.fork_rng(devices=[]):  # same weights every call, caller's RNG untouched
        torch.manual_seed(0)
        policy = MPCoTPolicy(config)
    return policy, synthetic_observation(config, image_size=image_size)


def _with_budget(
    reasoner: LatentReasoner, depth: int, width: int, module: Any, td: TensorDictBase
) -> Callable[[], Any]:
    def call() -> Any:
        with reasoner.budget(depth, width):
            return module(td.copy())

    return call


@contextlib.contextmanager
def _eval_mode(module: torch.nn.Module) -> Iterator[None]:
    was_training = module.training
    module.eval()
    try:
        yield
    finally:
        module.train(was_training)


def benchmark_policy(
    policy: MPCoTPolicy,
    observation: TensorDictBase,
    grid: Sequence[tuple[int, int]],
    *,
    device: torch.device,
    warmup: int = 20,
    iters: int = 100,
    statistic: str = "mean",
    clock: str = "wall",
    variant: str = "default",
) -> list[GridRow]:
    """Time the full policy query and the reasoner for each (K, M); (0, 1) is always included.

    ``variant`` (:data:`VARIANTS`) is the precision context the calls run under; prepare the
    policy's weights for it first with :func:`apply_variant`.
    """
    grid = list(dict.fromkeys([(0, 1), *grid]))
    policy = policy.to(device)
    observation = observation.to(device)
    rows: dict[tuple[int, int], tuple[LatencyStats, LatencyStats]] = {}
    no_branches = policy.decoding_paths(False)
    precision = variant_context(variant, device)
    with no_branches, _eval_mode(policy), torch.inference_mode(), precision:
        context = policy.backbone(observation.copy()).get("context")
        ctx_td = TensorDict({"context": context}, batch_size=context.shape[:-1])
        fns: list[Callable[[], Any]] = []
        for depth, width in grid:
            fns.append(_with_budget(policy.reasoner, depth, width, policy, observation))
            fns.append(_with_budget(policy.reasoner, depth, width, policy.reasoner, ctx_td))
        stats = measure_interleaved(fns, device=device, warmup=warmup, iters=iters, clock=clock)
        for i, key in enumerate(grid):
            rows[key] = (stats[2 * i], stats[2 * i + 1])
    direct = rows[(0, 1)][0].value(statistic)
    return [
        GridRow(
            depth=k,
            width=m,
            policy=full,
            reasoner=reasoner,
            reasoner_share=reasoner.value(statistic) / full.value(statistic),
            ratio_vs_direct=full.value(statistic) / direct,
        )
        for (k, m), (full, reasoner) in rows.items()
    ]


def benchmark_reasoner_scaling(
    dim: int = 512,
    depths: Sequence[int] = (1, 3, 5, 7),
    width: int = 8,
    *,
    device: torch.device,
    warmup: int = 20,
    iters: int = 100,
    statistic: str = "mean",
    clock: str = "wall",
    variant: str = "default",
) -> list[ScalingRow]:
    """Reasoner alone at batch 1: latency(K, width) / latency(K, 1) for each K.

    ``variant`` (:data:`VARIANTS`) prepares the reasoner (:func:`apply_variant`) and sets the
    precision the calls run under.
    """
    with torch.random.fork_rng(devices=[]):  # same weights every call, caller's RNG untouched
        torch.manual_seed(0)
        reasoner = LatentReasoner(dim, max_width=max(width, 1)).to(device).eval()
        context = torch.randn(1, dim, device=device)
    reasoner = apply_variant(reasoner, variant, device)
    td = TensorDict({"context": context}, batch_size=[1])
    rows = []
    with torch.inference_mode(), variant_context(variant, device):
        fns = [
            _with_budget(reasoner, depth, m, reasoner, td) for depth in depths for m in (1, width)
        ]
        stats = measure_interleaved(fns, device=device, warmup=warmup, iters=iters, clock=clock)
        for i, depth in enumerate(depths):
            single, multi = stats[2 * i], stats[2 * i + 1]
            rows.append(
                ScalingRow(
                    depth=depth,
                    width=width,
                    single=single,
                    multi=multi,
                    ratio=multi.value(statistic) / single.value(statistic),
                )
            )
    return rows


# ---------------------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot latency``."""
    parser.add_argument(
        "--checkpoint", default=None, help="policy folder (save_pretrained); default: random init"
    )
    parser.add_argument(
        "--backbone",
        default="vision_language",
        choices=["state", "vision_language"],
        help="backbone of the randomly initialised policy (default: vision_language)",
    )
    parser.add_argument("--dim", type=int, default=512, help="latent width d (default: 512)")
    parser.add_argument("--image-size", type=int, default=128, help="camera size (default: 128)")
    parser.add_argument(
        "--state-dim", type=int, default=18, help="state/proprioception width (default: 18)"
    )
    parser.add_argument("--action-dim", type=int, default=7, help="action width (default: 7)")
    parser.add_argument("--horizon", type=int, default=8, help="chunk length H (default: 8)")
    parser.add_argument(
        "--grid", default=DEFAULT_GRID, help=f"(K, M) grid as KxM,... (default: {DEFAULT_GRID})"
    )
    parser.add_argument(
        "--scaling-depths",
        default="1,3,5,7",
        help="depths K of the reasoner-alone width-scaling table (default: 1,3,5,7; '' skips)",
    )
    parser.add_argument(
        "--scaling-width", type=int, default=8, help="M compared with M = 1 (default: 8)"
    )
    parser.add_argument("--warmup", type=int, default=20, help="warm-up iterations (default: 20)")
    parser.add_argument("--iters", type=int, default=100, help="timed iterations (default: 100)")
    parser.add_argument(
        "--statistic",
        default="mean",
        choices=["mean", "median"],
        help="statistic the ratios use (default: mean)",
    )
    parser.add_argument(
        "--clock",
        default="wall",
        choices=sorted(CLOCKS),
        help="wall: wall-clock (the paper's protocol); cpu: CPU time of the timing thread, for a "
        "loaded shared CPU (forces one torch thread; CPU device only) (default: wall)",
    )
    parser.add_argument("--device", default="auto", help="auto | cpu | cuda[:N] (default: auto)")
    parser.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)"
    )
    parser.add_argument(
        "--variants",
        default="default",
        help="comma list of inference options to time, each with both tables and one summary: "
        + "; ".join(f"{k}: {v}" for k, v in VARIANTS.items())
        + " (default: default)",
    )
    parser.add_argument("--json", default=None, help="also write the results to this JSON file")


def _dtype_label(variant: str, device: torch.device) -> str:
    # default and compile run in the device's default precision (_autocast)
    labels = {"fp32": "fp32", "bf16": "bf16 autocast", "int8": "int8 dynamic"}
    return labels.get(variant, "bf16 autocast" if device.type == "cuda" else "fp32")


def _probe_chunk(
    policy: MPCoTPolicy,
    observation: TensorDictBase,
    budget: tuple[int, int],
    variant: str,
    device: torch.device,
) -> torch.Tensor:
    """The aggregate chunk [1, H, A] (fp32, CPU) a variant decodes at ``budget``."""
    obs = observation.to(device)
    with (
        policy.decoding_paths(False),
        _eval_mode(policy),
        torch.inference_mode(),
        variant_context(variant, device),
        policy.reasoner.budget(*budget),
    ):
        chunk = policy(obs.copy()).get(("vla_action", "chunk"))
    return chunk.float().cpu()


def _write_variant_summary(
    out: IO[str],
    results: Sequence[dict[str, Any]],
    probe: tuple[int, int],
    statistic: str,
    reference: str,
    width: int,
) -> None:
    k, m = probe
    key = "mean_ms" if statistic == "mean" else "median_ms"
    first_direct = results[0]["grid"][0]["policy"][key]
    out.write(
        f"variants (each timed in its own interleaved block; chunk difference at ({k}, {m}) "
        f"against {reference} on the same input)\n"
    )
    out.write(
        f"{'variant':<10}{'(0,1) ms':>10}{f'({k},{m}) ms':>10}{'overhead':>10}"
        f"{f'({k},{width})/({k},1)':>13}{'vs first (0,1)':>16}{'max |dchunk|':>14}\n"
    )
    for res in results:
        cells = {(r["depth"], r["width"]): r for r in res["grid"]}
        direct = cells[(0, 1)]["policy"][key]
        probe_ms = cells[probe]["policy"][key]
        widths = res["scaling"]
        ratio = next((s["ratio"] for s in widths if s["depth"] == k), None)
        if ratio is None and widths:
            ratio = widths[-1]["ratio"]
        ratio_text = "-" if ratio is None else f"{ratio:.3f}"
        out.write(
            f"{res['variant']:<10}{direct:>10.3f}{probe_ms:>10.3f}"
            f"{100 * (probe_ms / direct - 1):>9.1f}%{ratio_text:>13}"
            f"{direct / first_direct:>16.3f}{res['chunk_max_abs_diff']:>14.2e}\n"
        )


def run(args: argparse.Namespace, stream: IO[str] | None = None) -> int:
    """Runs ``mpcot latency``; prints the tables to ``stream`` (stdout by default)."""
    out = sys.stdout if stream is None else stream
    device = resolve_device(args.device)
    if args.clock == "cpu":
        if device.type != "cpu":
            raise ValueError("--clock cpu times the host thread: use it with --device cpu")
        if args.threads not in (None, 1):
            logger.warning(
                "--clock cpu needs one torch thread; ignoring --threads %d", args.threads
            )
        torch.set_num_threads(1)
    elif args.threads:
        torch.set_num_threads(args.threads)
    grid = parse_grid(args.grid)
    if args.checkpoint:
        policy = MPCoTPolicy.from_pretrained(args.checkpoint)
        observation = synthetic_observation(policy.config, image_size=args.image_size)
    else:
        policy, observation = make_benchmark_policy(
            args.backbone,
            dim=args.dim,
            state_dim=args.state_dim,
            action_dim=args.action_dim,
            horizon=args.horizon,
            image_size=args.image_size,
            max_width=max([16, args.scaling_width, *(m for _, m in grid)]),
        )
    config = policy.config
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if not variants:
        raise ValueError(f"--variants: give at least one of {sorted(VARIANTS)}")
    for v in variants:
        _check_variant(v, device)
    size = ""
    if config.backbone == "vision_language":
        size = f" image={observation['observation', config.cameras[0]].shape[-1]}px"
    depths = [int(x) for x in args.scaling_depths.split(",") if x.strip()]
    st = args.statistic
    probe = (5, 4) if (5, 4) in grid else max(grid, key=lambda km: km[0] * km[1])
    results: list[dict[str, Any]] = []
    for variant in variants:
        prepared = apply_variant(policy, variant, device)
        dtype = _dtype_label(variant, device)
        out.write(
            f"mpcot latency: backbone={config.backbone} d={config.dim}{size} H={config.horizon} "
            f"A={config.action_dim} device={device} ({dtype}) threads={torch.get_num_threads()} "
            f"batch=1 warmup={args.warmup} iters={args.iters} statistic={args.statistic} "
            f"clock={args.clock} variant={variant}\n"
        )
        out.write(f"parameters: {policy.parameter_overhead()}\n\n")
        timing: dict[str, Any] = dict(
            device=device,
            warmup=args.warmup,
            iters=args.iters,
            statistic=st,
            clock=args.clock,
            variant=variant,
        )
        rows = benchmark_policy(prepared, observation, grid, **timing)
        out.write("policy query (eval mode, aggregate decoded only)\n")
        out.write(
            f"{'(K, M)':<9}{'policy ms':>20}{'reasoner ms':>14}{'share':>9}{'vs (0,1)':>10}\n"
        )
        for r in rows:
            out.write(
                f"{f'({r.depth}, {r.width})':<9}"
                f"{f'{r.policy.value(st):.3f} +- {r.policy.std_ms:.3f}':>20}"
                f"{r.reasoner.value(st):>14.3f}{100 * r.reasoner_share:>8.1f}%"
                f"{r.ratio_vs_direct:>10.3f}\n"
            )
        scaling: list[ScalingRow] = []
        if depths:
            scaling = benchmark_reasoner_scaling(config.dim, depths, args.scaling_width, **timing)
            w = args.scaling_width
            out.write(f"\nreasoner alone, d={config.dim}: width scaling (paths batched)\n")
            out.write(f"{'K':<4}{'(K, 1) ms':>12}{f'(K, {w}) ms':>12}{'ratio':>9}\n")
            for s in scaling:
                out.write(
                    f"{s.depth:<4}{s.single.value(st):>12.3f}{s.multi.value(st):>12.3f}"
                    f"{s.ratio:>9.3f}\n"
                )
        out.write("\n")
        results.append(
            {
                "variant": variant,
                "description": VARIANTS[variant],
                "dtype": dtype,
                "grid": [asdict(r) for r in rows],
                "scaling": [asdict(s) for s in scaling],
                "chunk": _probe_chunk(prepared, observation, probe, variant, device),
            }
        )
    reference = results[0]["chunk"]
    for res in results:
        res["chunk_max_abs_diff"] = float((res.pop("chunk") - reference).abs().max())
    if len(results) > 1:
        _write_variant_summary(out, results, probe, st, variants[0], args.scaling_width)
    if args.json:
        first = results[0]
        payload = {
            "device": str(device),
            "dtype": first["dtype"],
            "threads": torch.get_num_threads(),
            "config": config.to_dict(),
            "statistic": st,
            "clock": args.clock,
            "grid": first["grid"],
            "scaling": first["scaling"],
            "variants": results,
        }
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(payload, indent=2) + "\n")
    return 0
