"""The learned operator (sn/nn/operators/learned.py): its coefficient family holds D, D's adjoint
and, composed, the cotangent Laplacian, checked against sn.geometry's Δ and D; a block of it
with D's coefficients is a Dirac block; and it has the invariances its docstring claims."""

import json

import numpy as np
import pytest
import torch
import trimesh

from sn.data.collate import pack_meshes
from sn.geometry.fields import mesh_fields
from sn.geometry import laplacian
from sn.geometry.mesh import grid_mesh
from sn.nn import SurfaceNetwork
from sn.nn.blocks import SurfaceBlock
from sn.nn.operators import FaceStream
from sn.nn.operators.learned import CornerCoefficients, Learned
from sn.nn.sparse import quaternion_matmul

NAMES = sorted(set(Learned.fields) | {"dirac", "dirac_adj", "laplacian"})
# ELU is the identity above 0: hidden units offset by this much pass the edge through unchanged.
OFFSET = 8.0


def _meshes():
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=1.3)
    patch = grid_mesh(9, 0.1 * np.random.default_rng(0).standard_normal((9, 9)))
    return [(np.asarray(sphere.vertices), np.asarray(sphere.faces)), patch]


def _batch(meshes, names=NAMES):
    return pack_meshes(
        [F for _, F in meshes], [len(V) for V, _ in meshes], [mesh_fields(V, F, names) for V, F in meshes]
    )


def _pass_opposite_edge(network: CornerCoefficients, sign: float) -> None:
    """Make `network` output the pure quaternion sign · ê_j / 2 (ê_j: features 0-2), exactly."""
    with torch.no_grad():
        for layer in (network.hidden, network.out):
            layer.weight.zero_()
            layer.bias.zero_()
        for axis in range(3):
            network.hidden.weight[axis, axis] = 1.0
            network.hidden.bias[axis] = OFFSET
            network.out.weight[1 + axis, axis] = sign / 2
            network.out.bias[1 + axis] = -sign * OFFSET / 2


def _as_dirac(operator: Learned) -> Learned:
    _pass_opposite_edge(operator.to_faces, -1.0)
    _pass_opposite_edge(operator.to_vertices, 1.0)
    return operator


@pytest.fixture(scope="module")
def meshes():
    meshes = _meshes()
    geometry, *_ = Learned.corner_geometry(_batch(meshes), torch.float32)
    assert geometry[..., :3].abs().max() < OFFSET  # the construction above holds on these meshes
    return meshes


def test_dirac_and_its_adjoint_are_learned_operators(meshes):
    batch = _batch(meshes).to(torch.float64)
    operator = _as_dirac(Learned(8)).double()
    x = torch.randn(sum(len(V) for V, _ in meshes), 8, dtype=torch.float64)
    faces = operator.vertices_to_faces(x, batch)
    torch.testing.assert_close(faces, quaternion_matmul(batch.field("dirac"), x), rtol=1e-5, atol=1e-5)
    y = torch.randn(len(batch.faces), 8, dtype=torch.float64)
    torch.testing.assert_close(
        operator.faces_to_vertices(y, batch),
        quaternion_matmul(batch.field("dirac_adj"), y),
        rtol=1e-5,
        atol=1e-5,
    )


def test_the_two_stages_with_dirac_coefficients_compose_to_the_laplacian_on_real_features(meshes):
    batch = _batch(meshes).to(torch.float64)
    operator = _as_dirac(Learned(8)).double()
    real = torch.randn(sum(len(V) for V, _ in meshes), 2, dtype=torch.float64)
    x = torch.cat([real, torch.zeros(len(real), 6, dtype=torch.float64)], dim=1)  # components 1-3 zero
    composed = operator.faces_to_vertices(operator.vertices_to_faces(x, batch), batch)
    expected = np.concatenate(
        [laplacian(V, F) @ part for (V, F), part in zip(meshes, torch.split(real, [len(V) for V, _ in meshes]))]
    )
    np.testing.assert_allclose(
        composed[:, :2].detach().numpy(), expected, rtol=1e-4, atol=1e-4 * np.abs(expected).max()
    )


def test_a_learned_block_with_dirac_coefficients_is_a_dirac_block(meshes):
    torch.manual_seed(0)
    batch = _batch(meshes)
    dirac, learned = SurfaceBlock(8, "dirac"), SurfaceBlock(8, "learned")
    learned.load_state_dict(dirac.state_dict(), strict=False)
    _as_dirac(learned.operator)
    x = torch.randn(sum(len(V) for V, _ in meshes), 8)
    faces = FaceStream.of(torch.randn(len(batch.faces), 8))
    (x_dirac, f_dirac), (x_learned, f_learned) = dirac(x, faces, batch), learned(x, faces, batch)
    torch.testing.assert_close(x_learned, x_dirac, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(f_learned.values, f_dirac.values, rtol=1e-4, atol=1e-4)


def _first_stage(operator, V, F, x):
    return operator.vertices_to_faces(x, _batch([(V, F)], Learned.fields))


def test_it_ignores_translation_scales_as_a_first_order_operator_and_feels_rotation(meshes):
    torch.manual_seed(0)
    operator = Learned(8)
    V, F = meshes[0]
    x = torch.randn(len(V), 8)
    out = _first_stage(operator, V, F, x)
    torch.testing.assert_close(_first_stage(operator, V + np.array([3.0, -2.0, 1.0]), F, x), out, rtol=1e-4, atol=1e-4)
    torch.testing.assert_close(_first_stage(operator, 2.5 * V, F, x), out / 2.5, rtol=1e-4, atol=1e-4)
    rotation = trimesh.transformations.rotation_matrix(0.7, [1.0, 2.0, 0.5])[:3, :3]
    rotated = _first_stage(operator, V @ rotation.T, F, x)
    assert (rotated - out).norm() > 0.1 * out.norm()  # world-frame edges and normals: not invariant


def test_each_block_trains_its_own_coefficient_networks(meshes):
    torch.manual_seed(0)
    net = SurfaceNetwork(in_channels=3, out_channels=2, name="learned", pattern=["learned"], depth=3, width=8)
    batch = _batch(meshes, net.required_fields)
    net(torch.randn(batch.num_vertices, 3), batch).square().sum().backward()
    networks = [p for name, p in net.named_parameters() if ".operator." in name]
    assert len(networks) == 3 * 2 * 4  # 3 blocks, 2 networks, 2 layers' weight and bias
    assert len({p.data_ptr() for p in networks}) == len(networks)
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in networks)


