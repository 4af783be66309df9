"""Shape classification: labels and splits, pooling over real vertices, the loss and accuracy
against independent computations, the no-learning classifiers, and a smoke run through the shell."""

import json

import numpy as np
import pytest
import torch
from conftest import first_table_rows, tensorboard_meshes

from sn.data.classification import collate_shapes
from sn.errors import ConfigError
from sn.geometry.simulate import random_rotation
from sn.tasks.classification import confusion_matrix, distance_histogram
from sn.config import build_data, build_task, load_config
from sn.train import train

SMOKE = ["task=classification", "experiment=smoke", "model.depth=2", "model.width=8"]


@pytest.fixture(scope="module")
def smoke(cache_dir):
    cfg = load_config([*SMOKE, "model=dirac", f"data.cache_dir={cache_dir}"])
    task = build_task(cfg)
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    return cfg, task, datamodule


def test_labels_are_the_families_and_test_subjects_are_never_trained_on(smoke):
    cfg, task, datamodule = smoke
    assert task.class_names == datamodule.class_names == ["man", "homer", "camel"]
    store = datamodule.store
    seen = {store.subject(int(k)) for split in ("train", "val") for k in datamodule.datasets[split].shapes}
    test = datamodule.datasets["test"]
    assert len(test) == 3 * 1 * 2 and not seen & {store.subject(int(k)) for k in test.shapes}
    assert sorted(test.labels().tolist()) == [0, 0, 1, 1, 2, 2]
    sample = test[0]
    assert sample["label"] == store.family(int(test.shapes[0])) and "dirac" in sample["fields"]
    with pytest.raises(ConfigError, match="data.test_subjects=2 of data.subjects=2"):
        build_data(load_config([*SMOKE, "data.test_subjects=2"]), task)
    with pytest.raises(ConfigError, match="data.subjects=1: give 2 or more"):
        build_data(load_config([*SMOKE, "data.subjects=1"]), task)


def test_pooling_runs_over_each_meshs_real_vertices_only(smoke):
    _, task, datamodule = smoke
    task.eval()
    test = datamodule.datasets["test"]
    samples = [test[0], test[3]]
    assert len(samples[0]["positions"]) != len(samples[1]["positions"])
    with torch.no_grad():
        packed = task(collate_shapes(samples))
        alone = torch.cat([task(collate_shapes([s])) for s in samples])
    torch.testing.assert_close(packed, alone, rtol=1e-5, atol=1e-5)


def test_loss_is_the_cross_entropy_and_accuracy_counts_the_argmax(smoke):
    _, task, datamodule = smoke
    task.eval()
    batch = collate_shapes([datamodule.datasets["test"][i] for i in range(4)])
    with torch.no_grad():
        loss, terms = task.evaluate(batch)
        logits = task(batch).double().numpy()
    labels = batch.labels.numpy()
    top = logits.max(1)
    log_sum = top + np.log(np.exp(logits - top[:, None]).sum(1))
    np.testing.assert_allclose(loss.numpy(), log_sum - logits[np.arange(4), labels], rtol=1e-5)
    np.testing.assert_array_equal(terms["correct"].numpy(), (logits.argmax(1) == labels).astype(float))


def test_the_d1_descriptor_ignores_rigid_motion_and_scale_but_tells_shapes_apart(smoke):
    store = smoke[2].store
    V = store.mesh(0)[0]
    R = random_rotation(np.random.default_rng(0))
    np.testing.assert_allclose(distance_histogram(3.0 * V @ R.T + [1, 2, 3]), distance_histogram(V), atol=1e-12)
    other = next(k for k in range(len(store)) if store.family(k) != store.family(0))
    assert np.abs(distance_histogram(store.mesh(other)[0]) - distance_histogram(V)).sum() > 0.1


def test_confusion_matrix_counts_true_rows_and_predicted_columns():
    matrix = confusion_matrix(np.array([0, 0, 1, 2, 2, 2]), np.array([0, 1, 1, 2, 0, 2]), 3)
    np.testing.assert_array_equal(matrix, [[1, 1, 0], [0, 1, 0], [1, 0, 2]])


def test_a_smoke_run_through_report_diagnose_and_predict(tmp_path, cache_dir):
    from matplotlib.image import imread
    from omegaconf import OmegaConf

    from sn import predict
    from sn.diagnose import diagnose
    from sn.geometry.mesh import write_mesh
    from sn.report import report

    cfg = load_config([*SMOKE, "model=laplace", f"data.cache_dir={cache_dir}"])
    run = tmp_path / "model=laplace"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    (run / ".hydra" / "overrides.yaml").write_text("- model=laplace\n")
    train(cfg, run)
    results = json.loads((run / "results.json").read_text())
    assert results["task"] == "classification" and results["test"]["count"] == 6
    assert 0 <= results["test"]["terms"]["correct"]["mean"] <= 1
    [(tag, mesh)] = tensorboard_meshes(run).items()
    assert tag == "test_shape_0" and mesh["VERTEX"].shape == mesh["COLOR"].shape and mesh["FACE"].shape[2] == 3

    text = report([tmp_path])
    rows = [line.split(" | ")[0] for line in first_table_rows(text)]
    assert rows == ["| Chance, no learning", "| Nearest D1 descriptor, no learning", "| Laplace"]
    assert "| Chance, no learning | 0 | 0.333 | 1.099 | - |" in text
    found = diagnose([*SMOKE, f"data.cache_dir={cache_dir}"], [])
    assert f"| Nearest D1 descriptor, no learning | 0 | {found['nearest_descriptor_accuracy']:.3f} | - | - |" in text
    picture = imread(tmp_path / "classification_models.png")
    assert picture.shape[:2] == (340, 480) and picture[..., :3].std() > 0.05

    # A test shape written as a mesh file: the prediction names a class with its probability.
    datamodule = build_data(cfg, predict.load_run(run)[1])
    datamodule.prepare_data()
    datamodule.setup()
    V, F = datamodule.store.mesh(int(datamodule.datasets["test"].shapes[0]))
    write_mesh(tmp_path / "shape.ply", V, F)
    predict.predict(run, meshes=[tmp_path / "shape.ply"])
    prediction = json.loads((run / "predictions" / "mesh_shape" / "prediction.json").read_text())
    assert prediction["class"] in ("man", "homer", "camel")
    assert sum(prediction["probabilities"].values()) == pytest.approx(1, abs=1e-4)
    assert prediction["probability"] == pytest.approx(max(prediction["probabilities"].values()), abs=1e-6)
    # Ten times finer than the training shapes: refused, since Δ and D scale with the edge length.
    import trimesh

    trimesh.creation.icosphere(subdivisions=6).export(tmp_path / "fine.off")
    with pytest.raises(ConfigError, match="fine.off: mean edge length .*pass --force"):
        predict.predict(run, meshes=[tmp_path / "fine.off"])

    # Another class order would score the outputs against other classes: sn.evaluate refuses it.
    from sn.evaluate import evaluate_run, parse_overrides

    with pytest.raises(
        ConfigError,
        match=r"data.shapes=\[camel,man,homer\]: the checkpoint's outputs stand for data.shapes=\[man,homer,camel\]",
    ):
        evaluate_run(run, parse_overrides(["data.shapes=[camel,man,homer]"])[0])
    assert not (run / "evaluations").exists()
