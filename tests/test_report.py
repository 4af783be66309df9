"""sn.report: tables from run folders, seeds pooled, failed and unfinished runs listed, figures."""

import json
import statistics

import numpy as np
import pytest
import yaml

from sn import report


TARGETS = {
    "temporal": "sn.tasks.temporal.TemporalPredictor",
    "correspondence": "sn.tasks.correspondence.SiameseCorrespondence",
}


def _run(folder, overrides, results=None, failure=None, task="temporal"):
    """A run folder as Hydra leaves it (its config reduced to the task's class), with results."""
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(overrides))
    (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump({"task": {"_target_": TARGETS[task]}}))
    if results:
        (folder / "results.json").write_text(json.dumps(results))
    if failure:
        (folder / "failed.json").write_text(json.dumps(failure))


def _results(task, model, mean, **extra):
    return {
        "task": task,
        "model": model,
        "params": 1000 + len(model),
        "receptive_field": None if model == "pointcloud" else 8,
        "test": {"mean": mean, "median": mean / 2, "terms": extra},
    }


def test_a_sweep_of_four_models_and_two_seeds_becomes_table_1(tmp_path, capsys):
    means = {}
    for k, model in enumerate(["dirac", "mlp", "laplace", "pointcloud"]):
        for seed in (0, 1):
            means.setdefault(model, []).append(10.0 * (k + 1) + 0.7 * seed)
            _run(
                tmp_path / f"model={model},seed={seed}",
                [f"model={model}", f"seed={seed}"],
                _results("temporal", model, means[model][-1]),
            )
    _run(
        tmp_path / "model=dirac,seed=2",
        ["model=dirac", "seed=2"],
        failure={"error": "FloatingPointError", "message": "training loss became nan at step 3"},
    )
    _run(tmp_path / "model=mlp,seed=2", ["model=mlp", "seed=2"])
    report.main([str(tmp_path)])
    table = (tmp_path / "table.md").read_text()
    assert table in capsys.readouterr().out
    rows = [line for line in table.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert [row.split(" | ")[0] for row in rows] == [
        "| MLP",
        "| PointCloud",
        "| Laplace",
        "| Dirac",
        "| Dirac (model=dirac,seed=2)",
        "| MLP (model=mlp,seed=2)",
    ]
    for row, model in zip(rows, ["mlp", "pointcloud", "laplace", "dirac"]):
        mean, std = statistics.fmean(means[model]), statistics.stdev(means[model])
        cells = row.strip("| ").split(" | ")
        assert cells[1] == ("-" if model == "pointcloud" else "8") and cells[2] == f"{1000 + len(model):,}"
        medians = [m / 2 for m in means[model]]
        assert cells[3] == f"{mean:.2f} ({std:.2f})"
        assert cells[4] == f"{statistics.fmean(medians):.2f} ({statistics.stdev(medians):.2f})" and cells[5] == "2"
    assert "failed: FloatingPointError: training loss became nan at step 3" in rows[4]
    assert "unfinished" in rows[5]


def test_correspondence_runs_give_their_columns_and_one_plot_of_curves(tmp_path):
    thresholds = np.linspace(0, 0.25, 101)
    for k, model in enumerate(["mlp", "dirac"]):
        terms = {"accuracy_0.05": {"mean": 0.5 + 0.3 * k}, "auc": {"mean": 0.6 + 0.2 * k}}
        results = _results("correspondence", model, 0.05 - 0.02 * k, **terms)
        results["test"]["curve"] = {
            "thresholds": thresholds.tolist(),
            "correct": np.minimum(1, thresholds * (8 + 8 * k)).tolist(),
        }
        _run(tmp_path / f"model={model}", [f"model={model}"], results, task="correspondence")
    text = report.report([tmp_path])
    # Runs from before the error over √area show "-" in its column, and one plot.
    assert "| MLP | 1,003 | 0.500 | 0.600 | 0.0500 | - | 1 |" in text
    assert "| Dirac | 1,005 | 0.800 | 0.800 | 0.0300 | - | 1 |" in text
    from matplotlib.image import imread

    image = imread(tmp_path / "correspondence_models.png")
    assert image.shape[:2] == (340, 460) and image[..., :3].std() > 0.05


def test_correspondence_runs_with_the_error_over_sqrt_area_give_it_and_its_curves(tmp_path):
    thresholds = np.linspace(0, 0.25, 101)
    for seed, error in enumerate((0.021, 0.025)):
        terms = {"accuracy_0.05": {"mean": 0.5}, "auc": {"mean": 0.6}, "geodesic_error_sqrt_area": {"mean": error}}
        results = _results("correspondence", "dirac", 0.03, **terms)
        for key, slope in (("curve", 8), ("curve_sqrt_area", 5)):
            results["test"][key] = {
                "thresholds": thresholds.tolist(),
                "correct": np.minimum(1, thresholds * slope).tolist(),
            }
        _run(tmp_path / f"seed={seed}", [f"seed={seed}"], results, task="correspondence")
    text = report.report([tmp_path])
    assert "| Dirac | 1,005 | 0.500 (0.000) | 0.600 (0.000) | 0.0300 (0.0000) | 2.30 (0.28) | 2 |" in text
    from matplotlib.image import imread

    image = imread(tmp_path / "correspondence_models.png")
    assert image.shape[:2] == (340, 920), "over the diameter and over √area, side by side"
    left, right = image[:, :460, :3], image[:, 460:, :3]
    assert np.abs(left - right).mean() > 0.005, "the two panels differ"


def test_a_folder_without_runs_is_an_error(tmp_path):
    with pytest.raises(SystemExit, match="no run folders"):
        report.report([tmp_path])


def _welch_by_hand(a, b):
    """Welch's t and its Welch-Satterthwaite degrees of freedom, two-sided p from Student's t."""
    from scipy.stats import t as student

    va, vb = statistics.variance(a) / len(a), statistics.variance(b) / len(b)
    t = (statistics.fmean(a) - statistics.fmean(b)) / (va + vb) ** 0.5
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1))
    return 2 * student.sf(abs(t), dof)


