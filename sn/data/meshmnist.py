"""MeshMNIST (Sec. 6.1): height-field meshes of MNIST-format images on Poisson-disk Delaunay
triangulations; the batch, the dataset and the LightningDataModule.

The triangulations do not depend on the images (the paper's sampling process p(M̃) is a
Poisson process on the square), so each split stores one bank of flat triangulations and
pairs them with images when a sample is read: heights and fields are computed then.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from sn.batch import MeshBatch, TensorFields
from sn.data.cache import content_key, read_store, write_store
from sn.data.collate import pack_meshes
from sn.data.field_store import FixedMeshes, FixedMeshList, StoredFields
from sn.geometry.fields import mesh_fields
from sn.data.generation import GenerationPool, sample_seeds, split_entropy
from sn.data.idx import FASHION_MNIST, load_idx_split
from sn.data.module import MeshDataModule
from sn.data.ragged import Ragged
from sn.errors import ConfigError
from sn.geometry.heightfield import TriangulationParams, height_field, random_triangulation
from sn.geometry.mesh import MeshError, triangle_quality

# Bump when the stored triangulations change meaning (part of every bank's key).
FORMAT_VERSION = 1


def _triangulate(task):
    seed, params = task
    return random_triangulation(np.random.default_rng(seed), params)


@dataclass(frozen=True)
class TriangulationBank:
    """A split's `count` flat triangulations, stored under `<directory>/<split>-triangulations-<key>`."""

    directory: Path
    split: str
    count: int
    seed: int
    params: TriangulationParams

    def meta(self) -> dict:
        return {"split": self.split, "count": self.count, "seed": self.seed, "triangulation": asdict(self.params)}

    @property
    def path(self) -> Path:
        return self.directory / f"{self.split}-triangulations-{content_key(FORMAT_VERSION, self.meta())}"

    def read(self, verify: bool = True) -> list[tuple[np.ndarray, np.ndarray]]:
        """[(V (n, 3), F (m, 3))]: points float64, as the fields are computed from them."""
        arrays = read_store(self.path, FORMAT_VERSION, verify)[0]
        vertices, faces = Ragged.of(arrays, "vertices", "vertex_offsets"), Ragged.of(arrays, "faces", "face_offsets")
        return [(vertices[k], faces[k]) for k in range(self.count)]


def generate_banks(banks: list[TriangulationBank], workers: int | None = None) -> None:
    """Draw every bank's triangulations in one process pool and publish each atomically."""
    with GenerationPool(workers) as pool:
        for bank in banks:
            tasks = [(int(s), bank.params) for s in sample_seeds(bank.seed, bank.split, bank.count)]
            meshes = pool.map(_triangulate, tasks, desc=f"triangulating {bank.split} meshes", unit="mesh")
            arrays = {
                **Ragged.pack([V for V, _ in meshes]).store_arrays("vertices", "vertex_offsets"),
                **Ragged.pack([F for _, F in meshes], np.int32).store_arrays("faces", "face_offsets"),
            }
            write_store(bank.path, arrays, {**bank.meta(), "format_version": FORMAT_VERSION})


@dataclass
class HeightFieldBatch(TensorFields):
    """Packed height-field meshes: `surface` carries the fields of the 3D meshes (for the
    encoder), `flat` those of the same triangulations at z = 0 (for the decoder)."""

    surface: MeshBatch
    flat: MeshBatch
    positions: torch.Tensor  # (N, 3) the 3D vertices
    flat_positions: torch.Tensor  # (N, 3) the same vertices at z = 0
    labels: torch.Tensor  # (B,) the images' labels

    def __len__(self) -> int:
        return self.surface.num_meshes


