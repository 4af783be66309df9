import numpy as np
import pytest
import torch
import trimesh
from conftest import temporal_module

import sn.data.falls
import sn.data.sources
from sn.data.cache import CacheError, read_store
from sn.data.temporal import TemporalDataModule
from sn.geometry import MeshError, dirac, laplacian
from sn.geometry.patches import PatchParams
from sn.geometry.simulate import FallParams, fall_sequence


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    cache = tmp_path_factory.mktemp("cache")
    dm = temporal_module(cache)
    dm.prepare_data()
    dm.setup()
    return dm, cache


def test_splits_are_disjoint_and_test_uses_held_out_sources(prepared):
    dm, _ = prepared
    train, val, test = dm.datasets["train"], dm.datasets["val"], dm.datasets["test"]
    assert len(train) == 4 and len(val) == 2 and len(test) == 2
    assert not set(train.indices) & set(val.indices)
    assert train.arrays is val.arrays and test.arrays is not train.arrays
    # Each store holds sequences of its own split's sources only: its manifest names them, and a
    # stored sequence is the fall of that source's patch drawn from the stored seed.
    for split, source in (("train", "camel"), ("test", "dino")):
        arrays, meta = read_store(dm.split(split).path, sn.data.falls.FORMAT_VERSION)
        assert meta["sources"] == [source] and set(arrays["source"]) == {0}
        ((name, V, F),) = dm.sources(split)
        frames, faces = fall_sequence(V, F, int(arrays["seeds"][-1]), PatchParams(), FallParams(frames=42))
        v0, f0 = arrays["vertex_offsets"][-2], arrays["face_offsets"][-2]
        np.testing.assert_array_equal(arrays["faces"][f0:], faces)
        np.testing.assert_array_equal(arrays["frames"][v0:], frames.transpose(1, 0, 2))


def test_fields_are_requested_before_setup(prepared, tmp_path):
    dm, _ = prepared
    with pytest.raises(RuntimeError, match="before setup"):
        dm.request_fields(("laplacian",))
    with pytest.raises(ValueError, match="unknown mesh fields"):
        temporal_module(tmp_path).request_fields(("gradient",))


def test_batches_pack_inputs_targets_and_fields(prepared):
    dm, _ = prepared
    batch = next(iter(dm.train_dataloader()))
    sample = dm.datasets["train"]
    i = sample.indices[0]
    meshes = batch.meshes
    assert meshes.num_meshes == 2
    n = meshes.num_vertices
    assert batch.inputs.shape == (n, 6) and batch.targets.shape == (n, 120)
    assert meshes.field("laplacian").shape == (n, n)
    assert meshes.field("dirac").shape == (4 * meshes.num_faces, 4 * n)
    assert meshes.field("dirac_adj").shape == (4 * n, 4 * meshes.num_faces)
    # 32-bit indices: with 64-bit ones torch's CPU product copies them and the values every call.
    for op in (meshes.field("laplacian"), meshes.field("dirac"), meshes.field("dirac_adj")):
        for m in (op.matrix, op.transpose):
            assert m.crow_indices().dtype == m.col_indices().dtype == torch.int32
    # Targets are offsets of frames 2..41 from frame 1; inputs are frames 0 and 1.
    one = sample[0]
    v0, v1 = sample.arrays["vertex_offsets"][i : i + 2]
    frames = np.asarray(sample.arrays["frames"][v0:v1])
    np.testing.assert_allclose(one["inputs"], np.concatenate([frames[:, 0], frames[:, 1]], axis=1))
    np.testing.assert_allclose(one["targets"].reshape(-1, 40, 3), frames[:, 2:42] - frames[:, 1:2], atol=1e-6)
    # The fields are those of the last conditioning frame.
    L = laplacian(frames[:, 1].astype(np.float64), one["faces"])
    np.testing.assert_allclose(one["fields"]["laplacian"].toarray(), L.toarray(), rtol=1e-5, atol=1e-3)
    D, _ = dirac(frames[:, 1].astype(np.float64), one["faces"])
    np.testing.assert_allclose(one["fields"]["dirac"].toarray(), D.toarray(), rtol=1e-5, atol=1e-3)
    # The packed laplacian is block-diagonal: no entry couples two meshes.
    rows = torch.repeat_interleave(torch.arange(n), torch.diff(meshes.field("laplacian").matrix.crow_indices()))
    cols = meshes.field("laplacian").matrix.col_indices()
    mesh_of_vertex = torch.repeat_interleave(torch.arange(meshes.num_meshes), torch.tensor(meshes.vertex_counts))
    assert torch.equal(mesh_of_vertex[rows], mesh_of_vertex[cols])