def test_adjacent_rows_are_tested_on_their_seeds_and_one_seed_rows_are_not(tmp_path):
    # MLP and PointCloud overlap across seeds; Laplace is far below PointCloud; Dirac has one seed.
    metrics = {"mlp": [10.0, 11.0, 12.5], "pointcloud": [10.5, 11.8, 12.0], "laplace": [5.0, 5.2, 4.9], "dirac": [4.0]}
    # The medians tell another story: PointCloud's sit apart from MLP's, Laplace's overlap PointCloud's.
    medians = {"mlp": [6.0, 6.1, 5.9], "pointcloud": [3.0, 3.1, 2.9], "laplace": [2.0, 3.5, 2.6], "dirac": [1.0]}
    for model, values in metrics.items():
        for seed, value in enumerate(values):
            results = _results("temporal", model, value)
            results["test"]["median"] = medians[model][seed]
            _run(tmp_path / f"model={model},seed={seed}", [f"model={model}", f"seed={seed}"], results)
    table = report.report([tmp_path])
    assert "| Seeds | Welch p vs row above | Welch p of the median vs row above |" in table
    rows = {
        line.split(" | ")[0][2:]: line.strip("| ").split(" | ")
        for line in table.splitlines()
        if line.startswith("| ") and "---" not in line and not line.startswith("| Model")
    }
    close = _welch_by_hand(metrics["mlp"], metrics["pointcloud"])
    far = _welch_by_hand(metrics["pointcloud"], metrics["laplace"])
    assert close > 0.05 and far < 0.05
    median_apart = _welch_by_hand(medians["mlp"], medians["pointcloud"])
    median_close = _welch_by_hand(medians["pointcloud"], medians["laplace"])
    assert median_apart < 0.05 and median_close > 0.05
    assert len(rows["MLP"]) == 6, "the first row has nothing above it"
    assert rows["PointCloud"][5:] == ["3", f"{close:.3f}, not separated", f"{median_apart:.3f}"]
    assert rows["Laplace"][5:] == ["3", f"{far:.3f}", f"{median_close:.3f}, not separated"]
    assert rows["Dirac"][5:] == ["1", "-", "-"]
    assert "Rows with one seed are not tested against their neighbours" in table

    three = tmp_path / "three"
    for model, values in list(metrics.items())[:3]:
        for seed, value in enumerate(values):
            _run(
                three / f"model={model},seed={seed}",
                [f"model={model}", f"seed={seed}"],
                _results("temporal", model, value),
            )
    assert '"not separated" marks p ≥ 0.05' in report.report([three])


