"""``mpcot bench-train``: training throughput of MPCoT relative to the direct (0, 1) baseline.

Both variants are built by the training recipe's own builders (data sampler, policy, loss with
the privileged progress evaluator, AdamW) from the same configuration and demonstration set, and
their optimiser steps are timed **round-robin** in one process, so that a slow-down from other
processes hits both alike and the ratio stays meaningful on a shared machine. The paper pays 1.5x
(36 h vs 24 h); the goal here is under 1.3x.

Without ``--demos`` a synthetic PickCube-shaped demonstration set is used (state 42-D, action
4-D, plus images for the vision-language backbone): throughput depends on shapes, not values.

Example:
    >>> from mpcot_rl.bench_train import synthetic_demo_set
    >>> import tempfile
    >>> root = synthetic_demo_set(tempfile.mkdtemp(), episodes=2, length=20)
    >>> (root / "metadata.json").exists()
    True
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDict

CLOCKS: dict[str, Callable[[], float]] = {"wall": time.perf_counter, "cpu": time.thread_time}


def synthetic_demo_set(
    root: str | Path,
    *,
    episodes: int = 8,
    length: int = 60,
    state_dim: int = 42,
    action_dim: int = 4,
    image_size: int | None = None,
    learnable: bool = False,
) -> Path:
    """Writes a synthetic PickCube-shaped demonstration set.

    With ``learnable=False`` states and actions are independent noise (throughput only). With
    ``learnable=True`` each episode's state is a slow random walk and the expert action is
    ``tanh(1.5 s[:A])``, so the next H actions are predictable and behaviour cloning has
    something to learn (used by the training tests).
    """
    from mpcot_rl.collectors.storage import write_demo_set

    gen = torch.Generator().manual_seed(0)
    n = episodes * length
    if learnable:
        start = torch.randn(episodes, 1, state_dim, generator=gen)
        walk = 0.05 * torch.randn(episodes, length, state_dim, generator=gen).cumsum(1)
        state = (start + walk).reshape(n, state_dim)
        action = torch.tanh(1.5 * state[:, :action_dim])
    else:
        state = torch.randn(n, state_dim, generator=gen)
        action = torch.rand(n, action_dim, generator=gen) * 2 - 1
    frame = torch.arange(length).repeat(episodes)
    done = (frame == length - 1).unsqueeze(-1)
    pose = torch.cat([0.1 * torch.randn(n, 3, generator=gen), torch.zeros(n, 4)], dim=-1)
    pose[:, 3] = 1.0
    steps = TensorDict(
        {
            "episode": torch.arange(episodes).repeat_interleave(length),
            "frame": frame,
            "seed": torch.arange(episodes).repeat_interleave(length),
            ("observation", "state"): state,
            "action": action,
            "is_init": frame.unsqueeze(-1) == 0,
            ("next", "reward"): torch.zeros(n, 1),
            ("next", "success"): done.clone(),
            ("next", "terminated"): done.clone(),
            ("next", "truncated"): torch.zeros(n, 1, dtype=torch.bool),
            ("next", "done"): done,
            ("privileged", "tcp_pose"): pose,
            ("privileged", "obj_pose"): pose,
            ("privileged", "goal_pose"): pose,
            ("privileged", "is_grasped"): torch.zeros(n, 1, dtype=torch.bool),
        },
        batch_size=[n],
    )
    if image_size:
        for key in ("image", "wrist_image"):
            steps["observation", key] = torch.randint(
                0, 256, (n, 3, image_size, image_size), dtype=torch.uint8, generator=gen
            )
    meta = {
        "task": "PickCube",
        "obs_mode": "rgb" if image_size else "state",
        "control_mode": "pd_ee_delta_pos",
        "num_episodes": episodes,
        "image_size": image_size or 128,
        "instruction": "pick up the red cube and move it to the goal position",
    }
    root = Path(root)
    write_demo_set(root, steps, meta)
    return root


class _Variant:
    """One model variant's training step, built with the recipe's builders."""

    def __init__(self, overrides: Sequence[str]) -> None:
        from mpcot_rl import training

        cfg = training.load_config(list(overrides))
        parts = training.build_components(cfg, torch.device("cpu"))
        self.data, self.policy, self.loss = parts.train_data, parts.policy, parts.loss
        self.batch_size = int(cfg.optim.batch_size) * int(cfg.data.seq_len)
        self.width = int(cfg.model.train_budget[1])
        self.policy.train()
        self.optim = torch.optim.AdamW(self.loss.parameters(), lr=float(cfg.optim.lr))
        self.params = sum(p.numel() for p in self.policy.parameters())
        self._codes = training._sequence_codes
        self._total = training.total_loss

    def step(self) -> None:
        batch = self.data.sample()
        batch["paths", "code"] = self._codes(self.policy, batch.batch_size, self.width)
        total = self._total(self.loss(batch))
        self.optim.zero_grad(set_to_none=True)
        total.backward()
        self.optim.step()


def benchmark(
    demos: str | Path,
    *,
    backbone: str = "state",
    extra: Sequence[str] = (),
    variants: Sequence[str] = ("direct", "mpcot"),
    warmup: int = 5,
    iters: int = 30,
    clock: str = "wall",
) -> list[dict[str, Any]]:
    """Samples/s of each model variant (config group ``model``), timed round-robin."""
    base = [
        "experiment=tiny_cpu",
        f"data.path={demos}",
        f"policy.backbone={backbone}",
        "out_dir=/dev/null",
        *extra,
    ]
    built = {v: _Variant([*base, f"model={v}"]) for v in variants}
    timer = CLOCKS[clock]
    for _ in range(warmup):
        for var in built.values():
            var.step()
    times: dict[str, list[float]] = {v: [] for v in variants}
    for _ in range(iters):
        for name, var in built.items():
            t0 = timer()
            var.step()
            times[name].append(timer() - t0)
    base_time = statistics.median(times[variants[0]])
    rows = []
    for name, var in built.items():
        med = statistics.median(times[name])
        rows.append(
            {
                "variant": name,
                "backbone": backbone,
                "params": var.params,
                "step_ms": 1e3 * med,
                "samples_per_s": var.batch_size / med,
                "time_ratio": med / base_time,
            }
        )
    return rows


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot bench-train``."""
    parser.add_argument("--demos", default=None, help="demo set (default: synthetic)")
    parser.add_argument("--backbones", default="state,vision_language")
    parser.add_argument("--iters", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--clock", choices=sorted(CLOCKS), default="wall")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (1: one core)")
    parser.add_argument(
        "overrides", nargs="*", help="Hydra overrides for both variants, e.g. policy.dim=512"
    )


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot bench-train`` and prints a table."""
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    print(
        f"training throughput, round-robin, {args.iters} steps each, clock={args.clock}, "
        f"{args.threads} thread(s); config: experiment=tiny_cpu {' '.join(args.overrides)}"
    )
    print("| backbone | variant | params | ms / step | samples / s | time vs direct |")
    print("| --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as tmp:
        for backbone in [b.strip() for b in args.backbones.split(",") if b.strip()]:
            demos = args.demos
            extra = list(args.overrides)
            if demos is None:
                size = 64 if backbone == "vision_language" else None
                demos = synthetic_demo_set(Path(tmp) / backbone, image_size=size)
                if size:
                    extra.append(f"policy.image_size={size}")
            rows = benchmark(
                demos,
                backbone=backbone,
                extra=extra,
                warmup=args.warmup,
                iters=args.iters,
                clock=args.clock,
            )
            for r in rows:
                print(
                    f"| {r['backbone']} | {r['variant']} | {r['params'] / 1e6:.2f}M | "
                    f"{r['step_ms']:.1f} | {r['samples_per_s']:.0f} | {r['time_ratio']:.2f}x |"
                )
    return 0