class HeightFieldMeshes(FixedMeshes, Dataset):
    """Images paired with triangulations of a bank: a fixed triangulation per image
    (`assignment[i]`), or, with `assignment` None, a fresh draw from the bank every time the
    image is read. A pairing whose 3D mesh has a sliver (quality below `min_quality`) moves to
    the bank's next triangulation. The flat triangulations are fixed meshes, and so are the 3D
    meshes of a fixed assignment: their fields are read from stores once given."""

    def __init__(
        self,
        images: np.ndarray,
        labels: np.ndarray,
        bank: list,
        height: float,
        min_quality: float,
        fields=(),
        assignment: np.ndarray | None = None,
        bank_key: str | None = None,
    ):
        self.images, self.labels, self.bank = images, labels, bank
        self.height, self.min_quality = height, min_quality
        self.fields = tuple(fields)
        self.assignment, self.bank_key = assignment, bank_key
        self.stored: dict[str, StoredFields] = {}

    def __len__(self) -> int:
        return len(self.images)

    def mesh(self, item: int, triangulation: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        """(3D vertices, flat vertices, faces, triangulation used) of image `item`, starting the
        search for a sliver-free lift at `triangulation`."""
        for step in range(len(self.bank)):
            index = (triangulation + step) % len(self.bank)
            V_flat, faces = self.bank[index][0], self.bank[index][1].astype(np.int64)
            V = height_field(self.images[item], V_flat, self.height)
            if triangle_quality(V, faces).min() >= self.min_quality:
                return V, V_flat, faces, index
        raise MeshError(
            f"image {item}: every triangulation of the bank has a sliver in 3D at data.height="
            f"{self.height}; lower data.height or data.triangulation.min_quality"
        )

    def __getitem__(self, item: int) -> dict:
        start = int(torch.randint(len(self.bank), ()) if self.assignment is None else self.assignment[item])
        return self.sample(item, start)

    def fixed_meshes(self) -> dict[str, FixedMeshList]:
        if self.bank_key is None:
            return {}
        meshes = {
            "flat triangulations": FixedMeshList(
                (self.bank_key,), len(self.bank), lambda: [(V, F.astype(np.int64)) for V, F in self.bank]
            )
        }
        if self.assignment is not None:
            key = (self.bank_key, self.height, self.min_quality, np.asarray(self.images), self.assignment)
            meshes["height fields"] = FixedMeshList(
                key, len(self), lambda: [self.mesh(i, int(t))[::2] for i, t in enumerate(self.assignment)]
            )
        return meshes

    def use_stored_fields(self, kind: str, fields: StoredFields) -> None:
        self.stored[kind] = fields

    def flat_fields(self, triangulation: int, V_flat: np.ndarray, faces: np.ndarray) -> dict:
        if "flat triangulations" in self.stored:
            return self.stored["flat triangulations"][triangulation]
        return mesh_fields(V_flat, faces, self.fields)

    def flat_sample(self, triangulation: int) -> dict:
        """The bank's triangulation alone, as a sample at z = 0 (for decoding onto it)."""
        V_flat, faces = self.bank[triangulation][0], self.bank[triangulation][1].astype(np.int64)
        flat_fields = self.flat_fields(triangulation, V_flat, faces)
        return {
            "positions": V_flat.astype(np.float32),
            "flat_positions": V_flat.astype(np.float32),
            "faces": faces,
            "surface_fields": flat_fields,
            "flat_fields": flat_fields,
            "label": -1,
        }

    def sample(self, item: int, triangulation: int) -> dict:
        """Image `item` on the bank's triangulation `triangulation` (or the next sliver-free one)."""
        V, V_flat, faces, used = self.mesh(item, triangulation)
        stored = "height fields" in self.stored and triangulation == self.assignment[item]
        surface = self.stored["height fields"][item] if stored else mesh_fields(V, faces, self.fields)
        return {
            "positions": V.astype(np.float32),
            "flat_positions": V_flat.astype(np.float32),
            "faces": faces,
            "surface_fields": surface,
            "flat_fields": self.flat_fields(used, V_flat, faces),
            "label": int(self.labels[item]),
        }


def collate_height_fields(samples: list[dict]) -> HeightFieldBatch:
    faces = [s["faces"] for s in samples]
    counts = [len(s["positions"]) for s in samples]
    cat = lambda key: torch.from_numpy(np.concatenate([s[key] for s in samples]))  # noqa: E731
    return HeightFieldBatch(
        surface=pack_meshes(faces, counts, [s["surface_fields"] for s in samples]),
        flat=pack_meshes(faces, counts, [s["flat_fields"] for s in samples]),
        positions=cat("positions"),
        flat_positions=cat("flat_positions"),
        labels=torch.tensor([s["label"] for s in samples]),
    )


class MeshMNISTDataModule(MeshDataModule):
    """Reads the images (the first `train_images` / `test_images` of each file), draws and
    caches the triangulation banks (prepare_data), and pairs them (see HeightFieldMeshes).
    Validation is a held-out fraction of the training images; validation and test pair each
    image with a fixed triangulation, so that their figures compare across steps."""

    collate = staticmethod(collate_height_fields)

    TRAINING_ONLY_KEYS = ("train_images", "train_triangulations", "resample")

    def __init__(
        self,
        images: str = FASHION_MNIST,
        train_images: int | None = None,
        test_images: int | None = None,
        height: float = 1.0,
        triangulation: dict | None = None,
        train_triangulations: int = 10000,
        test_triangulations: int = 2000,
        resample: bool = True,
        **loading,  # MeshDataModule's loading arguments
    ):
        super().__init__(**loading)
        if height <= 0:
            raise ConfigError(f"data.height must be positive (z = height · grey value), got {height}")
        for key, value in (
            ("train_triangulations", train_triangulations),
            ("test_triangulations", test_triangulations),
        ):
            if value < 1:
                raise ConfigError(f"data.{key} must be at least 1, got {value}")
        self.images_folder = images
        self.counts = {"train": train_images, "test": test_images}
        self.height = height
        try:
            self.params = TriangulationParams(**(triangulation or {}))
        except TypeError as err:
            raise ConfigError(f"data.triangulation: {err}; its keys are those of TriangulationParams") from None
        self.bank_sizes = {"train": train_triangulations, "test": test_triangulations}
        self.resample = resample

    def images(self, split: str) -> tuple[np.ndarray, np.ndarray]:
        """The split's (images, labels), cut to the configured count."""
        images, labels = load_idx_split(self.images_folder, split, key="data.images")
        expected = (int(round(self.params.side)) + 1,) * 2
        if images.shape[1:] != expected:
            raise ConfigError(
                f"data.images={self.images_folder}: the {split} images are {images.shape[1:]} pixels, "
                f"but data.triangulation.side={self.params.side} needs {expected}; set the side to "
                "the image width minus 1"
            )
        count = self.counts[split]
        if count is not None:
            if count < 1:
                raise ConfigError(f"data.{split}_images must be positive or null (all), got {count}")
            if count > len(images):
                raise ConfigError(
                    f"data.{split}_images={count}, but {self.images_folder} holds {len(images)} {split} images"
                )
            images, labels = images[:count], labels[:count]
        return images, labels

    def bank(self, split: str) -> TriangulationBank:
        """What the split's stored triangulations are, and where they are stored."""
        return TriangulationBank(self.cache_dir / "meshmnist", split, self.bank_sizes[split], self.seed, self.params)

    def prepare_data(self) -> None:
        for split in ("train", "test"):
            self.images(split)  # a bad image folder fails before minutes of triangulating
        missing = [bank for bank in map(self.bank, ("train", "test")) if not bank.path.exists()]
        if missing:
            generate_banks(missing, self.generation_workers)

    def build_datasets(self) -> dict:
        (train_images, train_labels), (test_images, test_labels) = self.images("train"), self.images("test")
        train_bank, test_bank = (self.bank(split).read(self.verify_cache) for split in ("train", "test"))
        train, val = self.split_validation(len(train_images))

        def fixed(split: str, count: int, bank: list) -> np.ndarray:
            return np.random.default_rng(split_entropy(self.seed, split)).integers(len(bank), size=count)

        def dataset(images, labels, bank, assignment, split):
            return HeightFieldMeshes(
                images,
                labels,
                bank,
                self.height,
                self.params.min_quality,
                self.fields,
                assignment,
                bank_key=self.bank(split).path.name,
            )

        return {
            "train": dataset(
                train_images[train],
                train_labels[train],
                train_bank,
                None if self.resample else fixed("train", len(train), train_bank),
                "train",
            ),
            "val": dataset(
                train_images[val], train_labels[val], train_bank, fixed("val", len(val), train_bank), "train"
            ),
            "test": dataset(test_images, test_labels, test_bank, fixed("test", len(test_images), test_bank), "test"),
        }
