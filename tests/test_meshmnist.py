"""MeshMNIST: IDX files, Poisson-disk Delaunay height fields, the data module and the VAE."""

import gzip
import json
import struct
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from conftest import tensorboard_meshes
import torch
from scipy.spatial.distance import pdist
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sn.geometry.fields import mesh_fields
import sn.data.meshmnist
from sn.data import idx
from sn.data.generation import sample_seeds
from sn.data.idx import IdxError, load_idx_split, read_idx
from sn.data.meshmnist import HeightFieldMeshes, TriangulationBank, collate_height_fields, generate_banks
from sn.geometry.heightfield import TriangulationParams, bilinear, height_field, poisson_disk, random_triangulation
from sn.geometry.mesh import MeshError, triangle_quality
from sn.config import build_data, build_task, load_config
from sn.train import train


def _write_idx(path, array, gz=False):
    """An IDX file written by hand from the format's definition: two zero bytes, type 0x08
    (unsigned byte), the dimension count, big-endian uint32 sizes, then the data."""
    array = np.asarray(array, dtype=np.uint8)
    data = bytes([0, 0, 8, array.ndim]) + struct.pack(f">{array.ndim}I", *array.shape) + array.tobytes()
    with (gzip.open if gz else open)(path, "wb") as fh:
        fh.write(data)


def _digit_images(count, seed=0):
    """Blobby 28 x 28 images with a bright stroke, like MNIST's."""
    rng = np.random.default_rng(seed)
    u, v = np.meshgrid(np.arange(28), np.arange(28), indexing="ij")
    images = []
    for _ in range(count):
        cu, cv, radius = rng.uniform(9, 19), rng.uniform(9, 19), rng.uniform(4, 8)
        ring = np.exp(-((np.hypot(u - cu, v - cv) - radius) ** 2) / 2.0)
        images.append((255 * ring).astype(np.uint8))
    return np.stack(images)


@pytest.fixture
def idx_folder(tmp_path):
    """A small MNIST-format folder: 60 train and 12 test images, train gzipped, test not."""
    folder = tmp_path / "mnist"
    folder.mkdir()
    _write_idx(folder / "train-images-idx3-ubyte.gz", _digit_images(60), gz=True)
    _write_idx(folder / "train-labels-idx1-ubyte.gz", np.arange(60) % 10, gz=True)
    _write_idx(folder / "t10k-images-idx3-ubyte", _digit_images(12, seed=1))
    _write_idx(folder / "t10k-labels-idx1-ubyte", (np.arange(12) * 3) % 10)
    return folder


def test_idx_files_read_gzipped_or_not(idx_folder):
    images, labels = load_idx_split(idx_folder, "train")
    assert images.shape == (60, 28, 28) and images.dtype == np.uint8
    np.testing.assert_array_equal(images, _digit_images(60))
    np.testing.assert_array_equal(labels, np.arange(60) % 10)
    test_images, test_labels = load_idx_split(idx_folder, "test")
    assert test_images.shape == (12, 28, 28) and list(test_labels[:4]) == [0, 3, 6, 9]


