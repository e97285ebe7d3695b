"""``mpcot train``: demonstrations in, a trained MPCoT (or direct-baseline) checkpoint out.

The recipe reads top to bottom (:func:`train`): configuration -> data -> policy -> loss ->
optimiser and schedule -> logger -> one visible loop with periodic logging, validation,
evaluation and atomic checkpoints. Configuration is Hydra's (``configs/train.yaml``); every run
writes its resolved config next to its checkpoints.

Data. A demonstration set (``mpcot demos``) is sampled as sequences of ``T = data.seq_len``
control steps, ``data.stride`` env steps apart (a control step is one policy query; with
predict-8/execute-8 consecutive queries are 8 env steps apart). Each sampled window spans
``(T - 1) * stride + H`` env steps so that every control step's expert chunk (TorchRL's
``ActionChunkTransform``) is complete unless the *episode* ends, where it is padded and masked.

Library pieces. The learning-rate schedule is PyTorch's ``LinearLR`` (:func:`make_scheduler`), the
logger comes from TorchRL's ``get_logger`` factory (:func:`make_logger`), and validation and
periodic evaluation run inside ``torch.random.fork_rng`` so that they never move the training RNG
stream. The only global seeding is :func:`seed_everything`, called once by :func:`train`.

Exact resume. A checkpoint holds the model, optimiser, scheduler, step and every RNG state
(python, numpy, torch) — the replay buffer's sampler draws from torch's global RNG, so restoring it
restores the sampler position. A run killed at any point and resumed ends with the same weights as
an uninterrupted run on the CPU (see ``tests/test_training.py``). Checkpoints of format 1 (written
when the schedule was a ``LambdaLR``) still load: :func:`load_checkpoint` upgrades them.

Scale. Under ``torchrun`` (``WORLD_SIZE > 1``) the loss module is wrapped in
``DistributedDataParallel`` (gloo on CPU, NCCL on GPU); each rank samples with its own seed and
rank 0 logs, evaluates and checkpoints. On GPU the forward pass runs under bf16 autocast.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import dataclasses
import importlib.resources
import json
import logging
import os
import random
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDictBase

# demonstration sampling lives in mpcot_rl.data (re-exported: public names stay importable)
from mpcot_rl.data import (
    DemoSequences,
    MultiTaskSequences,
    reference_residuals,
    split_episodes,
)
from mpcot_rl.device import resolve_device  # re-exported (one device resolver)
from mpcot_rl.metrics import atomic_write_text

if TYPE_CHECKING:
    from torchrl.record.loggers import Logger

logger = logging.getLogger(__name__)

CHECKPOINT_NAME = "checkpoint.pt"
CHECKPOINT_FORMAT = "mpcot-rl/train-checkpoint/2"
# format 1: the scheduler state was a LambdaLR's (upgraded on load, see load_checkpoint)
_CHECKPOINT_FORMAT_1 = "mpcot-rl/train-checkpoint/1"


# --------------------------------------------------------------------------- configuration
def config_dir() -> Path:
    """The folder holding the packaged Hydra configs (``configs/`` in the repository)."""
    return Path(str(importlib.resources.files("mpcot_rl.configs")))


def load_config(overrides: Sequence[str] = (), *, config_path: str | None = None) -> DictConfig:
    """Composes the training config from ``configs/train.yaml`` and Hydra overrides.

    Args:
        overrides: Hydra overrides such as ``["task=stackcube", "optim.steps=2000"]``.
        config_path: another folder of configs with a ``train.yaml`` (defaults to the packaged one).

    Raises:
        ValueError: for an override naming a key or a config group option that does not exist.
    """
    from hydra import compose, initialize_config_dir
    from hydra.errors import HydraException
    from omegaconf.errors import OmegaConfBaseException

    from mpcot_rl.config_schema import register_schema

    register_schema()  # the typed policy / reasoner nodes train.yaml extends
    folder = Path(config_path) if config_path else config_dir()
    try:
        with initialize_config_dir(config_dir=str(folder.resolve()), version_base=None):
            cfg = compose("train", overrides=list(overrides))
    except (HydraException, OmegaConfBaseException) as err:
        raise ValueError(f"bad training config override: {err}") from err
    OmegaConf.set_struct(cfg, True)
    return cfg


# --------------------------------------------------------------------------- reproducibility
def rng_state() -> dict[str, Any]:
    """Every RNG state the training loop draws from."""
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),
        "torch": torch.get_rng_state(),
        "cuda": torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None,
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores what :func:`rng_state` saved."""
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])
    if state.get("cuda") is not None and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(state["cuda"])


def seed_everything(seed: int) -> None:
    """Seeds python, numpy and torch (the training entry point's only global seeding)."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)


@contextlib.contextmanager
def _global_rng_untouched() -> Iterator[None]:
    """Runs a block without moving the global RNG streams the training loop draws from.

    torch's CPU and CUDA generators are forked with ``torch.random.fork_rng`` (every visible CUDA
    device, as :func:`rng_state` saves them); python's and numpy's global states, which
    ``fork_rng`` does not cover, are put back as well. Restored on exceptions too.

    Yields:
        Nothing; the streams are as they were once the block exits.
    """
    devices = list(range(torch.cuda.device_count())) if torch.cuda.is_available() else []
    python_state, numpy_state = random.getstate(), np.random.get_state()
    try:
        with torch.random.fork_rng(devices=devices, device_type="cuda"):
            yield
    finally:
        random.setstate(python_state)
        np.random.set_state(numpy_state)


# --------------------------------------------------------------------------- data
# --------------------------------------------------------------------------- checkpoints
def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Writes a training checkpoint atomically (a temporary file renamed over the old one)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Reads a training checkpoint written by :func:`save_checkpoint`.

    A format-1 checkpoint (its scheduler a ``LambdaLR``) is upgraded to the current format: the
    ``LinearLR`` of :func:`make_scheduler` restores the same fields (``last_epoch``, ``base_lrs``,
    ``_last_lr``, ...) and continues from the optimiser's current learning rate, so only
    ``LambdaLR``'s ``lr_lambdas`` entry is dropped.

    Args:
        path: the checkpoint file.

    Returns:
        The checkpoint payload, in format :data:`CHECKPOINT_FORMAT`.

    Raises:
        ValueError: for a file that is not an mpcot-rl training checkpoint of a known format.
    """
    payload = torch.load(path, map_location="cpu", weights_only=False)
    fmt = payload.get("format") if isinstance(payload, dict) else None
    if fmt == _CHECKPOINT_FORMAT_1:
        sched = {k: v for k, v in payload["sched"].items() if k != "lr_lambdas"}
        payload = {**payload, "format": CHECKPOINT_FORMAT, "sched": sched}
    elif fmt != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} is not an mpcot-rl training checkpoint ({CHECKPOINT_FORMAT}, or "
            f"{_CHECKPOINT_FORMAT_1}); its format is {fmt!r}"
        )
    return payload


