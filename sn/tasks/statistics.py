"""BatchNorm's running statistics recomputed with the current weights ("precise BatchNorm"): the
plain average of every BatchNorm's batch statistics over N training batches, as a training-mode
forward without gradients would produce them.

Why: the running statistics are an exponential average over the last training steps (momentum
0.1, about the last 20), taken while the weights still moved. A network still descending can
leave them far from what its final weights produce, and an evaluation-mode test then measures
that lag, not the weights (docs/results/precise-batchnorm.md: a VAE quick run whose test negative ELBO
read 5e19 with running statistics and -691 with recomputed ones).

`PreciseBatchNorm` (conf/callbacks/default.yaml) does it at the end of training, before the final
checkpoint and the test, and around each validation; `sn.evaluate --recomputed-statistics N` does
it to a trained run's checkpoint. Both call `recompute_running_statistics`."""

from __future__ import annotations

import contextlib
import itertools
from collections.abc import Callable, Iterable

import lightning as L
import torch
from torch import nn

from sn.errors import ConfigError


def batch_norms(module: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm of `module`, in module order."""
    return [m for m in module.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


def _distributed_world() -> int:
    available = torch.distributed.is_available() and torch.distributed.is_initialized()
    return torch.distributed.get_world_size() if available else 1


def recompute_running_statistics(
    task,
    batches: Iterable,
    count: int,
    seed: int,
    context: Callable[[], contextlib.AbstractContextManager] = contextlib.nullcontext,
) -> int:
    """Replace every BatchNorm's running statistics of `task` by the plain average of its batch
    statistics over the first `count` of `batches` (in as many passes as that takes), computed with
    the task's weights: `task.loss` in training mode without gradients, at momentum None (a
    cumulative average), inside `context()` (the trainer's precision). The weights, the momenta,
    the train/eval mode and torch's random state stay as they were; returns the number of batches
    used on this process.

    Under torch.distributed each rank averages its own batches, and the ranks' averages are then
    combined weighted by their batch counts: the plain average over every rank's batches, as one
    process over all of them would compute it."""
    if count < 1:
        raise ValueError(f"recompute_running_statistics needs count >= 1, got {count}")
    norms = batch_norms(task)
    momenta = {m: m.momentum for m in norms}
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    device = next(task.parameters()).device
    was_training = task.training
    task.train()
    used = 0
    # Forked: what a task samples in training (the VAE's posterior draw) must not move the run's
    # own random stream, so that training goes on as it would have without this.
    with torch.random.fork_rng(devices=[device] if device.type == "cuda" else []):
        torch.manual_seed(seed)
        try:
            with torch.no_grad(), context():
                while used < count:  # more passes than one where count exceeds the loader
                    before = used
                    for batch in itertools.islice(batches, count - used):
                        task.loss(batch.to(device))
                        used += 1
                    if used == before:
                        break
        finally:
            for m, momentum in momenta.items():
                m.momentum = momentum
            task.train(was_training)
    if _distributed_world() > 1:
        _average_over_ranks(norms, used, device)
    elif used == 0:
        raise ConfigError("recomputing BatchNorm's statistics: the training loader gave no batch")
    return used


def _average_over_ranks(norms, used: int, device: torch.device) -> None:
    """Each norm's statistics as the batch-count-weighted average of every rank's."""
    total = torch.tensor(float(used), device=device, dtype=torch.float64)
    torch.distributed.all_reduce(total)
    if total.item() == 0:
        raise ConfigError("recomputing BatchNorm's statistics: no rank's training loader gave a batch")
    for norm in norms:
        for statistic in (norm.running_mean, norm.running_var):
            weighted = statistic.double() * used
            torch.distributed.all_reduce(weighted)
            statistic.copy_(weighted / total)


def running_statistics(task) -> list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]]:
    """A copy of every BatchNorm's running mean, variance and batch count, for `restore_statistics`."""
    return [(m.running_mean.clone(), m.running_var.clone(), m.num_batches_tracked.clone()) for m in batch_norms(task)]


def restore_statistics(task, saved) -> None:
    for m, (mean, var, tracked) in zip(batch_norms(task), saved, strict=True):
        m.running_mean.copy_(mean)
        m.running_var.copy_(var)
        m.num_batches_tracked.copy_(tracked)


class PreciseBatchNorm(L.Callback):
    """Precise BatchNorm in training (see the module's docstring):

    - `final_batches` > 0: at the end of training, before the final checkpoint and the test, every
      BatchNorm's running statistics are recomputed with the final weights over that many training
      batches; the checkpoint and the test hold them. 0: the running statistics of training (the
      paper's protocol).
    - `validation_batches` > 0: before each validation the same over that many batches, so that
      the validation curves (sn.tasks.curves) read the weights of that step; the running statistics of training
      are put back after it, so training goes on exactly as without it. 0: validate with the
      running statistics.

    The batches come from the data module's `statistics_loader` (this process's share under DDP),
    drawn with `seed`."""

    def __init__(self, final_batches: int = 100, validation_batches: int = 10, seed: int = 0):
        for key, value in (("final_batches", final_batches), ("validation_batches", validation_batches)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 0:
                raise ConfigError(
                    f"callbacks.precise_batchnorm.{key}={value!r}: give a number of training batches >= 0 "
                    "(0 keeps BatchNorm's running statistics)"
                )
        self.final_batches, self.validation_batches, self.seed = final_batches, validation_batches, seed
        self._saved = None
        # Each setting the run trained with, from the step it began at: a resume in place may change
        # them (sn.resume), and the checkpoint keeps the earlier ones.
        self.settings: list[dict] = []

    def _setting(self) -> dict:
        return {"final_batches": self.final_batches, "validation_batches": self.validation_batches, "seed": self.seed}

    def on_train_start(self, trainer, pl_module) -> None:
        if not self.settings or {k: self.settings[-1].get(k) for k in self._setting()} != self._setting():
            self.settings.append({"from_step": trainer.global_step, **self._setting()})

    def state_dict(self) -> dict:
        return {"settings": self.settings}

    def load_state_dict(self, state_dict: dict) -> None:
        self.settings = [dict(setting) for setting in state_dict.get("settings", [])]

    def record(self) -> dict:
        """What results.json says of the statistics that the test used, and of each setting the
        run's validations used (`settings`, more than one where a resume changed it)."""
        return {
            "test": "recomputed" if self.final_batches else "running",
            "final_batches": self.final_batches,
            "validation_batches": self.validation_batches,
            "settings": self.settings or [{"from_step": 0, **self._setting()}],
        }

    def _recompute(self, trainer, pl_module, count: int) -> None:
        loader = trainer.datamodule.statistics_loader(self.seed, trainer.world_size, trainer.global_rank)
        recompute_running_statistics(pl_module, loader, count, self.seed, trainer.precision_plugin.forward_context)

    def on_validation_start(self, trainer, pl_module) -> None:
        if not self.validation_batches or trainer.sanity_checking or trainer.state.fn != "fit":
            return
        self._saved = running_statistics(pl_module)
        self._recompute(trainer, pl_module, self.validation_batches)

    def on_validation_end(self, trainer, pl_module) -> None:
        self._restore(pl_module)

    def on_exception(self, trainer, pl_module, exception) -> None:
        # A SIGTERM between validation batches: the checkpoint saved on it (RunCheckpoints, ordered
        # after this) must hold the running statistics of training, not the validation's.
        self._restore(pl_module)

    def _restore(self, pl_module) -> None:
        if self._saved is not None:
            restore_statistics(pl_module, self._saved)
            self._saved = None

    def on_train_end(self, trainer, pl_module) -> None:
        if self.final_batches:
            self._recompute(trainer, pl_module, self.final_batches)
