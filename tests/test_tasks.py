"""The task base class, on a task with two backbones (as the VAE's encoder and decoder)."""

import os
import subprocess
import sys
import traceback

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from torch.utils._python_dispatch import TorchDispatchMode

from sn.data.collate import pack_meshes
from sn.nn import count_parameters
from sn.tasks.base import Task, sample_statistics
from sn.errors import ConfigError
from sn.config import load_config, model_names, task_names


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


def _configs(model="laplace", *overrides):
    cfg = load_config([f"model={model}", "model.depth=3", "model.width=8", "experiment=smoke", *overrides])
    plain = lambda node: OmegaConf.to_container(node, resolve=True)  # noqa: E731
    return dict(model=plain(cfg.model), optimizer=plain(cfg.optimizer), schedule=plain(cfg.schedule))


def test_two_backbones_are_counted_and_share_their_fields():
    task = EncoderDecoder(code=5, **_configs())
    summary = task.summary()
    encoder, decoder = count_parameters(task.encoder), count_parameters(task.decoder)
    assert encoder != decoder
    assert summary["backbones"] == {"encoder": encoder, "decoder": decoder}
    assert summary["params"] == encoder + decoder == count_parameters(task)
    assert (summary["model"], summary["depth"], summary["width"], summary["receptive_field"]) == ("laplace", 3, 8, 4)
    assert task.required_fields == ("laplacian",)
    assert task.hparams.code == 5 and task.hparams.model["name"] == "laplace"


def test_the_optimiser_and_schedule_come_from_their_groups():
    # The paper's schedule at 110 steps: constant for 60, then halved every 10.
    task = EncoderDecoder(code=4, **_configs("laplace", "schedule=paper", "trainer.max_steps=110"))
    optimizers = task.configure_optimizers()
    adam = optimizers["optimizer"]
    assert isinstance(adam, torch.optim.Adam)
    assert (adam.defaults["lr"], adam.defaults["weight_decay"]) == (1e-3, 1e-5)
    assert sum(p.numel() for group in adam.param_groups for p in group["params"]) == count_parameters(task)
    assert optimizers["lr_scheduler"]["interval"] == "step"
    factor = optimizers["lr_scheduler"]["scheduler"].lr_lambdas[0]
    assert [factor(s) for s in (0, 59, 60, 69, 70, 109)] == [1, 1, 0.5, 0.5, 0.25, 2**-5]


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
    assert stats == pytest.approx(
        {"mean": 5.5, "std": float(np.std(np.arange(1, 11), ddof=1)), "median": 5.0, "p90": 9.1, "count": 10}
    )


def test_sparse_warnings_are_silenced_only_where_they_arise(tmp_path):
    """In a fresh process (torch warns once per process), with every warning an error:
    importing sn installs no filter for the whole process, and packing and moving batches
    says nothing and leaves the filters as they were."""
    script = tmp_path / "pack.py"
    script.write_text(
        "import warnings\n"
        "import torch\n"
        "from sn.data.collate import pack_meshes\n"
        "from sn.geometry.fields import mesh_fields\n"
        "from sn.geometry.mesh import grid_mesh\n"
        "assert not [f for f in warnings.filters if f[1] is not None and 'Sparse' in f[1].pattern]\n"
        "before = list(warnings.filters)\n"
        "V, F = grid_mesh(6)\n"
        "pack_meshes([F], [len(V)], [mesh_fields(V, F, ('laplacian', 'dirac'))]).to(torch.float64)\n"
        "assert warnings.filters == before, 'packing changed the warning filters'\n"
        "torch.sparse_csr_tensor(torch.tensor([0, 1]), torch.tensor([0]), torch.tensor([1.0]), (1, 1))\n"
    )
    done = subprocess.run(
        [sys.executable, "-W", "error::UserWarning", str(script)], capture_output=True, text=True, timeout=120
    )
    # Packing passed; torch's own warning, outside packing, is still raised (as an error here).
    assert "UserWarning: Sparse" in done.stderr, done.stderr[-2000:]
    assert done.stderr.count("Traceback") == 1 and "line 11" in done.stderr, done.stderr[-2000:]


def test_a_task_given_a_data_module_without_what_it_reads_names_the_missing_parts():
    from sn.data.temporal import TemporalDataModule
    from sn.tasks.correspondence import SiameseCorrespondence
    from sn.tasks.temporal import TemporalPredictor
    from sn.tasks.vae import HeightFieldVAE

    temporal = TemporalDataModule(train_sources=["camel"], test_sources=["dino"], condition_frames=2, predict_frames=3)
    TemporalPredictor.check_data(temporal)
    with pytest.raises(ConfigError, match=r"the vae task reads height of its data module, and TemporalDataModule"):
        HeightFieldVAE.check_data(temporal)
    with pytest.raises(ConfigError, match=r"holdout, remeshed, shape_set, split_shapes, store, test_rotation"):
        SiameseCorrespondence.check_data(temporal)


class _TensorsFromPythonData(TorchDispatchMode):
    """Records where a tensor is made from Python data (torch.tensor, Tensor.new_tensor)."""

    def __init__(self):
        super().__init__()
        self.made = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in (torch.ops.aten.lift_fresh.default, torch.ops.aten.lift_fresh_copy.default):
            ours = [f for f in traceback.extract_stack() if f"{os.sep}sn{os.sep}" in f.filename]
            self.made.append(f"{ours[-1].filename}:{ours[-1].lineno}" if ours else "outside sn")
        return func(*args, **(kwargs or {}))


@pytest.mark.parametrize("model", model_names())
@pytest.mark.parametrize("task", task_names())
def test_a_training_step_makes_no_tensor_from_python_data(task, model, patches):
    # On CUDA each such tensor is a blocking host-to-device copy, which waits for the stream: the
    # per-mesh counts that broadcasting and the per-mesh BatchNorm need travel with the batch.
    from conftest import net_and_batch

    net, batch, _ = net_and_batch(task, model, patches, meshes=4)
    made = _TensorsFromPythonData()
    with made:
        net.loss(batch).mean().backward()
    assert not made.made, made.made
