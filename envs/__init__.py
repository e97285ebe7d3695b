"""ManiSkill3 tasks as TorchRL environments, with the task registry and chunked execution.

Installed as ``mpcot_rl.envs`` (the repository folder is ``envs/``). Importing this package is
cheap: ManiSkill and SAPIEN load when the first environment is created.

Examples:
    >>> from mpcot_rl.envs import get_task
    >>> get_task("StackCube").instruction
    'pick up the red cube and stack it on top of the green cube'
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from .maniskill import (
    AssetsNotInstalledError,
    ChunkedActor,
    ManiSkillEnv,
    check_assets,
    chunked_actor,
    make_env,
    missing_assets,
    parallel_env_kwargs,
)
from .tasks import (
    CONTROL_CONVENTIONS,
    ActionConvention,
    TaskSpec,
    UnknownTaskError,
    get_task,
    list_tasks,
    register_task,
)

if TYPE_CHECKING:
    from .libero import LiberoEnv

__all__ = [
    "CONTROL_CONVENTIONS",
    "ActionConvention",
    "AssetsNotInstalledError",
    "ChunkedActor",
    "LiberoEnv",
    "ManiSkillEnv",
    "TaskSpec",
    "UnknownTaskError",
    "check_assets",
    "chunked_actor",
    "get_task",
    "list_tasks",
    "make_env",
    "missing_assets",
    "parallel_env_kwargs",
    "register_task",
]


def __getattr__(name: str) -> Any:
    # LIBERO is an optional extra: its module loads on first use of LiberoEnv (and needs LIBERO
    # itself only when an env is created).
    if name == "LiberoEnv":
        from .libero import LiberoEnv

        return LiberoEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
