"""Shape pairs for dense correspondence: near-isometric ARAP poses of CGAL meshes, each remeshed
on its own, or MPI-FAUST registrations; stored once per shape, with pairs as indices.

A shape knows where each of its vertices lies on its posed source mesh (face, barycentric).
Every shape of a family has a source with the family's connectivity, so a location on one
source names the same material point on any other: that is the ground truth between shapes.
"""
from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from importlib.metadata import version
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from sn.batch import MeshBatch, TensorFields
from sn.data.cache import content_key, read_store, write_store
from sn.data.collate import mesh_operators, pack_meshes
from sn.data.generation import GenerationPool, sample_seeds
from sn.data.module import MeshDataModule
from sn.data.sources import prepared_sources
from sn.errors import ConfigError
from sn.geometry.correspondence import (
    HEAT_TIME_COEFFICIENT, PoseParams, arap_pose, edge_distortion, geodesic_distances, located_points, mean_edge_length, nearest_labels,
    remesh, surface_locations, vertex_locations,
)
from sn.geometry.mesh import MeshError, load_mesh
from sn.geometry.sources import CGAL_ARCHIVE

# Bump when the stored shapes or geodesics change meaning (part of every store's key).
FORMAT_VERSION = 1
FAUST_KEY = "data.faust"
FAUST_SHAPES = 100

_FAMILIES: list[tuple[np.ndarray, np.ndarray]] = []


def _receive_families(families):
    global _FAMILIES
    _FAMILIES = families


@dataclass(frozen=True)
class ShapeParams:
    vertices: int
    remesh: bool
    pose: PoseParams


def _build_shape(task):
    """One shape: a pose of its family's source (drawn from `seed`, or given: a registration),
    remeshed on its own or not, with its vertices' locations on the posed source."""
    family, seed, posed, params = task
    V, F = _FAMILIES[family]
    U = arap_pose(V, F, np.random.default_rng(seed), params.pose) if posed is None else posed
    if params.remesh:
        R, RF = remesh(U, F, params.vertices, name=f"shape of family {family}, seed {seed}")
        faces, bary, _ = surface_locations(R, U, F)
    else:
        R, RF = U, F
        faces, bary = vertex_locations(F, len(U))
    return U, R, RF, faces, bary, edge_distortion(V, U, F)


def _geodesics(task):
    R, RF = task
    return geodesic_distances(R, RF).astype(np.float16)


def _offsets(parts) -> np.ndarray:
    return np.concatenate([[0], np.cumsum([len(p) for p in parts])]).astype(np.int64)


