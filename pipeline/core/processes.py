"""Local worker processes, shared by batch (one recording each), bench (its jobs) and the depth stage
(a recording's frames): the cores this process may use, and a pool of spawned workers that cap their
numeric libraries' threads and exit when their parent is gone."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import threading
import time


def cpu_count() -> int:
    """The cores this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return os.cpu_count() or 1


def worker_pool(workers: int, threads: int) -> concurrent.futures.ProcessPoolExecutor:
    """A pool of `workers` fresh (spawned) processes whose numeric libraries use `threads` threads each, and
    which exit when this process is gone."""
    return concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                  initializer=_init_worker, initargs=(threads, os.getpid()))


WORKER_THREADS = "KOOPGAIT_WORKER_THREADS"
"""Environment variable: a worker's share of the cores (worker_threads)."""


def worker_threads() -> int | None:
    """The threads a worker process's numeric libraries may use; None outside a worker."""
    value = os.environ.get(WORKER_THREADS)
    return int(value) if value else None


def _init_worker(threads: int, parent_pid: int) -> None:
    """Worker start: numeric libraries to `threads` threads, and exit when the process that started it is gone."""
    for name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(name, str(threads))
    os.environ[WORKER_THREADS] = str(threads)

    def watch() -> None:  # an orphaned worker (its parent was killed) stops: a batch redoes its recording on resume
        while os.getppid() == parent_pid:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, name="koopgait-parent-watch", daemon=True).start()
