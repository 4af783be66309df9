"""The tests take their task and model lists from the registries (the conf/task and conf/model
groups, sn.config.task_names and model_names), so that a new task or model is tested without
editing a test file; and every registered task keeps the Task core and the capabilities it
declares (sn.tasks.capabilities)."""

import inspect
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hydra.utils import get_class

from sn.errors import ConfigError
from sn.tasks.base import Task
from sn.tasks.capabilities import CAPABILITIES, Diagnoses, Exports, NoLearning, require
from sn.config import load_config, model_names, task_names

ROOT = Path(__file__).resolve().parent.parent
# Files whose tests are parametrised by every model or every task (tests/test_stability.py also
# studies every model, in a loop over model_names() inside its tests, which collection cannot show).
COVER_EVERY_MODEL = [
    "test_tasks.py",
    "test_precision.py",
    "test_cuda.py",
    "test_norms.py",
    "test_models.py",
    "test_nn.py",
]
COVER_EVERY_TASK = [
    "test_tasks.py",
    "test_precision.py",
    "test_cuda.py",
    "test_trust.py",
    "test_registries.py",
    "test_run.py",
    "test_house.py",
]


@pytest.mark.slow  # 15-40 s on 2 cores: pytest collects the whole suite in a subprocess
def test_a_new_model_and_a_new_task_are_collected_without_editing_a_test(tmp_path):
    # A copy of the package whose config groups hold one more model and one more task (sn.conf is
    # the package's conf folder, so the copy's own conf is the one it reads).
    shutil.copytree(ROOT / "sn", tmp_path / "sn", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "conf", tmp_path / "sn" / "conf", ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copytree(ROOT / "tests", tmp_path / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    conf = tmp_path / "sn" / "conf"
    (conf / "model" / "probe.yaml").write_text(
        "_target_: sn.nn.SurfaceNetwork\n_partial_: true\nname: probe\npattern: [laplace, average]\n"
        "depth: 15\nwidth: 128\n"
    )
    shutil.copy(conf / "task" / "temporal.yaml", conf / "task" / "probe.yaml")
    done = subprocess.run(
        [sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "tests"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    collected = [line for line in done.stdout.splitlines() if "::" in line]
    for name in COVER_EVERY_MODEL:
        assert any(line.startswith(f"tests/{name}::") and "probe" in line for line in collected), name
    for name in COVER_EVERY_TASK:
        assert any(line.startswith(f"tests/{name}::") and "[probe" in line for line in collected), name
    # The copy read its own groups: the real ones hold no probe.
    assert "probe" not in model_names() and "probe" not in task_names()


def _task_class(task: str) -> type:
    return get_class(load_config([f"task={task}"]).task._target_)


@pytest.mark.parametrize("task", task_names())
def test_every_task_keeps_the_core_and_the_capabilities_it_declares(task):
    kind = _task_class(task)
    assert issubclass(kind, Task) and not inspect.isabstract(kind), inspect.getmembers(kind, inspect.isabstract)
    assert isinstance(kind.name, str) and isinstance(kind.metric, str) and kind.metric
    if issubclass(kind, NoLearning):
        assert kind.no_learning and all(len(entry) == 2 for entry in kind.no_learning.values())
    declared = [capability for capability in CAPABILITIES if issubclass(kind, capability)]
    for capability in CAPABILITIES:
        if capability not in declared:
            with pytest.raises(ConfigError, match=capability.__name__):
                require(kind, capability)


def test_a_task_that_declares_a_capability_without_its_members_cannot_be_built():
    from sn.tasks.temporal import TemporalPredictor

    class Incomplete(Task, Exports):
        name, metric = "incomplete", "none"

        def loss(self, batch):
            return batch

    with pytest.raises(TypeError, match="export"):
        Incomplete(model={}, optimizer={}, schedule={})
    with pytest.raises(ConfigError, match=r"sn.diagnose: the vae task \(HeightFieldVAE\) does not offer Diagnoses"):
        require(_task_class("vae"), Diagnoses)
    require(TemporalPredictor, Diagnoses)


@pytest.mark.parametrize("task", task_names())
def test_every_data_module_builds_its_splits_through_the_base_class(task):
    from sn.data.module import MeshDataModule

    kind = get_class(load_config([f"task={task}"]).data._target_)
    assert issubclass(kind, MeshDataModule) and "build_datasets" in vars(kind)
    assert "setup" not in vars(kind), "MeshDataModule.setup builds the splits once and stores their mesh fields"
    assert "val_fraction" in kind.TRAINING_ONLY_KEYS and len(set(kind.TRAINING_ONLY_KEYS)) == len(
        kind.TRAINING_ONLY_KEYS
    )
