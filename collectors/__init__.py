"""Data collection: expert demonstrations (ManiSkill motion planning, scripted LIBERO) and storage.

The storage side (:mod:`mpcot_rl.collectors.storage`) and the LeRobot converter
(:mod:`mpcot_rl.collectors.lerobot`) need no simulator; the generation side
(:mod:`mpcot_rl.collectors.demos`) imports ManiSkill only when it runs.

Examples:
    >>> from mpcot_rl.collectors import DEMO_SEED_START, EVAL_SEED_START
    >>> DEMO_SEED_START, EVAL_SEED_START
    (0, 10000)
"""

from __future__ import annotations

from mpcot_rl.collectors.demos import (
    DEMO_SEED_START,
    EVAL_SEED_START,
    DemoConfig,
    NoMotionPlannerError,
    generate_demos,
    resolve_demo_task,
)
from mpcot_rl.collectors.lerobot import convert_lerobot, lerobot_camera_map
from mpcot_rl.collectors.libero_expert import generate_libero_demos
from mpcot_rl.collectors.render import RenderMismatchError, render_demos
from mpcot_rl.collectors.storage import (
    DemoFormatError,
    load_demos,
    make_demo_replay_buffer,
    read_metadata,
    write_demo_set,
)

__all__ = [
    "DEMO_SEED_START",
    "EVAL_SEED_START",
    "DemoConfig",
    "DemoFormatError",
    "NoMotionPlannerError",
    "RenderMismatchError",
    "convert_lerobot",
    "generate_demos",
    "generate_libero_demos",
    "lerobot_camera_map",
    "load_demos",
    "make_demo_replay_buffer",
    "read_metadata",
    "render_demos",
    "resolve_demo_task",
    "write_demo_set",
]
