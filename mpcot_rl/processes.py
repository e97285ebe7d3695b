"""Worker processes for demo generation and demo rendering: one pool, one set of rules.

:func:`run_worker_pool` feeds jobs to spawned worker processes and survives a worker that dies
(a simulator segfault); SIGTERM stops the workers at once and raises :class:`Terminated`; Ctrl-C
lets the jobs in flight finish. :func:`exit_with_parent` makes a worker die with its parent even
after a SIGKILL.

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
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

__all__ = ["Terminated", "exit_status", "exit_with_parent", "run_worker_pool"]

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


class Terminated(KeyboardInterrupt):
    """SIGTERM reached the main process: the workers are stopped at once, finished jobs kept.

    A ``KeyboardInterrupt`` so that it unwinds like Ctrl-C, but the jobs in flight are not
    waited for (a service manager sends SIGKILL soon after SIGTERM).
    """


def exit_status(err: KeyboardInterrupt) -> int:
    """The shell's exit status for an interrupted command: 143 on SIGTERM, 130 on Ctrl-C.

    Example:
        >>> exit_status(Terminated("received signal 15")), exit_status(KeyboardInterrupt())
        (143, 130)
    """
    return 143 if isinstance(err, Terminated) else 130


def run_worker_pool(
    worker: Callable[[Any], dict[str, Any]],
    next_job: Callable[[int], Any | None],
    account: Callable[[dict[str, Any]], None],
    *,
    workers: int,
    initializer: Callable[..., None],
    initargs: tuple[Any, ...] = (),
    on_crash: Callable[[Any], dict[str, Any] | None] | None = None,
    max_restarts: int = 3,
) -> None:
    """Run jobs on ``workers`` spawned processes until ``next_job`` has no more and none is left.

    Args:
        worker: the job function, run in a worker (a module-level function: it is pickled by
            name); returns a result dict.
        next_job: called with the number of jobs in flight whenever a worker is free; returns
            the next job, or None to submit nothing now (the pool ends once nothing is in
            flight either).
        account: called in the main process with each result, in completion order.
        workers: processes (>= 1).
        initializer: run once in each worker with ``initargs`` (builds the worker's env).
        on_crash: when a worker dies, every job in flight is lost (the pool cannot tell which
            one killed it); for each, ``on_crash(job)`` returns the result to account for it,
            or None to run the job again in the fresh pool. Default: run them again.
        max_restarts: fresh pools allowed after crashes before giving up (RuntimeError).

    Raises:
        Terminated: SIGTERM arrived (the workers were terminated first).
        RuntimeError: workers died more than ``max_restarts`` times.
    """
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")

    def make_pool() -> ProcessPoolExecutor:
        return ProcessPoolExecutor(
            max_workers=workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=initializer,
            initargs=initargs,
        )

    previous_sigterm = _raise_on_sigterm()
    pool = make_pool()
    restarts = 0
    job_of: dict[Future[dict[str, Any]], Any] = {}
    pending: set[Future[dict[str, Any]]] = set()
    retry: list[Any] = []
    try:
        while True:
            while len(pending) < workers:
                job = retry.pop(0) if retry else next_job(len(pending))
                if job is None:
                    break
                try:
                    fut = pool.submit(worker, job)
                except BrokenProcessPool:
                    # a worker died after the last wait returned: this job never ran; it goes
                    # first into the fresh pool, and the crash is handled below, where the
                    # jobs in flight come back broken
                    retry.insert(0, job)
                    break
                job_of[fut] = job
                pending.add(fut)
            if not pending:
                if not retry:
                    return
                pool.shutdown(wait=False, cancel_futures=True)  # broken, nothing in flight
                pool = make_pool()
                continue
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            lost = []
            for fut in done:
                try:
                    account(fut.result())
                except BrokenProcessPool:
                    lost.append(job_of[fut])
            if not lost:
                continue
            lost += [job_of[f] for f in pending]
            pending = set()
            restarts += 1
            logger.warning("a worker process died; jobs in flight: %s", lost)
            for job in lost:
                record = on_crash(job) if on_crash is not None else None
                if record is None:
                    retry.append(job)
                else:
                    account(record)
            pool.shutdown(wait=False, cancel_futures=True)
            if restarts > max_restarts:
                raise RuntimeError(f"worker processes died {restarts} times; giving up")
            pool = make_pool()
    except Terminated:
        _terminate_workers(pool)
        raise
    finally:
        for fut in pending:
            fut.cancel()
        pool.shutdown(wait=True, cancel_futures=True)
        if previous_sigterm is not None:
            signal.signal(signal.SIGTERM, previous_sigterm)


def _raise_on_sigterm() -> Any:
    """Turn SIGTERM into :class:`Terminated` in the main thread.

    Returns:
        The previous handler; None off the main thread, where Python cannot set handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        return None

    def handler(signum: int, frame: Any) -> None:
        raise Terminated(f"received signal {signum}")

    return signal.signal(signal.SIGTERM, handler)


def _terminate_workers(pool: ProcessPoolExecutor) -> None:
    """SIGTERM every worker of ``pool`` now, without waiting for the tasks they run."""
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    for process in list((pool._processes or {}).values()):  # private, but there since 3.2
        process.terminate()