def test_the_probe_finds_dirac_in_a_learned_operator_with_dirac_coefficients_and_not_in_a_random_one(meshes):
    from sn.probe import COMPARISONS, block_features, explained

    torch.manual_seed(0)
    batches = [_batch(meshes), _batch(meshes[::-1])]
    inputs = [torch.randn(b.num_vertices, 8) for b in batches]

    def scores(operator):
        fit, scored = (block_features(operator, a, b) for a, b in zip(inputs, batches))
        return {
            f"{t} ~ {s}": explained((fit[s].numpy(), fit[t].numpy()), (scored[s].numpy(), scored[t].numpy()))
            for t, s in COMPARISONS
        }

    dirac = scores(_as_dirac(Learned(8)))
    assert dirac["faces ~ D a"] == pytest.approx(1.0, abs=1e-6)
    assert dirac["vertices ~ D_adj D a"] == pytest.approx(1.0, abs=1e-6)
    assert dirac["vertices ~ [a, Δa]"] < 0.99  # D_adj D is not Δ on quaternion features
    random = scores(Learned(8))
    assert random["faces ~ D a"] < 0.9 and random["vertices ~ D_adj D a"] < 0.9


@pytest.mark.slow  # 20-60 s on 2 cores: a smoke run, then the probe's two passes over its test set
def test_the_probe_reads_a_run_folder_and_prints_each_learned_blocks_scores(tmp_path, cache_dir, capsys):
    from conftest import smoke_run

    from sn import probe

    overrides = ["task=temporal", "model=learned", "experiment=smoke", "model.depth=3", "model.width=8"]
    run = smoke_run(tmp_path / "run", overrides + ["data.test_sequences=8", "data.batch_size=2"], cache_dir)
    capsys.readouterr()  # the training's progress bars
    probe.main([str(run), "--batches", "4", "--json"])
    (report,) = json.loads(capsys.readouterr().out)["runs"]
    assert [row["block"] for row in report["trained"]] == [0, 2] == [row["block"] for row in report["initial"]]
    for row in report["trained"] + report["initial"]:
        assert all(np.isfinite(row[f"{t} ~ {s}"]) and row[f"{t} ~ {s}"] <= 1 for t, s in probe.COMPARISONS)
    probe.main([str(run), "--batches", "4"])
    assert capsys.readouterr().out.count("\n| 0 | ") == 2
    with pytest.raises(SystemExit):  # the same run twice would be a spread of zero over one run
        probe.main([str(run), str(run), "--batches", "4"])
    assert "is given twice" in capsys.readouterr().err


def _probe_report(run: str, blocks: list[int], scores: list[float]) -> dict:
    from sn.probe import COMPARISONS

    def rows(offset: float):
        return [
            {"backbone": 0, "block": block, **{f"{t} ~ {s}": score + offset for t, s in COMPARISONS}}
            for block, score in zip(blocks, scores)
        ]

    return {"run": run, "steps": 100, "batches": 4, "initial": rows(-0.5), "trained": rows(0.0)}


def test_the_probe_table_over_seeds_gives_each_cells_mean_and_sample_std_and_refuses_other_models():
    from sn.errors import ConfigError
    from sn.probe import COMPARISONS, probe_table

    seeds = [_probe_report(f"seed={k}", [0, 2], [0.1 * k, 0.9]) for k in range(3)]
    table = probe_table(seeds)
    # block 0: trained 0.0, 0.1, 0.2 -> mean 0.1, sample std 0.1; initial 0.5 lower, same spread
    assert "| 0 | 0 | " + " | ".join(["-0.400 (0.100) -> 0.100 (0.100)"] * len(COMPARISONS)) + " |" in table
    assert "| 0 | 2 | " + " | ".join(["0.400 (0.000) -> 0.900 (0.000)"] * len(COMPARISONS)) + " |" in table
    assert "Mean (std) over 3 runs" in table
    assert "| 0 | 0 | " + " | ".join(["-0.500 -> 0.000"] * len(COMPARISONS)) + " |" in probe_table(seeds[:1])
    with pytest.raises(ConfigError, match="seeds of one configuration"):
        probe_table([seeds[0], _probe_report("other", [0, 2, 4], [0.1, 0.2, 0.3])])
