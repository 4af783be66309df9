"""The four models' numbers, kept: each task's smoke run of each model, recorded on 2026-12-21
(a 2-core AMD EPYC, torch 2.13 CPU) before the operator redesign of issue 35. A change to how
blocks, operators, batches or data are built that moves a model's parameter count or its test
metric fails here; a change meant to move them records new numbers here, with the reason.

The tolerance (1e-4 relative) allows for other CPUs' float rounding (another vector width sums
in another order), not for a changed computation: two models of one task differ by 0.5 % at the
least (temporal MLP and Dirac)."""

import pytest

from sn.train import load_config, train

# task/model: (parameters, test mean, test median)
RECORDED = {
    "temporal/mlp": (519_672, 6645.13525390625, 5385.70361328125),
    "temporal/pointcloud": (1_018_872, 14800.3681640625, 9371.93359375),
    "temporal/laplace": (1_018_872, 6877.27197265625, 6229.24853515625),
    "temporal/dirac": (1_018_872, 6610.341796875, 5647.80517578125),
    "correspondence/mlp": (520_320, 0.1729380041360855, 0.16389794647693634),
    "correspondence/pointcloud": (1_019_520, 0.4227125644683838, 0.3588634133338928),
    "correspondence/laplace": (1_019_520, 0.38571012020111084, 0.3056645691394806),
    "correspondence/dirac": (1_019_520, 0.371600866317749, 0.28296881914138794),
    "vae/mlp": (392_268, 1635.451416015625, 1573.7501220703125),
    "vae/pointcloud": (725_068, 5921.00146484375, 3586.695068359375),
    "vae/laplace": (725_068, 1918.5059814453125, 1906.84912109375),
    "vae/dirac": (725_068, 2036.2724609375, 1924.95703125),
    "classification/mlp": (520_707, 0.920372486114502, 0.796280562877655),
    "classification/pointcloud": (1_019_907, 3.360830783843994, 0.8113318085670471),
    "classification/laplace": (1_019_907, 1.2788028717041016, 0.4887155294418335),
    "classification/dirac": (1_019_907, 0.8189687132835388, 0.6266303062438965),
}


@pytest.mark.parametrize(
    "run",
    [name if name.startswith("temporal/") else pytest.param(name, marks=pytest.mark.slow) for name in RECORDED],
)
def test_each_models_smoke_numbers_are_the_recorded_ones(run, tmp_path, cache_dir):
    task, model = run.split("/")
    cfg = load_config([f"task={task}", f"model={model}", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    results = train(cfg, tmp_path)
    params, mean, median = RECORDED[run]
    assert results["params"] == params
    assert (results["test"]["mean"], results["test"]["median"]) == (
        pytest.approx(mean, rel=1e-4),
        pytest.approx(median, rel=1e-4),
    )