def architecture_signature(cfg: DictConfig) -> dict[str, Any]:
    """The config entries a checkpoint's weights depend on (compared on resume)."""
    return {
        "task": cfg.task.name,
        "policy": OmegaConf.to_container(cfg.policy, resolve=True),
        "model": OmegaConf.to_container(cfg.model, resolve=True),
    }


def _diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix.rstrip('.')}: checkpoint {a!r} vs this run {b!r}"]


# --------------------------------------------------------------------------- distributed
@dataclasses.dataclass
class DistInfo:
    """Process-group facts of this process (``world_size == 1`` when not under torchrun)."""

    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> DistInfo:
    """Joins the torchrun process group when ``WORLD_SIZE > 1`` (gloo on CPU, NCCL on CUDA)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


class _LossForDDP(torch.nn.Module):
    """Returns the summed differentiable loss plus the detached loss TensorDict.

    DDP looks for output tensors in tuples, not TensorDicts; returning the total as a plain tensor
    lets ``find_unused_parameters`` see which parameters took part (the direct (0, 1) baseline
    never uses the refiner or scorer).
    """

    def __init__(self, loss_module: torch.nn.Module) -> None:
        super().__init__()
        self.loss_module = loss_module

    def forward(self, batch: TensorDictBase) -> tuple[torch.Tensor, TensorDictBase]:
        out = self.loss_module(batch)
        return total_loss(out), out.detach()


# --------------------------------------------------------------------------- builders
def build_policy(cfg: DictConfig, meta: dict[str, Any]) -> torch.nn.Module:
    """Builds the policy from the config and the demonstration set's metadata (dims, stats)."""
    from mpcot_rl.policy import build_policy_from_config

    return build_policy_from_config(cfg, meta)


def build_progress_evaluator(cfg: DictConfig) -> torch.nn.Module | None:
    """The configured frozen progress evaluator (``loss.evaluator``), or ``None``.

    Evaluators are looked up in the registry (:func:`mpcot_rl.progress.register_evaluator`):
    ``privileged``, ``vlm`` (needs ``loss.evaluator_path``) and any registered later; ``none``
    turns the progress reward off.
    """
    kind = str(cfg.loss.evaluator)
    if kind == "none":
        return None
    from mpcot_rl.progress import build_evaluator

    if kind == "privileged":
        from mpcot_rl.progress import TASK_FAMILIES

        if cfg.task.name not in TASK_FAMILIES:
            raise ValueError(
                f"loss.evaluator=privileged has no scoring family for task {cfg.task.name!r} "
                f"(families exist for {sorted(TASK_FAMILIES)}): train it without the progress "
                "reward (loss.evaluator=none) or register a progress_family for the task"
            )
    path = cfg.loss.evaluator_path
    return build_evaluator(
        kind, cfg.task.name, control_mode=cfg.task.control_mode, path=str(path) if path else None
    )


def build_loss(cfg: DictConfig, policy: torch.nn.Module) -> torch.nn.Module:
    """MPCoTLoss with the configured rewards, ablation switches and progress evaluator.

    The loss takes its own terms (``ablation.lambda_rl`` / ``lambda_div``, ``loss.gamma_div`` /
    ``lambda_bc`` / ``lambda_wta`` / ``lambda_bypass`` / ``lambda_branch`` / ``rl_objective``);
    its estimator, built with ``make_value_estimator``, takes the discount, the reward terms (the
    ablation's betas, ``loss.beta_grip`` and any ``loss.reward_terms`` entries
    ``{name, beta, fn}``, ``fn`` defaulting to the function registered as ``name``), the progress
    evaluator and the physical units. ``ablation.aggregation`` is set on the policy here: the
    loss never changes the model.
    """
    from mpcot_rl.losses import MPCoTLoss, RewardTerm, default_reward_terms

    abl = cfg.ablation
    rl_on = float(abl.lambda_rl) > 0
    beta_prog = float(abl.beta_prog) if cfg.loss.evaluator != "none" else 0.0
    evaluator = build_progress_evaluator(cfg) if (rl_on and beta_prog > 0) else None
    rl_mode = {"exact": "expectation", "reinforce": "sample"}.get(str(cfg.loss.rl_objective))
    if rl_mode is None:
        raise ValueError(
            f"loss.rl_objective must be 'exact' or 'reinforce', got {cfg.loss.rl_objective!r}"
        )
    if evaluator is not None:
        # frozen: never optimised, never in DDP's gradient buckets (a real VLM is billions)
        evaluator.requires_grad_(False)
        evaluator.eval()
    gamma_div = cfg.loss.gamma_div
    if gamma_div is not None and str(gamma_div) != "median":
        gamma_div = float(gamma_div)
    cumulative = cfg.task.action_interface == "relative_ee"
    action_scale, gripper_index = None, None
    if bool(cfg.loss.physical_units):
        from mpcot_rl.envs import action_convention_of

        convention = action_convention_of(cfg.task.name, cfg.task.control_mode)
        action_scale, gripper_index = convention.physical_scale(), convention.gripper_index
        if action_scale is not None and len(action_scale) != policy.config.action_dim:
            action_scale, gripper_index = None, None  # bimanual layouts: stay in env units
    reward_terms = default_reward_terms(
        beta_act=float(abl.beta_act),
        beta_prog=beta_prog,
        beta_end=float(abl.beta_end),
        beta_grip=float(cfg.loss.beta_grip),
    )
    for entry in cfg.loss.reward_terms or ():
        name = str(entry["name"])
        reward_terms.append(
            RewardTerm(name, str(entry.get("fn", name)), float(entry.get("beta", 1.0)))
        )
    if abl.get("aggregation") is not None:
        policy.reasoner.set_aggregation(str(abl.aggregation))
    loss = MPCoTLoss(
        policy,
        lambda_rl=float(abl.lambda_rl),
        lambda_div=float(abl.lambda_div),
        gamma_div=gamma_div,
        lambda_bc=float(cfg.loss.lambda_bc),
        lambda_wta=float(cfg.loss.lambda_wta),
        # runs saved before the option have no entry (their config.yaml is read back as is)
        lambda_bypass=float(cfg.loss.get("lambda_bypass", 0.0)),
        lambda_branch=float(cfg.loss.get("lambda_branch", 0.0)),
        rl_mode=rl_mode,
    )
    return loss.make_value_estimator(
        gamma=float(cfg.loss.gamma),
        reward_terms=reward_terms,
        cumulative=cumulative,
        progress_evaluator=evaluator,
        # relative actions in physical units; absolute joints compare normalised targets
        action_scale=action_scale if cumulative else None,
        gripper_index=gripper_index,
    )


