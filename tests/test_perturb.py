"""Perturbations of the test meshes (sn.geometry.perturb, sn.evaluate's perturb=): what each does to a
mesh, that a sequence is perturbed alike in every frame with its ground truth carried along, and that
correspondence labels follow by location."""

import igl
import numpy as np
from conftest import shipped_network, temporal_module
import pytest
import torch

from sn.geometry.fields import mesh_fields
from sn.data.temporal import collate_temporal
from sn.errors import ConfigError
from sn.evaluate import parse_overrides, perturbation
from sn.geometry.correspondence import geodesic_distances
from sn.geometry.mesh import mean_edge_length
from sn.geometry.perturb import Decimate, Noise, Remesh, Rotation
from sn.stability import calibrate


def _distance_to(points, V, F):
    return np.sqrt(igl.point_mesh_squared_distance(np.ascontiguousarray(points), V, F)[0])


def test_each_perturbation_of_a_patch_does_what_it_says(patches):
    V, F = patches[2][:2]
    rng = np.random.default_rng(0)
    edge = mean_edge_length(V, F)
    remeshed = Remesh().plan(V, F, rng, "z")
    U = remeshed.positions(V, F)
    assert not np.array_equal(remeshed.faces, F) and abs(remeshed.vertices - len(V)) < 0.25 * len(V)
    assert _distance_to(U, V, F).max() < 1e-6 * edge  # on the same surface
    coarse = Remesh(vertices=len(V) // 2).plan(V, F, rng, "z")
    assert coarse.vertices < 0.7 * len(V)
    decimated = Decimate(0.5).plan(V, F, rng, "z")
    assert 0.4 * len(V) < decimated.vertices < 0.6 * len(V)
    assert _distance_to(decimated.positions(V, F), V, F).max() < 0.5 * edge
    noisy = Noise(0.2).plan(V, F, rng, "z").positions(V, F)
    offsets = np.linalg.norm(noisy - V, axis=1)
    assert 0.1 * edge < np.sqrt((offsets**2).mean()) < 0.3 * edge  # sigma 0.2 mean edges, along the normals
    turn = Rotation("vertical").plan(V, F, rng, "z")
    W = turn.positions(V, F)
    assert np.allclose(W[:, 2], V[:, 2]) and not np.allclose(W, V)  # about z only
    assert np.allclose(np.linalg.norm(W - W.mean(0), axis=1), np.linalg.norm(V - V.mean(0), axis=1))


def test_a_perturbation_is_planned_once_and_applied_alike_to_every_frame(patches):
    V, F = patches[1][:2]
    rng = np.random.default_rng(1)
    # Three frames: rest, bent upwards, and bent and moved.
    bent = V + np.stack([0 * V[:, 0], 0 * V[:, 0], 0.5 * (V[:, 0] - V[:, 0].mean()) ** 2], axis=1)
    frames = np.stack([V, bent, bent + [0.1, -0.2, 0.3]], axis=1)
    plan = Remesh().plan(V, F, rng, "z")
    moved = plan.frames(frames, F)
    assert moved.shape == (plan.vertices, 3, 3)
    for t in range(3):  # every perturbed frame lies on that frame's own surface: carried by location
        assert _distance_to(moved[:, t], frames[:, t], F).max() < 1e-6
    turn = Rotation("so3").plan(V, F, rng, "z")
    turned = turn.frames(frames, F)
    R = turn.rotation
    # One rigid motion for all frames: the motion between frames turns with it.
    assert np.allclose(turned[:, 2] - turned[:, 1], (frames[:, 2] - frames[:, 1]) @ R.T)
    assert np.allclose(R @ R.T, np.eye(3)) and not np.allclose(R, np.eye(3))


def test_bad_perturbation_parameters_are_refused_naming_the_key():
    with pytest.raises(ConfigError, match="perturb.fraction=1.5"):
        Decimate(1.5)
    with pytest.raises(ConfigError, match="perturb.kind='none'"):
        Rotation("none")
    with pytest.raises(ConfigError, match="perturb.sigma=0"):
        Noise(0)
    [combination] = parse_overrides(["perturb=noise", "perturb.sigma=0.5"])
    assert perturbation(combination).sigma == 0.5
    with pytest.raises(ConfigError, match="perturb=noise has no key vertices"):
        perturbation(parse_overrides(["perturb=noise", "perturb.vertices=3"])[0])
    with pytest.raises(ConfigError, match="perturb=blur: no such perturbation; choose one of decimate, noise"):
        perturbation(parse_overrides(["perturb=blur"])[0])
    with pytest.raises(ConfigError, match="perturb.seed=-1: give a seed of 0 or more"):
        perturbation(parse_overrides(["perturb=noise", "perturb.seed=-1"])[0])


@pytest.fixture(scope="module")
def falls(tmp_path_factory):
    """A tiny temporal data set, clean and with each test sequence turned over SO(3)."""
    cache = tmp_path_factory.mktemp("falls")

    def module(turned: bool):
        dm = temporal_module(cache)  # test_temporal_data's tiny set: 6 training and 2 test sequences
        if turned:
            dm.perturb_test(Rotation("so3", seed=3))
        dm.prepare_data()
        dm.setup()
        return dm

    return module(False), module(True)


def test_a_turned_fall_moves_its_ground_truth_and_leaves_a_laplace_network_on_a_constant_input_unchanged(falls):
    clean, turned = (dm.datasets["test"][0] for dm in falls)
    assert np.array_equal(clean["faces"], turned["faces"])
    n = len(clean["inputs"])
    a, b = clean["targets"].reshape(n, -1, 3), turned["targets"].reshape(n, -1, 3)
    # Ground truth (offsets from the last conditioning frame) turned by one rotation, fitted here.
    R = np.linalg.lstsq(a.reshape(-1, 3).astype(np.float64), b.reshape(-1, 3).astype(np.float64), rcond=None)[0].T
    assert np.allclose(R @ R.T, np.eye(3), atol=1e-4) and not np.allclose(R, np.eye(3), atol=0.1)
    assert np.abs(a @ R.T - b).max() < 1e-4 * np.abs(a).max()
    assert np.allclose(falls[0].datasets["train"][0]["inputs"], falls[1].datasets["train"][0]["inputs"])
    torch.manual_seed(0)
    network = shipped_network("laplace", 3, 8, depth=3, width=8).eval()
    mlp = shipped_network("mlp", 6, 8, depth=3, width=8).eval()
    # An input of the vertex alone, not of its position (as a heat kernel signature is): fixed noise.
    signal = torch.from_numpy(np.random.default_rng(0).standard_normal((n, 3)).astype(np.float32))
    last = clean["last_frame"].astype(np.float64)
    calibrate(network, last, clean["faces"], mesh_fields(last, clean["faces"], network.required_fields), 0)
    with torch.no_grad():
        outputs = {}
        for name, sample in (("clean", clean), ("turned", turned)):
            meshes = collate_temporal([sample]).meshes
            outputs[name] = (network(signal, meshes), mlp(torch.from_numpy(sample["inputs"].copy()), meshes))
    (laplace_clean, mlp_clean), (laplace_turned, mlp_turned) = outputs["clean"], outputs["turned"]
    assert torch.allclose(laplace_clean, laplace_turned, atol=1e-4 * laplace_clean.abs().max().item())
    assert not torch.allclose(mlp_clean, mlp_turned, atol=1e-2)  # the positions did move


def test_a_data_module_that_does_not_perturb_refuses_naming_the_perturbation(tmp_path):
    from sn.data.meshmnist import MeshMNISTDataModule

    with pytest.raises(ConfigError, match="perturb=noise: MeshMNISTDataModule does not perturb its test meshes"):
        MeshMNISTDataModule(images=str(tmp_path / "none"), cache_dir=str(tmp_path)).perturb_test(Noise())


@pytest.fixture(scope="module")
def shapes(cache_dir):
    """The correspondence smoke data, clean and with its test shapes remeshed and turned."""
    from sn.config import build_data, build_task, load_config

    cfg = load_config(["task=correspondence", "model=laplace", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    task = build_task(cfg)
    modules = []
    for perturbing in (None, Remesh(), Rotation("so3")):
        dm = build_data(cfg, task)
        if perturbing is not None:
            dm.perturb_test(perturbing)
        dm.prepare_data()
        dm.setup()
        modules.append(dm)
    return modules


def test_correspondence_labels_follow_a_remeshing_and_a_rotation_by_location(shapes):
    clean, remeshed, turned = shapes
    test = clean.split_shapes()["test"]
    for k in test[:2]:
        V, F = clean.store.mesh(int(k))
        U, G = remeshed.store.mesh(int(k))
        assert not np.array_equal(G.shape, F.shape) or not np.array_equal(G, F)
        assert _distance_to(U, V, F).max() < 1e-6
    pairs = clean.datasets["test"].pairs[:3]
    for source, target in map(tuple, pairs):
        truth = clean.store.labels(source, target, clean.label_tolerance)
        # A rigid motion keeps every label.
        assert np.array_equal(turned.store.labels(source, target, clean.label_tolerance), truth)
        labels = remeshed.store.labels(source, target, clean.label_tolerance)
        U, _ = remeshed.store.mesh(target)
        points = remeshed.store.source_points(source, target)
        labelled = labels >= 0
        assert labelled.mean() > 0.85 * (truth >= 0).mean()  # about as many labelled as the clean pair
        # Each label is the nearest remeshed target vertex to the source vertex's own location.
        nearest = np.linalg.norm(points[labelled, None] - U[None], axis=2).argmin(1)
        assert np.array_equal(labels[labelled], nearest)
        distances, diameter = remeshed.store.geodesic_matrix(target)
        assert distances.shape == (len(U), len(U)) and diameter == clean.store.geodesic_matrix(target)[1]
        # The remeshed shape's own geodesics on the clean surface: no two vertices 0 apart, as two
        # new vertices nearest one old vertex would be in the clean shape's.
        own = geodesic_distances(*remeshed.store.located_mesh(target))
        np.testing.assert_allclose(distances, own, rtol=2e-3, atol=1e-4)
        assert (distances + np.eye(len(U)) * diameter).min() > 0
    sample, turned_sample = clean.datasets["test"][0], turned.datasets["test"][0]
    V1, V2 = sample["source"]["positions"], turned_sample["source"]["positions"]
    assert not np.allclose(V1, V2, atol=1e-3)
    assert np.allclose(np.linalg.norm(V1 - V1.mean(0), axis=1), np.linalg.norm(V2 - V2.mean(0), axis=1), atol=1e-5)
