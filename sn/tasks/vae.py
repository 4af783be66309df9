"""The height-field VAE of Secs. 5 and 6.1 (MeshMNIST): a Surface Network encoder over the
3D mesh and decoder over the flat one, trained on the negative ELBO."""

from __future__ import annotations

import math
from collections.abc import Mapping
from pathlib import Path
from typing import Protocol, runtime_checkable

import numpy as np
import torch
from torch import nn

from sn.batch import MeshBatch
from sn.geometry.fields import mesh_fields
from sn.data.meshmnist import HeightFieldBatch, HeightFieldMeshes, collate_height_fields
from sn.geometry.heightfield import TriangulationParams
from sn.geometry.mesh import MeshError, write_mesh
from sn.nn.operators import PerMesh
from sn.render import ERROR_COLOURS, height_field_grid
from sn.nn import model_label
from sn.nn.fused import widened_linear
from sn.tasks.base import Task, TaskData, spread_indices
from sn.tasks.capabilities import Benchmarked, Column, Exports, PARAMETERS, Reported, term
from sn.errors import ConfigError


@runtime_checkable
class HeightFieldData(TaskData, Protocol):
    """What the VAE reads of its data module."""

    datasets: dict[str, HeightFieldMeshes]
    height: float  # z = height · grey value: the pictures' and decodings' scale


