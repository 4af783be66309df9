"""The fields of fixed meshes are computed once, into a store keyed by the meshes, and read back
at every draw; draws that make a new mesh compute their own."""

import json
from pathlib import Path

import numpy as np
import pytest
import torch

import sn.data.field_store
import sn.data.meshmnist
import sn.data.shapes
import sn.data.temporal
from sn.batch import MeshBatch
from sn.data.cache import CacheError, store_key
from sn.data.cache import read_store as real_read
from sn.data.collate import pack_meshes
from sn.data.field_store import FixedMeshList, field_store_path, fixed_mesh_fields
from sn.geometry.fields import FIELD_FAMILIES, FieldFamily, mesh_fields, register_fields
from sn.nn import OPERATORS
from sn.config import build_data, build_task, load_config, task_names

FIELD_NAMES = tuple(FIELD_FAMILIES)


def _refuse(*args, **kwargs):
    raise RuntimeError("a field was computed")


def _same(a, b) -> bool:
    return a.shape == b.shape and abs(a - b).max() == 0


def test_the_registry_fills_every_batch_field_that_a_block_reads(patches):
    needed = {name for op in OPERATORS.values() for name in op.fields}
    assert needed == set(FIELD_NAMES)
    batch = pack_meshes(
        [F for _, F in patches],
        [len(V) for V, _ in patches],
        [mesh_fields(V, F, FIELD_NAMES) for V, F in patches],
    )
    assert isinstance(batch, MeshBatch) and set(batch.fields) == set(FIELD_NAMES)
    n = sum(len(V) for V, _ in patches)
    assert batch.field("laplacian").shape == (n, n)
    with pytest.raises(KeyError, match="carries no 'laplacian' field, only \\[\\]"):
        pack_meshes([F for _, F in patches], [len(V) for V, _ in patches]).field("laplacian")
    with pytest.raises(ValueError, match="unknown mesh fields"):
        mesh_fields(*patches[0], ["laplace"])


def _listed(meshes, *key):
    return FixedMeshList(key, len(meshes), lambda: list(meshes))


def _stored(directory, meshes, names):
    return fixed_mesh_fields(field_store_path(directory, meshes, names), meshes, names, "patches")


def test_fixed_mesh_fields_are_computed_once_per_mesh_and_keyed_by_the_meshes(patches, tmp_path, monkeypatch):
    stored = _stored(tmp_path, _listed(patches, "patches", 1), FIELD_NAMES)
    assert len(stored) == len(patches)
    for k, (V, F) in enumerate(patches):
        fresh = mesh_fields(V, F, FIELD_NAMES)
        assert all(_same(stored[k][name], fresh[name]) for name in FIELD_NAMES)
    monkeypatch.setattr(sn.data.field_store, "mesh_fields", _refuse)
    again = _stored(tmp_path, _listed(patches, "patches", 1), FIELD_NAMES)  # read back
    assert _same(again[2]["dirac_adj"], stored[2]["dirac_adj"])
    with pytest.raises(RuntimeError, match="computed"):  # another key is another store
        _stored(tmp_path, _listed(patches, "patches", 2), FIELD_NAMES)
    with pytest.raises(RuntimeError, match="computed"):  # and so are other fields
        _stored(tmp_path, _listed(patches, "patches", 1), ("laplacian",))
    assert _stored(tmp_path, _listed(patches, "patches", 1), ()) is None
    # A store that does not hold as many meshes as its key says is refused, naming it.
    path = field_store_path(tmp_path, _listed(patches, "patches", 1), FIELD_NAMES)
    with pytest.raises(CacheError, match="holds the fields of 3 meshes, its key says 2"):
        fixed_mesh_fields(path, _listed(patches[:2], "patches", 1), FIELD_NAMES, "patches")


def test_the_temporal_sets_are_keyed_by_their_stores_content(cache_dir, monkeypatch):
    # Keyed by the store's manifest (its arrays' checksums): training and validation share their
    # store and so their key; the test store holds other sequences, so another key.
    cfg = load_config(["task=temporal", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    read = []
    monkeypatch.setattr(
        sn.data.field_store, "read_store", lambda path, *args: read.append(path) or real_read(path, *args)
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

    sparse = [name for name in FIELD_NAMES if sp.issparse(mesh_fields(*patches[0], [name])[name])]
    assert {"laplacian", "dirac", "dirac_adj", "corner_incidence"} <= set(sparse)
    for name in sparse:
        blocks = [mesh_fields(V, F, [name])[name] for V, F in patches]
        assert _same(block_diagonal(blocks), sp.block_diag(blocks, format="csr"))


def test_per_face_and_per_vertex_geometry_is_packed_in_the_packed_rows_order(patches):
    names = ["corner_edges", "face_normals", "face_areas", "vertex_areas"]
    per_mesh = [mesh_fields(V, F, names) for V, F in patches]
    batch = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches], per_mesh)
    for name in names:
        packed = batch.field(name)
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
        batch.field("face_normals"), torch.nn.functional.normalize(normals, dim=1).float(), atol=1e-5, rtol=0
    )


