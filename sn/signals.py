"""SIGTERM before training starts: raised as an exception, so that a run says it was terminated."""

from __future__ import annotations

import contextlib
import signal
import threading

from lightning.pytorch.utilities.exceptions import SIGTERMException


class TerminatedBeforeTraining(SIGTERMException):
    """SIGTERM before training (whose own SIGTERM saves a checkpoint), while the run was prepared and
    its data generated: what was generated is cached, what was not is lost."""


@contextlib.contextmanager
def sigterm_raises(exception: type[BaseException]):
    """SIGTERM raises `exception` in the main thread while the block runs. Lightning handles SIGTERM
    only from the start of training, and before that the default action ends the process without a
    word, a failed.json or a line in run.log."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def raise_it(signum, frame):
        error = exception(f"SIGTERM (signal {signum})")
        error.from_sigterm = True  # whatever wraps it (Hydra's instantiate) passes it on as it is
        raise error

    previous = signal.signal(signal.SIGTERM, raise_it)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)
