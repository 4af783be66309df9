"""The task base class, on a task with two backbones (as the VAE's encoder and decoder)."""
import warnings

import numpy as np
import pytest
import torch

from sn.data.collate import mesh_operators, pack_meshes
from sn.nn import count_parameters
from sn.tasks.base import Task, sample_statistics
from sn.train import load_config


class EncoderDecoder(Task):
    """A test task: an encoder to `code` channels and a decoder back to the inputs' 3."""

    name, metric = "autoencoder", "squared error, sum per mesh"

    def __init__(self, code: int, model, optimizer, schedule):
        super().__init__(model, optimizer, schedule)
        self.encoder = self.build_backbone(3, code)
        self.decoder = self.build_backbone(code, 3)

    def loss(self, batch):
        meshes, x = batch
        return meshes.vertex_sum((self.decoder(self.encoder(x, meshes), meshes) - x).square()).sum(1)


def _configs(model="laplace"):
    cfg = load_config([f"model={model}", "model.depth=3", "model.width=8", "experiment=smoke"])
    plain = lambda node: {k: v for k, v in dict(node).items()}  # noqa: E731
    return dict(model=plain(cfg.model), optimizer=plain(cfg.optimizer), schedule={"_target_": "sn.tasks.schedules.constant",
                                                                                  "_partial_": True})


def test_two_backbones_are_counted_and_share_their_operators():
    task = EncoderDecoder(code=5, **_configs())
    summary = task.summary()
    encoder, decoder = count_parameters(task.encoder), count_parameters(task.decoder)
    assert encoder != decoder
    assert summary["backbones"] == {"encoder": encoder, "decoder": decoder}
    assert summary["params"] == encoder + decoder == count_parameters(task)
    assert (summary["model"], summary["depth"], summary["width"], summary["receptive_field"]) == ("laplace", 3, 8, 4)
    assert task.required_operators == ("laplacian",)
    assert task.hparams.code == 5 and task.hparams.model["name"] == "laplace"


def test_the_optimiser_and_schedule_come_from_their_groups():
    task = EncoderDecoder(code=4, **_configs())
    optimizers = task.configure_optimizers()
    adam = optimizers["optimizer"]
    assert isinstance(adam, torch.optim.Adam)
    assert (adam.defaults["lr"], adam.defaults["weight_decay"]) == (1e-3, 1e-5)
    assert sum(p.numel() for group in adam.param_groups for p in group["params"]) == count_parameters(task)
    assert optimizers["lr_scheduler"]["interval"] == "step"


def test_non_finite_loss_stops_training_with_the_fix(patches):
    task = EncoderDecoder(code=4, **_configs("mlp"))
    meshes = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches])
    x = torch.randn(meshes.num_vertices, 3)
    x[0, 0] = float("nan")
    with pytest.raises(FloatingPointError, match="lower optimizer.lr or check the data"):
        task.training_step((meshes, x), 0)


def test_sample_statistics():
    values = torch.arange(1.0, 11.0)
    stats = sample_statistics(values)
    assert stats == pytest.approx({"mean": 5.5, "std": float(np.std(np.arange(1, 11), ddof=1)), "median": 5.0,
                                   "p90": 9.1, "count": 10})


def test_sparse_warnings_are_silenced_only_where_they_arise(patches):
    """Packing says nothing, and leaves the process's warning filters as they were (importing
    sn once installed filters for the whole process)."""
    V, F = patches[0]
    filters = list(warnings.filters)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        pack_meshes([F], [len(V)], [mesh_operators(V, F, ("laplacian",))]).to(torch.float64)
        inner = list(warnings.filters)
    assert not [w for w in caught if "Sparse" in str(w.message)]
    assert inner[0][:2] == ("always", None), "a filter was left installed by packing"
    assert warnings.filters == filters
    assert not [f for f in warnings.filters if f[1] is not None and "Sparse" in f[1].pattern]
