"""Run checkpoints: where a run keeps its checkpoint, reading one safely (weights and plain
values only), and checking that one can resume a task."""

from __future__ import annotations

from pathlib import Path

import torch

from sn.errors import ConfigError, UserError
from sn.nn import with_declared_pattern
from sn.tasks.base import Task

CHECKPOINT = Path("checkpoints") / "last.ckpt"


class CheckpointError(UserError, RuntimeError):
    """A checkpoint that is damaged, or holds more than weights and plain values."""


def load_checkpoint(path: str | Path, mmap: bool = False) -> dict:
    """A checkpoint's contents, read with torch's weights-only unpickler: tensors and plain
    values only, so that a crafted file cannot run code. Our checkpoints hold nothing else."""
    import pickle

    try:
        return torch.load(path, map_location="cpu", weights_only=True, mmap=mmap)
    except pickle.UnpicklingError:
        # torch's own message suggests weights_only=False, the unsafe path: not repeated here.
        raise CheckpointError(
            f"{path} cannot be read as a checkpoint of this project: it holds objects that sn never "
            "writes (its checkpoints hold tensors and plain values only), so it was not made by sn or "
            "was changed since; it is not loaded"
        ) from None
    except Exception as err:  # noqa: BLE001 - torch raises several kinds for a bad file; each is the same error here
        first = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
        raise CheckpointError(
            f"{path} cannot be read as a checkpoint of this project (it is damaged or truncated): {first}"
        ) from None


def check_resumable(checkpoint: str | Path, task: Task, max_steps: int) -> None:
    """ConfigError unless the checkpoint exists, was trained with this model config, and stopped
    before `max_steps` (else the resume would train nothing and only test again)."""
    if not Path(checkpoint).is_file():
        raise ConfigError(f"resume={checkpoint}: no such checkpoint file")
    # Memory-mapped: only the hyperparameters are read here; Lightning loads the weights itself.
    saved = load_checkpoint(checkpoint, mmap=True)
    was = saved.get("hyper_parameters", {}).get("model")
    was = None if was is None else with_declared_pattern(dict(was))  # a run from before the models were configs
    now = dict(task.hparams.model)
    if was is not None and dict(was) != now:
        differ = sorted(k for k in set(was) | set(now) if was.get(k) != now.get(k))
        describe = lambda model: ", ".join(f"{k}={model.get(k)}" for k in differ)  # noqa: E731
        raise ConfigError(
            f"resume={checkpoint} was trained with model {describe(was)}, but the config asks for "
            f"model {describe(now)}; resume with the checkpoint's model settings"
        )
    check_fits(checkpoint, saved.get("state_dict", {}), task)
    step = saved.get("global_step")
    if isinstance(step, int) and max_steps <= step:
        raise ConfigError(
            f"resume={checkpoint} is at step {step}, so trainer.max_steps={max_steps} trains no further; "
            f"give trainer.max_steps above {step} to train on (sn.evaluate tests a checkpoint again)"
        )


def check_fits(checkpoint, weights: dict, task: Task) -> None:
    """ConfigError unless `weights` has the names and shapes of `task`'s own (a checkpoint of
    another task, or of other task settings, fails Lightning's loading deep in a traceback)."""
    own = {name: tuple(value.shape) for name, value in task.state_dict().items()}
    theirs = {name: tuple(getattr(value, "shape", ())) for name, value in weights.items()}
    differ = sorted(set(own) ^ set(theirs)) + sorted(n for n in set(own) & set(theirs) if own[n] != theirs[n])
    if differ:
        shown = ", ".join(
            f"{n} ({theirs.get(n, 'absent')} in the checkpoint, {own.get(n, 'absent')} here)" for n in differ[:3]
        )
        raise ConfigError(
            f"resume={checkpoint} holds the network of another task or task settings than "
            f"task={task.name} asks for: {shown}{' ...' if len(differ) > 3 else ''}; resume with the task "
            "and settings it was trained with"
        )
