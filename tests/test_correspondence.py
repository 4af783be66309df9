"""Dense correspondence: poses, locations and labels, the FAUST layout, the chunked Siamese loss,
batches of pairs, and a run that writes its curve and pictures."""

import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import first_table_rows, tensorboard_meshes
import torch
import trimesh
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sn.geometry.fields import mesh_fields
from sn.data.correspondence import CorrespondenceDataModule, collate_pairs, family_pairs
from sn.geometry.correspondence import (
    PoseParams,
    arap_pose,
    edge_distortion,
    farthest_points,
    geodesic_distances,
    located_points,
    nearest_labels,
    remesh,
    surface_locations,
    vertex_locations,
)
from sn.errors import ConfigError
from sn.geometry.mesh import MeshError
from sn.nn.similarity import correspondence_cross_entropy, most_similar
from sn.tasks.correspondence import SiameseCorrespondence
from sn.config import build_task, instantiate, load_config
from sn.train import train

# The poses these checks were written for: 25 degrees, near-isometric (the data's default is stronger).
NEAR_ISOMETRIC = PoseParams(max_angle=25.0)


@pytest.fixture(scope="module")
def man():
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    return prepare_source(*load_cgal_mesh("man"), edge_length=0.02)


def test_arap_poses_are_near_isometric_and_move_the_extremities(man):
    V, F = man
    U = arap_pose(V, F, np.random.default_rng(0), NEAR_ISOMETRIC)
    tips = farthest_points(V, PoseParams().handles)
    assert np.linalg.norm(V[tips[0]] - V.mean(0)) == pytest.approx(np.linalg.norm(V - V.mean(0), axis=1).max())
    assert np.allclose(U[tips[0]], V[tips[0]], atol=1e-6), "the first handle stays in place"
    assert np.linalg.norm(U[tips[1:]] - V[tips[1:]], axis=1).max() > 0.05, "the others move"
    assert edge_distortion(V, U, F) < 0.05
    assert edge_distortion(V, V, F) == 0
    again = arap_pose(V, F, np.random.default_rng(0), NEAR_ISOMETRIC)
    np.testing.assert_array_equal(U, again)


def test_locations_carry_points_between_poses_and_give_identity_without_remeshing(man):
    V, F = man
    U = arap_pose(V, F, np.random.default_rng(1), NEAR_ISOMETRIC)
    faces, bary = vertex_locations(F, len(V))
    np.testing.assert_allclose(located_points(faces, bary, U, F), U, atol=1e-12)
    labels, distance = nearest_labels(located_points(faces, bary, U, F), U, 1e-9)
    np.testing.assert_array_equal(labels, np.arange(len(V)))
    # A remeshed pose: its vertices lie on the pose, and their locations give them back.
    R, RF = remesh(U, F, 400)
    assert 300 < len(R) < 500
    faces, bary, distance = surface_locations(R, U, F)
    assert distance.max() < 1e-6
    np.testing.assert_allclose(located_points(faces, bary, U, F), R, atol=1e-6)


def test_heat_geodesics_are_symmetric_and_near_the_exact_ones(man):
    import igl

    V, F = remesh(*man, 300)
    D = geodesic_distances(V, F)
    assert D.shape == (len(V), len(V)) and np.allclose(D, D.T) and (np.diag(D) == 0).all()
    sources = np.arange(0, len(V), 40)
    exact = np.stack(
        [
            igl.exact_geodesic(
                V, F, np.array([s]), np.array([], dtype=np.int64), np.arange(len(V)), np.array([], dtype=np.int64)
            )
            for s in sources
        ]
    )
    error = np.abs(D[sources] - exact) / exact.max()
    assert error.mean() < 0.01 and error.max() < 0.05


