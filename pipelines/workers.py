"""Local worker processes that die with the command that started them.

dask's ``processes`` scheduler runs tasks in a ``ProcessPoolExecutor``; when its parent is killed with
``kill -9`` nothing shuts the pool down, and its workers (each holding a model or a map) would live on.
:func:`process_pool` builds the pool with :func:`die_with_parent` as the worker initializer:

- on Linux, ``prctl(PR_SET_PDEATHSIG, SIGKILL)``: the kernel kills the worker the moment its parent goes;
- everywhere, a daemon thread that polls the parent pid once per second and exits the worker when the
  parent has gone (re-parented workers get another parent pid).
"""

from __future__ import annotations

import os
import signal
import threading
import time

PR_SET_PDEATHSIG = 1
WATCH_SECONDS = 1.0


def _watch(parent: int) -> None:
    while True:
        time.sleep(WATCH_SECONDS)
        if os.getppid() != parent:
            os._exit(1)


def die_with_parent(parent: int | None = None) -> None:
    """Make this process end when ``parent`` (default: its current parent) ends."""
    parent = os.getppid() if parent is None else parent
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the watchdog below still works
        pass
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)
    threading.Thread(target=_watch, args=(parent,), daemon=True, name="lidpm-parent-watch").start()


def process_pool(workers: int | None):
    """A spawn-context process pool whose workers die with this process (see the module docstring)."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    n = workers or os.cpu_count() or 1
    return ProcessPoolExecutor(n, mp_context=multiprocessing.get_context("spawn"), initializer=die_with_parent,
                               initargs=(os.getpid(),))