def test_bad_idx_input_names_the_file_or_key(idx_folder, tmp_path, monkeypatch):
    with pytest.raises(IdxError, match=r"data.images=.*nowhere is not a folder; check the path.*point data.images"):
        load_idx_split(tmp_path / "nowhere", "train")
    # The default folder, where the Debian package is missing, says how to install it.
    monkeypatch.setattr(idx, "FASHION_MNIST", str(tmp_path / "fashion-mnist"))
    with pytest.raises(IdxError, match="install Debian's dataset-fashion-mnist"):
        load_idx_split(tmp_path / "fashion-mnist", "train")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(IdxError, match=r"has no train-images-idx3-ubyte \(or train-images-idx3-ubyte.gz\)"):
        load_idx_split(empty, "train")
    truncated = tmp_path / "truncated-idx3-ubyte"
    truncated.write_bytes((idx_folder / "t10k-images-idx3-ubyte").read_bytes()[:-100])
    with pytest.raises(IdxError, match=r"truncated-idx3-ubyte has 9324 bytes, its header \(12, 28, 28\) needs 9424"):
        read_idx(truncated, 3)
    wrong_magic = tmp_path / "labels-as-images"
    wrong_magic.write_bytes((idx_folder / "t10k-labels-idx1-ubyte").read_bytes())
    with pytest.raises(IdxError, match=r"labels-as-images holds type 0x08 in 1 dimensions, expected .* in 3"):
        read_idx(wrong_magic, 3)
    not_idx = tmp_path / "picture.png"
    not_idx.write_bytes(b"\x89PNG\r\n\x1a\n" + bytes(100))
    with pytest.raises(IdxError, match="picture.png does not start with an IDX magic number"):
        read_idx(not_idx, 3)
    flipped = bytearray((idx_folder / "train-images-idx3-ubyte.gz").read_bytes())
    flipped[len(flipped) // 2] ^= 0xFF
    (tmp_path / "flipped.gz").write_bytes(bytes(flipped))
    with pytest.raises(IdxError, match="flipped.gz could not be read"):
        read_idx(tmp_path / "flipped.gz", 3)
    mismatch = tmp_path / "mismatch"
    mismatch.mkdir()
    _write_idx(mismatch / "t10k-images-idx3-ubyte", _digit_images(5))
    _write_idx(mismatch / "t10k-labels-idx1-ubyte", np.arange(4))
    with pytest.raises(IdxError, match="holds 5 images but .*t10k-labels-idx1-ubyte 4 labels"):
        load_idx_split(mismatch, "test")
    broken_gz = tmp_path / "broken.gz"
    broken_gz.write_bytes(gzip.compress(np.random.default_rng(0).bytes(5000))[:200])
    with pytest.raises(IdxError, match="broken.gz could not be read"):
        read_idx(broken_gz, 3)


def test_poisson_disk_keeps_its_radius_and_fills_the_square():
    points = poisson_disk(27.0, 1.0, np.random.default_rng(0))
    assert pdist(points).min() >= 1.0 - 1e-12
    assert (points >= 0).all() and (points <= 27).all()
    assert 450 <= len(points) <= 560, "Sec. 6.1: r = 1 gives roughly 500 points"
    # Maximal: no disk of radius r fits between the points (up to Bridson's finite tries).
    probe = np.random.default_rng(1).uniform(0, 27, (4000, 2))
    gaps = np.sqrt(((probe[:, None] - points[None]) ** 2).sum(-1)).min(1)
    assert gaps.max() < 1.25 and (gaps > 1.0).mean() < 0.01
    np.testing.assert_array_equal(points, poisson_disk(27.0, 1.0, np.random.default_rng(0)))
    coarse = poisson_disk(27.0, 1.5, np.random.default_rng(0))
    assert 0.35 < len(coarse) / len(points) < 0.55, "density scales as 1 / r²"


def test_delaunay_triangulation_is_counter_clockwise_and_sliver_free():
    V, F = random_triangulation(np.random.default_rng(2))
    assert (V[:, 2] == 0).all()
    a, b, c = V[F[:, 0], :2], V[F[:, 1], :2], V[F[:, 2], :2]
    signed = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])
    assert (signed > 0).all()
    assert triangle_quality(V, F).min() >= TriangulationParams().min_quality
    # The convex hull is the square: Euler's formula for a disk, and the total area.
    edges = np.unique(np.sort(F[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    assert len(V) - len(edges) + len(F) == 1
    assert 0.5 * signed.sum() == pytest.approx(27.0**2)
    with pytest.raises(MeshError, match="lower data.triangulation.min_quality"):
        random_triangulation(np.random.default_rng(2), TriangulationParams(min_quality=0.99, max_tries=2))


def test_bilinear_heights_reproduce_pixels_and_linear_ramps():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (28, 28)).astype(np.uint8)
    rows, columns = np.meshgrid(np.arange(28), np.arange(28), indexing="ij")
    at_pixels = np.stack([columns.ravel(), rows.ravel()], 1).astype(float)
    np.testing.assert_allclose(bilinear(image, at_pixels), image.ravel(), atol=1e-12)
    ramp = 3.0 * columns + 2.0 * rows  # bilinear interpolation is exact on it
    points = rng.uniform(0, 27, (200, 2))
    np.testing.assert_allclose(bilinear(ramp, points), 3.0 * points[:, 0] + 2.0 * points[:, 1], atol=1e-9)
    # The image's top row lies at y = 27, so the digit reads upright seen from +z.
    top = np.zeros((28, 28), np.uint8)
    top[0] = 255
    V = height_field(top, np.array([[5.0, 27.0, 0.0], [5.0, 0.0, 0.0]]), height=2.0)
    np.testing.assert_allclose(V[:, 2], [2.0, 0.0])


def test_a_lift_with_slivers_moves_to_the_next_triangulation():
    bank = [random_triangulation(np.random.default_rng(seed)) for seed in (0, 1)]
    cliff = np.zeros((28, 28), np.uint8)
    cliff[:, 14:] = 255  # triangles across the cliff grow steep, and thin in 3D, with the height
    qualities = [triangle_quality(height_field(cliff, V, 4.0), F).min() for V, F in bank]
    better = int(np.argmax(qualities))
    threshold = float(np.mean(qualities))  # only the better lift passes
    assert qualities[1 - better] < threshold < qualities[better]
    dataset = HeightFieldMeshes(cliff[None], np.zeros(1, np.int64), bank, 4.0, threshold)
    assert dataset.mesh(0, 1 - better)[3] == better
    assert dataset.mesh(0, better)[3] == better
    sample = dataset.sample(0, 1 - better)
    np.testing.assert_array_equal(sample["faces"], bank[better][1])
    assert triangle_quality(sample["positions"].astype(float), sample["faces"]).min() >= threshold
    tall = HeightFieldMeshes(cliff[None], np.zeros(1, np.int64), bank, 50.0, 0.2)
    with pytest.raises(MeshError, match="every triangulation of the bank has a sliver in 3D at data.height=50.0"):
        tall.mesh(0, 0)


@pytest.mark.slow  # 13-40 s on 2 cores: keeps the default suite under 10 min
def test_banks_are_keyed_by_their_settings_and_reused(tmp_path):
    bank = TriangulationBank(tmp_path, "train", 3, 0, TriangulationParams())
    for other in (
        replace(bank, count=4),
        replace(bank, seed=1),
        replace(bank, split="test"),
        replace(bank, params=TriangulationParams(radius=1.5)),
        replace(bank, params=TriangulationParams(min_quality=0.3)),
    ):
        assert other.path != bank.path
    generate_banks([bank], workers=1)
    stored = bank.read()
    assert len(stored) == 3 and all(triangle_quality(V, F).min() >= 0.2 for V, F in stored)
    V, F = random_triangulation(np.random.default_rng(int(sample_seeds(0, "train", 3)[0])))
    np.testing.assert_array_equal(stored[0][0], V)
    again = TriangulationBank(tmp_path, "train", 3, 0, TriangulationParams()).read()
    assert all(np.array_equal(a[1], b[1]) for a, b in zip(stored, again))
    with pytest.raises(ValueError, match=r"data.triangulation.radius must be in \(0, side / 4"):
        TriangulationParams(radius=0.0)


def _vae_config(idx_folder, cache_dir, model="dirac", *overrides):
    return load_config(
        [
            "task=vae",
            f"model={model}",
            "experiment=smoke",
            f"data.images={idx_folder}",
            f"data.cache_dir={cache_dir}",
            *overrides,
        ]
    )


@pytest.mark.slow  # 13-40 s on 2 cores: keeps the default suite under 10 min
def test_data_module_pairs_images_with_triangulations(idx_folder, tmp_path, monkeypatch):
    cfg = _vae_config(idx_folder, tmp_path / "cache", "dirac", "data.train_images=50", "data.test_images=10")
    datamodule = build_data(cfg, build_task(cfg))
    datamodule.prepare_data()
    datamodule.setup()
    assert [len(datamodule.datasets[s]) for s in ("train", "val", "test")] == [40, 10, 10]
    test = datamodule.datasets["test"]
    batch = collate_height_fields([test[i] for i in range(3)])
    assert batch.labels.tolist() == [0, 3, 6]
    assert batch.surface.faces.equal(batch.flat.faces)
    assert (batch.flat_positions[:, 2] == 0).all() and batch.positions[:, 2].max() > 0.5
    np.testing.assert_array_equal(batch.positions[:, :2], batch.flat_positions[:, :2])
    # The encoder's fields are those of the 3D mesh, the decoder's those of the flat one.
    n, m = batch.surface.vertex_counts[0], batch.surface.face_counts[0]
    sample = test[0]
    expected = mesh_fields(sample["positions"].astype(np.float64), sample["faces"], ["dirac"])["dirac"]
    flat = mesh_fields(sample["flat_positions"].astype(np.float64), sample["faces"], ["dirac"])["dirac"]
    surface, flat_dirac = batch.surface.field("dirac").dense(), batch.flat.field("dirac").dense()
    np.testing.assert_allclose(surface[: 4 * m, : 4 * n].numpy(), expected.toarray(), atol=1e-5)
    np.testing.assert_allclose(flat_dirac[: 4 * m, : 4 * n].numpy(), flat.toarray(), atol=1e-5)
    assert np.abs(expected - flat).max() > 1e-2
    # Fixed meshes read their fields from a store: every test mesh and every flat triangulation.
    computed = []
    monkeypatch.setattr(sn.data.meshmnist, "mesh_fields", lambda V, F, names: computed.append(len(V)))
    test[1], datamodule.datasets["val"][0]
    assert computed == []
    datamodule.datasets["train"][0]
    assert len(computed) == 1, "a training draw computes its new 3D mesh's fields, and only those"
    monkeypatch.undo()
    # Test meshes are fixed; training images meet fresh triangulations unless data.resample=false.
    bank = test.bank
    for item in range(len(test)):
        start = test.assignment[item]
        assert all(np.array_equal(test[item]["faces"], bank[test.mesh(item, start)[3]][1]) for _ in range(3))
    train = datamodule.datasets["train"]
    torch.manual_seed(0)
    assert len({len(train[0]["positions"]) for _ in range(6)}) > 1
    fixed_cfg = _vae_config(idx_folder, tmp_path / "cache", "dirac", "data.resample=false")
    fixed = build_data(fixed_cfg, build_task(fixed_cfg))
    fixed.prepare_data()
    fixed.setup()
    assert len({len(fixed.datasets["train"][0]["positions"]) for _ in range(4)}) == 1
    too_many = _vae_config(idx_folder, tmp_path / "cache", "dirac", "data.train_images=500")
    with pytest.raises(ValueError, match="data.train_images=500, but .* holds 60 train images"):
        build_data(too_many, build_task(too_many)).prepare_data()


def _batch_of(samples):
    return collate_height_fields(samples)


def test_vae_terms_are_the_gaussian_nll_and_kl_and_meshes_do_not_leak(idx_folder, tmp_path):
    cfg = _vae_config(idx_folder, tmp_path / "cache", "dirac", "model.width=16", "model.depth=2")
    task = build_task(cfg)
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    samples = [datamodule.datasets["test"][i] for i in range(3)]
    batch = _batch_of(samples)
    task.eval()
    with torch.no_grad():
        torch.manual_seed(0)
        mean, log_variance = task.encode(batch)
        terms = task.terms(batch, mean, log_variance)
        torch.manual_seed(0)
        noise = torch.randn_like(mean)
    latent = mean + noise * torch.exp(0.5 * log_variance)
    decoded = task.decode(latent, batch.flat, batch.flat_positions).detach()
    sigma = task.log_sigma.exp().detach()
    starts = np.cumsum((0,) + batch.surface.vertex_counts)
    for k in range(3):
        rows = slice(starts[k], starts[k + 1])
        likelihood = torch.distributions.Normal(decoded[rows], sigma).log_prob(batch.positions[rows]).sum()
        assert terms["nll"][k].item() == pytest.approx(-likelihood.item(), rel=1e-5)
        posterior = torch.distributions.Normal(mean[k], torch.exp(0.5 * log_variance[k]))
        prior = torch.distributions.Normal(torch.zeros_like(mean[k]), torch.ones_like(mean[k]))
        kl = torch.distributions.kl_divergence(posterior, prior).sum()
        assert terms["kl"][k].item() == pytest.approx(kl.item(), rel=1e-5)
    with torch.no_grad():
        # Packed equals one mesh at a time, and changing one mesh leaves the others' posteriors.
        alone = [task.encode(_batch_of([s]))[0][0] for s in samples]
        torch.testing.assert_close(torch.stack(alone), mean, atol=1e-5, rtol=1e-5)
        changed = dict(samples[1], positions=samples[1]["positions"] * np.float32([1, 1, 3]))
        other = task.encode(_batch_of([samples[0], changed, samples[2]]))[0]
        torch.testing.assert_close(other[[0, 2]], mean[[0, 2]], atol=1e-6, rtol=1e-6)
        assert (other[1] - mean[1]).abs().max() > 1e-3
        metric, reported = task.evaluate(batch)
    torch.testing.assert_close(metric, reported["nll"] + reported["kl"])
    assert (reported["posterior_mean_error"] > 0).all()
    # The KL weight warms up linearly over task.kl_warmup_steps.
    warm = build_task(_vae_config(idx_folder, tmp_path / "cache", "mlp", "task.kl_warmup_steps=10"))
    assert warm.kl_weight() == pytest.approx(0.1)


@pytest.mark.parametrize("model", ["mlp", "dirac"])
def test_both_backbones_follow_the_model(model):
    cfg = load_config(["task=vae", f"model={model}"])
    task = build_task(cfg)
    assert task.encoder.name == task.decoder.name == model
    assert (task.encoder.depth, task.decoder.depth, task.encoder.width) == (5, 5, 128)
    assert (task.encoder.input.in_features, task.decoder.input.in_features, task.decoder.head.out_features) == (
        3,
        102,
        3,
    )
    summary = task.summary()
    assert set(summary["backbones"]) == {"encoder", "decoder"}
    assert summary["params"] == sum(summary["backbones"].values()) + 128 * 200 + 200 + 1
    deeper = build_task(load_config(["task=vae", f"model={model}", "task.decoder_depth=7"]))
    assert (deeper.encoder.depth, deeper.decoder.depth) == (5, 7)


def test_vae_smoke_run_on_fashion_mnist_writes_its_terms_and_pictures(tmp_path, cache_dir):
    cfg = load_config(["task=vae", "model=laplace", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    results = train(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written == results and written["task"] == "vae" and written["model"] == "laplace"
    test = written["test"]
    assert test["metric"] == "negative ELBO per mesh (nats)" and test["count"] == cfg.data.test_images
    assert set(test["terms"]) == {"nll", "kl", "posterior_mean_error"}
    assert test["mean"] == pytest.approx(test["terms"]["nll"]["mean"] + test["terms"]["kl"]["mean"], rel=1e-6)
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    assert sorted(events.Tags()["images"]) == ["one_latent_many_triangulations", "prior_samples", "reconstructions"]
    for tag in events.Tags()["images"]:
        [picture] = events.Images(tag)
        assert picture.step == cfg.trainer.max_steps and picture.width > 300
    [(tag, mesh)] = tensorboard_meshes(tmp_path).items()
    assert tag == "test_mesh_0_reconstruction" and mesh["VERTEX"].shape == mesh["COLOR"].shape
    assert mesh["FACE"].max() < mesh["VERTEX"].shape[1]


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_vae_sweep_names_runs_by_model():
    root = Path(__file__).resolve().parents[1]
    cmd = [
        sys.executable,
        "-m",
        "sn.run",
        "--config-dir",
        str(root / "sweeps"),
        "--config-name",
        "vae_models",
        "--cfg",
        "hydra",
    ]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "model: mlp,pointcloud,laplace,dirac" in done.stdout and "task: vae" in done.stdout
