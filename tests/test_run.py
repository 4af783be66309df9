"""End-to-end: the Hydra entry point, results.json, TensorBoard layout, sweeps, resume."""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from sn.train import train

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = {"task", "model", "params", "receptive_field", "steps", "wall_s", "test"}


@pytest.fixture(scope="module")
def cache_dir(tmp_path_factory):
    return tmp_path_factory.mktemp("cache")


def _cfg(*overrides):
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        return compose("config", overrides=list(overrides))


def test_smoke_run_writes_results(tmp_path, cache_dir):
    cfg = _cfg("task=temporal", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}")
    assert (cfg.model.depth, cfg.model.width) == (15, 128), "smoke keeps the configured depth and width"
    results = train(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written == results
    assert REQUIRED <= set(written)
    assert written["model"] == "dirac" and written["params"] == 1_018_872 and written["receptive_field"] == 8
    assert written["steps"] == cfg.trainer.max_steps
    assert written["test"]["sequences"] == cfg.data.test_sequences
    assert math.isfinite(written["test"]["mean"]) and written["test"]["mean"] > 0
    assert math.isfinite(written["test"]["std"])
    assert 0 < written["test"]["median"] <= written["test"]["p90"]
    assert list((tmp_path / "tensorboard").glob("events.out.tfevents.*"))
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()


def test_resume_continues_from_checkpoint(tmp_path, cache_dir):
    first = _cfg("model=mlp", "model.depth=2", "model.width=16", "experiment=smoke", f"data.cache_dir={cache_dir}")
    train(first, tmp_path / "a")
    resumed = _cfg("model=mlp", "model.depth=2", "model.width=16", "experiment=smoke", f"data.cache_dir={cache_dir}",
                   "trainer.max_steps=6", f"resume={tmp_path / 'a' / 'checkpoints' / 'last.ckpt'}")
    assert train(resumed, tmp_path / "b")["steps"] == 6


def test_bad_dirac_width_fails_before_any_data_work(tmp_path):
    cfg = _cfg("model=dirac", "model.width=30", "experiment=smoke", f"data.cache_dir={tmp_path / 'cache'}")
    with pytest.raises(ValueError, match="multiple of 4"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "cache").exists()


def test_paper_defaults_are_composed():
    cfg = _cfg("task=temporal", "model=dirac")
    assert (cfg.model.depth, cfg.model.width) == (15, 128)
    assert (cfg.optimizer.lr, cfg.optimizer.weight_decay) == (1e-3, 1e-5)
    assert (cfg.schedule.constant_steps, cfg.schedule.every, cfg.schedule.factor) == (60_000, 10_000, 0.5)
    assert cfg.trainer.max_steps == 110_000 and cfg.data.batch_size == 32
    assert cfg.data.train_sequences + cfg.data.test_sequences == 10_000
    assert (cfg.data.condition_frames, cfg.data.predict_frames, cfg.data.rings) == (2, 40, 15)


def test_sweep_runs_four_models_named_by_override(tmp_path, cache_dir):
    sweep_dir = tmp_path / "sweep"
    cmd = [sys.executable, "-m", "sn.run", "--multirun", "--config-dir", str(ROOT / "sweeps"),
           "--config-name", "temporal_models", "experiment=smoke", "model.depth=3", "model.width=16",
           f"data.cache_dir={cache_dir}", f"hydra.sweep.dir={sweep_dir}"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    runs = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir() and p.name != ".submitit")
    assert runs == [f"model.depth=3,model.width=16,model={m}" for m in sorted(["mlp", "pointcloud", "laplace", "dirac"])]
    for run in runs:
        results = json.loads((sweep_dir / run / "results.json").read_text())
        assert results["model"] == run.rsplit("=", 1)[1]
        assert list((sweep_dir / run / "tensorboard").glob("events.out.tfevents.*"))


def test_slurm_sweep_composes_the_submitit_launcher(tmp_path):
    cmd = [sys.executable, "-m", "sn.run", "--config-dir", str(ROOT / "sweeps"),
           "--config-name", "temporal_models_slurm", "--cfg", "hydra"]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher" in done.stdout
    assert "model: mlp,pointcloud,laplace,dirac" in done.stdout
    assert "gpus_per_node: 1" in done.stdout


@pytest.mark.parametrize("model", ["laplace", "dirac"])
def test_training_reduces_the_loss(tmp_path, cache_dir, model):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    cfg = _cfg(f"model={model}", "model.depth=4", "model.width=32", "experiment=smoke", f"data.cache_dir={cache_dir}",
               "trainer.max_steps=40", "schedule=constant")
    train(cfg, tmp_path)
    events = EventAccumulator(str(tmp_path / "tensorboard"))
    events.Reload()
    losses = [e.value for e in events.Scalars("train/loss")]
    assert len(losses) == 40
    assert sum(losses[-5:]) < 0.5 * sum(losses[:5])
    assert "lr-Adam" in events.Tags()["scalars"]
