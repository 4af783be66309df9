import numpy as np
import pytest

from sn.config import model_names
from sn.errors import ConfigError
from sn.geometry.mesh import MeshError
from conftest import shipped_network
import torch
from quaternions import hamilton

from sn.data.collate import block_matrix, pack_meshes
from sn.geometry.fields import mesh_fields
from sn.geometry import dirac
from sn.nn import TABLE_1, SurfaceNetwork, count_parameters
from sn.nn.blocks import NormLinear, SurfaceBlock
from sn.nn.sparse import sparse_matmul, quaternion_matmul


def _batch(patches, fields):
    return pack_meshes(
        [F for _, F in patches], [len(V) for V, _ in patches], [mesh_fields(V, F, fields) for V, F in patches]
    )


def test_mesh_parts_give_back_each_packed_mesh(patches):
    meshes = _batch(patches, ())
    parts = meshes.mesh_parts()
    assert len(parts) == len(patches)
    vertices = torch.from_numpy(np.concatenate([V for V, _ in patches]))
    for (rows, faces), (V, F) in zip(parts, patches):
        np.testing.assert_array_equal(vertices[rows].numpy(), V)
        np.testing.assert_array_equal(faces.numpy(), F)


@pytest.mark.parametrize(
    "name,expected", [("mlp", 519_672), ("pointcloud", 1_018_872), ("laplace", 1_018_872), ("dirac", 1_018_872)]
)
def test_parameter_counts_match_table_1(name, expected):
    assert count_parameters(shipped_network(name, 6, 120, depth=15, width=128)) == expected


@pytest.mark.parametrize("name,expected", [("mlp", 1), ("pointcloud", None), ("laplace", 16), ("dirac", 8)])
def test_receptive_fields_match_table_1(name, expected):
    assert shipped_network(name, 6, 120, depth=15, width=128).receptive_field == expected


def test_backbone_patterns_alternate_with_average_pooling():
    ops = lambda name: [b.operator.name for b in shipped_network(name, 6, 120, depth=5, width=8).blocks]  # noqa: E731
    assert ops("mlp") == ["identity"] * 5
    assert ops("pointcloud") == ["average"] * 5
    assert ops("laplace") == ["laplace", "average", "laplace", "average", "laplace"]
    assert ops("dirac") == ["dirac", "average", "dirac", "average", "dirac"]
    assert list(TABLE_1) == ["mlp", "pointcloud", "laplace", "dirac"]


def test_dirac_width_must_be_multiple_of_four():
    with pytest.raises(ValueError, match="multiple of 4"):
        shipped_network("dirac", 6, 120, depth=3, width=30)
    shipped_network("laplace", 6, 120, depth=3, width=30)  # only Dirac needs quaternions


def test_a_model_without_a_pattern_is_refused():
    with pytest.raises(ValueError, match="model 'gcn' has no model.pattern"):
        SurfaceNetwork("gcn", 6, 120)


@pytest.mark.parametrize("name", model_names())
def test_packed_forward_equals_per_mesh_forwards(name, patches):
    torch.manual_seed(0)
    net = shipped_network(name, 6, 12, depth=4, width=16)
    fields = net.required_fields
    # Train one step on the packed batch so BatchNorm running stats are not trivial.
    packed = _batch(patches, fields)
    inputs = [torch.randn(len(V), 6) for V, _ in patches]
    net.train()
    net(torch.cat(inputs), packed).square().mean().backward()
    net.eval()
    with torch.no_grad():
        together = net(torch.cat(inputs), packed)
        alone = torch.cat([net(x, _batch([p], fields)) for x, p in zip(inputs, patches)])
    torch.testing.assert_close(together, alone, rtol=1e-5, atol=1e-5)


def test_batchnorm_statistics_cover_exactly_the_real_vertices(patches):
    """The first BatchNorm sees [x, mean_mesh(x)] over the packed vertices: its batch
    mean must be the mean over all real vertices (there are no padding rows)."""
    torch.manual_seed(0)
    net = shipped_network("pointcloud", 6, 3, depth=1, width=8)
    packed = _batch(patches, ())
    inputs = torch.randn(packed.num_vertices, 6)
    block = net.blocks[0]
    block.half1.norm.momentum = 1.0  # running stats become this batch's stats
    net.train()
    net(inputs, packed)
    a = torch.nn.functional.elu(net.input(inputs))
    per_mesh = torch.stack([part.mean(0) for part in torch.split(a, [len(V) for V, _ in patches])])
    expected = torch.cat(
        [a.mean(0), (per_mesh * torch.tensor([len(V) for V, _ in patches])[:, None]).sum(0) / packed.num_vertices]
    )
    torch.testing.assert_close(block.half1.norm.running_mean, expected.detach(), rtol=1e-5, atol=1e-6)


