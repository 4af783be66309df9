"""The correspondence benchmark's protocol: subjects and their splits, ground truth across
subjects, the matchers that need no learning, rigid motions of the shapes (and D with them), and
heat kernel signatures as inputs."""

import numpy as np
from conftest import one_shape_store
import pytest

from sn.data.correspondence import CorrespondenceDataModule
from sn.diagnose import diagnose
from sn.errors import ConfigError
from sn.geometry.mesh import MeshError
from sn.geometry import dirac, laplacian
from sn.geometry.rigid import best_rigid_motion
from sn.geometry.correspondence import (
    aligned_nearest_position_map,
    nearest_position_map,
    random_rotation,
    remesh,
    rotate_about_centroid,
)
from sn.tasks.correspondence import SiameseCorrespondence, pair_errors, pair_metrics
from sn.config import build_data, build_task, load_config

SMOKE = ["task=correspondence", "experiment=smoke"]


@pytest.fixture(scope="module")
def man():
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    return remesh(*prepare_source(*load_cgal_mesh("man"), edge_length=0.03), 300)


def _accuracy_at_zero(store, truth, guess):
    _, terms, _ = pair_metrics([pair_errors(store, 0, 0, truth, guess)])
    return terms["accuracy_0"][0]


def test_nearest_position_solves_a_copy_fails_a_rotated_copy_and_alignment_recovers_it(man):
    V, F = man
    store, truth = one_shape_store(V, F), np.arange(len(V))
    assert _accuracy_at_zero(store, truth, nearest_position_map(V, V)) == 1.0
    turned = rotate_about_centroid(V, random_rotation(np.random.default_rng(3), "so3"))
    assert _accuracy_at_zero(store, truth, nearest_position_map(V, turned)) < 0.2
    assert _accuracy_at_zero(store, truth, aligned_nearest_position_map(V, turned, truth)) == 1.0
    R, t = best_rigid_motion(V, turned)
    np.testing.assert_allclose(V @ R.T + t, turned, atol=1e-9)
    assert np.linalg.det(R) == pytest.approx(1.0)


def test_rotations_are_rotations_and_vertical_ones_keep_the_up_axis():
    rng = np.random.default_rng(0)
    for kind in ("vertical", "so3"):
        R = random_rotation(rng, kind, up_axis="z")
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(random_rotation(rng, "vertical", "z")[:, 2], [0, 0, 1], atol=1e-12)
    assert np.array_equal(random_rotation(rng, "none"), np.eye(3))
    # so3 draws are uniform: a fixed axis lands anywhere, with mean direction near zero.
    axes = np.stack([random_rotation(rng, "so3")[:, 0] for _ in range(2000)])
    assert np.abs(axes.mean(0)).max() < 0.05


def _module(tmp_path, **overrides):
    settings = dict(
        shapes=["man", "homer"],
        subjects=3,
        test_subjects=2,
        poses=2,
        test_poses=1,
        vertices=150,
        source_edge_length=0.04,
        val_fraction=0.2,
        batch_size=2,
        num_workers=0,
        generation_workers=1,
        cache_dir=str(tmp_path),
    )
    return CorrespondenceDataModule(**{**settings, **overrides})


