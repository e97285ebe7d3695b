"""``mpcot eval``: success of a checkpoint (or a reference policy) on fixed, reproducible seeds.

Protocol (ManiSkill's own baselines): episodes run for the task's evaluation horizon with no
partial resets and ``reconfiguration_freq=1``; success is not terminal, so both ``success_once``
(the condition held at some step) and ``success_at_end`` (it holds at the last step) are
measured. Checkpoints act with chunked execution (predict ``H``, execute ``H``) through TorchRL's
``MultiStepActorWrapper``.

Seeds. Episode ``i`` of an evaluation starts from seed ``EVAL_SEED_START + i`` (10_000 + i);
``split="validation"`` uses ``VALIDATION_SEED_START + i`` (5_000 + i), for checkpoint selection
during training, and demonstrations use seeds from 0 (:mod:`mpcot_rl.collectors.demos`), so the
three never overlap. A seed is handed to the environment at the reset that starts its episode by
the :class:`EpisodeSeeds` transform, which also writes it into every step (``"episode_seed"``), so
each collected trajectory says which seed produced it, whatever worker ran it and in whatever order
the trajectories arrive. Same seeds give the same results on the CPU simulator.

Scale. Several env processes run through a TorchRL ``MultiSyncCollector`` that yields complete
trajectories (``trajs_per_batch``); across machines TorchRL's ``RayCollector`` does the same
(``backend="ray"``, optional dependency).

Example:
    >>> from mpcot_rl.evaluation import episode_seeds
    >>> episode_seeds(3), episode_seeds(2, split="validation")
    ([10000, 10001, 10002], [5000, 5001])
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import logging
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from mpcot_rl.device import resolve_device
from mpcot_rl.metrics import (
    EpisodeRecord,
    episode_outcomes,
    summarize,
    with_cumulative_rate,
    write_json,
    write_records_csv,
)
from mpcot_rl.policy import CHUNK_SELECTIONS, load_policy  # load_policy: public here too
from mpcot_rl.seeds import (  # the seed protocol, re-exported: public names stay importable here
    EVAL_SEED_START,
    SPLITS,
    VALIDATION_SEED_START,  # noqa: F401
    episode_seeds,
)

logger = logging.getLogger(__name__)

REFERENCE_POLICIES = ("random", "expert")


class EpisodeSeeds(Transform):
    """Starts each episode from the next seed of a fixed list and records it as ``"episode_seed"``.

    Before every reset it hands the next seed to the base environment (``env.set_seed``); after
    the list is used up, episodes start unseeded and are marked with seed ``-1``. The seed is
    copied into every step of the episode, so a trajectory carries the seed that produced it.

    Args:
        seeds: reset seeds, one per episode, in order.

    Examples:
        >>> t = EpisodeSeeds([10_000, 10_001])
        >>> t.remaining
        2
    """

    def __init__(self, seeds: Sequence[int]) -> None:
        super().__init__(in_keys=[], out_keys=["episode_seed"])
        self.seeds = [int(s) for s in seeds]
        self._next = 0
        self._current = -1

    @property
    def remaining(self) -> int:
        """Seeds not used yet."""
        return len(self.seeds) - self._next

    def _reset_env_preprocess(self, tensordict: TensorDictBase | None) -> TensorDictBase | None:
        if self._next < len(self.seeds):
            self._current = self.seeds[self._next]
            self._next += 1
            self.parent.base_env.set_seed(self._current)
        else:
            self._current = -1
        return tensordict

    def _seed_tensor(self, like: TensorDictBase) -> torch.Tensor:
        return torch.full((*like.batch_size, 1), self._current, dtype=torch.int64)

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        tensordict_reset.set("episode_seed", self._seed_tensor(tensordict_reset))
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set("episode_seed", self._seed_tensor(next_tensordict))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        observation_spec["episode_seed"] = Unbounded(
            shape=(*observation_spec.shape, 1), dtype=torch.int64, device=observation_spec.device
        )
        return observation_spec


# --------------------------------------------------------------------------- env and actors
def make_eval_env(
    task: str,
    seeds: Sequence[int],
    *,
    obs_mode: str = "state",
    image_size: int = 128,
    control_mode: str | None = None,
    max_episode_steps: int | None = None,
    state_history: bool = False,
    cameras: Sequence[str] | None = None,
):
    """One evaluation env: :class:`~mpcot_rl.envs.ManiSkillEnv` with seeded episodes.

    Success is not terminal (``success_at_end`` needs whole episodes), scenes are reconfigured at
    every reset as in ManiSkill's evaluation protocol, and ``InitTracker`` marks episode starts
    for the chunked actor. With ``state_history`` TorchRL's ``CatFrames(N=2)`` adds
    ``("observation", "state_history")`` ``[s_{t-1}; s_t]`` for policies that read the change
    since the previous step. In rgb mode only ``cameras`` are rendered (None: all; rendering
    costs per camera). Runs in the calling process (a collector worker), single-threaded.
    """
    from torchrl.envs import Compose, InitTracker

    from mpcot_rl.envs import ManiSkillEnv, TransformedManiSkillEnv

    torch.set_num_threads(1)
    env = ManiSkillEnv(
        task,
        obs_mode=obs_mode,
        image_size=image_size,
        cameras=cameras if obs_mode == "rgb" else None,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        terminate_on_success=False,
        reconfiguration_freq=1,
        privileged=False,
    )
    transforms = [EpisodeSeeds(seeds), InitTracker()]
    if state_history:
        transforms.append(history_transform())
    return TransformedManiSkillEnv(env, Compose(*transforms))


def step_with_action(
    env: Any, tensordict: TensorDictBase, action: torch.Tensor
) -> tuple[TensorDictBase, bool, bool]:
    """One env step of a hand-run episode: ``(next tensordict, success, done)``.

    The returned TensorDict is the next step's input (TorchRL's ``step_mdp``); ``success`` and
    ``done`` are read from the step's ``"next"`` entries. Used by the closed loops that cannot run
    through a collector (the ground-truth diagnostics, the server's fixed-rate control loop).
    """
    from torchrl.envs.utils import step_mdp

    tensordict.set("action", action)
    tensordict = env.step(tensordict)
    success = bool(tensordict["next", "success"].any())
    done = bool(tensordict["next", "done"].any())
    return step_mdp(tensordict), success, done


def history_transform() -> Transform:
    """``CatFrames(N=2)`` writing ``("observation", "state_history")`` = ``[s_{t-1}; s_t]``."""
    from torchrl.envs import CatFrames

    return CatFrames(
        N=2,
        dim=-1,
        in_keys=[("observation", "state")],
        out_keys=[("observation", "state_history")],
    )


def _checkpoint_actor(
    path: str,
    budget,
    aggregation,
    device: str = "cpu",
    instruction: str | None = None,
    replan_interval: int | None = None,
    code_seed: int | None = None,
    code_redraw: bool = False,
    selection: str = "aggregate",
    precision: str = "default",
) -> torch.nn.Module:
    """Built inside each collector worker: the checkpoint under chunked execution."""
    torch.set_num_threads(1)
    policy = _with_precision(
        load_policy(path, budget=budget, aggregation=aggregation, device=device), precision
    )
    if code_seed is not None:
        policy.reasoner.set_code_seed(code_seed)
    if code_redraw:
        policy.reasoner.set_code_redraw(True)
    policy.set_chunk_selection(selection, executed_steps=replan_interval)
    return policy.as_chunked_actor(instruction=instruction, replan_interval=replan_interval)


class ExpertHandover(torch.nn.Module):
    """An acting module that hands an episode over to a scripted expert, once and for good.

    ``actor`` acts until ``takes_over(state)`` first holds in an episode; from that step on
    ``expert(state)`` acts until the episode ends (latched; an ``is_init`` step starts the next
    episode with ``actor`` again). ``actor`` keeps running underneath, so its chunk queue stays
    in step. What the diagnostic scripts pass as ``checkpoint_trajectories(actor_factory=...)``
    to ask how much an expert recovers of a checkpoint's episodes (``dagger_carry.py``'s carry
    expert, ``peg_corrector.py``'s insertion expert).

    Args:
        actor: the checkpoint's chunked actor (:func:`_checkpoint_actor`).
        takes_over: ``state [B, S] -> bool [B, 1]``, when the expert takes the episode.
        expert: ``state [B, S] -> action [B, A]``, the expert's action.

    Example:
        >>> from tensordict import TensorDict
        >>> class Zero(torch.nn.Module):
        ...     def forward(self, td):
        ...         td["action"] = torch.zeros(1, 2)
        ...         return td
        >>> actor = ExpertHandover(Zero(), lambda s: s[:, :1] > 0, lambda s: torch.ones(1, 2))
        >>> def act(x, init=False):
        ...     td = TensorDict({"observation": {"state": torch.tensor([[x]])},
        ...                      "is_init": torch.tensor([[init]])}, batch_size=[1])
        ...     return actor(td)["action"].tolist()
        >>> act(0.0, init=True), act(1.0), act(0.0), act(0.0, init=True)
        ([[0.0, 0.0]], [[1.0, 1.0]], [[1.0, 1.0]], [[0.0, 0.0]])
    """

    def __init__(
        self,
        actor: torch.nn.Module,
        takes_over: Callable[[torch.Tensor], torch.Tensor],
        expert: Callable[[torch.Tensor], torch.Tensor],
    ) -> None:
        super().__init__()
        self.actor, self.takes_over, self.expert = actor, takes_over, expert
        self.latched: torch.Tensor | None = None

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.actor(tensordict)  # the policy's chunk queue runs on regardless
        state = tensordict["observation", "state"]
        now = self.takes_over(state)
        start = tensordict.get("is_init", torch.zeros_like(now)).reshape(now.shape)
        if self.latched is None or self.latched.shape != now.shape:
            self.latched = torch.zeros_like(now)
        self.latched = (self.latched & ~start) | now
        action = tensordict["action"]
        tensordict["action"] = torch.where(self.latched, self.expert(state).to(action), action)
        return tensordict


PRECISIONS = ("default", "int8")
"""What ``mpcot eval --precision`` runs the policy in: ``default`` as loaded (fp32 on the CPU),
``int8`` PyTorch's dynamic int8 quantisation of every ``nn.Linear`` (CPU only; the
``mpcot latency`` variant of the same name, :func:`mpcot_rl.latency.apply_variant`)."""


def _with_precision(policy: Any, precision: str) -> Any:
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {list(PRECISIONS)}, got {precision!r}")
    if precision == "default":
        return policy
    from mpcot_rl.latency import apply_variant

    device = next(policy.parameters()).device
    return apply_variant(policy, precision, device)


def _check_selection(selection: str) -> None:
    if selection not in CHUNK_SELECTIONS:
        raise ValueError(f"selection must be one of {CHUNK_SELECTIONS}, got {selection!r}")


# --------------------------------------------------------------------------- rollouts
def _trajectory_records(batch: TensorDictBase, task: str) -> list[dict[str, Any]]:
    """Per-trajectory outcome of a ``traj_format="cat"`` batch of complete trajectories."""
    traj_ids = batch.get(("collector", "traj_ids")).reshape(-1)
    success = batch.get(("next", "success")).reshape(-1)
    seeds = batch.get("episode_seed").reshape(-1)
    out = []
    for tid in torch.unique_consecutive(traj_ids):
        rows = (traj_ids == tid).nonzero().squeeze(-1)
        out.append(
            {
                "seed": int(seeds[rows[0]]),
                "success_once": bool(success[rows].any()),
                "success_at_end": bool(success[rows[-1]]),
                "steps": int(rows.numel()),
                "first_row": int(rows[0]),
                "rows": rows,
            }
        )
    return out


def rollout_episodes(
    task: str,
    actor_factory: Callable[[], torch.nn.Module],
    seeds: Sequence[int],
    *,
    workers: int = 2,
    obs_mode: str = "state",
    image_size: int = 128,
    control_mode: str | None = None,
    max_episode_steps: int | None = None,
    state_history: bool = False,
    keep: Callable[[int], bool] | None = None,
    show_progress: bool = True,
    backend: str = "process",
    cameras: Sequence[str] | None = None,
) -> tuple[list[EpisodeRecord], dict[int, TensorDictBase]]:
    """Runs one episode per seed with a TorchRL collector and returns their records.

    Args:
        task: registry task name.
        actor_factory: builds the acting module inside each worker (picklable).
        seeds: one reset seed per episode; episode ``i`` uses ``seeds[i]``.
        workers: env processes (``MultiSyncCollector``); 1 runs in this process.
        obs_mode, image_size, control_mode, max_episode_steps: env settings.
        keep: ``seed -> bool``: whose trajectories to return (for videos); default none.
        show_progress: tqdm bar over episodes.
        backend: ``"process"`` (local processes) or ``"ray"`` (TorchRL's ``RayCollector``).
        cameras: the cameras rgb envs render (the policy's; None: all).

    Returns:
        The episode records (sorted by episode) and the kept trajectories by seed.
    """
    from torchrl.collectors import Collector, MultiSyncCollector
    from tqdm.auto import tqdm

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    seeds = [int(s) for s in seeds]
    workers = min(workers, len(seeds))
    episode_of = {s: i for i, s in enumerate(seeds)}
    env_kwargs = dict(
        obs_mode=obs_mode,
        image_size=image_size,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        state_history=state_history,
        cameras=cameras,
    )
    env_fns = [
        functools.partial(make_eval_env, task, seeds[w::workers], **env_kwargs)
        for w in range(workers)
    ]
    from mpcot_rl.envs import get_task

    horizon = int(max_episode_steps or get_task(task).eval_horizon)
    common = dict(
        policy_factory=actor_factory,
        frames_per_batch=horizon * workers,
        total_frames=-1,
        trajs_per_batch=workers,
        traj_format="cat",
    )
    if backend == "ray":
        from torchrl.collectors.distributed import RayCollector

        # One inner Collector per Ray actor, each assembling whole trajectories ("cat").
        # RayCollector's iterators run while collected < total_frames, so -1 ("no limit", as
        # for Collector) would yield nothing: bound it by every seed's episode at full length
        # plus one spare episode per actor.
        collector = RayCollector(
            env_fns,
            num_collectors=workers,
            policy_factory=actor_factory,
            frames_per_batch=horizon,
            total_frames=horizon * (len(seeds) + workers),
            collector_kwargs={"traj_format": "cat", "trajs_per_batch": 1},
        )
    elif workers == 1:
        collector = Collector(env_fns[0], **common)
    else:
        collector = MultiSyncCollector(env_fns, **common)
    records: dict[int, EpisodeRecord] = {}
    kept: dict[int, TensorDictBase] = {}
    bar = tqdm(total=len(seeds), desc=f"eval {task}", disable=not show_progress, leave=False)
    try:
        for batch in collector:
            for traj in _trajectory_records(batch, task):
                seed = traj["seed"]
                if seed not in episode_of or seed in records:
                    continue  # an episode started after the seed list ran out
                records[seed] = EpisodeRecord(
                    task=task,
                    episode=episode_of[seed],
                    seed=seed,
                    success_once=traj["success_once"],
                    success_at_end=traj["success_at_end"],
                    steps=traj["steps"],
                )
                if keep is not None and keep(seed):
                    kept[seed] = batch[traj["rows"]].clone()
                bar.update(1)
                bar.set_postfix(success=f"{sum(r.success_once for r in records.values())}")
            if len(records) == len(seeds):
                break
    finally:
        bar.close()
        collector.shutdown()
    return with_cumulative_rate(list(records.values())), kept


def checkpoint_trajectories(
    path: str | Path,
    budget: tuple[int, int],
    seeds: Sequence[int],
    *,
    task: str | None = None,
    workers: int = 2,
    actor_factory: Callable[[], torch.nn.Module] | None = None,
    keep: Callable[[int], bool] | None = lambda seed: True,
    show_progress: bool = False,
    aggregation: str | None = None,
    selection: str = "aggregate",
) -> tuple[list[EpisodeRecord], dict[int, TensorDictBase]]:
    """Rolls a checkpoint out on ``seeds`` at ``budget`` in the env it was trained for.

    The one place diagnostics get a checkpoint's closed-loop episodes: the task, the control mode
    (e.g. ``pd_joint_pos``) and the observations (history, pixels, cameras) are the checkpoint's
    own, read as :func:`evaluate_checkpoint` reads them, so a diagnostic cannot roll a policy out
    in an env it was not trained for; so is the episode length ``task.json`` records.

    Args:
        path: a policy folder (``policy_best``, ``policy``).
        budget: ``(K, M)`` to decode at.
        seeds: one reset seed per episode.
        task: default: the one the checkpoint's ``task.json`` records.
        workers: env processes.
        actor_factory: builds the acting module in each worker (picklable); default the
            checkpoint at ``budget`` under chunked execution. Diagnostics that change the actor
            (an expert that takes over, a hook on the reasoner) pass their own.
        keep: ``seed -> bool``: whose full trajectories to return; default all of them.
        show_progress: tqdm bar over episodes.
        aggregation: "soft", "hard" or "uniform" for the default actor; None: the checkpoint's.
        selection: the default actor's chunk selection, ``"aggregate"`` or ``"coherent"``
            (:meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`).

    Returns:
        The episode records (sorted by episode) and the kept trajectories by seed.

    Example:
        >>> from mpcot_rl.evaluation import checkpoint_trajectories
        >>> ckpt = "outputs/runs/mpcot/policy"  # any folder ``mpcot train`` wrote
        >>> records, kept = checkpoint_trajectories(ckpt, (5, 4), [1000])  # doctest: +SKIP
        >>> kept[1000]["next", "success"].any()  # doctest: +SKIP
    """
    path = Path(path)
    budget = (int(budget[0]), int(budget[1]))
    _check_selection(selection)
    default_actor = functools.partial(
        _checkpoint_actor, str(path), budget, aggregation, selection=selection
    )
    return _rollout_for_needs(
        task or _checkpoint_task(path),
        actor_factory or default_actor,
        seeds,
        load_policy(path, budget=budget).config.observation_needs(),
        _checkpoint_control_mode(path),
        workers=workers,
        keep=keep,
        show_progress=show_progress,
        max_episode_steps=_checkpoint_record(path, "max_episode_steps"),
    )


def _rollout_for_needs(
    task: str,
    actor_factory: Callable[[], torch.nn.Module],
    seeds: Sequence[int],
    needs: Any,
    control_mode: str | None,
    *,
    workers: int,
    keep: Callable[[int], bool] | None,
    show_progress: bool,
    max_episode_steps: int | None = None,
) -> tuple[list[EpisodeRecord], dict[int, TensorDictBase]]:
    """:func:`rollout_episodes` in the env a policy's ``observation_needs()`` asks for (its
    observation mode, image size, state history and cameras: only those are rendered), the one
    mapping :func:`evaluate_checkpoint` and :func:`checkpoint_trajectories` share."""
    return rollout_episodes(
        task,
        actor_factory,
        seeds,
        workers=workers,
        obs_mode=needs.obs_mode,
        image_size=needs.image_size,
        control_mode=control_mode,
        max_episode_steps=max_episode_steps,
        state_history=needs.state_history,
        keep=keep,
        show_progress=show_progress,
        cameras=needs.cameras or None,
    )


def evaluate_expert(task: str, seeds: Sequence[int], *, show_progress: bool = True) -> list:
    """The scripted expert (ManiSkill's motion planner, converted to the task's control mode).

    A plan that fails, or whose converted actions do not succeed when replayed from the seed,
    counts as a failed episode.
    """
    from tqdm.auto import tqdm

    from mpcot_rl.collectors.expert import ExpertEpisodeMaker
    from mpcot_rl.envs import get_task

    spec = get_task(task)
    maker = ExpertEpisodeMaker(task, control_mode=spec.default_control_mode, obs_mode="state")
    records = []
    try:
        for i, seed in enumerate(tqdm(seeds, desc=f"expert {task}", disable=not show_progress)):
            outcome, _ = maker.make(int(seed))
            records.append(
                EpisodeRecord(task, i, int(seed), outcome.ok, outcome.ok, outcome.num_steps)
            )
    finally:
        maker.close()
    return with_cumulative_rate(records)


def measure_latency(
    policy: torch.nn.Module,
    example: TensorDictBase,
    grid: Sequence[tuple[int, int]],
    *,
    warmup: int = 20,
    iters: int = 100,
) -> dict[tuple[int, int], float]:
    """Policy-query latency (ms, mean) per budget, with the paper's protocol (batch 1, warm-ups,
    synchronised timing, bf16 on GPU); budgets are timed round-robin so their ratios hold on a
    shared machine. See :func:`mpcot_rl.latency.benchmark_policy`."""
    from mpcot_rl.latency import benchmark_policy

    device = next(policy.parameters()).device
    rows = benchmark_policy(policy, example, grid, device=device, warmup=warmup, iters=iters)
    return {(r.depth, r.width): r.policy.mean_ms for r in rows}


@torch.no_grad()
def batch_path_statistics(
    policy: torch.nn.Module,
    batch: TensorDictBase,
    grid: Sequence[tuple[int, int]],
    *,
    estimator: Callable[[TensorDictBase], TensorDictBase],
    code_seeds: Sequence[int | None] = (None,),
    sensitivity_sigma: float = 0.0,
) -> dict[tuple[int, int], dict[str, float]]:
    """Path diagnostics of a policy on a batch of demonstration sequences, per budget.

    The one implementation behind :func:`path_statistics` and
    :func:`mpcot_rl.path_diagnostics.demo_path_statistics`. For each budget and inference code
    seed (``None``: the policy's current codes; (0, 1) is measured once) the policy decodes every
    branch in evaluation mode, ``estimator`` scores the branches against the batch's *expert*
    chunk, and the figures are averaged over states and code seeds.

    With ``sensitivity_sigma > 0`` each budget also gets ``"input_sensitivity"``: the L1
    (normalised action units) between the aggregate decoded from the states and from the same
    states plus Gaussian noise of ``sensitivity_sigma`` times each state dimension's spread over
    the batch (the state and, where present, the state history; one noise draw, the same for
    every budget). It asks how much a budget's chunk moves when the state moves a little, as it
    does when closed-loop execution drifts from the demonstrations.

    Returns:
        ``{(K, M): {"path_spread", "refinement_similarity", "branch_action_l1",
        "aggregate_l1", "path_consistency", "path_consistency_chance"}}``: see
        :mod:`mpcot_rl.path_diagnostics` for what each one means.
    """
    from mpcot_rl import functional as F

    expert_n = policy.normalizer.normalize(batch["vla_action", "chunk"])
    valid = ~batch["action_is_pad"].bool()
    noisy = _perturbed_states(batch, sensitivity_sigma) if sensitivity_sigma > 0 else None
    was_training = policy.training
    policy.eval()
    out: dict[tuple[int, int], dict[str, float]] = {}
    try:
        with policy.decoding_paths(True):
            for k, m in grid:
                acc: dict[str, list[float]] = {}
                for code_seed in code_seeds if (k, m) != (0, 1) else code_seeds[:1]:
                    codes = (
                        contextlib.nullcontext()
                        if code_seed is None
                        else policy.reasoner.code_seed_context(code_seed)
                    )
                    with policy.budget(k, m), codes:
                        td = policy(batch.copy())
                        moved = None if noisy is None else policy(noisy.copy())
                    z, context, logits = td["paths", "z"], td["context"], td["paths", "logits"]
                    chunks_n = policy.normalizer.normalize(td["paths", "chunk"])  # (..., M, H, A)
                    agg_n = policy.normalizer.normalize(td["vla_action", "chunk"])
                    per_step = (agg_n - expert_n).abs().mean(-1) * valid
                    err = per_step.sum() / valid.sum().clamp_min(1)
                    est = batch.copy()  # the expert chunk, not the policy's prediction
                    est.set(("paths", "chunk"), td["paths", "chunk"])
                    estimator(est)
                    returns = est["paths", "return"]
                    best = returns >= returns.amax(-1, keepdim=True)
                    values = {
                        "path_spread": F.path_spread(z).mean(),
                        "refinement_similarity": F.refinement_similarity(z, context).mean(),
                        "branch_action_l1": F.branch_action_spread(chunks_n).mean(),
                        "aggregate_l1": err,
                        "path_consistency": F.path_consistency(logits, returns).mean(),
                        "path_consistency_chance": best.float().mean(-1).mean(),
                    }
                    if moved is not None:
                        moved_n = policy.normalizer.normalize(moved["vla_action", "chunk"])
                        shift = (moved_n - agg_n).abs().mean(-1) * valid
                        values["input_sensitivity"] = shift.sum() / valid.sum().clamp_min(1)
                    for name, value in values.items():
                        acc.setdefault(name, []).append(float(value))
                out[(k, m)] = {name: sum(v) / len(v) for name, v in acc.items()}
    finally:
        policy.train(was_training)
    return out


def _perturbed_states(batch: TensorDictBase, sigma: float, seed: int = 0) -> TensorDictBase:
    """``batch`` with ``sigma`` x (per-dimension spread over the batch) Gaussian state noise."""
    gen = torch.Generator().manual_seed(seed)
    out = batch.copy()
    for key in (("observation", "state"), ("observation", "state_history")):
        x = batch.get(key, None)
        if x is None:
            continue
        spread = x.reshape(-1, x.shape[-1]).std(0)  # (S,)
        noise = torch.randn(x.shape, generator=gen, dtype=x.dtype)
        out.set(key, x + sigma * spread * noise)
    return out


def path_statistics(
    policy: torch.nn.Module,
    demos: str | Path,
    grid: Sequence[tuple[int, int]],
    *,
    sequences: int = 256,
    seed: int = 0,
    episodes: Sequence[int] | None = None,
    sensitivity_sigma: float = 0.0,
) -> dict[tuple[int, int], dict[str, float]]:
    """Path consistency, similarity, spread and branch action spread per budget on demo states.

    The fallback for policy folders that are not part of a training run (``mpcot sweep`` uses
    :func:`mpcot_rl.path_diagnostics.demo_path_statistics`, with the run's own training rewards
    and several code seeds, when it can). Consistency: the fraction of states where the scorer's
    preferred path has the highest return under action and endpoint consistency against the
    expert chunk (no progress evaluator, so no simulator is needed), beside its chance level.
    Similarity: the mean pairwise cosine of what the paths add to the context (``z_m - c``; the
    cosine of the path states themselves reads ~1 whatever the paths do). Spread: mean pairwise
    distance over the aggregate's norm. Branch action spread: mean pairwise L1 between the
    branches' decoded chunks; aggregate L1: the decoded aggregate against the expert (normalised
    action units, both). The same states and the deployed codes for every budget; ``episodes``
    restricts the states to those episodes of the set (e.g. ones held out of training);
    ``sensitivity_sigma > 0`` adds ``"input_sensitivity"`` (see :func:`batch_path_statistics`).
    """
    from mpcot_rl.collectors.storage import load_demos
    from mpcot_rl.data import DemoSequences
    from mpcot_rl.losses import PathRewardEstimator

    storage, meta = load_demos(demos)
    with torch.random.fork_rng(devices=[]):  # the caller's RNG stream is left as it was
        torch.manual_seed(seed)
        batch = DemoSequences(
            storage,
            seq_len=1,
            stride=1,
            horizon=policy.config.horizon,
            batch_size=sequences,
            instruction=meta.get("instruction"),
            episodes=episodes,
        ).sample()
    stats = batch_path_statistics(
        policy,
        batch,
        grid,
        estimator=PathRewardEstimator(beta_prog=0.0),
        sensitivity_sigma=sensitivity_sigma,
    )
    extra = ("input_sensitivity",) if sensitivity_sigma > 0 else ()
    return {
        km: {
            **{name: v[name] for name in extra},
            "path_consistency": v["path_consistency"],
            "path_consistency_chance": v["path_consistency_chance"],
            "path_similarity": v["refinement_similarity"],
            "path_spread": v["path_spread"],
            "branch_action_l1": v["branch_action_l1"],
            "aggregate_l1": v["aggregate_l1"],
        }
        for km, v in stats.items()
    }


def _example_observation(
    task: str, obs_mode: str, image_size: int, state_history: bool = False
) -> TensorDictBase:
    """The first evaluation observation (batch 1), a copy of it built once per process."""
    return _first_observation(task, obs_mode, image_size, state_history).clone()


@functools.lru_cache(maxsize=8)
def _first_observation(
    task: str, obs_mode: str, image_size: int, state_history: bool
) -> TensorDictBase:
    # Building the env costs about a second; a study times every cell on this same observation.
    env = make_eval_env(
        task,
        [EVAL_SEED_START],
        obs_mode=obs_mode,
        image_size=image_size,
        state_history=state_history,
    )
    try:
        return env.reset().unsqueeze(0)  # batch 1, as in the latency protocol
    finally:
        env.close()


def checkpoint_latency(
    path: str | Path,
    budget: tuple[int, int],
    *,
    task: str | None = None,
    aggregation: str | None = None,
) -> float:
    """Policy-query latency (ms, batch 1) of a saved policy at one budget, as
    :func:`evaluate_checkpoint` measures it, without running episodes.

    Args:
        path: folder written by ``MPCoTPolicy.save_pretrained``.
        budget: ``(K, M)``.
        task: registry task name; default: the one the checkpoint records.
        aggregation: "soft", "hard" or "uniform"; default: the checkpoint's.
    """
    path = Path(path)
    policy = load_policy(path, budget=budget, aggregation=aggregation)
    return _policy_latency(policy, task or _checkpoint_task(path), budget)


def _policy_latency(policy: Any, task: str, budget: tuple[int, int]) -> float:
    """Latency (ms, batch 1) of a loaded policy at ``budget`` on the task's first observation."""
    needs = policy.config.observation_needs()
    example = _example_observation(task, needs.obs_mode, needs.image_size, needs.state_history)
    key = (int(budget[0]), int(budget[1]))
    return measure_latency(policy, example, [key])[key]


def evaluate_checkpoint(
    path: str | Path,
    *,
    task: str | None = None,
    episodes: int = 100,
    workers: int = 2,
    budget: tuple[int, int] | None = None,
    aggregation: str | None = None,
    split: str = "evaluation",
    out_dir: str | Path | None = None,
    videos: Sequence[int] = (),
    latency: bool = True,
    show_progress: bool = True,
    control_mode: str | None = None,
    device: str = "cpu",
    instruction: str | None = None,
    replan_interval: int | None = None,
    code_seed: int | None = None,
    code_redraw: bool = False,
    max_episode_steps: int | None = None,
    selection: str = "aggregate",
    precision: str = "default",
) -> dict[str, Any]:
    """Evaluates a saved policy and returns (and optionally writes) the summary.

    Args:
        path: folder written by ``MPCoTPolicy.save_pretrained``.
        task: registry task name; default: the one recorded in the checkpoint folder's
            ``task.json`` (written by ``mpcot train``).
        control_mode: the env's control mode; default: the one ``task.json`` records (the
            training data's), else the task's registered default.
        episodes: number of episodes (seeds ``split``'s start + 0..episodes-1).
        workers: env processes.
        budget: ``(K, M)``; default: the checkpoint's inference budget.
        aggregation: "soft", "hard" or "uniform"; default: the checkpoint's.
        split: ``"evaluation"`` (seeds from 10_000) or ``"validation"`` (from 5_000).
        out_dir: if given, ``episodes.csv`` and ``summary.json`` are written there (and videos).
        videos: episode indices whose front/wrist camera videos are saved (rgb checkpoints).
        latency: also time the policy query (batch 1, the latency protocol).
        show_progress: progress bar.
        device: where the policy runs (``cpu``, ``cuda``, ``cuda:N``, ``auto``); the envs stay on
            the CPU and each query's inputs are moved (:func:`mpcot_rl.device.on_device`).
        instruction: query the policy with this instruction instead of the task's (the
            language ablation of a multi-task policy); recorded in the summary.
        replan_interval: query the policy again after this many executed steps of each chunk
            (receding horizon, 1 <= r <= H); default None: execute the whole chunk of H.
        code_seed: draw the inference code bank from this seed instead of the checkpoint's (7):
            other, equally valid path codes (recorded in the summary).
        code_redraw: draw fresh path codes at every query (every chunk) instead of the bank's
            fixed ones (``LatentReasoner.set_code_redraw``; each worker's draws are seeded with
            the code seed, so outcomes depend on the worker count).
        max_episode_steps: episode length; default: the one ``task.json`` records
            (``task.max_episode_steps`` in training), else the task's evaluation horizon.
        selection: ``"aggregate"`` (decode the aggregate latent) or ``"coherent"`` (emit the
            path whose chunk continues the one just executed;
            :meth:`mpcot_rl.MPCoTPolicy.set_chunk_selection`); recorded in the summary.
        precision: ``"default"`` (as loaded) or ``"int8"`` (dynamic int8 quantisation of every
            ``nn.Linear``, CPU only; :data:`PRECISIONS`), for the closed loop and the latency;
            recorded in the summary.

    Returns:
        The summary: success rates with 95 % Wilson intervals, mean steps, latency, budget.
    """
    if code_seed is not None and (isinstance(code_seed, bool) or not isinstance(code_seed, int)):
        raise ValueError(f"code_seed must be an integer or None, got {code_seed!r}")
    _check_selection(selection)
    path = Path(path)
    device = str(resolve_device(device))
    policy = _with_precision(
        load_policy(path, budget=budget, aggregation=aggregation, device=device), precision
    )
    task = task or _checkpoint_task(path)
    needs = policy.config.observation_needs()
    obs_mode, image_size = needs.obs_mode, needs.image_size
    _check_trained_task(
        path,
        policy.config.state_dim,
        task,
        obs_mode,
        image_size,
        state_pad=policy.config.state_pad,
    )
    from mpcot_rl.envs import get_task
    from mpcot_rl.envs.tasks import CONTROL_CONVENTIONS

    spec = get_task(task)
    control_mode = control_mode or _checkpoint_control_mode(path) or spec.default_control_mode
    max_episode_steps = max_episode_steps or _checkpoint_record(path, "max_episode_steps")
    if max_episode_steps is not None and (
        isinstance(max_episode_steps, bool) or int(max_episode_steps) < 1
    ):
        raise ValueError(f"max_episode_steps must be a positive integer, got {max_episode_steps!r}")
    convention = CONTROL_CONVENTIONS.get(control_mode)
    if (
        convention is not None
        and len(convention.layout) * spec.num_arms != policy.config.action_dim
    ):
        raise ValueError(
            f"the checkpoint at {path} acts in {policy.config.action_dim}-D, but control mode "
            f"{convention.control_mode!r} takes {len(convention.layout) * spec.num_arms}-D actions"
            f" on {spec.name} ({', '.join(convention.layout)} per arm); evaluate it in the mode "
            "it was trained in"
        )

    horizon = int(policy.config.horizon)
    if replan_interval is not None and not 1 <= int(replan_interval) <= horizon:
        raise ValueError(
            f"replan_interval must be between 1 and the chunk length {horizon}, "
            f"got {replan_interval!r}"
        )
    seeds = episode_seeds(episodes, split=split)
    k, m = policy.reasoner.depth, policy.reasoner.width
    agg = policy.reasoner.aggregation
    video_seeds = {seeds[i] for i in videos if 0 <= i < len(seeds)}
    t0 = time.perf_counter()
    records, kept = _rollout_for_needs(
        task,
        functools.partial(
            _checkpoint_actor,
            str(path),
            (k, m),
            agg,
            device,
            instruction,
            replan_interval,
            code_seed,
            bool(code_redraw),
            selection,
            precision,
        ),
        seeds,
        needs,
        control_mode,
        workers=workers,
        keep=(lambda s: s in video_seeds) if video_seeds else None,
        show_progress=show_progress,
        max_episode_steps=max_episode_steps,
    )
    summary = summarize(records)
    summary.update(
        **episode_outcomes(records),
        task=task,
        split=split,
        checkpoint=str(path),
        K=k,
        M=m,
        aggregation=agg,
        control_mode=control_mode,
        device=device,
        instruction=instruction,
        replan_interval=replan_interval,
        code_seed=policy.reasoner.code_seed if code_seed is None else int(code_seed),
        code_redraw=bool(code_redraw),
        selection=selection,
        precision=precision,
        max_episode_steps=int(max_episode_steps or spec.eval_horizon),
        wall_seconds=time.perf_counter() - t0,
    )
    if latency:  # as it acts: coherent selection decodes every path
        policy.set_chunk_selection(selection, executed_steps=replan_interval)
        summary["latency_ms"] = _policy_latency(policy, task, (k, m))
    if out_dir is not None:
        write_outputs(out_dir, records, summary)
        for seed, traj in kept.items():
            save_video(traj, Path(out_dir) / f"episode_{seed}.mp4")
    return summary


def evaluate_server(
    url: str,
    *,
    task: str | None = None,
    episodes: int = 100,
    workers: int = 2,
    budget: Sequence[int] | None = None,
    split: str = "evaluation",
    keep: Callable[[int], bool] | None = None,
    show_progress: bool = True,
    selection: str | None = None,
) -> tuple[dict[str, Any], dict[int, TensorDictBase]]:
    """The closed-loop evaluation of :func:`mpcot_rl.evaluation.evaluate_checkpoint`, through a
    running server: same envs, seeds and chunked execution, the policy queried over HTTP.

    Args:
        url: the server (``mpcot serve``).
        task: registry task (default: the one the server reports).
        episodes: episodes (seeds of ``split``).
        workers: env processes, each with its own client.
        budget: ``(K, M)`` sent with every request (default: the server's).
        split: ``"evaluation"`` (10_000+) or ``"validation"`` (5_000+).
        keep: seeds whose trajectories are returned.
        show_progress: progress bar.
        selection: ``"aggregate"`` or ``"coherent"`` for every request (default: the
            server's); coherent requests send the chunk just executed.

    Returns:
        ``(summary, kept trajectories)``; the summary has the same fields as the in-process one.

    Raises:
        ValueError: when the server reports no task and none is given.
    """
    from mpcot_rl.client import PolicyClient, remote_chunked_actor

    if selection is not None:
        _check_selection(selection)
    with PolicyClient(url) as client:
        meta = client.metadata()
    task = task or meta.get("task")
    if not task:
        raise ValueError(f"the server at {url} serves a policy with no task recorded: pass task=")
    seeds = episode_seeds(episodes, split=split)
    t0 = time.perf_counter()
    records, kept = rollout_episodes(
        task,
        functools.partial(remote_chunked_actor, url, budget, selection),
        seeds,
        workers=workers,
        obs_mode=meta.get("obs_mode") or "state",
        image_size=int((meta["observation"].get("image") or {}).get("shape", [3, 128])[-1]),
        state_history=bool(meta.get("state_history")),
        control_mode=meta.get("control_mode"),  # the checkpoint's, as the server reports it
        keep=keep,
        show_progress=show_progress,
    )
    summary = summarize(records)
    summary.update(
        **episode_outcomes(records),
        task=task,
        split=split,
        server=url,
        checkpoint=meta.get("checkpoint"),
        K=int(budget[0]) if budget is not None else meta["budget"]["default"][0],
        M=int(budget[1]) if budget is not None else meta["budget"]["default"][1],
        aggregation=meta.get("aggregation"),
        selection=selection or (meta.get("selection") or {}).get("default", "aggregate"),
        wall_seconds=time.perf_counter() - t0,
    )
    return summary, kept


def _checkpoint_task(path: Path) -> str:
    meta = path / "task.json"
    if not meta.is_file():
        raise ValueError(f"no task given and {meta} does not exist; pass --task")
    from mpcot_rl.policy import read_checkpoint_json

    return read_checkpoint_json(meta)["task"]


def _checkpoint_record(path: Path, key: str) -> Any:
    """What ``task.json`` records under ``key`` (None: no ``task.json`` or no such key)."""
    meta = path / "task.json"
    if not meta.is_file():
        return None
    from mpcot_rl.policy import read_checkpoint_json

    return read_checkpoint_json(meta).get(key)


def _checkpoint_control_mode(path: Path) -> str | None:
    """The control mode ``task.json`` records (None: not recorded, the task's default)."""
    return _checkpoint_record(path, "control_mode")


def _check_trained_task(
    path: Path,
    state_dim: int,
    task: str,
    obs_mode: str,
    image_size: int,
    *,
    state_pad: bool = False,
) -> None:
    """Refuse a task whose state width is not the one the checkpoint was trained on.

    Only runs when ``task.json`` records a training task other than ``task`` (a multi-task
    checkpoint's ``tasks`` count as its own); a task with the same state width (e.g. the same
    features), or a narrower one for a ``state_pad`` policy, is evaluated, with a warning. A
    ``state_pad`` checkpoint's own task must give the state width its demo set had (``tasks``
    entries record it): padding would otherwise hide a set whose state the env does not give.

    Raises:
        ValueError: the widths differ (the message names both tasks and both widths).
    """
    from mpcot_rl.envs.tasks import UnknownTaskError, get_task
    from mpcot_rl.policy import read_checkpoint_json

    meta = path / "task.json"
    record = read_checkpoint_json(meta) if meta.is_file() else {}
    trained = record.get("task")
    if trained is None:
        return
    entries = [t for t in record.get("tasks", []) if t.get("task")]
    # the recorded sets first: the trained task is one of them, with its width
    own = [*((t["task"], t) for t in entries), (trained, None)]
    for name, entry in own:
        try:
            same = get_task(name).name == get_task(task).name  # "PickCube" is "PickCube-v1"
        except UnknownTaskError:
            same = name == task
        if not same:
            continue
        want = (entry or {}).get("state_dim")
        if state_pad and want:  # a padded state hides a set whose state the env does not give
            got = _env_state_width(task, obs_mode, image_size)
            if got != want:
                raise ValueError(
                    f"checkpoint {path} was trained on {name}'s demo set {entry.get('path')} "
                    f"with a {want}-entry state, but a {task} {obs_mode} env gives {got} "
                    "entries: the set's state is not what the env observes (re-render or "
                    "re-record the set)"
                )
        return
    got = _env_state_width(task, obs_mode, image_size)
    if state_dim and (got > state_dim if state_pad else got != state_dim):
        raise ValueError(
            f"checkpoint {path} was trained on {trained} (state dim {state_dim}); {task} gives "
            f"state dim {got}: evaluate it with --task {trained}"
        )
    logger.warning(
        "checkpoint %s was trained on %s, not %s: evaluating it anyway (state dim %d fits)",
        path,
        trained,
        task,
        got,
    )


def _env_state_width(task: str, obs_mode: str, image_size: int) -> int:
    """Width of the ``("observation", "state")`` a ``task`` env gives (0: none)."""
    example = _example_observation(task, obs_mode, image_size)
    key = ("observation", "state")
    return example.get(key).shape[-1] if key in example.keys(include_nested=True) else 0


def write_outputs(out_dir: str | Path, records: Sequence[EpisodeRecord], summary: dict) -> None:
    """Writes ``episodes.csv`` (one row per episode) and ``summary.json``."""
    out_dir = Path(out_dir)
    write_records_csv(out_dir / "episodes.csv", records)
    write_json(out_dir / "summary.json", summary)


def save_video(trajectory: TensorDictBase, path: Path, *, fps: int = 20) -> Path | None:
    """Writes the front (and wrist) camera frames of a trajectory side by side as an MP4."""
    import imageio.v2 as imageio

    keys = trajectory.keys(include_nested=True)
    cams = [k for k in (("observation", "image"), ("observation", "wrist_image")) if k in keys]
    if not cams:
        logger.warning("no camera images in the trajectory (state policy): no video for %s", path)
        return None
    frames = torch.cat([trajectory.get(k) for k in cams], dim=-1)  # (T, 3, H, W * cams)
    frames = frames.permute(0, 2, 3, 1).contiguous().numpy()
    path.parent.mkdir(parents=True, exist_ok=True)
    imageio.mimsave(path, list(frames), fps=fps)
    return path


# --------------------------------------------------------------------------- CLI
def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``mpcot eval``."""
    parser.add_argument(
        "policy",
        nargs="?",
        default=None,
        help="checkpoint folder (save_pretrained), or 'expert' / 'random' for reference "
        "(omit with --server)",
    )
    parser.add_argument("--task", default=None, help="task name (default: the checkpoint's)")
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--workers", type=int, default=2, help="env processes")
    parser.add_argument("--budget", default=None, help="K,M (default: the checkpoint's)")
    parser.add_argument("--aggregation", choices=["soft", "hard", "uniform"], default=None)
    parser.add_argument("--split", choices=sorted(SPLITS), default="evaluation")
    parser.add_argument(
        "--control-mode",
        default=None,
        help="env control mode (default: the one the checkpoint was trained in, from task.json)",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        help="where the policy runs: cpu, cuda, cuda:N or auto (the simulator stays on the CPU)",
    )
    parser.add_argument(
        "--instruction",
        default=None,
        help="query the policy with this instruction instead of the task's (language ablation)",
    )
    parser.add_argument(
        "--replan-interval",
        type=int,
        default=None,
        metavar="R",
        help="query the policy again after R executed steps of each chunk (receding horizon, "
        "1 <= R <= H; default: execute the whole chunk)",
    )
    parser.add_argument(
        "--code-seed",
        type=int,
        default=None,
        metavar="S",
        help="draw the inference path codes from seed S instead of the checkpoint's (7)",
    )
    parser.add_argument(
        "--code-redraw",
        action="store_true",
        help="fresh path codes at every chunk instead of one fixed set for the whole episode",
    )
    parser.add_argument(
        "--max-episode-steps",
        type=int,
        default=None,
        help="episode length (default: the checkpoint's task.json, else the task's horizon)",
    )
    parser.add_argument(
        "--selection",
        choices=list(CHUNK_SELECTIONS),
        default="aggregate",
        help="aggregate: decode the aggregate latent; coherent: emit the path whose chunk "
        "continues the one just executed (the scorer's top path at an episode's start)",
    )
    parser.add_argument(
        "--precision",
        choices=list(PRECISIONS),
        default="default",
        help="default: the policy as loaded; int8: dynamic int8 quantisation of every "
        "nn.Linear (CPU only), in the closed loop and the latency",
    )
    parser.add_argument("--out", default=None, help="folder for episodes.csv and summary.json")
    parser.add_argument(
        "--videos", default="", help="comma-separated episode indices to save as videos (rgb)"
    )
    parser.add_argument("--no-latency", action="store_true")
    parser.add_argument("--no-progress", action="store_true")
    parser.add_argument(
        "--server",
        default=None,
        metavar="URL",
        help="evaluate the policy served by a running `mpcot serve` at URL",
    )
    parser.add_argument(
        "--suite",
        default=None,
        help="run the standard LIBERO protocol on this suite (libero_spatial, libero_object, "
        "libero_goal, libero_10, libero_90) instead of ManiSkill seeds; needs --out",
    )
    parser.add_argument(
        "--tasks", default=None, help="with --suite: task indices such as '0,3-5' (default all)"
    )
    parser.add_argument(
        "--trials",
        type=int,
        default=None,
        help="with --suite: episodes per task from the fixed initial states (default 50)",
    )


def run(args: argparse.Namespace) -> int:
    """Runs ``mpcot eval`` and prints the summary."""
    budget = None
    if args.budget:
        from mpcot_rl.reasoning import parse_grid

        budget = parse_grid(args.budget)[0]
    videos = [int(v) for v in args.videos.split(",") if v.strip()]
    if args.policy is None and not getattr(args, "server", None):
        raise ValueError("give a checkpoint folder, 'expert' or 'random', or --server URL")
    if getattr(args, "suite", None):
        from mpcot_rl.libero_eval import evaluate_libero, format_libero_summary

        if args.policy is None or not args.out:
            raise ValueError("--suite needs a checkpoint folder (or 'random') and --out DIR")
        summary = evaluate_libero(
            args.policy,
            args.suite,
            tasks=args.tasks,
            trials=args.trials,
            budget=budget,
            aggregation=args.aggregation,
            workers=args.workers,
            out_dir=args.out,
            device=getattr(args, "device", "cpu"),
            instruction=getattr(args, "instruction", None),
        )
        print(format_libero_summary(summary))
        return 0
    if getattr(args, "server", None):
        summary, _ = evaluate_server(
            args.server,
            task=args.task,
            episodes=args.episodes,
            workers=args.workers,
            budget=budget,
            split=args.split,
            show_progress=not args.no_progress,
            selection=getattr(args, "selection", None),
        )
        if args.out:
            write_json(Path(args.out) / "summary.json", summary)
        print(format_summary(summary))
        return 0
    if args.policy in REFERENCE_POLICIES:
        if args.task is None:
            raise ValueError(f"--task is required for the {args.policy!r} reference policy")
        summary = evaluate_reference(
            args.policy,
            args.task,
            episodes=args.episodes,
            workers=args.workers,
            split=args.split,
            out_dir=args.out,
            show_progress=not args.no_progress,
        )
    else:
        summary = evaluate_checkpoint(
            args.policy,
            task=args.task,
            episodes=args.episodes,
            workers=args.workers,
            budget=budget,
            aggregation=args.aggregation,
            split=args.split,
            out_dir=args.out,
            videos=videos,
            latency=not args.no_latency,
            show_progress=not args.no_progress,
            control_mode=getattr(args, "control_mode", None),
            device=getattr(args, "device", "cpu"),
            instruction=getattr(args, "instruction", None),
            replan_interval=getattr(args, "replan_interval", None),
            code_seed=getattr(args, "code_seed", None),
            code_redraw=getattr(args, "code_redraw", False),
            max_episode_steps=getattr(args, "max_episode_steps", None),
            selection=getattr(args, "selection", "aggregate"),
            precision=getattr(args, "precision", "default"),
        )
    print(format_summary(summary))
    return 0


def evaluate_reference(
    name: str,
    task: str,
    *,
    episodes: int = 100,
    workers: int = 2,
    split: str = "evaluation",
    out_dir: str | Path | None = None,
    show_progress: bool = True,
) -> dict[str, Any]:
    """Evaluates the ``"random"`` or ``"expert"`` reference policy on the same seeds."""
    if name not in REFERENCE_POLICIES:
        raise ValueError(f"unknown reference policy {name!r}; choose from {REFERENCE_POLICIES}")
    seeds = episode_seeds(episodes, split=split)
    if name == "expert":
        records = evaluate_expert(task, seeds, show_progress=show_progress)
    else:
        records, _ = rollout_episodes(
            task,
            functools.partial(_random_actor, task),
            seeds,
            workers=workers,
            show_progress=show_progress,
        )
    summary = summarize(records)
    summary.update(task=task, split=split, checkpoint=name)
    if out_dir is not None:
        write_outputs(out_dir, records, summary)
    return summary


def _random_actor(task: str) -> Callable:
    """TorchRL's ``RandomPolicy`` over the task's action spec (uniform in the bounds)."""
    from torchrl.envs.utils import RandomPolicy

    from mpcot_rl.envs import ManiSkillEnv

    torch.manual_seed(0)  # reproducible reference rows for a fixed number of workers
    with contextlib.closing(ManiSkillEnv(task, privileged=False)) as env:
        return RandomPolicy(env.action_spec.clone())


def format_summary(s: dict[str, Any]) -> str:
    """A few human-readable lines."""
    lo, hi = s["success_once_ci"]
    lo2, hi2 = s["success_at_end_ci"]
    lines = [
        f"{s.get('task')}  {s.get('checkpoint')}  split={s.get('split')}  episodes={s['episodes']}",
        f"  success_once   {100 * s['success_once']:5.1f}%  [95% CI {100 * lo:.1f}, "
        f"{100 * hi:.1f}]",
        f"  success_at_end {100 * s['success_at_end']:5.1f}%  [95% CI {100 * lo2:.1f}, "
        f"{100 * hi2:.1f}]",
        f"  mean episode length {s['mean_steps']:.1f} steps",
    ]
    if "K" in s:
        lines.append(f"  budget (K, M) = ({s['K']}, {s['M']}), aggregation {s['aggregation']}")
        if s.get("selection", "aggregate") != "aggregate":
            lines.append(f"  chunk selection {s['selection']}")
        if s.get("precision", "default") != "default":
            lines.append(f"  precision {s['precision']}")
    if "latency_ms" in s:
        lines.append(f"  policy-query latency {s['latency_ms']:.2f} ms (batch 1)")
    return "\n".join(lines)