def _schedule_settings(cfg: DictConfig) -> tuple[float, float, int]:
    """``(optim.lr, optim.lr_final, optim.decay_steps)``, the rates checked to be positive."""
    lr, final, steps = float(cfg.optim.lr), float(cfg.optim.lr_final), int(cfg.optim.decay_steps)
    if lr <= 0 or final <= 0:
        raise ValueError(f"optim.lr and optim.lr_final must be > 0, got {lr} and {final}")
    return lr, final, steps


def make_ema(policy: torch.nn.Module, decay: float) -> torch.optim.swa_utils.AveragedModel | None:
    """PyTorch's exponential moving average of ``policy``'s weights and buffers, or ``None``
    for ``decay == 0``.

    After each optimiser step ``update_parameters(policy)`` sets every average to
    ``decay * average + (1 - decay) * weight`` (the first update copies the weights); ``.module``
    is the averaged policy, a full copy that :func:`train` exports and evaluates (ManiSkill's
    diffusion-policy baseline evaluates such an average).

    Args:
        policy: the policy being optimised.
        decay: the average's decay per step, in ``[0, 1)``; 0 turns the average off.

    Returns:
        The averaged model, or ``None``.

    Raises:
        ValueError: for a decay outside ``[0, 1)``.

    Examples:
        >>> net = torch.nn.Linear(1, 1, bias=False)
        >>> _ = torch.nn.init.zeros_(net.weight)
        >>> ema = make_ema(net, 0.9)
        >>> ema.update_parameters(net)  # the first update copies: 0
        >>> _ = torch.nn.init.ones_(net.weight)
        >>> ema.update_parameters(net)  # 0.9 * 0 + 0.1 * 1
        >>> round(float(ema.module.weight.detach()), 4)
        0.1
        >>> make_ema(net, 0.0) is None
        True
        >>> make_ema(net, 1.0)
        Traceback (most recent call last):
        ...
        ValueError: optim.ema_decay must be in [0, 1) (0: no weight average), got 1.0
    """
    if not 0.0 <= decay < 1.0:
        raise ValueError(f"optim.ema_decay must be in [0, 1) (0: no weight average), got {decay}")
    if decay == 0.0:
        return None
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    return AveragedModel(policy, multi_avg_fn=get_ema_multi_avg_fn(decay), use_buffers=True)


def lr_lambda(cfg: DictConfig) -> Callable[[int], float]:
    """The learning-rate factor of step ``t`` as a closed formula (kept for compatibility).

    Training no longer uses it (:func:`make_scheduler` is PyTorch's ``LinearLR``, which gives the
    same rates); it stays importable for code that wired it into a ``LambdaLR`` and as the
    reference the tests compare the scheduler with.

    Args:
        cfg: a training config; reads ``optim.lr``, ``optim.lr_final`` and ``optim.decay_steps``.

    Returns:
        ``fn(step)``: the factor on ``optim.lr``, falling linearly from 1 to
        ``lr_final / lr`` over ``decay_steps`` steps and constant afterwards.

    Raises:
        ValueError: when ``optim.lr`` or ``optim.lr_final`` is not positive.
    """
    lr, final, steps = _schedule_settings(cfg)

    def fn(step: int) -> float:
        frac = min(1.0, step / max(1, steps))
        return (lr + frac * (final - lr)) / lr

    return fn


def make_scheduler(
    cfg: DictConfig, optim: torch.optim.Optimizer
) -> torch.optim.lr_scheduler.LRScheduler:
    """Linear decay from ``optim.lr`` to ``optim.lr_final`` over ``optim.decay_steps``, then flat.

    PyTorch's ``LinearLR`` (which holds its end factor after ``total_iters``). ``LinearLR`` takes
    factors in ``(0, 1]`` of the optimiser's rate, so the optimiser's groups are set to the peak,
    ``max(lr, lr_final)``, and the factors run from ``lr / peak`` to ``lr_final / peak``: a rising
    schedule (``lr_final > lr``) works as well. ``decay_steps < 1`` counts as one step, as in
    :func:`lr_lambda`, whose rates this gives to float tolerance.

    Args:
        cfg: a training config; reads ``optim.lr``, ``optim.lr_final`` and ``optim.decay_steps``.
        optim: a freshly built optimiser (its learning rate is replaced by the peak).

    Returns:
        The scheduler, already at step 0 (``optim``'s rate is ``optim.lr``).

    Raises:
        ValueError: when ``optim.lr`` or ``optim.lr_final`` is not positive.

    Example:
        >>> from omegaconf import OmegaConf
        >>> cfg = OmegaConf.create({"optim": {"lr": 1e-3, "lr_final": 1e-4, "decay_steps": 3}})
        >>> opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
        >>> sched = make_scheduler(cfg, opt)
        >>> rates = []
        >>> for _ in range(5):
        ...     rates.append(round(sched.get_last_lr()[0], 6))
        ...     opt.step()
        ...     sched.step()
        >>> rates
        [0.001, 0.0007, 0.0004, 0.0001, 0.0001]
    """
    lr, final, steps = _schedule_settings(cfg)
    peak = max(lr, final)
    for group in optim.param_groups:
        group["lr"] = peak
    return torch.optim.lr_scheduler.LinearLR(
        optim, start_factor=lr / peak, end_factor=final / peak, total_iters=max(1, steps)
    )


