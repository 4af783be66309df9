"""`train(cfg)`: build the task (which builds its backbones) and its data module from a
Hydra config, fit, test, and write results.json into the run directory."""

from __future__ import annotations

import json
import os
import time
import warnings
from collections.abc import Mapping
from pathlib import Path

import lightning as L
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig, OmegaConf

from sn.checkpoints import CHECKPOINT, check_resumable
from sn.config import build_data, build_task, check_precision, check_run_keys, instantiate
from sn.data.module import MeshDataModule
from sn.errors import ConfigError
from sn.quiet import quiet_lightning, warn_of_slow_bf16
from sn.resume import check_same_config, resume_command, resumed_run_dir
from sn.runs import write_json
from sn.signals import TerminatedBeforeTraining, sigterm_raises
from sn.tasks.base import Task
from sn.tasks.capabilities import no_learning_of
from sn.tasks.curves import TEST_MEAN
from sn.tasks.statistics import NO_BATCHNORM_RECORD, STATISTICS_KEYS, PreciseBatchNorm, batch_norms, check_protocol


class RunCheckpoints(ModelCheckpoint):
    """Lightning's checkpointing (whose local writes are atomic: an fsspec transaction writes a
    temporary file and renames it): `last.ckpt` every `every_n_train_steps` and at the end, and on
    SIGTERM (which SLURM sends before a time limit), when Lightning stops the loop with
    SIGTERMException. Other exceptions save nothing: a run that failed on a NaN should not be
    resumed from its weights."""

    def __init__(self, dirpath: Path, every_n_train_steps: int):
        super().__init__(
            dirpath=dirpath,
            save_last=True,
            save_top_k=0,
            every_n_train_steps=every_n_train_steps,
            save_on_exception=True,
            # A run folder moved and resumed in place keeps writing last.ckpt, never last-v1.ckpt.
            enable_version_counter=False,
        )

    def on_train_end(self, trainer, pl_module) -> None:
        # Lightning saves `last` at the end only when it has never saved one, so a run of 700
        # steps with a checkpoint every 500 kept its step-500 weights: save the final step too.
        # Always, even when a periodic save fell on the last step: PreciseBatchNorm recomputes
        # the statistics at the end of training (its on_train_end runs first), and the
        # checkpoint must hold the network that the test measures.
        self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))

    def on_exception(self, trainer, pl_module, exception) -> None:
        if isinstance(exception, SIGTERMException):
            self._save_last_checkpoint(trainer, self._monitor_candidates(trainer))
            print(
                f"SIGTERM at step {trainer.global_step}: saved {self.last_model_path}; resume with: "
                f"{resume_command(Path(self.dirpath).parent)}",
                flush=True,
            )


class WallClock(L.Callback):
    """The run's wall time over all its segments: saved in every checkpoint, so that a resume (in
    place or into a new folder) continues the clock where the checkpoint left it."""

    def __init__(self, started: float):
        self.started, self.before = started, 0.0

    def elapsed(self) -> float:
        return self.before + time.perf_counter() - self.started

    def state_dict(self) -> dict:
        return {"wall_s": self.elapsed()}

    def load_state_dict(self, state_dict: dict) -> None:
        self.before = float(state_dict.get("wall_s", 0.0))


class ExactResume(L.Callback):
    """What a resumed run needs to go on exactly as if it had not stopped, kept in every checkpoint:
    torch's CPU random state (the training order's draws, each loader's base seed, the VAE's
    samples), put back when training starts again, after the loaders and Lightning's sanity check
    drew from it; and where the epoch's training order stands (MeshDataModule.continue_training_order).
    Lightning keeps the weights, the optimiser and the loops' counts, but not these. A choice: CUDA's
    random state is not kept, and under DDP Lightning's DistributedSampler orders the batches, so
    there a resume goes on in another order (and Lightning says so)."""

    def __init__(self) -> None:
        self.done, self.restored, self.datamodule, self.first_batch = 0, None, None, False

    def setup(self, trainer, pl_module, stage: str) -> None:
        self.datamodule = trainer.datamodule
        if trainer.world_size == 1:  # the order is resumable here; Lightning's warning says otherwise
            warnings.filterwarnings("ignore", message="You're resuming from a checkpoint that ended before the epoch")

    def on_train_start(self, trainer, pl_module) -> None:
        if self.restored is not None:
            torch.set_rng_state(self.restored["torch_rng"])
            self.first_batch = True

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        if self.restored is None or self.done >= trainer.num_training_batches:  # a new epoch
            self.done = 0
        self.restored = None

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        if self.first_batch and trainer.accumulate_grad_batches == 1:
            # The loggers' step: Lightning adds one on restoring (in the epoch loop's reset), right for
            # a checkpoint saved in on_train_batch_end, one too many for the one saved on SIGTERM.
            trainer.fit_loop.epoch_loop._batches_that_stepped = trainer.global_step
        self.first_batch = False

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
        self.done += 1

    def state_dict(self) -> dict:
        seed = self.datamodule.training_order_seed() if self.datamodule is not None else None
        return {"torch_rng": torch.get_rng_state(), "order_seed": seed, "batches_done": self.done}

    def load_state_dict(self, state_dict: dict) -> None:
        self.restored, self.done = state_dict, int(state_dict["batches_done"])
        if self.datamodule is not None:
            self.datamodule.continue_training_order(state_dict["order_seed"], self.done)


