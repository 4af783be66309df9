"""A trained run on new input: `python -m sn.predict <run folder> [--sample K | --mesh FILE ...] [--test]`.

Loads the run's config (`.hydra/config.yaml`) and checkpoint (`checkpoints/last.ckpt`), then
  - writes mesh files of the model's prediction on test sample K (default 0) or on the mesh
    files given (temporal: 1 or task.condition_frames frames; vae: one height field;
    correspondence: source and target), into `<out>/test_sample_<K>/` or `<out>/mesh_<file stems>/`
    (`--out` defaults to `<run>/predictions/`);
  - with `--test`, evaluates the checkpoint on the test set again, without training, and
    writes the same fields as the run's results.json into `<out>/test/results.json`.
A mesh unlike the training samples (Exports.input_measures, e.g. the temporal patches' scale) is
refused without `--force`. An earlier call's folder is never overwritten without `--force`. Every path
written is printed.

A mesh may have at most 1,000,000 vertices (MAX_MESH_VERTICES); on meshes of over 50,000 vertices
each stage (mesh fields, prediction, files) is reported on stderr as it starts, with the time so far.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from pathlib import Path

import lightning as L
import numpy as np

from sn.errors import ConfigError, UserError
from sn.geometry.mesh import MeshError, declared_vertices, load_mesh
from sn.runs import RUN_CONFIG, check_destination, claimed, run_config
from sn.tasks.capabilities import Exports, require
from sn.tasks.statistics import BatchStatistics, batch_statistics
from sn.checkpoints import CHECKPOINT, load_checkpoint
from sn.config import build_data, build_task, check_precision
from sn.names import safe_path_part, short_name
from sn.quiet import quiet_lightning
from sn.train import test_results, write_results


def load_run(run: Path):
    """(config, task with the checkpoint's weights, checkpoint path, its step) of a run folder, whose
    config is read as untrusted input (sn.runs.run_config)."""
    config, checkpoint = run / RUN_CONFIG, run / CHECKPOINT
    cfg = run_config(run)
    if not checkpoint.is_file():
        raise ConfigError(
            f"{run} has no {CHECKPOINT}: the run saved no checkpoint (resume it, or train longer "
            "than checkpoint_every_n_steps)"
        )
    task = build_task(cfg)
    state = load_checkpoint(checkpoint)
    try:
        task.load_state_dict(state["state_dict"])
    except RuntimeError as err:
        raise ConfigError(f"{checkpoint} does not fit the model of {config}: {str(err).splitlines()[0]}") from None
    steps, finished = state.get("global_step"), _finished_steps(run)
    if finished is not None and steps is not None and steps < finished:
        raise ConfigError(
            f"{checkpoint} holds step {steps}, but the run finished at step {finished} (its results.json), "
            "so it is not the final network (runs trained before the end-of-training checkpoint fix "
            "kept only their last periodic checkpoint); train the run again to evaluate it"
        )
    return cfg, task.eval(), checkpoint, steps


def _finished_steps(run: Path) -> int | None:
    """The steps of a finished run's results.json; None for a run that has not finished."""
    try:
        steps = json.loads((run / "results.json").read_text()).get("steps")
    except (OSError, ValueError, AttributeError):  # none, or damaged: sn.report lists a damaged one
        return None
    return steps if isinstance(steps, int) else None


def check_statistics_batches(batches: int) -> None:
    if batches < 1:
        raise ConfigError(f"--recomputed-statistics {batches}: give a number of training batches >= 1")


def evaluation_trainer(cfg, batch_statistics: bool = False, test_batches: int | None = None) -> L.Trainer:
    """A trainer that tests as the run did: on its accelerator, at its own precision (so that an
    evaluation without overrides reproduces the run's test); with `batch_statistics`, BatchNorm
    uses each test batch's statistics (BatchStatistics); with `test_batches`, only the first so many."""
    check_precision(cfg.trainer.precision)
    quiet_lightning()
    return L.Trainer(
        callbacks=[BatchStatistics()] if batch_statistics else [],
        logger=False,
        enable_checkpointing=False,
        enable_model_summary=False,
        enable_progress_bar=False,  # stdout carries the paths written
        accelerator=cfg.trainer.accelerator,
        precision=cfg.trainer.precision,
        devices=1,
        limit_test_batches=1.0 if test_batches is None else test_batches,
    )


def evaluate(trainer: L.Trainer, task, datamodule, checkpoint: Path, steps, out: Path, **fields) -> Path:
    """The test set again: the results.json fields of a run (its precision among them), with
    `fields`, into `out`/results.json."""
    return write_results(
        test_results(trainer, task, datamodule, steps=steps, checkpoint=str(checkpoint), **fields), out
    )


PREDICTIONS = "predictions"  # sn.predict's folder in a run folder, unless --out names another

# A user's mesh may lie this far outside the training samples' range of each input measure
# before sn.predict refuses it; the factor is a choice, wide enough for another mesh of the same kind.
FAMILIAR_FACTOR = 2.0
# Training samples spread over the training set that give that range.
MEASURED_TRAINING_SAMPLES = 200


def check_familiar(task, sample: dict, datamodule, names: str) -> None:
    """Refuse a user's sample whose input measures (Exports.input_measures) lie outside the range
    of the training samples' by more than FAMILIAR_FACTOR."""
    measures = task.input_measures(sample)
    if not measures:
        return
    datamodule.prepare_data()
    datamodule.setup()
    train = datamodule.datasets["train"]
    seen = [
        task.input_measures(train[int(i)])
        for i in np.unique(np.linspace(0, len(train) - 1, MEASURED_TRAINING_SAMPLES).astype(int))
    ]
    unfamiliar = []
    for name, value in measures.items():
        low, high = min(m[name] for m in seen), max(m[name] for m in seen)
        if not low / FAMILIAR_FACTOR <= value <= high * FAMILIAR_FACTOR:
            unfamiliar.append(f"{name} {value:.3g} (training samples: {low:.3g} to {high:.3g})")
    if unfamiliar:
        raise ConfigError(
            f"{names}: {'; '.join(unfamiliar)}, more than {FAMILIAR_FACTOR:g}x outside what the "
            "model was trained on; rescale the mesh, or pass --force to predict anyway"
        )


# The largest mesh that sn.predict takes: a choice, where a feature tensor at width 128 is 0.5 GB and
# a prediction holds several, and its mesh fields take about a minute on 2 cores.
MAX_MESH_VERTICES = 1_000_000
# Meshes above this many vertices have each stage of their prediction reported as it starts.
PROGRESS_FROM_VERTICES = 50_000


class Progress:
    """One line on stderr as each stage of a large prediction starts, with the seconds so far."""

    def __init__(self, vertices: int):
        self.on, self.started = vertices > PROGRESS_FROM_VERTICES, time.perf_counter()

    def __call__(self, stage: str) -> None:
        if self.on:
            print(f"[{time.perf_counter() - self.started:6.1f} s] {stage}", file=sys.stderr, flush=True)


def predict(
    run: Path,
    sample: int = 0,
    meshes: list[Path] | None = None,
    out: Path | None = None,
    test: bool = False,
    force: bool = False,
) -> list[Path]:
    """The predictions of a run (see the module's docstring): each call writes into a folder named
    by its inputs (test_sample_<k>, mesh_<stems>, test), and never over an earlier one unless `force`."""
    if out is not None:
        check_destination(out, "--out")
    cfg, task, checkpoint, steps = load_run(run)
    # Below the run folder unless the user chose --out; either way only through real folders.
    top, below = (out, Path()) if out is not None else (run, Path(PREDICTIONS))
    with contextlib.ExitStack() as claims:

        def fresh(name: str) -> Path:
            return claims.enter_context(
                claimed(top, below / name, force, "predictions", elsewhere=", or give --out another folder")
            )

        return _predict(cfg, task, checkpoint, steps, sample, meshes, test, force, fresh)


def _predict(cfg, task, checkpoint, steps, sample, meshes, test, force, fresh) -> list[Path]:
    """predict's work, each output folder made by `fresh(name)`."""
    require(task, Exports)
    datamodule = build_data(cfg, task)
    written = []
    # As the run tests: under test_statistics=batch a prediction is normalised by its own sample's
    # statistics (a choice: the one mesh, or the one test sample, is the batch it is predicted in).
    by_batch = cfg.get("test_statistics") == "batch"
    as_tested = (lambda: batch_statistics(task)) if by_batch else contextlib.nullcontext
    if meshes:
        loaded = [_flag_mesh(path) for path in meshes]
        vertices = sum(len(mesh[0]) for mesh in loaded)
        progress = Progress(vertices)
        progress(f"{', '.join(map(str, meshes))}: {vertices:,} vertices; computing the mesh fields")
        try:
            sample = task.sample_from_meshes(loaded, task.required_fields)
        except MeshError as err:
            raise MeshError(f"{', '.join(map(str, meshes))}: {err}") from None
        if not force:
            progress("comparing the mesh with the training samples")
            check_familiar(task, sample, datamodule, ", ".join(map(str, meshes)))
        folder = fresh(short_name(safe_path_part("mesh_" + "+".join(path.stem for path in meshes))))
        progress(f"predicting and writing the predicted meshes into {folder}")
        with as_tested():
            written += task.export(sample, folder, datamodule)
        progress(f"done: {len(written)} files")
    if test or not meshes:
        datamodule.prepare_data()
        datamodule.setup()
    if not meshes:
        dataset = datamodule.datasets["test"]
        if not 0 <= sample < len(dataset):
            raise ConfigError(f"--sample {sample}: the test set has {len(dataset)} samples")
        with as_tested():
            written += task.export(dataset[sample], fresh(f"test_sample_{sample}"), datamodule)
    if test:
        trainer = evaluation_trainer(cfg, by_batch)
        written.append(evaluate(trainer, task, datamodule, checkpoint, steps, fresh("test")))
    return written


def _flag_mesh(path: Path):
    _check_size(path, declared_vertices(path))  # before parsing: a huge file is refused at once
    try:
        mesh = load_mesh(path)
    except MeshError as err:
        raise MeshError(f"--mesh {path}: {err}") from None
    _check_size(path, len(mesh[0]))
    return mesh


def _check_size(path: Path, vertices: int | None) -> None:
    if vertices is not None and vertices > MAX_MESH_VERTICES:
        raise MeshError(
            f"--mesh {path}: {vertices:,} vertices, more than sn.predict takes ({MAX_MESH_VERTICES:,}); "
            "decimate or remesh it first (e.g. gpytoolbox's remesh_botsch)"
        )


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(
        prog="python -m sn.predict", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("run", type=Path, help="a run folder (holding .hydra/ and checkpoints/)")
    parser.add_argument("--sample", type=int, default=0, help="the test sample to predict (default 0)")
    parser.add_argument(
        "--mesh",
        type=Path,
        action="append",
        help=f"a mesh file to predict on (repeatable), of at most {MAX_MESH_VERTICES:,} vertices",
    )
    parser.add_argument("--out", type=Path, default=None, help="output folder (default <run>/predictions)")
    parser.add_argument("--test", action="store_true", help="evaluate the checkpoint on the test set again")
    parser.add_argument(
        "--force",
        action="store_true",
        help="overwrite earlier predictions of the same inputs, and predict on meshes unlike the training samples",
    )
    args = parser.parse_args(argv)
    try:
        paths = predict(args.run, args.sample, args.mesh, args.out, args.test, args.force)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    for path in paths:
        print(path)


if __name__ == "__main__":
    main(sys.argv[1:])