def test_chunked_cross_entropy_equals_the_direct_softmax():
    torch.manual_seed(0)
    E1 = torch.randn(57, 8, dtype=torch.float64, requires_grad=True)
    E2 = torch.randn(41, 8, dtype=torch.float64, requires_grad=True)
    labels = torch.randint(41, (57,))
    labels[::5] = -1
    loss = correspondence_cross_entropy(E1, E2, labels, chunk=7)
    grads = torch.autograd.grad(loss, (E1, E2))
    direct = torch.nn.functional.cross_entropy(E1 @ E2.t(), labels, ignore_index=-1)
    expected = torch.autograd.grad(direct, (E1, E2))
    torch.testing.assert_close(loss, direct)
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got, want)
    # The gradient is made in the forward for an upstream gradient of one and scaled in the backward.
    scaled = torch.autograd.grad(-2.5 * correspondence_cross_entropy(E1, E2, labels, chunk=7), (E1, E2))
    for got, want in zip(scaled, expected):
        torch.testing.assert_close(got, -2.5 * want)
    with torch.no_grad():
        torch.testing.assert_close(correspondence_cross_entropy(E1, E2, labels, chunk=7), direct.detach())
    keep = labels >= 0
    assert torch.autograd.gradcheck(lambda a, b: correspondence_cross_entropy(a, b, labels, chunk=5), (E1, E2))
    np.testing.assert_array_equal(most_similar(E1, E2, chunk=6), (E1 @ E2.t()).argmax(1))
    assert keep.sum() < len(labels)
    with pytest.raises(ValueError, match="data.label_tolerance"):
        correspondence_cross_entropy(E1, E2, torch.full((57,), -1))


def _pairs_batch(patches, fields, labelled=0.7, seed=0):
    rng = np.random.default_rng(seed)
    shapes = [patches[0], patches[1], patches[2], patches[0]]
    samples = []
    for p in range(2):
        (V1, F1), (V2, F2) = shapes[2 * p], shapes[2 * p + 1]
        labels = rng.integers(len(V2), size=len(V1))
        labels[rng.random(len(V1)) > labelled] = -1
        samples.append(
            {
                "source": {
                    "positions": V1.astype(np.float32),
                    "faces": F1,
                    "fields": mesh_fields(V1, F1, fields),
                },
                "target": {
                    "positions": V2.astype(np.float32),
                    "faces": F2,
                    "fields": mesh_fields(V2, F2, fields),
                },
                "labels": labels,
                "shapes": (2 * p, 2 * p + 1),
            }
        )
    return samples


def _double(batch):
    meshes = batch.meshes
    fields = {name: field.to(torch.float64) for name, field in meshes.fields.items()}
    return replace(batch, positions=batch.positions.double(), meshes=replace(meshes, fields=fields))


@pytest.mark.parametrize("model", ["pointcloud", "dirac"])
def test_a_batch_of_pairs_gives_the_losses_and_gradients_of_the_pairs_one_at_a_time(model, patches):
    cfg = load_config(
        ["task=correspondence", f"model={model}", "model.width=8", "model.depth=3", "task.features=6", "task.chunk=50"]
    )
    task = build_task(cfg).double()
    samples = _pairs_batch(patches, task.required_fields)
    batch = _double(collate_pairs(samples))
    with torch.no_grad():  # running statistics of this data, so that activations are of order 1
        for _ in range(30):
            task.loss(batch)
    task.eval()  # BatchNorm's statistics are now fixed, so pairs are independent
    losses = task.loss(batch)
    assert losses.shape == (2,)
    grads = torch.autograd.grad(losses.sum(), list(task.parameters()))
    alone = [task.loss(_double(collate_pairs([s]))) for s in samples]
    torch.testing.assert_close(losses, torch.cat(alone), rtol=1e-10, atol=1e-12)
    expected = [sum(g) for g in zip(*(torch.autograd.grad(loss.sum(), list(task.parameters())) for loss in alone))]
    for got, want in zip(grads, expected):
        torch.testing.assert_close(got, want, rtol=1e-9, atol=1e-11)
    # Each pair's softmax runs over its own target only.
    E = task.backbone(batch.positions, batch.meshes)
    (s1, t1, l1), _ = batch.pair_parts()
    direct = torch.nn.functional.cross_entropy(E[s1] @ E[t1].t(), batch.labels[l1], ignore_index=-1)
    torch.testing.assert_close(losses[0], direct, rtol=1e-10, atol=1e-12)