def statistics_callback(cfg: DictConfig, callbacks) -> PreciseBatchNorm | None:
    """The run's PreciseBatchNorm, which carries out test_statistics and validation_statistics;
    ConfigError where those ask for anything but the running statistics and the callback is gone."""
    precise = [c for c in callbacks if isinstance(c, PreciseBatchNorm)]
    protocols = {key: check_protocol(key, cfg.get(key, "precise")) for key in STATISTICS_KEYS}
    if not precise and set(protocols.values()) != {"running"}:
        asked = ", ".join(f"{key}={value}" for key, value in protocols.items())
        raise ConfigError(
            f"{asked} is carried out by callbacks.precise_batchnorm, which this config removes; keep "
            "it, or give test_statistics=running validation_statistics=running"
        )
    return precise[0] if precise else None


def batchnorm_record(statistics: PreciseBatchNorm | None, task: Task, datamodule: MeshDataModule, ranks: int) -> dict:
    """What results.json says of the BatchNorm statistics that the test used (under DDP each of
    the `ranks` drew the batch counts); under the batch protocol, the test batches' size and order,
    which its number depends on; `none` where the model has no BatchNorm."""
    if not batch_norms(task):
        record = dict(NO_BATCHNORM_RECORD)
    elif statistics:
        record = statistics.record()
    else:
        record = {"test": "running", "validation": "running", "final_batches": 0, "validation_batches": 0}
    if record["test"] == "batch":
        record.update(test_batch_size=datamodule.batch_size, test_order="the test set's, unshuffled")
    return {**record, "ranks": ranks}


def test_results(trainer: L.Trainer, task: Task, datamodule: MeshDataModule, **fields) -> dict:
    """Test the task and return results.json's entries, with `fields` (e.g. the step count)."""
    logged = trainer.test(task, datamodule=datamodule, verbose=False)[0]
    return {
        **task.summary(),
        **fields,
        "test": task.test_report(logged),
        "data": datamodule.summary(),
        "device": str(trainer.strategy.root_device),
        "precision": str(trainer.precision),
        "threads": torch.get_num_threads(),
    }


NO_LEARNING_FORMAT = 1  # of the cached no-learning results; bump when a predictor changes


def no_learning(cfg: DictConfig, task: Task, datamodule: MeshDataModule) -> dict:
    """The task's predictors that need no learning (NoLearning.no_learning_results) on this run's test
    set (set up), each entry with its label: cached in the data cache under the task and the test
    data's config (the data keys but TRAINING_ONLY_KEYS and LOADING_KEYS), so that the runs of one
    test set compute them once."""
    from sn.data.cache import content_key

    if not no_learning_of(task):
        return {}
    test_data = datamodule.test_data_config(OmegaConf.to_container(cfg.data, resolve=True))
    key = content_key(NO_LEARNING_FORMAT, cfg.task._target_, test_data)
    path = datamodule.cache_dir / "no-learning" / f"{task.name}-{key[:24]}.json"
    try:
        cached = json.loads(path.read_text())
        if cached.get("key") == key and set(cached.get("results", {})) == set(task.no_learning):
            return cached["results"]
    except (OSError, ValueError, AttributeError):  # none yet, or damaged: computed again
        pass
    found = task.no_learning_results(datamodule)
    results = {name: {"label": task.no_learning[name][0], **entry} for name, entry in found.items()}
    path.parent.mkdir(parents=True, exist_ok=True)
    write_json({"key": key, "results": results}, path)
    return results


