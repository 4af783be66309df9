"""The remeshed-benchmark layout (FAUST_r, SCAPE_r): folders written here from a CGAL mesh in ARAP
poses, each pose with its vertices shuffled or remeshed and its .vts written from the known map;
the labels, the metric over reference points, the errors, and the error over √area against
closed-form geodesics."""

import json
import subprocess
import sys

import numpy as np
from conftest import one_shape_store
import pytest

from sn.data.correspondence import CorrespondenceDataModule
from sn.errors import ConfigError
from sn.geometry.correspondence import PoseParams, arap_pose, remesh
from sn.geometry.mesh import MeshError, face_areas
from sn.geometry.remeshed import reference_labels
from sn.tasks.correspondence import PairErrors, SiameseCorrespondence, pair_errors, pair_metrics

REFERENCE_POINTS = 120


@pytest.fixture(scope="module")
def poses():
    """The CGAL man and five ARAP poses of it, with the template vertices used as reference points."""
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    V, F = prepare_source(*load_cgal_mesh("man"), edge_length=0.04)
    rng = np.random.default_rng(0)
    posed = [V] + [arap_pose(V, F, rng, PoseParams(max_angle=25.0)) for _ in range(5)]
    return posed, F, np.sort(rng.choice(len(V), REFERENCE_POINTS, replace=False))


def write_off(path, V, F):
    lines = ["OFF", f"{len(V)} {len(F)} 0", *(f"{x:.9g} {y:.9g} {z:.9g}" for x, y, z in V)]
    lines += [f"3 {a} {b} {c}" for a, b, c in F]
    path.write_text("\n".join(lines) + "\n")


def write_benchmark(folder, poses, kinds, scale=1.0, seed=1):
    """A benchmark folder of the poses, shape k shuffled ("shuffled") or remeshed ("remeshed") as
    kinds[k] says, named shape_<k>. Returns each shape's reference vertices (0-based) and, for
    shuffled shapes, the template vertex of each of its vertices."""
    posed, F, reference = poses
    (folder / "shapes").mkdir(parents=True)
    (folder / "correspondences").mkdir()
    rng = np.random.default_rng(seed)
    references, origins = [], []
    for k, (U, kind) in enumerate(zip(posed, kinds)):
        if kind == "shuffled":
            order = rng.permutation(len(U))  # new vertex j is template vertex order[j]
            new = np.argsort(order)
            W, G, points, origin = U[order], new[F], new[reference], order
        else:
            W, G = remesh(U, F, 300, name=f"pose {k}")
            points = np.linalg.norm(W[None] - U[reference][:, None], axis=2).argmin(1)
            origin = None
        write_off(folder / "shapes" / f"shape_{k}.off", scale * W, G)
        (folder / "correspondences" / f"shape_{k}.vts").write_text("".join(f"{p + 1}\n" for p in points))
        references.append(points)
        origins.append(origin)
    return references, origins


def module(folder, tmp_path, **overrides):
    return CorrespondenceDataModule(
        remeshed=str(folder),
        remeshed_train=overrides.pop("remeshed_train", 3),
        cache_dir=str(tmp_path / "cache"),
        batch_size=2,
        num_workers=0,
        generation_workers=1,
        **overrides,
    )


def test_labels_follow_the_reference_points_to_the_known_map(tmp_path, poses):
    kinds = ["shuffled", "shuffled", "remeshed", "shuffled", "remeshed", "shuffled"]
    references, origins = write_benchmark(tmp_path / "bench", poses, kinds)
    data = module(tmp_path / "bench", tmp_path)
    data.prepare_data()
    data.setup()
    assert data.split_shapes()["train"].tolist() == [0, 1, 2] and data.split_shapes()["test"].tolist() == [3, 4, 5]
    assert len(data.datasets["test"]) == 6 and len(data.datasets["train"]) + len(data.datasets["val"]) == 6
    for dataset in data.datasets.values():
        for item in range(len(dataset)):
            sample = dataset[item]
            a, b = sample["shapes"]
            labels = sample["labels"]
            assert labels.shape == (len(sample["source"]["positions"]),)
            assert (labels >= 0).sum() == len(np.unique(references[a]))
            if kinds[a] == kinds[b] == "shuffled":
                # The material map, from the shuffles alone: vertex j of a is template vertex origins[a][j].
                template_to_b = np.argsort(origins[b])
                labelled = np.flatnonzero(labels >= 0)
                np.testing.assert_array_equal(labels[labelled], template_to_b[origins[a][labelled]])
                assert set(origins[a][labelled]) == set(poses[2])
            else:
                first = np.unique(references[a], return_index=True)[1]
                np.testing.assert_array_equal(labels[references[a][first]], references[b][first])
    summary = data.summary()
    assert summary["reference_points"] == REFERENCE_POINTS and summary["shapes"] == 6
    assert summary["pairs"]["test"] == 6 and summary["holdout"] == "the first 3 shapes in name order"
    # Remeshed at 300 vertices, some vertices are nearest to two reference points: they share one.
    assert 0 < summary["reference_points_at_a_shared_vertex"] < 0.5