@pytest.mark.slow  # 13-40 s on 2 cores: keeps the default suite under 10 min
def test_subjects_split_holds_out_the_last_subjects_and_pairs_test_shapes_across_them(tmp_path):
    datamodule = _module(tmp_path)
    shape_set = datamodule.shape_set()
    assert shape_set.shape_subject == (0, 0, 1, 1, 2, 2, 3, 3, 4, 4, 5, 5)
    assert shape_set.shape_family == (0,) * 6 + (1,) * 6
    splits = datamodule.split_shapes()
    assert splits["test"].tolist() == [2, 3, 4, 5, 8, 9, 10, 11] and splits["train"].tolist() == [0, 1, 6, 7]
    poses = _module(tmp_path, holdout="poses").split_shapes()
    assert poses["test"].tolist() == [1, 3, 5, 7, 9, 11]
    shapes = _module(tmp_path, holdout="shapes", test_shapes=["homer"]).split_shapes()
    assert shapes["test"].tolist() == list(range(6, 12))
    datamodule.prepare_data()
    datamodule.setup()
    store, test = datamodule.store, datamodule.datasets["test"].pairs
    assert len(test) == 2 * 4 * 3
    across = [(a, b) for a, b in test if store.subject(a) != store.subject(b)]
    assert len(across) == 2 * 8, "pairs across the two test subjects of each family"
    assert all(store.family(a) == store.family(b) for a, b in test)
    train_subjects = {
        store.subject(k) for split in ("train", "val") for pair in datamodule.datasets[split].pairs for k in pair
    }
    assert train_subjects.isdisjoint({store.subject(k) for pair in test for k in pair})
    summary = datamodule.summary()
    within, across = (summary["test_pair_distortion"][k] for k in ("within_subjects", "across_subjects"))
    assert within["pairs"] == 8 and across["pairs"] == 16
    assert across["area"] > within["area"], "subjects differ in shape, not only in pose"


def test_ground_truth_across_subjects_names_the_same_material_point(tmp_path):
    # Without remeshing every shape keeps its family's connectivity: the truth is the identity, also
    # between two subjects, whose positions differ.
    datamodule = _module(tmp_path, remesh=False)
    datamodule.prepare_data()
    datamodule.setup()
    store = datamodule.store
    a, b = next((a, b) for a, b in datamodule.datasets["test"].pairs if store.subject(a) != store.subject(b))
    labels = store.labels(int(a), int(b), datamodule.label_tolerance)
    np.testing.assert_array_equal(labels, np.arange(len(labels)))
    assert np.abs(store.mesh(a)[0] - store.mesh(b)[0]).max() > 0.01


def test_unsound_draws_are_drawn_again_and_a_run_of_them_is_an_error(man):
    from sn.data.shapes import SOUND_DRAWS, sound_draw

    V, F = man
    folded = V.copy()
    folded[F[0, 0]], folded[F[0, 1]] = V[F[0, 1]], V[F[0, 0]]  # two corners swapped: their faces flip
    draws = iter([folded, folded, V * 1.1])
    kept, checks = sound_draw(lambda: next(draws), V, F, "poses of subject 0", "lower data.pose.max_angle")
    assert checks["draws"] == 3 and checks["flipped"] == 0 and np.array_equal(kept, V * 1.1)
    assert checks["edge"] == pytest.approx(0.1)
    with pytest.raises(MeshError, match=f"poses of subject 0: {SOUND_DRAWS} draws .* lower data.pose.max_angle"):
        sound_draw(lambda: folded, V, F, "poses of subject 0", "lower data.pose.max_angle")


