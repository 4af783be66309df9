import numpy as np
import pytest
import torch
import trimesh

from sn.data.cache import CacheError
from sn.data.temporal import TemporalDataModule
from sn.geometry import MeshError, dirac, laplacian


def _module(cache_dir, **overrides):
    settings = dict(train_sources=["camel"], test_sources=["dino"], train_sequences=6, test_sequences=2,
                    val_fraction=0.34, batch_size=2, num_workers=0, generation_workers=2,
                    simulation={"frames": 42}, cache_dir=str(cache_dir), operators=("laplacian", "dirac", "dirac_adj"))
    settings.update(overrides)
    return TemporalDataModule(**settings)


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    dm = _module(cache)
    dm.prepare_data()
    dm.setup()
    return dm, cache


def test_splits_are_disjoint_and_test_uses_held_out_sources(prepared):
    dm, _ = prepared
    train, val, test = dm.datasets["train"], dm.datasets["val"], dm.datasets["test"]
    assert len(train) == 4 and len(val) == 2 and len(test) == 2
    assert not set(train.indices) & set(val.indices)
    assert train.arrays is val.arrays and test.arrays is not train.arrays
    # Each store was generated from its own split's sources only.
    assert dm._request("train").path.name.startswith("train-")
    assert [name for name, _, _ in dm._sources("test")] == ["dino"]


def test_batches_pack_inputs_targets_and_operators(prepared):
    dm, _ = prepared
    batch = next(iter(dm.train_dataloader()))
    sample = dm.datasets["train"]
    i = sample.indices[0]
    meshes = batch.meshes
    assert meshes.num_meshes == 2
    n = meshes.num_vertices
    assert batch.inputs.shape == (n, 6) and batch.targets.shape == (n, 120)
    assert meshes.laplacian.shape == (n, n)
    assert meshes.dirac.shape == (4 * meshes.num_faces, 4 * n)
    assert meshes.dirac_adj.shape == (4 * n, 4 * meshes.num_faces)
    # Targets are offsets of frames 2..41 from frame 1; inputs are frames 0 and 1.
    one = sample[0]
    v0, v1 = sample.arrays["vertex_offsets"][i:i + 2]
    frames = np.asarray(sample.arrays["frames"][v0:v1])
    np.testing.assert_allclose(one["inputs"], np.concatenate([frames[:, 0], frames[:, 1]], axis=1))
    np.testing.assert_allclose(one["targets"].reshape(-1, 40, 3), frames[:, 2:42] - frames[:, 1:2], atol=1e-6)
    # Operators are those of the last conditioning frame.
    L = laplacian(frames[:, 1].astype(np.float64), one["faces"])
    np.testing.assert_allclose(one["operators"]["laplacian"].toarray(), L.toarray(), rtol=1e-5, atol=1e-3)
    D, _ = dirac(frames[:, 1].astype(np.float64), one["faces"])
    np.testing.assert_allclose(one["operators"]["dirac"].toarray(), D.toarray(), rtol=1e-5, atol=1e-3)
    # The packed laplacian is block-diagonal: no entry couples two meshes.
    rows = torch.repeat_interleave(torch.arange(n), torch.diff(meshes.laplacian.matrix.crow_indices()))
    cols = meshes.laplacian.matrix.col_indices()
    assert torch.equal(meshes.vertex_mesh[rows], meshes.vertex_mesh[cols])


def test_cache_is_reused_and_a_changed_config_never_is(prepared):
    dm, cache = prepared
    path = dm._request("train").path
    stamp = (path / "manifest.json").stat().st_mtime_ns
    again = _module(cache)
    again.prepare_data()
    assert (path / "manifest.json").stat().st_mtime_ns == stamp
    for change in ({"rings": 12}, {"simulation": {"frames": 42, "ym": 1e-3}}, {"train_sequences": 5},
                   {"seed": 1}, {"train_sources": ["bull"]}, {"source_edge_length": 0.02}):
        other = _module(cache, **change)
        assert other._request("train").path != path, change


def test_corrupted_cache_is_refused_with_the_fix(prepared, tmp_path):
    dm, cache = prepared
    path = dm._request("test").path
    frames = path / "frames.npy"
    original = frames.read_bytes()
    try:
        data = bytearray(original)
        data[-3] ^= 0x55
        frames.write_bytes(bytes(data))
        with pytest.raises(CacheError, match=f"delete {path}"):
            _module(cache).setup()
    finally:
        frames.write_bytes(original)


def test_user_mesh_folder_replaces_the_cgal_archive(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=4).export(folder / "ball.obj")
    trimesh.creation.capsule(height=1.0, radius=0.4, count=[48, 48]).export(folder / "pill.ply")
    dm = _module(tmp_path / "cache", source_folder=str(folder), train_sources=["ball"], test_sources=["pill"],
                 rings=8, patch_vertices=150, min_patch_vertices=60)
    dm.prepare_data()
    dm.setup()
    batch = next(iter(dm.test_dataloader()))
    assert batch.inputs.shape[1] == 6 and 60 <= batch.meshes.vertex_counts[0] <= 160
    with pytest.raises(MeshError, match="no mesh named 'cube'"):
        _module(tmp_path / "cache", source_folder=str(folder), train_sources=["cube"], test_sources=["pill"]
                ).prepare_data()


def test_swapping_two_source_files_never_reuses_the_prepared_sources(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    ball, pill = folder / "ball.obj", folder / "pill.obj"
    trimesh.creation.icosphere(subdivisions=3).export(ball)
    trimesh.creation.capsule(height=1.0, radius=0.4, count=[24, 24]).export(pill)
    trimesh.creation.box().export(folder / "box.obj")
    settings = dict(source_folder=str(folder), train_sources=["ball", "pill"], test_sources=["box"],
                    source_edge_length=None)
    before = _module(tmp_path / "cache", **settings)._request("train").path
    contents = ball.read_bytes(), pill.read_bytes()
    ball.write_bytes(contents[1])
    pill.write_bytes(contents[0])
    assert _module(tmp_path / "cache", **settings)._request("train").path != before


def test_overlapping_sources_are_refused(tmp_path):
    with pytest.raises(ValueError, match="disjoint"):
        _module(tmp_path, train_sources=["camel", "dino"], test_sources=["dino"])
