"""Hydra entry point: `python -m sn.run task=temporal model=dirac [experiment=quick]`."""
from __future__ import annotations

import os
import signal
import sys

import hydra
from hydra.core.hydra_config import HydraConfig
from lightning.pytorch.utilities.exceptions import SIGTERMException
from omegaconf import DictConfig

from sn.errors import UserError
from sn.train import CONFIG_MODULE, train


@hydra.main(version_base="1.3", config_path=f"pkg://{CONFIG_MODULE}", config_name="config")
def main(cfg: DictConfig) -> float:
    output_dir = HydraConfig.get().runtime.output_dir
    try:
        results = train(cfg, output_dir)
    except SIGTERMException:
        # The checkpoint is saved (sn.train.RunCheckpoints); exit as a terminated process does.
        sys.exit(128 + signal.SIGTERM)
    except UserError as err:
        # The message names the key or file and the fix; the traceback would bury it.
        if os.environ.get("HYDRA_FULL_ERROR") == "1":
            raise
        print(f"error: {err}", file=sys.stderr)
        sys.exit(1)
    test = results["test"]
    print(f"{results['task']} / {results['model']}: test {test['metric']} = {test['mean']:.4g} "
          f"(std {test['std']:.4g}) over {test['count']} samples; results in {output_dir}/results.json")
    return test["mean"]


if __name__ == "__main__":
    main()
