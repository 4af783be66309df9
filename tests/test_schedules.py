import pytest
import torch

from sn.tasks.schedules import step_halving


def _factors(scheduler, steps):
    return [scheduler.lr_lambdas[0](s) for s in steps]


def test_paper_schedule_is_constant_for_60k_then_halves_every_10k():
    optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    scheduler = step_halving(optimizer, total_steps=110_000)
    steps = [0, 59_999, 60_000, 69_999, 70_000, 99_999, 100_000, 109_999]
    assert _factors(scheduler, steps) == [1, 1, 0.5, 0.5, 0.25, 2**-4, 2**-5, 2**-5]


def test_schedule_scales_to_shorter_runs():
    optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    scheduler = step_halving(optimizer, total_steps=700)
    assert _factors(scheduler, [381, 382, 445, 446]) == [1, 0.5, 0.5, 0.25]
    optimizer.step()
    scheduler.step()
    assert optimizer.param_groups[0]["lr"] == pytest.approx(1e-3)


def test_bad_schedule_is_refused():
    optimizer = torch.optim.Adam([torch.zeros(1, requires_grad=True)], lr=1e-3)
    with pytest.raises(ValueError, match="every > 0"):
        step_halving(optimizer, total_steps=100, every=0)
