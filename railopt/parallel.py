"""Worker processes for the jobs that run one task per run or per batch.

The workers are started by ``spawn`` (a fresh interpreter: no copy of the parent's
threads, locks or open solver handles) and use one BLAS thread each: the workers
already use every core, and more threads would only compete for them.
"""

from __future__ import annotations

import os
import threading
import time
from collections.abc import Iterator
from concurrent.futures import ProcessPoolExecutor
from contextlib import contextmanager
from multiprocessing import get_context

#: Thread-count variables read by the BLAS libraries when a worker starts.
THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def default_workers(n_tasks: int, workers: int | None = None) -> int:
    """Worker processes for ``n_tasks`` tasks: ``workers`` (default: every core), at most
    one per task, at least 1 (1 means: run in this process)."""
    return max(1, min(workers or os.cpu_count() or 1, n_tasks))


#: How often a worker looks whether the process that started it is still there, s.
PARENT_POLL_S = 1.0


def _exit_with_parent(parent_pid: int) -> None:
    """Worker initializer: leave when the parent has gone. A parent stopped by SIGTERM or
    SIGKILL cannot shut its pool down, and its workers would otherwise go on with their
    tasks, one found holding a core and 19 GB an hour after its command was killed."""

    def watch():
        while os.getppid() == parent_pid:
            time.sleep(PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


@contextmanager
def single_threaded_blas() -> Iterator[None]:
    """The BLAS thread variables set to 1 while the block runs (worker processes started
    in it inherit them) and restored afterwards; this process's own BLAS is already
    loaded and keeps its threads."""
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update({k: "1" for k in saved})
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


@contextmanager
def process_pool(n_workers: int) -> Iterator[ProcessPoolExecutor]:
    """A ``spawn`` process pool whose workers use one BLAS thread each (set while the
    pool lives: workers may start on demand)."""
    with (
        single_threaded_blas(),
        ProcessPoolExecutor(
            n_workers,
            mp_context=get_context("spawn"),
            initializer=_exit_with_parent,
            initargs=(os.getpid(),),
        ) as pool,
    ):
        yield pool


__all__ = ["THREAD_VARS", "default_workers", "process_pool", "single_threaded_blas"]
