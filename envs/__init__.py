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
    POSE_KEYS,
    PRIVILEGED_KEYS,
    AssetsNotInstalledError,
    ChunkedActor,
    ManiSkillEnv,
    TransformedManiSkillEnv,
    check_assets,
    chunked_actor,
    freeze_long_lived_objects,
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
    "POSE_KEYS",
    "PRIVILEGED_KEYS",
    "ActionConvention",
    "AssetsNotInstalledError",
    "ChunkedActor",
    "LiberoEnv",
    "ManiSkillEnv",
    "TaskSpec",
    "TransformedManiSkillEnv",
    "UnknownTaskError",
    "action_convention_of",
    "check_assets",
    "chunked_actor",
    "freeze_long_lived_objects",
    "get_task",
    "is_libero_suite",
    "list_tasks",
    "make_env",
    "missing_assets",
    "parallel_env_kwargs",
    "register_task",
]


def is_libero_suite(name: str) -> bool:
    """Whether a training config's ``task.name`` is a LIBERO suite rather than a ManiSkill task.

    Examples:
        >>> is_libero_suite("libero_object"), is_libero_suite("PickCube")
        (True, False)
    """
    from .libero import SUITES  # no LIBERO import: the module loads LIBERO on first env

    return name in SUITES


def action_convention_of(task: str, control_mode: str | None = None) -> ActionConvention:
    """What an action means for a training config's task: a ManiSkill task in a control mode
    (its registry entry) or a LIBERO suite (7-D OSC_POSE, LIBERO's gripper sign).

    Examples:
        >>> action_convention_of("libero_object").physical_scale()[:3]
        (0.05, 0.05, 0.05)
        >>> action_convention_of("PickCube", "pd_ee_delta_pos").layout
        ('dx', 'dy', 'dz', 'gripper')
    """
    if is_libero_suite(task):
        from .libero import action_convention

        return action_convention()
    return get_task(task).action_convention(control_mode)


def __getattr__(name: str) -> Any:
    # LIBERO is an optional extra: its module loads on first use of LiberoEnv (and needs LIBERO
    # itself only when an env is created).
    if name == "LiberoEnv":
        from .libero import LiberoEnv

        return LiberoEnv
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