@dataclass(frozen=True)
class ShapeSet:
    """Every shape of the dataset, and where it is stored: family f's source (V, F) posed with
    seeds (or given registrations), at `params`."""

    directory: Path
    family_names: tuple[str, ...]
    families: tuple[tuple[np.ndarray, np.ndarray], ...]
    shape_family: tuple[int, ...]
    shape_seeds: tuple[int, ...]
    registrations: tuple[np.ndarray, ...] | None
    params: ShapeParams

    def meta(self) -> dict:
        return {"format_version": FORMAT_VERSION, "families": list(self.family_names),
                "shape_family": list(self.shape_family), "shape_seeds": list(self.shape_seeds),
                "registrations": self.registrations is not None, "shape": asdict(self.params)}

    @property
    def key(self) -> str:
        arrays = [a for pair in self.families for a in pair] + list(self.registrations or ())
        return content_key(self.meta(), *arrays)

    @property
    def path(self) -> Path:
        return self.directory / f"shapes-{self.key}"

    def geodesics_path(self, shapes: Sequence[int]) -> Path:
        key = content_key(self.key, list(map(int, shapes)), HEAT_TIME_COEFFICIENT, version("potpourri3d"))
        return self.directory / f"geodesics-{key}"

    def generate(self, workers: int | None = None) -> None:
        """Pose, remesh and locate every shape in a process pool; publish them atomically."""
        posed = self.registrations or (None,) * len(self.shape_family)
        tasks = [(f, s, p, self.params) for f, s, p in zip(self.shape_family, self.shape_seeds, posed)]
        with GenerationPool(workers, initializer=_receive_families, initargs=(list(self.families),)) as pool:
            shapes = pool.map(_build_shape, tasks, desc="posing and remeshing shapes", unit="shape")
        U, R, RF, faces, bary, distortion = zip(*shapes)
        arrays = {"vertices": np.concatenate(R).astype(np.float32), "faces": np.concatenate(RF).astype(np.int32),
                  "vertex_offsets": _offsets(R), "face_offsets": _offsets(RF),
                  "posed": np.concatenate(U).astype(np.float32), "posed_offsets": _offsets(U),
                  "location_face": np.concatenate(faces).astype(np.int32),
                  "location_bary": np.concatenate(bary).astype(np.float32),
                  "family": np.array(self.shape_family, dtype=np.int64),
                  "distortion": np.array(distortion, dtype=np.float64),
                  "family_faces": np.concatenate([F for _, F in self.families]).astype(np.int32),
                  "family_face_offsets": _offsets([F for _, F in self.families])}
        write_store(self.path, arrays, self.meta())

    def generate_geodesics(self, store: "ShapeStore", shapes: Sequence[int], workers: int | None = None) -> None:
        """All-pairs geodesic distances (float16) of `shapes`, one after the other, in one store."""
        with GenerationPool(workers) as pool:
            matrices = pool.map(_geodesics, [store.mesh(s) for s in shapes], desc="geodesics of test shapes",
                                unit="shape")
        flat = [m.reshape(-1) for m in matrices]
        arrays = {"distances": np.concatenate(flat), "offsets": _offsets(flat),
                  "diameters": np.array([float(m.max()) for m in matrices]),
                  "shapes": np.array(shapes, dtype=np.int64)}
        write_store(self.geodesics_path(shapes), arrays, {"format_version": FORMAT_VERSION, "shapes": list(shapes)})