def make_logger(cfg: DictConfig, out_dir: Path) -> Logger:
    """A TorchRL logger from ``torchrl.record.loggers.get_logger`` writing under ``out_dir/logs``.

    The logger type is ``logger.backend`` (``csv`` when unset or empty; ``tensorboard`` and the
    factory's other types work too). The CSV logger writes ``out_dir/logs/scalars/<name>.csv``.

    Args:
        cfg: a training config.
        out_dir: the run folder.

    Returns:
        A ``torchrl.record.loggers.Logger``.

    Raises:
        ValueError: for a logger type TorchRL does not know.
    """
    from torchrl.record.loggers import get_logger

    backend = str(cfg.logger.backend or "csv")
    try:
        return get_logger(backend, logger_name=str(out_dir), experiment_name="logs")
    except NotImplementedError as err:
        raise ValueError(
            "logger.backend must be a TorchRL logger type "
            f"(csv, tensorboard, wandb, mlflow, trackio), got {backend!r}"
        ) from err


def read_scalar_log(run_dir: str | os.PathLike[str], name: str) -> list[tuple[int, float]]:
    """The ``(step, value)`` points the CSV logger wrote for ``name`` in a run (``[]`` if none).

    ``name`` is the logged key, e.g. ``"eval/success_once"`` for the periodic closed-loop
    evaluation on validation seeds (``eval.every``) or ``"loss_bc"``.

    Examples:
        >>> import tempfile
        >>> run = Path(tempfile.mkdtemp())
        >>> (run / "logs" / "scalars" / "eval").mkdir(parents=True)
        >>> _ = (run / "logs" / "scalars" / "eval" / "success_once.csv").write_text("500,0.25\\n")
        >>> read_scalar_log(run, "eval/success_once"), read_scalar_log(run, "loss_bc")
        ([(500, 0.25)], [])
    """
    path = Path(run_dir) / "logs" / "scalars" / f"{name}.csv"
    if not path.is_file():
        return []
    points = []
    for line in path.read_text().splitlines():
        step, _, value = line.partition(",")
        if line and step != "step":
            points.append((int(float(step)), float(value)))
    return points


def total_loss(losses: TensorDictBase) -> torch.Tensor:
    """The sum of a loss module's differentiable ``loss_*`` terms (TorchRL's convention)."""
    return sum(v for k, v in losses.items() if k.startswith("loss_"))


@dataclasses.dataclass
class TrainingComponents:
    """What :func:`build_components` returns."""

    train_data: DemoSequences | MultiTaskSequences
    val_data: DemoSequences | MultiTaskSequences | None
    policy: torch.nn.Module
    loss: torch.nn.Module
    tasks: list[dict[str, Any]] | None = None  # a multi-task run's sets (task, instruction)


def _open_demo_set(
    cfg: DictConfig, path: str, extra: bool = False
) -> tuple[Any, dict[str, Any], list, list]:
    """One demo set: its storage, metadata and train / validation episodes (checked).

    The first ``data.max_episodes`` episodes of ``data.path``; of an ``extra`` set (one of
    ``data.extra_paths``) the first ``data.extra_max_episodes``, or ``data.max_episodes`` when
    that is null.
    """
    from mpcot_rl.collectors.storage import load_demos

    storage, meta = load_demos(path)
    if meta.get("control_mode") not in (None, cfg.task.control_mode):
        raise ValueError(
            f"demonstrations at {path} use control mode {meta.get('control_mode')!r}, "
            f"but task {cfg.task.name} trains with {cfg.task.control_mode!r}"
        )
    num_episodes = int(meta.get("num_episodes") or int(storage[:]["episode"].max()) + 1)
    own = cfg.data.get("extra_max_episodes") if extra else None
    name = "data.extra_max_episodes" if own is not None else "data.max_episodes"
    limit = own if own is not None else cfg.data.max_episodes
    if limit is not None:
        if int(limit) < 2:
            raise ValueError(f"{name} must be >= 2 or null, got {limit}")
        if int(limit) > num_episodes:
            raise ValueError(f"{name}={limit} but {path} holds {num_episodes} episodes")
        num_episodes = int(limit)  # the first N demonstrations (nested low-data subsets)
    train_eps, val_eps = split_episodes(num_episodes, float(cfg.data.val_fraction), int(cfg.seed))
    return storage, meta, train_eps, val_eps


def _multi_task_metadata(
    paths: list[str], metas: list[dict[str, Any]], *, state_pad: bool = False
) -> dict[str, Any]:
    """One metadata record for several sets: pooled statistics, the tasks and instructions.

    With ``state_pad`` the sets' states may differ in width: each set's state statistics are
    zero-padded to the widest (its padded entries are constant 0) before pooling.
    """
    from mpcot_rl.collectors.storage import pool_statistics

    def width(meta: dict[str, Any], name: str) -> int:
        return len(meta.get("statistics", {}).get(name, {}).get("mean", []))

    widest = max(width(m, "state") for m in metas)
    for name in ("action", "state"):
        if len({width(m, name) for m in metas}) > 1 and not (name == "state" and state_pad):
            shown = ", ".join(f"{p}: {width(m, name)}" for p, m in zip(paths, metas, strict=True))
            hint = " (or policy.state_pad=true to zero-pad narrower states)" * (name == "state")
            raise ValueError(
                f"a multi-task policy needs one {name} width for every demo set; got {shown}" + hint
            )
    statistics = {}
    for name in ("action", "state"):
        parts = [
            (m["statistics"][name], int(m["num_steps"]))
            for m in metas
            if name in m.get("statistics", {})
        ]
        if name == "state" and state_pad:
            parts = [
                ({k: [*v, *[0.0] * (widest - len(v))] for k, v in st.items()}, n) for st, n in parts
            ]
        if parts:
            statistics[name] = pool_statistics(parts)
    return {
        **metas[0],
        "statistics": statistics,
        "instruction": None,
        "tasks": [
            {
                "path": p,
                "task": m.get("task"),
                "instruction": m.get("instruction"),
                "state_dim": width(m, "state"),  # the set's own width (before state_pad)
            }
            for p, m in zip(paths, metas, strict=True)
        ],
    }


