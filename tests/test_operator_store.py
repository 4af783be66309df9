"""The operators of fixed meshes are computed once, into a store keyed by the meshes, and read back
at every draw; draws that make a new mesh compute their own."""

import json

import numpy as np
import pytest
import torch

import sn.data.meshmnist
import sn.data.operators
import sn.data.shapes
import sn.data.temporal
from sn.batch import MeshBatch
from sn.data.cache import CacheError, store_key
from sn.data.cache import read_store as real_read
from sn.data.collate import pack_meshes
from sn.data.operators import (
    OPERATOR_NAMES,
    FixedMeshList,
    fixed_mesh_operators,
    mesh_operators,
    operator_store_path,
)
from sn.nn import OPERATORS
from sn.config import build_data, build_task, load_config, task_names


def _refuse(*args, **kwargs):
    raise RuntimeError("an operator was computed")


def _same(a, b) -> bool:
    return a.shape == b.shape and abs(a - b).max() == 0


def test_the_registry_fills_every_batch_field_that_a_block_reads(patches):
    needed = {name for op in OPERATORS.values() for name in op.fields}
    assert needed == set(OPERATOR_NAMES)
    batch = pack_meshes(
        [F for _, F in patches],
        [len(V) for V, _ in patches],
        [mesh_operators(V, F, OPERATOR_NAMES) for V, F in patches],
    )
    assert isinstance(batch, MeshBatch) and set(batch.operators) == set(OPERATOR_NAMES)
    n = sum(len(V) for V, _ in patches)
    assert batch.operator("laplacian").shape == (n, n)
    with pytest.raises(KeyError, match="carries no 'laplacian' field, only \\[\\]"):
        pack_meshes([F for _, F in patches], [len(V) for V, _ in patches]).operator("laplacian")
    with pytest.raises(ValueError, match="unknown operators"):
        mesh_operators(*patches[0], ["laplace"])


def _listed(meshes, *key):
    return FixedMeshList(key, len(meshes), lambda: list(meshes))


def _stored(directory, meshes, names):
    return fixed_mesh_operators(operator_store_path(directory, meshes, names), meshes, names, "patches")


def test_fixed_mesh_operators_are_computed_once_per_mesh_and_keyed_by_the_meshes(patches, tmp_path, monkeypatch):
    stored = _stored(tmp_path, _listed(patches, "patches", 1), OPERATOR_NAMES)
    assert len(stored) == len(patches)
    for k, (V, F) in enumerate(patches):
        fresh = mesh_operators(V, F, OPERATOR_NAMES)
        assert all(_same(stored[k][name], fresh[name]) for name in OPERATOR_NAMES)
    monkeypatch.setattr(sn.data.operators, "mesh_operators", _refuse)
    again = _stored(tmp_path, _listed(patches, "patches", 1), OPERATOR_NAMES)  # read back
    assert _same(again[2]["dirac_adj"], stored[2]["dirac_adj"])
    with pytest.raises(RuntimeError, match="computed"):  # another key is another store
        _stored(tmp_path, _listed(patches, "patches", 2), OPERATOR_NAMES)
    with pytest.raises(RuntimeError, match="computed"):  # and so are other operators
        _stored(tmp_path, _listed(patches, "patches", 1), ("laplacian",))
    assert _stored(tmp_path, _listed(patches, "patches", 1), ()) is None
    # A store that does not hold as many meshes as its key says is refused, naming it.
    path = operator_store_path(tmp_path, _listed(patches, "patches", 1), OPERATOR_NAMES)
    with pytest.raises(CacheError, match="holds the operators of 3 meshes, its key says 2"):
        fixed_mesh_operators(path, _listed(patches[:2], "patches", 1), OPERATOR_NAMES, "patches")


