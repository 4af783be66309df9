"""Hydra entry point: `python -m sn.run task=temporal model=dirac [experiment=quick]`."""
from __future__ import annotations

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from sn.train import train


@hydra.main(version_base="1.3", config_path="../conf", config_name="config")
def main(cfg: DictConfig) -> float:
    output_dir = HydraConfig.get().runtime.output_dir
    results = train(cfg, output_dir)
    test = results["test"]
    print(f"{results['model']}: test {test['metric']} = {test['mean']:.4g} (std {test['std']:.4g}) over "
          f"{test['sequences']} sequences; results in {output_dir}/results.json")
    return test["mean"]


if __name__ == "__main__":
    main()