def _multi_task_samplers(
    sets: list[tuple[Any, dict[str, Any], list, list]], kwargs: dict[str, Any], batch_size: int
) -> tuple[MultiTaskSequences, MultiTaskSequences | None]:
    """Train (and validation) samplers over several sets, each batch sharing between them."""
    shares = MultiTaskSequences.shares([len(t) for _, _, t, _ in sets], batch_size)
    train, val = [], []
    for (storage, meta, train_eps, val_eps), share in zip(sets, shares, strict=True):
        k = dict(kwargs, batch_size=share, instruction=meta.get("instruction"))
        train.append(DemoSequences(storage, episodes=train_eps, **k))
        if val_eps:
            val.append(DemoSequences(storage, episodes=val_eps, **k))
    val_data = MultiTaskSequences(val) if len(val) == len(sets) else None
    return MultiTaskSequences(train), val_data


def build_components(cfg: DictConfig, device: torch.device) -> TrainingComponents:
    """Data (train/validation episodes), policy and loss as the training recipe builds them.

    ``data.path`` and the sets of ``data.extra_paths`` (a multi-task run: each set keeps its
    instruction, every batch holds a share of each, see :class:`MultiTaskSequences`).
    """
    from mpcot_rl.envs import is_libero_suite

    if is_libero_suite(cfg.task.name) and int(cfg.eval.every) > 0 and int(cfg.eval.episodes) > 0:
        raise ValueError(
            f"eval.every={cfg.eval.every}: periodic evaluation during training runs ManiSkill "
            f"tasks, and {cfg.task.name} is a LIBERO suite; train with eval.every=0 and evaluate "
            f"the checkpoint with `mpcot eval CKPT --suite {cfg.task.name} --tasks N`"
        )
    if bool(cfg.data.drop_noops) and cfg.task.action_interface != "relative_ee":
        raise ValueError(
            f"data.drop_noops needs relative (delta) actions; task.action_interface is "
            f"{cfg.task.action_interface!r}, where a still arm is not a zero action"
        )
    paths = [str(cfg.data.path), *(str(p) for p in cfg.data.extra_paths or ())]
    sampler_kwargs = dict(
        seq_len=int(cfg.data.seq_len),
        stride=int(cfg.data.stride),
        horizon=int(cfg.policy.horizon),
        trim_after_success=cfg.data.trim_after_success,
        drop_noops=bool(cfg.data.drop_noops),
    )
    sets = [_open_demo_set(cfg, path, extra=i > 0) for i, path in enumerate(paths)]
    if len(sets) == 1:
        storage, meta, train_eps, val_eps = sets[0]
        batch = int(cfg.optim.batch_size)
        kwargs = dict(sampler_kwargs, batch_size=batch, instruction=meta.get("instruction"))
        train_data = DemoSequences(storage, episodes=train_eps, **kwargs)
        val_data = DemoSequences(storage, episodes=val_eps, **kwargs) if val_eps else None
    else:
        names = sorted({str(m.get("task")) for _, m, _, _ in sets})
        if len(names) > 1 and str(cfg.loss.evaluator) != "none":
            raise ValueError(
                f"loss.evaluator={cfg.loss.evaluator!r} scores progress for one task "
                f"({cfg.task.name}); this multi-task run mixes {names}: use loss.evaluator=none"
            )
        pad = bool(cfg.policy.state_pad)
        meta = _multi_task_metadata(paths, [m for _, m, _, _ in sets], state_pad=pad)
        if pad and "state" in meta["statistics"]:
            sampler_kwargs["state_width"] = len(meta["statistics"]["state"]["mean"])
        train_data, val_data = _multi_task_samplers(sets, sampler_kwargs, int(cfg.optim.batch_size))

    policy = build_policy(cfg, meta)
    if policy.config.action_reference:
        # the head predicts residuals to the state reference: normalise in those units
        from mpcot_rl.policy import ActionNormalizer

        residuals = reference_residuals(
            train_data.column("action"),
            train_data.column(("observation", "state")),
            train_data.column("episode"),
            policy.config.action_reference,
            int(cfg.policy.horizon),
        )
        policy.normalizer = ActionNormalizer.fit(residuals, mode=policy.config.normalization)
    if hasattr(policy.backbone, "fit_input_statistics"):
        # standardise the state backbone's (feature) input with the training episodes' statistics
        policy.backbone.fit_input_statistics(train_data.column(policy.backbone.state_key))
    init = cfg.get("init")
    if init is not None and init.from_policy:
        apply_init(policy, init.from_policy, load=init.load, freeze=init.freeze)
    elif init is not None:
        freeze_parts(policy, init.freeze)
    policy = policy.to(device)
    loss_module = build_loss(cfg, policy).to(device)
    policy.reasoner.set_budget(*(int(x) for x in cfg.model.train_budget))
    policy.reasoner.set_aggregation(str(cfg.ablation.aggregation))
    return TrainingComponents(train_data, val_data, policy, loss_module, meta.get("tasks"))


INIT_PARTS = ("backbone", "head", "reasoner")
"""What ``init.load`` may copy from ``init.from_policy``."""

FREEZE_PARTS = ("backbone", "head", "refiner", "scorer")
"""What ``init.freeze`` may exclude from the optimiser."""


