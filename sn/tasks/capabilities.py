"""What a task may offer the shell beyond training and testing (sn.tasks.base.Task), one
capability a class. A task declares one by inheriting it, e.g.

    class TemporalPredictor(Task, Exports, NoLearning, Reported, Diagnoses, Benchmarked)

and the shell command that needs a capability checks for it, naming the capability when a task
lacks it. Abstract members must be defined (a task class that misses one cannot be built, and
tests/test_tasks.py checks every registered task); the others have defaults.

  Exports      sn.predict: the model's predictions on a test sample or a user's meshes, as files
  NoLearning   results.json, sn.report, sn.evaluate: predictors that need no learning
  Reported     sn.report: the task's own table columns and its figure of the models
  Diagnoses    sn.diagnose: what the data give away without learning
  Benchmarked  sn.bench step, and the tests that check a step on random data
"""

from __future__ import annotations

import abc
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import ClassVar, Protocol

import numpy as np

from sn.batch import MeshBatch
from sn.errors import ConfigError
from sn.geometry.patches import benchmark_patches


@dataclass(frozen=True)
class Column:
    """A column of a task's table in `sn.report`: a value of each run's results.json."""

    title: str
    value: Callable[[dict], float | int | str | None]  # None: the run did not record it
    digits: int = 2
    spread: bool = True  # mean (std) over seeds; False: the first seed's value


def term(name: str, scale: float = 1.0) -> Callable[[dict], float | None]:
    """The test mean of one of results.json's terms, times `scale` (None for a run that predates the term)."""

    def value(results: dict) -> float | None:
        found = results["test"]["terms"].get(name)
        return None if found is None else scale * found["mean"]

    return value


PARAMETERS = Column("Number of parameters", lambda r: f"{r['params']:,}", spread=False)


class FinishedRuns(Protocol):
    """What `sn.report` gives a task's `report_figure`: the finished runs of one task."""

    def results(self) -> dict[str, list[dict]]:
        """{model: the results.json of each of its finished runs}, in the paper's model order."""

    def no_learning(self) -> dict[str, dict]:
        """{name in NoLearning.no_learning: results.json-shaped entry}, when the runs share their test data."""

    def models(self) -> Iterator[tuple[str, object, object]]:
        """(model, task with its first seed's checkpoint, its data module set up), in the paper's order."""


class Exports(abc.ABC):
    """sn.predict: the model run on one sample, its predictions written as mesh files."""

    @abc.abstractmethod
    def sample_from_meshes(self, meshes: list[tuple[np.ndarray, np.ndarray]], fields) -> dict:
        """A sample built from a user's meshes [(V, F)], as `export` takes it, with the
        mesh fields (names of sn.geometry.fields) that the backbones read."""

    @abc.abstractmethod
    def export(self, sample: dict, folder: Path, datamodule) -> list[Path]:
        """Run the model on one sample and write its predictions as mesh files into `folder`
        (`datamodule`, set up, for what the sample refers to); the paths written."""

    def input_measures(self, sample: dict) -> dict[str, float]:
        """Quantities of a sample that the model only knows within the range it was trained on
        ({name: value}; `sn.predict` compares a user's mesh with the training samples'): none by default."""
        return {}


class NoLearning(abc.ABC):
    """Predictors that need no learning, shown above the models in results.json, the closing lines
    of sn.run, sn.report's tables and sn.evaluate's evaluations."""

    # {name: (table label, what it does)}
    no_learning: ClassVar[Mapping[str, tuple[str, str]]]
    # Those of no_learning that only some configurations measure (a run without one has not missed it).
    conditional_no_learning: ClassVar[frozenset[str]] = frozenset()

    @classmethod
    @abc.abstractmethod
    def no_learning_results(cls, datamodule) -> dict[str, dict]:
        """Each of `no_learning` on the data module's test set (after setup), as a
        results.json-shaped entry {"params": 0, "test": {"mean": ..., "terms": ...}}."""


def no_learning_of(task) -> Mapping[str, tuple[str, str]]:
    """A task's (class's or instance's) predictors that need no learning: none without NoLearning."""
    kind = task if isinstance(task, type) else type(task)
    return kind.no_learning if issubclass(kind, NoLearning) else {}


class Reported(abc.ABC):
    """sn.report: the columns of the task's table beyond the metric, and its figure."""

    report_columns: ClassVar[tuple[Column, ...]] = (PARAMETERS,)

    @classmethod
    @abc.abstractmethod
    def report_figure(cls, runs: FinishedRuns) -> np.ndarray | None:
        """The models side by side (RGB), or None where the runs recorded nothing to draw."""


def report_columns_of(task: type) -> tuple[Column, ...]:
    return task.report_columns if issubclass(task, Reported) else (PARAMETERS,)


class Diagnoses(abc.ABC):
    """sn.diagnose: what the configured data give away without learning."""

    @classmethod
    @abc.abstractmethod
    def diagnose(cls, datamodule, checkpoints: list[str], figure: str | None) -> dict:
        """What the configured data module's test data give away without learning (and, where the
        task measures it, where the `checkpoints`' error lies), optionally drawn into `figure`."""

    @classmethod
    def diagnosis_text(cls, report: dict) -> str:
        """`diagnose`'s report as text."""
        return "\n".join(
            f"{key:<24} {value:.4g}" if isinstance(value, float) else f"{key:<24} {value}"
            for key, value in report.items()
        )


class Benchmarked(abc.ABC):
    """sn.bench step: training steps on random data of the task's type, and their GEMM bound."""

    # The default batch: meshes, and vertices per mesh.
    bench_batch: ClassVar[tuple[int, int]] = (32, 500)

    @abc.abstractmethod
    def random_batch(self, meshes: MeshBatch):
        """A batch of this task's type on `meshes` with random inputs and targets."""

    @classmethod
    def bench_meshes(cls, count: int, vertices: int) -> list[tuple[np.ndarray, np.ndarray]]:
        """Real meshes of about `vertices` vertices, as the task trains on: 15-ring patches of
        CGAL meshes by default."""
        return benchmark_patches(count, vertices)

    @property
    def gemm_rows(self) -> int:
        """The row block in which the products of `gemm_work` are computed."""
        return 1024

    def gemm_work(self, batch) -> list[tuple[int, int, int]]:
        """(m, k, n) of the products that a training step computes beyond its Linear layers, for
        the benchmark's GEMM bound (forward and backward of each): none by default."""
        return []


# Each capability, and what in the shell needs it.
CAPABILITIES = {
    Exports: "sn.predict",
    NoLearning: "the no-learning rows",
    Reported: "sn.report's task columns and figure",
    Diagnoses: "sn.diagnose",
    Benchmarked: "sn.bench step",
}


def require(task, capability: type) -> None:
    """A ConfigError naming the capability unless `task` (a class or an instance) offers it."""
    kind = task if isinstance(task, type) else type(task)
    if not issubclass(kind, capability):
        raise ConfigError(
            f"{CAPABILITIES[capability]}: the {kind.name} task ({kind.__name__}) does not offer "
            f"{capability.__name__} (sn.tasks.capabilities)"
        )
