"""Hydra entry point: `python -m sn.run task=temporal model=dirac [experiment=quick]`."""
from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from sn.train import train


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    results = train(cfg, HydraConfig.get().runtime.output_dir)
    return results["test"]["mean"]


if __name__ == "__main__":
    main()
