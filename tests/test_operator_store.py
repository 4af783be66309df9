"""The operators of fixed meshes are computed once, into a store keyed by the meshes, and read back
at every draw; draws that make a new mesh compute their own."""
from dataclasses import fields

import numpy as np
import pytest

import sn.data.operators
import sn.data.shapes
import sn.data.temporal
from sn.batch import MeshBatch
from sn.data.collate import pack_meshes
from sn.data.operators import OPERATOR_NAMES, fixed_mesh_operators, mesh_operators
from sn.nn import OPERATORS
from sn.train import build_data, build_task, load_config


def _refuse(*args, **kwargs):
    raise RuntimeError("an operator was computed")


def _same(a, b) -> bool:
    return a.shape == b.shape and abs(a - b).max() == 0


def test_the_registry_fills_every_batch_field_that_a_block_reads(patches):
    needed = {name for op in OPERATORS.values() for name in op.needs}
    carried = {f.name for f in fields(MeshBatch) if "SparseOperator" in str(f.type)}
    assert needed == carried == set(OPERATOR_NAMES)
    batch = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches],
                        [mesh_operators(V, F, OPERATOR_NAMES) for V, F in patches])
    assert isinstance(batch, MeshBatch) and all(getattr(batch, name) is not None for name in OPERATOR_NAMES)
    with pytest.raises(ValueError, match="unknown operators"):
        mesh_operators(*patches[0], ["laplace"])


def test_fixed_mesh_operators_are_computed_once_per_mesh_and_keyed_by_the_meshes(patches, tmp_path, monkeypatch):
    stored = fixed_mesh_operators(tmp_path, patches, OPERATOR_NAMES, "patches")
    assert len(stored) == len(patches)
    for k, (V, F) in enumerate(patches):
        fresh = mesh_operators(V, F, OPERATOR_NAMES)
        assert all(_same(stored[k][name], fresh[name]) for name in OPERATOR_NAMES)
    monkeypatch.setattr(sn.data.operators, "mesh_operators", _refuse)
    again = fixed_mesh_operators(tmp_path, patches, OPERATOR_NAMES, "patches")  # read back, nothing computed
    assert _same(again[2]["dirac_adj"], stored[2]["dirac_adj"])
    V, F = patches[1]
    bent = V.copy()
    bent[0, 2] += 1e-3
    with pytest.raises(RuntimeError, match="computed"):  # a moved vertex is another store
        fixed_mesh_operators(tmp_path, [patches[0], (bent, F), patches[2]], OPERATOR_NAMES, "patches")
    with pytest.raises(RuntimeError, match="computed"):  # and so are other operators
        fixed_mesh_operators(tmp_path, patches, ("laplacian",), "patches")
    assert fixed_mesh_operators(tmp_path, patches, (), "patches") is None


def _shapes_operators(sample):
    return [(shape["positions"], shape["faces"], shape["operators"]) for shape in
            ((sample["source"], sample["target"]) if "source" in sample else (sample,))]


READS = {  # task: (how a sample's meshes and operators are read, the splits whose draws are fixed)
    "temporal": (lambda s: [(s["last_frame"], s["faces"], s["operators"])], ("train", "val", "test")),
    "correspondence": (_shapes_operators, ("val", "test")),
    "classification": (_shapes_operators, ("train", "val", "test")),
}


@pytest.mark.parametrize("task", sorted(READS))
def test_every_fixed_mesh_of_a_task_reads_its_stored_operators(task, cache_dir, monkeypatch):
    overrides = [f"task={task}", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    if task == "correspondence":  # a fixed test motion: the store holds the turned shapes' operators
        overrides += ["data.test_rotation=so3", "data.augment.rotation=so3"]
    cfg = load_config(overrides)
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    datamodule.setup()
    read, fixed = READS[task]
    for module in (sn.data.temporal, sn.data.shapes):
        monkeypatch.setattr(module, "mesh_operators", _refuse)
    for split in fixed:
        sample = datamodule.datasets[split][0]
        for V, F, operators in read(sample):
            fresh = sn.data.operators.mesh_operators(V.astype(np.float64), F, operators)
            assert operators.keys() == {"dirac", "dirac_adj"}
            assert all(abs(operators[n] - fresh[n]).max() <= 1e-6 * abs(fresh[n]).max() for n in operators)
    if task == "correspondence":  # each training draw turns the shapes anew: it computes their operators
        with pytest.raises(RuntimeError, match="computed"):
            datamodule.datasets["train"][0]