def _write_faust(folder, count=100):
    directory = folder / "training" / "registrations"
    directory.mkdir(parents=True)
    base = trimesh.creation.icosphere(subdivisions=2)
    rng = np.random.default_rng(0)
    for k in range(count):
        stretch = 1 + 0.15 * rng.standard_normal(3)
        mesh = trimesh.Trimesh(base.vertices * stretch, base.faces, process=False)
        mesh.export(directory / f"tr_reg_{k:03d}.ply")
    return folder


def _faust_module(folder, tmp_path, **overrides):
    return CorrespondenceDataModule(
        faust=str(folder),
        cache_dir=str(tmp_path / "cache"),
        batch_size=2,
        num_workers=0,
        generation_workers=1,
        **overrides,
    )


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_faust_registrations_give_the_identity_and_remeshing_the_nearest_neighbours(tmp_path):
    folder = _write_faust(tmp_path / "faust")
    plain = _faust_module(folder, tmp_path, remesh=False)
    plain.prepare_data()
    plain.setup()
    assert [len(plain.datasets[s]) for s in ("train", "val", "test")] == [6004, 316, 20 * 19]
    sample = plain.datasets["test"][0]
    np.testing.assert_array_equal(sample["labels"], np.arange(len(sample["source"]["positions"])))
    assert plain.summary()["test_labelled_fraction"] == 1.0
    source, target = sample["shapes"]
    assert (source, target) == (80, 81)
    distances, diameter = plain.store.geodesic_matrix(target)
    assert distances.shape == (162, 162) and diameter == pytest.approx(float(distances.max()))
    with pytest.raises(KeyError, match="only test shapes"):
        plain.store.geodesic_matrix(0)

    remeshed = _faust_module(folder, tmp_path, remesh=True, vertices=120)
    remeshed.prepare_data()
    remeshed.setup()
    sample = remeshed.datasets["test"][0]
    labels = sample["labels"]
    assert 0.3 < (labels >= 0).mean() < 1.0
    assert labels.max() < len(sample["target"]["positions"])
    assert len(sample["source"]["positions"]) != 162


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_faust_splits_are_by_subject_or_by_pose(tmp_path):
    folder = _write_faust(tmp_path / "faust")
    subjects = _faust_module(folder, tmp_path, remesh=False)
    subjects.prepare_data()
    subjects.setup()
    test_shapes = {int(k) for pair in subjects.datasets["test"].pairs for k in pair}
    assert test_shapes == set(range(80, 100))
    assert {subjects.store.subject(k) for k in test_shapes} == {8, 9}, "tr_reg_080-099 are subjects 8 and 9"
    poses = _faust_module(folder, tmp_path, remesh=False, holdout="poses", test_poses=2).split_shapes()
    assert poses["test"].tolist() == [k for k in range(100) if k % 10 >= 8]
    with pytest.raises(ConfigError, match="data.faust_train=85 .* would split subject 8"):
        _faust_module(folder, tmp_path, faust_train=85)
    with pytest.raises(ConfigError, match="data.holdout=shapes with data.faust"):
        _faust_module(folder, tmp_path, holdout="shapes")


def test_bad_faust_folders_name_the_key_and_the_file(tmp_path):
    with pytest.raises(MeshError, match="data.faust=.*training/registrations"):
        _faust_module(tmp_path, tmp_path).prepare_data()
    folder = _write_faust(tmp_path / "short", count=99)
    with pytest.raises(MeshError, match="1 of the 100 registrations are missing.*tr_reg_099.ply"):
        _faust_module(folder, tmp_path).prepare_data()


