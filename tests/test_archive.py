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
    kept = tmp_path / "kept"
    archive.main([str(sweep), str(kept)])
    assert "archived 2 runs" in capsys.readouterr().out

    source, copy = sweep / "seed=0,model=dirac", kept / "seed=0,model=dirac"
    assert not (copy / "checkpoints").exists()
    assert (copy / "results.json").read_text() == (source / "results.json").read_text()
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
    assert report.report([kept]) == report.report([sweep]).replace(str(sweep), str(kept))


def test_a_symbolic_link_in_a_run_folder_is_refused_and_an_archived_run_kept(tmp_path):
    sweep = tmp_path / "sweep"
    _run(sweep / "model=dirac", "dirac", 30.0)
    archive.archive(sweep, tmp_path / "kept")
    _run(tmp_path / "later" / "model=laplace", "laplace", 40.0)  # a later session's seed, beside it
    archive.archive(tmp_path / "later", tmp_path / "kept")
    assert sorted(path.name for path in (tmp_path / "kept").iterdir()) == ["model=dirac", "model=laplace"]
    with pytest.raises(RunFolderError, match="exists"):
        archive.archive(sweep, tmp_path / "kept")

    outside = tmp_path / "private.json"
    outside.write_text("{}")
    (sweep / "model=dirac" / "results.json").unlink()
    (sweep / "model=dirac" / "results.json").symlink_to(outside)
    with pytest.raises(RunFolderError, match="symbolic link"):
        archive.archive(sweep, tmp_path / "elsewhere")
