"""Laplace-Beltrami eigenpairs and the heat kernel signature (Sun, Ovsjanikov & Guibas 2009) of a
triangle mesh (numpy/scipy only): an intrinsic per-vertex descriptor, unchanged by rigid motions and
nearly so by near-isometric deformations, for inputs or baselines of correspondence."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from sn.errors import ConfigError
from sn.geometry.mesh import MeshError
from sn.geometry.differential import laplacian, vertex_areas

# A fixed Lanczos start vector: ARPACK's own is random, which would let near-degenerate eigenvectors (and
# so the signature, slightly) differ between runs of one mesh.
_START_SEED = 0
# The shift of shift-invert as a fraction of 1 / area, the scale of the first non-zero eigenvalue (a unit
# sphere's is 2 = 8π / area): just below the zero eigenvalue, so that S − σM is positive definite and
# factorises, and far below every other one, which ARPACK then finds first.
_SHIFT = 1e-6


@dataclass(frozen=True)
class HKSParams:
    """The heat kernel signature from the first `eigenpairs` eigenpairs of the cotangent Laplacian,
    at `times` log-spaced diffusion times. The range is SOG09's: from the time at which the weight
    exp(−λ_k t) of the last eigenpair kept has fallen to `decay`, to the time at which that of the
    first non-zero one has (decay 1e-4 gives t = 4 ln 10 / λ_k to 4 ln 10 / λ_1). Shorter times
    would need the eigenpairs left out; at longer ones every vertex has the same signature."""

    eigenpairs: int = 64
    times: int = 16
    decay: float = 1e-4

    def __post_init__(self):
        if self.eigenpairs < 2:
            raise ConfigError(
                f"task.hks.eigenpairs must be at least 2 (the constant one and λ_1), got {self.eigenpairs}"
            )
        if self.times < 1:
            raise ConfigError(f"task.hks.times must be positive, got {self.times}")
        if not 0 < self.decay < 1:
            raise ConfigError(f"task.hks.decay must be in (0, 1), got {self.decay}")


def laplace_eigenpairs(V: np.ndarray, F: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """The k smallest eigenpairs of the paper's Δ = M⁻¹(U − W), as the generalised problem
    (U − W) φ = λ M φ with M the barycentric (lumped) vertex areas: eigenvalues (k,) ascending from
    ≈ 0 and eigenvectors (n, k), M-orthonormal (Φᵀ M Φ = I), both float64."""
    n = len(V)
    if not 1 <= k < n - 1:
        raise MeshError(
            f"mesh of {n} vertices: {k} Laplace eigenpairs asked for, but only 1 to {n - 2} can be "
            f"computed; lower task.hks.eigenpairs or use a finer mesh"
        )
    masses = vertex_areas(V, F)
    M = sp.diags(masses, format="csc")
    # Δ's rows carry M⁻¹; M Δ is the symmetric stiffness U − W up to rounding, which symmetrising removes.
    S = M @ laplacian(V, F)
    S = (0.5 * (S + S.T)).tocsc()
    v0 = np.random.default_rng(_START_SEED).standard_normal(n)
    try:
        eigenvalues, eigenvectors = spla.eigsh(S, k=k, M=M, sigma=-_SHIFT / masses.sum(), which="LM", v0=v0)
    except (spla.ArpackNoConvergence, spla.ArpackError) as err:
        raise MeshError(
            f"mesh of {n} vertices: the Laplace eigensolver (ARPACK) failed for {k} eigenpairs "
            f"({err}); lower task.hks.eigenpairs, or clean the mesh (remove slivers and "
            f"near-duplicate vertices, e.g. by remeshing)"
        ) from err
    if not (np.isfinite(eigenvalues).all() and np.isfinite(eigenvectors).all()):
        raise MeshError(
            f"mesh of {n} vertices: the Laplace eigensolver gave non-finite eigenpairs; clean the "
            f"mesh (remove slivers and near-duplicate vertices, e.g. by remeshing)"
        )
    order = np.argsort(eigenvalues)
    return eigenvalues[order], eigenvectors[:, order]


def diffusion_times(eigenvalues: np.ndarray, params: HKSParams) -> np.ndarray:
    """The `params.times` log-spaced diffusion times (ascending) for these eigenvalues (see HKSParams)."""
    nonzero = eigenvalues[eigenvalues > 1e-8 * eigenvalues[-1]]
    if len(nonzero) == 0:
        raise MeshError(
            f"all {len(eigenvalues)} Laplace eigenvalues are zero (a mesh of as many connected "
            f"components or more); keep its largest component or raise task.hks.eigenpairs"
        )
    span = -np.log(params.decay)
    return np.geomspace(span / eigenvalues[-1], span / nonzero[0], params.times)


def heat_kernel_signature(V: np.ndarray, F: np.ndarray, params: HKSParams = HKSParams()) -> np.ndarray:
    """The scaled heat kernel signature (n, params.times) float64: column t holds
    HKS(x, t) = Σ_i exp(−λ_i t) φ_i(x)², the constant eigenpair included as in SOG09 (it is part of
    the heat kernel), divided by its area-weighted mean over the mesh.

    With M-orthonormal φ_i that mean is Σ_i exp(−λ_i t) / area, so every column averages 1 whatever
    the mesh's size. Both the sum and the mean converge under refinement (neither depends on the
    vertex count at first order), and since the times scale with 1 / λ, the result is unchanged by
    a uniform scaling of the shape, as well as by rigid motions."""
    eigenvalues, eigenvectors = laplace_eigenpairs(V, F, params.eigenpairs)
    weights = np.exp(-np.outer(diffusion_times(eigenvalues, params), eigenvalues))  # (times, k)
    signature = np.square(eigenvectors) @ weights.T
    signature *= vertex_areas(V, F).sum() / weights.sum(axis=1)
    return signature
