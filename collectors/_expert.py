"""Deprecated alias of :mod:`mpcot_rl.collectors.expert` (the scripted expert is public now)."""

from mpcot_rl.collectors.expert import *  # noqa: F403
from mpcot_rl.collectors.expert import __all__  # noqa: F401