def _part(policy: torch.nn.Module, name: str) -> torch.nn.Module:
    if name in ("refiner", "scorer"):
        return getattr(policy.reasoner, name)
    return getattr(policy, name)


def freeze_parts(policy: torch.nn.Module, parts: Sequence[str]) -> None:
    """Takes the named parts (:data:`FREEZE_PARTS`) out of the optimiser (``requires_grad``).

    Frozen parts still run in training mode (their dropout and input noise stay on); only their
    parameters are left alone. With the backbone and the head both frozen, a compute-dropout
    bypass step ``(0, 1)`` would train nothing (no trainable parameter is on its path), so the
    reasoner's ``bypass_prob`` is set to 0: no step is wasted, and under DDP no rank meets a
    loss without a graph (every rank must call ``backward`` at every step).

    Examples:
        >>> from mpcot_rl.policy import MPCoTPolicy, PolicyConfig
        >>> policy = MPCoTPolicy(PolicyConfig(state_dim=6, dim=8, backbone_hidden=8))
        >>> policy.reasoner.bypass_prob = 0.1
        >>> freeze_parts(policy, ["backbone", "head"])
        >>> any(p.requires_grad for p in policy.head.parameters())
        False
        >>> all(p.requires_grad for p in policy.reasoner.parameters())
        True
        >>> policy.reasoner.bypass_prob
        0.0
    """
    bad = [p for p in parts if p not in FREEZE_PARTS]
    if bad:
        raise ValueError(f"init.freeze: {bad} not in {FREEZE_PARTS}")
    for name in parts:
        for param in _part(policy, name).parameters():
            param.requires_grad_(False)
    reasoner = getattr(policy, "reasoner", None)
    if {"backbone", "head"} <= set(parts) and getattr(reasoner, "bypass_prob", 0.0) > 0:
        logger.info(
            "init.freeze: backbone and head frozen, so the bypass step trains nothing: "
            "bypass_prob %.2f -> 0",
            reasoner.bypass_prob,
        )
        reasoner.bypass_prob = 0.0


def apply_init(
    policy: torch.nn.Module,
    source: str | os.PathLike[str],
    *,
    load: Sequence[str] = ("backbone", "head"),
    freeze: Sequence[str] = (),
) -> None:
    """Copies parts of an exported policy into ``policy`` (``init.from_policy``), then freezes.

    ``load`` names what is copied (:data:`INIT_PARTS`; ``head`` brings the action normaliser
    with it, so the copied head decodes in the units it was trained in). When the reasoner is
    not copied, the fresh refiner's output layer is zeroed: every refinement step then adds
    nothing (the zero-initialised residual of ResNets and DiT's adaLN-Zero). With
    ``code_entry="refiner"`` the paths start at the context, so at step 0 every budget
    ``(K, M)`` decodes exactly the loaded policy's chunk and training starts from the loaded
    policy; with the paper's ``code_entry="state"`` each path still carries its code offset.

    Raises:
        ValueError: an unknown part, a folder that is not an exported policy, or a part whose
            shapes do not match this policy's (naming the first mismatched tensor).

    Examples:
        >>> import tempfile
        >>> from tensordict import TensorDict
        >>> from mpcot_rl.policy import MPCoTPolicy, PolicyConfig
        >>> config = PolicyConfig(
        ...     state_dim=6, dim=8, backbone_hidden=8, horizon=2, action_dim=3, code_entry="refiner"
        ... )
        >>> trained = MPCoTPolicy(config).eval()
        >>> folder = tempfile.mkdtemp()
        >>> _ = trained.save_pretrained(folder)
        >>> addon = MPCoTPolicy(config)
        >>> apply_init(addon, folder, freeze=["backbone", "head"])
        >>> td = TensorDict({"observation": {"state": torch.randn(4, 6)}}, [4])
        >>> _ = td.set_non_tensor("language_instruction", "pick up the cube")
        >>> with torch.no_grad(), addon.eval().budget(5, 4), trained.budget(0, 1):
        ...     a = addon(td.clone())["vla_action", "chunk"]  # refined, 4 paths, at step 0
        ...     b = trained(td.clone())["vla_action", "chunk"]  # the loaded policy's bypass
        >>> torch.allclose(a, b, atol=1e-6)
        True
    """
    from mpcot_rl.policy import MPCoTPolicy

    bad = [p for p in load if p not in INIT_PARTS]
    if bad:
        raise ValueError(f"init.load: {bad} not in {INIT_PARTS}")
    try:
        src = MPCoTPolicy.from_pretrained(source)
    except (FileNotFoundError, ValueError) as err:
        raise ValueError(f"init.from_policy={str(source)!r}: {err}") from err
    for name in load:
        mine, theirs = getattr(policy, name), getattr(src, name)
        own = mine.state_dict()
        for key, value in theirs.state_dict().items():
            if key in own and own[key].shape != value.shape:
                raise ValueError(
                    f"init.from_policy={str(source)!r}: {name}.{key} has shape "
                    f"{tuple(value.shape)}, this policy's {tuple(own[key].shape)}: the "
                    f"{name} must be built with the same settings"
                )
        try:
            mine.load_state_dict(theirs.state_dict())
        except RuntimeError as err:
            raise ValueError(f"init.from_policy={str(source)!r}: {name}: {err}") from err
        if name == "head":
            policy.normalizer = copy.deepcopy(src.normalizer)
    if "reasoner" not in load:
        torch.nn.init.zeros_(policy.reasoner.refiner.out.weight)
        torch.nn.init.zeros_(policy.reasoner.refiner.out.bias)
    logger.info("init: %s from %s; frozen: %s", ", ".join(load), source, ", ".join(freeze) or "-")
    freeze_parts(policy, freeze)


# --------------------------------------------------------------------------- the recipe
@dataclasses.dataclass
class TrainResult:
    """What :func:`train` returns."""

    out_dir: Path
    steps: int
    final_loss: float
    policy_path: Path
    samples_per_second: float
    eval_summary: dict[str, Any] | None = None


