"""Cotangent Laplacian and quaternionic Dirac operator (sn.geometry.differential)."""

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import trimesh

from quaternions import hamilton
from sn.geometry import MeshError, dirac, face_areas, laplacian, load_cgal_mesh, vertex_areas
from sn.geometry.fields.corner_geometry import corner_geometry
from sn.geometry.mesh import grid_mesh


def _arrays(mesh: trimesh.Trimesh) -> tuple[np.ndarray, np.ndarray]:
    return np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int64)


def _height_field_patch(size: int = 14, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Open, bumpy grid patch."""
    return grid_mesh(size, 0.1 * np.random.default_rng(seed).standard_normal((size, size)))


SMALL_MESHES = {
    "icosphere": lambda: _arrays(trimesh.creation.icosphere(subdivisions=2, radius=1.3)),
    "torus": lambda: _arrays(
        trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=24, minor_sections=12)
    ),
    "patch": _height_field_patch,
}


@pytest.fixture(scope="module")
def raw_camel() -> tuple[np.ndarray, np.ndarray]:
    """The CGAL camel as stored (uneven sampling), validated on load."""
    return load_cgal_mesh("camel")


@pytest.fixture(params=sorted(SMALL_MESHES))
def small_mesh(request) -> tuple[np.ndarray, np.ndarray]:
    return SMALL_MESHES[request.param]()


@pytest.fixture(params=sorted(SMALL_MESHES) + ["camel"])
def any_mesh(request) -> tuple[np.ndarray, np.ndarray]:
    return request.getfixturevalue("raw_camel") if request.param == "camel" else SMALL_MESHES[request.param]()


# --- quaternion reference, written independently of the implementation -----------------------


def imaginary(vector: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], vector])


def conjugate(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def left_block(q: np.ndarray) -> np.ndarray:
    """The real 4x4 matrix of x -> q x, as printed in Appendix A."""
    a, b, c, d = q
    return np.array([[a, -b, -c, -d], [b, a, -d, c], [c, d, a, -b], [d, -c, b, a]])


def blocks(dense: np.ndarray) -> np.ndarray:
    """(4p, 4q) real matrix -> (p, q, 4, 4) array of its 4x4 blocks."""
    return dense.reshape(dense.shape[0] // 4, 4, dense.shape[1] // 4, 4).transpose(0, 2, 1, 3)


def reference_dirac(V: np.ndarray, F: np.ndarray) -> dict[tuple[int, int], np.ndarray]:
    """Quaternion entries {(f, j): D_fj} with D_fj = −e_j / (2 area_f), built one face at a time."""
    D = {}
    for f, face in enumerate(F):
        p0, p1, p2 = V[face]
        area = 0.5 * np.linalg.norm(np.cross(p1 - p0, p2 - p0))
        for vertex, edge in zip(face, (p2 - p1, p0 - p2, p1 - p0)):
            D[f, vertex] = -imaginary(edge) / (2.0 * area)
    return D


def test_quaternion_reference_is_consistent():
    i, j, k = np.eye(4)[1], np.eye(4)[2], np.eye(4)[3]
    minus_one = np.array([-1.0, 0.0, 0.0, 0.0])
    for unit in (i, j, k):
        np.testing.assert_array_equal(hamilton(unit, unit), minus_one)
    np.testing.assert_array_equal(hamilton(hamilton(i, j), k), minus_one)
    np.testing.assert_array_equal(hamilton(i, j), k)
    rng = np.random.default_rng(0)
    p, q = rng.standard_normal((2, 4))
    np.testing.assert_allclose(left_block(p) @ q, hamilton(p, q), rtol=0, atol=1e-14)
    np.testing.assert_allclose(left_block(conjugate(p)), left_block(p).T, rtol=0, atol=0)


# --- areas ------------------------------------------------------------------------------------


def test_areas_of_known_triangles():
    V = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    F = np.array([[0, 1, 2], [0, 2, 3]])
    np.testing.assert_allclose(face_areas(V, F), [1.0, 1.5], rtol=1e-15)
    np.testing.assert_allclose(vertex_areas(V, F), [2.5 / 3, 1.0 / 3, 2.5 / 3, 1.5 / 3], rtol=1e-15)


def test_vertex_areas_match_libigl_barycentric_mass(any_mesh):
    V, F = any_mesh
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    np.testing.assert_allclose(vertex_areas(V, F), mass, rtol=1e-12, atol=0)
    assert vertex_areas(V, F).sum() == pytest.approx(face_areas(V, F).sum(), rel=1e-12)


def test_corner_geometry_matches_independent_references(any_mesh):
    V, F = any_mesh
    edges, normals, areas, masses, incidence = corner_geometry(V, F)
    assert edges.shape == (len(F), 9) and normals.shape == (len(F), 3) and areas.shape == (len(F), 1)
    np.testing.assert_allclose(normals, trimesh.Trimesh(V, F, process=False).face_normals, atol=1e-10)
    np.testing.assert_allclose(areas[:, 0], igl.doublearea(V, F) / 2, rtol=1e-12)
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    np.testing.assert_allclose(masses[:, 0], mass, rtol=1e-12)
    # Each corner's opposite edge gives D's entry there: D_fj = −e_j / (2 A_f).
    reference = reference_dirac(V, F)
    for f in (0, len(F) // 2, len(F) - 1):
        for j, vertex in enumerate(F[f]):
            np.testing.assert_allclose(
                -edges[f, 3 * j : 3 * j + 3] / (2 * areas[f]), reference[f, vertex][1:], rtol=1e-12
            )
    expected = sp.csr_matrix((np.ones(3 * len(F)), (F.ravel(), np.arange(3 * len(F)))), shape=(len(V), 3 * len(F)))
    assert (incidence != expected).nnz == 0


# --- Laplacian --------------------------------------------------------------------------------


def test_laplacian_matches_libigl(any_mesh):
    V, F = any_mesh
    L = laplacian(V, F)
    assert isinstance(L, sp.csr_matrix) and L.dtype == np.float64 and L.shape == (len(V), len(V))
    mass = igl.massmatrix(V, F, igl.MASSMATRIX_TYPE_BARYCENTRIC).diagonal()
    expected = -sp.diags(1.0 / mass) @ igl.cotmatrix(V, F)
    assert abs(L - expected).max() <= 1e-9 * abs(expected).max()


def test_laplacian_annihilates_constants(any_mesh):
    V, F = any_mesh
    L = laplacian(V, F)
    assert np.abs(L @ np.ones(len(V))).max() <= 1e-12 * abs(L).max()


def test_mass_weighted_laplacian_is_symmetric_psd_with_constant_kernel(small_mesh):
    V, F = small_mesh
    stiffness = (sp.diags(vertex_areas(V, F)) @ laplacian(V, F)).toarray()  # U − W
    np.testing.assert_allclose(stiffness, stiffness.T, rtol=0, atol=1e-12 * np.abs(stiffness).max())
    eigenvalues = np.linalg.eigvalsh(stiffness)
    assert eigenvalues[0] >= -1e-10
    assert eigenvalues[1] > 1e-6  # connected mesh: only the constants are in the kernel


@pytest.mark.parametrize("radius", [0.5, 3.0])
def test_laplacian_of_sphere_coordinates_is_twice_mean_curvature_normal(radius):
    V, F = _arrays(trimesh.creation.icosphere(subdivisions=4, radius=radius))
    LV = laplacian(V, F) @ V
    relative_norm = np.linalg.norm(LV, axis=1) * radius / 2.0  # |ΔV| = 2H = 2/r
    outward = np.einsum("ij,ij->i", LV, V) / (np.linalg.norm(LV, axis=1) * np.linalg.norm(V, axis=1))
    assert np.abs(relative_norm - 1.0).mean() < 0.005
    assert outward.min() > 0.9999  # Δ is positive: ΔV points along the outward normal
    # Barycentric mass is only pointwise accurate at regular vertices; the 12 valence-5 vertices
    # of the icosahedron keep a ~14.5 % error under refinement (libigl gives the same numbers).
    regular = np.bincount(F.ravel()) == 6
    assert np.abs(relative_norm[regular] - 1.0).max() < 0.01
    assert np.abs(relative_norm[~regular] - 1.0).max() < 0.16


# --- Dirac ------------------------------------------------------------------------------------


def test_dirac_shapes_types_and_canonical_csr(any_mesh):
    V, F = any_mesh
    D, D_adj = dirac(V, F)
    assert isinstance(D, sp.csr_matrix) and isinstance(D_adj, sp.csr_matrix)
    assert D.dtype == np.float64 and D_adj.dtype == np.float64
    assert D.shape == (4 * len(F), 4 * len(V)) and D_adj.shape == (4 * len(V), 4 * len(F))
    assert D.nnz == 36 * len(F) and D_adj.nnz == 36 * len(F)  # 12 imaginary entries per (face, corner)
    for operator in (D, D_adj):
        resorted = operator.copy()
        resorted.has_sorted_indices = False
        resorted.sum_duplicates()
        np.testing.assert_array_equal(resorted.indices, operator.indices)  # sorted and no duplicates


def test_real_part_of_dirac_squared_is_laplacian(any_mesh):
    V, F = any_mesh
    D, D_adj = dirac(V, F)
    L = laplacian(V, F)
    real_part = (D_adj @ D)[0::4, 0::4]
    assert abs(real_part - L).max() <= 1e-9 * abs(L).max()


def test_dirac_adjoint_is_mass_weighted_transpose(any_mesh):
    V, F = any_mesh
    D, D_adj = dirac(V, F)
    expected = sp.diags(np.repeat(1.0 / vertex_areas(V, F), 4)) @ D.T @ sp.diags(np.repeat(face_areas(V, F), 4))
    assert abs(D_adj - expected).max() <= 1e-12 * abs(expected).max()


def test_dirac_annihilates_constant_quaternions(any_mesh):
    V, F = any_mesh
    D, _ = dirac(V, F)
    constant = np.tile([0.3, -1.2, 0.7, 2.0], len(V))
    assert np.abs(D @ constant).max() <= 1e-12 * abs(D).max()


def test_dirac_blocks_are_left_multiplications(small_mesh):
    V, F = small_mesh
    D, D_adj = dirac(V, F)
    for operator in (D, D_adj):
        block = blocks(operator.toarray())
        quaternion = block[..., :, 0]  # a left-multiplication block's first column is q itself
        a, b, c, d = np.moveaxis(quaternion, -1, 0)
        expected = np.stack(
            [
                np.stack([a, -b, -c, -d], -1),
                np.stack([b, a, -d, c], -1),
                np.stack([c, d, a, -b], -1),
                np.stack([d, -c, b, a], -1),
            ],
            -2,
        )
        np.testing.assert_array_equal(block, expected)
    # Only the three vertices of each face carry a (purely imaginary) entry.
    support = np.abs(blocks(D.toarray())).sum(axis=(2, 3)) > 0
    incidence = np.zeros((len(F), len(V)), dtype=bool)
    incidence[np.arange(len(F))[:, None], F] = True
    np.testing.assert_array_equal(support, incidence)
    assert np.all(blocks(D.toarray())[..., 0, 0] == 0)


@pytest.mark.parametrize(
    "mesh",
    [
        lambda: _arrays(trimesh.creation.icosphere(subdivisions=1, radius=0.7)),
        lambda: _arrays(trimesh.creation.torus(major_radius=1.0, minor_radius=0.4, major_sections=8, minor_sections=6)),
        lambda: _height_field_patch(size=6, seed=3),
    ],
    ids=["icosphere", "torus", "patch"],
)
def test_dirac_matches_per_face_quaternion_reference(mesh):
    V, F = mesh()
    D, D_adj = dirac(V, F)
    reference = reference_dirac(V, F)
    expected = np.zeros((len(F), len(V), 4, 4))
    for (f, j), q in reference.items():
        expected[f, j] = left_block(q)
    scale = max(np.abs(q).max() for q in reference.values())
    np.testing.assert_allclose(blocks(D.toarray()), expected, rtol=0, atol=1e-12 * scale)

    # Applying D is quaternion multiplication from the left, face by face.
    signal = np.random.default_rng(1).standard_normal((len(V), 4))
    applied = np.array([sum(hamilton(reference[f, j], signal[j]) for j in face) for f, face in enumerate(F)])
    np.testing.assert_allclose((D @ signal.ravel()).reshape(-1, 4), applied, rtol=0, atol=1e-10 * np.abs(applied).max())

    # Full quaternion D* D: (1/m_i) sum_f conj(e_i) e_j / (4 area_f), where for imaginary e_i, e_j the
    # Hamilton product is e_i e_j = −e_i·e_j + e_i × e_j, so the imaginary part pins the orientation.
    areas, masses = face_areas(V, F), vertex_areas(V, F)
    expected_square = np.zeros((len(V), len(V), 4))
    products, identities = [], []
    for f, face in enumerate(F):
        p = V[face]
        edges = {face[0]: p[2] - p[1], face[1]: p[0] - p[2], face[2]: p[1] - p[0]}
        for i in face:
            for j in face:
                product = hamilton(imaginary(edges[i]), imaginary(edges[j]))
                products.append(product)
                identities.append(np.concatenate([[-edges[i] @ edges[j]], np.cross(edges[i], edges[j])]))
                expected_square[i, j] -= product / (4.0 * areas[f] * masses[i])  # conj(e_i) = −e_i
    np.testing.assert_allclose(products, identities, rtol=0, atol=1e-14)
    square = blocks((D_adj @ D).toarray())[..., :, 0]
    np.testing.assert_allclose(square, expected_square, rtol=0, atol=1e-10 * np.abs(expected_square).max())


def test_dirac_scales_inversely_with_size_and_ignores_translation(small_mesh):
    V, F = small_mesh
    D, _ = dirac(V, F)
    moved, _ = dirac(2.5 * V + np.array([1.0, -2.0, 0.5]), F)
    assert abs(moved - D / 2.5).max() <= 1e-12 * abs(D).max()


# --- degenerate input -------------------------------------------------------------------------


@pytest.mark.parametrize("operator", [laplacian, dirac])
def test_zero_area_face_raises(operator):
    # Vertex 3 sits on the edge (0, 1), so face (0, 3, 1) is a flat sliver of zero area.
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.5, 0.0, 0.0]])
    F = np.array([[0, 1, 2], [0, 3, 1]])
    with pytest.raises(MeshError, match="zero area"):
        operator(V, F)


@pytest.mark.parametrize("operator", [laplacian, dirac])
def test_unreferenced_vertex_raises(operator):
    V = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [5.0, 5.0, 5.0]])
    F = np.array([[0, 1, 2]])
    with pytest.raises(MeshError, match="not referenced"):
        operator(V, F)