def test_diagnose_pictures_the_benchmark_through_its_reference_points(tmp_path, poses):
    from matplotlib.image import imread

    write_benchmark(tmp_path / "bench", poses, ["shuffled", "remeshed"] * 3)
    report = SiameseCorrespondence.diagnose(module(tmp_path / "bench", tmp_path), [], str(tmp_path / "bench.png"))
    assert report["test_pairs"] == 6 and set(report["matchers"]) == {
        "random",
        "nearest_position",
        "aligned_nearest_position",
    }
    assert (
        report["matchers"]["aligned_nearest_position"]["accuracy_0.05"] > report["matchers"]["random"]["accuracy_0.05"]
    )
    picture = imread(tmp_path / "bench.png")
    assert picture.shape[0] < picture.shape[1] and picture[..., :3].std() > 0.05


def test_the_heat_kernel_signature_matcher_ignores_rigid_motions(tmp_path, poses):
    from sn.geometry.spectral import HKSParams

    write_benchmark(tmp_path / "bench", poses, ["remeshed"] * 6)
    found = {}
    for rotation in ("none", "so3"):
        data = module(tmp_path / "bench", tmp_path, test_rotation=rotation)
        data.request_inputs({"hks": HKSParams(eigenpairs=16, times=8)})
        found[rotation] = SiameseCorrespondence.diagnose(data, [], None)["matchers"]
    assert found["so3"]["nearest_hks"]["mean"] == pytest.approx(found["none"]["nearest_hks"]["mean"], rel=1e-6)
    assert found["so3"]["nearest_position"]["mean"] > found["none"]["nearest_position"]["mean"]
    # By hand, over every reference point of every test pair: the nearest log-signature by brute force.
    store, errors = data.store, []
    for source, target in data.datasets["test"].pairs:
        S1, S2 = np.log(store.hks(source)), np.log(store.hks(target))
        guess = np.argmin(((S1[:, None] - S2[None]) ** 2).sum(2), axis=1)
        distances, diameter = store.geodesic_matrix(target)
        rows, truth = store.references[source], store.references[target]
        errors.append(distances[truth, guess[rows]].astype(np.float64).mean() / diameter)
    assert found["none"]["nearest_hks"]["mean"] == pytest.approx(np.mean(errors), rel=1e-6)
    assert found["none"]["nearest_hks"]["mean"] < found["none"]["random"]["mean"]


def test_shapes_are_centred_at_unit_area_whatever_their_scale(tmp_path, poses):
    write_benchmark(tmp_path / "small", poses, ["shuffled"] * 6)
    write_benchmark(tmp_path / "large", poses, ["shuffled"] * 6, scale=7.0)
    stored = []
    for name in ("small", "large"):
        data = module(tmp_path / name, tmp_path)
        data.prepare_data()
        data.setup()
        stored.append([data.store.mesh(k)[0] for k in range(6)])
        for k in range(6):
            V, F = data.store.mesh(k)
            areas = face_areas(V, F)
            assert areas.sum() == pytest.approx(1.0, rel=1e-5)
            np.testing.assert_allclose((areas[:, None] * V[F].mean(1)).sum(0), 0, atol=1e-6)
    for small, large in zip(*stored):
        np.testing.assert_allclose(small, large, atol=1e-5)


