"""mpcot-rl: test-time scalable vision-language-action policies with multi-path latent reasoning.

The public model classes are importable from the top-level package; they load lazily so that
``import mpcot_rl.envs`` (or the command line) does not pay for modules it does not use.

Example:
    >>> import mpcot_rl
    >>> mpcot_rl.__version__
    '0.1.0'
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mpcot_rl._version import __version__

# public name -> submodule that defines it
_LAZY: dict[str, str] = {
    "LatentReasoner": "mpcot_rl.reasoning",
    "AdaptiveBudget": "mpcot_rl.reasoning",
    "AdaptiveBudgetPolicy": "mpcot_rl.policy",
    "L1ActionHead": "mpcot_rl.heads",
    "FlowActionHead": "mpcot_rl.heads",
    "StateBackbone": "mpcot_rl.backbones",
    "VisionLanguageBackbone": "mpcot_rl.backbones",
    "VLMBackbone": "mpcot_rl.backbones",
    "InstructionEncoder": "mpcot_rl.backbones",
    "MPCoTPolicy": "mpcot_rl.policy",
    "PolicyConfig": "mpcot_rl.policy",
    "ActionNormalizer": "mpcot_rl.policy",
}

__all__ = [
    "ActionNormalizer",
    "AdaptiveBudget",
    "AdaptiveBudgetPolicy",
    "FlowActionHead",
    "InstructionEncoder",
    "L1ActionHead",
    "LatentReasoner",
    "MPCoTPolicy",
    "PolicyConfig",
    "StateBackbone",
    "VLMBackbone",
    "VisionLanguageBackbone",
    "__version__",
]

if TYPE_CHECKING:  # pragma: no cover
    from mpcot_rl.backbones import (
        InstructionEncoder,
        StateBackbone,
        VisionLanguageBackbone,
        VLMBackbone,
    )
    from mpcot_rl.heads import FlowActionHead, L1ActionHead
    from mpcot_rl.policy import (
        ActionNormalizer,
        AdaptiveBudgetPolicy,
        MPCoTPolicy,
        PolicyConfig,
    )
    from mpcot_rl.reasoning import AdaptiveBudget, LatentReasoner


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module 'mpcot_rl' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
