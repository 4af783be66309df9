"""`train(cfg)`: build data, model and task from a Hydra config, fit, test, and
write results.json into the run directory."""
from __future__ import annotations

import json
import time
from pathlib import Path

import lightning as L
from hydra.errors import InstantiationException
from hydra.utils import instantiate as hydra_instantiate
from lightning.pytorch.callbacks import LearningRateMonitor, ModelCheckpoint
from lightning.pytorch.loggers import TensorBoardLogger
from omegaconf import DictConfig, OmegaConf

from sn.nn import count_parameters


def instantiate(node, **kwargs):
    """hydra.utils.instantiate, re-raising a constructor's own error (which names the
    config key and the fix) instead of Hydra's wrapper around it."""
    try:
        return hydra_instantiate(node, **kwargs)
    except InstantiationException as err:
        if isinstance(err.__cause__, (ValueError, TypeError, OSError)):
            raise err.__cause__ from None
        raise


def train(cfg: DictConfig, output_dir: str | Path) -> dict:
    output_dir = Path(output_dir)
    started = time.perf_counter()
    L.seed_everything(cfg.seed, workers=True)
    datamodule = instantiate(cfg.data)
    # The model is built before any data work so a bad model config fails at once.
    backbone = instantiate(cfg.model, in_channels=datamodule.in_channels, out_channels=datamodule.out_channels)
    datamodule.operators = backbone.required_operators
    task = instantiate(cfg.task.module, backbone=backbone, optimizer=instantiate(cfg.optimizer),
                       schedule=instantiate(cfg.schedule))
    # One TensorBoard run per output directory; its path names the task, model
    # and sweep overrides, so `tensorboard --logdir outputs` labels curves by model.
    logger = TensorBoardLogger(save_dir=str(output_dir), name="tensorboard", version="", default_hp_metric=False)
    logger.log_hyperparams(OmegaConf.to_container(cfg, resolve=True))
    checkpoints = ModelCheckpoint(dirpath=output_dir / "checkpoints", save_last=True, save_top_k=0)
    trainer = instantiate(cfg.trainer, logger=logger, default_root_dir=str(output_dir),
                          callbacks=[LearningRateMonitor(logging_interval="step"), checkpoints])
    trainer.fit(task, datamodule=datamodule, ckpt_path=cfg.resume)
    trainer.test(task, datamodule=datamodule, verbose=False)
    results = {
        "task": cfg.task.name,
        "model": backbone.name,
        "params": count_parameters(backbone),
        "receptive_field": backbone.receptive_field,
        "depth": len(backbone.blocks),
        "width": backbone.width,
        "steps": trainer.global_step,
        "wall_s": round(time.perf_counter() - started, 2),
        "test": {"metric": cfg.task.metric, **task.test_metric},
        "device": str(trainer.strategy.root_device),
        "output_dir": str(output_dir),
    }
    if trainer.is_global_zero:
        (output_dir / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    return results
