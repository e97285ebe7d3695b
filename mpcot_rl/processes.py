"""Worker processes that do not outlive their parent (demo generation, demo rendering).

Example:
    >>> from mpcot_rl.processes import exit_with_parent
    >>> exit_with_parent()  # in the main process: nothing to watch, returns at once
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import signal
import sys
import threading
import time

__all__ = ["exit_with_parent"]

logger = logging.getLogger(__name__)

_PR_SET_PDEATHSIG = 1  # <linux/prctl.h>


def exit_with_parent() -> None:
    """Make this worker process die with the process that started it, even after a SIGKILL.

    On Linux the kernel sends the worker SIGKILL when its parent dies (``PR_SET_PDEATHSIG``);
    everywhere, a daemon thread also polls ``os.getppid()`` once a second. Episodes are written
    atomically, so a killed worker leaves only a ``.tmp`` folder that the next run removes.
    """
    parent = multiprocessing.parent_process()
    if parent is None:  # not a multiprocessing child: nothing to die with
        return
    parent_pid = parent.pid
    if sys.platform.startswith("linux"):
        try:
            if ctypes.CDLL(None).prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL)) != 0:
                logger.debug("prctl(PR_SET_PDEATHSIG) failed; polling the parent instead")
        except (OSError, AttributeError) as err:
            logger.debug("no prctl (%s); polling the parent instead", err)
    if os.getppid() != parent_pid:  # the parent died before prctl: no signal will come
        os._exit(1)
    threading.Thread(
        target=_watch_parent, args=(parent_pid,), name="mpcot-parent-watch", daemon=True
    ).start()


def _watch_parent(parent_pid: int, interval: float = 1.0) -> None:
    """Exit the process as soon as it is re-parented (its parent died)."""
    while os.getppid() == parent_pid:
        time.sleep(interval)
    os._exit(1)