class HeightFieldVAE(Task, Exports, Reported, Benchmarked):
    """q(h | M): encoder backbone over the 3D mesh (its coordinates in), mean over each mesh's
    vertices, a linear map to the posterior's mean and log-variance. p(M | h, M̃): decoder
    backbone over the flat mesh M̃ (its x, y and the latent on every vertex in), predicting
    each vertex's mean 3D offset from M̃, with one learned variance σ² for every coordinate.
    The prior is N(0, I)."""

    data_interface = HeightFieldData

    name = "vae"
    metric = "negative ELBO per mesh (nats)"
    report_columns = (
        PARAMETERS,
        Column("Negative ELBO (nats)", lambda r: r["test"]["mean"], 1),
        Column("NLL", term("nll"), 1),
        Column("KL", term("kl"), 1),
        Column("Posterior-mean error (px)", term("posterior_mean_error"), 3),
    )

    def __init__(
        self,
        latent: int,
        encoder_depth: int,
        decoder_depth: int,
        kl_warmup_steps: int,
        model: Mapping,
        optimizer: Mapping,
        schedule: Mapping,
        pictured_meshes: int,
    ):
        super().__init__(model, optimizer, schedule)
        if latent < 1 or encoder_depth < 1 or decoder_depth < 1:
            raise ConfigError(
                f"task.latent, task.encoder_depth and task.decoder_depth must be positive, got "
                f"{latent}, {encoder_depth} and {decoder_depth}"
            )
        if kl_warmup_steps < 0 or pictured_meshes < 0:
            raise ConfigError(
                f"task.kl_warmup_steps and task.pictured_meshes must be >= 0, got "
                f"{kl_warmup_steps} and {pictured_meshes}"
            )
        width = model["width"]
        self.encoder = self.build_backbone(3, width, depth=encoder_depth)
        self.posterior = nn.Linear(width, 2 * latent)
        self.decoder = self.build_backbone(2 + latent, 3, depth=decoder_depth)
        self.log_sigma = nn.Parameter(torch.zeros(()))

    def encode(self, batch: HeightFieldBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """The posterior's mean and log-variance, each (meshes, latent)."""
        pooled = batch.surface.vertex_mean(self.encoder(batch.positions, batch.surface))
        # In float32 under mixed precision too: the KL and the reparameterised sample exponentiate them.
        mean, log_variance = widened_linear(self.posterior, pooled).chunk(2, dim=1)
        return mean, log_variance

    def decode(self, latent: torch.Tensor, flat: MeshBatch, flat_positions: torch.Tensor) -> torch.Tensor:
        """The decoded mean vertices (N, 3) of latents (meshes, latent) on flat meshes."""
        return flat_positions + self.decoder([flat_positions[:, :2], PerMesh(latent, flat)], flat)

    def terms(self, batch: HeightFieldBatch, mean: torch.Tensor, log_variance: torch.Tensor) -> dict[str, torch.Tensor]:
        """Per mesh: the Gaussian negative log-likelihood of its vertices (all three coordinates)
        under one posterior sample (reparameterised) and the KL divergence of the posterior
        q = N(mean, exp(log_variance)) from the prior, in nats."""
        latent = mean + torch.randn_like(mean) * torch.exp(0.5 * log_variance)
        decoded = self.decode(latent, batch.flat, batch.flat_positions)
        squared = ((batch.positions - decoded) ** 2).sum(1, keepdim=True)
        nll = 0.5 * squared * torch.exp(-2 * self.log_sigma) + 3 * (self.log_sigma + 0.5 * math.log(2 * math.pi))
        kl = 0.5 * (mean**2 + log_variance.exp() - 1 - log_variance).sum(1)
        return {"nll": batch.surface.vertex_sum(nll).squeeze(1), "kl": kl}

    def prior_samples(self, count: int) -> torch.Tensor:
        """`count` latents from the prior N(0, I), (count, latent), the same at every call (seed 0),
        so that pictures of one model compare across steps and those of models across runs."""
        return torch.randn(count, self.hparams.latent, generator=torch.Generator().manual_seed(0)).to(self.device)

    def kl_weight(self) -> float:
        """The KL term's weight in training: rising linearly to 1 over task.kl_warmup_steps."""
        warmup = self.hparams.kl_warmup_steps
        return 1.0 if warmup == 0 else min(1.0, (self.global_step + 1) / warmup)

    def loss(self, batch: HeightFieldBatch) -> torch.Tensor:
        terms = self.terms(batch, *self.encode(batch))
        return terms["nll"] + self.kl_weight() * terms["kl"]

    def evaluate(self, batch: HeightFieldBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The negative ELBO (KL weight 1, one posterior sample) with its two terms, and the mean
        vertex distance of the reconstruction decoded from the posterior mean."""
        mean, log_variance = self.encode(batch)
        terms = self.terms(batch, mean, log_variance)
        decoded = self.decode(mean, batch.flat, batch.flat_positions)
        distance = torch.linalg.vector_norm(batch.positions - decoded, dim=1, keepdim=True)
        error = batch.surface.vertex_mean(distance).squeeze(1)
        return terms["nll"] + terms["kl"], {**terms, "posterior_mean_error": error}

    def random_batch(self, meshes: MeshBatch) -> HeightFieldBatch:
        n = meshes.num_vertices
        side = TriangulationParams().side  # the flat meshes span the image's grid
        flat = torch.cat([side * torch.rand(n, 2), torch.zeros(n, 1)], dim=1)
        lifted = torch.cat([flat[:, :2], torch.rand(n, 1)], dim=1)
        return HeightFieldBatch(
            surface=meshes,
            flat=meshes,
            positions=lifted,
            flat_positions=flat,
            labels=torch.zeros(meshes.num_meshes, dtype=torch.int64),
        )

    def sample_from_meshes(self, meshes, fields) -> dict:
        """A height-field mesh of the user's (z up), decoded on its own flat triangulation."""
        if len(meshes) != 1:
            raise ConfigError(f"the vae task takes one height-field mesh file, got {len(meshes)}")
        V, F = meshes[0]
        flat = np.concatenate([V[:, :2], np.zeros((len(V), 1))], axis=1)
        corners = flat[F, :2]
        signed = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
        upright = np.sign(np.median(signed))
        bad = int((signed * upright <= 1e-12 * np.ptp(flat[:, :2], axis=0).max() ** 2).sum())
        if bad:
            raise MeshError(
                f"not a height field over the x-y plane (z up): {bad} of {len(F)} faces fold over or stand "
                "vertical when flattened; give a mesh z = f(x, y), as MeshMNIST's"
            )
        return {
            "positions": V.astype(np.float32),
            "flat_positions": flat.astype(np.float32),
            "faces": F,
            "surface_fields": mesh_fields(V, F, fields),
            "flat_fields": mesh_fields(flat, F, fields),
            "label": -1,
        }

    def export(self, sample: dict, folder: Path, datamodule=None, prior_samples: int = 4) -> list[Path]:
        """The input mesh, its reconstruction from the posterior mean (vertices coloured by their
        distance to the input, full red at one pixel), and meshes decoded from prior samples on the
        same flat triangulation."""
        batch = collate_height_fields([sample]).to(self.device)
        faces = sample["faces"]
        prior = self.prior_samples(prior_samples)
        with torch.no_grad():
            reconstruction = self.decode(self.encode(batch)[0], batch.flat, batch.flat_positions).cpu().numpy()
            flats = collate_height_fields([sample] * prior_samples).to(self.device)
            decoded = self.decode(prior, flats.flat, flats.flat_positions).cpu().numpy()
        error = np.linalg.norm(reconstruction - sample["positions"], axis=1)
        paths = [
            write_mesh(folder / "input.ply", sample["positions"], faces),
            write_mesh(folder / "reconstruction.ply", reconstruction, faces, ERROR_COLOURS(np.clip(error, 0, 1))),
        ]
        n = len(sample["positions"])
        paths += [
            write_mesh(folder / f"prior_sample_{k}.ply", decoded[k * n : (k + 1) * n], faces)
            for k in range(prior_samples)
        ]
        return paths

    def validation_images(self) -> dict[str, np.ndarray]:
        """Fig. 4: test meshes above meshes decoded from prior samples (the same samples at every
        validation); Fig. 3: one latent, the posterior mean of the first pictured test mesh,
        decoded on several test triangulations; test meshes above their reconstructions from
        the posterior mean."""
        count = self.hparams.pictured_meshes
        dataset, indices = self.pictured_test_samples(count)
        if not len(indices):
            return {}
        batch = collate_height_fields([dataset[i] for i in indices]).to(self.device)
        same_image = collate_height_fields(
            [dataset.flat_sample(t) for t in spread_indices(count, len(dataset.bank))]
        ).to(self.device)
        with torch.no_grad():
            samples = self.decode(self.prior_samples(len(batch)), batch.flat, batch.flat_positions)
            posterior_mean = self.encode(batch)[0]
            reconstructions = self.decode(posterior_mean, batch.flat, batch.flat_positions)
            one_latent = posterior_mean[:1].expand(len(same_image), -1)
            discretisations = self.decode(one_latent, same_image.flat, same_image.flat_positions)
        height, step = self.data.height, self.global_step
        data = _meshes(batch.positions, batch.surface)
        labelled = [[f"label {label}" for label in batch.labels.tolist()], [""] * len(batch)]
        return {
            "prior_samples": height_field_grid(
                [data, _meshes(samples, batch.flat)],
                ["test data", "prior"],
                height,
                f"test meshes and prior samples, step {step}",
                panel_titles=labelled,
            ),
            "one_latent_many_triangulations": height_field_grid(
                [_meshes(discretisations, same_image.flat)],
                ["one latent"],
                height,
                f"the latent of test mesh {indices[0]} decoded on {len(same_image)} triangulations, step {step}",
                edges=True,
            ),
            "reconstructions": height_field_grid(
                [data, _meshes(reconstructions, batch.flat)],
                ["input", "posterior mean"],
                height,
                f"test meshes and their reconstructions, step {step}",
                panel_titles=labelled,
            ),
        }

    def validation_meshes(self) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
        """The first pictured test mesh decoded from its posterior mean, coloured by its distance to
        the input (full red at one pixel)."""
        pictured = self.first_pictured_test_sample(self.hparams.pictured_meshes)
        if pictured is None:
            return {}
        index, sample = pictured
        batch = collate_height_fields([sample]).to(self.device)
        with torch.no_grad():
            decoded = self.decode(self.encode(batch)[0], batch.flat, batch.flat_positions).cpu().numpy()
        error = np.linalg.norm(decoded - sample["positions"], axis=1)
        return {
            f"test_mesh_{index}_reconstruction": (decoded, sample["faces"], ERROR_COLOURS(np.clip(error, 0, 1))[:, :3])
        }

    @classmethod
    def report_figure(cls, runs, samples: int = 8) -> np.ndarray | None:
        """Each model's meshes decoded from the same prior samples on the same test triangulations,
        a row per model, under a row of test meshes."""
        rows, names, height = [], [], 1.0
        for model, task, datamodule in runs.models():
            dataset, height = datamodule.datasets["test"], datamodule.height
            batch = collate_height_fields([dataset[i] for i in range(min(samples, len(dataset)))])
            with torch.no_grad():
                decoded = task.decode(task.prior_samples(len(batch)), batch.flat, batch.flat_positions)
            if not rows:
                rows.append(_meshes(batch.positions, batch.surface))
                names.append("test data")
            rows.append(_meshes(decoded, batch.flat))
            names.append(model_label(model))
        if not rows:
            return None
        return height_field_grid(rows, names, height, "meshes decoded from the same prior samples")


def _meshes(positions: torch.Tensor, meshes: MeshBatch) -> list[tuple[np.ndarray, np.ndarray]]:
    """The packed vertices split into per-mesh (V, F) with local face indices."""
    V = positions.detach().cpu().numpy()
    return [(V[rows], faces.cpu().numpy()) for rows, faces in meshes.mesh_parts()]