def test_cache_is_reused_and_a_changed_config_never_is(prepared):
    dm, cache = prepared
    path = dm.split("train").path
    stamp = (path / "manifest.json").stat().st_mtime_ns
    again = temporal_module(cache)
    again.prepare_data()
    assert (path / "manifest.json").stat().st_mtime_ns == stamp
    for change in (
        {"patch": {"rings": 12}},
        {"simulation": {"frames": 42, "ym": 1e-3}},
        {"train_sequences": 5},
        {"seed": 1},
        {"train_sources": ["bull"]},
        {"source_edge_length": 0.02},
    ):
        other = temporal_module(cache, **change)
        assert other.split("train").path != path, change


def test_each_store_has_its_own_format_version(prepared, monkeypatch):
    """A new fall generator version regenerates the sequences but keeps the remeshed sources;
    a new source-preparation version does not reuse them."""
    dm, cache = prepared
    sources = sorted((cache / "sources").iterdir())
    stamps = [(p / "manifest.json").stat().st_mtime_ns for p in sources]
    path = dm.split("train").path
    monkeypatch.setattr(sn.data.falls, "FORMAT_VERSION", sn.data.falls.FORMAT_VERSION + 1)
    bumped = temporal_module(cache)
    assert bumped.split("train").path != path
    assert sorted((cache / "sources").iterdir()) == sources
    assert [(p / "manifest.json").stat().st_mtime_ns for p in sources] == stamps
    monkeypatch.setattr(sn.data.sources, "FORMAT_VERSION", sn.data.sources.FORMAT_VERSION + 1)
    temporal_module(cache).sources("test")
    assert len(list((cache / "sources").iterdir())) == len(sources) + 1


def test_corrupted_cache_is_refused_with_the_fix(prepared, tmp_path):
    dm, cache = prepared
    path = dm.split("test").path
    frames = path / "frames.npy"
    original = frames.read_bytes()
    try:
        data = bytearray(original)
        data[-3] ^= 0x55
        frames.write_bytes(bytes(data))
        with pytest.raises(CacheError, match=f"delete {path}"):
            temporal_module(cache).setup()
    finally:
        frames.write_bytes(original)