def _shapes_fields(sample):
    return [
        (shape["positions"], shape["faces"], shape["fields"])
        for shape in ((sample["source"], sample["target"]) if "source" in sample else (sample,))
    ]


def _height_field_fields(sample):
    return [
        (sample["positions"], sample["faces"], sample["surface_fields"]),
        (sample["flat_positions"], sample["faces"], sample["flat_fields"]),
    ]


READS = {  # task: (how a sample's meshes and fields are read, the splits whose draws are fixed)
    "temporal": (lambda s: [(s["last_frame"], s["faces"], s["fields"])], ("train", "val", "test")),
    "correspondence": (_shapes_fields, ("val", "test")),
    "classification": (_shapes_fields, ("train", "val", "test")),
    # Training draws a new triangulation of each image (data.resample): its fields are computed.
    "vae": (_height_field_fields, ("val", "test")),
}
# How near the stored fields come to ones computed here from the sample's float32 positions: the
# height fields' stores are computed from their float64 heights, which float32 rounds by up to 1.3e-6
# of the largest entry.
TOLERANCE = {"vae": 5e-6}


def test_the_stored_fields_test_covers_every_task():
    assert set(READS) == set(task_names()), "add the new task's reader to READS"


@pytest.mark.parametrize("task", sorted(READS))
def test_every_fixed_mesh_of_a_task_reads_its_stored_fields(task, cache_dir, monkeypatch):
    overrides = [f"task={task}", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    if task == "correspondence":  # a fixed test motion: the store holds the turned shapes' fields
        overrides += ["data.test_rotation=so3", "data.augment.rotation=so3"]
    cfg = load_config(overrides)
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    datamodule.setup()
    read, fixed = READS[task]
    for module in (sn.data.temporal, sn.data.shapes, sn.data.meshmnist):
        monkeypatch.setattr(module, "mesh_fields", _refuse)
    for split in fixed:
        sample = datamodule.datasets[split][0]
        for V, F, fields in read(sample):
            fresh = mesh_fields(V.astype(np.float64), F, fields)
            assert fields.keys() == {"dirac", "dirac_adj"}
            assert all(
                abs(fields[n] - fresh[n]).max() <= TOLERANCE.get(task, 1e-6) * abs(fresh[n]).max() for n in fields
            )
    if task == "correspondence":  # each training draw turns the shapes anew: it computes their fields
        with pytest.raises(RuntimeError, match="computed"):
            datamodule.datasets["train"][0]


def test_a_store_written_before_fields_were_named_so_is_found_where_it_was():
    # The path that `operator_store_path` gave at e6e8c89, before the rename: a store computed then
    # is read, not recomputed (its folder and key still say "operators").
    meshes = FixedMeshList(("temporal test", "a1b2c3", 42), 3, list)
    path = field_store_path(Path("cache"), meshes, ("laplacian", "dirac", "dirac_adj"))
    assert path == Path("cache/operators/operators-ba1adc09cc9930ef0f1ec518")


def _vertex_degrees(V, F):
    """How many faces meet at each vertex, (n, 1): a field that no shipped operator reads."""
    return np.bincount(F.ravel(), minlength=len(V)).astype(np.float64)[:, None]


@pytest.fixture
def degree_operator(scratch_registries):
    """An operator with a field of its own, added as a newcomer's two files would add it: a family
    registered (as a file of sn.geometry.fields does) and an Operator subclass (as a file of
    sn.nn.operators does). Both registries are restored afterwards."""
    from sn.nn.operators import Operator

    register_fields(FieldFamily(("test_vertex_degrees",), _vertex_degrees))

    class Degrees(Operator):
        name, fields = "test_degrees", ("test_vertex_degrees",)

        def mix(self, x, meshes):
            return [x, meshes.field("test_vertex_degrees") * x]

    return Degrees


def test_an_operator_with_a_field_of_its_own_trains_from_its_own_files(degree_operator, cache_dir):
    overrides = ["task=temporal", "model=laplace", "model.pattern=[test_degrees]", "experiment=smoke"]
    cfg = load_config([*overrides, f"data.cache_dir={cache_dir}", "data.num_workers=0"])
    task = build_task(cfg)
    assert task.required_fields == ("test_vertex_degrees",)
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    batch = next(iter(datamodule.train_dataloader()))
    meshes = batch.meshes
    degrees = meshes.field("test_vertex_degrees")
    parts = zip(meshes.mesh_parts(), meshes.vertex_counts)
    expected = np.concatenate([_vertex_degrees(range(n), F.numpy()) for (_, F), n in parts])
    assert degrees.shape == (meshes.num_vertices, 1) and np.array_equal(degrees.numpy(), expected)
    loss = task.training_step(batch, 0)
    loss.backward()
    assert torch.isfinite(loss)


def test_an_operator_that_reads_an_unregistered_field_is_refused_when_defined(scratch_registries):
    from sn.nn.operators import Operator

    with pytest.raises(TypeError, match="operator 'test_typo' reads mesh fields \\['laplacan'\\] that no family"):

        class Typo(Operator):
            name, fields = "test_typo", ("laplacan",)
