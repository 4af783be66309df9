"""Tables and figures from finished runs: `python -m sn.report <sweep or run folder> [...]`.

Every run folder below the given folders (one holding `.hydra/overrides.yaml`) is read: its
`results.json` when it finished, its `failed.json` when it failed, neither when it is unfinished.
Runs that differ only in `seed` form one row, with the mean (std) over seeds. The table is
printed and written as `table.md` into the first folder given, beside the figures.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import yaml

from sn.nn import model_label, paper_rank
from sn.tasks.base import Task
from sn.tasks.capabilities import Column, Reported, no_learning_of, report_columns_of
from sn.tasks.curves import TRAINING_LOSS, VALIDATION_MEAN, VALIDATION_MEDIAN
from sn.tasks.stopping import (
    LAST_FIFTH,
    SIGNIFICANCE,
    STOPPED_MEDIAN_CHANGE,
    Trend,
    last_fifth_trend,
    run_trends,
    stopped_improving,
)
from sn.checkpoints import CHECKPOINT

# sn.evaluate writes a run's evaluations on other test data to <run>/EVALUATIONS/<name>/results.json;
# the one with no override, the run's own test data again, is AS_TRAINED.
EVALUATIONS = "evaluations"
AS_TRAINED = "as-trained"


# Overrides that change how a run is shown, logged or scheduled on the machine, never what it
# computes: runs that differ only in them are one configuration.
OUTSIDE_THE_CONFIGURATION = (
    "trainer.enable_progress_bar=",
    "trainer.enable_model_summary=",
    "trainer.log_every_n_steps=",
    "threads=",
    "checkpoint_every_n_steps=",
    "hydra.",
)


@dataclass
class Run:
    folder: Path
    overrides: list[str]
    results: dict | None = None
    failure: dict | None = None
    damage: str | None = None  # a file of the run that could not be read, and why
    task: type | None = None  # its Task class, from .hydra/config.yaml
    copy_of: Path | None = None  # the run folder found first whose results.json this one's equals

    @property
    def status(self) -> str:
        if self.damage:
            return "damaged"
        return "finished" if self.results else "failed" if self.failure else "unfinished"

    @property
    def group(self) -> tuple[str, ...]:
        """The overrides that name this run's configuration: all but the training seed and those that
        change only how the run is shown or run (OUTSIDE_THE_CONFIGURATION)."""
        return tuple(sorted(o for o in self.overrides if not o.startswith(("seed=", *OUTSIDE_THE_CONFIGURATION))))

    @property
    def model(self) -> str:
        if self.results:
            return self.results["model"]
        names = [o.split("=", 1)[1] for o in self.overrides if o.startswith("model=")]
        return names[0] if names else "?"


def task_class(run_dir: Path, damage: list[str]) -> type[Task] | None:
    """The Task class that the run's own config names (task._target_), or None, with the reason
    added to `damage`: a config that sn.runs.run_config refuses (damaged, or naming a class that
    is not sn's own, checked before anything is imported) makes the run damaged."""
    from hydra.utils import get_class

    from sn.runs import RunFolderError, run_config

    try:
        target = run_config(run_dir).task._target_
    except RunFolderError as err:
        damage.append(str(err))
        return None
    task = get_class(target)  # one of sn's own: run_config checked it
    if not (isinstance(task, type) and issubclass(task, Task)):
        damage.append(f"{run_dir / '.hydra' / 'config.yaml'}: task._target_ {target} is not a Task")
        return None
    return task


def _refuse_constant(name: str):
    raise ValueError(f"{name} is no number (sn writes strict JSON)")


def results_problem(results) -> str | None:
    """What makes a parsed results.json unlike the ones sn writes (sn.train.test_results), or None:
    the fields that every table reads, of their types, and the test's numbers finite."""
    if not isinstance(results, dict):
        return f"holds a JSON {type(results).__name__}, not the object sn writes"
    missing = [key for key in ("model", "params", "test") if key not in results]
    if missing:
        return f"has no {', '.join(missing)}"
    test = results["test"]
    if not isinstance(results["model"], str) or not isinstance(test, dict) or "mean" not in test:
        return "its model is not a name, or its test has no mean"
    terms = test.get("terms") or {}
    if not isinstance(terms, dict):
        return "its test terms are not an object"
    numbers = [test[key] for key in ("mean", "median", "std") if key in test]
    numbers += [term.get("mean") if isinstance(term, dict) else term for term in terms.values()]
    if not all(isinstance(n, (int, float)) and not isinstance(n, bool) and math.isfinite(n) for n in numbers):
        return "its test numbers (mean, median, std, terms) are not all finite"
    return None


def find_runs(folders: Sequence[Path]) -> list[Run]:
    """Every run folder at or below `folders`, in path order."""
    runs = []
    for folder in folders:
        if not folder.is_dir():
            raise SystemExit(f"error: {folder} is not a folder; give a sweep folder or a run folder")
        for overrides in sorted(folder.rglob(".hydra/overrides.yaml")):
            run_dir = overrides.parent.parent
            damage = []

            def read(name: str, problem) -> dict | None:
                path = run_dir / name
                try:
                    found = json.loads(path.read_text(), parse_constant=_refuse_constant) if path.is_file() else None
                except (json.JSONDecodeError, UnicodeDecodeError, ValueError) as err:
                    damage.append(f"{path}: not strict JSON ({err})")
                    return None
                wrong = None if found is None else problem(found)
                if wrong:
                    damage.append(f"{path}: {wrong}")
                    return None
                return found

            results = read("results.json", results_problem)
            failure = read("failed.json", lambda found: None if isinstance(found, dict) else "not a JSON object")
            task = task_class(run_dir, damage)
            runs.append(
                Run(
                    run_dir,
                    run_overrides(overrides, damage),
                    results,
                    failure,
                    "; ".join(damage) or None,
                    task,
                )
            )
    if not runs:
        raise SystemExit(f"error: no run folders (with .hydra/overrides.yaml) below {', '.join(map(str, folders))}")
    return mark_copies(runs)


def results_identity(results: dict) -> str:
    """A run's identity (see mark_copies): the hash of its results.json's content."""
    import hashlib

    return hashlib.sha256(json.dumps(results, sort_keys=True).encode()).hexdigest()


def mark_copies(runs: list[Run]) -> list[Run]:
    """`runs`, each finished one whose results.json equals that of another marked as a copy of it
    (Run.copy_of), so that no run counts twice: an archive kept inside its sweep, or one folder given
    twice. Of equal ones the run kept is the first with a checkpoint (an archive holds none), else
    the first. A run's identity is its results.json: it names the run's own folder and wall time,
    so two runs never write the same one, and every copy (sn.archive's) keeps it."""
    alike: dict[str, list[Run]] = {}
    for run in runs:
        if run.results is not None:
            alike.setdefault(results_identity(run.results), []).append(run)
    for group in alike.values():
        kept = min(group, key=lambda r: not (r.folder / CHECKPOINT).is_file())
        for run in group:
            if run is not kept:
                run.copy_of = kept.folder
    return runs


def run_overrides(path: Path, damage: list[str]) -> list[str]:
    """The overrides of a run's .hydra/overrides.yaml (a list of strings), or none, with the reason
    added to `damage`, for a file unlike the one Hydra writes."""
    try:
        found = yaml.safe_load(path.read_text())
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as err:
        damage.append(f"{path}: cannot be read as YAML ({type(err).__name__})")
        return []
    if found is None:
        return []
    if not isinstance(found, list) or not all(isinstance(o, str) for o in found):
        damage.append(f"{path}: not a list of overrides")
        return []
    return found


def table_cell(values: list, column: Column) -> str:
    """The runs' value (mean and sample std where the column spreads), over the runs that have one:
    a run recorded before a column existed lacks it, and the cell then says how many have it."""
    present = [value for value in values if value is not None]
    if not present:
        return "-"
    some = f" [{len(present)} of {len(values)} runs]" if len(present) < len(values) else ""
    if not column.spread or isinstance(present[0], str):
        return str(present[0]) + some
    mean = statistics.fmean(present)
    if len(present) == 1:
        return f"{mean:.{column.digits}f}{some}"
    return f"{mean:.{column.digits}f} ({statistics.stdev(present):.{column.digits}f}){some}"


# Whether a run had stopped improving, by sn.tasks.stopping's criterion, read from its logged curves.
# Each curve's tag, then the tag that runs trained before issue 36 logged it under (in their
# tensorboard/ subfolder), so that sn.report still reads them.
TRENDS = {
    "validation": (VALIDATION_MEAN, "val/loss"),
    "validation median": (VALIDATION_MEDIAN, "val/median"),
    "training": (TRAINING_LOSS, "train/loss"),
}


def events_folder(run_dir: Path) -> Path:
    """The folder of the run's TensorBoard events: the run folder, or the tensorboard/ subfolder
    that runs trained before issue 36 wrote them to."""
    earlier = run_dir / "tensorboard"
    return earlier if earlier.is_dir() and not any(run_dir.glob("events.out.tfevents.*")) else run_dir


def logged_losses(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    """The (step, value) points of each of TRENDS logged to the run's TensorBoard events, in step
    order; a step logged twice (a resumed run) keeps the value written last, by wall time: the
    event files' names do not sort in writing order (their counter suffix sorts as text)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(events_folder(run_dir)), size_guidance={"scalars": 0})
    events.Reload()
    tags = set(events.Tags()["scalars"])
    found = {}
    for name, names in TRENDS.items():
        tag = next((tag for tag in names if tag in tags), None)
        if tag is not None:
            by_step = {}
            for event in sorted(events.Scalars(tag), key=lambda e: e.wall_time):
                by_step[event.step] = event.value
            found[name] = sorted(by_step.items())
    return found


def _verdict(trend: Trend) -> str:
    if trend.p is None:
        return "-"
    if trend.p >= SIGNIFICANCE:
        return f"no trend (p = {trend.p:.2g})"
    return f"{'still falling' if trend.slope < 0 else 'rising'} (p = {trend.p:.2g})"


def trend_table(runs: ReportRuns) -> str | None:
    """Per finished run: its validation loss over the last fifth of training and the fitted change
    there of the validation loss, the validation median and the training loss, with the test of the
    training loss's slope; None when no run logged one."""
    lines = [
        "Still improving? Each loss's fitted line over the last fifth of the run's steps:",
        "",
        "| Run | Steps | Validation loss there (at step) | Validation change | Validation median change "
        "| Training loss change | Training slope | Stopped? |",
        "|---|---|---|---|---|---|---|---|",
    ]
    shown = 0
    for run in sorted((r for r in runs.runs if r.results), key=lambda r: (paper_rank(r.model), str(r.folder))):
        losses = logged_losses(run.folder)
        if not losses:
            continue
        steps = run.results.get("steps") or 1 + max(step for points in losses.values() for step, _ in points)
        validation = last_fifth_trend(losses.get("validation", []), steps, with_point_before=True)
        training, median = run_trends(losses.get("training", []), losses.get("validation median", []), steps)
        values = " / ".join(f"{v:.4g} ({s + 1})" for s, v in validation.points) or "-"
        lines.append(
            f"| {model_label(run.model)} ({run.folder.name}) | {steps} | {values} | "
            f"{_percent(validation.change)} | {_percent(median.change)} | {_percent(training.change)} | "
            f"{_verdict(training)} | {_yes_no(stopped_improving(training, median))} |"
        )
        shown += 1
    if not shown:
        return None
    lines.append(
        f"\nValidation loss (the mean per sample) at each validation from the last one before {LAST_FIFTH:.0%} of "
        'the run\'s steps; the validation median is the median per sample at the same validations ("-" where '
        "fewer than two were logged there); a change is the fitted line's across the last fifth, over the mean "
        "magnitude of its points; the training slope is tested against zero (linregress, two-sided, p < "
        f"{SIGNIFICANCE}). A run has stopped improving when its training slope shows no trend and its validation "
        f'median changes by less than {STOPPED_MEDIAN_CHANGE:.0%} ("-": too few points to tell). A ranking of runs '
        "that are still falling is provisional."
    )
    return "\n".join(lines)


def _yes_no(answer: bool | None) -> str:
    return "-" if answer is None else "yes" if answer else "no"


def _percent(change: float | None) -> str:
    return "-" if change is None else f"{change:+.1%}"


# Two rows whose seeds' means Welch's t-test does not tell apart at this level are marked.
SEPARATED_AT = SIGNIFICANCE


def welch_p(a: Sequence[float], b: Sequence[float]) -> float | None:
    """Two-sided p-value of Welch's t-test that two rows' seeds share one mean; None when a row
    has fewer than two seeds (no spread to test against)."""
    from scipy.stats import ttest_ind

    if len(a) < 2 or len(b) < 2:
        return None
    return float(ttest_ind(a, b, equal_var=False).pvalue)


def _versus_row_above(above: list[float] | None, row: list[float]) -> str:
    if above is None:
        return ""
    p = welch_p(above, row)
    if p is None:
        return "-"
    return f"{p:.3f}" if p < SEPARATED_AT else f"{p:.3f}, not separated"


def _row_order(group_runs: list[Run]) -> tuple:
    return paper_rank(group_runs[0].model), group_runs[0].group


class ReportRuns:
    """The runs of one task, as its `report_figure` sees them (sn.tasks.capabilities.FinishedRuns);
    what is damaged on the way (checkpoints that cannot be loaded) is added to `damaged`."""

    def __init__(self, task: type[Task], runs: list[Run]):
        self.task, self.runs, self.damaged = task, runs, []
        self._no_learning: tuple[dict[str, dict], str] | None = None

    def results(self) -> dict[str, list[dict]]:
        found: dict[str, list[dict]] = {}
        for run in sorted((r for r in self.runs if r.results), key=lambda r: paper_rank(r.model)):
            found.setdefault(run.model, []).append(run.results)
        return found

    def no_learning(self) -> dict[str, dict]:
        return self.no_learning_and_why()[0]

    def no_learning_and_why(self) -> tuple[dict[str, dict], str]:
        """The task's no-learning results on the finished runs' one test set (their data configs
        equal but for the keys that change training only), computed once; none, and why, when
        the runs' test data differ."""
        if self._no_learning is None:
            self._no_learning = self._compute_no_learning() if no_learning_of(self.task) else ({}, "")
        return self._no_learning

    def _compute_no_learning(self) -> tuple[dict[str, dict], str]:
        from hydra.utils import get_class
        from omegaconf import OmegaConf

        from sn.runs import RunFolderError, run_config
        from sn.config import instantiate

        try:
            configs = [run_config(run.folder) for run in self.runs if run.results]
        except RunFolderError as err:
            return {}, str(err)
        data = [OmegaConf.to_container(c.data, resolve=True) for c in configs if "data" in c]
        if not data or len(data) < len(configs):
            return {}, "some runs' .hydra/config.yaml holds no data group"
        module = get_class(data[0]["_target_"])
        test_data = [module.test_data_config(d) for d in data]
        differ = sorted({k for d in test_data for k in set(d) | set(test_data[0]) if d.get(k) != test_data[0].get(k)})
        if differ:
            return {}, f"the runs' test data differ in data.{', data.'.join(differ)}"
        recorded = [run.results.get("no_learning") for run in self.runs if run.results]
        predictors = no_learning_of(self.task)

        def usable(rows) -> bool:
            return (
                isinstance(rows, dict)
                and bool(rows)
                and set(rows) <= set(predictors)
                and all(isinstance(entry, dict) for entry in rows.values())
            )

        if all(usable(r) for r in recorded) and len({frozenset(r) for r in recorded}) == 1:
            # Each run recorded them on this one test set (sn.train.no_learning): no data to set up. Runs
            # from before a predictor existed lack its row, and the table says so.
            found = recorded[0]
            conditional = self.task.conditional_no_learning
            missing = [predictors[name][0] for name in predictors if name not in found and name not in conditional]
            why = (
                f"these runs predate {' and '.join(repr(m) for m in missing)}; a run trained now records them"
                if missing
                else ""
            )
            return {
                name: {k: v for k, v in found[name].items() if k != "label"} for name in predictors if name in found
            }, why
        from sn.errors import UserError

        try:
            datamodule = instantiate(OmegaConf.create(data[0]), "data")
            datamodule.prepare_data()
            datamodule.setup()
        except UserError as err:
            return {}, f"the runs' data config is refused: {err}"
        return self.task.no_learning_results(datamodule), ""

    def models(self):
        """Per model, in the paper's order, its first finished run with a loadable checkpoint (the
        first seed): (model, task with the checkpoint's weights, its data module, set up)."""
        from sn.errors import UserError
        from sn.predict import load_run
        from sn.config import build_data

        loaded: dict[str, tuple] = {}
        for run in self.runs:
            if run.model in loaded or not run.results or not (run.folder / CHECKPOINT).is_file():
                continue
            try:
                loaded[run.model] = (run.folder, *load_run(run.folder)[:2])
            except UserError as err:
                self.damaged.append(str(err))
        for model in sorted(loaded, key=paper_rank):
            folder, cfg, task = loaded[model]
            try:  # a data config that its module refuses (a bad key) makes the run damaged, not the report
                datamodule = build_data(cfg, task)
                datamodule.prepare_data()
                datamodule.setup()
            except UserError as err:
                self.damaged.append(f"{folder}: {err}")
                continue
            yield model, task, datamodule


def task_table(runs: ReportRuns) -> str:
    """The Markdown table of one task's runs: first what needs no learning (when the runs share
    one test set), then one row per configuration (seeds pooled), in the paper's model order,
    then the failed, unfinished and damaged runs."""
    columns = report_columns_of(runs.task)
    groups: dict[tuple, list[Run]] = {}
    for run in runs.runs:
        if run.results:
            groups.setdefault(run.group, []).append(run)
    shared = set.intersection(*(set(g) for g in groups)) if groups else set()
    lines = [
        "| Model | "
        + " | ".join(c.title for c in columns)
        + " | Seeds | Welch p vs row above | Welch p of the median vs row above |",
        "|---" * (len(columns) + 4) + "|",
    ]
    baselines, omitted = runs.no_learning_and_why()
    for name, results in baselines.items():
        label = f"{no_learning_of(runs.task)[name][0]}, no learning"
        lines.append(f"| {label} | " + " | ".join(table_cell([c.value(results)], c) for c in columns) + " | - | | |")
    above = median_above = None
    ordered = sorted(groups.values(), key=_row_order)
    for group in ordered:
        label = configuration_label(group[0].model, group[0].group, shared)
        cells = [table_cell([c.value(r.results) for r in group], c) for c in columns]
        metric = [r.results["test"]["mean"] for r in group]
        # The median per sample, tested too: a mean carried by a few blow-up samples (Laplace's on
        # temporal) can hide a difference in the typical error, or make one up.
        medians = [r.results["test"].get("median") for r in group]
        medians = None if None in medians else medians
        if above is None:
            median_versus = ""
        elif medians is None or median_above is None:
            median_versus = "-"
        else:
            median_versus = _versus_row_above(median_above, medians)
        lines.append(
            f"| {label} | "
            + " | ".join(cells)
            + f" | {len(group)} | {_versus_row_above(above, metric)} | {median_versus} |"
        )
        above, median_above = metric, medians
    lines += [_unfinished_row(run, len(columns) + 2) for run in runs.runs if not run.results]
    lines.append(protocol_line(ordered, shared))
    if omitted:
        lines.append(f"\nNo rows for the predictors that need no learning: {omitted}.")
    if len(ordered) > 1:
        metric = runs.task.metric
        if any(len(group) < 2 for group in ordered):
            lines.append(
                f"\nRows with one seed are not tested against their neighbours (-): a difference of "
                f"{metric} needs at least two seeds a row, better three (seed=0,1,2), to be told from "
                "another seed's."
            )
        else:
            lines.append(
                f"\nWelch p: the two-sided Welch t-test of the seeds' test {metric} against the row "
                "above, once on each run's mean and once on its median; "
                f'"not separated" marks p ≥ {SEPARATED_AT}, a difference that another seed could make.'
            )
    return "\n".join(lines)


NO_BATCHNORM = "none (model.norm=graph or layer: no BatchNorm, the test computes what training does)"


def test_protocol_of(results: dict) -> str:
    """What BatchNorm normalised a run's test by (sn.tasks.statistics.PROTOCOLS), in words; a run
    from before precise BatchNorm tested with the running statistics, and one from before the
    protocol keys wrote `recomputed` for precise."""
    record = results.get("batchnorm") or {}
    protocol = {"recomputed": "precise"}.get(record.get("test"), record.get("test", "running"))
    if protocol == "precise":
        return f"precise (the running statistics recomputed over {record.get('final_batches')} training batches)"
    if protocol == "batch":
        return f"batch (each test batch of {record.get('test_batch_size')} by its own statistics, the authors' test)"
    if protocol == "none":
        return NO_BATCHNORM
    return "running (BatchNorm's running statistics of training)"


def protocol_line(groups: list[list[Run]], shared: set[str]) -> str:
    """The line under a table that says what BatchNorm normalised its test by, or, where its rows
    differ in that, says so row by row: such rows are not measured alike."""
    protocols = {
        configuration_label(group[0].model, group[0].group, shared): sorted(
            {test_protocol_of(r.results) for r in group}
        )
        for group in groups
    }
    every = {p for found in protocols.values() for p in found}
    # A row without BatchNorm tests as it trains, so it compares with a row of any protocol.
    with_batchnorm = sorted(every - {NO_BATCHNORM})
    if len(with_batchnorm) <= 1:
        without = [label for label, found in protocols.items() if NO_BATCHNORM in found]
        if not with_batchnorm:
            return f"\nBatchNorm at test: {NO_BATCHNORM if without else '-'}."
        if without:
            return f"\nBatchNorm at test: {with_batchnorm[0]}; {', '.join(without)}: {NO_BATCHNORM}."
        return f"\nBatchNorm at test: {with_batchnorm[0]}."
    shown = "; ".join(f"{label}: {' and '.join(found)}" for label, found in protocols.items())
    return (
        f"\nBatchNorm at test differs between the rows, so they are not measured alike (compare rows of "
        f"one protocol; test_statistics sets it): {shown}."
    )


def configuration_label(model: str, group: tuple[str, ...], shared: set[str]) -> str:
    """The model's name, with the overrides that set its configuration apart from the others'."""
    extra = [o for o in group if o not in shared and not o.startswith("model=")]
    return model_label(model) + (f" ({', '.join(extra)})" if extra else "")


def versus_clean(value: float, clean: float) -> str:
    """An evaluation against the clean test: their ratio where both are positive, else their
    difference (a negative ELBO may lie either side of zero, where a ratio reads backwards)."""
    if value > 0 and clean > 0:
        return f"× {value / clean:.3g}"
    return f"{value - clean:+.4g}"


def _evaluation_label(evaluation: dict, name: str) -> str:
    """An evaluation's column title: its overrides as given (and its flags), else its folder name."""
    overrides = evaluation.get("overrides")
    label = " ".join(overrides) if overrides else name
    if evaluation.get("batch_statistics") and overrides:
        label += " --batch-statistics"
    if evaluation.get("recomputed_statistics") and overrides:
        label += f" --recomputed-statistics {evaluation['recomputed_statistics']}"
    return label


def _evaluations(runs: ReportRuns):
    """Every finished run's evaluations of its own final checkpoint: per group and evaluation name
    the (clean, evaluated) metric of each seed; each name's label; each no-learning predictor's
    metric per evaluation; and the evaluations of another checkpoint (not compared)."""
    found: dict[tuple, dict[str, list[tuple[float, float]]]] = {}  # group -> name -> (clean, evaluated)
    labels: dict[str, str] = {}  # folder name -> the overrides as given
    baselines: dict[str, dict[str, float]] = {}  # no-learning predictor -> evaluation name -> metric
    stale: list[str] = []  # evaluations of another checkpoint than the one the run finished with
    for run in runs.runs:
        if not run.results:
            continue
        for path in sorted((run.folder / EVALUATIONS).glob("*/results.json")):
            try:
                results = json.loads(path.read_text())
                evaluated = results["test"]["mean"]
            except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError) as err:
                runs.damaged.append(f"{path}: not an evaluation's results ({err})")
                continue
            if results.get("steps") != run.results.get("steps"):
                stale.append(
                    f"{path.parent.name} of {run.folder.name} (step {results.get('steps')}; the run "
                    f"finished at step {run.results.get('steps')})"
                )
                continue
            labels[path.parent.name] = _evaluation_label(results.get("evaluation", {}), path.parent.name)
            for predictor, entry in (results.get("no_learning") or {}).items():
                baselines.setdefault(predictor, {})[path.parent.name] = entry["test"]["mean"]
            pairs = found.setdefault(run.group, {}).setdefault(path.parent.name, [])
            pairs.append((run.results["test"]["mean"], evaluated))
    return found, labels, baselines, stale


def robustness_table(runs: ReportRuns) -> str | None:
    """The test metric of each configuration (seeds pooled) on its clean test and on every
    evaluation of its runs (sn.evaluate, `<run>/evaluations/<name>/results.json`), each with its
    ratio to the clean test of the same seeds; None when no run has an evaluation."""
    metric = runs.task.metric
    found, labels, baselines, stale = _evaluations(runs)
    not_compared = (
        "\nNot compared, as they tested another checkpoint than the one the run's own test used: "
        + "; ".join(stale)
        + "."
        if stale
        else ""
    )
    if not found:
        return not_compared.lstrip() or None
    names = sorted({name for by_name in found.values() for name in by_name}, key=lambda n: (n != AS_TRAINED, n))
    groups = {run.group: run for run in runs.runs if run.results}
    shared = set.intersection(*(set(g) for g in groups))
    lines = [
        f"Test {metric} on other test data (sn.evaluate), mean over seeds, (against the clean test of the same seeds):",
        "",
        "| Model | clean | " + " | ".join(labels[name] for name in names) + " |",
        "|---" * (len(names) + 2) + "|",
    ]
    clean_baselines = runs.no_learning()
    for predictor in no_learning_of(runs.task):
        if predictor not in baselines:
            continue
        clean = clean_baselines.get(predictor, {}).get("test", {}).get("mean")
        cells = [f"{clean:.4g}" if clean is not None else "-"]
        for name in names:
            value = baselines[predictor].get(name)
            ratio = f" ({versus_clean(value, clean)})" if value is not None and clean is not None else ""
            cells.append("-" if value is None else f"{value:.4g}{ratio}")
        lines.append(f"| {no_learning_of(runs.task)[predictor][0]}, no learning | " + " | ".join(cells) + " |")
    for group in sorted(groups, key=lambda g: (paper_rank(groups[g].model), g)):
        clean = [r.results["test"]["mean"] for r in runs.runs if r.results and r.group == group]
        cells = [f"{statistics.fmean(clean):.4g} ({len(clean)})"]
        for name in names:
            pairs = found.get(group, {}).get(name, [])
            if not pairs:
                cells.append("-")
                continue
            mean_clean = statistics.fmean(c for c, _ in pairs)
            mean = statistics.fmean(e for _, e in pairs)
            cells.append(f"{mean:.4g} ({versus_clean(mean, mean_clean)}, {len(pairs)})")
        lines.append(f"| {configuration_label(groups[group].model, group, shared)} | " + " | ".join(cells) + " |")
    lines.append(
        "\nIn brackets: the ratio to the clean test (× r), or the difference from it (±d) where either is not "
        "positive, and the number of seeds. The no-learning rows are computed on each evaluation's own test "
        "data." + not_compared
    )
    return "\n".join(lines)


def _unfinished_row(run: Run, columns: int) -> str:
    why = (
        f": {run.damage}"
        if run.damage
        else f": {run.failure['error']}: {run.failure['message']}"
        if run.failure
        else ""
    )
    return f"| {model_label(run.model)} ({run.folder.name}) | {run.status}{why} |" + " |" * columns


def report_parts(folders: Sequence[Path]) -> tuple[str, dict[str, bytes], list[str]]:
    """The table of each task among the runs below `folders` and its figure: (the Markdown text,
    {file name: PNG bytes}, why each run whose config was refused was); those runs are listed last."""
    from sn.runs import png_bytes

    runs = find_runs(folders)
    by_task: dict[type[Task], list[Run]] = {}
    for run in runs:
        if run.task is not None:
            by_task.setdefault(run.task, []).append(run)
    parts, figures = [], {}
    duplicates = [run for run in runs if run.copy_of is not None]
    if duplicates:
        parts.append(
            "Counted once: "
            + "; ".join(
                f"{run.folder} given twice"
                if run.folder.resolve() == run.copy_of.resolve()
                else f"{run.folder} holds a copy of {run.copy_of} (the same results.json)"
                for run in duplicates
            )
            + ".\n"
        )
    for task in sorted(by_task, key=lambda t: t.name):
        task_runs = ReportRuns(task, [run for run in by_task[task] if run.copy_of is None])
        parts.append(f"## {task.name}\n\n{task_table(task_runs)}\n")
        robustness = robustness_table(task_runs)
        if robustness:
            parts.append(robustness + "\n")
        trends = trend_table(task_runs)
        if trends:
            parts.append(trends + "\n")
        image = task.report_figure(task_runs) if issubclass(task, Reported) else None
        parts += [f"Not drawn, damaged: {reason}\n" for reason in task_runs.damaged]
        if image is not None:
            name = f"{task.name}_models.png"
            figures[name] = png_bytes(image)
            parts.append(f"![{task.name}: the models side by side]({name})\n")
    unknown = [run for run in runs if run.task is None]
    if unknown:
        parts.append(
            "## runs of no known task\n\n" + "\n".join(f"- {run.folder}: {run.damage}" for run in unknown) + "\n"
        )
    return "\n".join(parts), figures, [f"{run.folder}: {run.damage}" for run in unknown]


def write_report(out: Path, text: str, figures: dict[str, bytes]) -> Path:
    """`out`/table.md and the figures beside it (sn.runs.write_file: never through a link)."""
    from sn.runs import RunFolderError, write_file

    for name in [*figures, "table.md"]:  # all refused before any is written
        if (out / name).is_symlink():
            raise RunFolderError(f"{out / name} is a symbolic link; sn never writes through one; remove the link")
    for name, png in figures.items():
        write_file(out, name, png)
    return write_file(out, "table.md", text)


def report(folders: Sequence[Path]) -> str:
    """report_parts, written into the first folder as `table.md` and `<task>_models.png`."""
    text, figures, _ = report_parts(folders)
    write_report(folders[0], text, figures)
    return text


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.report", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("folders", nargs="+", type=Path, help="sweep folders or run folders")
    args = parser.parse_args(argv)
    from sn.errors import UserError

    try:
        text, figures, refused = report_parts(args.folders)
    except UserError as err:
        raise SystemExit(f"error: {err}") from None
    print(text)
    try:  # the table is on the console even where it cannot be written (a read-only folder, a link)
        written = write_report(args.folders[0], text, figures)
    except UserError as err:
        raise SystemExit(f"error: the table above is not written: {err}") from None
    print(f"written: {written}", file=sys.stderr)
    if refused:  # tabled without them: a shared folder that sn refuses to read is the user's to know
        more = f" (and {len(refused) - 1} more, listed in the table)" if len(refused) > 1 else ""
        raise SystemExit(f"error: a run was left out, its config refused: {refused[0]}{more}")


if __name__ == "__main__":
    main(sys.argv[1:])
