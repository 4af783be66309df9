"""A trained run on new input: `python -m sn.predict <run folder> [--sample K | --mesh FILE ...] [--test]`.

Loads the run's config (`.hydra/config.yaml`) and checkpoint (`checkpoints/last.ckpt`), then
  - writes mesh files of the model's prediction on test sample K (default 0) or on the mesh
    files given (temporal: 1 or task.condition_frames frames; vae: one height field;
    correspondence: source and target), into `--out` (default `<run>/predictions/`);
  - with `--test`, evaluates the checkpoint on the test set again, without training, and
    writes the same fields as the run's results.json into `<out>/results.json`.
Every path written is printed.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import lightning as L
import torch
from omegaconf import OmegaConf

from sn.errors import ConfigError, UserError
from sn.geometry.mesh import load_mesh
from sn.train import CHECKPOINT, build_data, build_task, test_results, write_results


def load_run(run: Path):
    """(config, task with the checkpoint's weights, checkpoint path) of a run folder."""
    config, checkpoint = run / ".hydra" / "config.yaml", run / CHECKPOINT
    if not config.is_file():
        raise ConfigError(f"{run} is not a run folder: it has no .hydra/config.yaml")
    if not checkpoint.is_file():
        raise ConfigError(f"{run} has no {CHECKPOINT}: the run saved no checkpoint (resume it, or train longer "
                          "than checkpoint_every_n_steps)")
    cfg = OmegaConf.load(config)
    task = build_task(cfg)
    state = torch.load(checkpoint, map_location="cpu", weights_only=False)
    try:
        task.load_state_dict(state["state_dict"])
    except RuntimeError as err:
        raise ConfigError(f"{checkpoint} does not fit the model of {config}: {str(err).splitlines()[0]}") from None
    return cfg, task.eval(), checkpoint, state.get("global_step")


def evaluate(cfg, task, datamodule, checkpoint: Path, steps, out: Path) -> Path:
    """The test set again: the results.json fields of a run, into `out`/results.json."""
    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_model_summary=False,
                        accelerator=cfg.trainer.accelerator, devices=1)
    return write_results(test_results(trainer, task, datamodule, steps=steps, checkpoint=str(checkpoint)), out)


def predict(run: Path, sample: int = 0, meshes: list[Path] | None = None, out: Path | None = None,
            test: bool = False) -> list[Path]:
    cfg, task, checkpoint, steps = load_run(run)
    out = out or run / "predictions"
    datamodule = build_data(cfg, task)
    written = []
    if meshes:
        loaded = [load_mesh(path) for path in meshes]
        written += task.export(task.sample_from_meshes(loaded, task.required_operators), out, datamodule)
    if test or not meshes:
        datamodule.prepare_data()
        datamodule.setup()
    if not meshes:
        dataset = datamodule.datasets["test"]
        if not 0 <= sample < len(dataset):
            raise ConfigError(f"--sample {sample}: the test set has {len(dataset)} samples")
        written += task.export(dataset[sample], out / f"test_sample_{sample}", datamodule)
    if test:
        written.append(evaluate(cfg, task, datamodule, checkpoint, steps, out))
    return written


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="python -m sn.predict", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run", type=Path, help="a run folder (holding .hydra/ and checkpoints/)")
    parser.add_argument("--sample", type=int, default=0, help="the test sample to predict (default 0)")
    parser.add_argument("--mesh", type=Path, action="append", help="a mesh file to predict on (repeatable)")
    parser.add_argument("--out", type=Path, default=None, help="output folder (default <run>/predictions)")
    parser.add_argument("--test", action="store_true", help="evaluate the checkpoint on the test set again")
    args = parser.parse_args(argv)
    try:
        paths = predict(args.run, args.sample, args.mesh, args.out, args.test)
    except UserError as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    for path in paths:
        print(path)


if __name__ == "__main__":
    main(sys.argv[1:])