def test_quaternion_matmul_is_the_hamilton_product(patches):
    """quaternion_matmul with D equals sum_j D_fj * x_j in quaternion algebra,
    with channel a*q + k holding component a of quaternion k."""
    V, F = patches[0]
    D, _ = dirac(V, F)
    q = 3
    x = np.random.default_rng(0).standard_normal((len(V), 4 * q))
    op = block_matrix([D])
    op_double = type(op)(op.matrix.to(torch.float64), op.transpose.to(torch.float64))
    got = quaternion_matmul(op_double, torch.from_numpy(x)).numpy()

    Dd = D.toarray()
    for f in (0, len(F) // 2, len(F) - 1):
        for k in range(q):
            total = np.zeros(4)
            for j in F[f]:
                entry = Dd[4 * f : 4 * f + 4, 4 * j]  # first column of the block is the quaternion
                total += hamilton(entry, x[j, k::q])
            # The packed D stores float32 values, hence the tolerance.
            np.testing.assert_allclose(got[f, k::q], total, rtol=1e-5, atol=1e-4)


def test_sparse_matmul_gradient_matches_dense(patches):
    V, F = patches[1]
    L = mesh_fields(V, F, ("laplacian",))["laplacian"]
    op = block_matrix([L])
    x = torch.randn(len(V), 5, requires_grad=True)
    w = torch.randn(len(V), 5)
    (sparse_matmul(op, x) * w).sum().backward()
    dense = torch.from_numpy(L.toarray())
    torch.testing.assert_close(x.grad, dense.T @ w, rtol=1e-4, atol=1e-5)


def test_csr_product_ignores_the_contents_of_its_output(patches):
    """csr_product writes into an uninitialised tensor with beta = 0: torch must ignore what is
    there, NaN included, as BLAS does."""
    from sn.nn.sparse import csr_product

    V, F = patches[1]
    L = block_matrix([mesh_fields(V, F, ("laplacian",))["laplacian"]]).matrix
    x = torch.randn(len(V), 5)
    poisoned = torch.full((len(V), 5), float("nan"))
    clean = csr_product(L, x)
    assert torch.equal(csr_product(L, x, out=poisoned), clean)
    # Against float64, within float32 rounding of the row's terms: the Laplacian's large entries
    # cancel, so an error relative to the result itself depends on the kernel's summation order.
    dense, x64 = L.to_dense().double(), x.double()
    error = (clean.double() - dense @ x64).abs()
    assert (error <= 1e-5 * (dense.abs() @ x64.abs())).all()


@pytest.mark.parametrize("split", [[7], [3, 4], [2, 2, 3]])
def test_norm_linear_equals_batchnorm_then_linear_on_the_concatenation(split):
    """The fused layer against the straightforward reference: outputs, gradients of
    inputs and parameters, and running statistics, in train and eval mode."""
    torch.manual_seed(0)
    fused = NormLinear(sum(split), 5)
    reference_norm, reference_linear = torch.nn.BatchNorm1d(sum(split)), torch.nn.Linear(sum(split), 5)
    reference_linear.load_state_dict(fused.linear.state_dict())
    with torch.no_grad():
        fused.norm.weight.uniform_(0.5, 1.5)
        fused.norm.bias.uniform_(-0.5, 0.5)
    reference_norm.load_state_dict(fused.norm.state_dict())
    parts = [torch.randn(50, c, dtype=torch.float32, requires_grad=True) for c in split]
    ref_parts = [p.detach().clone().requires_grad_() for p in parts]
    residual = torch.randn(50, 5, requires_grad=True)
    residual_ref = residual.detach().clone().requires_grad_()
    out = fused(parts, residual=residual)
    ref = residual_ref + reference_linear(reference_norm(torch.cat(ref_parts, dim=1)))
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    grad = torch.randn_like(out)
    out.backward(grad)
    ref.backward(grad)
    for p, r in zip(parts + [residual], ref_parts + [residual_ref]):
        torch.testing.assert_close(p.grad, r.grad, rtol=1e-5, atol=1e-5)
    for (name, p), r in zip(
        fused.named_parameters(),
        [reference_norm.weight, reference_norm.bias, reference_linear.weight, reference_linear.bias],
    ):
        torch.testing.assert_close(p.grad, r.grad, rtol=1e-5, atol=1e-5, msg=name)
    for key, value in reference_norm.state_dict().items():
        torch.testing.assert_close(fused.norm.state_dict()[key], value, msg=key)
    fused.eval()
    reference_norm.eval()
    torch.testing.assert_close(
        fused(parts), reference_linear(reference_norm(torch.cat(parts, dim=1))), rtol=1e-5, atol=1e-5
    )


def test_norm_linear_on_per_mesh_rows_equals_the_broadcast_reference(patches):
    """PerMesh parts (average pooling) against BatchNorm + linear on the broadcast rows."""
    from sn.nn.operators import PerMesh

    torch.manual_seed(1)
    meshes = _batch(patches, ())
    fused = NormLinear(8, 5)
    reference_norm, reference_linear = torch.nn.BatchNorm1d(8), torch.nn.Linear(8, 5)
    reference_linear.load_state_dict(fused.linear.state_dict())
    with torch.no_grad():
        fused.norm.weight.uniform_(0.5, 1.5)
        fused.norm.bias.uniform_(-0.5, 0.5)
    reference_norm.load_state_dict(fused.norm.state_dict())
    x = torch.randn(meshes.num_vertices, 4, requires_grad=True)
    x_ref = x.detach().clone().requires_grad_()
    for step in range(2):  # the second step uses updated running statistics
        out = fused([x, PerMesh(meshes.vertex_mean(x), meshes)])
        ref = reference_linear(reference_norm(torch.cat([x_ref, meshes.broadcast(meshes.vertex_mean(x_ref))], 1)))
        torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
        grad = torch.randn_like(out)
        out.backward(grad)
        ref.backward(grad)
        torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-4, atol=1e-5)
        for key, value in reference_norm.state_dict().items():
            torch.testing.assert_close(fused.norm.state_dict()[key], value, msg=key)
    fused.eval()
    reference_norm.eval()
    with torch.no_grad():
        torch.testing.assert_close(
            fused([x, PerMesh(meshes.vertex_mean(x), meshes)]),
            reference_linear(reference_norm(torch.cat([x, meshes.broadcast(meshes.vertex_mean(x))], 1))),
            rtol=1e-5,
            atol=1e-5,
        )


