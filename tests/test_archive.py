"""sn.archive: a sweep's records, without its checkpoints and images, read by sn.report as the
sweep itself is; and a run folder's symbolic links are refused, not followed."""

import json

import numpy as np
import pytest
import yaml

from sn import archive, report
from sn.runs import RunFolderError


def _run(folder, model, mean):
    from torch.utils.tensorboard import SummaryWriter

    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump([f"model={model}", "seed=0"]))
    (folder / ".hydra" / "config.yaml").write_text(
        yaml.safe_dump({"task": {"_target_": "sn.tasks.temporal.TemporalPredictor"}})
    )
    results = {"task": "temporal", "model": model, "params": 10, "receptive_field": 8, "steps": 1000}
    results["test"] = {"mean": mean, "median": 2.0}
    (folder / "results.json").write_text(json.dumps(results))
    (folder / "checkpoints").mkdir()
    (folder / "checkpoints" / "step=1000.ckpt").write_bytes(b"\0" * 1000)
    writer = SummaryWriter(str(folder))
    rng = np.random.default_rng(len(model))
    for step in range(9, 1000, 10):
        writer.add_scalar("loss/train", 100.0 - 0.05 * step + rng.normal(), step)
    for step in (249, 499, 749, 999):
        writer.add_scalar("loss/validation", 90.0 - 0.01 * step, step)
        writer.add_scalar("loss/validation_median", 50.0 - 0.01 * step, step)
    writer.add_image("test_sequence_0", np.zeros((3, 64, 64), dtype=np.float32), 999)
    writer.close()


def test_an_archived_sweep_reports_as_the_sweep_does_without_checkpoints_or_images(tmp_path, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sweep = tmp_path / "sweep"
    for model, mean in (("dirac", 30.0), ("laplace", 40.0)):
        _run(sweep / f"seed=0,model={model}", model, mean)
    evaluation = sweep / "seed=0,model=dirac" / "evaluations" / "perturb=noise"
    evaluation.mkdir(parents=True)
    (evaluation / "results.json").write_text(json.dumps({"test": {"mean": 35.0}, "steps": 1000}))
    failed = sweep / "seed=0,model=mlp"
    (failed / ".hydra").mkdir(parents=True)
    (failed / ".hydra" / "overrides.yaml").write_text(yaml.safe_dump(["model=mlp", "seed=0"]))
    (failed / ".hydra" / "config.yaml").write_text(
        (sweep / "seed=0,model=dirac" / ".hydra" / "config.yaml").read_text()
    )
    (failed / "failed.json").write_text(json.dumps({"error": "ConfigError", "message": "a user error"}))
    kept = tmp_path / "kept"
    archive.main([str(sweep), str(kept)])
    assert "archived 3 runs" in capsys.readouterr().out

    source, copy = sweep / "seed=0,model=dirac", kept / "seed=0,model=dirac"
    assert not (copy / "checkpoints").exists()
    for name in (
        "results.json",
        ".hydra/config.yaml",
        ".hydra/overrides.yaml",
        "evaluations/perturb=noise/results.json",
    ):
        assert (copy / name).read_text() == (source / name).read_text()
    assert (kept / "seed=0,model=mlp" / "failed.json").read_text() == (failed / "failed.json").read_text()
    events = {}
    for folder in (source, copy):
        accumulator = EventAccumulator(str(folder), size_guidance={"scalars": 0, "images": 0})
        accumulator.Reload()
        tags = accumulator.Tags()
        events[folder] = (
            tags["images"],
            {tag: [(e.step, e.value, e.wall_time) for e in accumulator.Scalars(tag)] for tag in tags["scalars"]},
        )
    assert events[source][0] == ["test_sequence_0"] and events[copy][0] == []
    assert events[copy][1] == events[source][1] and len(events[copy][1]["loss/train"]) == 100
    table = report.report([sweep])
    assert "a user error" in table and "perturb=noise" in table
    assert report.report([kept]) == table.replace(str(sweep), str(kept))


def test_a_run_from_before_issue_36_keeps_the_curves_of_its_tensorboard_folder(tmp_path):
    sweep = tmp_path / "sweep"
    _run(sweep / "model=dirac", "dirac", 30.0)
    run = sweep / "model=dirac"
    (run / "tensorboard").mkdir()
    for path in run.glob("events.out.tfevents.*"):
        path.rename(run / "tensorboard" / path.name)
    archive.archive(sweep, tmp_path / "kept")
    assert report.logged_losses(tmp_path / "kept" / "model=dirac") == report.logged_losses(run)
    assert len(report.logged_losses(run)["training"]) == 100


def test_later_seeds_go_beside_earlier_ones_and_a_refusal_leaves_no_part_archive(tmp_path):
    _run(tmp_path / "first" / "seed=0,model=dirac", "dirac", 30.0)
    archive.archive(tmp_path / "first", tmp_path / "kept")
    later = tmp_path / "later"  # a later session's seed, whose run folders are named apart
    for model in ("dirac", "laplace"):
        _run(later / f"seed=1,model={model}", model, 50.0)
    archive.archive(later, tmp_path / "kept")
    assert sorted(path.name for path in (tmp_path / "kept").iterdir()) == [
        "seed=0,model=dirac",
        "seed=1,model=dirac",
        "seed=1,model=laplace",
    ]
    with pytest.raises(RunFolderError, match="already holds an archived run"):
        archive.archive(later, tmp_path / "kept")
    # Only the second run's folder is taken: the first, made before the refusal, is removed again.
    (tmp_path / "partly" / "seed=1,model=laplace").mkdir(parents=True)
    with pytest.raises(RunFolderError, match="already holds an archived run"):
        archive.archive(later, tmp_path / "partly")
    assert [path.name for path in (tmp_path / "partly").iterdir()] == ["seed=1,model=laplace"]
    archive.archive(later, tmp_path / "partly", force=True)
    assert (tmp_path / "partly" / "seed=1,model=dirac" / "results.json").is_file()


def test_run_folders_archived_one_at_a_time_go_beside_each_other_under_their_names(tmp_path):
    for model, mean in (("dirac", 30.0), ("laplace", 50.0)):
        _run(tmp_path / "sweep" / f"seed=0,model={model}", model, mean)
        archive.archive(tmp_path / "sweep" / f"seed=0,model={model}", tmp_path / "kept")
    assert sorted(path.name for path in (tmp_path / "kept").iterdir()) == ["seed=0,model=dirac", "seed=0,model=laplace"]
    table = report.report([tmp_path / "sweep"])
    assert report.report([tmp_path / "kept"]) == table.replace(str(tmp_path / "sweep"), str(tmp_path / "kept"))
    with pytest.raises(RunFolderError, match="already holds an archived run"):
        archive.archive(tmp_path / "sweep" / "seed=0,model=dirac", tmp_path / "kept")


def test_a_symbolic_link_in_a_run_folder_is_refused_before_anything_is_written(tmp_path):
    sweep = tmp_path / "sweep"
    _run(sweep / "model=dirac", "dirac", 30.0)
    outside = tmp_path / "private.json"
    outside.write_text("{}")
    run = sweep / "model=dirac"
    (run / "results.json").unlink()
    (run / "results.json").symlink_to(outside)
    with pytest.raises(RunFolderError, match="symbolic link"):
        archive.archive(sweep, tmp_path / "elsewhere")
    (run / "results.json").unlink()
    (run / "x.tfevents.other").symlink_to(outside)  # TensorBoard reads any file named *tfevents*
    with pytest.raises(RunFolderError, match="symbolic link"):
        archive.archive(sweep, tmp_path / "elsewhere")
    assert not (tmp_path / "elsewhere").exists()
