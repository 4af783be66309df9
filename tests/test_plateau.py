"""schedule=plateau: the rate halves when the validation median stops improving, and training
stops at a rate floor (Lightning's EarlyStopping) or at the first validation after which the run
has stopped improving by sn.report's own criterion (sn.tasks.stopping), with trainer.max_steps a
cap; sn.report's "Stopped?" reads the result."""

import json

import pytest
import torch
from conftest import smoke_run

from sn import report
from sn.tasks.stopping import StopWhenStoppedImproving, run_trends, stopped_improving

TINY = ["task=temporal", "model=mlp", "experiment=smoke", "model.depth=1", "model.width=4"]
PLATEAU = TINY + ["schedule=plateau", "trainer.max_steps=100", "trainer.val_check_interval=2"]


def _scalars(run, tag) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(run), size_guidance={"scalars": 0})
    events.Reload()
    return [(event.step, event.value) for event in events.Scalars(tag)]


@pytest.fixture(scope="module")
def runs(tmp_path_factory, cache_dir):
    root = tmp_path_factory.mktemp("plateau")
    # No validation lowers the best median by half: the rate halves at every validation after the first.
    floor = smoke_run(
        root / "floor", PLATEAU + ["optimizer.lr=1e-4", "schedule.patience=0", "schedule.threshold=0.5"], cache_dir
    )
    # A rate of 0: the median never moves, and the floor is not there to stop first.
    flat = smoke_run(root / "flat", PLATEAU + ["optimizer.lr=0", "~callbacks.stop_at_lr_floor"], cache_dir)
    # A rate that still descends when its 30 steps are up, validated after every step.
    descending = smoke_run(
        root / "descending",
        TINY + ["schedule=plateau", "optimizer.lr=1e-2", "trainer.max_steps=30", "trainer.val_check_interval=1"],
        cache_dir,
    )
    # The default schedule at a rate that still descends when its 30 steps are up.
    falling = smoke_run(
        root / "falling",
        TINY + ["optimizer.lr=1e-2", "trainer.max_steps=30", "trainer.val_check_interval=5"],
        cache_dir,
    )
    return floor, flat, falling, descending


def test_the_rate_halves_after_each_validation_without_improvement_and_training_stops_below_the_floor(runs):
    floor, *_ = runs
    rates = [rate for _, rate in _scalars(floor, "schedule/lr")]  # logged in float32
    assert rates == pytest.approx(
        [1e-4, 5e-5, 2.5e-5, 1.25e-5, 6.25e-6], rel=1e-6
    )  # below 1e-5 after the fifth validation
    assert json.loads((floor / "results.json").read_text())["steps"] == 10
    # The optimiser trained at each rate from the step after the validation that set it (Lightning's
    # monitor logs at step k the rate of the (k + 1)-th step; validations follow steps 2, 4, 6 and 8).
    adam = [rate for _, rate in _scalars(floor, "lr-Adam")]
    assert adam == pytest.approx([1e-4] * 4 + [5e-5] * 2 + [2.5e-5] * 2 + [1.25e-5] * 2, rel=1e-6)


def _decisions(run) -> dict[int, bool | None]:
    """sn.report's criterion on the run's logged curves cut at each validation, by the step count
    then, for the validations whose last fifth holds the callback's 5 medians."""
    training = _scalars(run, "loss/train")
    medians = _scalars(run, "loss/validation_median")
    decisions = {}
    for step, _ in medians:
        steps = step + 1
        trends = run_trends([p for p in training if p[0] < steps], [p for p in medians if p[0] < steps], steps)
        if len(trends[1].points) >= 5:
            decisions[steps] = stopped_improving(*trends)
    return decisions


def test_training_stops_at_the_first_validation_after_which_the_report_calls_it_stopped(runs):
    _, flat, _, _ = runs
    medians = [value for _, value in _scalars(flat, "loss/validation_median")]
    assert len(set(medians)) == 1
    decisions = _decisions(flat)
    steps = json.loads((flat / "results.json").read_text())["steps"]
    assert decisions[steps] is True and not any(decisions[s] for s in decisions if s < steps)
    assert steps < 100  # the cap


def test_a_run_whose_median_still_falls_trains_to_the_cap(runs):
    *_, descending = runs
    assert json.loads((descending / "results.json").read_text())["steps"] == 30
    decisions = _decisions(descending)
    assert decisions and not any(decisions.values())


def test_the_curves_so_far_are_kept_in_a_checkpoint(tmp_path):
    callback = StopWhenStoppedImproving(min_medians=3)
    callback.training, callback.medians = [(9, 1.5), (19, 1.25)], [(124, 0.75)]
    torch.save({"state": callback.state_dict()}, tmp_path / "last.ckpt")
    resumed = StopWhenStoppedImproving(min_medians=3)
    resumed.load_state_dict(torch.load(tmp_path / "last.ckpt", weights_only=True)["state"])
    assert resumed.training == callback.training and resumed.medians == callback.medians


def test_the_report_says_a_flat_run_stopped_and_a_descending_one_did_not(runs):
    _, flat, falling, _ = runs
    table = report.report([flat.parent])
    rows = {
        line.split(" | ")[0][2:]: line.strip("| ").split(" | ")
        for line in table.splitlines()
        if line.startswith("| MLP (")
    }
    flat_row, falling_row = rows["MLP (flat)"], rows["MLP (falling)"]
    assert flat_row[4] == "+0.0%" and flat_row[6].startswith("no trend") and flat_row[7] == "yes"
    assert float(falling_row[4].rstrip("%")) < -5 and falling_row[7] == "no"


def test_no_stop_is_signalled_before_min_steps_so_none_is_acted_on_later():
    from types import SimpleNamespace

    from sn.tasks.stopping import VALIDATION_MEDIAN

    def stops(callback) -> list[int]:
        trainer = SimpleNamespace(
            sanity_checking=False,
            state=SimpleNamespace(fn="fit"),
            log_every_n_steps=10,
            should_stop=False,
            strategy=SimpleNamespace(broadcast=lambda value, src=0: value),
            callback_metrics={},
        )
        signalled = []
        for validation in range(100, 801, 100):  # a flat run: the criterion holds from early on
            callback.training += [
                (step - 1, 2.0 + 0.01 * (step // 10 % 2)) for step in range(validation - 90, validation + 1, 10)
            ]
            trainer.global_step, trainer.should_stop = validation, False
            trainer.callback_metrics[VALIDATION_MEDIAN] = torch.tensor(1.0 + 0.001 * (validation // 100 % 2))
            callback.on_validation_end(trainer, None)
            signalled += [validation] * trainer.should_stop
        return signalled

    assert stops(StopWhenStoppedImproving(min_medians=3))[0] < 600
    assert stops(StopWhenStoppedImproving(min_medians=3, min_steps=600))[0] == 600
