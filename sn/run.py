"""Hydra entry point: `python -m sn.run task=temporal model=dirac [experiment=quick]`."""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from hydra.types import RunMode
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig

from sn.errors import UserError
from sn.train import CONFIG_MODULE, register_resolvers, train

log = logging.getLogger("sn")
# Before @hydra.main composes the config (also in a submitit job, which imports this module).
register_resolvers()


def run_log_handlers() -> list[logging.FileHandler]:
    """The handlers of Hydra's job logging that write the run folder's run.log."""
    return [h for h in logging.getLogger().handlers if isinstance(h, logging.FileHandler)]


def log_to_run_file() -> None:
    """Lightning's messages into run.log as well: Hydra's job logging writes the root logger's
    records there, but Lightning's logger does not pass its records up."""
    lightning = logging.getLogger("lightning.pytorch")
    for handler in run_log_handlers():
        if handler not in lightning.handlers:
            lightning.addHandler(handler)


@hydra.main(version_base="1.3", config_path=f"pkg://{CONFIG_MODULE}", config_name="config")
def main(cfg: DictConfig) -> float:
    output_dir = HydraConfig.get().runtime.output_dir
    log_to_run_file()
    log.info(f"run folder {output_dir}; its resolved config is .hydra/config.yaml there")
    try:
        results = train(cfg, output_dir)
    except SIGTERMException:
        # The checkpoint is saved (sn.train.RunCheckpoints); exit as a terminated process does.
        sys.exit(128 + signal.SIGTERM)
    except Exception as err:
        # A failed run says so in its folder, for whoever reads the sweep later; a failed resume in
        # place in its own .hydra/resume-<n>/, so that the run's state stays what its checkpoint says.
        failure = {"error": type(err).__name__, "message": str(err)}
        subdir = HydraConfig.get().output_subdir or ""
        folder = Path(output_dir) / subdir if subdir.startswith(".hydra/resume-") else Path(output_dir)
        (folder / "failed.json").write_text(json.dumps(failure, indent=2) + "\n")
        # Into run.log only: the console gets the message below, or the traceback.
        record = log.makeRecord(
            log.name,
            logging.ERROR,
            __file__,
            0,
            f"{failure['error']}: {err}",
            None,
            None if isinstance(err, UserError) else sys.exc_info(),
        )
        for handler in run_log_handlers():
            handler.handle(record)
        # In a sweep the launcher records the failure and runs the other jobs; alone, a user
        # error's message names the key or file and the fix, and a traceback would bury it.
        multirun = HydraConfig.get().mode == RunMode.MULTIRUN
        if multirun or not isinstance(err, UserError) or os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    test = results["test"]
    log.info(
        f"{results['task']} / {results['model']}: test {test['metric']} = {test['mean']:.4g} "
        f"(std {test['std']:.4g}) over {test['count']} samples; results in {output_dir}/results.json"
    )
    return test["mean"]


if __name__ == "__main__":
    main()