def test_the_temporal_sets_are_keyed_by_their_stores_content(cache_dir, monkeypatch):
    # Keyed by the store's manifest (its arrays' checksums): training and validation share their
    # store and so their key; the test store holds other sequences, so another key.
    cfg = load_config(["task=temporal", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    read = []
    monkeypatch.setattr(
        sn.data.operators, "read_store", lambda path, *args: read.append(path) or real_read(path, *args)
    )
    datamodule.setup()
    assert len(read) == len(set(read)) == 2, "training and validation read their shared store once"
    key = {
        split: datamodule.datasets[split].fixed_meshes()["last conditioning frames"].key
        for split in ("train", "val", "test")
    }
    assert key["train"] == key["val"] != key["test"]
    manifest = json.loads((datamodule.split("test").path / "manifest.json").read_text())
    assert store_key(manifest) == key["test"][0]


def test_block_diagonal_packing_equals_scipys(patches):
    import scipy.sparse as sp

    from sn.data.collate import block_diagonal

    sparse = [name for name in OPERATOR_NAMES if sp.issparse(mesh_operators(*patches[0], [name])[name])]
    assert {"laplacian", "dirac", "dirac_adj", "corner_incidence"} <= set(sparse)
    for name in sparse:
        blocks = [mesh_operators(V, F, [name])[name] for V, F in patches]
        assert _same(block_diagonal(blocks), sp.block_diag(blocks, format="csr"))


def test_per_face_and_per_vertex_geometry_is_packed_in_the_packed_rows_order(patches):
    names = ["corner_edges", "face_normals", "face_areas", "vertex_areas"]
    per_mesh = [mesh_operators(V, F, names) for V, F in patches]
    batch = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches], per_mesh)
    for name in names:
        packed = batch.operator(name)
        assert packed.dtype == torch.float32
        start = 0
        for k, (V, F) in enumerate(patches):
            rows = len(V) if name == "vertex_areas" else len(F)
            assert np.array_equal(packed[start : start + rows].numpy(), per_mesh[k][name])
            start += rows
        assert start == len(packed)
    # The packed faces index the packed vertices, and each face's normal is that of its packed corners.
    V = torch.from_numpy(np.concatenate([V for V, _ in patches]))
    corners = V[batch.faces]
    normals = torch.linalg.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    torch.testing.assert_close(
        batch.operator("face_normals"), torch.nn.functional.normalize(normals, dim=1).float(), atol=1e-5, rtol=0
    )


def _shapes_operators(sample):
    return [
        (shape["positions"], shape["faces"], shape["operators"])
        for shape in ((sample["source"], sample["target"]) if "source" in sample else (sample,))
    ]


def _height_field_operators(sample):
    return [
        (sample["positions"], sample["faces"], sample["surface_operators"]),
        (sample["flat_positions"], sample["faces"], sample["flat_operators"]),
    ]


READS = {  # task: (how a sample's meshes and operators are read, the splits whose draws are fixed)
    "temporal": (lambda s: [(s["last_frame"], s["faces"], s["operators"])], ("train", "val", "test")),
    "correspondence": (_shapes_operators, ("val", "test")),
    "classification": (_shapes_operators, ("train", "val", "test")),
    # Training draws a new triangulation of each image (data.resample): its operators are computed.
    "vae": (_height_field_operators, ("val", "test")),
}
# How near the stored operators come to ones computed here from the sample's float32 positions: the
# height fields' stores are computed from their float64 heights, which float32 rounds by up to 1.3e-6
# of the largest entry.
TOLERANCE = {"vae": 5e-6}


def test_the_stored_operators_test_covers_every_task():
    assert set(READS) == set(task_names()), "add the new task's reader to READS"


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
    for module in (sn.data.temporal, sn.data.shapes, sn.data.meshmnist):
        monkeypatch.setattr(module, "mesh_operators", _refuse)
    for split in fixed:
        sample = datamodule.datasets[split][0]
        for V, F, operators in read(sample):
            fresh = sn.data.operators.mesh_operators(V.astype(np.float64), F, operators)
            assert operators.keys() == {"dirac", "dirac_adj"}
            assert all(
                abs(operators[n] - fresh[n]).max() <= TOLERANCE.get(task, 1e-6) * abs(fresh[n]).max() for n in operators
            )
    if task == "correspondence":  # each training draw turns the shapes anew: it computes their operators
        with pytest.raises(RuntimeError, match="computed"):
            datamodule.datasets["train"][0]
