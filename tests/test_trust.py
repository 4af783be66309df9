"""Trust in what a run folder holds: checkpoints that cannot run code, run folders that stay
inside outputs/."""

import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from sn import predict
from sn.errors import ConfigError, UserError
from sn.checkpoints import CHECKPOINT, CheckpointError
from sn.config import build_data, load_config, task_names
from sn.names import safe_path_part
from sn.train import train

ROOT = Path(__file__).resolve().parents[1]
# The smallest temporal run of this file's tests (its data in the shared smoke cache).
SMOKE_MLP = ["task=temporal", "model=mlp", "experiment=smoke", "model.depth=1", "model.width=8"]


class _WritesMarker:
    """Unpickling this runs code: it writes a marker file."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return exec, (f"open({self.marker!r}, 'w').write('ran')",)


@pytest.fixture(scope="module")
def crafted_run(tmp_path_factory, cache_dir):
    """A real temporal smoke run whose checkpoint was then given an object that runs code when
    unpickled; and the marker file that code would write."""
    from omegaconf import OmegaConf

    folder = tmp_path_factory.mktemp("crafted")
    cfg = load_config(
        [
            *SMOKE_MLP,
            f"data.cache_dir={cache_dir}",
        ]
    )
    (folder / ".hydra").mkdir()
    (folder / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    (folder / ".hydra" / "overrides.yaml").write_text("- model=mlp\n")
    train(cfg, folder)
    checkpoint = folder / CHECKPOINT
    saved = torch.load(checkpoint, weights_only=True)
    marker = folder / "marker"
    saved["payload"] = _WritesMarker(marker)
    torch.save(saved, checkpoint)
    # The file is truly malicious: the unrestricted unpickler runs its code.
    torch.load(checkpoint, weights_only=False)
    assert marker.read_text() == "ran"
    marker.unlink()
    return folder, marker


def test_a_crafted_checkpoint_is_refused_by_predict_resume_and_report(crafted_run, tmp_path, cache_dir):
    folder, marker = crafted_run
    with pytest.raises(CheckpointError, match=f"{folder / CHECKPOINT} cannot be read as a checkpoint") as refused:
        predict.predict(folder)
    # It says what the file is, and never points at torch's unsafe loader.
    assert "holds objects that sn never writes" in str(refused.value) and "weights_only" not in str(refused.value)
    cfg = load_config(
        [
            *SMOKE_MLP,
            f"data.cache_dir={cache_dir}",
            f"resume={folder / CHECKPOINT}",
        ]
    )
    with pytest.raises(CheckpointError, match="cannot be read as a checkpoint"):
        train(cfg, tmp_path / "resumed")
    from sn.report import report

    text = report([folder])
    assert "damaged" in text and str(folder / CHECKPOINT) in text
    assert not marker.exists(), "no entry point ran the checkpoint's code"
    out = subprocess.run([sys.executable, "-m", "sn.predict", str(folder)], capture_output=True, text=True, cwd=ROOT)
    assert out.returncode == 1 and out.stderr.startswith("error: ") and "Traceback" not in out.stderr
    assert not marker.exists()


def test_config_values_in_the_run_folder_cannot_leave_outputs(tmp_path):
    assert safe_path_part("../../../escape") == ".._.._.._escape"
    assert safe_path_part("..") == "_" and safe_path_part("dirac") == "dirac"
    work = tmp_path / "a" / "b" / "c"
    work.mkdir(parents=True)
    # The model name is no model, so the run stops at once, after Hydra made its folder.
    subprocess.run(
        [sys.executable, "-m", "sn.run", "task=temporal", "experiment=smoke", "model.name=../../../escape"],
        capture_output=True,
        text=True,
        cwd=work,
    )
    assert not list(tmp_path.rglob("escape")), "nothing outside outputs/"
    [made] = (work / "outputs" / "temporal").iterdir()
    assert made.name == ".._.._.._escape"


def _sn_run(cwd, *overrides):
    return subprocess.run([sys.executable, "-m", "sn.run", *overrides], cwd=cwd, capture_output=True, text=True)


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_a_resume_in_place_keeps_the_runs_config_and_history(tmp_path, cache_dir):
    smoke = [*SMOKE_MLP, f"data.cache_dir={cache_dir}"]
    first = _sn_run(tmp_path, *smoke)
    assert first.returncode == 0, first.stderr[-2000:]
    [run] = (tmp_path / "outputs" / "temporal" / "mlp").iterdir()
    hydra = run / ".hydra"
    saved = {p.name: p.read_bytes() for p in hydra.glob("*.yaml")}
    results = (run / "results.json").read_bytes()

    changed = _sn_run(tmp_path, *smoke, f"resume={run}", "data.batch_size=2")
    assert changed.returncode == 1 and "Traceback" not in changed.stderr
    assert "data.batch_size (4 -> 2)" in changed.stderr and f"resume={run / CHECKPOINT}" in changed.stderr
    assert {p.name: p.read_bytes() for p in hydra.glob("*.yaml")} == saved, "the run's own config stays"
    assert (run / "results.json").read_bytes() == results and not (run / "failed.json").exists()
    assert json_error(hydra / "resume-1" / "failed.json") == "ConfigError"

    longer = _sn_run(tmp_path, *smoke, f"resume={run}", "trainer.max_steps=6")
    assert longer.returncode == 0, longer.stderr[-2000:]
    assert {p.name: p.read_bytes() for p in hydra.glob("*.yaml")} == saved
    assert "trainer.max_steps=6" in (hydra / "resume-2" / "overrides.yaml").read_text()
    assert __import__("json").loads((run / "results.json").read_text())["steps"] == 6

    # A truncated checkpoint is named, and the run's own files stay as they were.
    checkpoint = run / CHECKPOINT
    checkpoint.write_bytes(checkpoint.read_bytes()[:1000])
    results = (run / "results.json").read_bytes()
    truncated = _sn_run(tmp_path, *smoke, f"resume={run}")
    assert truncated.returncode == 1 and "Traceback" not in truncated.stderr
    assert f"{checkpoint} cannot be read as a checkpoint" in truncated.stderr
    assert {p.name: p.read_bytes() for p in hydra.glob("*.yaml")} == saved
    assert (run / "results.json").read_bytes() == results and not (run / "failed.json").exists()
    predicted = subprocess.run([sys.executable, "-m", "sn.predict", str(run)], capture_output=True, text=True, cwd=ROOT)
    assert predicted.returncode == 1 and "Traceback" not in predicted.stderr
    assert predicted.stderr.startswith(f"error: {checkpoint} cannot be read as a checkpoint")

    # sn.report lists the run as damaged and still writes its table.
    (run / "results.json").write_text("{not json")
    from sn.report import report

    text = report([run])
    assert "damaged" in text and str(run / "results.json") in text and (run / "table.md").is_file()


def json_error(path: Path) -> str:
    return __import__("json").loads(path.read_text())["error"]


def test_predictions_never_overwrite_an_earlier_call(tmp_path, cache_dir):
    from omegaconf import OmegaConf

    cfg = load_config(
        [
            "task=correspondence",
            "model=mlp",
            "experiment=smoke",
            "model.depth=1",
            "model.width=8",
            f"data.cache_dir={cache_dir}",
        ]
    )
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    train(cfg, run)
    import trimesh

    for name, level in (("a", 2), ("b", 1), ("c", 1)):
        trimesh.creation.icosphere(subdivisions=level).export(tmp_path / f"{name}.off")
    first = predict.predict(run, meshes=[tmp_path / "a.off", tmp_path / "b.off"])
    second = predict.predict(run, meshes=[tmp_path / "a.off", tmp_path / "c.off"])
    assert first[0].parent.name == "mesh_a+b" and second[0].parent.name == "mesh_a+c"
    assert all(p.is_file() for p in first + second)
    from sn.errors import ConfigError

    with pytest.raises(ConfigError, match="mesh_a\\+b already holds predictions; pass --force"):
        predict.predict(run, meshes=[tmp_path / "a.off", tmp_path / "b.off"])
    assert predict.predict(run, meshes=[tmp_path / "a.off", tmp_path / "b.off"], force=True) == first


def test_generation_workers_end_when_their_parent_is_killed(tmp_path):
    import os
    import signal
    import time

    script = tmp_path / "generate.py"
    script.write_text(
        "import time\n"
        "from sn.data.generation import GenerationPool\n"
        "if __name__ == '__main__':\n"
        "    with GenerationPool(2) as pool:\n"
        "        pool.map(time.sleep, [60] * 4, desc='sleeping')\n"
    )
    parent = subprocess.Popen([sys.executable, str(script)], cwd=ROOT, stderr=subprocess.DEVNULL)

    def children() -> list[int]:
        found = []
        for stat in Path("/proc").glob("[0-9]*/stat"):
            try:
                fields = stat.read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == parent.pid:
                found.append(int(stat.parent.name))
        return found

    deadline = time.time() + 60
    while len(children()) < 3 and time.time() < deadline:
        time.sleep(0.2)
    workers = children()  # the two workers and multiprocessing's resource tracker
    commands = [Path(f"/proc/{pid}/cmdline").read_bytes() for pid in workers]
    assert len(workers) == 3 and sum(b"resource_tracker" in c for c in commands) == 1, commands
    time.sleep(2)
    os.kill(parent.pid, signal.SIGKILL)
    parent.wait()
    # The workers die with it (PR_SET_PDEATHSIG), and the resource tracker once its pipe closes.
    deadline = time.time() + 3
    while (
        any(
            Path(f"/proc/{pid}").exists() and "Z" not in Path(f"/proc/{pid}/stat").read_text().split()[2]
            for pid in workers
        )
        and time.time() < deadline
    ):
        time.sleep(0.2)
    alive = [
        pid
        for pid in workers
        if Path(f"/proc/{pid}").exists() and Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    ]
    assert not alive, f"orphaned workers {alive}"


@pytest.mark.slow  # an sn.run process generating data from an empty cache
def test_a_sigterm_during_data_generation_is_recorded_as_during_training(tmp_path):
    import signal
    import time

    err = tmp_path / "stderr.txt"
    with open(err, "w") as stderr:
        run = subprocess.Popen(
            [sys.executable, "-m", "sn.run", "task=temporal", "model=mlp", "experiment=smoke"]
            + [f"data.cache_dir={tmp_path / 'cache'}", "trainer.enable_progress_bar=false"],
            cwd=tmp_path,
            stdout=subprocess.DEVNULL,
            stderr=stderr,
        )
        deadline = time.time() + 120
        while "Seed set" not in err.read_text() and time.time() < deadline:
            time.sleep(0.2)
        time.sleep(2)  # into the data generation (sources, then patches: tens of seconds from empty)
        assert run.poll() is None, err.read_text()[-2000:]
        run.send_signal(signal.SIGTERM)
        assert run.wait(timeout=60) == 128 + signal.SIGTERM
    lines = [line for line in err.read_text().splitlines() if line.strip()]
    assert "Traceback" not in err.read_text() and lines[-1].startswith("error: SIGTERM (signal 15) before training")
    [folder] = (tmp_path / "outputs" / "temporal" / "mlp").iterdir()
    assert json_error(folder / "failed.json") == "TerminatedBeforeTraining"
    assert "ERROR] - TerminatedBeforeTraining: SIGTERM" in (folder / "run.log").read_text()


def test_obj_files_with_odd_bytes_and_triangle_soups_load(tmp_path):
    import numpy as np
    import trimesh

    from sn.geometry.mesh import load_mesh

    sphere = trimesh.creation.icosphere(subdivisions=1)
    lines = [f"v {x} {y} {z}" for x, y, z in sphere.vertices]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in sphere.faces]
    (tmp_path / "odd.obj").write_bytes(b"# made by caf\xe9 tools\n" + "\n".join(lines).encode() + b"\n")
    V, F = load_mesh(tmp_path / "odd.obj")
    assert V.shape == (42, 3) and F.shape == (80, 3)
    soup = sphere.vertices[sphere.faces].reshape(-1, 3)
    lines = [f"v {x} {y} {z}" for x, y, z in soup] + [f"f {3 * k + 1} {3 * k + 2} {3 * k + 3}" for k in range(80)]
    (tmp_path / "soup.obj").write_text("\n".join(lines) + "\n")
    V, F = load_mesh(tmp_path / "soup.obj")
    assert V.shape == (42, 3) and F.shape == (80, 3), "welded into one surface"
    np.testing.assert_allclose(np.sort(V, axis=0), np.sort(sphere.vertices, axis=0), atol=1e-6)


def _scaled_mesh(folder: Path) -> Path:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=2)
    sphere.vertices *= 1e160
    (folder / "huge").mkdir()
    for name in ("huge", "huge2"):
        sphere.export(folder / "huge" / f"{name}.off")
    return folder / "huge" / "huge.off"


# Each user error of issue 19's list, the config key or file its one message must name.
USER_ERRORS = [
    (["data.batch_size=abc"], "data.batch_size='abc' is not of type int"),
    (["trainer.max_steps=abc"], "trainer.max_steps=abc"),
    (["+data.batchsize=4"], "data.batchsize is not a setting of data"),
    (["+data.patch.ring=12"], "data.patch: unknown keys ['ring']"),
    (["data.source_edge_length=0"], "data.source_edge_length=0"),
    (["data.train_sequences=0"], "data.train_sequences=0"),
    (["data.train_sequences=-5"], "data.train_sequences=-5"),
    (["+data.simulation.gravity=0"], "data.simulation.gravity=0"),
    (["resume={tmp}"], "resume={tmp}: the folder holds no checkpoints/last.ckpt"),
    (["data.source_folder={tmp}/huge", "data.train_sources=[huge]", "data.test_sources=[huge2]"], "huge.off"),
    (["optimizer.lr=1e30"], "became"),
    (["trainer.precision=bf16-true"], "trainer.precision=bf16-true: sn trains in 32-true or bf16-mixed"),
]


@pytest.mark.slow  # nine sn.run processes, about a minute: keeps the default suite under 10 minutes on 2 cores
@pytest.mark.parametrize("overrides, named", USER_ERRORS, ids=[o[0] for o, _ in USER_ERRORS])
def test_user_errors_print_one_message_naming_the_key_or_file(tmp_path, cache_dir, overrides, named):
    _scaled_mesh(tmp_path)
    overrides = [o.format(tmp=tmp_path) for o in overrides]
    done = _sn_run(
        tmp_path, "task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}", *overrides
    )
    # Lightning's start-up lines (seed, accelerators, its tip) and the data generation's progress
    # bars (where this test is the first to fill the cache) aside.
    lightning = ("Seed set to", "GPU available", "TPU available", "💡 Tip", "`Trainer(")
    lines = [
        line
        for line in done.stderr.splitlines()
        if line.strip() and not line.startswith(lightning) and not re.search(r"\d+%\|", line)
    ]
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    assert len(lines) == 1 and lines[0].startswith("error: ") and named.format(tmp=tmp_path) in lines[0], lines


def test_a_vae_given_a_mesh_that_is_no_height_field_names_the_file(tmp_path, cache_dir):
    import trimesh
    from sn.geometry.mesh import MeshError

    run = _one_step_run("vae", tmp_path, cache_dir)
    trimesh.creation.icosphere(subdivisions=2).export(tmp_path / "ball.off")
    with pytest.raises(MeshError, match=r"ball.off: not a height field over the x-y plane"):
        predict.predict(run, meshes=[tmp_path / "ball.off"])


def test_predict_refuses_a_temporal_mesh_far_from_the_training_scale(tmp_path, cache_dir):
    from sn.geometry.mesh import write_mesh

    run = _one_step_run("temporal", tmp_path, cache_dir)
    cfg, task = predict.load_run(run)[:2]
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    patch = datamodule.datasets["test"][0]
    write_mesh(tmp_path / "patch.ply", patch["last_frame"], patch["faces"])
    write_mesh(tmp_path / "huge.ply", patch["last_frame"] * 1e12, patch["faces"])
    assert len(predict.predict(run, meshes=[tmp_path / "patch.ply"])) == 40
    with pytest.raises(
        ConfigError,
        match=r"huge.ply: mean edge length .* more than 2x outside what the model was "
        r"trained on; rescale the mesh, or pass --force",
    ):
        predict.predict(run, meshes=[tmp_path / "huge.ply"])
    assert not (run / "predictions" / "mesh_huge").exists()
    assert len(predict.predict(run, meshes=[tmp_path / "huge.ply"], force=True)) == 40


def _one_step_run(task: str, tmp_path, cache_dir) -> Path:
    """A smoke run of `task` (MLP) trained for one step, in its own run folder."""
    from omegaconf import OmegaConf

    cfg = load_config(
        [
            f"task={task}",
            "model=mlp",
            "experiment=smoke",
            "model.depth=1",
            "model.width=8",
            f"data.cache_dir={cache_dir}",
            "trainer.max_steps=1",
        ]
    )
    run = tmp_path / "run"
    (run / ".hydra").mkdir(parents=True)
    (run / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    train(cfg, run)
    return run


# A run folder's other files, crafted: its config, its links, two commands at once.


@pytest.fixture(scope="module")
def shared_run(tmp_path_factory, cache_dir):
    """A temporal smoke run, as someone else's shared run folder would hold it."""
    from conftest import smoke_run

    overrides = SMOKE_MLP
    return smoke_run(tmp_path_factory.mktemp("shared") / "run", overrides, cache_dir)


