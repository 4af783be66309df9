"""Learning-rate schedules, built by Hydra as `_partial_` callables of the optimiser."""
from __future__ import annotations

from functools import partial

from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR


def _halving_factor(step: int, constant_steps: int, every: int, factor: float) -> float:
    if step < constant_steps:
        return 1.0
    return factor ** ((step - constant_steps) // every + 1)


def step_halving(optimizer: Optimizer, constant_steps: int = 60_000, every: int = 10_000,
                 factor: float = 0.5) -> LambdaLR:
    """The paper's schedule: constant for `constant_steps`, then multiplied by
    `factor` at constant_steps and every `every` steps after (Sec. 6.2)."""
    if constant_steps < 0 or every <= 0 or not 0 < factor <= 1:
        raise ValueError(f"schedule needs constant_steps >= 0, every > 0, 0 < factor <= 1; got "
                         f"{constant_steps}, {every}, {factor}")
    return LambdaLR(optimizer, partial(_halving_factor, constant_steps=constant_steps, every=every, factor=factor))


def constant(optimizer: Optimizer) -> LambdaLR:
    return LambdaLR(optimizer, lambda step: 1.0)