def test_user_mesh_folder_replaces_the_cgal_archive(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    trimesh.creation.icosphere(subdivisions=4).export(folder / "ball.obj")
    trimesh.creation.capsule(height=1.0, radius=0.4, count=[48, 48]).export(folder / "pill.ply")
    dm = temporal_module(
        tmp_path / "cache",
        source_folder=str(folder),
        train_sources=["ball"],
        test_sources=["pill"],
        patch={"rings": 8, "target_vertices": 150, "min_vertices": 60},
    )
    dm.prepare_data()
    dm.setup()
    batch = next(iter(dm.test_dataloader()))
    assert batch.inputs.shape[1] == 6 and 60 <= batch.meshes.vertex_counts[0] <= 160
    with pytest.raises(MeshError, match="no mesh named 'cube'"):
        temporal_module(
            tmp_path / "cache", source_folder=str(folder), train_sources=["cube"], test_sources=["pill"]
        ).prepare_data()


def test_swapping_two_source_files_never_reuses_the_prepared_sources(tmp_path):
    folder = tmp_path / "meshes"
    folder.mkdir()
    ball, pill = folder / "ball.obj", folder / "pill.obj"
    trimesh.creation.icosphere(subdivisions=3).export(ball)
    trimesh.creation.capsule(height=1.0, radius=0.4, count=[24, 24]).export(pill)
    trimesh.creation.box().export(folder / "box.obj")
    settings = dict(
        source_folder=str(folder), train_sources=["ball", "pill"], test_sources=["box"], source_edge_length=None
    )
    before = temporal_module(tmp_path / "cache", **settings).split("train").path
    contents = ball.read_bytes(), pill.read_bytes()
    ball.write_bytes(contents[1])
    pill.write_bytes(contents[0])
    assert temporal_module(tmp_path / "cache", **settings).split("train").path != before


def test_overlapping_sources_are_refused(tmp_path):
    with pytest.raises(ValueError, match="disjoint"):
        temporal_module(tmp_path, train_sources=["camel", "dino"], test_sources=["dino"])


def _turning_sequences(patches, frames: int) -> dict[str, np.ndarray]:
    """Stored-sequence arrays of the patches, each turning about x a little more every frame, so
    that every frame has its own world-frame fields."""
    from sn.data.ragged import Ragged
    from sn.geometry.simulate import random_rotation

    sequences = []
    for k, (V, _) in enumerate(patches):
        turn = random_rotation(np.random.default_rng(k))
        steps = [np.linalg.matrix_power(turn, t) for t in range(frames)]
        sequences.append(np.stack([V @ R.T + [0, 0, t] for t, R in enumerate(steps)], axis=1))
    return {
        **Ragged.pack(sequences, np.float32).store_arrays("frames", "vertex_offsets"),
        **Ragged.pack([F for _, F in patches], np.int32).store_arrays("faces", "face_offsets"),
        "seeds": np.arange(len(patches)),
    }


def test_a_window_from_a_later_start_reads_that_start_s_frames_and_fields(patches, tmp_path):
    """data.window_offsets: item k is sequence indices[k] from frame starts[k]. Its inputs, targets and
    its stored fields are those of that window, the same as the fields computed on the
    window's last conditioning frame at the read."""
    from sn.data.field_store import field_store_path, fixed_mesh_fields
    from sn.geometry.fields import FIELD_FAMILIES

    FIELD_NAMES = tuple(FIELD_FAMILIES)
    from sn.data.temporal import TemporalSequences

    arrays = _turning_sequences(patches, frames=12)
    sequences, starts = np.repeat(np.arange(3), 4), np.tile(np.arange(4), 3)
    per_read = TemporalSequences(arrays, sequences, 2, 5, FIELD_NAMES, None, starts, window_offsets=4)
    stored = TemporalSequences(arrays, sequences, 2, 5, FIELD_NAMES, "turning", starts, window_offsets=4)
    ((kind, meshes),) = stored.fixed_meshes().items()
    assert meshes.count == 3 * 4
    stored.use_stored_fields(
        kind, fixed_mesh_fields(field_store_path(tmp_path, meshes, FIELD_NAMES), meshes, FIELD_NAMES, kind)
    )
    frames = _unpacked(arrays)
    for item in range(len(stored)):
        sequence, start = sequences[item], starts[item]
        sample, fresh = stored[item], per_read[item]
        full = frames[sequence]
        np.testing.assert_array_equal(sample["inputs"], full[:, start : start + 2].reshape(len(full), -1))
        np.testing.assert_allclose(
            sample["targets"], (full[:, start + 2 : start + 7] - full[:, start + 1 : start + 2]).reshape(len(full), -1)
        )
        for name in FIELD_NAMES:
            a, b = sample["fields"][name], fresh["fields"][name]
            a, b = (a.toarray(), b.toarray()) if hasattr(a, "toarray") else (a, b)
            np.testing.assert_allclose(a, b, atol=1e-6, err_msg=f"{name} of window {item}")
    # The frames turn, so the fields of a sequence's first window are not those of its second:
    # a store read at the sequence alone would fail above.
    second, first = (per_read[k]["fields"]["dirac_adj"].toarray() for k in (1, 0))
    assert np.abs(second - first).max() > 1e-3


def _unpacked(arrays):
    from sn.data.ragged import Ragged

    frames = Ragged.of(arrays, "frames", "vertex_offsets")
    return [frames[k] for k in range(len(arrays["seeds"]))]


def test_window_offsets_start_training_at_every_offset_and_test_window_k_at_k_mod_offsets(prepared):
    dm = temporal_module(prepared[1], predict_frames=10, window_offsets=8)
    dm.prepare_data()
    dm.setup()
    train, val, test = (dm.datasets[s] for s in ("train", "val", "test"))
    assert sorted(zip(train.indices, train.starts)) == [(k, o) for k in sorted(set(train.indices)) for o in range(8)]
    for windows in (val, test):
        np.testing.assert_array_equal(windows.starts, np.arange(len(windows)) % 8)
    # The test window's frames are the stored sequence's from its start.
    assert test.stored_frames(1).shape[1] == 42 - 1
    np.testing.assert_array_equal(test[1]["inputs"][:, :3], test.frames[test.indices[1]][:, 1])


@pytest.mark.parametrize(
    "overrides, named",
    [
        ({"window_offsets": 0}, "data.window_offsets=0"),
        ({"window_offsets": 2}, "data.window_offsets=2 starts exceed the 42 simulated frames"),
    ],
)
def test_window_offsets_that_do_not_fit_are_refused_naming_the_key(prepared, overrides, named):
    from sn.errors import ConfigError

    with pytest.raises(ConfigError, match=named):
        dm = temporal_module(prepared[1], **overrides)
        dm.setup()


def test_a_run_recorded_before_window_offsets_existed_tests_on_the_default_windows():
    """sn.report compares runs by test_data_config: a config without the key ran with its default."""
    recorded = {"train_sources": ["camel"], "test_sources": ["dino"], "test_sequences": 2}
    config = TemporalDataModule.test_data_config
    assert config(recorded) == config({**recorded, "window_offsets": 1})
    assert config(recorded) != config({**recorded, "window_offsets": 8})
    assert "train_sources" not in config(recorded)