def _copy(run: Path, to: Path) -> Path:
    import shutil

    shutil.copytree(run, to, ignore=shutil.ignore_patterns("evaluations", "predictions"))
    return to


def _crafted(run: Path, to: Path, edit) -> Path:
    """A copy of `run` whose .hydra/config.yaml is changed by `edit(config dict)`."""
    import yaml

    copy = _copy(run, to)
    config = copy / ".hydra" / "config.yaml"
    node = yaml.safe_load(config.read_text())
    edit(node)
    config.write_text(yaml.safe_dump(node))
    return copy


def _checksum(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def _sn(module: str, *args, cwd=ROOT):
    return subprocess.run(
        [sys.executable, "-m", f"sn.{module}", *map(str, args)], cwd=cwd, capture_output=True, text=True
    )


def test_a_crafted_target_in_a_run_config_is_refused_before_it_is_built(shared_run, tmp_path):
    from sn.evaluate import evaluate_run
    from sn.report import report
    from sn.runs import RunFolderError

    victim = tmp_path / "victim.txt"
    victim.write_text("keep me\n")
    kept = _checksum(victim)
    writes_npy = _crafted(
        shared_run,
        tmp_path / "npy",
        lambda c: c.update(data={"_target_": "numpy.save", "file": str(tmp_path / "marker.npy"), "arr": [1, 2, 3]}),
    )
    with pytest.raises(RunFolderError, match=r"data\._target_ is 'numpy.save', which is not one of sn's own"):
        predict.predict(writes_npy)
    empties = _crafted(
        shared_run,
        tmp_path / "open",
        lambda c: c.update(data={"_target_": "builtins.open", "file": str(victim), "mode": "w"}),
    )
    with pytest.raises(RunFolderError, match=r"builtins\.open"):
        evaluate_run(empties, [])
    # Deeper down, and as an interpolation: every _target_ is compared as text.
    nested = _crafted(
        shared_run,
        tmp_path / "nested",
        lambda c: c["model"].update(extra={"_target_": "io.FileIO", "file": str(victim), "mode": "w"}),
    )
    with pytest.raises(RunFolderError, match=r"model\.extra\._target_ is 'io.FileIO'"):
        predict.load_run(nested)
    interpolated = _crafted(shared_run, tmp_path / "interp", lambda c: c["data"].update(_target_="${oc.env:TARGET}"))
    with pytest.raises(RunFolderError, match=r"data\._target_ is '\$\{oc.env:TARGET\}'"):
        predict.load_run(interpolated)
    # sn.report builds the no-learning rows from a run's data config: refused there too, with the reason.
    text = report([_crafted(shared_run, tmp_path / "report" / "run", lambda c: c["data"].update(_target_="io.FileIO"))])
    assert "runs of no known task" in text and "data._target_ is 'io.FileIO', which is not one of sn's own" in text
    assert _checksum(victim) == kept and not list(tmp_path.rglob("marker*"))
    out = _sn("predict", writes_npy, "--sample", "0")
    assert out.returncode == 1 and out.stderr.startswith("error: ") and "Traceback" not in out.stderr, out.stderr
    assert not list(tmp_path.rglob("marker*"))


def test_sn_report_never_imports_a_task_module_that_a_run_config_names(shared_run, tmp_path, monkeypatch):
    from sn.report import report

    modules = tmp_path / "modules"
    modules.mkdir()
    marker = tmp_path / "imported"
    (modules / "planted_task.py").write_text(f"open({str(marker)!r}, 'w').write('ran')\nclass Task: pass\n")
    monkeypatch.syspath_prepend(str(modules))
    run = _crafted(shared_run, tmp_path / "sweep" / "run", lambda c: c["task"].update(_target_="planted_task.Task"))
    text = report([run.parent])
    assert "task._target_ is 'planted_task.Task', which is not one of sn's own classes" in text
    assert "runs of no known task" in text and not marker.exists()


def test_a_users_own_callback_in_a_run_config_does_not_stop_its_evaluation(shared_run, tmp_path):
    from sn.evaluate import evaluate_run

    own = _crafted(
        shared_run,
        tmp_path / "own",
        lambda c: c.setdefault("callbacks", {}).update(mine={"_target_": "mypackage.Mine"}),
    )
    path = evaluate_run(own, [])
    assert (
        __import__("json").loads(path.read_text())["test"]
        == __import__("json").loads((own / "results.json").read_text())["test"]
    )


@pytest.mark.parametrize(
    "content, named",
    [
        (b"\xff\xfe\x00garbage: [", "cannot be read as YAML"),
        (b"", "is empty"),
        (b"- a\n- list\n", "holds a list, not a config"),
        (b"seed: 0\n", "has no task group"),
    ],
    ids=["garbage", "empty", "list", "no-task"],
)
def test_a_damaged_run_config_is_one_message_naming_the_file(shared_run, tmp_path, content, named):
    copy = _copy(shared_run, tmp_path / "damaged")
    (copy / ".hydra" / "config.yaml").write_bytes(content)
    from sn.runs import RunFolderError

    with pytest.raises(RunFolderError, match=f"{copy / '.hydra' / 'config.yaml'} {named}"):
        predict.load_run(copy)


def test_links_in_a_run_folder_never_redirect_a_write(shared_run, tmp_path, cache_dir):
    import os

    from sn.evaluate import evaluate_run
    from sn.runs import RunFolderError

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    victim = tmp_path / "victim.json"
    victim.write_text('{"keep": true}\n')
    kept = _checksum(victim)

    linked = _copy(shared_run, tmp_path / "linked")
    os.symlink(elsewhere, linked / "evaluations")
    os.symlink(elsewhere, linked / "predictions")
    with pytest.raises(RunFolderError, match=f"{linked / 'evaluations'} is a symbolic link"):
        evaluate_run(linked, [])
    with pytest.raises(RunFolderError, match=f"{linked / 'predictions'} is a symbolic link"):
        predict.predict(linked)
    # A link planted inside an earlier prediction: --force removes the link, never writes through it.
    planted = _copy(shared_run, tmp_path / "planted")
    for path in predict.predict(planted):
        path.unlink()
        os.symlink(victim, path)
    written = predict.predict(planted, force=True)
    assert written and not any(p.is_symlink() for p in written)
    assert not list(elsewhere.iterdir()) and _checksum(victim) == kept

    # resume= in place writes results.json, run.log and checkpoints into the folder: refused.
    resumed = _copy(shared_run, tmp_path / "resumed")
    (resumed / "results.json").unlink()
    os.symlink(victim, resumed / "results.json")
    cfg = load_config(
        [
            *SMOKE_MLP,
            f"data.cache_dir={cache_dir}",
            f"resume={resumed}",
            "trainer.max_steps=6",
        ]
    )
    with pytest.raises(ConfigError, match=f"{resumed / 'results.json'} is a symbolic link"):
        train(cfg, tmp_path / "new")
    assert _checksum(victim) == kept


def test_two_evaluations_of_the_same_name_at_once_refuse_one(shared_run, tmp_path):
    from sn.evaluate import evaluate_run
    from sn.runs import RunFolderError, claim_folder

    run = _copy(shared_run, tmp_path / "run")
    # What the first command holds while it evaluates: its folder, claimed before any work.
    claim_folder(run, Path("evaluations") / "as-trained", False, "an evaluation")
    with pytest.raises(RunFolderError, match="already holds an evaluation"):
        evaluate_run(run, [])
    # Two processes at once: one writes, the other is refused, whichever order they reach the folder in.
    other = _copy(shared_run, tmp_path / "other")
    started = [
        subprocess.Popen(
            [sys.executable, "-m", "sn.evaluate", str(other)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(2)
    ]
    done = [(p.wait(timeout=300), p.stderr.read()) for p in started]
    assert sorted(code for code, _ in done) == [0, 1], done
    refused = next(err for code, err in done if code == 1)
    assert "already holds an evaluation" in refused or "made by another command" in refused
    assert (other / "evaluations" / "as-trained" / "results.json").is_file()


def test_a_failed_evaluation_leaves_no_folder_behind(shared_run, tmp_path):
    from sn.evaluate import evaluate_run, parse_overrides

    run = _copy(shared_run, tmp_path / "run")
    [combination] = parse_overrides(["data.test_sources=[no_such_mesh]"])
    with pytest.raises(UserError, match="mesh 'no_such_mesh' is not among"):
        evaluate_run(run, combination)
    assert not list((run / "evaluations").iterdir())


def test_a_resume_must_train_on_and_its_wall_time_covers_every_segment(shared_run, tmp_path, cache_dir):
    import json

    run = _copy(shared_run, tmp_path / "run")
    first = json.loads((run / "results.json").read_text())
    resume = [*SMOKE_MLP, f"data.cache_dir={cache_dir}", f"resume={run}"]
    results = (run / "results.json").read_bytes()
    for steps in (first["steps"] - 1, first["steps"]):
        with pytest.raises(ConfigError, match=f"is at step {first['steps']}, so trainer.max_steps={steps} trains no"):
            train(load_config([*resume, f"trainer.max_steps={steps}"]), run)
    assert (run / "results.json").read_bytes() == results
    import time

    before = torch.load(run / CHECKPOINT, weights_only=True)["callbacks"]["WallClock"]["wall_s"]
    # results.json rounds wall_s to 0.01 s (sn/train.py, train); rounding is monotone, so the checkpoint's
    # clock, rounded alike, is at most the whole run's.
    assert 0 < round(before, 2) <= first["wall_s"]
    started = time.perf_counter()
    longer = train(load_config([*resume, f"trainer.max_steps={first['steps'] + 2}"]), run)
    second = time.perf_counter() - started
    assert longer["steps"] == first["steps"] + 2
    # The first segment's clock (up to its last checkpoint) goes on: more than this segment alone took.
    assert second < longer["wall_s"] <= before + second


@pytest.mark.parametrize("precision", ["bogus", "64-true", "bf16-true", "16-mixed"])
def test_a_precision_that_sn_does_not_run_in_is_refused_before_anything_runs(precision, tmp_path, cache_dir):
    cfg = load_config(["task=temporal", "model=mlp", "experiment=smoke", f"trainer.precision={precision}"])
    with pytest.raises(ConfigError, match=f"trainer.precision={precision}: sn trains in 32-true or bf16-mixed"):
        train(cfg, tmp_path / "run")
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize("task", task_names())
def test_a_negative_data_seed_is_refused_naming_the_key(task, tmp_path):
    cfg = load_config([f"task={task}", "model=mlp", "experiment=smoke", "data.seed=-1"])
    with pytest.raises(ConfigError, match="data.seed=-1: give a seed of 0 or more"):
        train(cfg, tmp_path / "run")


def test_a_checkpoint_of_another_task_is_refused_by_resume_naming_a_weight(shared_run, tmp_path):
    cfg = load_config(
        [
            "task=correspondence",
            "model=mlp",
            "experiment=smoke",
            "model.depth=1",
            "model.width=8",
            f"resume={shared_run / CHECKPOINT}",
            "trainer.max_steps=6",
        ]
    )
    with pytest.raises(
        ConfigError, match=r"holds the network of another task or task settings than task=correspondence"
    ):
        train(cfg, tmp_path / "run")


def test_a_sweep_whose_runs_fail_on_user_errors_runs_each_and_ends_with_one_line(tmp_path):
    done = _sn_run(tmp_path, "--multirun", "task=temporal", "experiment=smoke", "model=dirac", "model.width=6,7")
    assert done.returncode == 1 and "Traceback" not in done.stderr, done.stderr[-3000:]
    errors = [line for line in done.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 3 and all("must be a multiple of 4" in line for line in errors[:2])
    assert errors[2].startswith("error: 2 of the sweep's 2 runs failed (model.width=6, model.width=7)")
    [sweep] = (tmp_path / "outputs" / "temporal" / "multirun").iterdir()
    assert json_error(sweep / "model.width=6" / "failed.json") == json_error(sweep / "model.width=7" / "failed.json")


def test_prediction_folders_of_long_mesh_names_are_shortened_by_a_hash(shared_run, tmp_path):
    from sn.geometry.mesh import write_mesh
    from sn.names import MAX_RUN_NAME

    run = _copy(shared_run, tmp_path / "run")
    cfg, task = predict.load_run(run)[:2]
    datamodule = build_data(cfg, task)
    datamodule.prepare_data()
    datamodule.setup()
    patch = datamodule.datasets["test"][0]
    meshes = [write_mesh(tmp_path / f"{letter * 240}.ply", patch["last_frame"], patch["faces"]) for letter in "ab"]
    written = predict.predict(run, meshes=meshes)
    [folder] = {path.parent for path in written}
    assert folder.parent == run / "predictions" and len(folder.name) == MAX_RUN_NAME
    other = predict.predict(run, meshes=meshes[::-1])
    assert {path.parent for path in other} != {folder}, "another name, another folder"


def test_a_cache_dir_that_is_a_file_is_refused_naming_the_key(tmp_path):
    (tmp_path / "cache").write_text("mine\n")
    cfg = load_config(["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={tmp_path / 'cache'}"])
    with pytest.raises(ConfigError, match=f"data.cache_dir={tmp_path / 'cache'} is a file; give a folder"):
        train(cfg, tmp_path / "run")
    assert (tmp_path / "cache").read_text() == "mine\n"


def test_predict_out_that_is_a_file_is_refused_naming_it(shared_run, tmp_path):
    (tmp_path / "taken").write_text("mine\n")
    with pytest.raises(ConfigError, match=f"{tmp_path / 'taken'} is a file, not a folder"):
        predict.predict(shared_run, out=tmp_path / "taken")
    assert (tmp_path / "taken").read_text() == "mine\n"


# Issue 46: resolvers, links, copies, interrupted evaluations, the printed resume command.

# Each payload of a resolver that builds a node, put into a data key of a shared run's config: the text
# holds no _target_, the resolved config does. {watched} is a folder watched for new files.
RESOLVER_PAYLOADS = {
    "oc.create-numpy.save": "${{oc.create:'{{_target_: numpy.save, file: {watched}/PWNED.npy, arr: [1]}}'}}",
    "oc.create-open": "${{oc.create:'{{_target_: builtins.open, file: {victim}, mode: w}}'}}",
    "oc.create-os.system": "${{oc.create:'{{_target_: os.system, command: touch {watched}/PWNED}}'}}",
    "oc.decode": "${{oc.decode:'{{_target_: numpy.save, file: {watched}/PWNED.npy, arr: [1]}}'}}",
    "unknown": "${{nosuch:{watched}}}",
}


@pytest.fixture
def victim_and_watched(tmp_path):
    """A victim file and a watched folder; the test checks both at its end."""
    victim, watched = tmp_path / "victim.txt", tmp_path / "watched"
    victim.write_text("keep me\n")
    watched.mkdir()
    kept = _checksum(victim)
    yield victim, watched
    assert _checksum(victim) == kept and not list(watched.iterdir()) and not list(tmp_path.rglob("PWNED*"))


def _with_payload(run: Path, to: Path, payload: str, victim: Path, watched: Path) -> Path:
    text = RESOLVER_PAYLOADS[payload].format(victim=victim, watched=watched)
    return _crafted(run, to, lambda c: c["data"].update(simulation=text))


@pytest.mark.parametrize("payload", sorted(RESOLVER_PAYLOADS))
def test_a_resolver_in_a_run_config_is_refused_by_every_reading_command(
    payload, shared_run, tmp_path, victim_and_watched
):
    from sn import probe, stability
    from sn.evaluate import evaluate_run
    from sn.report import report
    from sn.runs import RunFolderError

    victim, watched = victim_and_watched
    resolver = payload.split("-")[0] if payload != "unknown" else "nosuch"
    run = _with_payload(shared_run, tmp_path / "sweep" / "run", payload, victim, watched)
    refused = f"data.simulation calls the resolver '{resolver}', which sn's own configs never use"
    for command in (
        lambda: evaluate_run(run, []),
        lambda: predict.predict(run),
        lambda: probe.check_runs([run]),
    ):
        with pytest.raises(RunFolderError, match=refused):
            command()
    with pytest.raises(UserError, match=refused):  # sn.stability names each run it skips
        stability.run_studies([run.parent], [], 1, 1, 0)
    assert refused in report([run.parent]) and not (run / "evaluations").exists()


@pytest.mark.slow  # six commands a payload, each its own process: about 3 minutes on 2 cores
@pytest.mark.parametrize("payload", sorted(RESOLVER_PAYLOADS))
def test_every_command_refuses_each_resolver_payload_in_one_line_and_writes_nothing(
    payload, shared_run, tmp_path, victim_and_watched
):
    victim, watched = victim_and_watched
    run = _with_payload(shared_run, tmp_path / "sweep" / "run", payload, victim, watched)
    for args in (
        ("evaluate", run),
        ("evaluate", "--sweep", run.parent),
        ("predict", run),
        ("probe", run),
        ("stability", "--runs", run, "--meshes", "1", "--inits", "1", "--out", tmp_path / "stability"),
    ):
        done = _sn(*args)
        assert done.returncode == 1 and "Traceback" not in done.stderr, (args, done.stderr[-2000:])
        lines = done.stderr.strip().splitlines()
        if "--sweep" in args:  # each refused run's line, then the sweep's count of them
            assert lines[-1] == "error: 1 of the 1 runs refused (above)", (args, done.stderr)
            lines = lines[:-1]
        assert "which sn's own configs never use" in lines[-1], (args, done.stderr)
    shown = _sn("report", run.parent)  # the table, without the run, then the one line
    assert shown.returncode == 1 and "which sn's own configs never use" in shown.stdout, shown.stderr[-2000:]
    assert shown.stderr.strip().splitlines()[-1].startswith("error: a run was left out, its config refused: ")


# Interpolations that only resolution makes, so no resolver is called in the text: an escaped one,
# and one joined from two plain values. Building the node (Hydra resolves it again) would run it.
MADE_BY_RESOLUTION = {
    "escaped-numpy.save": lambda c, victim, watched: c["data"].update(
        simulation=f"\\${{oc.create:'{{_target_: numpy.save, file: {watched}/PWNED.npy, arr: [1]}}'}}"
    ),
    "escaped-open": lambda c, victim, watched: c["data"].update(
        simulation=f"\\${{oc.create:'{{_target_: builtins.open, file: {victim}, mode: w}}'}}"
    ),
    "joined": lambda c, victim, watched: c.update(
        dollar="$",
        rest=f"{{oc.create:'{{_target_: numpy.save, file: {watched}/PWNED.npy, arr: [1]}}'}}",
        data={**c["data"], "simulation": "${dollar}${rest}"},
    ),
}


@pytest.mark.parametrize("payload", sorted(MADE_BY_RESOLUTION))
def test_an_interpolation_that_resolution_makes_is_refused_by_every_command(
    payload, shared_run, tmp_path, victim_and_watched
):
    from sn import probe, stability
    from sn.evaluate import evaluate_run
    from sn.report import report
    from sn.resume import resume_config
    from sn.runs import RunFolderError

    victim, watched = victim_and_watched
    run = _hydra_made(
        _crafted(shared_run, tmp_path / "sweep" / "run", lambda c: MADE_BY_RESOLUTION[payload](c, victim, watched)),
        SMOKE_CHOICES,
    )
    refused = r"data\.simulation is \"?'?\$\{oc\.create:.* once resolved, an interpolation made by resolution"
    for command in (
        lambda: evaluate_run(run, []),
        lambda: predict.predict(run),
        lambda: probe.check_runs([run]),
        lambda: resume_config(run, load_config([f"resume={run}"]), [f"resume={run}"], SMOKE_CHOICES),
    ):
        with pytest.raises(RunFolderError, match=refused):
            command()
    with pytest.raises(UserError, match=refused):
        stability.run_studies([run.parent], [], 1, 1, 0)
    assert "once resolved, an interpolation made by resolution" in report([run.parent])
    assert not (run / "evaluations").exists()


def test_a_run_configs_targets_are_checked_again_once_resolved(shared_run, tmp_path, monkeypatch, victim_and_watched):
    """Were a resolver allowed that builds nodes, the resolved config's targets are still checked."""
    import sn.runs
    from sn.runs import RunFolderError

    victim, watched = victim_and_watched
    run = _with_payload(shared_run, tmp_path / "run", "oc.create-numpy.save", victim, watched)
    monkeypatch.setattr(sn.runs, "project_resolvers", lambda: frozenset({"oc.create"}))
    with pytest.raises(RunFolderError, match=r"data\.simulation\._target_ is 'numpy.save' once resolved"):
        predict.load_run(run)


def test_the_write_helper_refuses_a_link_at_its_target_or_on_its_way_and_leaves_no_temporary_file(tmp_path):
    import os

    from sn.runs import RunFolderError, write_file

    top, elsewhere = tmp_path / "top", tmp_path / "elsewhere"
    elsewhere.mkdir()
    victim = elsewhere / "victim"
    victim.write_text("keep")
    assert write_file(top, "a/b.txt", "one").read_text() == "one"
    assert write_file(top, "a/b.txt", b"two").read_text() == "two"  # replaced whole
    os.symlink(victim, top / "a" / "link.txt")
    with pytest.raises(RunFolderError, match=r"link\.txt is a symbolic link; sn never writes through one"):
        write_file(top, "a/link.txt", "x")
    os.symlink(elsewhere, top / "linked")
    with pytest.raises(RunFolderError, match="linked is a symbolic link"):
        write_file(top, "linked/new.txt", "x")
    assert victim.read_text() == "keep" and sorted(p.name for p in elsewhere.iterdir()) == ["victim"]
    assert sorted(p.name for p in (top / "a").iterdir()) == ["b.txt", "link.txt"]


def _sweep_of(run: Path, sweep: Path, *names: str) -> Path:
    for name in names:
        _copy(run, sweep / name)
    return sweep


def test_sn_report_writes_no_table_or_figure_through_a_link(shared_run, tmp_path, victim_and_watched):
    import os

    from sn.report import report
    from sn.runs import RunFolderError

    victim, watched = victim_and_watched
    sweep = _sweep_of(shared_run, tmp_path / "sweep", "seed=0")
    os.symlink(victim, sweep / "table.md")
    with pytest.raises(RunFolderError, match=f"{sweep / 'table.md'} is a symbolic link"):
        report([sweep])
    assert not (sweep / "temporal_models.png").exists()  # nothing written where one target is a link
    (sweep / "table.md").unlink()
    os.symlink(watched / "figure.png", sweep / "temporal_models.png")  # a link to a file yet to be made
    with pytest.raises(RunFolderError, match="temporal_models.png is a symbolic link"):
        report([sweep])


@pytest.mark.slow  # an sn.report process
def test_sn_report_prints_its_table_where_it_cannot_write_it(shared_run, tmp_path, victim_and_watched):
    import os

    victim, _ = victim_and_watched
    sweep = _sweep_of(shared_run, tmp_path / "sweep", "seed=0")
    os.symlink(victim, sweep / "table.md")
    done = _sn("report", sweep)
    assert done.returncode == 1 and "Traceback" not in done.stderr and "| MLP" in done.stdout, done.stderr[-2000:]
    assert done.stderr.strip().splitlines()[-1].startswith("error: the table above is not written: ")


def test_a_destination_that_is_or_passes_a_link_is_refused_by_archive_predict_and_stability(
    shared_run, tmp_path, victim_and_watched
):
    import argparse
    import os

    from sn import stability
    from sn.archive import archive
    from sn.runs import RunFolderError

    _, watched = victim_and_watched
    sweep = _sweep_of(shared_run, tmp_path / "sweep", "seed=0")
    link = tmp_path / "link"
    os.symlink(watched, link)
    for dest in (link, link / "below"):
        with pytest.raises(RunFolderError, match=f"DEST {dest}: {link} is a symbolic link"):
            archive(sweep, dest)
        with pytest.raises(RunFolderError, match=f"--out {dest}: {link} is a symbolic link"):
            predict.predict(sweep / "seed=0", out=dest)
        flags = argparse.Namespace(meshes=1, inits=1, draws=1, depth=1, width=8, vertices=200, threads=None)
        with pytest.raises(RunFolderError, match=f"--out {dest}: {link} is a symbolic link"):
            stability.check_flags(argparse.Namespace(**vars(flags), out=str(dest)))


def test_an_archive_inside_its_sweep_is_refused_and_a_copied_run_is_counted_once(shared_run, tmp_path, capsys):
    from sn.archive import archive
    from sn.report import report
    from sn.runs import RunFolderError

    from conftest import first_table_rows

    sweep = _sweep_of(shared_run, tmp_path / "sweep", "seed=0")
    with pytest.raises(RunFolderError, match="lies inside"):
        archive(sweep, sweep / "model=mlp" / "arch")
    with pytest.raises(RunFolderError, match="lies inside"):
        archive(sweep / "seed=0", sweep / "seed=0" / "arch")
    alone = first_table_rows(report([sweep]))
    # An archive kept inside the sweep (moved there, or made by an sn before this check), and the
    # sweep given twice: each run still counts once, and the report says which folders were copies.
    archive(sweep, tmp_path / "arch")
    (tmp_path / "arch").rename(sweep / "arch")
    text = report([sweep, sweep])
    assert first_table_rows(text) == alone
    assert f"Counted once: {sweep / 'arch' / 'seed=0'} holds a copy of {sweep / 'seed=0'}" in text
    # Archiving that sweep again skips the copy.
    kept = archive(sweep, tmp_path / "again")
    assert [run.name for run, _ in kept] == ["seed=0"] and "skipped, a copy of" in capsys.readouterr().out


def _config_folder(folder: Path, overrides: list[str]) -> Path:
    """A folder holding only the .hydra/config.yaml of `overrides`: what sn.probe checks before probing."""
    from omegaconf import OmegaConf

    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(load_config(overrides)))
    return folder


def test_sn_probe_checks_every_run_before_it_probes_any(tmp_path, monkeypatch, capsys):
    import shutil

    from sn import probe

    small = ["experiment=smoke", "model.depth=3", "model.width=8"]
    learned = _config_folder(tmp_path / "learned", ["task=temporal", "model=learned", *small])
    other_task = _config_folder(tmp_path / "corr", ["task=correspondence", "model=learned", *small])
    unlearned = _config_folder(tmp_path / "dirac", ["task=temporal", "model=dirac", *small])
    (learned / "results.json").write_text('{"steps": 4}')
    copy = tmp_path / "copy"
    shutil.copytree(learned, copy)
    monkeypatch.setattr(probe, "probe", lambda *a: pytest.fail("probed before every run was checked"))
    for runs, named in (
        ([learned, learned], f"{learned} is given twice"),
        ([learned, copy], f"{copy} holds a copy of {learned} (the same results.json)"),
        ([learned, tmp_path / "x" / ".." / "learned"], "is given twice"),
        ([learned, other_task], "the runs are of different tasks"),
        ([learned, unlearned], f"{unlearned}: its network (dirac) has no learned block"),
        ([learned, "--batches", "2"], "--batches 2: the probe fits on half the test batches"),
    ):
        with pytest.raises(SystemExit):
            probe.main([str(r) for r in runs])
        err = capsys.readouterr().err
        assert err.startswith("error: ") and named in err and err.count("\n") == 1, err


def test_a_probe_fit_with_too_few_samples_gives_no_score_and_says_so():
    from sn.probe import COMPARISONS, MIN_ROWS_PER_REGRESSOR, block_scores, probe_table

    rng = torch.Generator().manual_seed(0)
    linear = torch.randn(4, 4, generator=rng, dtype=torch.float64)  # the one map from a to the output

    def batch(rows: int, width: int = 4) -> dict:
        a = torch.randn(rows, width, generator=rng, dtype=torch.float64)
        return {
            "a": a,
            "[a, Δa]": torch.cat([a, torch.randn(rows, width, generator=rng, dtype=torch.float64)], dim=1),
            "vertices": a @ linear,
            "D_adj D a": torch.randn(rows, 4 * width, generator=rng, dtype=torch.float64),
            "faces": torch.randn(rows, 4 * width, generator=rng, dtype=torch.float64),
            "D a": torch.randn(rows, 4 * width, generator=rng, dtype=torch.float64),
        }

    enough = block_scores([batch(2000), batch(2000)])
    assert enough["vertices ~ a"] == pytest.approx(1.0) and not enough["too_few"]
    few = block_scores([batch(MIN_ROWS_PER_REGRESSOR * 5), batch(100)])  # 5 coefficients' worth
    assert few["vertices ~ a"] is not None and few["faces ~ D a"] is None  # 17 coefficients
    assert few["too_few"]["faces ~ D a"] == "50 rows for 17 coefficients"
    report = {"run": "r", "steps": 1, "batches": 2}
    report |= {when: [{"backbone": 0, "block": 0, **few}] for when in ("initial", "trained")}
    table = probe_table([report])
    assert "too few -> too few" in table and "the fit had too few samples to mean anything" in table
    assert len(COMPARISONS) == 4


def test_an_interrupted_evaluation_is_reclaimed_and_a_finished_one_kept(shared_run, tmp_path, capsys):
    from sn.evaluate import evaluate_run
    from sn.runs import RunFolderError

    run = _copy(shared_run, tmp_path / "run")
    (run / "evaluations" / "as-trained").mkdir(parents=True)  # what a killed evaluation leaves
    path = evaluate_run(run, [])
    assert path.is_file() and f"reclaimed {run / 'evaluations' / 'as-trained'}" in capsys.readouterr().err
    with pytest.raises(RunFolderError, match="already holds an evaluation; pass --force"):
        evaluate_run(run, [])
    assert path.is_file()


@pytest.mark.slow  # two sn.evaluate processes a signal, killed mid-way
@pytest.mark.parametrize("signal_name", ["SIGTERM", "SIGKILL"])
def test_an_evaluation_killed_mid_way_does_not_block_the_next(signal_name, shared_run, tmp_path):
    import signal
    import time

    run = _copy(shared_run, tmp_path / "run")
    command = [sys.executable, "-m", "sn.evaluate", str(run), "--recomputed-statistics", "3000"]
    started = subprocess.Popen(command, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    folder = run / "evaluations" / "recomputed-statistics-3000"
    deadline = time.monotonic() + 120
    while not folder.is_dir() and time.monotonic() < deadline and started.poll() is None:
        time.sleep(0.05)
    assert folder.is_dir() and started.poll() is None, started.communicate()
    started.send_signal(getattr(signal, signal_name))
    _, err = started.communicate(timeout=60)
    assert started.returncode != 0 and "Traceback" not in err, err
    again = _sn("evaluate", run, "--recomputed-statistics", "3000")
    assert again.returncode == 0, again.stderr[-2000:]
    assert (folder / "results.json").is_file()


def _hydra_made(run: Path, choices: dict) -> Path:
    """`run` with the .hydra/hydra.yaml of its config choices, as Hydra writes it."""
    import yaml

    (run / ".hydra" / "hydra.yaml").write_text(yaml.safe_dump({"hydra": {"runtime": {"choices": choices}}}))
    return run


SMOKE_CHOICES = {"task": "temporal", "model": "mlp", "experiment": "smoke"}


def test_a_resume_in_place_takes_the_runs_own_config_and_refuses_any_other_change(shared_run, tmp_path, cache_dir):
    from sn.resume import resume_config
    from sn.runs import RunFolderError

    run = _hydra_made(_copy(shared_run, tmp_path / "run"), SMOKE_CHOICES)
    typed = [f"resume={run}", "trainer.max_steps=9"]
    composed = load_config(typed)  # the default task, model and experiment: not the run's
    cfg = resume_config(run, composed, typed, {"task": "temporal", "model": "dirac", "experiment": "paper"})
    assert cfg.model.name == "mlp" and cfg.trainer.max_steps == 9 and cfg.resume == str(run)
    assert cfg.data == load_config([*SMOKE_MLP, f"data.cache_dir={cache_dir}"]).data
    # The run's own choices and values typed again are no change; anything else is refused, named.
    again = [*SMOKE_MLP, f"resume={run}"]
    assert resume_config(run, load_config(again), again, SMOKE_CHOICES).model == cfg.model
    for typed, choices, named in (
        (
            ["task=temporal", "model=dirac", "experiment=smoke"],
            {**SMOKE_CHOICES, "model": "dirac"},
            "model (mlp -> dirac)",
        ),
        ([*SMOKE_MLP, "model.width=16"], SMOKE_CHOICES, "model.width (8 -> 16)"),
    ):
        typed = [*typed, f"resume={run}"]
        with pytest.raises(ConfigError, match=r"differs in " + named.replace("(", r"\(").replace(")", r"\)")):
            resume_config(run, load_config(typed), typed, choices)
    # Precise BatchNorm's batches may change (results.json records each setting); a run from before
    # precise BatchNorm goes on with sn's own.
    typed = [*SMOKE_MLP, "callbacks.precise_batchnorm.final_batches=5", f"resume={run}"]
    assert resume_config(run, load_config(typed), typed, SMOKE_CHOICES).callbacks.precise_batchnorm.final_batches == 5
    older = _hydra_made(
        _crafted(shared_run, tmp_path / "older", lambda c: c["callbacks"].pop("precise_batchnorm")), SMOKE_CHOICES
    )
    typed = [f"resume={older}"]
    resumed = resume_config(older, load_config(typed), typed, SMOKE_CHOICES)
    assert resumed.callbacks.precise_batchnorm == load_config([]).callbacks.precise_batchnorm
    # The run's own config is untrusted input there too: a resolver, or a callback of nobody's package.
    crafted = _hydra_made(
        _crafted(shared_run, tmp_path / "crafted", lambda c: c["data"].update(simulation="${oc.create:'{}'}")),
        SMOKE_CHOICES,
    )
    with pytest.raises(RunFolderError, match="calls the resolver 'oc.create'"):
        resume_config(crafted, composed, [f"resume={crafted}"], SMOKE_CHOICES)
    theirs = _hydra_made(
        _crafted(shared_run, tmp_path / "theirs", lambda c: c["callbacks"].update(x={"_target_": "os.system"})),
        SMOKE_CHOICES,
    )
    with pytest.raises(RunFolderError, match=r"callbacks\.x\._target_ is 'os.system'"):
        resume_config(theirs, composed, [f"resume={theirs}"], SMOKE_CHOICES)


@pytest.mark.parametrize(
    "folder", ["/runs/a", "/runs/model=dirac", "/my runs/seed=0,model=mlp", "/o'neil/$HOME/a=b", "/a\\b=c\\"]
)
def test_the_printed_resume_command_gives_sn_run_the_folder_whatever_its_name(folder):
    import shlex

    from hydra.core.override_parser.overrides_parser import OverridesParser

    from sn.resume import resume_command

    words = shlex.split(resume_command(Path(folder)))
    assert words[:3] == ["python", "-m", "sn.run"] and len(words) == 4
    [override] = OverridesParser.create().parse_overrides(words[3:])
    assert override.key_or_group == "resume" and override.value() == folder


@pytest.mark.slow  # three sn.run processes of 60 smoke steps: about a minute on 2 cores
def test_the_resume_command_printed_on_sigterm_alone_finishes_the_run_as_if_never_stopped(tmp_path, cache_dir):
    import json
    import shlex
    import signal
    import time

    from sn.report import logged_losses

    run_args = [*SMOKE_MLP, f"data.cache_dir={cache_dir}", "trainer.max_steps=60", "checkpoint_every_n_steps=5"]
    whole = _sn_run(tmp_path, *run_args, "threads=1", f"hydra.run.dir={tmp_path / 'whole'}")
    assert whole.returncode == 0, whole.stderr[-2000:]
    run = tmp_path / "stopped"
    started = subprocess.Popen(
        [sys.executable, "-m", "sn.run", *run_args, "threads=1", f"hydra.run.dir={run}"],
        cwd=tmp_path,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (run / CHECKPOINT).is_file() and time.monotonic() < deadline and started.poll() is None:
        time.sleep(0.05)
    time.sleep(1.0)  # some steps past the periodic checkpoint
    started.send_signal(signal.SIGTERM)
    out, err = started.communicate(timeout=120)
    assert started.returncode == 128 + signal.SIGTERM, err[-2000:]
    printed = next(line for line in (out + err).splitlines() if "resume with: " in line).split("resume with: ")[1]
    assert printed == f"python -m sn.run resume={run}"
    resumed = subprocess.run([sys.executable, *shlex.split(printed)[1:]], cwd=tmp_path, capture_output=True, text=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    ends = [json.loads((folder / "results.json").read_text()) for folder in (tmp_path / "whole", run)]
    differ = {"output_dir", "wall_s"}  # the folder, and the clock of two segments
    assert {k: v for k, v in ends[0].items() if k not in differ} == {
        k: v for k, v in ends[1].items() if k not in differ
    }
    assert logged_losses(tmp_path / "whole") == logged_losses(run)  # every step's curve, at its step
    assert (run / ".hydra" / "resume-1" / "config.yaml").is_file()


@pytest.mark.parametrize(
    "overrides, named",
    [
        (["seed=abc"], "seed=abc: give a whole number from 0 to 4294967295"),
        (["seed=-1"], "seed=-1: give a whole number"),
        (["seed=4294967296"], "seed=4294967296: give a whole number"),  # Lightning would use 0 instead
        (["checkpoint_every_n_steps=abc"], "checkpoint_every_n_steps=abc: give a positive whole number"),
        (["threads=abc"], "threads=abc: give a positive number of CPU threads"),
        (["schedule=plateau", "schedule.patience=abc"], "schedule.patience='abc' is not of type int"),
        (["schedule=plateau", "schedule.factor=abc"], "schedule.factor='abc' is not of type float"),
        (["+data.patch.rings=abc"], "data.patch.rings='abc' is not of type int"),
    ],
    ids=lambda value: value if isinstance(value, str) else "+".join(value),
)
def test_run_keys_and_schedule_settings_of_the_wrong_type_are_refused_naming_the_key(
    overrides, named, tmp_path, cache_dir
):
    with pytest.raises(ConfigError, match=named.replace("(", r"\(")):
        train(load_config([*SMOKE_MLP, f"data.cache_dir={cache_dir}", *overrides]), tmp_path / "run")
    assert not (tmp_path / "run").exists()


def test_sn_predict_reports_each_stage_of_a_large_mesh_and_refuses_one_beyond_its_limit(
    shared_run, tmp_path, monkeypatch, capsys
):
    import trimesh

    from sn.geometry.mesh import MeshError

    run = _copy(shared_run, tmp_path / "run")
    mesh = tmp_path / "sphere.off"
    trimesh.creation.icosphere(subdivisions=2).export(mesh)  # 162 vertices
    monkeypatch.setattr(predict, "PROGRESS_FROM_VERTICES", 100)
    written = predict.predict(run, meshes=[mesh], force=True)
    stages = [line for line in capsys.readouterr().err.splitlines() if line.startswith("[")]
    assert "162 vertices; computing the mesh fields" in stages[0] and stages[-1].endswith(f"done: {len(written)} files")
    monkeypatch.setattr(predict, "MAX_MESH_VERTICES", 161)
    with pytest.raises(MeshError, match=r"sphere.off: 162 vertices, more than sn.predict takes \(161\)"):
        predict.predict(run, meshes=[mesh], force=True, out=tmp_path / "other")
    # A file whose header states more is refused before its data is read (here it has none).
    (tmp_path / "huge.off").write_text("OFF\n2000000 1 0\n")
    with pytest.raises(MeshError, match=r"huge.off: 2,000,000 vertices, more than sn.predict takes"):
        predict.predict(run, meshes=[tmp_path / "huge.off"], force=True, out=tmp_path / "huge")
    help_text = _sn("predict", "--help").stdout
    assert "at most 1,000,000 vertices" in " ".join(help_text.split())


def test_sn_report_lists_a_run_whose_data_config_is_refused_as_damaged(shared_run, tmp_path):
    from sn.report import report

    run = _crafted(shared_run, tmp_path / "sweep" / "run", lambda c: c["data"].update(patch={"rings": "abc"}))
    text = report([run.parent])
    assert f"Not drawn, damaged: {run}: data.patch" in text and "| MLP" in text


def test_an_evaluation_needs_only_the_test_sources_of_a_source_folder(shared_run, tmp_path):
    from sn.evaluate import evaluate_run, parse_overrides
    from sn.geometry.mesh import write_mesh
    from sn.geometry.sources import load_cgal_meshes

    folder = tmp_path / "meshes"
    folder.mkdir()
    for name, (V, F) in zip(("a", "b"), load_cgal_meshes(["elephant", "bunny00"]).values()):
        write_mesh(folder / f"{name}.off", V, F)
    run = _copy(shared_run, tmp_path / "run")
    [overrides] = parse_overrides([f"data.source_folder={folder}", "data.test_sources=[a,b]"])
    results = __import__("json").loads(evaluate_run(run, overrides).read_text())
    assert results["evaluation"]["overrides"] == [f"data.source_folder={folder}", "data.test_sources=[a,b]"]
    own = __import__("json").loads((run / "results.json").read_text())["test"]
    assert results["test"]["mean"] != pytest.approx(own["mean"], rel=1e-3)  # measured on a and b


@pytest.mark.slow  # sn.evaluate, sn.predict and sn.report processes on a read-only run folder
def test_a_read_only_run_folder_is_named_as_such_and_sn_report_still_prints_its_table(shared_run, tmp_path):
    import os
    import shlex
    import shutil

    from sn.resume import resume_command

    sweep = _sweep_of(shared_run, tmp_path / "sweep", "seed=0")
    run = sweep / "seed=0"
    if os.geteuid() == 0:  # root writes anywhere but on a read-only mount: one of its own, in a namespace
        if not shutil.which("unshare"):
            pytest.fail("as root this test needs util-linux's unshare for a read-only bind mount")
        mount = f'mount --bind {sweep} {sweep} && mount -o remount,bind,ro {sweep} {sweep} && exec "$@"'
        prefix = ["unshare", "--mount", "sh", "-c", mount, "sh"]
    else:
        for folder, _, _ in os.walk(sweep):
            os.chmod(folder, 0o555)
        prefix = []

    def sn(*args):  # from tmp_path: a refused resume's own folder lands in its outputs/
        command = [*prefix, sys.executable, "-m", *map(str, args)]
        return subprocess.run(command, cwd=tmp_path, capture_output=True, text=True)

    resume = shlex.split(resume_command(run))[-1]  # the folder `seed=0` needs Hydra's quotes
    for args in (("sn.evaluate", run), ("sn.predict", run), ("sn.run", resume), ("sn.report", sweep)):
        done = sn(*args)
        last = done.stderr.strip().splitlines()[-1]
        assert done.returncode == 1 and "Traceback" not in done.stderr, (args, done.stderr[-2000:])
        assert last.startswith("error: ") and "is read-only" in last, (args, last)
    assert "| MLP" in done.stdout  # sn.report's table, on the console