class TrainingDiverged(RuntimeError):
    """A loss became NaN or infinite; the last good checkpoint is kept."""


def train(
    cfg: DictConfig, *, stop_after: int | None = None, show_progress: bool = True
) -> TrainResult:
    """Trains a policy as described by ``cfg`` (see ``configs/train.yaml``).

    Args:
        cfg: a composed training config (:func:`load_config`).
        stop_after: stop after this many optimiser steps *in this call* without finishing the run
            (simulates an interruption; the schedule still targets ``optim.steps``).
        show_progress: draw a tqdm progress bar.

    Returns:
        A :class:`TrainResult`.
    """
    from tqdm.auto import tqdm

    # 1. configuration and process setup
    device = resolve_device(cfg.device)
    if device.type == "cpu" and cfg.get("num_threads"):
        torch.set_num_threads(int(cfg.num_threads))
    dist_info = init_distributed(device)
    out_dir = Path(cfg.out_dir)
    ckpt_path = out_dir / CHECKPOINT_NAME
    seed_everything(int(cfg.seed) + dist_info.rank)
    if dist_info.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        atomic_write_text(out_dir / "config.yaml", OmegaConf.to_yaml(cfg, resolve=True))

    # 2. data, 3. policy and 4. loss
    parts = build_components(cfg, device)
    train_data, val_data = parts.train_data, parts.val_data
    policy, loss_module = parts.policy, parts.loss
    m_train = int(cfg.model.train_budget[1])
    # only the policy is optimised: the loss module also holds the frozen progress evaluator
    trainable = [p for p in policy.parameters() if p.requires_grad]
    model = loss_module
    if dist_info.world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(
            _LossForDDP(loss_module),
            device_ids=[device.index] if device.type == "cuda" else None,
            find_unused_parameters=True,
        )

    # 5. optimiser and schedule
    optim = torch.optim.AdamW(
        trainable, lr=float(cfg.optim.lr), weight_decay=float(cfg.optim.weight_decay)
    )
    sched = make_scheduler(cfg, optim)
    ema = make_ema(policy, float(cfg.optim.get("ema_decay") or 0.0))
    deployed = ema.module if ema is not None else policy  # what is exported and evaluated
    step = 0
    signature = architecture_signature(cfg)
    if ckpt_path.exists() and cfg.checkpoint.resume:
        payload = load_checkpoint(ckpt_path)
        diffs = _diff(payload["signature"], signature)
        if diffs:
            raise ValueError(
                f"checkpoint {ckpt_path} was trained with another architecture: "
                + "; ".join(diffs)
                + " (use another out_dir, or checkpoint.resume=false to start over)"
            )
        policy.load_state_dict(payload["model"])
        optim.load_state_dict(payload["optim"])
        sched.load_state_dict(payload["sched"])
        if ema is not None:
            if "ema" not in payload:
                raise ValueError(
                    f"checkpoint {ckpt_path} holds no weight average but optim.ema_decay="
                    f"{cfg.optim.ema_decay} asks for one (use another out_dir, or "
                    "checkpoint.resume=false to start over)"
                )
            ema.load_state_dict(payload["ema"])
        set_rng_state(payload["rng"])
        step = int(payload["step"])
        logger.info("resumed from %s at step %d", ckpt_path, step)

    def checkpoint() -> None:
        if dist_info.is_main:
            save_checkpoint(
                ckpt_path,
                {
                    "format": CHECKPOINT_FORMAT,
                    "step": step,
                    "signature": signature,
                    "model": policy.state_dict(),
                    "optim": optim.state_dict(),
                    "sched": sched.state_dict(),
                    **({"ema": ema.state_dict()} if ema is not None else {}),
                    "rng": rng_state(),
                },
            )

    # 6. logger
    log = make_logger(cfg, out_dir) if dist_info.is_main else None
    total_steps = int(cfg.optim.steps)
    log_every = max(1, int(cfg.logger.log_every))
    ckpt_every = max(1, int(cfg.checkpoint.every))
    autocast = (
        torch.autocast("cuda", dtype=torch.bfloat16)
        if device.type == "cuda"
        else contextlib.nullcontext()
    )

    eval_every = int(cfg.eval.every) if int(cfg.eval.episodes) > 0 else 0
    max_steps = cfg.task.get("max_episode_steps")
    if max_steps is not None and (isinstance(max_steps, bool) or int(max_steps) < 1):
        raise ValueError(
            f"task.max_episode_steps must be a positive integer or null, got {max_steps!r}"
        )
    inference_budget = tuple(int(x) for x in (cfg.eval.budget or cfg.model.inference_budget))

    def export(path: Path) -> None:
        """Saves the deployable policy (inference budget, eval mode) without disturbing training:
        the weight average when ``optim.ema_decay > 0``."""
        budget, was_training = (deployed.reasoner.depth, deployed.reasoner.width), deployed.training
        deployed.reasoner.set_budget(*(int(x) for x in cfg.model.inference_budget))
        deployed.eval()
        deployed.save_pretrained(path)
        atomic_write_text(
            path / "task.json",
            json.dumps(
                {
                    "task": cfg.task.name,
                    "obs_mode": cfg.task.obs_mode,
                    "control_mode": cfg.task.control_mode,
                    **({"tasks": parts.tasks} if parts.tasks else {}),
                    **({"max_episode_steps": max_steps} if max_steps else {}),
                }
            )
            + "\n",
        )
        deployed.reasoner.set_budget(*budget)
        deployed.train(was_training)

    def periodic_eval(path: Path | None = None) -> dict[str, Any]:
        """Success on *validation* seeds (never the evaluation seeds); keeps the best policy."""
        with _global_rng_untouched():  # training RNG stays exact
            if path is None:
                path = out_dir / "eval_policy"
                export(path)
            summary = _evaluate(cfg, path, inference_budget)
        if log is not None:
            for key in ("success_once", "success_at_end"):
                log.log_scalar(f"eval/{key}", summary[key], step=step)
        record = {"step": step, **summary}
        atomic_write_text(out_dir / "eval.json", json.dumps(record, indent=2) + "\n")
        best_file = out_dir / "policy_best" / "eval.json"
        best = json.loads(best_file.read_text())["success_once"] if best_file.exists() else -1.0
        if summary["success_once"] > best:
            export(out_dir / "policy_best")
            atomic_write_text(best_file, json.dumps(record, indent=2) + "\n")
        return summary

    # 7. the loop
    policy.train()
    bar = tqdm(
        total=total_steps,
        initial=step,
        desc=f"train {cfg.task.name} {cfg.model.name}",
        disable=not (show_progress and dist_info.is_main),
        dynamic_ncols=True,
    )
    last_loss = float("nan")
    t_start, steps_this_call = time.perf_counter(), 0
    while step < total_steps:
        if stop_after is not None and steps_this_call >= stop_after:
            break
        batch = train_data.sample().to(device)
        batch["paths", "code"] = _sequence_codes(policy, batch.batch_size, m_train)
        with autocast:
            if dist_info.world_size > 1:
                total, losses = model(batch)
            else:
                losses = loss_module(batch)
                total = total_loss(losses)
        if not torch.isfinite(total):
            bar.close()
            terms = {k: float(v.detach()) for k, v in losses.items() if k.startswith("loss_")}
            raise TrainingDiverged(
                f"loss became {total.item()} at step {step + 1} ({terms}); "
                f"the last good checkpoint is "
                f"{ckpt_path if ckpt_path.exists() else 'not written yet'}"
            )
        optim.zero_grad(set_to_none=True)
        if total.requires_grad:  # not on a bypass call when the backbone and head are frozen
            total.backward()
        if float(cfg.optim.grad_clip) > 0:
            torch.nn.utils.clip_grad_norm_(trainable, float(cfg.optim.grad_clip))
        optim.step()
        sched.step()
        if ema is not None:
            ema.update_parameters(policy)
        step += 1
        steps_this_call += 1
        last_loss = float(total.detach())
        bar.update(1)
        if log is not None and (step % log_every == 0 or step == total_steps):
            metrics = {k: float(v.detach()) for k, v in losses.items() if v.numel() == 1}
            metrics["loss_total"] = last_loss
            metrics["lr"] = sched.get_last_lr()[0]
            if val_data is not None:
                metrics.update(_validate(loss_module, val_data, policy, device))
            for name, value in metrics.items():
                log.log_scalar(name, value, step=step)
            bar.set_postfix(loss=f"{last_loss:.4f}")
        if eval_every > 0 and step % eval_every == 0 and step < total_steps and dist_info.is_main:
            periodic_eval()
        if step % ckpt_every == 0 or step == total_steps:
            checkpoint()
    bar.close()
    elapsed = time.perf_counter() - t_start
    sps = steps_this_call * int(cfg.optim.batch_size) * int(cfg.data.seq_len) / max(elapsed, 1e-9)

    # 8. export the deployable policy (safetensors + config) and, optionally, evaluate it
    policy_path = out_dir / "policy"
    eval_summary = None
    if step >= total_steps and dist_info.is_main:
        export(policy_path)
        if int(cfg.eval.episodes) > 0:
            eval_summary = periodic_eval(policy_path)
    return TrainResult(out_dir, step, last_loss, policy_path, sps, eval_summary)