def _log(folder, tag, points):
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(str(folder))
    for step, value in points:
        writer.add_scalar(tag, value, step)
    writer.close()


def test_each_run_says_whether_its_losses_still_fall_over_the_last_fifth(tmp_path):
    from scipy.stats import linregress

    rng = np.random.default_rng(0)
    train_steps = np.arange(9, 1000, 10)  # Lightning logs step s - 1 for the s-th step
    runs = {  # model: (slope, offset); the rising run's loss crosses zero, as a negative ELBO may
        "dirac": (-0.05, 100.0, "still falling"),
        "mlp": (0.0, 100.0, "no trend"),
        "pointcloud": (0.02, -18.0, "rising"),
        "laplace": (0.0, 100.0, "no trend"),  # whose median still falls by more than 5 %
    }
    for model, (slope, offset, _) in runs.items():
        folder = tmp_path / f"model={model}"
        _run(folder, [f"model={model}"], {**_results("temporal", model, 50.0), "steps": 1000})
        training = [(s, offset + slope * s + rng.normal(0, 0.5)) for s in train_steps]
        validation = [(s, offset + slope * s) for s in (249, 499, 749, 999)]
        if model == "pointcloud":  # a run from before issue 36: its tags and tensorboard/ subfolder
            _log(folder / "tensorboard", "train/loss", training)
            _log(folder / "tensorboard", "val/loss", validation)
            continue  # and from before the median was logged
        _log(folder, "loss/train", training)
        _log(folder, "loss/validation", validation)
        median_slope = -0.05 if model == "laplace" else -slope
        _log(folder, "loss/validation_median", [(s, offset / 2 + median_slope * s) for s in (249, 499, 749, 999)])
    # A resumed run logs its last validation again (the later value counts), and an earlier
    # attempt that went past the run's steps left a point that does not count.
    _log(tmp_path / "model=dirac", "loss/validation", [(999, 40.0), (1499, 1e6)])

    table = report.report([tmp_path])
    rows = {line.split(" | ")[0][2:]: line.strip("| ").split(" | ") for line in table.splitlines() if "(model=" in line}
    dirac = rows["Dirac (model=dirac)"]
    assert all(row[1] == "1000" for row in rows.values())
    # Validation from the last point before step 800 (the 750th step) to the end: two points.
    assert dirac[2] == "62.55 (750) / 40 (1000)"
    assert dirac[3] == f"{(40.0 - 62.55) / ((62.55 + 40.0) / 2):+.1%}"
    assert rows["MLP (model=mlp)"][3] == "+0.0%"
    # The median's change, from the same validations: it can rise while the mean falls.
    dirac_median = (50.0 + 0.05 * 749, 50.0 + 0.05 * 999)
    assert dirac[4] == f"{(dirac_median[1] - dirac_median[0]) / np.mean(dirac_median):+.1%}"
    assert rows["MLP (model=mlp)"][4] == "+0.0%"
    assert rows["PointCloud (model=pointcloud)"][4] == "-"
    # Training: only the points of the last fifth (steps 800 to 1000), their slope tested.
    late = train_steps + 1 >= 800
    for model, (_, _, verdict) in runs.items():
        row = rows[f"{report.model_label(model)} (model={model})"]
        steps, values = zip(*report.logged_losses(tmp_path / f"model={model}")["training"])
        steps, values = np.array(steps)[late], np.array(values)[late]
        slope, _ = np.polyfit(steps, values, 1)
        assert row[5] == f"{slope * (steps[-1] - steps[0]) / np.abs(values).mean():+.1%}"
        assert row[6] == f"{verdict} (p = {linregress(steps, values).pvalue:.2g})"
    # Stopped: no training trend and a median that moves by less than 5 % (the criterion).
    assert [rows[f"{report.model_label(m)} (model={m})"][7] for m in runs] == ["no", "yes", "-", "no"]
    assert "A ranking of runs that are still falling is provisional" in table


def _evaluation(run_folder, name, mean, steps, overrides=(), **record):
    folder = run_folder / report.EVALUATIONS / name
    folder.mkdir(parents=True)
    evaluation = {"run": str(run_folder), "name": name, "overrides": list(overrides), **record}
    (folder / "results.json").write_text(json.dumps({"steps": steps, "test": {"mean": mean}, "evaluation": evaluation}))


