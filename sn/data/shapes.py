"""Generated shape families, stored once per shape: subjects of CGAL meshes (each source under its
own smooth non-isometric deformation) in ARAP poses, each pose remeshed on its own, or given
registrations (MPI-FAUST). The correspondence and classification data read them.

A shape knows where each of its vertices lies on its posed subject mesh (face, barycentric).
Every subject and pose of a family keeps the family source's connectivity, so a location on one
names the same material point on any other: that is the ground truth between shapes, within and
across subjects.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from functools import cached_property
from importlib.metadata import version
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from sn.data.cache import content_key, write_store
from sn.data.field_store import FixedMeshes, FixedMeshList, StoredFields
from sn.geometry.fields import mesh_fields
from sn.data.generation import GenerationPool, sample_seeds, shared
from sn.data.ragged import Ragged
from sn.geometry.correspondence import (
    HEAT_TIME_COEFFICIENT,
    PoseParams,
    arap_pose,
    edge_distortion,
    geodesic_distances,
    located_points,
    nearest_labels,
    random_rotation,
    remesh,
    rotate_about_centroid,
    surface_locations,
    vertex_locations,
)
from sn.geometry.mesh import MeshError, face_areas, mean_edge_length
from sn.geometry.perturb import Perturbation, Resampling
from sn.geometry.spectral import HKSParams, heat_kernel_signature
from sn.geometry.subjects import SubjectParams, area_distortion, flipped_faces, self_intersecting_faces, subject_shape

# Bump when the stored shapes or geodesics change meaning (part of every store's key).
FORMAT_VERSION = 3  # 3: remeshed shapes have no sliver (geometry.correspondence.remesh)
# Part of the heat kernel signatures' key: bump when sn.geometry.spectral changes their values.
HKS_VERSION = 1


@dataclass(frozen=True)
class ShapeParams:
    vertices: int
    remesh: bool
    pose: PoseParams
    subject: SubjectParams


# A subject or pose with a flipped or self-intersecting face is drawn again, up to this many times
# (how often it happens: docs/results/correspondence.md).
SOUND_DRAWS = 100


def soundness(before: np.ndarray, after: np.ndarray, F: np.ndarray) -> dict[str, float]:
    """How far one embedding of a mesh is from another, and whether it stayed a sound surface:
    edge-length and area distortion, flipped faces, self-intersecting faces."""
    return {
        "edge": edge_distortion(before, after, F),
        "area": area_distortion(before, after, F),
        "flipped": int(flipped_faces(before, after, F).sum()),
        "intersecting": int(self_intersecting_faces(after, F).sum()),
    }


def sound_draw(draw, before: np.ndarray, F: np.ndarray, what: str, fix: str) -> tuple[np.ndarray, dict]:
    """The first of up to SOUND_DRAWS results of `draw()` with no flipped or self-intersecting
    face, and its soundness with the number of draws it took."""
    for attempt in range(1, SOUND_DRAWS + 1):
        after = draw()
        checks = soundness(before, after, F)
        if checks["flipped"] == 0 and checks["intersecting"] == 0:
            return after, {**checks, "draws": attempt}
    raise MeshError(f"{what}: {SOUND_DRAWS} draws in a row had flipped or self-intersecting faces; {fix}")


def _build_shape(task):
    """One shape: a sound pose of its subject (drawn from `seed`, or given: a registration),
    remeshed on its own or not, with its vertices' locations on the posed subject, and the pose's
    distortion and soundness."""
    subject, seed, posed, params = task
    S, F = shared()[subject]
    if posed is None:
        rng = np.random.default_rng(seed)
        U, checks = sound_draw(
            lambda: arap_pose(S, F, rng, params.pose), S, F, f"poses of subject {subject}", "lower data.pose.max_angle"
        )
    else:
        U, checks = posed, {**soundness(S, posed, F), "draws": 1}
    if params.remesh:
        R, RF = remesh(U, F, params.vertices, name=f"shape of subject {subject}, seed {seed}")
        faces, bary, _ = surface_locations(R, U, F)
    else:
        R, RF = U, F
        faces, bary = vertex_locations(F, len(U))
    return U, R, RF, faces, bary, checks


def _geodesics(task):
    R, RF = task
    return geodesic_distances(R, RF).astype(np.float16)


def _hks(task):
    shape, (R, RF), params = task
    try:
        return heat_kernel_signature(R, RF, params).astype(np.float32)
    except MeshError as err:
        raise MeshError(f"heat kernel signature of shape {shape}: {err}") from None


class ShapeFiles:
    """Where a set of stored shapes keeps what is derived from them (the test shapes' geodesics,
    the heat kernel signatures), under its content `key` in `directory`, and how it makes them."""

    directory: Path
    key: str

    def geodesics_path(self, shapes: Sequence[int]) -> Path:
        key = content_key(self.key, list(map(int, shapes)), HEAT_TIME_COEFFICIENT, version("potpourri3d"))
        return self.directory / f"geodesics-{key}"

    def generate_geodesics(self, store: "StoredShapes", shapes: Sequence[int], workers: int | None = None) -> None:
        """All-pairs geodesic distances (float16) of `shapes`, one after the other, in one store."""
        with GenerationPool(workers) as pool:
            matrices = pool.map(
                _geodesics, [store.mesh(s) for s in shapes], desc="geodesics of test shapes", unit="shape"
            )
        arrays = {
            **Ragged.pack([m.reshape(-1) for m in matrices]).store_arrays("distances", "offsets"),
            "diameters": np.array([float(m.max()) for m in matrices]),
            "shapes": np.array(shapes, dtype=np.int64),
        }
        write_store(self.geodesics_path(shapes), arrays, {"format_version": FORMAT_VERSION, "shapes": list(shapes)})

    def hks_path(self, params: HKSParams) -> Path:
        key = content_key(self.key, asdict(params), HKS_VERSION, version("scipy"))
        return self.directory / f"hks-{key}"

    def generate_hks(self, store: "StoredShapes", params: HKSParams, workers: int | None = None) -> None:
        """The heat kernel signature of every shape (float32), in one store."""
        with GenerationPool(workers) as pool:
            signatures = pool.map(
                _hks,
                [(k, store.mesh(k), params) for k in range(len(store))],
                desc="heat kernel signatures",
                unit="shape",
            )
        write_store(
            self.hks_path(params),
            {"hks": np.concatenate(signatures)},
            {"format_version": FORMAT_VERSION, "hks": asdict(params)},
        )


@dataclass(frozen=True)
class ShapeSet(ShapeFiles):
    """Every shape of the dataset, and where it is stored: family f's source (V, F) deformed into
    subjects (drawn from `subject_seeds`, one per subject; the source itself for registrations),
    posed with `shape_seeds` (or given registrations), at `params`."""

    directory: Path
    family_names: tuple[str, ...]
    families: tuple[tuple[np.ndarray, np.ndarray], ...]
    subject_family: tuple[int, ...]
    subject_seeds: tuple[int, ...] | None
    shape_subject: tuple[int, ...]
    shape_seeds: tuple[int, ...]
    registrations: tuple[np.ndarray, ...] | None
    params: ShapeParams

    @property
    def shape_family(self) -> tuple[int, ...]:
        return tuple(self.subject_family[s] for s in self.shape_subject)

    def meta(self) -> dict:
        return {
            "format_version": FORMAT_VERSION,
            "families": list(self.family_names),
            "subject_family": list(self.subject_family),
            "subject_seeds": self.subject_seeds,
            "shape_subject": list(self.shape_subject),
            "shape_seeds": list(self.shape_seeds),
            "registrations": self.registrations is not None,
            "shape": asdict(self.params),
        }

    def subject_meshes(self) -> tuple[list[tuple[np.ndarray, np.ndarray]], list[dict]]:
        """Each subject's (V, F): its family's source under its own sound deformation (the source
        itself where the shapes are given registrations); and each one's distortion and soundness."""
        if self.subject_seeds is None:
            V, F = self.families[0]
            check = {**soundness(V, V, F), "draws": 1}
            return [(V, F)] * len(self.subject_family), [check] * len(self.subject_family)
        subjects, checks = [], []
        for k, family in enumerate(self.subject_family):
            V, F = self.families[family]
            rng = np.random.default_rng(self.subject_seeds[k])
            S, check = sound_draw(
                lambda: subject_shape(V, F, rng, self.params.subject),
                V,
                F,
                f"subjects of {self.family_names[family]}",
                "lower data.subject.bulge_amplitude",
            )
            subjects.append((S, F))
            checks.append(check)
        return subjects, checks

    @cached_property
    def key(self) -> str:
        arrays = [a for pair in self.families for a in pair] + list(self.registrations or ())
        return content_key(self.meta(), *arrays)

    @property
    def path(self) -> Path:
        return self.directory / f"shapes-{self.key}"

    def generate(self, workers: int | None = None) -> None:
        """Deform the subjects, then pose, remesh and locate every shape in a process pool; publish
        them atomically, with each subject's and each pose's distortion and soundness."""
        subjects, subject_checks = self.subject_meshes()
        posed = self.registrations or (None,) * len(self.shape_subject)
        tasks = [(k, s, p, self.params) for k, s, p in zip(self.shape_subject, self.shape_seeds, posed)]
        with GenerationPool(workers, shared=subjects) as pool:
            shapes = pool.map(_build_shape, tasks, desc="posing and remeshing shapes", unit="shape")
        U, R, RF, faces, bary, pose_checks = zip(*shapes)

        def column(checks, key):
            return np.array([c[key] for c in checks], dtype=np.float64)

        # The vertices' locations share the vertices' offsets.
        arrays = {
            **Ragged.pack(R, np.float32).store_arrays("vertices", "vertex_offsets"),
            **Ragged.pack(RF, np.int32).store_arrays("faces", "face_offsets"),
            **Ragged.pack(U, np.float32).store_arrays("posed", "posed_offsets"),
            "location_face": np.concatenate(faces).astype(np.int32),
            "location_bary": np.concatenate(bary).astype(np.float32),
            "family": np.array(self.shape_family, dtype=np.int64),
            "subject": np.array(self.shape_subject, dtype=np.int64),
            **Ragged.pack([F for _, F in self.families], np.int32).store_arrays("family_faces", "family_face_offsets"),
        }
        for key in ("edge", "area", "flipped", "intersecting", "draws"):
            arrays[f"pose_{key}"] = column(pose_checks, key)
            arrays[f"subject_{key}"] = column(subject_checks, key)
        write_store(self.path, arrays, self.meta())


