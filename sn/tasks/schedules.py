"""Learning-rate schedules, built by Hydra as `_partial_` callables of the optimiser."""

from __future__ import annotations

from functools import partial

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR, ReduceLROnPlateau

from sn.errors import ConfigError
from sn.tasks.curves import VALIDATION_MEDIAN


def _halving_factor(step: int, constant_steps: int, every: int, factor: float) -> float:
    if step < constant_steps:
        return 1.0
    return factor ** ((step - constant_steps) // every + 1)


def step_halving(
    optimizer: Optimizer,
    total_steps: int,
    constant_steps: int = 60_000,
    every: int = 10_000,
    factor: float = 0.5,
    reference_steps: int = 110_000,
) -> LambdaLR:
    """The paper's schedule (Sec. 6.2): constant for 60k of 110k steps, then multiplied
    by `factor` at 60k and every 10k steps after.

    `constant_steps` and `every` are given for a run of `reference_steps` and scaled to
    `total_steps` (the trainer's max_steps), so shorter presets keep the schedule's
    shape; at the paper's 110k steps they apply as written.
    """
    if min(total_steps, reference_steps) <= 0 or constant_steps < 0 or every <= 0 or not 0 < factor <= 1:
        raise ConfigError(
            "schedule needs total_steps (trainer.max_steps) > 0, reference_steps > 0, constant_steps "
            ">= 0, every > 0 and 0 < factor <= 1; got "
            f"{total_steps}, {reference_steps}, {constant_steps}, {every}, {factor}"
        )
    scale = total_steps / reference_steps
    return LambdaLR(
        optimizer,
        partial(
            _halving_factor,
            constant_steps=round(constant_steps * scale),
            every=max(1, round(every * scale)),
            factor=factor,
        ),
    )


def constant(optimizer: Optimizer) -> LambdaLR:
    return LambdaLR(optimizer, lambda step: 1.0)


# What a plateau schedule watches: the validation median per sample.
PLATEAU_MONITOR = VALIDATION_MEDIAN


def plateau(
    optimizer: Optimizer, factor: float = 0.5, patience: int = 2, threshold: float = 0.01, min_lr: float = 0.0
) -> ReduceLROnPlateau:
    """Torch's ReduceLROnPlateau on PLATEAU_MONITOR: the rate times `factor` after `patience`
    validations in a row that did not lower the best median by a fraction `threshold`. The task
    steps it at each validation (Task.on_validation_epoch_end)."""
    if not 0 < factor < 1 or patience < 0 or threshold < 0 or min_lr < 0:
        raise ConfigError(
            "schedule=plateau needs 0 < schedule.factor < 1, schedule.patience >= 0, schedule.threshold >= 0 "
            f"and schedule.min_lr >= 0; got {factor}, {patience}, {threshold}, {min_lr}"
        )
    return ReduceLROnPlateau(
        optimizer,
        mode="min",
        factor=factor,
        patience=patience,
        threshold=threshold,
        threshold_mode="rel",
        min_lr=min_lr,
    )
