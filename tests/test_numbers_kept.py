"""The four models' numbers, kept: for each task's smoke data and each model, the parameter count,
and the loss and gradient norm of the first training batch at the seeded initialisation. Recorded
on 2026-12-21 (a 2-core AMD EPYC, torch 2.13 CPU, 2 threads) at 8da6b69, before the operator
redesign of issue 35; after it, all sixteen were the same to every digit. A change to how blocks,
operators, batches or data are built that moves them fails here; a change meant to move them
records new numbers here, with the reason.

No optimiser step is taken: a smoke run's test metric after its few Adam steps differed between
1 and 2 threads, which sum in another order, by up to a factor of 2.8 (classification PointCloud:
3.36 against 1.22). The first batch's numbers differed by at most 1e-5 (loss) and 7.4e-4
(gradient norm) between 1 and 2 threads, hence the tolerances, except for the classifier's
models with pooled or operator channels: on the few smoke shapes of a batch their BatchNorm
channels have a variance near zero, and 1 against 2 threads moved their gradient norms up to
7-fold and their losses by up to 0.9 %. Those keep their parameter counts here; their training
is covered by the classification tests."""

import pytest
import torch

from sn.config import build_data, build_task, load_config

# task/model: (parameters, first-batch loss, its gradient's norm)
RECORDED = {
    "temporal/mlp": (519_672, 10666.55078125, 53588.82349436872),
    "temporal/pointcloud": (1_018_872, 10159.26953125, 238484.0369874973),
    "temporal/laplace": (1_018_872, 9123.19921875, 121660.33901755804),
    "temporal/dirac": (1_018_872, 10333.0615234375, 74499.65401141407),
    "correspondence/mlp": (520_320, 11.94918441772461, 188.77117599275633),
    "correspondence/pointcloud": (1_019_520, 4.884326934814453, 1948.5345118947328),
    "correspondence/laplace": (1_019_520, 12.769739151000977, 27842.69689973059),
    "correspondence/dirac": (1_019_520, 10.00934886932373, 946.8967210685851),
    "vae/mlp": (392_268, 1729.1087646484375, 4869.282501470729),
    "vae/pointcloud": (725_068, 1631.2021484375, 13880.144509637681),
    "vae/laplace": (725_068, 1730.7320556640625, 5995.842991622046),
    "vae/dirac": (725_068, 1752.276123046875, 6257.618612133939),
    "classification/mlp": (520_707, 1.1172492504119873, 1.1175441307813134),
    "classification/pointcloud": (1_019_907, 1.1199748516082764, 9748545.418268586),
    "classification/laplace": (1_019_907, 1.0982716083526611, 2161.722822796138),
    "classification/dirac": (1_019_907, 1.0933732986450195, 1769981.1385970984),
}
ILL_CONDITIONED = {"classification/pointcloud", "classification/laplace", "classification/dirac"}
# The data each task's numbers were recorded on, where its default has moved since: the falls'
# stiffness went from 0.01 to libigl's 1 (issue 47 §3), which changes the targets, not the code.
RECORDED_DATA = {"temporal": ["data.simulation.ym=0.01"]}


def first_batch_numbers(task_name: str, model: str, cache_dir) -> tuple[int, float, float]:
    overrides = [
        f"task={task_name}",
        f"model={model}",
        "experiment=smoke",
        f"data.cache_dir={cache_dir}",
        *RECORDED_DATA.get(task_name, []),
    ]
    cfg = load_config(overrides)
    torch.manual_seed(cfg.seed)
    task = build_task(cfg)
    data = build_data(cfg, task)
    data.prepare_data()
    data.setup()
    train = data.datasets["train"]
    batch = data.collate([train[i] for i in range(cfg.data.batch_size)])
    task.train()
    torch.manual_seed(cfg.seed)  # the VAE draws from its posterior
    loss = task.loss(batch).mean()
    loss.backward()
    grad = torch.sqrt(sum((p.grad.double() ** 2).sum() for p in task.parameters() if p.grad is not None))
    params = sum(p.numel() for p in task.parameters() if p.requires_grad)
    return params, float(loss), float(grad)


@pytest.mark.parametrize(
    "run",
    [name if name.startswith("temporal/") else pytest.param(name, marks=pytest.mark.slow) for name in RECORDED],
)
def test_each_models_first_batch_numbers_are_the_recorded_ones(run, cache_dir):
    params, loss, grad = first_batch_numbers(*run.split("/"), cache_dir)
    assert params == RECORDED[run][0]
    if run not in ILL_CONDITIONED:
        assert (loss, grad) == (pytest.approx(RECORDED[run][1], rel=1e-4), pytest.approx(RECORDED[run][2], rel=1e-2))
