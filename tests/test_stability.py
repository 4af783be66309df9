"""sn.stability: the deformation families, the output change of each backbone against what Theorem
4.1 says it may feel, and the tool's files."""

import copy
import json

import numpy as np
import pytest
import torch

from sn.geometry.deformation import axis_stretch, bend, bulge, deformation_measures, rigidly_aligned
from sn.geometry.mesh import grid_mesh, write_mesh
from sn.nn import model_label
from sn.config import backbone_constructor, model_names
from sn.stability import Network, Study, calibrate, fits, fixed_signal, main, measure, fields_of, packed_copies
from conftest import shipped_network, smoke_run, tensorboard_images


@pytest.fixture(scope="module")
def sheet():
    V, F = grid_mesh(21)  # the unit square, 21 x 21 vertices
    V = np.asarray(V, dtype=np.float64)
    V[:, 2] = 0.05 * np.sin(3 * V[:, 0]) * np.cos(2 * V[:, 1])  # curved, so that a stretch changes more than lengths
    return V, F


def rolled(V: np.ndarray) -> np.ndarray:
    """The flat unit square rolled into half a cylinder about the y axis: an isometry."""
    radius = 1 / np.pi
    angle = V[:, 0] / radius
    return np.stack([radius * np.sin(angle), V[:, 1], radius * (1 - np.cos(angle))], axis=1)


def test_each_deformation_is_the_identity_at_magnitude_zero_and_grows_with_it(sheet):
    V, F = sheet
    for deform in (lambda m: bend(V, F, m, 0), lambda m: axis_stretch(V, m, 0), lambda m: bulge(V, m, 0)):
        np.testing.assert_allclose(deform(0.0), V, atol=1e-6)  # ARAP stops within 3e-8 of the rest pose
        small, large = (
            deformation_measures(V, rigidly_aligned(V, deform(m)), F)["gradient"].mean() for m in (0.1, 0.2)
        )
        assert 0 < small < large


def test_an_axis_stretch_scales_along_orthogonal_axes_and_keeps_the_centroid(sheet):
    V, _ = sheet
    moved = axis_stretch(V, 0.3, seed=4)
    np.testing.assert_allclose(moved.mean(0), V.mean(0), atol=1e-12)
    # A linear map about the centroid: its singular values are the scales 1 + 0.3 u, u in [-1, 1].
    A = np.linalg.lstsq(V - V.mean(0), moved - V.mean(0), rcond=None)[0]
    scales = np.linalg.svd(A, compute_uv=False)
    assert np.all((scales >= 0.7 - 1e-9) & (scales <= 1.3 + 1e-9)) and np.ptp(scales) > 0.01


def backbones(depth: int = 4, width: int = 16) -> list[Network]:
    networks = []
    for model in model_names():
        torch.manual_seed(1)
        module = backbone_constructor(model)(in_channels=3, out_channels=8, depth=depth, width=width)
        networks.append(Network(model, "random", model, module.eval()))
    return networks


def changes(V, F, deformations: dict) -> dict[str, dict[str, float]]:
    """{deformation: {model: ‖ΔΦ‖/‖x‖}} through sn.stability.measure."""
    families = {name: ((name, lambda V, F, m, s, d=d: d(V), (1.0,)),) for name, d in deformations.items()}
    points, skipped = measure(Study([("sheet", V, F)], backbones()), draws=1, seed=0, families=families)
    assert not skipped
    found: dict[str, dict[str, float]] = {}
    for p in points:
        found.setdefault(p["family"], {})[p["model"]] = p["change"]
    return found