def test_the_metric_runs_over_every_reference_point(tmp_path, poses):
    references, _ = write_benchmark(tmp_path / "bench", poses, ["remeshed"] * 6)
    data = module(tmp_path / "bench", tmp_path)
    data.prepare_data()
    data.setup()
    store = data.store
    source, target = 3, 4
    labels = store.labels(source, target, data.label_tolerance)
    distances, diameter = store.geodesic_matrix(target)
    guess = np.random.default_rng(0).integers(store.vertex_counts()[target], size=len(labels))
    errors = pair_errors(store, source, target, labels, guess)
    # By hand: the geodesic distance between guess and truth at each of the 120 reference points.
    expected = distances[references[target], guess[references[source]]].astype(np.float64)
    assert len(errors.diameter) == REFERENCE_POINTS
    np.testing.assert_allclose(errors.diameter, expected / diameter)
    np.testing.assert_allclose(errors.sqrt_area, expected, rtol=1e-5)  # unit area
    perfect = pair_errors(store, source, target, labels, np.where(labels >= 0, labels, 0))
    shared = len(references[source]) - len(np.unique(references[source]))
    assert (perfect.diameter == 0).sum() >= REFERENCE_POINTS - shared


def test_error_over_sqrt_area_matches_closed_form_geodesics_on_a_sphere():
    import trimesh

    radius = 1.5  # geodesics are great-circle arcs radius·θ, the area 4π radius²
    sphere = trimesh.creation.icosphere(subdivisions=3)
    V, F = radius * np.asarray(sphere.vertices), np.asarray(sphere.faces)
    store = one_shape_store(V, F)
    assert store.sqrt_area(0) == pytest.approx(radius * np.sqrt(4 * np.pi), rel=0.01)  # the polyhedron's area
    truth = np.arange(len(V))
    guess = np.random.default_rng(0).integers(len(V), size=len(V))
    errors = pair_errors(store, 0, 0, truth, guess)
    cosine = np.einsum("ij,ij->i", V[guess], V[truth]) / radius**2
    closed = np.arccos(np.clip(cosine, -1, 1)) / np.sqrt(4 * np.pi)
    # The heat method reads geodesics 2 % short on this sphere (1 %-5 % per pair of vertices apart).
    far = closed > 0.1
    np.testing.assert_allclose(errors.sqrt_area[far], closed[far], rtol=0.06)
    assert errors.sqrt_area.mean() == pytest.approx(closed.mean(), rel=0.03)
    # Over the diameter πr instead: a factor √(4π)/π.
    assert errors.diameter.mean() == pytest.approx(closed.mean() * np.sqrt(4 * np.pi) / np.pi, rel=0.03)
    _, terms, curves = pair_metrics([errors])
    assert terms["geodesic_error_sqrt_area"][0] == pytest.approx(errors.sqrt_area.mean())
    assert curves.shape == (1, 2, 101) and (curves[0, 1] >= curves[0, 0]).all(), "√area (5.3) > diameter (4.7)"


