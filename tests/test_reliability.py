"""Runs that fail loudly instead of losing or hiding work: non-finite metrics, run-folder
collisions."""
import json
import subprocess
import sys
from pathlib import Path

import pytest

from sn.train import load_config, train

ROOT = Path(__file__).resolve().parents[1]


def test_a_diverging_run_is_an_error_naming_the_step_and_writes_no_results(tmp_path, cache_dir):
    cfg = load_config(["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}",
                       "optimizer.lr=1e6"])
    with pytest.raises(FloatingPointError, match=r"(loss became|test metric is not finite).*(at step|after) \d+"):
        train(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()


def test_two_runs_started_together_get_their_own_folders(tmp_path, cache_dir):
    command = [sys.executable, "-m", "sn.run", "task=temporal", "model=mlp", "experiment=smoke",
               "model.depth=1", "model.width=8", f"data.cache_dir={cache_dir}"]
    runs = [subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
            for _ in range(2)]
    for run in runs:
        _, err = run.communicate(timeout=600)
        assert run.returncode == 0, err[-3000:]
    folders = sorted((tmp_path / "outputs" / "temporal" / "mlp").iterdir())
    assert len(folders) == 2
    for folder in folders:
        results = json.loads((folder / "results.json").read_text())
        assert results["output_dir"] == str(folder)
