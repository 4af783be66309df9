"""What "stopped improving" means, and the callback that stops training by it.

A run has stopped improving when, over the last fifth of its steps, the fitted line of its
training loss shows no trend (scipy's linregress, two-sided, p >= SIGNIFICANCE) and the fitted
line of its validation median changes by less than STOPPED_MEDIAN_CHANGE. sn.report's "Still
improving?" table applies it to a finished run's logged curves; `StopWhenStoppedImproving`
applies the same function at each validation to the curves so far, so that a run it stops is one
the report calls stopped.

Why the validation set does not carry the test of the slope: it is small (a few dozen
samples, validated every few hundred steps), while the training loss is logged every few
steps. Why the median and not the mean: one validation sample that blows up can move the mean
against the rest (docs/results/temporal-diagnosis.md)."""

from __future__ import annotations

import logging
import statistics
from dataclasses import dataclass

import lightning as L

from sn.errors import ConfigError
from sn.tasks.curves import TRAINING_LOSS, VALIDATION_MEDIAN

log = logging.getLogger(__name__)

# The last fifth of a run's steps: where its trends are fitted.
LAST_FIFTH = 0.8
# A slope (and, in sn.report, a difference between models) counts at p below this.
SIGNIFICANCE = 0.05
# A validation median that changes by less than this fraction across the last fifth has stopped.
STOPPED_MEDIAN_CHANGE = 0.05


@dataclass
class Trend:
    """One loss over the last fifth of a run: its points, the fitted line's slope, its change across
    that stretch relative to the points' mean magnitude (the VAE's loss can be near zero or below),
    and the two-sided p-value of the slope (None for two points)."""

    points: list[tuple[int, float]]
    slope: float | None = None
    change: float | None = None
    p: float | None = None


def last_fifth_trend(points: list[tuple[int, float]], steps: int, with_point_before: bool) -> Trend:
    """The least-squares line through the points of a run of `steps` steps that lie in its last
    fifth (and, for sparse points, the one before, so that the line spans the whole last fifth).
    Lightning logs step s - 1 for the s-th step; points at or past `steps` (an attempt resumed with
    fewer steps) are dropped."""
    from scipy.stats import linregress

    points = [(step, value) for step, value in points if step < steps]
    first = next((i for i, (step, _) in enumerate(points) if step + 1 >= LAST_FIFTH * steps), len(points))
    chosen = points[max(first - 1, 0) if with_point_before else first :]
    if len(chosen) < 2:
        return Trend(chosen)
    at, values = zip(*chosen)
    line = linregress(at, values)
    scale = statistics.fmean(abs(v) for v in values)
    change = float(line.slope * (at[-1] - at[0]) / scale) if scale else None
    return Trend(chosen, float(line.slope), change, float(line.pvalue) if len(chosen) > 2 else None)


def stopped_improving(training: Trend, median: Trend) -> bool | None:
    """Whether a run had stopped improving by that criterion; None where its losses cannot tell
    (fewer than three training points or two validation medians in the last fifth)."""
    if training.p is None or median.change is None:
        return None
    return bool(training.p >= SIGNIFICANCE and abs(median.change) < STOPPED_MEDIAN_CHANGE)


def run_trends(training: list[tuple[int, float]], medians: list[tuple[int, float]], steps: int) -> tuple[Trend, Trend]:
    """The training loss's and the validation median's trends over the last fifth of `steps`."""
    return (
        last_fifth_trend(training, steps, with_point_before=False),
        last_fifth_trend(medians, steps, with_point_before=True),
    )


class StopWhenStoppedImproving(L.Callback):
    """Stops training at the first validation after which the run so far has stopped improving by
    `stopped_improving`, fitted to the training losses the logger wrote (every
    trainer.log_every_n_steps steps) and the validation medians so far.

    `min_medians`: the criterion is not asked before the last fifth holds this many validation
    medians (counting the one before it), so that an early run's short stretch of a few noisy
    medians cannot pass for a plateau. At one validation every 125 steps, the last fifth first
    holds 5 medians at step 1,875. The decision is rank 0's, broadcast, as rank 0's curves are the
    ones logged; the curves so far are kept in checkpoints, so that a resumed run decides on the
    whole run.

    `min_steps`: nor is it asked before this step. Lightning's own trainer.min_steps is no floor
    for this stop: a stop signalled before it is kept and acted on at min_steps, even when the run
    has started to improve again since (measured: docs/results/temporal-diagnosis.md, Laplace
    seed 2, which stopped at 4,000 on the signal of step 2,250 with its median still falling)."""

    def __init__(self, min_medians: int = 5, min_steps: int = 0) -> None:
        if min_medians < 2:
            raise ConfigError(
                f"callbacks.stop_when_stopped_improving.min_medians={min_medians}: the median's line needs at least 2"
            )
        if min_steps < 0:
            raise ConfigError(f"callbacks.stop_when_stopped_improving.min_steps={min_steps}: give a step count >= 0")
        self.min_medians, self.min_steps = min_medians, min_steps
        self.training: list[tuple[int, float]] = []
        self.medians: list[tuple[int, float]] = []

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        # After the optimiser step: the logger wrote this step's loss at global_step - 1 if
        # global_step is a multiple of the logging interval (Lightning's should_update_logs).
        every = trainer.log_every_n_steps
        value = trainer.callback_metrics.get(TRAINING_LOSS)
        if every and value is not None and trainer.global_step % every == 0:
            self.training.append((trainer.global_step - 1, float(value)))

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.sanity_checking or trainer.state.fn != "fit":
            return
        value = trainer.callback_metrics.get(VALIDATION_MEDIAN)
        if value is None:
            return
        self.medians.append((trainer.global_step - 1, float(value)))
        steps = trainer.global_step
        training, median = run_trends(self.training, self.medians, steps)
        stop = (
            steps >= self.min_steps
            and len(median.points) >= self.min_medians
            and stopped_improving(training, median) is True
        )
        stop = trainer.strategy.broadcast(stop, src=0)
        if stop:
            trainer.should_stop = True
            log.info(
                "stopped improving at step %d: training slope p = %.2g, validation median change %+.1f%% "
                "over the last fifth",
                steps,
                training.p,
                100 * median.change,
            )

    def state_dict(self) -> dict:
        return {"training": self.training, "medians": self.medians}

    def load_state_dict(self, state_dict: dict) -> None:
        self.training = [tuple(point) for point in state_dict["training"]]
        self.medians = [tuple(point) for point in state_dict["medians"]]
