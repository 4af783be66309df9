"""What sn silences of third-party libraries, and the warnings it gives once per process."""

from __future__ import annotations

import functools
import logging
import warnings

from sn.hardware import cpu_name_and_bf16_flags, slow_bf16_warning

log = logging.getLogger(__name__)


def _not_the_litlogger_tip(record: logging.LogRecord) -> bool:
    return not record.getMessage().startswith("💡 Tip: For seamless cloud logging")


@functools.cache  # once per process
def quiet_lightning() -> None:
    """Silence two messages of Lightning's that every run printed and that ask nothing of a user, each
    by its message and source: its pytree helper's FutureWarning about torch's LeafSpec, and its
    advertisement for litlogger."""
    warnings.filterwarnings(
        "ignore",
        message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
        category=FutureWarning,
        module=r"lightning\.pytorch\.utilities\._pytree",
    )
    logging.getLogger("lightning.pytorch.utilities.rank_zero").addFilter(_not_the_litlogger_tip)


@functools.cache  # once per process: a sweep's runs share it
def warn_of_slow_bf16(precision: str, device_type: str) -> None:
    message = slow_bf16_warning(precision, device_type, cpu_name_and_bf16_flags())
    if message:
        log.warning(message)
