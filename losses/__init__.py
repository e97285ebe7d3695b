"""TorchRL loss modules for MPCoT (installed as ``mpcot_rl.losses``).

- :class:`PathRewardEstimator`: per-path rewards, returns and advantages (a TensorDict module).
- :class:`PathSelectionLoss`: the advantage-weighted path-selection objective (scorer only).
- :class:`DiversityLoss`: pairwise RBF similarity of the refined paths.
- :class:`MPCoTLoss`: BC + lambda_RL * path selection + lambda_div * diversity around a policy.
"""

from __future__ import annotations

from .diversity import DiversityLoss
from .estimator import DEFAULT_GAMMA, PathRewardEstimator
from .mpcot import MPCoTLoss
from .path_selection import PathSelectionLoss

__all__ = [
    "DEFAULT_GAMMA",
    "DiversityLoss",
    "MPCoTLoss",
    "PathRewardEstimator",
    "PathSelectionLoss",
]
