"""TorchRL loss modules for MPCoT (installed as ``mpcot_rl.losses``).

- :class:`PathRewardEstimator`: per-path rewards, returns and advantages (a TensorDict module);
  its reward is a list of :class:`RewardTerm` ``(name, function, beta)`` entries.
- :class:`PathSelectionLoss`: the advantage-weighted path-selection objective (scorer only).
- :class:`DiversityLoss`: pairwise RBF similarity of the refined paths.
- :class:`MPCoTLoss`: BC + lambda_RL * path selection + lambda_div * diversity around a policy;
  its estimator is passed as ``estimator=`` or built with ``make_value_estimator(...)``.
"""

from __future__ import annotations

from .diversity import DiversityLoss
from .estimator import (
    DEFAULT_GAMMA,
    REWARD_FUNCTIONS,
    PathRewardEstimator,
    RewardFn,
    RewardInputs,
    RewardTerm,
    default_reward_terms,
    register_reward_term,
)
from .mpcot import MPCoTLoss
from .path_selection import PathSelectionLoss

__all__ = [
    "DEFAULT_GAMMA",
    "REWARD_FUNCTIONS",
    "DiversityLoss",
    "MPCoTLoss",
    "PathRewardEstimator",
    "PathSelectionLoss",
    "RewardFn",
    "RewardInputs",
    "RewardTerm",
    "default_reward_terms",
    "register_reward_term",
]
