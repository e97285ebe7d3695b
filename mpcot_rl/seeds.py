"""The seed protocol: which seeds demonstrations, validation, evaluation and collection use.

Every episode starts from one integer reset seed. The ranges are disjoint, so no evaluation
episode was ever seen in training and nothing is chosen on the seeds that are reported:

- demonstrations: ``DEMO_SEED_START`` (0) upwards, one seed per attempted episode;
- validation (checkpoint and hyper-parameter choice): ``VALIDATION_SEED_START + i`` (5_000 + i);
- evaluation (reported figures only): ``EVAL_SEED_START + i`` (10_000 + i);
- closed-loop collection (e.g. fitting the path scorer to the ground truth):
  ``COLLECT_SEED_START + i`` (20_000 + i).

Example:
    >>> from mpcot_rl.seeds import episode_seeds
    >>> episode_seeds(3), episode_seeds(2, split="validation")
    ([10000, 10001, 10002], [5000, 5001])
"""

from __future__ import annotations

__all__ = [
    "COLLECT_SEED_START",
    "DEMO_SEED_START",
    "EVAL_SEED_START",
    "SPLITS",
    "VALIDATION_SEED_START",
    "episode_seeds",
]

DEMO_SEED_START = 0
"""First seed of demonstration episodes."""

VALIDATION_SEED_START = 5_000
"""First seed of validation episodes (all choices are made on these)."""

EVAL_SEED_START = 10_000
"""First seed of evaluation episodes (reported figures only); demonstrations never reach it."""

COLLECT_SEED_START = 20_000
"""First seed of closed-loop collection episodes (training data gathered in the simulator)."""

SPLITS = {"evaluation": EVAL_SEED_START, "validation": VALIDATION_SEED_START}
"""Named seed ranges of :func:`episode_seeds`."""


def episode_seeds(episodes: int, *, split: str = "evaluation") -> list[int]:
    """The reset seeds of ``episodes`` episodes of a split (``evaluation`` or ``validation``).

    Raises:
        ValueError: for an unknown split or ``episodes < 1``.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown seed split {split!r}; choose from {sorted(SPLITS)}")
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    return [SPLITS[split] + i for i in range(episodes)]
