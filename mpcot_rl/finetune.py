"""``mpcot finetune``: online path RL, the path scorer fine-tuned in the simulator with TorchRL.

At every control step the scorer's distribution over the M refined paths is a categorical
policy over path indices (logits at the aggregation temperature ``tau``). The collector samples
an index, the env executes the decoded chunk of that path (TorchRL's ``MultiAction`` transform
runs its H steps and sums their rewards), and PPO (TorchRL's ``ClipPPOLoss``, advantages from
TorchRL's ``GAE`` with a value head on the backbone's context) updates what
``FinetuneConfig.train`` names: the scorer (default), scorer and refiner, or everything. The
backbone and head stay frozen unless ``train="all"``; with ``lambda_anchor > 0`` a KL term to the
offline checkpoint's path distribution keeps the policy near where it started, and with
``lambda_chunk_anchor > 0`` an L1 term keeps every branch's decoded chunk near the offline
checkpoint's on the collected states (what ``train="scorer_refiner"`` / ``"all"`` need: the
path-index gradient reaches the refiner through the scorer and nothing else holds the chunks).

Collected TensorDicts carry, per decision: ``("paths", "logits")`` ``[M]`` (scorer logits / tau),
``("paths", "index")`` (the sampled path), ``("paths", "index_log_prob")``, ``("paths",
"chunk")`` ``[M, H, A]`` (every branch's chunk), and ``"action"`` ``[H, A]`` (the executed one).

At deployment nothing changes: the fine-tuned checkpoint is a normal ``MPCoTPolicy`` folder and
decodes with soft (or hard) aggregation at any budget; evaluation uses the standard protocol.

A run is resumable (``out_dir/finetune_state.pt`` after every batch), logs with TorchRL's
``CSVLogger`` (success rate and return of finished training episodes, path entropy, KL to the
start, losses, env steps/s), evaluates on validation seeds every ``eval_every`` batches and
keeps the best checkpoint (``out_dir/best``), and at the end evaluates the start, the best and
the last policy on evaluation seeds into ``out_dir/online_rl_rows.csv`` (the columns of
``docs/results/online_rl.csv``).

Example:
    >>> from mpcot_rl.finetune import FinetuneConfig
    >>> FinetuneConfig(task="StackCube", frames=64, frames_per_batch=32, minibatch=16).batches
    2
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import time
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.data import Unbounded
from torchrl.envs import Transform

from mpcot_rl.metrics import atomic_write_text, read_rows_csv, write_rows_csv

logger = logging.getLogger(__name__)

__all__ = [
    "AGREEMENT_COLUMNS",
    "CURVE_COLUMNS",
    "ONLINE_RL_COLUMNS",
    "TRAINABLE",
    "FinetuneConfig",
    "GroupReturns",
    "PathChoice",
    "add_arguments",
    "add_context",
    "build_actor_critic",
    "finetune",
    "make_finetune_env",
    "run",
    "write_online_report",
]

TRAINABLE = ("scorer", "scorer_refiner", "all")
"""What :func:`finetune` may train (``FinetuneConfig.train``)."""

ONLINE_RL_COLUMNS = ("task", "train_seed", "env_steps", "K", "M", "episodes", "successes_once")
"""Columns of ``docs/results/online_rl.csv`` (issue 12)."""

EPISODE_COLUMNS = ("task", "train_seed", "env_steps", "episode_seed", "success_once")
"""Columns of ``docs/results/online_rl_episodes.csv``: one evaluated episode each (paired test)."""

AGREEMENT_COLUMNS = (
    "task",
    "train_seed",
    "env_steps",
    "K",
    "M",
    "episodes",
    "states",
    "top1_agreement",
    "chance",
    "picked_progress",
    "best_progress",
    "mean_progress",
)
"""Columns of ``online_rl_agreement.csv``: the scorer's top-1 agreement with the ground truth
(closed loop, evaluation seeds) of the start (``env_steps = 0``), the best and the last policy."""

CURVE_COLUMNS = (
    "task",
    "train_seed",
    "env_steps",
    "train_success",
    "path_entropy",
    "kl_to_start",
    "val_successes",
    "val_episodes",
)
"""Columns of ``online_rl_curves.csv``: each run's training curves (a row per env-steps count)."""

STATE_FILE = "finetune_state.pt"

ADVANTAGES = ("gae", "group")
"""How :func:`finetune` estimates the path index's advantage (``FinetuneConfig.advantage``)."""

GROUP_RETURNS_KEY = ("next", "group_returns")
"""Where :class:`GroupReturns` writes each decision's M chunk returns."""

BACKENDS = ("process", "ray")
"""Where :func:`finetune` collects (``FinetuneConfig.backend``)."""


