"""End-to-end: the Hydra entry point, results.json, TensorBoard layout, sweeps, resume,
checkpoints that rebuild the task, presets per task."""

import json
import math
import subprocess
import sys
from pathlib import Path

import lightning as L
import numpy as np
import pytest
from conftest import first_table_rows, tensorboard_meshes
import torch
import yaml
from omegaconf import open_dict
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from sn.data.collate import pack_meshes
from sn.geometry.fields import mesh_fields
from sn.geometry.patches import PatchParams
from sn.tasks.temporal import TemporalPredictor, per_frame_errors
from sn.errors import ConfigError
from sn.checkpoints import load_checkpoint
from sn.config import build_data, build_task, load_config, task_names
from sn.train import build_loggers, train

ROOT = Path(__file__).resolve().parents[1]
REQUIRED = {
    "task",
    "model",
    "params",
    "receptive_field",
    "depth",
    "width",
    "backbones",
    "steps",
    "wall_s",
    "test",
    "device",
    "output_dir",
}


def _scalars(run_dir: Path, tag: str) -> list:
    events = EventAccumulator(str(run_dir))
    events.Reload()
    return events.Scalars(tag)


def test_validation_logs_the_mean_and_median_per_sequence_over_every_batch(tmp_path, cache_dir):
    overrides = ["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    # As many batches for the validation's statistics as for the final ones: the same batches.
    cfg = load_config([*overrides, "trainer.limit_val_batches=1.0", "callbacks.precise_batchnorm.validation_batches=3"])
    train(cfg, tmp_path)
    # The one validation is at the last step, so the saved network is the one it validated.
    task = build_task(cfg)
    task.load_state_dict(load_checkpoint(tmp_path / "checkpoints" / "last.ckpt")["state_dict"])
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    per_sequence = per_frame_errors(task, datamodule.datasets["val"]).sum(1)
    assert len(per_sequence) > cfg.data.batch_size, "validation must span more than one batch"
    [mean], [median] = _scalars(tmp_path, "loss/validation"), _scalars(tmp_path, "loss/validation_median")
    assert median.step == mean.step
    assert mean.value == pytest.approx(per_sequence.mean(), rel=1e-5)
    lower_middle = np.sort(per_sequence)[(len(per_sequence) - 1) // 2]
    assert median.value == pytest.approx(lower_middle, rel=1e-5)
    assert median.value != pytest.approx(mean.value, rel=1e-3)


def test_smoke_run_writes_results(tmp_path, cache_dir):
    cfg = load_config(["task=temporal", "model=dirac", "experiment=smoke", f"data.cache_dir={cache_dir}"])
    assert (cfg.model.depth, cfg.model.width) == (15, 128), "smoke keeps the configured depth and width"
    results = train(cfg, tmp_path)
    written = json.loads((tmp_path / "results.json").read_text())
    assert written == results
    assert REQUIRED <= set(written)
    assert written["task"] == "temporal" and written["model"] == "dirac"
    assert written["params"] == 1_018_872 and written["backbones"] == {"backbone": 1_018_872}
    assert (written["receptive_field"], written["depth"], written["width"]) == (8, 15, 128)
    assert written["steps"] == cfg.trainer.max_steps
    test = written["test"]
    assert test["metric"] == "smooth L1, mean per sequence"
    assert test["count"] == cfg.data.test_sequences
    assert math.isfinite(test["mean"]) and test["mean"] > 0 and math.isfinite(test["std"])
    assert 0 < test["median"] <= test["p90"]
    # The events lie in the run folder itself, so TensorBoard names the run by the folder.
    assert list(tmp_path.glob("events.out.tfevents.*")) and not (tmp_path / "tensorboard").exists()
    assert _scalars(tmp_path, "test/mean")[0].value == pytest.approx(test["mean"], rel=1e-6)
    events = EventAccumulator(str(tmp_path), size_guidance={"images": 0})
    events.Reload()
    # TensorBoard sorts its sections by name: the first holds the losses and the test metric, and
    # Lightning's epoch scalar is not logged.
    scalars = events.Tags()["scalars"]
    sections = sorted({tag.split("/")[0] for tag in [*scalars, *events.Tags()["images"]]})
    assert sections[0] == "loss" and "epoch" not in scalars
    assert sorted(tag for tag in scalars if tag.startswith("loss/")) == [
        "loss/test",
        "loss/train",
        "loss/validation",
        "loss/validation_median",
    ]
    [tested] = _scalars(tmp_path, "loss/test")
    assert (tested.step, tested.value) == (cfg.trainer.max_steps, pytest.approx(test["mean"], rel=1e-6))
    # Pictures of the first and last test sequence at the validation (none at the sanity check).
    assert sorted(events.Tags()["images"]) == ["test_sequence_0", "test_sequence_7"]
    pictures = events.Images("test_sequence_7")
    assert [p.step for p in pictures] == [cfg.trainer.max_steps] and pictures[0].width > pictures[0].height > 200
    # One interactive mesh: the last predicted frame of test sequence 0, coloured by its error.
    [(tag, mesh)] = tensorboard_meshes(tmp_path).items()
    assert tag == "test_sequence_0_last_frame" and mesh["VERTEX"].shape[1] > 50
    assert mesh["COLOR"].shape == mesh["VERTEX"].shape and mesh["FACE"].shape[2] == 3 and mesh["COLOR"].std() > 0
    assert (tmp_path / "checkpoints" / "last.ckpt").is_file()
    # The HPARAMS tab: model, depth, width and seed against the real test metric.
    assert _hparams(tmp_path) == (
        {"task": "temporal", "model": "dirac", "depth": 15.0, "width": 128.0, "seed": 0.0, "params": 1_018_872.0},
        ["loss/test"],
    )


def _hparams(run_dir: Path) -> tuple[dict, list[str]]:
    """The hyperparameters and metric tags that TensorBoard's HPARAMS tab reads from a run."""
    from tensorboard.backend.event_processing.event_file_loader import EventFileLoader
    from tensorboard.plugins.hparams import plugin_data_pb2

    hparams, metrics = {}, []
    for events_file in run_dir.glob("events*"):
        for event in EventFileLoader(str(events_file)).Load():
            for value in event.summary.value:
                if value.metadata.plugin_data.plugin_name != "hparams":
                    continue
                data = plugin_data_pb2.HParamsPluginData.FromString(value.metadata.plugin_data.content)
                if data.HasField("session_start_info"):
                    hparams = {k: v.string_value or v.number_value for k, v in data.session_start_info.hparams.items()}
                if data.HasField("experiment"):
                    metrics = [m.name.tag for m in data.experiment.metric_infos]
    return hparams, metrics


class CountSteps(L.Callback):
    """A user's callback: writes the step count after every training step."""

    def __init__(self, path: str):
        self.path = Path(path)

    def on_train_batch_end(self, trainer, *args) -> None:
        self.path.write_text(str(trainer.global_step))


def test_callbacks_and_loggers_are_added_by_config_alone(tmp_path, cache_dir):
    steps = tmp_path / "steps.txt"
    cfg = load_config(
        [
            "model=mlp",
            "model.depth=2",
            "model.width=8",
            "experiment=smoke",
            f"data.cache_dir={cache_dir}",
            "logger=tensorboard_csv",
            f"+callbacks.count={{_target_: test_run.CountSteps, path: '{steps}'}}",
        ]
    )
    train(cfg, tmp_path / "run")
    assert steps.read_text() == str(cfg.trainer.max_steps)
    assert "loss/train" in (tmp_path / "run" / "csv" / "metrics.csv").read_text().splitlines()[0]
    assert list((tmp_path / "run").glob("events.out.tfevents.*"))
    assert cfg.callbacks.learning_rate._target_ == "lightning.pytorch.callbacks.LearningRateMonitor"
    csv_only = load_config(["experiment=smoke", "logger=tensorboard_csv"])
    with open_dict(csv_only):
        del csv_only.logger["tensorboard"]
    with pytest.raises(ConfigError, match="no TensorBoardLogger; the tasks draw"):
        build_loggers(csv_only, tmp_path / "other")


def test_checkpoint_rebuilds_the_task_without_the_config(tmp_path, cache_dir, patches):
    cfg = load_config(
        ["model=laplace", "model.depth=3", "model.width=16", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    )
    train(cfg, tmp_path)
    loaded = TemporalPredictor.load_from_checkpoint(tmp_path / "checkpoints" / "last.ckpt")
    fresh = build_task(cfg)
    assert loaded.hparams.model["name"] == "laplace" and loaded.required_fields == ("laplacian",)
    assert loaded.summary() == fresh.summary()
    trained = torch.load(tmp_path / "checkpoints" / "last.ckpt", weights_only=True)["state_dict"]
    for key, value in loaded.state_dict().items():
        torch.testing.assert_close(value, trained[key], msg=key)
    # The rebuilt task predicts: eval mode, on real patches, differently from an untrained one.
    meshes = pack_meshes(
        [F for _, F in patches],
        [len(V) for V, _ in patches],
        [mesh_fields(V, F, loaded.required_fields) for V, F in patches],
    )
    batch = loaded.random_batch(meshes)
    loaded.eval()
    fresh.eval()
    with torch.no_grad():
        assert torch.isfinite(loaded(batch)).all()
        assert not torch.allclose(loaded(batch), fresh(batch))


def test_resume_continues_from_checkpoint(tmp_path, cache_dir):
    common = [
        "model=mlp",
        "model.depth=2",
        "model.width=16",
        "experiment=smoke",
        f"data.cache_dir={cache_dir}",
        "schedule=constant",
    ]
    train(load_config(common), tmp_path / "a")
    checkpoint = tmp_path / "a" / "checkpoints" / "last.ckpt"
    saved = torch.load(checkpoint, weights_only=True)
    assert saved["global_step"] == 4
    results = train(load_config(common + ["trainer.max_steps=6", f"resume={checkpoint}"]), tmp_path / "b")
    assert results["steps"] == 6
    # Only two steps ran after resuming, logged right after the first run's last: the step
    # count came back from the checkpoint (a fresh run would log the first run's first steps).
    first = [e.step for e in _scalars(tmp_path / "a", "loss/train")]
    assert len(first) == 4
    resumed = [e.step for e in _scalars(tmp_path / "b", "loss/train")]
    assert len(resumed) == 2 and first[-1] < resumed[0] < resumed[1], (first, resumed)
    # Adam's per-parameter step counts came back too (a fresh optimiser would be at 2).
    state = torch.load(tmp_path / "b" / "checkpoints" / "last.ckpt", weights_only=True)["optimizer_states"][0]
    assert {float(s["step"]) for s in state["state"].values()} == {6.0}


def test_bad_dirac_width_fails_before_any_data_work(tmp_path):
    cfg = load_config(["model=dirac", "model.width=30", "experiment=smoke", f"data.cache_dir={tmp_path / 'cache'}"])
    with pytest.raises(ValueError, match="multiple of 4"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "cache").exists()


def test_paper_defaults_are_composed():
    cfg = load_config(["task=temporal", "model=dirac"])
    assert (cfg.model.depth, cfg.model.width) == (15, 128)
    assert (cfg.optimizer.lr, cfg.optimizer.weight_decay) == (1e-3, 1e-5)
    assert (cfg.schedule.constant_steps, cfg.schedule.every, cfg.schedule.factor) == (60_000, 10_000, 0.5)
    assert cfg.trainer.max_steps == 110_000 and cfg.data.batch_size == 32
    assert cfg.data.train_sequences + cfg.data.test_sequences == 10_000
    assert (cfg.task.condition_frames, cfg.task.predict_frames) == (2, 40)
    task = build_task(cfg)
    datamodule = build_data(cfg, task)
    assert (datamodule.condition, datamodule.predict) == (2, 40)
    assert datamodule.patch == PatchParams() and datamodule.patch.rings == 15
    assert datamodule.fields == ("dirac", "dirac_adj")


def test_presets_are_the_tasks_own():
    quick = load_config(["task=temporal", "experiment=quick"])
    assert (quick.trainer.max_steps, quick.model.width, quick.data.train_sequences) == (700, 64, 800)
    # The schedule's halving scales with the preset's length.
    assert quick.schedule.total_steps == 700
    with pytest.raises(Exception, match="Could not find 'experiment/fast'"):
        load_config(["task=temporal", "experiment=fast"])
    # Every task has its sizes for every experiment, each with a length of its own.
    for task in sorted(p.stem for p in (ROOT / "conf" / "task").glob("*.yaml")):
        for experiment in sorted(p.stem for p in (ROOT / "conf" / "experiment").glob("*.yaml")):
            assert (ROOT / "conf" / "preset" / task / f"{experiment}.yaml").is_file(), (task, experiment)
            assert load_config([f"task={task}", f"experiment={experiment}"]).trainer.max_steps > 0


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_sweep_runs_four_models_named_by_override(tmp_path, cache_dir):
    # The default sweep folder (outputs/<task>/multirun/<time>), as `make sweep` uses it.
    cmd = [
        sys.executable,
        "-m",
        "sn.run",
        "--multirun",
        "--config-dir",
        str(ROOT / "sweeps"),
        "--config-name",
        "temporal_models",
        "experiment=smoke",
        "model.depth=3",
        "model.width=16",
        f"data.cache_dir={cache_dir}",
    ]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    [sweep_dir] = (tmp_path / "outputs" / "temporal" / "multirun").iterdir()
    runs = sorted(p.name for p in sweep_dir.iterdir() if p.is_dir() and p.name != ".submitit")
    # Named by what the sweep varies only, not by the fixed model.depth and model.width.
    assert runs == [f"model={m}" for m in sorted(["mlp", "pointcloud", "laplace", "dirac"])]
    rows = {}
    for run in runs:
        results = json.loads((sweep_dir / run / "results.json").read_text())
        assert results["model"] == run.rsplit("=", 1)[1]
        assert list((sweep_dir / run).glob("events.out.tfevents.*"))
        rows[results["model"]] = results
    # sn.report makes Table 1 of the sweep, one row per model in the paper's order.
    from sn.report import report

    from sn.diagnose import diagnose

    table = first_table_rows(report([sweep_dir]))
    assert [row.split(" | ")[0] for row in table] == [
        "| Zero motion, no learning",
        "| Constant velocity, no learning",
        "| Free fall, each vertex stops at the ground, no learning",
        "| Free fall, the patch rests when it lands, no learning",
        "| MLP",
        "| PointCloud",
        "| Laplace",
        "| Dirac",
    ]
    # The predictions that need no learning, on the same test sequences as sn.diagnose.
    no_learning = diagnose(["experiment=smoke", f"data.cache_dir={cache_dir}"], [])
    for row, name in zip(table, ["zero", "constant_velocity", "vertex_fall", "patch_fall"]):
        assert row.strip("| ").split(" | ")[1:4] == ["-", "0", f"{no_learning[name]:.2f}"]
    for row, model in zip(table[4:], ["mlp", "pointcloud", "laplace", "dirac"]):
        cells = row.strip("| ").split(" | ")
        assert cells[2] == f"{rows[model]['params']:,}" and cells[3] == f"{rows[model]['test']['mean']:.2f}"
    # Fig. 6's side by side: the ground truth and four models, five frames each.
    from matplotlib.image import imread

    picture = imread(sweep_dir / "temporal_models.png")
    assert picture.shape[:2] == (1020, 1090) and picture[..., :3].std() > 0.02


def _sweep_composition(name: str, folder) -> str:
    """The whole config that Hydra composes for sweeps/<name>.yaml (`--cfg all`), after checking that
    it sweeps the three seeds as the outer loop over its models."""
    cmd = [sys.executable, "-m", "sn.run", "--config-dir", str(ROOT / "sweeps"), "--config-name", name, "--cfg", "all"]
    done = subprocess.run(cmd, cwd=folder, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    params = done.stdout.split("params:", 1)[1].split("\n")[1:3]
    five = ("temporal_plateau", "correspondence_hks")
    models = "dirac,laplace,pointcloud,mlp,learned" if name in five else "dirac,laplace,pointcloud,mlp"
    assert [line.strip() for line in params] == ["seed: 0,1,2", f"model: {models}"]
    return done.stdout


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_medium_sweep_varies_model_and_training_seed_on_one_dataset_seeds_outermost(tmp_path):
    composed = _sweep_composition("temporal_medium", tmp_path)
    assert "experiment: medium" in composed
    medium = load_config(["experiment=medium", "seed=1"])
    assert (medium.trainer.max_steps, medium.model.width, medium.model.depth) == (3000, 64, 15)
    assert medium.data.seed == 0 and medium.seed == 1, "seeds vary training, not the test set"
    quick = load_config(["experiment=quick"])
    assert {k: medium.data[k] for k in ("train_sequences", "test_sequences", "val_fraction", "seed")} == {
        k: quick.data[k] for k in ("train_sequences", "test_sequences", "val_fraction", "seed")
    }, "medium reuses the quick data cache"


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_correspondence_seeds_sweep_runs_the_faust_layout_with_seeds_outermost(tmp_path):
    composed = _sweep_composition("correspondence_seeds", tmp_path)
    assert "experiment: quick" in composed and "task: correspondence" in composed
    # MPI-FAUST's layout in every family: 10 subjects in 10 poses, the last 2 subjects test.
    quick = load_config(["task=correspondence", "experiment=quick"])
    assert (quick.data.subjects, quick.data.poses, quick.data.test_subjects, quick.data.holdout) == (
        10,
        10,
        2,
        "subjects",
    )
    assert len(quick.data.shapes) == 3


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_hks_sweep_trains_the_five_models_on_heat_kernel_signatures_of_the_quick_data(tmp_path):
    composed = _sweep_composition("correspondence_hks", tmp_path)
    assert "experiment: quick" in composed and "task: correspondence" in composed
    assert "inputs: hks" in composed and "test_rotation: none" in composed


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_seeds_sweep_is_the_medium_sweep_at_1500_steps_with_seeds_outermost(tmp_path):
    composed = _sweep_composition("temporal_seeds", tmp_path)
    assert "experiment: medium" in composed
    assert "max_steps: 1500" in composed and "val_check_interval: 250" in composed
    medium = load_config(["experiment=medium"])
    assert "width: 64" in composed and medium.model.width == 64


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_slurm_sweep_composes_the_submitit_launcher(tmp_path):
    cmd = [
        sys.executable,
        "-m",
        "sn.run",
        "--config-dir",
        str(ROOT / "sweeps"),
        "--config-name",
        "temporal_models_slurm",
        "--cfg",
        "hydra",
    ]
    done = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "hydra_plugins.hydra_submitit_launcher.submitit_launcher.SlurmLauncher" in done.stdout
    assert "model: mlp,pointcloud,laplace,dirac" in done.stdout
    assert "gpus_per_node: 1" in done.stdout


# Dirac is slow-marked (31-40 s on 2 cores): keeps the default suite under 10 min.
@pytest.mark.parametrize("model", ["laplace", pytest.param("dirac", marks=pytest.mark.slow)])
def test_training_reduces_the_loss(tmp_path, cache_dir, model):
    cfg = load_config(
        [
            f"model={model}",
            "model.depth=4",
            "model.width=32",
            "experiment=smoke",
            f"data.cache_dir={cache_dir}",
            "trainer.max_steps=40",
            "schedule=constant",
        ]
    )
    train(cfg, tmp_path)
    losses = [e.value for e in _scalars(tmp_path, "loss/train")]
    assert len(losses) == 40
    assert sum(losses[-5:]) < 0.5 * sum(losses[:5])
    events = EventAccumulator(str(tmp_path))
    events.Reload()
    assert "lr-Adam" in events.Tags()["scalars"]


def test_a_run_with_loader_workers_prints_none_of_the_known_third_party_noise(tmp_path, cache_dir):
    # The three messages that every run printed: torch's CSR warnings from rebuilding the workers'
    # batches, Lightning's LeafSpec FutureWarning, and its litlogger tip.
    done = subprocess.run(
        [sys.executable, "-m", "sn.run", "task=temporal", "model=laplace", "experiment=smoke"]
        + ["model.depth=1", "model.width=8", "data.num_workers=2", f"data.cache_dir={cache_dir}"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    console = done.stdout + done.stderr
    for noise in ("Sparse CSR tensor support is in beta", "Sparse invariant checks", "LeafSpec", "litlogger"):
        assert noise not in console, noise
    [run] = (tmp_path / "outputs" / "temporal" / "laplace").iterdir()
    assert "litlogger" not in (run / "run.log").read_text()
    # It ends with the metric's mean and median, the no-learning rows on the same test, and what next.
    results = json.loads((run / "results.json").read_text())
    zero = results["no_learning"]["zero"]
    assert zero["label"] == "Zero motion" and zero["params"] == 0
    last = [line.split("] - ", 1)[-1] for line in done.stdout.strip().splitlines()[-8:]]
    assert last[0].startswith(f"temporal / laplace: test {results['test']['metric']}: mean ")
    assert f"median {results['test']['median']:.4g}" in last[0]
    mean, median = zero["test"]["mean"], zero["test"]["median"]
    assert last[1] == f"  no learning, Zero motion, on the same test: mean {mean:.4g}, median {median:.4g}"
    assert last[2].startswith("  no learning, Constant velocity, on the same test: mean ")
    assert last[3].startswith("  no learning, Free fall, each vertex stops at the ground, on the same test: mean ")
    assert last[4].startswith("  no learning, Free fall, the patch rests when it lands, on the same test: mean ")
    assert last[5].startswith("  next: tensorboard --logdir outputs")
    assert "--config-name temporal_models experiment=quick" in last[6] and "python -m sn.report" in last[7]


def test_the_no_learning_rows_are_computed_once_per_test_set(cache_dir, monkeypatch):
    from sn.tasks.temporal import TemporalPredictor
    from sn.config import build_data, build_task, load_config
    from sn.train import no_learning

    def prepared(*overrides):
        cfg = load_config(["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}", *overrides])
        task = build_task(cfg)
        datamodule = build_data(cfg, task)
        datamodule.prepare_data()
        datamodule.setup()
        return cfg, task, datamodule

    first = no_learning(*prepared())
    assert set(first) == {"zero", "constant_velocity", "vertex_fall", "patch_fall"}

    def computed_again(cls, datamodule):
        raise AssertionError("computed again")

    monkeypatch.setattr(TemporalPredictor, "no_learning_results", classmethod(computed_again))
    # Keys that change training only share the test set, and so the cached rows.
    assert no_learning(*prepared("data.val_fraction=0.25", "data.num_workers=0")) == first
    with pytest.raises(AssertionError, match="computed again"):
        no_learning(*prepared("data.test_sequences=5"))


def test_the_closing_lines_show_what_each_row_has():
    from sn.run import closing_lines

    # A classifier's: the nearest-descriptor row has an accuracy and no cross-entropy ("-").
    results = {
        "task": "classification",
        "model": "dirac",
        "test": {
            "metric": "cross-entropy",
            "mean": 0.51234,
            "median": 0.25,
            "std": 0.7,
            "count": 36,
            "terms": {"correct": {"mean": 0.8611, "median": 1.0}},
        },
        "no_learning": {
            "chance": {"label": "Chance", "test": {"mean": 1.0986, "terms": {"correct": {"mean": 1 / 3}}}},
            "nearest_descriptor": {
                "label": "Nearest D1 descriptor",
                "test": {"mean": "-", "terms": {"correct": {"mean": 0.5}}},
            },
        },
    }
    lines = closing_lines(results, "outputs/run")
    assert lines[0] == (
        "classification / dirac: test cross-entropy: mean 0.5123, median 0.25; correct 0.8611 (std 0.7, over 36 "
        "samples); in outputs/run/results.json"
    )
    assert lines[1] == "  no learning, Chance, on the same test: mean 1.099; correct 0.3333"
    assert lines[2] == "  no learning, Nearest D1 descriptor, on the same test: mean -; correct 0.5"
    assert "--config-name classification_models experiment=quick" in lines[4]


@pytest.mark.slow  # three sn.run processes on smoke data
@pytest.mark.parametrize("task", [task for task in task_names() if task != "temporal"])  # temporal: above
def test_every_other_tasks_run_ends_with_its_closing_lines(task, tmp_path, cache_dir):
    done = subprocess.run(
        [sys.executable, "-m", "sn.run", f"task={task}", "model=mlp", "experiment=smoke"]
        + ["model.depth=1", "model.width=8", f"data.cache_dir={cache_dir}"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0 and "Traceback" not in done.stderr, done.stderr[-3000:]
    [run] = (tmp_path / "outputs" / task / "mlp").iterdir()
    results = json.loads((run / "results.json").read_text())
    closing = [line.split("] - ", 1)[-1] for line in done.stdout.splitlines() if "] - " in line]
    start = next(i for i, line in enumerate(closing) if line.startswith(f"{task} / mlp: test "))
    rows = [line for line in closing[start + 1 :] if line.startswith("  no learning, ")]
    assert len(rows) == len(results["no_learning"]) and closing[-3].startswith("  next: tensorboard")


@pytest.mark.slow  # 10-77 s on 2 cores (a Hydra process or data generation): keeps the default suite under 10 min
def test_plateau_sweep_is_the_medium_sweep_trained_until_it_stops_with_seeds_outermost(tmp_path):
    composed = _sweep_composition("temporal_plateau", tmp_path)
    assert "experiment: medium" in composed and "schedule: plateau" in composed
    cfg = load_config(["experiment=medium", "schedule=plateau", "optimizer.lr=3e-3"])
    assert cfg.schedule._target_ == "sn.tasks.schedules.plateau"
    assert cfg.callbacks.stop_when_stopped_improving._target_ == "sn.tasks.stopping.StopWhenStoppedImproving"
    sweep = yaml.safe_load(composed)
    assert sweep["optimizer"]["lr"] == 0.003 and sweep["trainer"]["val_check_interval"] == 125
    # The cap keeps Dirac under 40 min; the stop's own floor, not trainer.min_steps (sn.tasks.stopping)
    assert sweep["trainer"]["max_steps"] == 6500 and "min_steps" not in sweep["trainer"]
    assert sweep["callbacks"]["stop_when_stopped_improving"]["min_steps"] == 4000
