"""What every task's LightningDataModule shares: the fields to compute, the
train/validation split, and the loaders over packed batches."""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
import dataclasses
from pathlib import Path

import lightning as L
from lightning.pytorch.overrides.distributed import UnrepeatedDistributedSampler
import numpy as np
import torch
from torch.utils.data import DataLoader, Dataset, DistributedSampler, RandomSampler

from sn.batch import quiet_sparse_csr_transport_warnings
from sn.data.cache import user_cache_dir
from sn.data.generation import sample_seeds
from sn.data.field_store import FixedMeshes, field_store_path, fixed_mesh_fields
from sn.geometry.fields import check_field_names
from sn.errors import ConfigError
from sn.geometry.perturb import Perturbation


def parameters(kind, given: Mapping | None, key: str):
    """kind(**given) for a parameters dataclass of a config group, with one message naming `key`
    for an unknown or ill-typed entry (a field declared int takes a whole number, float a number,
    bool a boolean)."""
    import typing

    names = [f.name for f in dataclasses.fields(kind)]
    if given is not None and not isinstance(given, Mapping):
        raise ConfigError(f"{key}={given!r}: give a mapping of its settings, {{{', '.join(names)}}}")
    unknown = sorted(set(given or {}) - set(names))
    if unknown:
        raise ConfigError(f"{key}: unknown keys {unknown}; its keys are {', '.join(names)}")
    hints = typing.get_type_hints(kind)
    for name, value in (given or {}).items():
        allowed = {int: (int,), float: (int, float), bool: (bool,)}.get(hints.get(name))
        if allowed and (not isinstance(value, allowed) or isinstance(value, bool) and bool not in allowed):
            raise ConfigError(f"{key}.{name}={value!r} is not of type {hints[name].__name__}")
    try:
        return kind(**(given or {}))
    except TypeError as err:
        raise ConfigError(f"{key}: {err}; give numbers for {', '.join(names)}") from None


class TrainingOrder(RandomSampler):
    """The training split's shuffled order, drawn as torch's RandomSampler draws it (a seed from
    torch's global generator at each epoch, so a run's order is what it always was), remembering the
    epoch's seed, so that a resumed run goes on with the rest of the same epoch (continue_at)."""

    def __init__(self, data_source):
        super().__init__(data_source)
        self.seed: int | None = None
        self._continue: tuple[int, int] | None = None

    def continue_at(self, seed: int, skip: int) -> None:
        """The next epoch is the one of `seed`, without its first `skip` samples."""
        self._continue = (seed, skip)

    def __iter__(self):
        if self._continue is not None:
            (seed, skip), self._continue = self._continue, None
        else:
            seed, skip = int(torch.empty((), dtype=torch.int64).random_().item()), 0
        self.seed = seed
        generator = torch.Generator()
        generator.manual_seed(seed)
        yield from torch.randperm(len(self.data_source), generator=generator).tolist()[skip:]