def test_the_robustness_table_names_each_configuration_and_compares_a_negative_metric_by_difference(tmp_path):
    for overrides, clean, evaluated in (
        (["model=dirac"], 2.0, 3.0),
        (["model=dirac", "trainer.precision=bf16-mixed"], -650.0, -690.0),
    ):
        folder = tmp_path / ",".join(overrides)
        _run(folder, overrides, {**_results("temporal", "dirac", clean), "steps": 10})
        _evaluation(folder, "recomputed-statistics-100", evaluated, 10, recomputed_statistics=100)
    table = report.report([tmp_path])
    lines = table[table.index("on other test data") :].splitlines()
    rows = {line.split(" | ")[0][2:]: line for line in lines if line.startswith("| Dirac")}
    # Two configurations of one model: the robustness rows say which is which, as the model table does.
    assert set(rows) == {"Dirac", "Dirac (trainer.precision=bf16-mixed)"}
    assert rows["Dirac"].endswith("| 3 (× 1.5, 1) |")
    # -690 against -650 is 40 lower: a ratio (1.06) would read as 6 % higher.
    assert rows["Dirac (trainer.precision=bf16-mixed)"].endswith("| -690 (-40, 1) |")


@pytest.mark.parametrize(
    "written, named",
    [
        ('{"model": "dirac", "params": 1, "test": {"mean": NaN, "median": 1}}', "NaN is no number"),
        ("[1, 2, 3]", "holds a JSON list, not the object sn writes"),
        ('{"params": 1, "test": {"mean": 1.0}}', "has no model"),
        ('{"model": "dirac", "params": 1, "test": {"mean": "low"}}', "are not all finite"),
        ('{"model": ["dirac"], "params": 1, "test": {"mean": 1.0}}', "its model is not a name"),
    ],
    ids=["nan", "list", "no-model", "text-mean", "model-list"],
)
def test_a_results_file_unlike_sns_is_listed_as_damaged_and_the_others_still_tabled(tmp_path, written, named):
    for seed in (0, 1):
        _run(tmp_path / f"seed={seed}", ["model=dirac", f"seed={seed}"], _results("temporal", "dirac", 10.0 + seed))
    _run(tmp_path / "seed=2", ["model=dirac", "seed=2"])
    (tmp_path / "seed=2" / "results.json").write_text(written)
    text = report.report([tmp_path])
    rows = [line for line in text.splitlines() if line.startswith("| Dirac")]
    assert rows[0].startswith("| Dirac | ") and rows[0].split(" | ")[5] == "2", rows
    assert "damaged" in rows[1] and named in rows[1] and str(tmp_path / "seed=2" / "results.json") in rows[1]


def test_the_no_learning_rows_come_from_what_the_runs_recorded_without_setting_up_their_data(tmp_path, monkeypatch):
    from sn.tasks.temporal import TemporalPredictor

    def refuse(datamodule):
        raise AssertionError("the no-learning rows were computed again")

    monkeypatch.setattr(TemporalPredictor, "no_learning_results", classmethod(lambda cls, dm: refuse(dm)))
    recorded = {
        name: {"label": label, "params": 0, "receptive_field": None, "test": {"mean": mean, "median": mean / 2}}
        for name, label, mean in (("zero", "Zero motion", 1306.45), ("constant_velocity", "Constant velocity", 1033.59))
    }
    data = {"_target_": "sn.data.temporal.TemporalDataModule", "test_sequences": 8, "cache_dir": str(tmp_path / "none")}
    for model in ("mlp", "dirac"):
        folder = tmp_path / f"model={model}"
        _run(folder, [f"model={model}"], {**_results("temporal", model, 50.0), "no_learning": recorded})
        config = yaml.safe_load((folder / ".hydra" / "config.yaml").read_text())
        (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump({**config, "data": data}))
    table = report.report([tmp_path])
    assert "| Zero motion, no learning | - | 0 | 1306.45 |" in table
    assert "| Constant velocity, no learning | - | 0 | 1033.59 |" in table
    # They predate the free falls: the table says so rather than setting up the data.
    assert "these runs predate 'Free fall, each vertex stops at the ground' and" in table
    assert not (tmp_path / "none").exists()


