"""sn.predict: a trained smoke run's predictions as mesh files, re-evaluation, clear errors."""

import json

import numpy as np
import pytest
import trimesh

from sn import predict
from sn.errors import ConfigError
from sn.config import load_config
from sn.train import train


@pytest.fixture(scope="module")
def runs(tmp_path_factory, cache_dir):
    """One smoke run of each task, in its own run folder with the config Hydra would save."""
    from omegaconf import OmegaConf

    folders = {}
    for task, model in (("temporal", "dirac"), ("vae", "laplace"), ("correspondence", "pointcloud")):
        folder = tmp_path_factory.mktemp(task)
        cfg = load_config(
            [
                f"task={task}",
                f"model={model}",
                "experiment=smoke",
                "model.depth=2",
                "model.width=8",
                f"data.cache_dir={cache_dir}",
            ]
        )
        (folder / ".hydra").mkdir()
        (folder / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
        (folder / ".hydra" / "overrides.yaml").write_text(f"- task={task}\n- model={model}\n")
        train(cfg, folder)
        folders[task] = folder
    return folders


def _load(path):
    return trimesh.load(path, process=False, force="mesh")


def test_temporal_predictions_are_a_ply_per_frame_coloured_by_error(runs, capsys):
    predict.main([str(runs["temporal"]), "--sample", "1"])
    printed = capsys.readouterr().out.split()
    folder = runs["temporal"] / "predictions" / "test_sample_1"
    frames = sorted(folder.glob("predicted_frame_*.ply"))
    assert len(frames) == 40 and str(frames[0]) in printed and len(sorted(folder.glob("true_frame_*.ply"))) == 40
    first, truth = _load(frames[0]), _load(folder / "true_frame_01.ply")
    assert len(first.vertices) == len(truth.vertices) > 50
    colours = first.visual.vertex_colors[:, :3]
    assert colours.std() > 0 and not np.allclose(first.vertices, truth.vertices)


def test_user_meshes_and_re_evaluation(runs, tmp_path):
    box = trimesh.creation.icosphere(subdivisions=2)
    box.export(tmp_path / "a.off")
    (trimesh.creation.icosphere(subdivisions=1)).export(tmp_path / "b.off")
    paths = predict.predict(runs["correspondence"], meshes=[tmp_path / "a.off", tmp_path / "b.off"], out=tmp_path / "o")
    assert [p.name for p in paths] == ["target_colour_map.ply", "source_predicted_map.ply"]
    source = _load(tmp_path / "o" / "mesh_a+b" / "source_predicted_map.ply")
    assert len(source.vertices) == 162 and source.visual.vertex_colors[:, :3].std() > 0
    # The test set again, without training: the run's results.json fields, the same numbers.
    [written] = predict.predict(runs["vae"], test=True, meshes=None, out=tmp_path / "again")[-1:]
    again, first = json.loads(written.read_text()), json.loads((runs["vae"] / "results.json").read_text())
    assert again["test"]["count"] == first["test"]["count"]
    assert again["test"]["terms"]["posterior_mean_error"]["mean"] == pytest.approx(
        first["test"]["terms"]["posterior_mean_error"]["mean"], rel=1e-5
    )
    assert (tmp_path / "again" / "test_sample_0" / "reconstruction.ply").is_file()
    with pytest.raises(ConfigError, match="takes two mesh files"):
        predict.predict(runs["correspondence"], meshes=[tmp_path / "a.off"])


def test_correspondence_test_pair_writes_the_true_map_and_the_error(runs):
    paths = predict.predict(runs["correspondence"], sample=0)
    assert [p.name for p in paths] == [
        "target_colour_map.ply",
        "source_predicted_map.ply",
        "source_true_map.ply",
        "source_geodesic_error.ply",
    ]
    assert len({len(_load(p).vertices) for p in paths[1:]}) == 1


def test_bad_run_folders_and_samples_are_clear_errors(runs, tmp_path, capsys):
    with pytest.raises(ConfigError, match="not a run folder"):
        predict.predict(tmp_path)
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "config.yaml").write_text((runs["temporal"] / ".hydra" / "config.yaml").read_text())
    with pytest.raises(ConfigError, match="no checkpoints/last.ckpt"):
        predict.predict(tmp_path)
    with pytest.raises(SystemExit):
        predict.main([str(runs["temporal"]), "--sample", "999"])
    assert "error: --sample 999: the test set has 8 samples" in capsys.readouterr().err


def test_report_draws_the_vae_models_from_their_checkpoints(runs):
    from matplotlib.image import imread

    from sn.report import report

    text = report([runs["vae"]])
    assert "| Laplace |" in text and "vae_models.png" in text
    picture = imread(runs["vae"] / "vae_models.png")
    assert picture.shape[0] > 200 and picture.shape[1] > 800 and picture[..., :3].std() > 0.05