def test_backbone_on_per_mesh_input_parts_equals_the_broadcast_concatenation(patches):
    """The VAE decoder's input: per-vertex coordinates beside a per-mesh latent, projected on the
    per-mesh rows, against the backbone on the broadcast and concatenated input."""
    from sn.nn.operators import PerMesh

    torch.manual_seed(2)
    meshes = _batch(patches, ("laplacian",))
    net = shipped_network("laplace", 2 + 6, 3, depth=2, width=8)
    xy = torch.randn(meshes.num_vertices, 2, requires_grad=True)
    latent = torch.randn(meshes.num_meshes, 6, requires_grad=True)
    out = net([xy, PerMesh(latent, meshes)], meshes)
    grad = torch.randn_like(out)
    out.backward(grad)
    got = (out.detach(), xy.grad.clone(), latent.grad.clone(), net.input.weight.grad.clone())
    net.zero_grad()
    xy.grad = latent.grad = None
    ref = net(torch.cat([xy, meshes.broadcast(latent)], dim=1), meshes)
    ref.backward(grad)
    for a, b in zip(got, (ref.detach(), xy.grad, latent.grad, net.input.weight.grad)):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="7 channels together; the backbone takes 8"):
        net([xy, PerMesh(latent[:, :5], meshes)], meshes)


@pytest.mark.parametrize("training", [True, False])
def test_folded_norm_linear_passes_gradcheck(training):
    """The hand-written backward of BatchNorm folded into the GEMM against finite differences
    in float64, with two dense parts, an input offset that the folding must cancel and a
    residual added in the accumulator."""
    from sn.nn.fused import _FoldedNormLinear

    torch.manual_seed(2)
    double = dict(dtype=torch.float64)
    weight, bias = torch.randn(3, 5, **double, requires_grad=True), torch.randn(3, **double, requires_grad=True)
    gamma = (torch.rand(5, **double) + 0.5).requires_grad_()
    beta = torch.randn(5, **double, requires_grad=True)
    running_mean, running_var = torch.rand(5, **double) - 0.5, torch.rand(5, **double) + 0.5
    residual = torch.randn(12, 3, **double, requires_grad=True)
    parts = ((3 + torch.randn(12, 2, **double)).requires_grad_(), torch.randn(12, 3, **double, requires_grad=True))

    def function(*inputs):
        # Momentum 0 keeps the running statistics fixed across gradcheck's repeated calls.
        return _FoldedNormLinear.apply(
            ((0, 2), (2, 5)), training, 0.0, 1e-5, *inputs[:4], running_mean, running_var, *inputs[4:]
        )

    assert torch.autograd.gradcheck(function, (weight, bias, gamma, beta, residual, *parts))


