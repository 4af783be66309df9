"""The base LightningModule of every task: backbones built from the model config, the
non-finite loss guard, per-sample test metrics gathered across ranks, and the optimiser
and schedule from their config groups."""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import ClassVar, Protocol, runtime_checkable

import lightning as L
import numpy as np
import torch
from hydra.utils import instantiate
from torch import nn
from torch.optim.lr_scheduler import ReduceLROnPlateau
from torch.utils.data import Dataset

from sn.errors import ConfigError, DivergedError
from sn.nn import count_parameters
from sn.tasks.curves import TRAINING_LOSS, VALIDATION_MEAN, VALIDATION_MEDIAN
from sn.tasks.schedules import PLATEAU_MONITOR


def sample_statistics(values: torch.Tensor) -> dict[str, float]:
    """Mean, std, median and 90th percentile of per-sample values (the median and p90 show how
    heavy the tail of hard samples is), and their count."""
    values = values.double()
    return {
        "mean": values.mean().item(),
        "std": values.std().item(),
        "median": values.median().item(),
        "p90": values.quantile(0.9).item(),
        "count": values.numel(),
    }


def spread_indices(count: int, length: int) -> np.ndarray:
    """About `count` distinct indices spread evenly over range(length), first and last included
    (none for count 0)."""
    return np.unique(np.linspace(0, length - 1, count).round().astype(int))


@runtime_checkable
class TaskData(Protocol):
    """What a task reads of its data module beyond the loaders and prepare_data/setup: a task
    whose data module must offer more names a runtime-checkable subclass, with the types it reads,
    as its `data_interface`. Task.check_data checks it with one isinstance; a task reads its data
    module only through it (tests/test_house.py reads the task files for that)."""

    datasets: dict[str, Dataset]  # "train", "val", "test": the split datasets


def interface_names(interface: type) -> list[str]:
    """The attributes and methods that a Protocol (and its bases) declares."""
    names = set()
    for cls in interface.__mro__:
        if cls in (Protocol, object) or not getattr(cls, "_is_protocol", False):
            continue
        names |= set(getattr(cls, "__annotations__", {}))
        names |= {name for name, value in vars(cls).items() if callable(value) and not name.startswith("_")}
    return sorted(names)