def test_the_laplace_backbone_feels_the_metric_and_the_dirac_backbone_every_turn_of_the_faces():
    """Rolling a flat sheet into a cylinder is an isometry (its chords shorten its edges by 0.1 %),
    ‖∇τ∇τ* − 1‖ ≈ 0 but ‖∇τ − 1‖ large;
    a uniform 5 % scale changes both a little. (c): the Laplace backbone hardly feels the roll;
    (d): the Dirac backbone feels it more than the scale."""
    V, F = grid_mesh(21)
    V = np.asarray(V, dtype=np.float64)
    roll, scale = rolled(V), 1.05 * V
    for moved, metric, gradient in ((roll, (0, 5e-3), (0.5, 9)), (scale, (0.1, 0.11), (0.049, 0.051))):
        measures = deformation_measures(V, rigidly_aligned(V, moved), F)
        assert metric[0] <= measures["metric"].mean() <= metric[1]
        assert gradient[0] <= measures["gradient"].mean() <= gradient[1]
    found = changes(V, F, {"roll": lambda _: roll, "scale": lambda _: scale})
    assert found["roll"]["mlp"] == 0 and found["roll"]["pointcloud"] == 0  # never read the geometry
    assert found["scale"]["mlp"] == 0 and found["scale"]["pointcloud"] == 0
    assert found["roll"]["laplace"] < 0.1 * found["scale"]["laplace"]
    assert found["roll"]["dirac"] > found["scale"]["dirac"]


def test_the_output_change_is_measured_with_the_input_fixed(sheet):
    """x comes from the undeformed mesh alone: the same network on the same mesh twice changes by
    exactly 0, and a rigid motion of the mesh (taken out before the network sees it) by ~0."""
    V, F = sheet
    from scipy.spatial.transform import Rotation

    turned = V @ Rotation.from_euler("xyz", [0.3, -0.5, 1.1]).as_matrix().T + [2.0, 0.0, -1.0]
    found = changes(V, F, {"same": lambda _: V.copy(), "turned": lambda _: turned})
    assert all(value == 0 for value in found["same"].values())
    assert max(found["turned"].values()) < 1e-5


def test_calibration_gives_every_batchnorm_channel_a_spread(sheet):
    """One pass over the mesh alone gives the average-pooled channels next to no variance, which
    BatchNorm would then blow up; the calibration's signals give them a real one."""
    V, F = sheet

    def smallest_variance(calibrated):
        return min(float(m.running_var.min()) for m in calibrated.modules() if isinstance(m, torch.nn.BatchNorm1d))

    torch.manual_seed(0)
    network = shipped_network("laplace", 3, 8, depth=4, width=16)
    fields = fields_of(V, F, network.required_fields)
    alone = copy.deepcopy(network)
    for norm in (m for m in alone.modules() if isinstance(m, torch.nn.BatchNorm1d)):
        norm.momentum = None
    with torch.no_grad():
        alone(torch.from_numpy(fixed_signal(V, 3, "noise")), packed_copies(F, len(V), fields))
    calibrate(network, V, F, fields, seed=0)
    assert not network.training
    assert smallest_variance(alone) < 1e-6 and smallest_variance(network) > 1e-5
    x = fixed_signal(V, 6)
    assert x.shape == (len(V), 6) and np.allclose(x[:, :3], x[:, 3:]) and np.allclose(x.std(0), 1, atol=1e-5)


def test_fits_recover_a_known_slope():
    points = [
        {
            "group": "g",
            "model": "dirac",
            "weights": "random",
            "family": family,
            "change": 0.5 * m + 0.25 * g,
            "metric_max": m,
            "metric_mean": m / 2,
            "gradient_max": g,
            "gradient_mean": g / 2,
        }
        for family in ("bending", "stretching")
        for m, g in ((0.1, 0.0), (0.2, 0.0), (0.4, 0.0))
    ]
    rows = fits(points)
    assert len(rows) == 2
    assert rows[0]["beta_metric_max"] == pytest.approx(0.5) and rows[0]["beta_metric_mean"] == pytest.approx(1.0)
    assert rows[0]["rho_metric_max"] == pytest.approx(1.0)