def test_elu_equals_torch_elu_in_value_and_gradient():
    from sn.nn.fused import elu

    x = torch.cat([torch.linspace(-30, 30, 2001), torch.tensor([0.0, -1e-8, 1e-8, float("-inf")])])
    x = x.requires_grad_()
    x_ref = x.detach().clone().requires_grad_()
    y, y_ref = elu(x), torch.nn.functional.elu(x_ref)
    torch.testing.assert_close(y, y_ref, rtol=0, atol=2e-7)
    grad = torch.randn_like(y)
    y.backward(grad)
    y_ref.backward(grad)
    torch.testing.assert_close(x.grad, x_ref.grad, rtol=1e-6, atol=1e-6)
    assert elu(torch.tensor([float("nan")])).isnan().all()


@pytest.mark.parametrize("face_update", ["replace", "residual"])
def test_dirac_block_face_update_follows_eq_3_or_adds(face_update, patches):
    """Eq. 3: the new face features are C·D x + E·y, computed here from the block's weights and
    the dense Dirac operator (in eval mode, with running statistics of its own), replacing the
    incoming y; the residual variant adds them to y. Dropping either term fails."""
    from sn.nn.blocks import SurfaceBlock
    from sn.nn.operators import FaceStream

    torch.manual_seed(0)
    meshes = _batch(patches[:2], ("dirac", "dirac_adj"))
    width = 8
    block = SurfaceBlock(width, "dirac", face_update).eval()
    norm, linear = block.half1.norm, block.half1.linear
    with torch.no_grad():
        norm.running_mean.uniform_(-0.5, 0.5), norm.running_var.uniform_(0.5, 2.0)
        norm.weight.uniform_(0.5, 1.5), norm.bias.uniform_(-0.2, 0.2)
    x, faces = torch.randn(meshes.num_vertices, width), torch.randn(meshes.num_faces, width)
    with torch.no_grad():
        _, new_faces = block(x, FaceStream.of(faces), meshes)
        # The quaternion operator acts on the (4 rows a vertex, width / 4) view of the features.
        Dx = (meshes.field("dirac").dense() @ torch.nn.functional.elu(x).reshape(-1, width // 4)).reshape(-1, width)
        normed = torch.nn.functional.batch_norm(
            torch.cat([Dx, torch.nn.functional.elu(faces)], 1),
            norm.running_mean,
            norm.running_var,
            norm.weight,
            norm.bias,
            eps=norm.eps,
        )
        from_x = normed[:, :width] @ linear.weight[:, :width].T  # C·D x
        from_y = normed[:, width:] @ linear.weight[:, width:].T  # E·y
        # Float32 rounding bound per entry: the sum of its terms' sizes (D's entries are large, so
        # an entry near 0 is a cancellation whose last digits depend on the kernel's order).
        rounding = 1e-5 * (normed.abs() @ linear.weight.abs().T + linear.bias.abs() + faces.abs() + 1)
    expected = from_x + from_y + linear.bias + (faces if face_update == "residual" else 0)
    assert ((new_faces.values - expected).abs() <= rounding).all()
    assert ((new_faces.activated - torch.nn.functional.elu(expected)).abs() <= rounding).all()
    for dropped in (from_x, from_y):
        assert (new_faces.values - (expected - dropped)).abs().max() > 0.1


def test_face_update_is_checked_and_defaults_to_eq_3():
    assert {b.face_update for b in shipped_network("dirac", 6, 120, depth=3, width=8).blocks} == {"replace"}
    with pytest.raises(ValueError, match="model.face_update='sum'"):
        shipped_network("dirac", 6, 120, depth=3, width=8, face_update="sum")


def test_an_operator_whose_parts_break_its_widen_is_refused_when_its_block_is_built(scratch_registries):
    from sn.nn.operators import Operator

    class Thrice(Operator):
        """x -> [x, x, x] while declaring the default widen 2: against the contract."""

        name = "test_thrice"

        def mix(self, x, meshes):
            return [x, x, x]

    class Lopsided(Operator):
        """Its first half keeps the contract, its second does not."""

        name = "test_lopsided"

        def first(self, a, faces, meshes):
            return [a, a]

        def second(self, b, a, meshes):
            return [b]

    with pytest.raises(ConfigError, match=r"operator 'test_thrice': its first half returns parts of \[8, 8, 8\]"):
        SurfaceBlock(8, "test_thrice")  # refused when built, before any batch
    with pytest.raises(ConfigError, match=r"operator 'test_lopsided': its second half returns parts of \[8\]"):
        SurfaceBlock(8, "test_lopsided")


def _needs_ten_vertices(V, F):
    """A field that small meshes cannot carry, as a spectral one whose eigenpairs outnumber them."""
    if len(V) < 10:
        raise MeshError(f"{len(V)} vertices: this field needs 10 or more")
    return np.ones((len(V), 1))


def test_an_operator_whose_fields_the_trial_mesh_cannot_carry_is_checked_at_its_first_batch(
    patches, scratch_registries
):
    from sn.geometry.fields import FieldFamily, register_fields
    from sn.nn.operators import Operator

    register_fields(FieldFamily(("test_large_only",), _needs_ten_vertices))

    class Thrice(Operator):
        name, fields = "test_large_thrice", ("test_large_only",)

        def mix(self, x, meshes):
            return [x, x, meshes.field("test_large_only") * x]

    block = SurfaceBlock(8, "test_large_thrice")  # built: the octahedron cannot carry its field
    meshes = _batch(patches[:1], ("test_large_only",))
    with pytest.raises(ConfigError, match=r"operator 'test_large_thrice': its first half returns parts of \[8, 8, 8\]"):
        block(torch.randn(meshes.num_vertices, 8), None, meshes)


def test_each_block_owns_its_operator_module_and_what_it_learns():
    from sn.nn.operators import OPERATORS, Operator

    class Scaled(Operator):
        """x -> [x, s·x] with a learned s per channel: an operator with parameters of its own."""

        name = "test_scaled"

        def __init__(self, width):
            super().__init__(width)
            self.scale = torch.nn.Parameter(torch.ones(width))

        def mix(self, x, meshes):
            return [x, x * self.scale]

    try:
        first, second = SurfaceBlock(8, "test_scaled"), SurfaceBlock(8, "test_scaled")
        assert first.operator is not second.operator and isinstance(first.operator, Scaled)
        # Registered as the block's own: saved in its state, trained with it, moved with it.
        assert "operator.scale" in first.state_dict()
        assert any(p is first.operator.scale for p in first.parameters())
        assert first.half1.linear.in_features == 2 * 8
        with pytest.raises(TypeError, match="two operators are named 'test_scaled'"):
            type("Again", (Operator,), {"name": "test_scaled"})
    finally:
        del OPERATORS["test_scaled"]
    with pytest.raises(ValueError, match="unknown operator 'test_scaled'"):
        SurfaceBlock(8, "test_scaled")


def test_the_four_models_operators_hold_no_parameters_and_their_state_keeps_its_names():
    # Checkpoints of runs trained before operators were modules load unchanged.
    for name in TABLE_1:
        net = shipped_network(name, 6, 120, depth=3, width=8)
        assert not [key for key in net.state_dict() if ".operator." in key]
        assert all(not list(block.operator.parameters()) for block in net.blocks)


def test_a_model_of_its_own_is_a_pattern_of_operators():
    net = SurfaceNetwork("mine", 6, 120, depth=5, width=8, pattern=["laplace", "laplace", "average"])
    assert [b.operator.name for b in net.blocks] == ["laplace", "laplace", "average", "laplace", "laplace"]
    assert net.receptive_field == 8 and net.required_fields == ("laplacian",)
    assert SurfaceNetwork("mine", 6, 120, depth=3, width=8, pattern=["average"]).receptive_field is None
    with pytest.raises(ValueError, match=r"model.pattern=\['gcn'\]: name operators of \['average'"):
        SurfaceNetwork("mine", 6, 120, pattern=["gcn"])
    with pytest.raises(ValueError, match="has no model.pattern: give its operators"):
        SurfaceNetwork("mine", 6, 120)