def test_a_vertex_at_two_reference_points_takes_the_first():
    labels = reference_labels(np.array([2, 0, 2]), np.array([5, 6, 7]), 4)
    np.testing.assert_array_equal(labels, [6, -1, 5, -1])
    # The error drawn at such a vertex is its first reference point's too.
    errors = PairErrors(np.array([2, 0, 2]), np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(errors.per_vertex(4), [0.2, np.nan, 0.1, np.nan])


def test_bad_benchmark_folders_name_the_file_and_the_fix(tmp_path, poses):
    with pytest.raises(MeshError, match=r"data.remeshed=.*no shapes/ and correspondences/ folders"):
        module(tmp_path, tmp_path).prepare_data()
    write_benchmark(tmp_path / "bench", poses, ["shuffled"] * 6)
    with pytest.raises(ConfigError, match=r"holds 6 shapes, fewer than data.remeshed_train=5 \+ 2"):
        module(tmp_path / "bench", tmp_path, remeshed_train=5).prepare_data()
    with pytest.raises(ConfigError, match="data.holdout=poses with data.remeshed"):
        module(tmp_path / "bench", tmp_path, holdout="poses")
    with pytest.raises(ConfigError, match="data.faust and data.remeshed are both set"):
        module(tmp_path / "bench", tmp_path, faust=str(tmp_path))
    vts = tmp_path / "bench" / "correspondences" / "shape_2.vts"
    points = vts.read_text().split()
    vts.write_text("\n".join([*points[:7], "100000", *points[8:]]) + "\n")
    with pytest.raises(MeshError, match=r"shape_2.vts: line 8 names vertex 100000, outside 1\.\.\d+"):
        module(tmp_path / "bench", tmp_path).prepare_data()
    vts.unlink()
    with pytest.raises(MeshError, match=r"shape_2.off has no reference points .*shape_2.vts; add its .vts"):
        module(tmp_path / "bench", tmp_path).prepare_data()
    (tmp_path / "bench" / "correspondences" / "shape_2.vts").write_text("".join(f"{p}\n" for p in points))
    off = tmp_path / "bench" / "shapes" / "shape_3.off"
    text = off.read_text().splitlines()
    vertices, faces = map(int, text[1].split()[:2])
    a, b, c = map(int, text[2 + vertices].split()[1:])
    # Two more faces on the first face's edge (a, b): four faces share it.
    others = [v for v in range(vertices) if v not in (a, b, c)][:2]
    text[1] = f"{vertices} {faces + 2} 0"
    off.write_text("\n".join([*text, *(f"3 {a} {b} {v}" for v in others)]) + "\n")
    with pytest.raises(MeshError, match=r"shape_3.off: .*non-manifold.*repair the mesh, or remove it and its .vts"):
        module(tmp_path / "bench", tmp_path).prepare_data()
    off.write_text("OFF\n3 0 0\n0 0 0\n1 0 0\n0 1 0\n")
    with pytest.raises(MeshError, match=r"shape_3.off has no faces"):
        module(tmp_path / "bench", tmp_path).prepare_data()


def test_a_remeshed_benchmark_keeps_its_labels_under_noise_and_refuses_new_vertices(tmp_path, poses):
    from sn.geometry.perturb import Noise, Remesh

    write_benchmark(tmp_path / "bench", poses, ["shuffled"] * 6)
    clean = module(tmp_path / "bench", tmp_path)
    clean.prepare_data()
    clean.setup()
    noisy = module(tmp_path / "bench", tmp_path)
    noisy.test_perturbation = Noise(sigma=0.2)
    noisy.prepare_data()
    noisy.setup()
    moved, stored = noisy.datasets["test"][0], clean.datasets["test"][0]
    np.testing.assert_array_equal(moved["labels"], stored["labels"])
    assert np.abs(moved["source"]["positions"] - stored["source"]["positions"]).max() > 0
    remeshed = module(tmp_path / "bench", tmp_path)
    remeshed.test_perturbation = Remesh()
    remeshed.prepare_data()
    with pytest.raises(ConfigError, match="perturb=remesh with data.remeshed: its ground truth is given vertex"):
        remeshed.setup()


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_a_run_trained_on_one_benchmark_evaluates_on_another(tmp_path, poses):
    write_benchmark(tmp_path / "faust_r", poses, ["shuffled", "remeshed"] * 3)
    write_benchmark(tmp_path / "scape_r", poses, ["remeshed"] * 5, seed=2)
    run = tmp_path / "run"
    common = ["task=correspondence", "model=laplace", "experiment=smoke", f"data.cache_dir={tmp_path / 'cache'}"]
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sn.run",
            *common,
            f"data.remeshed={tmp_path / 'faust_r'}",
            "data.remeshed_train=4",
            f"hydra.run.dir={run}",
        ],
        check=True,
    )
    trained = json.loads((run / "results.json").read_text())
    assert trained["data"]["pairs"]["test"] == 2 and "geodesic_error_sqrt_area" in trained["test"]["terms"]
    subprocess.run(
        [
            sys.executable,
            "-m",
            "sn.evaluate",
            str(run),
            f"data.remeshed={tmp_path / 'scape_r'}",
            "data.remeshed_train=3",
        ],
        check=True,
    )
    [evaluation] = (run / "evaluations").glob("*/results.json")
    transfer = json.loads(evaluation.read_text())
    assert transfer["data"]["pairs"]["test"] == 2 and transfer["data"]["shapes"] == 5
    assert transfer["data"]["reference_points"] == REFERENCE_POINTS
    assert 0 <= transfer["test"]["terms"]["geodesic_error_sqrt_area"]["mean"] < 2