def test_position_runs_have_not_missed_the_signature_matcher_that_only_hks_runs_measure(tmp_path, monkeypatch):
    from sn.tasks.correspondence import SiameseCorrespondence

    monkeypatch.setattr(
        SiameseCorrespondence, "no_learning_results", classmethod(lambda cls, dm: pytest.fail("data was set up"))
    )
    recorded = {
        name: {"params": 0, "test": {"mean": mean, "terms": {"accuracy_0.05": {"mean": 0.1}, "auc": {"mean": 0.2}}}}
        for name, mean in (("random", 0.35), ("nearest_position", 0.13), ("aligned_nearest_position", 0.05))
    }
    data = {"_target_": "sn.data.correspondence.CorrespondenceDataModule", "cache_dir": str(tmp_path / "none")}
    terms = {"accuracy_0.05": {"mean": 0.5}, "auc": {"mean": 0.6}}
    folder = tmp_path / "model=dirac"
    results = {**_results("correspondence", "dirac", 0.03, **terms), "no_learning": recorded}
    _run(folder, ["model=dirac"], results, task="correspondence")
    config = yaml.safe_load((folder / ".hydra" / "config.yaml").read_text())
    (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump({**config, "data": data}))
    table = report.report([tmp_path])
    assert "| Nearest position, no learning | 0 | 0.100 | 0.200 | 0.1300 | - |" in table
    assert "No rows" not in table and "predate" not in table


def test_runs_on_the_old_and_the_new_fall_stiffness_get_no_shared_no_learning_rows(tmp_path, monkeypatch):
    """A run config from before the stiffness default moved holds an empty data.simulation (FallParams'
    0.01); one after it holds ym 1.0. They test on different data, so the table gives neither's
    no-learning rows and says why, without setting up any data."""
    from sn.tasks.temporal import TemporalPredictor

    monkeypatch.setattr(
        TemporalPredictor, "no_learning_results", classmethod(lambda cls, dm: pytest.fail("data was set up"))
    )
    for mean, name, simulation in ((50.0, "old", {}), (40.0, "new", {"ym": 1.0})):
        folder = tmp_path / f"seed=0,data={name}"
        _run(folder, ["model=mlp"], _results("temporal", "mlp", mean))
        config = yaml.safe_load((folder / ".hydra" / "config.yaml").read_text())
        data = {"_target_": "sn.data.temporal.TemporalDataModule", "test_sequences": 8, "simulation": simulation}
        (folder / ".hydra" / "config.yaml").write_text(yaml.safe_dump({**config, "data": data}))
    table = report.report([tmp_path])
    assert "No rows for the predictors that need no learning: the runs' test data differ in data.simulation" in table


def test_runs_that_differ_only_in_how_they_were_shown_or_run_pool_into_one_row(tmp_path):
    shown = ["trainer.enable_progress_bar=False", "threads=1", "hydra.run.dir=elsewhere"]
    for seed, extra in enumerate(shown):
        overrides = [f"seed={seed}", "model=dirac", extra]
        _run(tmp_path / f"seed={seed}", overrides, _results("temporal", "dirac", 20.0 + seed))
    _run(tmp_path / "lr", ["seed=0", "model=dirac", "optimizer.lr=0.003"], _results("temporal", "dirac", 9.0))
    rows = [line for line in report.report([tmp_path]).splitlines() if line.startswith("| Dirac")]
    assert [row.split(" | ")[0] for row in rows] == ["| Dirac", "| Dirac (optimizer.lr=0.003)"]
    assert rows[0].split(" | ")[5] == "3"  # three seeds, one configuration


def test_a_cell_is_taken_over_the_runs_that_recorded_its_value_and_says_how_many_did():
    from sn.report import table_cell
    from sn.tasks.capabilities import Column

    column = Column("error", lambda r: r, digits=1)
    assert table_cell([1.0, 3.0], column) == "2.0 (1.4)"
    assert table_cell([1.0, None, 3.0], column) == "2.0 (1.4) [2 of 3 runs]"
    assert table_cell([None, 5.0], column) == "5.0 [1 of 2 runs]"
    assert table_cell([None, None], column) == "-"