def test_the_tool_writes_its_table_json_pictures_and_tensorboard(tmp_path, sheet):
    V, F = sheet
    mesh = write_mesh(tmp_path / "sheet.ply", V, F)
    out = tmp_path / "stability"
    main(["--mesh", str(mesh), "--depth", "2", "--width", "8", "--inits", "1", "--out", str(out), "--threads", "1"])
    saved = json.loads((out / "stability.json").read_text())
    groups = {p["group"] for p in saved["points"]}
    assert groups == {f"{model_label(model)}, random" for model in model_names()}
    assert {"MLP, random", "PointCloud, random", "Laplace, random", "Dirac, random"} <= groups
    kinds = {(p["family"], p["kind"]) for p in saved["points"]}
    assert kinds == {("bending", "bend"), ("stretching", "axis stretch"), ("stretching", "bulge")}
    assert {r["group"] for r in saved["fits"]} == groups
    text = (out / "table.md").read_text()
    assert "| Dirac, random | bending |" in text and "Bending β over stretching β" in text
    pictures = sorted(f"stability-{model}-random.png" for model in model_names())
    assert sorted(p.name for p in out.glob("*.png")) == pictures
    images = tensorboard_images(out)
    assert set(images) == {f"stability/{g}" for g in groups} and min(min(size) for size in images.values()) > 300
    with pytest.raises(SystemExit, match="already holds files"):
        main(["--mesh", str(mesh), "--depth", "2", "--width", "8", "--inits", "1", "--out", str(out)])


def test_a_trained_run_is_measured_on_its_own_test_meshes_with_its_weights_untouched(tmp_path, cache_dir):
    overrides = ["task=temporal", "model=laplace", "experiment=smoke", "model.depth=2", "model.width=8"]
    run = smoke_run(tmp_path / "run", overrides, cache_dir)
    out = tmp_path / "stability"
    main(["--runs", str(run), "--meshes", "1", "--inits", "1", "--out", str(out), "--threads", "1"])
    saved = json.loads((out / "stability.json").read_text())
    groups = {p["group"] for p in saved["points"]}
    assert groups == {"Laplace backbone (run), trained", "Laplace backbone (run), random"}
    assert {p["mesh"] for p in saved["points"]} == {"run test last conditioning frames 0"}
    changes = {g: [p["change"] for p in saved["points"] if p["group"] == g] for g in groups}
    assert all(c > 0 for values in changes.values() for c in values)
    assert changes["Laplace backbone (run), trained"] != changes["Laplace backbone (run), random"]
    # The trained network is the checkpoint's backbone, untouched by the re-initialised copies.
    from sn.stability import run_studies
    from sn.checkpoints import CHECKPOINT, load_checkpoint

    [study] = run_studies([run], [], count=1, inits=1, seed=0)
    trained, random = (next(n.module for n in study.networks if n.weights == w) for w in ("trained", "random"))
    saved = load_checkpoint(run / CHECKPOINT)["state_dict"]
    for name, value in trained.state_dict().items():
        assert torch.equal(value, saved[f"backbone.{name}"]), name
    assert not torch.equal(random.input.weight, trained.input.weight)


@pytest.mark.parametrize(
    "flags, named",
    [
        (["--draws", "0"], "--draws 0: give 1 or more"),
        (["--inits", "0"], "--inits 0: give 1 or more"),
        (["--meshes", "0"], "--meshes 0: give 1 or more"),
        (["--depth", "0"], "--depth 0: give 1 or more"),
        (["--vertices", "3"], "--vertices 3: give 100 or more"),
        (["--threads", "0"], "--threads 0: give a positive number of CPU threads"),
        (["--threads", "-1"], "--threads -1: give a positive number of CPU threads"),
    ],
)
def test_a_count_that_would_measure_nothing_is_refused_naming_its_flag(tmp_path, flags, named):
    with pytest.raises(SystemExit) as exit:
        main([*flags, "--out", str(tmp_path / "out")])
    assert str(exit.value).startswith(f"error: {named}") and not (tmp_path / "out").exists()


def test_an_out_that_is_a_file_is_refused_naming_it(tmp_path):
    (tmp_path / "taken").write_text("mine\n")
    with pytest.raises(SystemExit, match="--out .*taken is a file; give a folder"):
        main(["--out", str(tmp_path / "taken")])
    assert (tmp_path / "taken").read_text() == "mine\n"
