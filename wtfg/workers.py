"""Process pools for episodes: spawn-started workers that end when their parent does.

A ``ProcessPoolExecutor`` worker waits on its call queue. When the parent is killed by SIGTERM
(no clean shutdown), the worker stays, holding its simulator's memory. Each worker of
:func:`process_pool` watches its parent and exits once the parent is gone.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from concurrent.futures import ProcessPoolExecutor

POLL_S = 1.0
"""How often a worker checks that its parent is alive [s]."""


def exit_with_parent(parent: int) -> None:
    """Start a daemon thread that ends this process once ``parent`` (a pid) is gone, also when it was killed."""
    def watch():
        while os.getppid() == parent:
            time.sleep(POLL_S)
        os._exit(0)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def _start(parent: int, initializer, initargs: tuple) -> None:
    exit_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def process_pool(workers: int, initializer=None, initargs: tuple = ()) -> ProcessPoolExecutor:
    """A spawn-context pool of ``workers`` processes that end with this one.

    ``initializer(*initargs)`` runs in each worker after the watch starts (a module-level function).
    """
    if workers < 1:
        raise ValueError(f"a process pool needs at least 1 worker, got {workers}")
    return ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_start,
                               initargs=(os.getpid(), initializer, tuple(initargs)))