def test_split_settings_that_leave_no_pairs_name_the_keys(tmp_path):
    with pytest.raises(ConfigError, match=r"data.test_subjects=3 with data.subjects=3 .* between 1 and 2 subjects"):
        _module(tmp_path, test_subjects=3)
    # The key that is wrong is named: no test_subjects would do with these.
    with pytest.raises(
        ConfigError, match=r"data.subjects=2 with 1 shape each \(data.poses\).* give data.subjects>=4, or data.poses>=2"
    ):
        _module(tmp_path, subjects=2, test_subjects=1, poses=1)
    with pytest.raises(
        ConfigError, match=r"data.subjects=1 with 2 shapes each \(data.poses\).* give data.subjects>=2$"
    ):
        _module(tmp_path, subjects=1, test_subjects=1)
    # With one pose each, a split needs two subjects: the range given is one that works.
    with pytest.raises(
        ConfigError, match=r"data.test_subjects=1 with data.subjects=10 .* hold out between 2 and 8 subjects"
    ):
        _module(tmp_path, subjects=10, test_subjects=1, poses=1)
    with pytest.raises(ConfigError, match="data.holdout='pose'"):
        _module(tmp_path, holdout="pose")
    with pytest.raises(ConfigError, match="data.test_rotation='so2'"):
        _module(tmp_path, test_rotation="so2")
    with pytest.raises(ConfigError, match="data.augment: unknown keys"):
        _module(tmp_path, augment={"rotations": "so3"})
    with pytest.raises(ConfigError, match="data.augment='so3'.*data.augment.rotation=so3"):
        _module(tmp_path, augment="so3")
    with pytest.raises(ConfigError, match=r"data.pose: unknown keys \['max_angles'\]"):
        _module(tmp_path, pose={"max_angles": 30})
    with pytest.raises(ConfigError, match="data.subject.scale_spread"):
        _module(tmp_path, subject={"scale_spread": -1})


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_rotated_shapes_carry_their_own_dirac_operator_and_unchanged_labels(tmp_path):
    cfg = load_config(
        [
            *SMOKE,
            "model=dirac",
            f"data.cache_dir={tmp_path}",
            "data.test_rotation=so3",
            "data.augment.rotation=so3",
            "data.generation_workers=1",
        ]
    )
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    datamodule.setup()
    store = datamodule.store
    for split in ("train", "test"):
        dataset = datamodule.datasets[split]
        sample = dataset[0]
        source = sample["shapes"][0]
        V, F = store.mesh(source)
        R, t = best_rigid_motion(V, sample["source"]["positions"].astype(np.float64))
        moved = V @ R.T + t
        np.testing.assert_allclose(moved, sample["source"]["positions"], atol=1e-5)
        assert np.abs(R - np.eye(3)).max() > 0.1, "the shape was turned"
        # Against D recomputed on the moved mesh, relative to its largest entry (stored in float32).
        D, _ = dirac(moved, F)
        assert abs(sample["source"]["fields"]["dirac"] - D).max() / abs(D).max() < 1e-6
        assert abs(sample["source"]["fields"]["dirac"] - dirac(V, F)[0]).max() > 1e-3, "D depends on the frame"
        np.testing.assert_array_equal(sample["labels"], store.labels(*sample["shapes"], datamodule.label_tolerance))
    test, train = datamodule.datasets["test"], datamodule.datasets["train"]
    # Each read draws anew in training, never in test.
    np.testing.assert_array_equal(test[0]["source"]["positions"], test[0]["source"]["positions"])
    assert not np.array_equal(train[0]["source"]["positions"], train[0]["source"]["positions"]), "a new draw each read"
    again = build_data(cfg, build_task(cfg))
    again.setup()
    np.testing.assert_array_equal(again.datasets["test"][0]["source"]["positions"], test[0]["source"]["positions"])


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_diagnose_prints_the_matchers_that_need_no_learning(tmp_path):
    overrides = [*SMOKE, f"data.cache_dir={tmp_path}", "data.generation_workers=1"]
    report = diagnose(overrides, [])
    matchers = report["matchers"]
    assert report["test_pairs"] == 4 and set(matchers) == {"random", "nearest_position", "aligned_nearest_position"}
    assert set(matchers["random"]) == {
        "mean",
        "accuracy_0",
        "accuracy_0.025",
        "accuracy_0.05",
        "accuracy_0.1",
        "auc",
        "geodesic_error_sqrt_area",
        "curve",
        "curve_sqrt_area",
    }
    assert matchers["random"]["accuracy_0.05"] < matchers["nearest_position"]["accuracy_0.05"]
    assert matchers["random"]["mean"] > matchers["nearest_position"]["mean"]
    turned = diagnose([*overrides, "data.test_rotation=so3"], [])["matchers"]
    assert turned["nearest_position"]["accuracy_0.05"] < matchers["nearest_position"]["accuracy_0.05"]
    aligned = {k: v for k, v in matchers["aligned_nearest_position"].items() if not k.startswith("curve")}
    assert {k: v for k, v in turned["aligned_nearest_position"].items() if not k.startswith("curve")} == pytest.approx(
        aligned
    )
    assert "| nearest_position |" in SiameseCorrespondence.diagnosis_text(report)
    # With the signature as the task's input, its matcher too: unchanged by the test rotations.
    signatures = [diagnose([*overrides, "task.inputs=hks", f"data.test_rotation={r}"], []) for r in ("none", "so3")]
    clean, rotated = (report["matchers"]["nearest_hks"] for report in signatures)
    assert (
        clean["mean"] == pytest.approx(rotated["mean"]) and clean["accuracy_0.05"] > matchers["random"]["accuracy_0.05"]
    )
    assert "| nearest_hks |" in SiameseCorrespondence.diagnosis_text(signatures[0])
    diagnose(overrides, [], figure=str(tmp_path / "family.png"))
    from matplotlib.image import imread

    picture = imread(tmp_path / "family.png")
    assert picture.shape[0] > 400 and picture[..., :3].std() > 0.05


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_heat_kernel_signatures_are_cached_with_the_data_and_fed_to_the_backbone(tmp_path):
    cfg = load_config(
        [
            *SMOKE,
            "model=laplace",
            f"data.cache_dir={tmp_path}",
            "task.inputs=hks",
            "task.hks.eigenpairs=16",
            "task.hks.times=8",
            "data.generation_workers=1",
        ]
    )
    task = build_task(cfg)
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    assert len(list((tmp_path / "correspondence").glob("hks-*"))) == 1
    datamodule.setup()
    from sn.data.correspondence import collate_pairs

    batch = collate_pairs([datamodule.datasets["train"][0]])
    assert batch.hks.shape == (batch.meshes.num_vertices, 8)
    assert task.inputs(batch) is batch.hks
    assert task.backbone(task.inputs(batch), batch.meshes).shape == (batch.meshes.num_vertices, 128)
    both = load_config([*SMOKE, "task.inputs=positions+hks", "task.hks.times=8"])
    assert build_task(both).inputs(batch).shape == (batch.meshes.num_vertices, 11)
    with pytest.raises(ConfigError, match="task.inputs='normals'"):
        build_task(load_config([*SMOKE, "task.inputs=normals"]))


