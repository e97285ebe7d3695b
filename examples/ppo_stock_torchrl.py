"""PPO from stock TorchRL parts on mpcot-rl's ``ManiSkillEnv``.

What this shows: the project's ManiSkill3 environment (``mpcot_rl.envs.ManiSkillEnv``) is a plain
TorchRL ``EnvBase``, so a PPO agent put together only from documented TorchRL components trains
on it unchanged. Nothing here comes from mpcot-rl except the environment itself:

- environment: ``TransformedEnv`` with ``StepCounter`` (episode length) and ``RewardSum``
  (episode return), after ``check_env_specs``;
- policy: ``ProbabilisticActor`` over an MLP whose output is split by ``NormalParamExtractor``
  into the ``loc``/``scale`` of a ``TanhNormal`` bounded by the env's ``action_spec``;
- critic: ``ValueOperator``;
- data: ``torchrl.collectors.Collector`` (TorchRL 0.15's single-process collector), ``GAE``
  advantages, and a ``ReplayBuffer`` on ``LazyTensorStorage`` with
  ``SamplerWithoutReplacement`` for the PPO minibatches;
- objective: ``ClipPPOLoss``.

The layout follows TorchRL's "Reinforcement Learning (PPO) with TorchRL" tutorial (collect a
batch, recompute advantages each epoch, iterate over minibatches without replacement, clip
gradients). Policy and value networks are small (64 hidden units by default) and everything
runs on one CPU thread: 20,000 PickCube frames take about 1.5-2 minutes on one core (about
200 frames/s including the PPO updates, measured on a 2-core CPU machine). It is a smoke test
of the integration, not a tuned baseline: do not expect PickCube to be solved in this budget.

Run it from the repository root with the project's virtual environment::

    python examples/ppo_stock_torchrl.py --task PickCube --frames 20000 --out ppo_pickcube.csv

``--out`` writes one CSV row per collected batch (frames so far, mean step reward, mean return
of the episodes that ended in the batch, StepCounter's maximum, loss terms).
"""

from __future__ import annotations

import argparse
import csv
import math
import time
from pathlib import Path
from typing import Any

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SamplerWithoutReplacement
from torchrl.envs import Compose, ExcludeTransform, RewardSum, StepCounter, TransformedEnv
from torchrl.envs.utils import check_env_specs
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from mpcot_rl.envs import ManiSkillEnv

STATE_KEY = ("observation", "state")

# the per-batch scalars written to the CSV (the returned rows also hold per-episode lists)
CSV_FIELDS = (
    "batch",
    "frames",
    "reward_mean",
    "episode_reward",
    "episodes",
    "step_count_max",
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "seconds",
)


def make_env(
    task: str,
    *,
    reward_mode: str = "dense",
    max_episode_steps: int | None = None,
) -> TransformedEnv:
    """``ManiSkillEnv`` in state mode, wrapped in stock TorchRL transforms.

    ``StepCounter`` has no ``max_steps`` of its own: the episode horizon (truncation) stays the
    env's, so the logged step counts check that the env truncates where it says it does.
    The language instruction (a string, identical at every step) is dropped: a state PPO does
    not read it and it would only be stacked and stored with every frame (stock TorchRL handles
    it without this, it is only dead weight). All of the env's floats are already float32, so
    no ``DoubleToFloat`` is needed.
    """
    base = ManiSkillEnv(
        task,
        obs_mode="state",
        reward_mode=reward_mode,
        max_episode_steps=max_episode_steps,
        privileged=False,
    )
    return TransformedEnv(
        base,
        Compose(
            ExcludeTransform("language_instruction"),
            StepCounter(),
            RewardSum(),
        ),
    )


def make_actor_critic(env: TransformedEnv, hidden: int = 64) -> tuple[ProbabilisticActor, Any]:
    """A ``TanhNormal`` ``ProbabilisticActor`` and a ``ValueOperator`` sized from the specs."""
    obs_dim = env.observation_spec[STATE_KEY].shape[-1]
    action_spec = env.action_spec
    action_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        MLP(
            in_features=obs_dim,
            out_features=2 * action_dim,
            num_cells=[hidden, hidden],
            activation_class=nn.Tanh,
        ),
        NormalParamExtractor(),
    )
    policy_module = TensorDictModule(actor_net, in_keys=[STATE_KEY], out_keys=["loc", "scale"])
    actor = ProbabilisticActor(
        module=policy_module,
        spec=action_spec,
        in_keys=["loc", "scale"],
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=True,
    )
    critic = ValueOperator(
        MLP(
            in_features=obs_dim,
            out_features=1,
            num_cells=[hidden, hidden],
            activation_class=nn.Tanh,
        ),
        in_keys=[STATE_KEY],
    )
    return actor, critic