def _sequence_codes(policy: torch.nn.Module, batch_size: torch.Size, width: int) -> torch.Tensor:
    """One set of path codes per sequence, held fixed over its T control steps: [B, T, M, d]."""
    b, t = batch_size[0], batch_size[1]
    codes = policy.reasoner.sample_codes((b, 1), width)  # (B, 1, M, d)
    return codes.expand(b, t, *codes.shape[-2:])


@torch.no_grad()
def _validate(
    loss_module: torch.nn.Module,
    data: DemoSequences,
    policy: torch.nn.Module,
    device: torch.device,
) -> dict[str, float]:
    """Validation losses on held-out episodes, run in a forked RNG: training is unaffected.

    Args:
        loss_module: the training loss.
        data: the validation episodes' sampler.
        policy: the policy inside ``loss_module`` (its mode is restored afterwards).
        device: where the batch goes.

    Returns:
        ``{"val/<key>": value}`` for every scalar the loss returns.
    """
    was_training = policy.training
    try:
        # no dropout, no jitter, inference codes; the loss also scores the branches
        with _global_rng_untouched(), policy.decoding_paths(True):
            policy.eval()
            batch = data.sample().to(device)
            out = loss_module(batch)
            return {f"val/{k}": float(v) for k, v in out.items() if v.numel() == 1}
    finally:
        policy.train(was_training)


def _evaluate(cfg: DictConfig, policy_path: Path, budget: tuple[int, ...]) -> dict[str, Any]:
    from mpcot_rl.evaluation import evaluate_checkpoint

    return evaluate_checkpoint(
        policy_path,
        task=cfg.task.name,
        episodes=int(cfg.eval.episodes),
        workers=int(cfg.eval.workers),
        budget=(int(budget[0]), int(budget[1])),
        split="validation",
        latency=False,
        show_progress=False,
    )


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot train``."""
    parser.add_argument(
        "overrides",
        nargs="*",
        help="Hydra overrides, e.g. task=stackcube model=direct experiment=tiny_cpu",
    )
    parser.add_argument("--config-path", default=None, help="folder with your own train.yaml")
    parser.add_argument("--cfg", action="store_true", help="print the composed config and exit")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot train``."""
    cfg = load_config(args.overrides, config_path=args.config_path)
    if args.cfg:
        print(OmegaConf.to_yaml(cfg, resolve=True))
        return 0
    try:
        result = train(cfg, show_progress=not args.no_progress)
    except TrainingDiverged as err:
        print(f"mpcot train: stopped: {err}")
        return 3
    print(
        f"trained {result.steps} steps -> {result.policy_path} "
        f"(final loss {result.final_loss:.4f}, {result.samples_per_second:.0f} samples/s)"
    )
    if result.eval_summary:
        s = result.eval_summary
        print(f"validation success_once {s['success_once']:.2f} over {s['episodes']} episodes")
    return 0