class ShapeStore:
    """Read access to a published ShapeSet (memory-mapped arrays)."""

    def __init__(self, arrays: dict[str, np.ndarray], geodesics: dict[str, np.ndarray] | None = None):
        self.arrays = arrays
        self.geodesics = geodesics
        self._geodesic_index = {} if geodesics is None else {int(s): k for k, s in enumerate(geodesics["shapes"])}

    def __len__(self) -> int:
        return len(self.arrays["family"])

    def _slice(self, name: str, offsets: str, k: int) -> np.ndarray:
        o = self.arrays[offsets]
        return np.asarray(self.arrays[name][o[k]:o[k + 1]])

    def mesh(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Shape k's (V float64, F int64)."""
        return (self._slice("vertices", "vertex_offsets", k).astype(np.float64),
                self._slice("faces", "face_offsets", k).astype(np.int64))

    def family(self, k: int) -> int:
        return int(self.arrays["family"][k])

    def source_points(self, k: int, on: int) -> np.ndarray:
        """The points of shape `on`'s posed source at shape k's vertex locations."""
        family = self.family(on)
        F = self._slice("family_faces", "family_face_offsets", family).astype(np.int64)
        U = self._slice("posed", "posed_offsets", on).astype(np.float64)
        return located_points(self._slice("location_face", "vertex_offsets", k).astype(np.int64),
                              self._slice("location_bary", "vertex_offsets", k).astype(np.float64), U, F)

    def labels(self, source: int, target: int, tolerance: float,
               target_mesh: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
        """For each vertex of `source`, its corresponding vertex of `target` (-1: none within
        `tolerance` target mean edge lengths); `target_mesh` is self.mesh(target) if already read."""
        if self.family(source) != self.family(target):
            raise ValueError(f"shapes {source} and {target} are of different families: no ground truth")
        V, F = self.mesh(target) if target_mesh is None else target_mesh
        return nearest_labels(self.source_points(source, target), V, tolerance * mean_edge_length(V, F))[0]

    def geodesic_matrix(self, k: int) -> tuple[np.ndarray, float]:
        """Shape k's all-pairs geodesic distances (memory-mapped float16) and its diameter."""
        if k not in self._geodesic_index:
            raise KeyError(f"shape {k} has no stored geodesics (only test shapes do)")
        g, o = self._geodesic_index[k], self.geodesics["offsets"]
        n = int(np.diff(self.arrays["vertex_offsets"][k:k + 2])[0])
        return self.geodesics["distances"][o[g]:o[g + 1]].reshape(n, n), float(self.geodesics["diameters"][g])


@dataclass
class CorrespondenceBatch(TensorFields):
    """Pairs packed into one graph: pair p is mesh 2p (its source) and mesh 2p + 1 (its target).
    `labels` gives each source vertex its target vertex, counted within the target (-1: none)."""

    meshes: MeshBatch
    positions: torch.Tensor        # (N, 3)
    labels: torch.Tensor           # (source vertices of all pairs,)
    shapes: tuple[tuple[int, int], ...]   # (source, target) shape indices of each pair

    def __len__(self) -> int:
        return len(self.shapes)

    def pair_parts(self) -> list[tuple[slice, slice, slice]]:
        """Per pair: its source rows and target rows of the packed vertices, and its slice of labels."""
        counts, parts, row, label = self.meshes.vertex_counts, [], 0, 0
        for p in range(len(self)):
            n1, n2 = counts[2 * p], counts[2 * p + 1]
            parts.append((slice(row, row + n1), slice(row + n1, row + n1 + n2), slice(label, label + n1)))
            row, label = row + n1 + n2, label + n1
        return parts


def shape_sample(V: np.ndarray, F: np.ndarray, operators: Sequence[str]) -> dict:
    """One shape of a pair as collate_pairs takes it."""
    return {"positions": V.astype(np.float32), "faces": F, "operators": mesh_operators(V, F, operators)}


class ShapePairs(Dataset):
    """Ordered pairs (source, target) of stored shapes, with labels computed when read."""

    def __init__(self, store: ShapeStore, pairs: np.ndarray, tolerance: float, operators=()):
        self.store, self.pairs, self.tolerance = store, np.asarray(pairs, dtype=np.int64), tolerance
        self.operators = tuple(operators)

    def __len__(self) -> int:
        return len(self.pairs)

    def __getitem__(self, item: int) -> dict:
        source, target = map(int, self.pairs[item])
        target_mesh = self.store.mesh(target)
        return {"source": shape_sample(*self.store.mesh(source), self.operators),
                "target": shape_sample(*target_mesh, self.operators),
                "labels": self.store.labels(source, target, self.tolerance, target_mesh), "shapes": (source, target)}

    def labelled_fraction(self) -> float:
        """The fraction of source vertices with a label, over all pairs."""
        labelled = total = 0
        for source, target in self.pairs:
            labels = self.store.labels(int(source), int(target), self.tolerance)
            labelled, total = labelled + int((labels >= 0).sum()), total + len(labels)
        return labelled / max(total, 1)


def collate_pairs(samples: list[dict]) -> CorrespondenceBatch:
    shapes = [shape for s in samples for shape in (s["source"], s["target"])]
    meshes = pack_meshes([s["faces"] for s in shapes], [len(s["positions"]) for s in shapes],
                         [s["operators"] for s in shapes])
    return CorrespondenceBatch(meshes=meshes, positions=torch.from_numpy(np.concatenate([s["positions"] for s in shapes])),
                               labels=torch.from_numpy(np.concatenate([s["labels"] for s in samples])),
                               shapes=tuple(s["shapes"] for s in samples))


def family_pairs(family: np.ndarray, shapes: np.ndarray) -> np.ndarray:
    """All ordered pairs (a, b), a ≠ b, of the given shapes within one family, (P, 2)."""
    shapes = np.asarray(shapes)
    a, b = np.meshgrid(shapes, shapes, indexing="ij")
    keep = (a != b) & (family[a] == family[b])
    return np.stack([a[keep], b[keep]], axis=1)


def faust_registrations(folder: str | Path) -> list[np.ndarray]:
    """The 100 registrations `training/registrations/tr_reg_000.ply` ... `tr_reg_099.ply` of an
    MPI-FAUST folder (vertices only; the faces are the template's, checked to be shared)."""
    folder = Path(folder)
    directory = folder / "training" / "registrations"
    if not directory.is_dir():
        raise MeshError(f"{FAUST_KEY}={folder}: no training/registrations folder; point {FAUST_KEY} at the "
                        "MPI-FAUST folder that holds training/registrations/tr_reg_000.ply")
    paths = [directory / f"tr_reg_{k:03d}.ply" for k in range(FAUST_SHAPES)]
    missing = [p.name for p in paths if not p.is_file()]
    if missing:
        raise MeshError(f"{FAUST_KEY}={folder}: {len(missing)} of the {FAUST_SHAPES} registrations are missing "
                        f"(first: {directory / missing[0]})")
    return paths


class CorrespondenceDataModule(MeshDataModule):
    """Shapes generated (prepare_data), cached, and paired within each family.

    Default data: `poses` ARAP poses of each CGAL mesh of `shapes`, remeshed independently; the
    last `test_poses` poses of every shape are the test split (holdout="poses"), or every pose of
    `test_shapes` is (holdout="shapes"). With `faust` set, the 100 MPI-FAUST registrations
    instead, the first `faust_train` for training (the paper: 80 / 20). Validation is a held-out
    fraction of the training pairs; test geodesics are computed once and cached.
    """

    collate = staticmethod(collate_pairs)

    def __init__(self, shapes: Sequence[str] = ("man", "armadillo", "homer", "camel", "elephant", "bear"),
                 poses: int = 10, test_poses: int = 2, holdout: str = "poses", test_shapes: Sequence[str] = (),
                 faust: str | None = None, faust_train: int = 80, vertices: int = 2000, remesh: bool = True,
                 label_tolerance: float = 0.5, pose: dict | None = None, source_folder: str | None = None,
                 cgal_archive: str = CGAL_ARCHIVE, source_edge_length: float = 0.01, val_fraction: float = 0.05,
                 batch_size: int = 4, num_workers: int = 2, generation_workers: int | None = None,
                 cache_dir: str | None = None, seed: int = 0, verify_cache: bool = True):
        super().__init__(batch_size, num_workers, val_fraction, cache_dir, seed, verify_cache)
        if holdout not in ("poses", "shapes"):
            raise ConfigError(f"data.holdout={holdout!r}: choose 'poses' (test on held-out poses) or 'shapes' "
                              "(test on held-out shapes, data.test_shapes)")
        if faust is None:
            if not shapes:
                raise ConfigError("data.shapes must name at least one mesh")
            if holdout == "poses" and not 2 <= test_poses <= poses - 2:
                raise ConfigError(f"data.test_poses={test_poses} with data.poses={poses}: test pairs are held-out "
                                  "poses of one shape, and training pairs the others, so each needs at least two")
            if holdout == "shapes" and (not test_shapes or not set(test_shapes) < set(shapes)):
                raise ConfigError(f"data.holdout=shapes needs data.test_shapes, a proper subset of data.shapes "
                                  f"{list(shapes)}; got {list(test_shapes)}")
        elif not 2 <= faust_train <= FAUST_SHAPES - 2:
            raise ConfigError(f"data.faust_train={faust_train} must leave at least two shapes on each side")
        if vertices < 100:
            raise ConfigError(f"data.vertices={vertices}: remesh to at least 100 vertices")
        if label_tolerance <= 0:
            raise ConfigError(f"data.label_tolerance must be positive (in target mean edge lengths), got "
                              f"{label_tolerance}")
        try:
            pose_params = PoseParams(**(pose or {}))
        except TypeError as err:
            raise ConfigError(f"data.pose: {err}; its keys are those of PoseParams") from None
        self.shape_names, self.poses, self.test_poses = list(shapes), poses, test_poses
        self.holdout, self.test_shapes = holdout, list(test_shapes)
        self.faust, self.faust_train = faust, faust_train
        self.params = ShapeParams(vertices, remesh, pose_params)
        self.label_tolerance = label_tolerance
        self.source_folder, self.cgal_archive = source_folder, cgal_archive
        self.source_edge_length = source_edge_length
        self.generation_workers = generation_workers
        self._shape_set: ShapeSet | None = None
        self.store: ShapeStore | None = None

    def shape_set(self) -> ShapeSet:
        """Every shape the configuration asks for (reading and preparing the sources once)."""
        if self._shape_set is not None:
            return self._shape_set
        directory = self.cache_dir / "correspondence"
        if self.faust is not None:
            paths = faust_registrations(self.faust)
            meshes = [load_mesh(p) for p in paths]
            F = meshes[0][1]
            for path, (_, faces) in zip(paths, meshes):
                if faces.shape != F.shape or not np.array_equal(faces, F):
                    raise MeshError(f"{path} does not share tr_reg_000.ply's connectivity; {FAUST_KEY} must "
                                    "point at MPI-FAUST's registrations")
            # One scale for all (the first shape's unit bounding-box diagonal), so that poses keep
            # their sizes; each is centred.
            scale = 1.0 / np.linalg.norm(np.ptp(meshes[0][0], axis=0))
            posed = tuple((V - V.mean(0)) * scale for V, _ in meshes)
            self._shape_set = ShapeSet(directory, ("faust",), ((posed[0], F),), (0,) * FAUST_SHAPES,
                                       tuple(range(FAUST_SHAPES)), posed, self.params)
            return self._shape_set
        sources = prepared_sources(self.shape_names, self.cache_dir, self.source_folder, self.cgal_archive,
                                   self.source_edge_length, self.verify_cache)
        families = tuple((V, F) for _, V, F in sources)
        shape_family = tuple(f for f in range(len(families)) for _ in range(self.poses))
        seeds = tuple(int(s) for s in sample_seeds(self.seed, "correspondence", len(shape_family)))
        self._shape_set = ShapeSet(directory, tuple(self.shape_names), families, shape_family, seeds, None,
                                   self.params)
        return self._shape_set

    def split_shapes(self) -> dict[str, np.ndarray]:
        """The shape indices of each split ("train", "test")."""
        shape_set = self.shape_set()
        index = np.arange(len(shape_set.shape_family))
        if self.faust is not None:
            return {"train": index[:self.faust_train], "test": index[self.faust_train:]}
        family = np.array(shape_set.shape_family)
        if self.holdout == "poses":
            test = (index % self.poses) >= self.poses - self.test_poses
        else:
            test = np.isin(family, [self.shape_names.index(name) for name in self.test_shapes])
        return {"train": index[~test], "test": index[test]}

    def prepare_data(self) -> None:
        shape_set = self.shape_set()
        if not shape_set.path.exists():
            shape_set.generate(self.generation_workers)
        test = self.split_shapes()["test"]
        if not shape_set.geodesics_path(test).exists():
            store = ShapeStore(read_store(shape_set.path, FORMAT_VERSION, self.verify_cache)[0])
            shape_set.generate_geodesics(store, test, self.generation_workers)

    def setup(self, stage: str | None = None) -> None:
        if self.datasets:
            return
        shape_set, splits = self.shape_set(), self.split_shapes()
        arrays = read_store(shape_set.path, FORMAT_VERSION, self.verify_cache)[0]
        geodesics = read_store(shape_set.geodesics_path(splits["test"]), FORMAT_VERSION, self.verify_cache)[0]
        self.store = ShapeStore(arrays, geodesics)
        family = np.asarray(arrays["family"])
        train_pairs, test_pairs = (family_pairs(family, splits[s]) for s in ("train", "test"))
        train, val = self.split_validation(len(train_pairs))
        pairs = lambda p: ShapePairs(self.store, p, self.label_tolerance, self.operators)  # noqa: E731
        self.datasets = {"train": pairs(train_pairs[train]), "val": pairs(train_pairs[val]),
                         "test": pairs(test_pairs)}

    def summary(self) -> dict:
        """What results.json records of the data: shape and pair counts, the poses' edge-length
        distortion and the fraction of test source vertices with a label."""
        distortion = np.asarray(self.store.arrays["distortion"])
        counts = np.diff(self.store.arrays["vertex_offsets"])
        return {"shapes": len(self.store), "vertices_mean": float(counts.mean()),
                "pairs": {split: len(d) for split, d in self.datasets.items()},
                "edge_distortion_mean": float(distortion.mean()), "edge_distortion_max": float(distortion.max()),
                "test_labelled_fraction": self.datasets["test"].labelled_fraction()}