class RunTensorBoardLogger(TensorBoardLogger):
    """Lightning's TensorBoardLogger writing into the run folder itself, so that a TensorBoard run's
    name is the run's folder (its path names the task, model and sweep overrides: one curve per
    model), and without the `epoch` scalar that Lightning adds to every logged step: it sorted first
    in TensorBoard, above the losses, and a run's epochs mean little across tasks."""

    def __init__(self, save_dir: str, **kwargs) -> None:
        super().__init__(save_dir, name="", version="", **kwargs)

    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        super().log_metrics({k: v for k, v in metrics.items() if k != "epoch"}, step)


def build_loggers(cfg: DictConfig, output_dir: Path) -> list:
    """The loggers of cfg.logger, each writing into the run folder, TensorBoard's first: the tasks'
    pictures go to the first logger (Lightning's `self.logger`)."""
    loggers = [
        instantiate(node, f"logger.{name}", save_dir=str(output_dir))
        for name, node in (cfg.get("logger") or {}).items()
    ]
    tensorboard = [lg for lg in loggers if isinstance(lg, TensorBoardLogger)]
    if not tensorboard:
        raise ConfigError(
            "logger: no TensorBoardLogger; the tasks draw their pictures into TensorBoard and sn.report "
            "reads it, so keep logger.tensorboard and add others beside it"
        )
    return [tensorboard[0], *(lg for lg in loggers if lg is not tensorboard[0])]


def write_results(results: dict, folder: Path) -> Path:
    """`folder`/results.json, strict JSON (a NaN is an error, not a token), replaced by a rename."""
    folder.mkdir(parents=True, exist_ok=True)
    return write_json(results, folder / "results.json")


def train(cfg: DictConfig, output_dir: str | Path) -> dict:
    """Fit, test and write results.json into `output_dir`; with `resume` naming a run folder,
    continue that run in place (its checkpoint, its TensorBoard run, its results.json)."""
    quiet_lightning()
    # Lightning handles SIGTERM from the start of training (a checkpoint, then exit); before that,
    # through the data generation, a SIGTERM is this exception.
    with sigterm_raises(TerminatedBeforeTraining):
        check_run_keys(cfg)
        resumed = resumed_run_dir(cfg.resume)
        output_dir = resumed or Path(output_dir)
        checkpoint = str(resumed / CHECKPOINT) if resumed else cfg.resume
        if cfg.threads is not None:
            torch.set_num_threads(cfg.threads)
        check_precision(cfg.trainer.precision)
        started = time.perf_counter()
        L.seed_everything(cfg.seed, workers=True)
        # The task is built before any data work so a bad model config fails at once.
        task = build_task(cfg)
        if resumed:
            check_same_config(resumed, cfg)
        if checkpoint is not None:
            check_resumable(checkpoint, task, cfg.trainer.max_steps)
        datamodule = build_data(cfg, task)
        if int(os.environ.get("LOCAL_RANK", 0)) == 0:  # as Lightning prepares data: once per machine
            datamodule.prepare_data()
        loggers = build_loggers(cfg, output_dir)
        logger = loggers[0]
        checkpoints = RunCheckpoints(output_dir / "checkpoints", cfg.checkpoint_every_n_steps)
        callbacks = [instantiate(node, f"callbacks.{name}") for name, node in (cfg.get("callbacks") or {}).items()]
        statistics = statistics_callback(cfg, callbacks)
        clock = WallClock(started)
        trainer = instantiate(
            cfg.trainer,
            "trainer",
            logger=loggers,
            default_root_dir=str(output_dir),
            callbacks=[*callbacks, clock, ExactResume(), checkpoints],
        )
    warn_of_slow_bf16(cfg.trainer.precision, trainer.strategy.root_device.type)
    trainer.fit(task, datamodule=datamodule, ckpt_path=checkpoint, weights_only=True)
    results = test_results(
        trainer,
        task,
        datamodule,
        steps=trainer.global_step,
        wall_s=round(clock.elapsed(), 2),  # every segment's, where this run resumed
        output_dir=str(output_dir),
        batchnorm=batchnorm_record(statistics, task, datamodule, trainer.world_size),
    )
    if trainer.is_global_zero:
        results["no_learning"] = no_learning(cfg, task, datamodule)
        write_results(results, output_dir)
        # TensorBoard's HPARAMS tab: the runs by what a comparison varies, against the test metric,
        # which is also the `loss` section's test point, at the step the run tested.
        logger.log_hyperparams(
            {
                "task": results["task"],
                "model": results["model"],
                "depth": results["depth"],
                "width": results["width"],
                "seed": cfg.seed,
                "params": results["params"],
            },
            {TEST_MEAN: results["test"]["mean"]},
            step=trainer.global_step,
        )
        logger.finalize("success")
    return results
