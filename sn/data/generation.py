"""A process pool with a progress bar, for generating dataset samples in parallel.

Kept free of torch so the spawned generator processes start quickly.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor

import numpy as np
from tqdm import tqdm

log = logging.getLogger(__name__)


PARENT_POLL_S = 1.0


def _exit_with_parent(parent: int) -> None:
    """End this worker once its parent is gone (a kill -9 of the run would otherwise leave it
    orphaned, computing for nobody)."""
    while True:
        time.sleep(PARENT_POLL_S)
        if os.getppid() != parent:
            os._exit(1)


_SHARED = None


def shared():
    """In a GenerationPool worker: the pool's `shared` value (sent to each worker once)."""
    return _SHARED


def _die_with_parent(parent: int) -> None:
    """Ask Linux to kill this worker the moment its parent dies (prctl PR_SET_PDEATHSIG), so that a
    kill -9 of the run leaves no worker computing for nobody; elsewhere the poll thread does it."""
    import ctypes
    import signal

    try:
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: _exit_with_parent alone
        pass
    if os.getppid() != parent:  # died before the request
        os._exit(1)


PR_SET_PDEATHSIG = 1  # <sys/prctl.h>


def _start_worker(parent: int, value) -> None:
    global _SHARED
    _SHARED = value
    _die_with_parent(parent)
    threading.Thread(target=_exit_with_parent, args=(parent,), daemon=True).start()


class GenerationPool:
    """Spawned worker processes (fork is unsafe once torch or OpenMP threads exist), each given
    `shared` once (e.g. the source meshes, read back with `shared()`) rather than with every task;
    each ends by itself when the process that started it dies."""

    def __init__(self, workers: int | None = None, shared=None):
        self.workers = workers or os.cpu_count() or 1
        self._pool = ProcessPoolExecutor(
            self.workers,
            mp_context=multiprocessing.get_context("spawn"),
            initializer=_start_worker,
            initargs=(os.getpid(), shared),
        )

    def __enter__(self) -> "GenerationPool":
        return self

    def __exit__(self, kind, *exc) -> None:
        if kind is not None:
            # An error (a SIGTERM, say): the workers' samples are lost anyway, and Python's exit
            # would wait for the running ones. `_processes` is the executor's own record of them.
            for process in list((self._pool._processes or {}).values()):
                process.kill()
        self._pool.shutdown(wait=kind is None, cancel_futures=True)

    def map(self, function: Callable, tasks: Sequence, desc: str, unit: str = "sample") -> list:
        """[function(t) for t in tasks], in order, with a progress bar (and a line in the log)."""
        chunk = max(1, min(16, len(tasks) // (4 * self.workers)))
        started = time.perf_counter()
        plural = unit + ("es" if unit.endswith(("s", "sh", "ch", "x")) else "s")  # meshes, not meshs
        log.info(f"{desc}: {len(tasks)} {plural} in {self.workers} processes")
        results = list(tqdm(self._pool.map(function, tasks, chunksize=chunk), total=len(tasks), desc=desc, unit=unit))
        log.info(f"{desc}: done in {time.perf_counter() - started:.1f} s")
        return results


def sample_seeds(seed: int, split: str, count: int) -> np.ndarray:
    """Independent per-sample seeds of a split, stable under changes of `count`."""
    root = np.random.SeedSequence(split_entropy(seed, split))
    return np.array([s.generate_state(1, np.uint32)[0] for s in root.spawn(count)], dtype=np.int64)


def split_entropy(seed: int, split: str) -> list[int]:
    """The entropy of a split's random draws: the dataset's seed and the split's name."""
    return [seed, sum(map(ord, split))]
