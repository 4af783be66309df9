"""`train(cfg)`: build the task (which builds its backbones) and its data module from a
Hydra config, fit, test, and write results.json into the run directory."""
from __future__ import annotations

import json
import secrets
import time
from collections.abc import Sequence
from pathlib import Path

import lightning as L
from hydra import compose, initialize_config_module
from hydra.errors import InstantiationException
from hydra.utils import instantiate as hydra_instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from sn.data.module import MeshDataModule
from sn.tasks.base import Task

CONFIG_MODULE = "sn.conf"  # the top-level conf/ folder, installed as this package

# `${run_id:}` in a run folder's name: random, drawn once per process, so that two runs started
# in the same second (the time stamp's resolution) never share a folder.
OmegaConf.register_new_resolver("run_id", lambda: secrets.token_hex(3), use_cache=True, replace=True)


def load_config(overrides: Sequence[str] = ()) -> DictConfig:
    """The composed config for command-line style overrides, as `python -m sn.run` sees it
    (without the hydra node)."""
    with initialize_config_module(CONFIG_MODULE, version_base="1.3"):
        return compose("config", overrides=list(overrides))


def instantiate(node, **kwargs):
    """hydra.utils.instantiate, re-raising a constructor's own error (which names the
    config key and the fix) instead of Hydra's wrapper around it."""
    try:
        return hydra_instantiate(node, **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, (ValueError, TypeError, OSError)):
            raise err.__cause__ from None
        raise


def build_task(cfg: DictConfig) -> Task:
    """The task of cfg.task, given the model, optimiser and schedule groups as plain dicts."""
    plain = lambda node: OmegaConf.to_container(node, resolve=True)  # noqa: E731
    return instantiate(cfg.task, model=plain(cfg.model), optimizer=plain(cfg.optimizer),
                       schedule=plain(cfg.schedule), _recursive_=False, _convert_="all")


def build_data(cfg: DictConfig, task: Task) -> MeshDataModule:
    """The data module of cfg.data, computing the operators that the task's backbones use."""
    datamodule = instantiate(cfg.data)
    datamodule.request_operators(task.required_operators)
    return datamodule


def train(cfg: DictConfig, output_dir: str | Path) -> dict:
    output_dir = Path(output_dir)
    started = time.perf_counter()
    L.seed_everything(cfg.seed, workers=True)
    # The task is built before any data work so a bad model config fails at once.
    task = build_task(cfg)
    datamodule = build_data(cfg, task)
    # One TensorBoard run per output directory; its path names the task, model
    # and sweep overrides, so `tensorboard --logdir outputs` labels curves by model.
    logger = TensorBoardLogger(save_dir=str(output_dir), name="tensorboard", version="", default_hp_metric=False)
    logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))
    checkpoints = ModelCheckpoint(dirpath=output_dir / "checkpoints", save_last=True, save_top_k=0)
    trainer = instantiate(cfg.trainer, logger=logger, default_root_dir=str(output_dir),
                          callbacks=[LearningRateMonitor(logging_interval="step"), checkpoints])
    trainer.fit(task, datamodule=datamodule, ckpt_path=cfg.resume)
    logged = trainer.test(task, datamodule=datamodule, verbose=False)[0]
    results = {
        **task.summary(),
        "steps": trainer.global_step,
        "wall_s": round(time.perf_counter() - started, 2),
        "test": task.test_report(logged),
        "data": datamodule.summary(),
        "device": str(trainer.strategy.root_device),
        "output_dir": str(output_dir),
    }
    if trainer.is_global_zero:
        (output_dir / "results.json").write_text(json.dumps(results, indent=2, allow_nan=False) + "\n")
    return results