def test_laplacian_is_unchanged_by_a_rigid_motion(man):
    V, F = man
    turned = rotate_about_centroid(V, random_rotation(np.random.default_rng(1), "so3"))
    assert abs(laplacian(V, F) - laplacian(turned, F)).max() < 1e-6


def test_a_remeshing_with_a_sliver_is_done_again_at_a_shorter_edge(monkeypatch):
    import gpytoolbox
    import trimesh

    from sn.geometry import correspondence
    from sn.geometry.mesh import triangle_quality

    ball = trimesh.creation.icosphere(subdivisions=3)
    V, F = np.asarray(ball.vertices, dtype=np.float64), np.asarray(ball.faces, dtype=np.int64)
    sliver = V.copy()
    a, b, c = F[0]
    sliver[c] = sliver[a] + 0.999 * (sliver[b] - sliver[a]) + 1e-4 * (sliver[c] - sliver[a])
    assert triangle_quality(sliver, F).min() < correspondence.REMESH_MIN_QUALITY
    edges = []

    def remeshed(V_in, F_in, i, h, project):
        edges.append(h)
        return (sliver if len(edges) < 3 else V), F.astype(np.int32)

    monkeypatch.setattr(gpytoolbox, "remesh_botsch", remeshed)
    R, _ = correspondence.remesh(V, F, 600)
    np.testing.assert_array_equal(R, V)
    assert edges == pytest.approx([edges[0] * correspondence.REMESH_EDGE_STEP**k for k in range(3)])
    monkeypatch.setattr(gpytoolbox, "remesh_botsch", lambda V_in, F_in, i, h, project: (sliver, F.astype(np.int32)))
    with pytest.raises(MeshError, match=r"ball: every one of 6 remeshings .* left a sliver .*raise data.vertices"):
        correspondence.remesh(V, F, 600, name="ball")