class Task(L.LightningModule, abc.ABC):
    """The core of every task: what training and testing need. A subclass sets `name` and
    `metric`, builds its backbones with `build_backbone` in its own `__init__`, and defines `loss`
    (per sample); it may override `evaluate` (terms beside the metric), `validation_values`,
    `required_inputs`, and the pictures of `validation_images` and `validation_meshes`. What else
    the shell shows of it (sn.predict, sn.report, sn.diagnose, sn.bench, no-learning rows) it
    offers by inheriting the capabilities of sn.tasks.capabilities, so that the shell names no task.

    `model`, `optimizer` and `schedule` are the plain config dicts of their groups (each with
    `_target_` and `_partial_`): kept as hyperparameters, so that
    `load_from_checkpoint(path)` rebuilds the task without the Hydra config.
    """

    name: str
    metric: str
    # What the task reads of its data module (self.data).
    data_interface: ClassVar[type] = TaskData

    def __init__(self, model: Mapping, optimizer: Mapping, schedule: Mapping):
        super().__init__()
        # Every subclass's __init__ arguments too (Lightning collects the whole chain).
        self.save_hyperparameters(logger=False)
        self._backbones: list[nn.Module] = []
        self._test_values: list[dict[str, torch.Tensor]] = []  # per test step: {term ("" the metric): values}

    @classmethod
    def check_data(cls, datamodule) -> None:
        """ConfigError unless `datamodule` offers all that data_interface names."""
        if not isinstance(datamodule, cls.data_interface):
            missing = [name for name in interface_names(cls.data_interface) if not hasattr(datamodule, name)]
            raise ConfigError(
                f"data: the {cls.name} task reads {', '.join(missing)} of its data module, and "
                f"{type(datamodule).__name__} has none; give the task its own data (data=<the "
                f"task's data config>) or a data module that offers them"
            )

    @property
    def data(self):
        """The trainer's data module, of which this task reads what data_interface names."""
        return self.trainer.datamodule

    def build_backbone(self, in_channels: int, out_channels: int, **overrides) -> nn.Module:
        """A new backbone of the model config mapping `in_channels` to `out_channels` per vertex,
        with `overrides` of the model config's keys (e.g. a task's own depth)."""
        backbone = instantiate(self.hparams.model)(in_channels=in_channels, out_channels=out_channels, **overrides)
        self._backbones.append(backbone)
        return backbone

    @property
    def backbones(self) -> tuple[nn.Module, ...]:
        """Every backbone that build_backbone made, in the order made."""
        return tuple(self._backbones)

    @property
    def required_fields(self) -> tuple[str, ...]:
        """The mesh fields that the task's backbones read, for the data module to compute."""
        return tuple(sorted({name for backbone in self._backbones for name in backbone.required_fields}))

    @property
    def required_inputs(self) -> dict:
        """Per-vertex input features, beyond positions, for the data module to compute:
        {name: parameters}; none by default."""
        return {}

    def summary(self) -> dict:
        """What results.json says of the model: parameters of all backbones together (and of each
        by attribute name), and the depth, width and receptive field that they share."""
        names = {id(module): name for name, module in self.named_modules()}
        first = self._backbones[0]
        return {
            "task": self.name,
            "model": first.name,
            "params": count_parameters(self),
            "receptive_field": first.receptive_field,
            "depth": first.depth,
            "width": first.width,
            "backbones": {names[id(b)]: count_parameters(b) for b in self._backbones},
        }

    @abc.abstractmethod
    def loss(self, batch) -> torch.Tensor:
        """The training loss of each sample of the batch, (len(batch),)."""

    def evaluate(self, batch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The reported metric of each sample, (len(batch),), by default the loss, and further
        per-sample values {name: (len(batch),)} reported beside it (e.g. the terms of a sum,
        from the same forward pass), by default none."""
        return self.loss(batch), {}

    def training_step(self, batch, batch_idx: int) -> torch.Tensor:
        loss = self.loss(batch).mean()
        if not torch.isfinite(loss):
            raise DivergedError(
                f"training loss became {loss.item()} at step {self.global_step}; lower optimizer.lr or check the data"
            )
        self.log(TRAINING_LOSS, loss, prog_bar=True, batch_size=len(batch))
        return loss

    def validation_values(self, batch) -> torch.Tensor:
        """The per-sample values that validation reports: the test metric by default."""
        return self.evaluate(batch)[0]

    def on_validation_epoch_start(self) -> None:
        self._validation_values = []

    def validation_step(self, batch, batch_idx: int) -> None:
        values = self.validation_values(batch)
        self._validation_values.append(values.detach().reshape(-1))
        self.log(VALIDATION_MEAN, values.mean(), prog_bar=True, batch_size=len(batch), sync_dist=True)

    def validation_images(self) -> dict[str, np.ndarray]:
        """Pictures of the model at this validation, {tag: RGB (H, W, 3) uint8}: none by default."""
        return {}

    def validation_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """Meshes for TensorBoard's interactive mesh view at this validation, {tag: (V (n, 3),
        F (m, 3), RGB colours (n, 3) in [0, 1])}: none by default. One small mesh per task keeps
        the event files cheap: each is stored at every validation."""
        return {}

    def first_pictured_test_sample(self, count: int) -> tuple[int, dict] | None:
        """The first index of pictured_test_samples(count) and its sample (what validation_meshes
        shows), or None for a count of 0."""
        dataset, indices = self.pictured_test_samples(count)
        return (int(indices[0]), dataset[indices[0]]) if len(indices) else None

    def pictured_test_samples(self, count: int) -> tuple[object, np.ndarray]:
        """The data module's test dataset and `count` of its indices spread over it (see
        spread_indices), the same at every validation so that pictures compare."""
        dataset = self.data.datasets["test"]
        return dataset, spread_indices(count, len(dataset))

    def on_validation_epoch_end(self) -> None:
        if self.trainer.sanity_checking:
            return
        value = self.trainer.callback_metrics.get(VALIDATION_MEAN)
        if value is not None and not torch.isfinite(value):
            raise DivergedError(
                f"validation loss became {value.item()} at step {self.global_step}; "
                "lower optimizer.lr or check the data"
            )
        if self._validation_values:
            # The validation sets are small (40 temporal sequences), and one sample that blows up
            # can move their mean more than training does: the median shows the typical sample.
            values = self.gather_samples(torch.cat(self._validation_values))
            # Every rank holds the gathered values: sync_dist averages equal numbers (and keeps DDP quiet).
            median = values.double().median().item()
            self.log(VALIDATION_MEDIAN, median, sync_dist=True)
            self.step_plateau_schedule(median)
        self.log_images(self.validation_images)
        self.log_meshes(self.validation_meshes)

    def log_images(self, draw) -> None:
        """Put the pictures {tag: RGB} of `draw()` in TensorBoard at this step, drawn on rank 0 only."""
        experiment = getattr(self.logger, "experiment", None)
        if not self.trainer.is_global_zero or not hasattr(experiment, "add_image"):
            return
        for tag, image in draw().items():
            experiment.add_image(tag, image, self.global_step, dataformats="HWC")

    def log_meshes(self, draw) -> None:
        """Put the meshes of `draw()` in TensorBoard's mesh plugin at this step, on rank 0 only."""
        experiment = getattr(self.logger, "experiment", None)
        if not self.trainer.is_global_zero or not hasattr(experiment, "add_mesh"):
            return
        for tag, (V, F, colours) in draw().items():
            experiment.add_mesh(
                tag,
                vertices=torch.as_tensor(V, dtype=torch.float32)[None],
                colors=torch.as_tensor(np.round(255 * np.clip(colours, 0, 1)), dtype=torch.uint8)[None],
                faces=torch.as_tensor(F, dtype=torch.int32)[None],
                global_step=self.global_step,
            )

    # The test's own random draws (the VAE's posterior sample) start from this seed, so that
    # `sn.evaluate <run>` reproduces the run's test and evaluations of one run compare.
    TEST_SEED = 0

    def on_test_epoch_start(self) -> None:
        self._test_values = []
        torch.manual_seed(self.TEST_SEED)

    def test_step(self, batch, batch_idx: int) -> None:
        self.record_test(*self.evaluate(batch))

    def record_test(self, metric: torch.Tensor, terms: Mapping[str, torch.Tensor]) -> None:
        """Keep a test batch's per-sample metric and terms for the statistics of on_test_epoch_end."""
        values = {"": metric, **terms}
        self._test_values.append({name: value.detach() for name, value in values.items()})

    def gather_samples(self, values: torch.Tensor) -> torch.Tensor:
        """Per-sample values of every rank, concatenated: the ranks may hold different numbers of
        test samples (each sample is on exactly one), so each is padded to the largest for
        all_gather and cut back after."""
        if self.trainer.world_size == 1:
            return values
        counts = self.all_gather(torch.tensor(len(values), device=values.device)).reshape(-1).tolist()
        padded = values.new_zeros((max(counts), *values.shape[1:]))
        padded[: len(values)] = values
        gathered = self.all_gather(padded)
        return torch.cat([gathered[rank, :count] for rank, count in enumerate(counts)])

    def on_test_epoch_end(self) -> None:
        for name in self._test_values[0]:
            values = self.gather_samples(torch.cat([step[name] for step in self._test_values])).reshape(-1)
            if not torch.isfinite(values).all():
                bad = int((~torch.isfinite(values)).sum())
                raise DivergedError(
                    f"the test {name or 'metric'} is not finite for {bad} of {len(values)} "
                    f"samples after {self.global_step} steps; lower optimizer.lr or check "
                    "the data"
                )
            prefix = f"test/{name}/" if name else "test/"
            for key, value in sample_statistics(values).items():
                # Every rank holds the gathered values, so no further reduction.
                if name and key == "count":
                    continue
                self.log(prefix + key, float(value))

    def test_report(self, logged: Mapping[str, float]) -> dict:
        """results.json's "test" entry from what trainer.test returned: the metric's statistics,
        and those of each term under "terms"."""
        stats = lambda prefix: {k: float(logged[prefix + k]) for k in ("mean", "std", "median", "p90")}  # noqa: E731
        terms = sorted({key.split("/")[1] for key in logged if key.count("/") == 2})
        report = {"metric": self.metric, **stats("test/"), "count": int(logged["test/count"])}
        if terms:
            report["terms"] = {name: stats(f"test/{name}/") for name in terms}
        return report

    def configure_optimizers(self):
        try:
            optimizer = instantiate(self.hparams.optimizer)(self.parameters())
        except ValueError as err:  # torch names the value, not the key
            keys = ", ".join(f"optimizer.{k}={v}" for k, v in self.hparams.optimizer.items() if not k.startswith("_"))
            raise ConfigError(f"the optimizer refuses its settings ({err}): check {keys}") from None
        schedule = instantiate(self.hparams.schedule)(optimizer)
        if isinstance(schedule, ReduceLROnPlateau):
            # Lightning steps a plateau schedule every `frequency` batches of an epoch, which need not
            # line up with the validations (every val_check_interval steps across epochs): the task
            # steps it after each validation instead, and Lightning keeps it in the checkpoints.
            never = 2**62
            return {
                "optimizer": optimizer,
                "lr_scheduler": {
                    "scheduler": schedule,
                    "interval": "step",
                    "frequency": never,
                    "monitor": PLATEAU_MONITOR,
                },
            }
        return {"optimizer": optimizer, "lr_scheduler": {"scheduler": schedule, "interval": "step"}}

    def step_plateau_schedule(self, median: float) -> None:
        """After a validation: a plateau schedule takes its median, and the rate it leaves is logged as
        `schedule/lr` (callback metrics), where conf/schedule/plateau.yaml's floor stops training."""
        schedule = self.lr_schedulers() if self._trainer is not None else None
        if isinstance(schedule, ReduceLROnPlateau):
            schedule.step(median)
            self.log("schedule/lr", float(schedule.optimizer.param_groups[0]["lr"]), sync_dist=True)