class MeshDataModule(L.LightningDataModule):
    """Subclasses generate and cache their data in `prepare_data`, return the datasets ("train",
    "val", "test") from `build_datasets`, which `setup` calls once, and set `collate` to their
    batch's collate function. Their TRAINING_ONLY_KEYS add to this class's."""

    collate: Callable[[list], object]
    # Keys that change how the data loads, never what a split holds.
    LOADING_KEYS: tuple[str, ...] = ("batch_size", "num_workers", "generation_workers", "cache_dir", "verify_cache")
    # Keys that change what training sees and never the test: sn.evaluate refuses them (an evaluation
    # so named would measure the same test), and sn.report compares runs across them on one test set.
    TRAINING_ONLY_KEYS: tuple[str, ...] = ("val_fraction",)
    # Keys that the checkpoint's outputs are defined by (a classifier's class list): sn.evaluate
    # refuses a change, which would score the outputs against other meanings.
    CHECKPOINT_KEYS: tuple[str, ...] = ()

    def __init_subclass__(cls, **kwargs) -> None:
        super().__init_subclass__(**kwargs)
        own = cls.__dict__.get("TRAINING_ONLY_KEYS", ())
        cls.TRAINING_ONLY_KEYS = tuple(dict.fromkeys((*MeshDataModule.TRAINING_ONLY_KEYS, *own)))

    @classmethod
    def test_data_config(cls, data: dict) -> dict:
        """The keys of a (resolved) data config that define the test set: all but TRAINING_ONLY_KEYS
        and LOADING_KEYS, so that runs equal in these test on one set. A key the config lacks takes
        the constructor's default: a run recorded before the key existed ran with it."""
        import inspect

        defaults = {
            name: parameter.default
            for init in (MeshDataModule.__init__, cls.__init__)  # the loading arguments, then the subclass's
            for name, parameter in inspect.signature(init).parameters.items()
            if parameter.default is not inspect.Parameter.empty
        }
        return {k: v for k, v in {**defaults, **data}.items() if k not in (*cls.TRAINING_ONLY_KEYS, *cls.LOADING_KEYS)}

    def __init__(
        self,
        *,
        batch_size: int = 32,
        num_workers: int = 2,
        val_fraction: float = 0.05,
        cache_dir: str | None = None,
        seed: int = 0,
        verify_cache: bool = True,
        generation_workers: int | None = None,
    ):
        """The arguments that every data module takes (a subclass passes them on as `**loading`),
        each task's values in its conf/data file: samples per batch; DataLoader worker processes;
        the fraction of training held out for validation; the cache folder (None: the user's);
        the seed of the data's own draws; whether stores are checked against their checksums; and
        the processes that generate data (None: all cores)."""
        super().__init__()
        if batch_size < 1:
            raise ConfigError(f"data.batch_size must be positive, got {batch_size}")
        if not 0 <= val_fraction < 1:
            raise ConfigError(f"data.val_fraction must be in [0, 1), got {val_fraction}")
        if seed < 0:
            raise ConfigError(f"data.seed={seed}: give a seed of 0 or more (numpy's generators take no other)")
        self.batch_size, self.num_workers, self.val_fraction = batch_size, num_workers, val_fraction
        self.cache_dir = (user_cache_dir() if cache_dir is None else Path(cache_dir)).expanduser().resolve()
        if self.cache_dir.exists() and not self.cache_dir.is_dir():
            raise ConfigError(
                f"data.cache_dir={cache_dir} is a file; give a folder for the data cache, or null for the default"
            )
        self.seed, self.verify_cache = seed, verify_cache
        self.generation_workers = generation_workers  # None: all cores
        self.fields: tuple[str, ...] = ()
        self.datasets: dict[str, Dataset] = {}
        self.test_perturbation: Perturbation | None = None
        self.splits_used: tuple[str, ...] = ("train", "test")
        self._training_order: TrainingOrder | None = None
        self._continue_order: tuple[int, int] | None = None

    def setup(self, stage: str | None = None) -> None:
        # Lightning calls setup again for trainer.test; the stores are read and verified once.
        if self.datasets:
            return
        self.datasets = self.build_datasets()
        self.store_fixed_fields()

    def build_datasets(self) -> dict[str, Dataset]:
        """The splits ("train", "val", "test"), from the data that prepare_data cached."""
        raise NotImplementedError(f"{type(self).__name__} builds no datasets")

    def test_only(self) -> None:
        """Prepare and set up the test split alone: an evaluation reads no training data, so it needs
        none of the training sources (a data module whose splits come from one source may still
        prepare both). Call before prepare_data."""
        if self.datasets:
            raise RuntimeError("test_only must come before setup: the datasets are already built")
        self.splits_used = ("test",)

    # Data modules whose setup applies `test_perturbation` to the test meshes say so here.
    perturbs_test = False

    def perturb_test(self, perturbation: Perturbation) -> None:
        """Perturb every test mesh (sn.geometry.perturb) when setup builds the test set; training and
        validation stay as they are. Call before setup."""
        if not self.perturbs_test:
            raise ConfigError(
                f"perturb={perturbation.name}: {type(self).__name__} does not perturb its test meshes; "
                "the temporal, correspondence and classification data do"
            )
        if self.datasets:
            raise RuntimeError("perturb_test must come before setup: the datasets are already built")
        self.test_perturbation = perturbation

    def perturbation_seeds(self, count: int) -> np.ndarray:
        """One seed per test mesh for the perturbation's draws, from its seed and name alone."""
        return sample_seeds(self.test_perturbation.seed, f"perturb {self.test_perturbation.name}", count)

    def request_fields(self, names: Sequence[str]) -> None:
        """Compute these fields (of sn.geometry.fields) for every sample: the
        ones the task's backbones need. Call before setup."""
        check_field_names(names)
        if self.datasets:
            raise RuntimeError("request_fields must come before setup: the datasets are already built")
        self.fields = tuple(names)

    def request_inputs(self, inputs: dict) -> None:
        """Per-vertex input features beyond positions that the task needs ({name: parameters});
        a data module that computes some overrides this."""
        if inputs:
            raise ConfigError(f"{type(self).__name__} computes no input features {sorted(inputs)}")

    def split_validation(self, count: int) -> tuple[np.ndarray, np.ndarray]:
        """(train, val) sorted indices of `count` samples, a seeded random data.val_fraction of them
        for validation."""
        order = np.random.default_rng(self.seed).permutation(count)
        n_val = int(round(self.val_fraction * count))
        if count - n_val < self.batch_size:
            raise ConfigError(
                f"{count} training samples leave {count - n_val} after validation, fewer than "
                f"data.batch_size={self.batch_size}; generate more or lower data.batch_size"
            )
        return np.sort(order[n_val:]), np.sort(order[:n_val])

    def store_fixed_fields(self) -> None:
        """Give every dataset the stored fields of its fixed meshes, computed into the cache the
        first time. (Under DDP each rank reads them; ranks that find none compute the same store,
        and write_store keeps the first one published.)"""
        if not self.fields:
            return
        opened = {}  # splits that share a store (training and validation, unturned shapes) read it once
        for split, dataset in self.datasets.items():
            if isinstance(dataset, FixedMeshes):
                for kind, meshes in dataset.fixed_meshes().items():
                    path = field_store_path(self.cache_dir, meshes, self.fields)
                    if path not in opened:
                        opened[path] = fixed_mesh_fields(
                            path, meshes, self.fields, f"{split} {kind}", self.generation_workers, self.verify_cache
                        )
                    dataset.use_stored_fields(kind, opened[path])

    def summary(self) -> dict:
        """What results.json records of the data (after setup): nothing by default."""
        return {}

    def training_order_seed(self) -> int | None:
        """The seed of the current epoch's training order (TrainingOrder), None before the first."""
        return None if self._training_order is None else self._training_order.seed

    def continue_training_order(self, seed: int | None, batches: int) -> None:
        """Let the next training epoch be the rest of the epoch of `seed`, after its first `batches`
        batches (a resumed run's); an epoch that was done, or no seed, lets the next one be drawn anew."""
        self._continue_order = None if seed is None or batches <= 0 else (seed, batches)

    def _loader(self, split: str, shuffle: bool, sampler=None) -> DataLoader:
        if self.num_workers > 0:
            quiet_sparse_csr_transport_warnings()
        return DataLoader(
            self.datasets[split],
            batch_size=self.batch_size,
            shuffle=None if sampler is not None else shuffle,
            drop_last=shuffle,
            num_workers=self.num_workers,
            collate_fn=self.collate,
            sampler=sampler,
            pin_memory=torch.cuda.is_available(),
            persistent_workers=self.num_workers > 0,
        )

    def statistics_loader(self, seed: int, world_size: int = 1, rank: int = 0) -> DataLoader:
        """Shuffled training batches for recomputing BatchNorm's statistics (sn.tasks.statistics):
        drawn with their own generator from `seed` (the run's random stream is not touched), this
        rank's share of them under DDP, read in this process (starting loader workers at each
        validation would cost more than the reads)."""
        dataset = self.datasets["train"]
        if world_size > 1:
            sampler = DistributedSampler(dataset, num_replicas=world_size, rank=rank, shuffle=True, seed=seed)
        else:
            sampler = RandomSampler(dataset, generator=torch.Generator().manual_seed(seed))
        return DataLoader(
            dataset, batch_size=self.batch_size, sampler=sampler, drop_last=True, num_workers=0, collate_fn=self.collate
        )

    def train_dataloader(self) -> DataLoader:
        self._training_order = TrainingOrder(self.datasets["train"])
        if self._continue_order is not None:
            seed, batches = self._continue_order
            if batches < len(self.datasets["train"]) // self.batch_size:  # else that epoch was done
                self._training_order.continue_at(seed, batches * self.batch_size)
            self._continue_order = None
        return self._loader("train", shuffle=True, sampler=self._training_order)

    def val_dataloader(self) -> DataLoader:
        return self._loader("val", shuffle=False)

    def test_dataloader(self) -> DataLoader:
        # Under DDP each test sample goes to exactly one rank: Lightning's default sampler would
        # pad the ranks to equal length with repeated samples, counting them twice.
        trainer = self.trainer
        if trainer is None or trainer.world_size == 1:
            return self._loader("test", shuffle=False)
        sampler = UnrepeatedDistributedSampler(
            self.datasets["test"], num_replicas=trainer.world_size, rank=trainer.global_rank, shuffle=False
        )
        return self._loader("test", shuffle=False, sampler=sampler)