def generated_shape_set(
    directory: Path, sources, subjects: int, poses: int, seed: int, params: ShapeParams
) -> ShapeSet:
    """`subjects` subjects of each prepared source [(name, V, F)], each in `poses` poses: subject s
    of family f is shape set subject f · subjects + s, and its poses follow one another."""
    families = tuple((V, F) for _, V, F in sources)
    subject_family = tuple(f for f in range(len(families)) for _ in range(subjects))
    shape_subject = tuple(s for s in range(len(subject_family)) for _ in range(poses))
    subject_seeds = tuple(int(s) for s in sample_seeds(seed, "subjects", len(subject_family)))
    seeds = tuple(int(s) for s in sample_seeds(seed, "correspondence", len(shape_subject)))
    return ShapeSet(
        directory,
        tuple(name for name, _, _ in sources),
        families,
        subject_family,
        subject_seeds,
        shape_subject,
        seeds,
        None,
        params,
    )


class StoredShapes:
    """Read access to published shapes (memory-mapped arrays): their meshes, families and subjects,
    the test shapes' geodesics and the heat kernel signatures. Subclasses say where the ground
    truth between two shapes comes from (`labels`, `source_points`)."""

    def __init__(
        self,
        arrays: dict[str, np.ndarray],
        geodesics: dict[str, np.ndarray] | None = None,
        hks: np.ndarray | None = None,
        key: str | None = None,
    ):
        self.arrays, self.key = arrays, key  # key: the shape set's, naming the stored shapes
        self.vertices, self.faces = (
            Ragged.of(arrays, "vertices", "vertex_offsets"),
            Ragged.of(arrays, "faces", "face_offsets"),
        )
        self.geodesics = None if geodesics is None else Ragged.of(geodesics, "distances", "offsets")
        self.diameters = None if geodesics is None else geodesics["diameters"]
        self._hks = None if hks is None else Ragged(hks, arrays["vertex_offsets"])
        self._geodesic_index = {} if geodesics is None else {int(s): k for k, s in enumerate(geodesics["shapes"])}
        self._sqrt_areas: dict[int, float] = {}

    def __len__(self) -> int:
        return len(self.arrays["family"])

    def vertex_counts(self) -> np.ndarray:
        return self.vertices.lengths()

    def mesh(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape k's (V float64, F int64)."""
        return self.vertices[k].astype(np.float64), self.faces[k].astype(np.int64)

    def family(self, k: int) -> int:
        return int(self.arrays["family"][k])

    def subject(self, k: int) -> int:
        return int(self.arrays["subject"][k])

    def hks(self, k: int) -> np.ndarray:
        """Shape k's heat kernel signature (n, times), if computed."""
        if self._hks is None:
            raise KeyError("no heat kernel signatures were computed: the task must request them")
        return self._hks[k]

    def geodesic_matrix(self, k: int) -> tuple[np.ndarray, float]:
        """Shape k's all-pairs geodesic distances (memory-mapped float16) and its diameter."""
        if k not in self._geodesic_index:
            raise KeyError(f"shape {k} has no stored geodesics (only test shapes do)")
        g, n = self._geodesic_index[k], int(self.vertices.lengths()[k])
        return self.geodesics[g].reshape(n, n), float(self.diameters[g])

    def sqrt_area(self, k: int) -> float:
        """The square root of shape k's total surface area (the remeshed benchmarks' error unit)."""
        if k not in self._sqrt_areas:
            self._sqrt_areas[k] = float(np.sqrt(face_areas(*self.mesh(k)).sum()))
        return self._sqrt_areas[k]

    def matches(self, source: int, target: int, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pairs (source vertex, target vertex) that the metric runs over: each labelled source
        vertex and its label, once."""
        labelled = np.flatnonzero(labels >= 0)
        return labelled, labels[labelled]


class ShapeStore(StoredShapes):
    """A published ShapeSet: the ground truth between two shapes of a family is where their
    vertices lie on the family's shared connectivity."""

    def __init__(self, arrays: dict[str, np.ndarray], *stores, **named):
        super().__init__(arrays, *stores, **named)
        self.posed_vertices = Ragged.of(arrays, "posed", "posed_offsets")
        self.family_faces = Ragged.of(arrays, "family_faces", "family_face_offsets")
        self.location_face = Ragged.of(arrays, "location_face", "vertex_offsets")
        self.location_bary = Ragged.of(arrays, "location_bary", "vertex_offsets")

    def posed(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape k's posed subject before remeshing, (V float64, F int64) in its family's connectivity."""
        return self.posed_vertices[k].astype(np.float64), self.family_faces[self.family(k)].astype(np.int64)

    def source_points(self, k: int, on: int) -> np.ndarray:
        """The points of shape `on`'s posed source at shape k's vertex locations."""
        U, F = self.posed(on)
        return located_points(self.location_face[k].astype(np.int64), self.location_bary[k].astype(np.float64), U, F)

    def labels(
        self, source: int, target: int, tolerance: float, target_mesh: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        """For each vertex of `source`, its corresponding vertex of `target` (-1: none within
        `tolerance` target mean edge lengths); `target_mesh` is self.mesh(target) if already read."""
        if self.family(source) != self.family(target):
            raise ValueError(f"shapes {source} and {target} are of different families: no ground truth")
        V, F = self.mesh(target) if target_mesh is None else target_mesh
        return nearest_labels(self.source_points(source, target), V, tolerance * mean_edge_length(V, F))[0]


class PerturbedShapes:
    """A ShapeStore with some of its shapes perturbed (sn.geometry.perturb), read as the store is.

    A perturbed shape's vertices lie at planned locations on its stored mesh, so its correspondence
    locations, and so its labels, follow by location; labels are found on the located positions
    before noise and motion, as data.test_rotation's are. With `geodesics`, a perturbation that
    makes new vertices (remeshing, decimation) gets the heat geodesics of the located mesh, on the
    stored surface; others keep the stored ones (noise of a fraction of an edge leaves them as they
    were). Its heat kernel signature is recomputed when the perturbation changes the geometry."""

    def __init__(
        self,
        store: ShapeStore,
        shapes: Sequence[int],
        perturbation: Perturbation,
        seeds: np.ndarray,
        up_axis: str,
        hks_params: HKSParams | None = None,
        geodesics: bool = False,
        workers: int | None = None,
    ):
        self.base, self.perturbation = store, perturbation
        self.arrays, self.diameters = store.arrays, store.diameters
        # The up axis picks a vertical turn's axis, which record() does not hold.
        self.key = content_key(store.key, perturbation.record(), up_axis, [int(k) for k in shapes])
        self.plans: dict[int, Resampling] = {}
        self.old_faces: dict[int, np.ndarray] = {}  # each perturbed shape's stored faces, read once
        self._hks: dict[int, np.ndarray] = {}
        for k in map(int, shapes):
            V, F = store.mesh(k)
            self.plans[k], self.old_faces[k] = perturbation.plan(V, F, np.random.default_rng(seeds[k]), up_axis), F
            if hks_params is not None and perturbation.changes_geometry:
                self._hks[k] = heat_kernel_signature(*self.mesh(k), hks_params).astype(np.float32)
        # New vertices have no rows in the clean shape's geodesics (two new vertices nearest one old
        # vertex would lie 0 apart): they get their own, on the clean surface (before noise and motion).
        self._geodesics: dict[int, np.ndarray] = {}
        if geodesics and perturbation.changes_connectivity and self.plans:
            with GenerationPool(workers) as pool:
                matrices = pool.map(
                    _geodesics,
                    [self.located_mesh(k) for k in self.plans],
                    desc="geodesics of perturbed test shapes",
                    unit="shape",
                )
            self._geodesics = dict(zip(self.plans, matrices))

    def __len__(self) -> int:
        return len(self.base)

    def vertex_counts(self) -> np.ndarray:
        counts = self.base.vertex_counts().copy()
        for k, plan in self.plans.items():
            counts[k] = plan.vertices
        return counts

    def family(self, k: int) -> int:
        return self.base.family(k)

    def subject(self, k: int) -> int:
        return self.base.subject(k)

    def posed(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        return self.base.posed(k)

    def mesh(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        if k not in self.plans:
            return self.base.mesh(k)
        V, F = self.base.mesh(k)
        return self.plans[k].positions(V, F), self.plans[k].faces

    def located_mesh(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape k's new vertices where they lie on its stored surface: before noise and motion."""
        if k not in self.plans:
            return self.base.mesh(k)
        V, F = self.base.mesh(k)
        return self.plans[k].located(V, F), self.plans[k].faces

    def hks(self, k: int) -> np.ndarray:
        if k in self._hks:
            return self._hks[k]
        signature = self.base.hks(k)
        return signature if k not in self.plans else self.plans[k].located(signature, self.old_faces[k])

    def source_points(self, k: int, on: int) -> np.ndarray:
        points = self.base.source_points(k, on)
        return points if k not in self.plans else self.plans[k].located(points, self.old_faces[k])

    def labels(
        self, source: int, target: int, tolerance: float, target_mesh: tuple[np.ndarray, np.ndarray] | None = None
    ) -> np.ndarray:
        if not self.perturbation.changes_connectivity:
            return self.base.labels(source, target, tolerance)  # the stored vertices, moved
        if self.family(source) != self.family(target):
            raise ValueError(f"shapes {source} and {target} are of different families: no ground truth")
        V, F = self.located_mesh(target)
        return nearest_labels(self.source_points(source, target), V, tolerance * mean_edge_length(V, F))[0]

    def geodesic_matrix(self, k: int) -> tuple[np.ndarray, float]:
        # The clean diameter: errors stay relative to the same shape's size as on the clean test.
        distances, diameter = self.base.geodesic_matrix(k)
        return self._geodesics.get(k, distances), diameter

    def sqrt_area(self, k: int) -> float:
        return self.base.sqrt_area(k)  # the clean shape's, as the diameter

    def matches(self, source: int, target: int, labels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if not self.perturbation.changes_connectivity:
            return self.base.matches(source, target, labels)
        return StoredShapes.matches(self, source, target, labels)


def shape_sample(V: np.ndarray, F: np.ndarray, fields: dict[str, sp.csr_matrix], hks: np.ndarray | None = None) -> dict:
    """One shape as collate_pairs and collate_shapes take it: positions, faces and the fields of
    these positions."""
    sample = {"positions": V.astype(np.float32), "faces": F, "fields": fields}
    if hks is not None:
        sample["hks"] = np.asarray(hks, dtype=np.float32)
    return sample


def drawn_rotation(rotation: str, up_axis: str) -> np.ndarray:
    """A new random rotation of kind `rotation` (none, vertical, so3) for a training draw, from
    torch's generator: seeded by the run's seed, and per DataLoader worker by Lightning."""
    return random_rotation(np.random.default_rng(int(torch.randint(2**62, ()))), rotation, up_axis)


class TurnedShapes(FixedMeshes):
    """Stored shapes, each turned about its centroid: by `fixed_rotations[shape]` when given (a
    test set's fixed motions), else by a new `rotation` draw (none, vertical, so3) every time it is
    read. Unless every draw turns them anew, the shapes are fixed meshes, and their fields are
    read from a store (the Dirac field follows a rotation, so turned draws compute theirs)."""

    def __init__(
        self,
        store: ShapeStore,
        fields: Sequence[str],
        rotation: str,
        up_axis: str,
        fixed_rotations: dict[int, np.ndarray] | None,
    ):
        self.store, self.fields = store, tuple(fields)
        self.rotation, self.up_axis, self.fixed_rotations = rotation, up_axis, fixed_rotations
        self._stored: tuple[dict[int, int], StoredFields] | None = None

    def positions(self, k: int, V: np.ndarray | None = None) -> np.ndarray:
        """Shape k's vertex positions (`V` if already read), turned as this set turns them."""
        V = self.store.mesh(k)[0] if V is None else V
        if self.fixed_rotations is not None:
            return rotate_about_centroid(V, self.fixed_rotations[k])
        if self.rotation == "none":
            return V
        return rotate_about_centroid(V, drawn_rotation(self.rotation, self.up_axis))

    def turned_shape(self, k: int, mesh: tuple[np.ndarray, np.ndarray] | None = None, hks: bool = False) -> dict:
        """Shape k (`mesh` if already read) as shape_sample gives it, turned and with its fields."""
        V, F = self.store.mesh(k) if mesh is None else mesh
        V = self.positions(k, V)
        if self._stored is None:
            fields = mesh_fields(V, F, self.fields)
        else:
            rows, stored = self._stored
            fields = stored[rows[k]]
        return shape_sample(V, F, fields, self.store.hks(k) if hks else None)

    def _fixed_shapes(self) -> list[int]:
        # Unturned, every stored shape: the splits share one store. Turned once, this set's own.
        return sorted(self.fixed_rotations) if self.fixed_rotations is not None else list(range(len(self.store)))

    def fixed_meshes(self) -> dict[str, FixedMeshList]:
        if self.store.key is None or (self.fixed_rotations is None and self.rotation != "none"):
            return {}
        shapes = self._fixed_shapes()
        turns = () if self.fixed_rotations is None else (np.stack([self.fixed_rotations[k] for k in shapes]),)
        return {
            "shapes": FixedMeshList(
                (self.store.key, shapes, *turns),
                len(shapes),
                lambda: [(self.positions(k), self.store.mesh(k)[1]) for k in shapes],
            )
        }

    def use_stored_fields(self, kind: str, fields: StoredFields) -> None:
        self._stored = ({k: row for row, k in enumerate(self._fixed_shapes())}, fields)