@dataclasses.dataclass
class FinetuneConfig:
    """Settings of :func:`finetune` (``mpcot finetune CKPT key=value ...``).

    Attributes:
        task: registry task name (default: the checkpoint's).
        budget: ``(K, M)`` the paths are refined at (M >= 2: there must be a choice).
        frames: decisions (chunks) to collect in total.
        frames_per_batch: decisions per collected batch (one PPO update per batch).
        epochs: PPO epochs over each batch.
        minibatch: minibatch size of the PPO update.
        lr: Adam learning rate.
        clip_epsilon: PPO clip range.
        entropy_coef: entropy bonus on the path distribution.
        gamma, lmbda: GAE discount and trace parameter (per decision).
        lambda_anchor: weight of the KL(current || start) of the path distribution.
        lambda_chunk_anchor: weight of the mean L1 (env units) between every branch's chunk
            and the start policy's chunk of the same branch, on the minibatch's states (a
            chunk-level anchor; zero change when only the scorer trains).
        advantage: ``"gae"`` (TorchRL's ``GAE`` with the value head) or ``"group"`` (the
            paper's path-average baseline online: from the decision's own simulator state every
            path's chunk is executed and restored, :class:`GroupReturns`, and the sampled
            path's chunk return minus the mean over the M paths is its advantage; M x H extra
            env steps per decision; the value head still learns from GAE's targets).
        train: one of :data:`TRAINABLE`.
        reward_mode: ManiSkill reward, summed over each executed chunk.
        workers: collector env processes (1: in this process).
        backend: ``"process"`` (TorchRL's ``Collector`` / ``MultiSyncCollector`` on this
            machine) or ``"ray"`` (TorchRL's ``RayCollector``: one remote collector per worker
            on the Ray cluster ``ray.init`` connects to; a local one if none is running).
        eval_every: batches between validation evaluations (0: only at the end).
        val_episodes: validation episodes per evaluation (seeds 5000+).
        test_episodes: evaluation episodes of the start, best and last policy (10000+).
        agreement_episodes: closed-loop episodes (evaluation seeds 10000+) on which the scorer
            of the start, the best and the last policy is checked against the ground truth at
            every control step (every path's chunk executed from the restored state; top-1
            agreement against chance, :func:`~mpcot_rl.path_diagnostics.run_closed_loop`);
            0: not measured.
        seed: training seed.
    """

    task: str | None = None
    budget: tuple[int, int] = (5, 4)
    frames: int = 20_000
    frames_per_batch: int = 500
    epochs: int = 4
    minibatch: int = 125
    lr: float = 3e-4
    clip_epsilon: float = 0.2
    entropy_coef: float = 0.01
    gamma: float = 0.95
    lmbda: float = 0.9
    lambda_anchor: float = 0.0
    lambda_chunk_anchor: float = 0.0
    advantage: str = "gae"
    train: str = "scorer"
    reward_mode: str = "normalized_dense"
    workers: int = 1
    backend: str = "process"
    eval_every: int = 5
    val_episodes: int = 20
    test_episodes: int = 100
    agreement_episodes: int = 20
    seed: int = 0

    def __post_init__(self) -> None:
        self.budget = (int(self.budget[0]), int(self.budget[1]))
        if self.budget[1] < 2 or self.budget[0] < 0:
            raise ValueError(f"budget must be (K >= 0, M >= 2) to choose a path, got {self.budget}")
        if self.backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.train not in TRAINABLE:
            raise ValueError(f"train must be one of {TRAINABLE}, got {self.train!r}")
        if self.advantage not in ADVANTAGES:
            raise ValueError(f"advantage must be one of {ADVANTAGES}, got {self.advantage!r}")
        for name in ("lambda_anchor", "lambda_chunk_anchor"):
            if not float(getattr(self, name)) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        for name in ("frames", "frames_per_batch", "epochs", "minibatch", "workers"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if int(self.agreement_episodes) < 0:
            raise ValueError(f"agreement_episodes must be >= 0, got {self.agreement_episodes}")
        if self.frames % self.frames_per_batch:
            raise ValueError(
                f"frames ({self.frames}) must be a multiple of frames_per_batch "
                f"({self.frames_per_batch})"
            )
        if self.frames_per_batch % self.minibatch:
            raise ValueError(
                f"minibatch ({self.minibatch}) must divide frames_per_batch "
                f"({self.frames_per_batch})"
            )

    @property
    def batches(self) -> int:
        """Collected batches (PPO updates) of the whole run."""
        return self.frames // self.frames_per_batch


class PathChoice(TensorDictModuleBase):
    """The MPCoT policy as the feature extractor of a path-choice policy.

    Runs the policy at a fixed budget with branch decoding and writes ``("paths", "logits")``
    ``[*B, M]`` (scorer logits divided by the aggregation temperature) and ``("paths", "chunk")``
    ``[*B, M, H, A]`` (env units); the paths sub-TensorDict of the collected data has the batch
    size of the decision, not ``[*B, M]``.
    """

    def __init__(self, policy: nn.Module, budget: tuple[int, int]) -> None:
        super().__init__()
        self.policy = policy
        self.budget = tuple(budget)
        self.in_keys = list(policy.in_keys)
        self.out_keys = [("paths", "logits"), ("paths", "chunk")]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self.policy.decode_paths = True
        with self.policy.budget(*self.budget):
            out = self.policy(tensordict.select(*self.in_keys, strict=False).copy())
        tau = float(self.policy.reasoner.tau)
        tensordict.set(("paths", "logits"), out.get(("paths", "logits")) / tau)
        tensordict.set(("paths", "chunk"), out.get(("paths", "chunk")))
        return tensordict


def _select_chunk(index: torch.Tensor, chunks: torch.Tensor) -> torch.Tensor:
    """The executed chunk ``[*B, H, A]``: branch ``index`` of ``chunks`` ``[*B, M, H, A]``."""
    idx = index.long().reshape(*index.shape, 1, 1, 1).expand(*index.shape, 1, *chunks.shape[-2:])
    return chunks.gather(-3, idx).squeeze(-3)


def build_actor_critic(policy: nn.Module, budget: tuple[int, int], *, hidden: int = 128):
    """``(actor, collector_policy, critic)`` for PPO on the path index.

    ``actor`` is a ``ProbabilisticTensorDictSequential`` (what ``ClipPPOLoss`` needs:
    ``get_dist``) with a ``Categorical`` over ``("paths", "logits")``; ``collector_policy`` adds
    the module that writes the sampled path's chunk to ``"action"``; ``critic`` is a two-layer
    value head on the backbone's ``"context"`` (``"state_value"``; :func:`add_context` writes
    the context of a collected batch, current and next states).
    """
    from tensordict.nn import (
        ProbabilisticTensorDictModule,
        ProbabilisticTensorDictSequential,
        TensorDictModule,
        TensorDictSequential,
    )
    from torch.distributions import Categorical
    from torchrl.modules import ValueOperator

    choice = PathChoice(policy, budget)
    head = ProbabilisticTensorDictModule(
        in_keys={"logits": ("paths", "logits")},
        out_keys=[("paths", "index")],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=("paths", "index_log_prob"),
    )
    actor = ProbabilisticTensorDictSequential(choice, head)
    select = TensorDictModule(
        _select_chunk, in_keys=[("paths", "index"), ("paths", "chunk")], out_keys=["action"]
    )
    collector_policy = TensorDictSequential(actor, select)
    dim = int(policy.config.dim)

    value_net = nn.Sequential(
        nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.Tanh(), nn.Linear(hidden, 1)
    )
    critic = ValueOperator(value_net, in_keys=["context"])
    return actor, collector_policy, critic


@torch.no_grad()
def add_context(batch: TensorDictBase, backbone: nn.Module) -> TensorDictBase:
    """Writes the (frozen) backbone's ``"context"`` for the states and next states of a batch."""
    keys = list(backbone.in_keys)
    batch.set("context", backbone(batch.select(*keys, strict=False).copy()).get("context"))
    nxt = batch.get("next").select(*keys, strict=False).copy()
    for key in keys:  # the instruction is constant within an episode
        if key not in nxt.keys(True) and key in batch.keys(True):
            nxt.set(key, batch.get(key))
    batch.set(("next", "context"), backbone(nxt).get("context"))
    return batch


class GroupReturns(Transform):
    """Executes every path's chunk from the decision's simulator state, then restores it.

    The paper's path-average baseline, online: at each decision the collector's TensorDict holds
    ``("paths", "chunk")`` ``[M, H, A]``; before the executed chunk is stepped, this transform
    saves the ManiSkill state, runs each of the M chunks on the base env (H steps each, the
    rewards summed as ``MultiAction`` sums them), restores the state (and the step counter)
    and writes the M returns to ``("next", "group_returns")``. Restoring is exact within an
    episode, so the executed chunk then earns the return its group entry records. Place it
    after ``MultiAction`` (it acts on whole chunks); it costs M x H env steps per decision.

    Only for a single (unbatched) :class:`~mpcot_rl.envs.ManiSkillEnv` base env.
    """

    def __init__(self, num_paths: int) -> None:
        super().__init__(in_keys=[], out_keys=[])
        self.num_paths = int(num_paths)
        self._pending: torch.Tensor | None = None

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        chunks = tensordict.get(("paths", "chunk"), None)
        self._pending = None if chunks is None else self._returns(chunks)
        return tensordict

    @torch.no_grad()
    def _returns(self, chunks: torch.Tensor) -> torch.Tensor:
        base = self.parent.base_env
        if tuple(base.batch_size) != ():
            raise ValueError("GroupReturns needs a single (unbatched) env")
        state, elapsed = base.get_sim_state(), base.elapsed_steps.clone()
        # success (or truncation) ends a chunk, as MultiAction does
        out = torch.stack(
            [base.execute_chunk(state, chunk, stop_on_done=True)[0].sum() for chunk in chunks]
        )
        base.set_sim_state(state, elapsed_steps=elapsed)
        return out

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self._pending is not None:
            next_tensordict.set(GROUP_RETURNS_KEY[1], self._pending)
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        self._pending = None
        return tensordict_reset

    def transform_observation_spec(self, observation_spec):
        observation_spec[GROUP_RETURNS_KEY[1]] = Unbounded(
            shape=(*observation_spec.shape, self.num_paths), device=observation_spec.device
        )
        return observation_spec


def group_advantage(batch: TensorDictBase) -> torch.Tensor:
    """The sampled path's chunk return minus the mean over the M paths, ``[*B, 1]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"paths": {"index": torch.tensor([1])},
        ...                  "next": {"group_returns": torch.tensor([[1.0, 3.0]])}}, [1])
        >>> group_advantage(td)
        tensor([[1.]])
    """
    returns = batch.get(GROUP_RETURNS_KEY)  # (*B, M)
    index = batch.get(("paths", "index")).long()  # (*B,)
    chosen = returns.gather(-1, index.unsqueeze(-1))  # (*B, 1)
    return chosen - returns.mean(-1, keepdim=True)


def make_finetune_env(
    task: str,
    *,
    state_history: bool = False,
    reward_mode: str = "normalized_dense",
    seed: int = 0,
    group_paths: int = 0,
):
    """The training env: ManiSkill -> (CatFrames) -> MultiAction (sum) -> StepCounter, RewardSum.

    One step of this env executes a whole chunk ``[H, A]`` (TorchRL's ``MultiAction``), its reward
    is the sum of the H per-step rewards, and success terminates the episode. ``StepCounter``
    counts decisions (chunks). With ``group_paths=M`` a :class:`GroupReturns` transform also
    records every path's chunk return from the decision's state.
    """
    from torchrl.envs import Compose, InitTracker, RewardSum, StepCounter, TransformedEnv
    from torchrl.envs.transforms import MultiAction

    from mpcot_rl.envs import ManiSkillEnv
    from mpcot_rl.evaluation import history_transform

    torch.set_num_threads(1)
    env = ManiSkillEnv(
        task,
        reward_mode=reward_mode,
        terminate_on_success=True,
        reconfiguration_freq=1,
        privileged=False,
    )
    inner = [InitTracker()]
    if state_history:
        inner.append(history_transform())
    transforms = [
        *inner,
        MultiAction(dim=1, stack_rewards=False, reward_aggregation="sum"),
        *([GroupReturns(group_paths)] if group_paths else []),
        StepCounter(),
        RewardSum(),
    ]
    out = TransformedEnv(env, Compose(*transforms))
    out.set_seed(seed)
    return out


def _trainable(policy: nn.Module, train: str) -> list[nn.Parameter]:
    for p in policy.parameters():
        p.requires_grad_(False)
    groups = {
        "scorer": [policy.reasoner.scorer],
        "scorer_refiner": [policy.reasoner.scorer, policy.reasoner.refiner],
        "all": [policy],
    }[train]
    params = []
    for module in groups:
        for p in module.parameters():
            p.requires_grad_(True)
            params.append(p)
    return params


def _evaluate(policy_dir: Path, task: str, budget, episodes: int, split: str, workers: int):
    from mpcot_rl.evaluation import evaluate_checkpoint

    s = evaluate_checkpoint(
        policy_dir,
        task=task,
        episodes=episodes,
        workers=workers,
        budget=tuple(budget),
        split=split,
        latency=False,
        show_progress=False,
    )
    return int(sum(s["episode_success_once"])), int(s["episodes"]), s


def _episode_rows(row: dict[str, Any], summary: dict[str, Any]) -> list[dict[str, Any]]:
    """One :data:`EPISODE_COLUMNS` row per evaluated episode of ``row``'s policy (seed order)."""
    head = {k: row[k] for k in ("task", "train_seed", "env_steps")}
    return [
        {**head, "episode_seed": seed, "success_once": int(once)}
        for seed, once in zip(
            summary["episode_seeds"], summary["episode_success_once"], strict=True
        )
    ]


def finetune(
    checkpoint: str | Path,
    out_dir: str | Path,
    config: FinetuneConfig,
    *,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Fine-tunes ``checkpoint``'s path choice online; resumes from ``out_dir`` if it holds a run.

    Returns:
        ``{"best_val", "best_batch", "env_steps", "rows", "episodes", "agreement", "curves"}``:
        the best validation success count, the batch it came from (0: the start), decisions
        collected, the evaluation rows (:data:`ONLINE_RL_COLUMNS`), their per-episode outcomes
        (:data:`EPISODE_COLUMNS`, for the paired test), the scorer's agreement with the ground
        truth before and after (:data:`AGREEMENT_COLUMNS`; empty with
        ``agreement_episodes=0``) and the training curves (:data:`CURVE_COLUMNS`).
    """
    from torchrl.collectors import Collector, MultiSyncCollector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE
    from torchrl.record.loggers import CSVLogger
    from tqdm.auto import tqdm

    from mpcot_rl.evaluation import _checkpoint_task
    from mpcot_rl.policy import MPCoTPolicy

    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    if not (checkpoint / "config.json").is_file():
        raise ValueError(
            f"{checkpoint} is not an exported checkpoint folder (no config.json): pass the folder "
            "written by save_pretrained, e.g. RUN/policy"
        )
    if config.task is None and not (checkpoint / "task.json").is_file():
        raise ValueError(f"{checkpoint} records no task (no task.json): pass task=NAME")
    out_dir.mkdir(parents=True, exist_ok=True)
    task = config.task or _checkpoint_task(checkpoint)
    torch.manual_seed(config.seed)
    policy = MPCoTPolicy.from_pretrained(checkpoint).eval()  # no dropout: the deployed paths
    start = copy.deepcopy(policy).eval()
    for p in start.parameters():
        p.requires_grad_(False)
    params = _trainable(policy, config.train)
    actor, collector_policy, critic = build_actor_critic(policy, config.budget)
    value_params = list(critic.parameters())
    loss = ClipPPOLoss(
        actor,
        critic,
        clip_epsilon=config.clip_epsilon,
        entropy_coeff=config.entropy_coef,
        normalize_advantage=True,
    )
    loss.set_keys(action=("paths", "index"), sample_log_prob=("paths", "index_log_prob"))
    gae = GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic, average_gae=False)
    optim = torch.optim.Adam([*params, *value_params], lr=config.lr)
    choice_now = PathChoice(policy, config.budget)
    start_choice = PathChoice(start, config.budget)

    state_path = out_dir / STATE_FILE
    done_batches, env_steps, best_val, best_batch = 0, 0, -1, -1
    history: list[dict[str, Any]] = []
    if state_path.exists():
        state = torch.load(state_path, weights_only=False)
        policy.load_state_dict(state["policy"])
        critic.load_state_dict(state["critic"])
        optim.load_state_dict(state["optim"])
        done_batches, env_steps = int(state["batches"]), int(state["env_steps"])
        best_val, best_batch = int(state["best_val"]), int(state["best_batch"])
        history = list(state["history"])
        torch.set_rng_state(state["rng"])
        logger.info("finetune: resuming %s at batch %d", out_dir, done_batches)
    if best_batch < 0:  # the start on validation seeds
        policy.save_pretrained(out_dir / "best")
        _copy_task(checkpoint, out_dir / "best")
        best_val, _, _ = _evaluate(
            out_dir / "best", task, config.budget, config.val_episodes, "validation", 2
        )
        best_batch = 0
        history.append({"batch": 0, "env_steps": 0, "val_successes": best_val})

    def save() -> None:  # reads the loop's current counters
        counters = (done_batches, env_steps, best_val, best_batch)
        _save_state(state_path, policy, critic, optim, *counters, history)

    import functools

    env_fn = functools.partial(
        make_finetune_env,
        task,
        state_history=policy.config.observation_needs().state_history,
        reward_mode=config.reward_mode,
        group_paths=config.budget[1] if config.advantage == "group" else 0,
    )
    remaining = config.batches - done_batches
    log = CSVLogger(exp_name="finetune", log_dir=str(out_dir / "logs"))
    bar = tqdm(total=config.batches, initial=done_batches, disable=not show_progress)
    if remaining > 0:
        seed0 = config.seed * 1000 + done_batches
        if config.backend == "ray":
            from torchrl.collectors.distributed import RayCollector

            if config.frames_per_batch % config.workers:
                raise ValueError(
                    f"with backend='ray' workers ({config.workers}) must divide "
                    f"frames_per_batch ({config.frames_per_batch})"
                )
            # sync=True: one batch gathers every remote collector's share (frames_per_batch /
            # workers each), as MultiSyncCollector does
            collector = RayCollector(
                [functools.partial(env_fn, seed=seed0 + w) for w in range(config.workers)],
                collector_policy,
                num_collectors=config.workers,
                frames_per_batch=config.frames_per_batch,
                total_frames=remaining * config.frames_per_batch,
                sync=True,
                ray_init_config={"num_cpus": max(config.workers, 1), "include_dashboard": False},
            )
            # initialise the weight synchronisation before iterating (TorchRL's advice), so that
            # every later update_policy_weights_() reaches the remote collectors
            collector.update_policy_weights_()
        elif config.workers == 1:
            collector = Collector(
                functools.partial(env_fn, seed=seed0),
                collector_policy,
                frames_per_batch=config.frames_per_batch,
                total_frames=remaining * config.frames_per_batch,
            )
        else:
            collector = MultiSyncCollector(
                [functools.partial(env_fn, seed=seed0 + w) for w in range(config.workers)],
                collector_policy,
                frames_per_batch=config.frames_per_batch,
                total_frames=remaining * config.frames_per_batch,
            )
        buffer = ReplayBuffer(
            storage=LazyTensorStorage(config.frames_per_batch),
            sampler=SamplerWithoutReplacement(),
            batch_size=config.minibatch,
        )
        try:
            t0 = time.perf_counter()
            for batch in collector:
                batch = batch.reshape(-1)
                n_steps = int(batch.numel()) * int(policy.config.horizon)
                env_steps += n_steps
                stats = _batch_stats(batch)
                add_context(batch, policy.backbone)
                for _ in range(config.epochs):
                    with torch.no_grad():
                        gae(batch)  # value targets for the critic (and GAE's advantage)
                        if config.advantage == "group":
                            batch.set("advantage", group_advantage(batch))
                    buffer.extend(batch)
                    for _ in range(config.frames_per_batch // config.minibatch):
                        mb = buffer.sample()
                        terms = loss(mb)
                        total = terms["loss_objective"] + terms["loss_critic"]
                        total = total + terms.get("loss_entropy", torch.zeros(()))
                        if config.lambda_anchor > 0 or config.lambda_chunk_anchor > 0:
                            kl, chunk_l1 = _anchor_terms(mb, choice_now, start_choice)
                            total = total + config.lambda_anchor * kl
                            total = total + config.lambda_chunk_anchor * chunk_l1
                        optim.zero_grad()
                        total.backward()
                        torch.nn.utils.clip_grad_norm_([*params, *value_params], 1.0)
                        optim.step()
                collector.update_policy_weights_()
                done_batches += 1
                dt = time.perf_counter() - t0
                t0 = time.perf_counter()
                with torch.no_grad():
                    kl, chunk_l1 = _anchor_terms(batch[:256], choice_now, start_choice)
                stats.update(
                    loss_objective=float(terms["loss_objective"].detach()),
                    loss_critic=float(terms["loss_critic"].detach()),
                    kl_to_start=float(kl),
                    chunk_l1_to_start=float(chunk_l1),
                    env_steps_per_s=n_steps / max(dt, 1e-9),
                )
                for k, v in stats.items():
                    log.log_scalar(k, v, step=env_steps)
                row = {"batch": done_batches, "env_steps": env_steps, **stats}
                if config.eval_every and done_batches % config.eval_every == 0:
                    row["val_successes"] = _validate_and_keep(
                        policy, checkpoint, out_dir, task, config, done_batches, best_val
                    )
                    if row["val_successes"] > best_val:
                        best_val, best_batch = row["val_successes"], done_batches
                history.append(row)
                save()
                bar.update(1)
                bar.set_postfix(success=f"{stats['train_success']:.2f}", env_steps=env_steps)
        finally:
            collector.shutdown()
            bar.close()
    validated = bool(history) and history[-1].get("batch") == done_batches
    validated = validated and "val_successes" in history[-1]
    if not validated:  # the last batch was not validated yet (a resumed, finished run was)
        val = _validate_and_keep(policy, checkpoint, out_dir, task, config, done_batches, best_val)
        if val > best_val:
            best_val, best_batch = val, done_batches
        history.append({"batch": done_batches, "env_steps": env_steps, "val_successes": val})
        save()
    rows, episodes = _final_rows(checkpoint, out_dir, task, config, env_steps, best_batch, history)
    agreement = _agreement_rows(checkpoint, out_dir, task, config, env_steps, best_batch, history)
    atomic_write_text(out_dir / "history.json", json.dumps(history, indent=2) + "\n")
    return {
        "best_val": best_val,
        "best_batch": best_batch,
        "env_steps": env_steps,
        "rows": rows,
        "episodes": episodes,
        "agreement": agreement,
        "curves": _curve_rows(task, config, history),
    }


def _copy_task(src: Path, dst: Path) -> None:
    task_file = Path(src) / "task.json"
    if task_file.exists():
        (Path(dst) / "task.json").write_text(task_file.read_text())


def _batch_stats(batch: TensorDictBase) -> dict[str, float]:
    """Success and return of the training episodes that ended in this batch; path entropy."""
    done = batch.get(("next", "done")).reshape(-1)
    success = (
        batch.get(("next", "success")).reshape(-1)
        if ("next", "success") in batch.keys(True)
        else torch.zeros_like(done)
    )
    ret = batch.get(("next", "episode_reward")).reshape(-1)
    ended = done.nonzero().squeeze(-1)
    logits = batch.get(("paths", "logits"))
    entropy = torch.distributions.Categorical(logits=logits).entropy().mean()
    return {
        "train_episodes": float(ended.numel()),
        "train_success": float(success[ended].float().mean()) if ended.numel() else 0.0,
        "train_return": float(ret[ended].mean()) if ended.numel() else 0.0,
        "path_entropy": float(entropy),
        "reward_mean": float(batch.get(("next", "reward")).mean()),
    }


def _anchor_terms(
    td: TensorDictBase, choice_now: PathChoice, start: PathChoice
) -> tuple[torch.Tensor, torch.Tensor]:
    """``(KL, chunk L1)`` of the current policy to the start on the states of ``td``.

    KL(current || start) of the path distributions, and the mean absolute difference (env
    units) between every branch's chunk ``[*B, M, H, A]`` and the start's chunk of the same
    branch: both recomputed from ``td``'s observations, the start's without gradient.
    """
    cur = choice_now(td.select(*choice_now.in_keys, strict=False).copy())
    with torch.no_grad():
        ref = start(td.select(*start.in_keys, strict=False).copy())
    logp = torch.log_softmax(cur.get(("paths", "logits")), -1)
    ref_logp = torch.log_softmax(ref.get(("paths", "logits")), -1)
    kl = (logp.exp() * (logp - ref_logp)).sum(-1).mean()
    chunk_l1 = (cur.get(("paths", "chunk")) - ref.get(("paths", "chunk"))).abs().mean()
    return kl, chunk_l1


def _validate_and_keep(policy, checkpoint, out_dir: Path, task, config, batch, best) -> int:
    """Validation successes of the current policy; saved as ``best`` if it beats ``best``."""
    last = out_dir / "last"
    policy.save_pretrained(last)
    _copy_task(checkpoint, last)
    val, _, _ = _evaluate(last, task, config.budget, config.val_episodes, "validation", 2)
    if val > best:
        policy.save_pretrained(out_dir / "best")
        _copy_task(checkpoint, out_dir / "best")
    logger.info("finetune batch %d: validation %d/%d", batch, val, config.val_episodes)
    return val


def _save_state(path, policy, critic, optim, batches, env_steps, best_val, best_batch, history):
    tmp = path.with_suffix(".tmp")
    torch.save(
        {
            "policy": policy.state_dict(),
            "critic": critic.state_dict(),
            "optim": optim.state_dict(),
            "batches": batches,
            "env_steps": env_steps,
            "best_val": best_val,
            "best_batch": best_batch,
            "history": history,
            "rng": torch.get_rng_state(),
        },
        tmp,
    )
    tmp.replace(path)


def _final_rows(checkpoint, out_dir: Path, task, config, env_steps, best_batch, history):
    """The start, the best and the last policy on evaluation seeds (cached in ``rows.json``).

    Returns ``(rows, episodes)``: the :data:`ONLINE_RL_COLUMNS` rows and, for the paired test,
    one :data:`EPISODE_COLUMNS` row per evaluated episode of each policy (the same seeds).
    """
    cache = out_dir / "rows.json"
    key = {"best_batch": best_batch, "episodes": config.test_episodes, "env_steps": env_steps}
    key["per_episode"] = True  # a cache written before the paired test is recomputed
    if (cached := _cached(cache, key)) is not None:
        return cached["rows"], cached["episodes"]
    rows, episodes = [], []
    for steps, folder in _policy_units(checkpoint, out_dir, env_steps, best_batch, history):
        x, n, s = _evaluate(folder, task, config.budget, config.test_episodes, "evaluation", 2)
        rows.append({**_row_head(task, config, steps), "episodes": n, "successes_once": x})
        episodes += _episode_rows(rows[-1], s)
    write_rows_csv(out_dir / "online_rl_rows.csv", rows, ONLINE_RL_COLUMNS)
    text = json.dumps({"key": key, "rows": rows, "episodes": episodes}, indent=2)
    atomic_write_text(cache, text + "\n")
    return rows, episodes


def _cached(cache: Path, key: dict[str, Any]) -> dict[str, Any] | None:
    """What ``cache`` holds (``{"key", "rows", ...}``) if it was computed for ``key``, else None."""
    if cache.exists():
        cached = json.loads(cache.read_text())
        if cached.get("key") == key:
            return cached
    return None


def _policy_units(checkpoint, out_dir: Path, env_steps: int, best_batch: int, history):
    """``(env_steps, folder)`` of the start, the validation-selected best and the last policy.

    One entry per env-steps count, in order: the best is left out where it is the start, the
    last where it is the best.
    """
    units = {0: Path(checkpoint)}
    if best_batch > 0:
        best_steps = next((h["env_steps"] for h in history if h["batch"] == best_batch), env_steps)
        units.setdefault(best_steps, out_dir / "best")
    if (out_dir / "last").is_dir():
        units.setdefault(env_steps, out_dir / "last")
    return sorted(units.items())


def _row_head(task: str, config: FinetuneConfig, steps: int) -> dict[str, Any]:
    """The columns every result row of a run starts with."""
    return {
        "task": task,
        "train_seed": config.seed,
        "env_steps": steps,
        "K": config.budget[0],
        "M": config.budget[1],
    }


def _agreement_rows(checkpoint, out_dir: Path, task, config, env_steps, best_batch, history):
    """Top-1 agreement with the ground truth of the start, the best and the last policy (cached).

    One row per env-steps count, as in :func:`_final_rows`: the start (0), the validation-chosen
    best (when it is not the start) and the last policy.
    """
    from mpcot_rl.path_diagnostics import run_closed_loop
    from mpcot_rl.seeds import EVAL_SEED_START

    if config.agreement_episodes == 0:
        return []
    cache = out_dir / "agreement.json"
    key = {"best_batch": best_batch, "episodes": config.agreement_episodes, "env_steps": env_steps}
    if (cached := _cached(cache, key)) is not None:
        return cached["rows"]
    seeds = [EVAL_SEED_START + i for i in range(config.agreement_episodes)]
    rows = []
    for steps, folder in _policy_units(checkpoint, out_dir, env_steps, best_batch, history):
        res = run_closed_loop(folder, task, config.budget, seeds, workers=2).summary()
        rows.append(
            {
                **_row_head(task, config, steps),
                "episodes": int(res["episodes"]),
                "states": int(res["states"]),
                **{k: round(float(res[k]), 4) for k in AGREEMENT_COLUMNS[7:]},
            }
        )
        logger.info("finetune: scorer vs ground truth after %d env steps: %s", steps, rows[-1])
    atomic_write_text(cache, json.dumps({"key": key, "rows": rows}, indent=2) + "\n")
    return rows


def _curve_rows(task: str, config: FinetuneConfig, history: list[dict[str, Any]]):
    """One :data:`CURVE_COLUMNS` row per env-steps count (empty cells where not measured)."""
    merged: dict[int, dict[str, Any]] = {}  # a resumed run's final validation joins its batch
    for h in history:
        merged.setdefault(int(h["env_steps"]), {}).update(h)
    rows = []
    for steps, h in sorted(merged.items()):
        row = {"task": task, "train_seed": config.seed, "env_steps": steps}
        for name in CURVE_COLUMNS[3:6]:
            row[name] = round(float(h[name]), 4) if name in h else ""
        row["val_successes"] = int(h["val_successes"]) if "val_successes" in h else ""
        row["val_episodes"] = config.val_episodes if "val_successes" in h else ""
        rows.append(row)
    return rows


# --------------------------------------------------------------------------- report
def _run_key(r: dict[str, Any]) -> tuple[str, int]:
    return r["task"], int(r["train_seed"])


def _merge_by_step(path: Path, rows: list[dict[str, Any]], columns: tuple[str, ...]):
    """Rows of ``path`` with ``rows`` merged in, keyed on (task, train_seed, env_steps)."""
    merged = {(*_run_key(r), int(r["env_steps"])): r for r in read_rows_csv(path)}
    merged.update({(*_run_key(r), int(r["env_steps"])): r for r in rows})
    ordered = [merged[k] for k in sorted(merged)]
    write_rows_csv(path, ordered, columns)
    return ordered


def _merge_episodes(path: Path, episodes: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """The per-episode rows of ``path`` with ``episodes`` replacing their policies' rows."""

    def policy(r: dict[str, Any]) -> tuple[str, int, int]:
        return (*_run_key(r), int(r["env_steps"]))

    new = {policy(r) for r in episodes}
    kept = [r for r in read_rows_csv(path) if policy(r) not in new] + list(episodes)
    kept.sort(key=lambda r: (*policy(r), int(r["episode_seed"])))
    if episodes:
        write_rows_csv(path, kept, EPISODE_COLUMNS)
    return kept


def _paired_lines(episodes: list[dict[str, Any]]) -> list[str]:
    """Markdown: each fine-tuned policy against its offline checkpoint on the same seeds."""
    from mpcot_rl.metrics import mcnemar_exact

    outcomes: dict[tuple[str, int], dict[int, dict[int, int]]] = {}
    for r in episodes:
        steps = outcomes.setdefault(_run_key(r), {}).setdefault(int(r["env_steps"]), {})
        steps[int(r["episode_seed"])] = int(r["success_once"])

    def pair(run: dict[int, dict[int, int]], steps: int) -> tuple[list[int], list[int]]:
        seeds = sorted(run[0].keys() & run[steps].keys())
        return [run[0][i] for i in seeds], [run[steps][i] for i in seeds]

    def cells(before: list[int], after: list[int]) -> str:
        t = mcnemar_exact(before, after)
        return (
            f"{sum(before)}/{len(before)} | {sum(after)}/{len(after)} | "
            f"{t['n10']} / {t['n01']} | {t['p_value']:.3g} |"
        )

    runs = {k: v for k, v in sorted(outcomes.items()) if 0 in v and len(v) > 1}
    if not runs:
        return []
    lines = [
        "",
        "## Paired test: each fine-tuned policy against the offline checkpoint",
        "",
        "The same evaluation seeds; only before / only after: the episodes that one of the two",
        "solved and the other did not; exact McNemar p (two-sided). Pooled: a task's runs at",
        "their last step, every (run, seed) pair counted once.",
        "",
        "| task | train seed | env steps | before | after | only before / only after | p |",
        "|---|---|---|---|---|---|---|",
    ]
    for (task, seed), run in runs.items():
        for steps in sorted(run)[1:]:
            lines.append(f"| {task} | {seed} | {steps} | " + cells(*pair(run, steps)))
    lines += [
        "",
        "| task | runs | before | after | only before / only after | p |",
        "|---|---|---|---|---|---|",
    ]
    for task in sorted({t for t, _ in runs}):
        before, after = [], []
        task_runs = [run for (t, _), run in runs.items() if t == task]
        for run in task_runs:
            b, a = pair(run, max(run))
            before, after = before + b, after + a
        lines.append(f"| {task} | {len(task_runs)} | " + cells(before, after))
    return lines


def _pyplot() -> Any:
    """``matplotlib.pyplot`` on the Agg backend, or None where matplotlib (optional) is absent."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    return plt


def _plot_curves(curves: list[dict[str, Any]], path: Path) -> bool:
    """Training success, validation success and path entropy vs env steps, one line per run."""
    plt = _pyplot()
    if plt is None:
        return False
    panels = (
        ("train_success", "training episodes' success"),
        ("val_successes", "validation success"),
        ("path_entropy", "path entropy (nats)"),
    )
    fig, axes = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, (name, label) in zip(axes, panels, strict=True):
        for run in sorted({_run_key(r) for r in curves}):
            pts = []
            for r in curves:
                if _run_key(r) != run or r.get(name) in ("", None):
                    continue
                y = float(r[name])
                if name == "val_successes":
                    y /= max(float(r["val_episodes"] or 1), 1.0)
                pts.append((int(r["env_steps"]), 100 * y if name != "path_entropy" else y))
            if pts:
                label_run = f"{run[0]} seed {run[1]}"
                ax.plot(*zip(*sorted(pts), strict=True), marker=".", label=label_run)
        ax.set_xlabel("env steps of fine-tuning")
        ax.set_ylabel(label + (" (%)" if name != "path_entropy" else ""))
        ax.set_ylim(bottom=0, top=100 if name != "path_entropy" else None)  # full scale
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def write_online_report(
    rows: list[dict[str, Any]],
    out_dir: str | Path,
    *,
    command: str,
    commit: str,
    agreement: list[dict[str, Any]] | None = None,
    curves: list[dict[str, Any]] | None = None,
    episodes: list[dict[str, Any]] | None = None,
) -> Path:
    """Merges ``rows`` into ``out_dir/online_rl.csv`` (keyed on task, train_seed, env_steps) and
    rewrites ``online_rl.md`` and ``online_rl.png`` (success vs env steps per task) from it.

    ``command`` and ``commit`` are recorded for each (task, train seed) in ``rows``, in
    ``online_rl_commands.json`` beside the CSV, and the Markdown lists every run's command.
    ``agreement`` rows (:data:`AGREEMENT_COLUMNS`) are merged into ``online_rl_agreement.csv``
    the same way; ``curves`` (:data:`CURVE_COLUMNS`) replace their runs' rows in
    ``online_rl_curves.csv``, plotted in ``online_rl_curves.png``. ``episodes``
    (:data:`EPISODE_COLUMNS`) replace their policies' rows in ``online_rl_episodes.csv``, from
    which each later policy is compared with the offline checkpoint on the same seeds (exact
    McNemar test, per run and pooled over a task's runs at their last step).
    """
    from mpcot_rl.metrics import wilson_interval

    out_dir = Path(out_dir)
    ordered = _merge_by_step(out_dir / "online_rl.csv", rows, ONLINE_RL_COLUMNS)
    # the command of each (task, train seed), kept beside the CSV: a later run adds its own
    # line instead of taking the earlier rows' credit
    commands_path = out_dir / "online_rl_commands.json"
    commands = json.loads(commands_path.read_text()) if commands_path.exists() else {}
    for task, seed in sorted({_run_key(r) for r in rows}):
        commands[f"{task} seed {seed}"] = {"command": command, "commit": commit}
    atomic_write_text(commands_path, json.dumps(commands, indent=2, sort_keys=True) + "\n")
    lines = [
        "# Online path RL (`mpcot finetune`)",
        "",
        "Evaluation seeds 10000+, the row with env_steps = 0 is the offline checkpoint;",
        "success_once with its Wilson 95 % interval. Each run's command:",
        "",
        *(f"- {name}: `{c['command']}` (commit `{c['commit']}`)" for name, c in commands.items()),
        "",
        "| task | train seed | env steps | (K, M) | success_once |",
        "|---|---|---|---|---|",
    ]
    for r in ordered:
        x, n = int(r["successes_once"]), int(r["episodes"])
        lo, hi = wilson_interval(x, n)
        lines.append(
            f"| {r['task']} | {r['train_seed']} | {r['env_steps']} | ({r['K']}, {r['M']}) | "
            f"{x}/{n} = {100 * x / n:.0f} % [{100 * lo:.0f}, {100 * hi:.0f}] |"
        )
    plt = _pyplot() if ordered else None  # nothing to plot before the first run's rows
    if plt is not None:
        fig, ax = plt.subplots(figsize=(5, 3.2))
        for task, seed in sorted({_run_key(r) for r in ordered}):
            pts = [
                (int(r["env_steps"]), 100 * int(r["successes_once"]) / int(r["episodes"]))
                for r in ordered
                if _run_key(r) == (task, seed)
            ]
            ax.plot(*zip(*pts, strict=True), marker="o", label=f"{task} seed {seed}")
        ax.set_xlabel("env steps of fine-tuning")
        ax.set_ylabel("success_once (%)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out_dir / "online_rl.png", dpi=120)
        plt.close(fig)
        lines += ["", "![success vs env steps](online_rl.png)"]
    agree_path = out_dir / "online_rl_agreement.csv"
    agreed = (
        _merge_by_step(agree_path, agreement, AGREEMENT_COLUMNS)
        if agreement
        else read_rows_csv(agree_path)
    )
    if agreed:
        lines += [
            "",
            "## Does the scorer pick the truly best path? (before and after)",
            "",
            "Closed loop on evaluation seeds, the checkpoint's own aggregated chunk executed; at",
            "every control step each path's chunk is executed from the restored simulator state",
            "and the scorer's top path is compared with the path of best ground-truth progress",
            "(ties count, in the chance level too). env_steps = 0 is the offline checkpoint, the",
            "others the validation-selected best (where it is not the start) and the last policy.",
            "",
            "| task | train seed | env steps | (K, M) | episodes | states | top-1 agreement "
            "| chance | picked / best / mean progress |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for r in agreed:
            lines.append(
                f"| {r['task']} | {r['train_seed']} | {r['env_steps']} | ({r['K']}, {r['M']}) "
                f"| {r['episodes']} | {r['states']} | {float(r['top1_agreement']):.3f} "
                f"| {float(r['chance']):.3f} | {float(r['picked_progress']):.3f} / "
                f"{float(r['best_progress']):.3f} / {float(r['mean_progress']):.3f} |"
            )
    lines += _paired_lines(_merge_episodes(out_dir / "online_rl_episodes.csv", episodes or []))
    curves_path = out_dir / "online_rl_curves.csv"
    kept = read_rows_csv(curves_path)
    if curves:
        runs = {_run_key(r) for r in curves}
        kept = [r for r in kept if _run_key(r) not in runs] + list(curves)
        kept.sort(key=lambda r: (*_run_key(r), int(r["env_steps"])))
        write_rows_csv(curves_path, kept, CURVE_COLUMNS)
    if kept and _plot_curves(kept, out_dir / "online_rl_curves.png"):
        lines += [
            "",
            "## Training curves",
            "",
            "Per collected batch: the success of the training episodes that ended in it (paths",
            "sampled from the scorer), validation success (seeds 5000+) at each evaluation, and",
            "the path distribution's entropy (uniform over M paths: ln M, 1.386 nats at M = 4).",
            "",
            "![training curves](online_rl_curves.png)",
        ]
    md = out_dir / "online_rl.md"
    atomic_write_text(md, "\n".join(lines) + "\n")
    return md


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot finetune``."""
    parser.add_argument(
        "checkpoint", help="an exported MPCoT checkpoint folder (overrides follow it, then --out)"
    )
    parser.add_argument("--out", required=True, help="run folder (resumed if it holds a run)")
    parser.add_argument(
        "overrides",
        nargs="*",
        help="FinetuneConfig fields as key=value, e.g. frames=20000 train=scorer budget=5,4",
    )
    parser.add_argument(
        "--report",
        default=None,
        metavar="DIR",
        help="merge the evaluation rows into DIR/online_rl.{csv,md,png} (e.g. docs/results)",
    )
    parser.add_argument("--no-progress", action="store_true")


def _parse_overrides(items: list[str]) -> FinetuneConfig:
    fields = {f.name: f for f in dataclasses.fields(FinetuneConfig)}
    values: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or key not in fields:
            raise ValueError(f"override {item!r} must be key=value with key in {sorted(fields)}")
        default = fields[key].default
        if key == "budget":
            parts = text.replace("x", ",").split(",")
            values[key] = (int(parts[0]), int(parts[1]))
        elif isinstance(default, bool):
            values[key] = text.lower() in ("1", "true", "yes")
        elif isinstance(default, int):
            values[key] = int(text)
        elif isinstance(default, float):
            values[key] = float(text)
        else:
            values[key] = None if text.lower() in ("null", "none") else text
    return FinetuneConfig(**values)


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot finetune``."""
    try:
        config = _parse_overrides(list(args.overrides))
    except ValueError as err:
        print(f"mpcot finetune: {err}")
        return 2
    try:
        out = finetune(args.checkpoint, args.out, config, show_progress=not args.no_progress)
    except ValueError as err:
        print(f"mpcot finetune: {err}")
        return 2
    if args.report:
        import shlex
        import sys

        from mpcot_rl.study import _git_commit

        cmd = "mpcot " + " ".join(shlex.quote(a) for a in sys.argv[1:])
        md = write_online_report(
            out["rows"],
            args.report,
            command=cmd,
            commit=_git_commit(),
            agreement=out["agreement"],
            curves=out["curves"],
            episodes=out["episodes"],
        )
        print(f"report: {md}")
    for r in out["rows"]:
        print(
            f"{r['task']} seed {r['train_seed']} after {r['env_steps']} env steps at "
            f"({r['K']}, {r['M']}): {r['successes_once']}/{r['episodes']}"
        )
    for r in out["agreement"]:
        print(
            f"scorer vs ground truth after {r['env_steps']} env steps: top-1 agreement "
            f"{r['top1_agreement']:.3f} (chance {r['chance']:.3f}) over {r['states']} states"
        )
    return 0