def test_family_pairs_are_ordered_pairs_within_each_family():
    family = np.array([0, 0, 0, 1, 1, 1])
    pairs = family_pairs(family, np.arange(6))
    assert len(pairs) == 12 and (family[pairs[:, 0]] == family[pairs[:, 1]]).all()
    assert (pairs[:, 0] != pairs[:, 1]).all()


def test_correspondence_smoke_run_writes_its_metrics_curve_and_pictures(tmp_path, cache_dir):
    cfg = load_config(["task=correspondence", "model=laplace", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    results = train(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written == results and written["task"] == "correspondence"
    test = written["test"]
    assert test["count"] == 4 and 0 <= test["mean"] <= 1
    assert set(test["terms"]) == {
        "accuracy_0",
        "accuracy_0.025",
        "accuracy_0.05",
        "accuracy_0.1",
        "auc",
        "geodesic_error_sqrt_area",
    }
    # The generated shapes are not at unit area: the error over √area is the error over the
    # diameter times each target's diameter / √area, which lies between 1 and 3 for these bodies.
    assert test["mean"] < test["terms"]["geodesic_error_sqrt_area"]["mean"] < 3 * test["mean"]
    curve = np.array(test["curve"]["correct"])
    by_area = np.array(test["curve_sqrt_area"]["correct"])
    assert len(by_area) == 101 and (by_area <= curve + 1e-6).all()
    assert len(curve) == 101 and (np.diff(curve) >= 0).all() and curve[-1] <= 1
    assert curve[20] == pytest.approx(test["terms"]["accuracy_0.05"]["mean"], abs=1e-5)
    data = written["data"]
    assert data["pairs"] == {"train": 18, "val": 6, "test": 4} and 0.5 < data["test_labelled_fraction"] < 1
    assert data["subjects"] == 6 and data["holdout"] == "subjects"
    assert 0 < data["pose_distortion"]["edge"]["mean"] and 0 < data["subject_distortion"]["area"]["mean"]
    assert data["flipped_faces"] == 0
    assert data["test_pair_distortion"]["within_subjects"]["pairs"] == 4
    tags = set()
    for events_file in tmp_path.glob("events*"):
        events = EventAccumulator(str(events_file), size_guidance={"images": 0})
        events.Reload()
        tags |= set(events.Tags()["images"])
    assert tags == {"test_pair_0", "test_pairs_curve", "test_curve"}
    [(tag, mesh)] = tensorboard_meshes(tmp_path).items()
    assert tag == "test_pair_0_source" and mesh["VERTEX"].shape == mesh["COLOR"].shape and mesh["COLOR"].std() > 0
    # sn.report puts the matchers that need no learning, on the same test pairs, above the model.
    from omegaconf import OmegaConf

    from sn.report import report

    (tmp_path / ".hydra").mkdir()
    OmegaConf.save(cfg, tmp_path / ".hydra" / "config.yaml")
    (tmp_path / ".hydra" / "overrides.yaml").write_text("- model=laplace\n")
    table = first_table_rows(report([tmp_path]))
    rows = [line.split(" | ")[0] for line in table]
    matchers = SiameseCorrespondence.diagnose(instantiate(cfg.data), [], None)["matchers"]
    assert f"| {matchers['nearest_position']['accuracy_0.05']:.3f} |" in table[1], "the same test pairs as sn.diagnose"
    assert rows == [
        "| Random target vertex, no learning",
        "| Nearest position, no learning",
        "| Nearest position, rigidly aligned (oracle), no learning",
        "| Laplace",
    ]


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_correspondence_sweep_names_runs_by_model():
    root = Path(__file__).resolve().parents[1]
    cmd = [
        sys.executable,
        "-m",
        "sn.run",
        "--config-dir",
        str(root / "sweeps"),
        "--config-name",
        "correspondence_models",
        "--cfg",
        "hydra",
    ]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True, cwd=root).stdout
    assert "model: mlp,pointcloud,laplace,dirac" in out