def _episode_stats(data) -> tuple[list[float], list[int], list[bool]]:
    """Return, length and truncation flag of each episode that ended in a collected batch."""
    nxt = data["next"]
    done = nxt["done"].squeeze(-1)
    returns = nxt["episode_reward"].squeeze(-1)[done].tolist()
    lengths = nxt["step_count"].squeeze(-1)[done].tolist()
    truncated = nxt["truncated"].squeeze(-1)[done].tolist()
    return returns, lengths, truncated


def train_ppo(
    task: str,
    frames: int,
    frames_per_batch: int,
    seed: int = 0,
    *,
    reward_mode: str = "dense",
    max_episode_steps: int | None = None,
    hidden: int = 64,
    num_epochs: int = 4,
    minibatch_size: int = 250,
    lr: float = 3e-4,
    gamma: float = 0.99,
    lmbda: float = 0.95,
    clip_epsilon: float = 0.2,
    entropy_coeff: float = 1e-4,
    max_grad_norm: float = 1.0,
    modules: dict[str, Any] | None = None,
    verbose: bool = False,
) -> list[dict]:
    """Train PPO on ``task`` for ``frames`` env steps; one log row per collected batch.

    Args:
        task: a registered task name (``"PickCube"``).
        frames: total env steps to collect (a positive multiple of ``frames_per_batch``).
        frames_per_batch: env steps per collected batch (one PPO update phase each).
        seed: seeds torch and the env.
        reward_mode: ManiSkill reward mode passed to ``ManiSkillEnv``.
        max_episode_steps: episode horizon (``None``: the task's evaluation horizon).
        hidden: width of the two hidden layers of the policy and value MLPs.
        num_epochs: passes over each batch.
        minibatch_size: PPO minibatch size (sampled without replacement).
        lr, gamma, lmbda, clip_epsilon, entropy_coeff, max_grad_norm: PPO hyperparameters.
        modules: if a dict is given, it receives ``actor``, ``critic``, ``actor_init`` (copies
            of the actor's initial ``named_parameters()``) and ``max_episode_steps`` (the env's
            horizon), for inspection.
        verbose: print one line per batch.

    Returns:
        One dict per batch: ``batch``, ``frames`` (cumulative), ``batch_frames``,
        ``reward_mean``, ``episode_reward`` (mean ``RewardSum`` return of the episodes that
        ended in the batch; NaN if none did), ``episodes``, ``step_count_max``, the mean
        ``loss_objective``/``loss_critic``/``loss_entropy`` over the batch's updates,
        ``seconds``, and per-episode lists ``episode_returns``, ``episode_lengths`` (the
        ``StepCounter`` value at ``done``) and ``episode_truncated``.

    Raises:
        ValueError: if ``frames`` is not a positive multiple of ``frames_per_batch`` or the
            minibatch size does not divide the batch.
    """
    if frames_per_batch < 1 or frames < 1 or frames % frames_per_batch:
        raise ValueError(
            f"frames ({frames}) must be a positive multiple of frames_per_batch "
            f"({frames_per_batch})"
        )
    if minibatch_size < 1 or frames_per_batch % minibatch_size:
        raise ValueError(
            f"minibatch_size ({minibatch_size}) must divide frames_per_batch ({frames_per_batch})"
        )
    torch.manual_seed(seed)
    env = make_env(task, reward_mode=reward_mode, max_episode_steps=max_episode_steps)
    collector = None
    try:
        check_env_specs(env, seed=seed)
        env.set_seed(seed)  # applied at the collector's first reset
        actor, critic = make_actor_critic(env, hidden)
        if modules is not None:
            modules.update(
                actor=actor,
                critic=critic,
                actor_init={k: p.detach().clone() for k, p in actor.named_parameters()},
                max_episode_steps=env.base_env.max_episode_steps,
            )

        collector = Collector(
            env,
            actor,
            frames_per_batch=frames_per_batch,
            total_frames=frames,
            split_trajs=False,
            device="cpu",
            # an MLP policy has no recurrent state: no InitTracker/primer to add (TorchRL 0.15
            # warns about a missing InitTracker for any policy unless this is set)
            auto_register_policy_transforms=False,
        )
        buffer = ReplayBuffer(
            storage=LazyTensorStorage(max_size=frames_per_batch),
            sampler=SamplerWithoutReplacement(),
            batch_size=minibatch_size,
        )
        advantage = GAE(gamma=gamma, lmbda=lmbda, value_network=critic, average_gae=True)
        loss_module = ClipPPOLoss(
            actor_network=actor,
            critic_network=critic,
            clip_epsilon=clip_epsilon,
            entropy_bonus=True,
            entropy_coeff=entropy_coeff,
            critic_coeff=1.0,
            loss_critic_type="smooth_l1",
        )
        optim = torch.optim.Adam(loss_module.parameters(), lr=lr)
        updates_per_batch = num_epochs * (frames_per_batch // minibatch_size)
        sched = torch.optim.lr_scheduler.CosineAnnealingLR(
            optim, T_max=max(1, (frames // frames_per_batch) * updates_per_batch), eta_min=0.0
        )

        rows: list[dict] = []
        total = 0
        start = time.perf_counter()
        for i, data in enumerate(collector):
            total += data.numel()
            sums = {"loss_objective": 0.0, "loss_critic": 0.0, "loss_entropy": 0.0}
            for _ in range(num_epochs):
                # advantages depend on the critic, which changes every epoch
                with torch.no_grad():
                    advantage(data)
                buffer.empty()
                buffer.extend(data.reshape(-1))
                for _ in range(frames_per_batch // minibatch_size):
                    sample = buffer.sample()
                    losses = loss_module(sample)
                    loss = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
                    loss.backward()
                    nn.utils.clip_grad_norm_(loss_module.parameters(), max_grad_norm)
                    optim.step()
                    optim.zero_grad()
                    sched.step()
                    for key in sums:
                        sums[key] += losses[key].detach().item()
            collector.update_policy_weights_()

            returns, lengths, truncated = _episode_stats(data)
            row = {
                "batch": i,
                "frames": total,
                "batch_frames": data.numel(),
                "reward_mean": data["next", "reward"].mean().item(),
                "episode_reward": sum(returns) / len(returns) if returns else math.nan,
                "episodes": len(returns),
                "step_count_max": int(data["next", "step_count"].max().item()),
                **{k: v / updates_per_batch for k, v in sums.items()},
                "seconds": time.perf_counter() - start,
                "episode_returns": returns,
                "episode_lengths": [int(n) for n in lengths],
                "episode_truncated": [bool(t) for t in truncated],
            }
            rows.append(row)
            if verbose:
                print(
                    f"batch {i:3d} frames {total:6d} reward {row['reward_mean']:.4f} "
                    f"return {row['episode_reward']:.3f} ({row['episodes']} ep) "
                    f"steps<= {row['step_count_max']} loss_pi {row['loss_objective']:.4f} "
                    f"loss_v {row['loss_critic']:.4f} {row['seconds']:.1f}s",
                    flush=True,
                )
        return rows
    finally:
        if collector is not None:
            collector.shutdown()
        if not env.is_closed:
            env.close()


def write_csv(rows: list[dict], path: str | Path) -> None:
    """Write the per-batch scalars of ``rows`` (``CSV_FIELDS``) to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--task", default="PickCube")
    parser.add_argument("--frames", type=int, default=20_000)
    parser.add_argument("--frames-per-batch", type=int, default=1000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--reward-mode", default="dense")
    parser.add_argument("--hidden", type=int, default=64)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--minibatch-size", type=int, default=250)
    parser.add_argument("--lr", type=float, default=3e-4)
    parser.add_argument("--out", type=Path, default=None, help="CSV file, one row per batch")
    args = parser.parse_args(argv)

    torch.set_num_threads(1)
    rows = train_ppo(
        args.task,
        args.frames,
        args.frames_per_batch,
        args.seed,
        reward_mode=args.reward_mode,
        hidden=args.hidden,
        num_epochs=args.epochs,
        minibatch_size=args.minibatch_size,
        lr=args.lr,
        verbose=True,
    )
    if args.out is not None:
        write_csv(rows, args.out)
        print(f"wrote {len(rows)} rows to {args.out}")


if __name__ == "__main__":
    main()
