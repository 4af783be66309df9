"""Runs that fail loudly instead of losing or hiding work: non-finite metrics, run-folder
collisions."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from sn.config import load_config
from sn.train import train

ROOT = Path(__file__).resolve().parents[1]


def test_a_diverging_run_is_an_error_naming_the_step_and_writes_no_results(tmp_path, cache_dir):
    # Adam moves every weight by about lr a step: 1e20 overflows float32 within the smoke run on any
    # kernel (at 1e6 BatchNorm kept the loss finite, near 1e34, on an AVX2 CPU).
    cfg = load_config(
        ["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}", "optimizer.lr=1e20"]
    )
    from sn.errors import DivergedError  # a user error: sn.run prints its message alone

    with pytest.raises(DivergedError, match=r"(loss became|test metric is not finite).*(at step|after) \d+"):
        train(cfg, tmp_path)
    assert not (tmp_path / "results.json").exists()


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_two_runs_started_together_get_their_own_folders(tmp_path, cache_dir):
    command = [
        sys.executable,
        "-m",
        "sn.run",
        "task=temporal",
        "model=mlp",
        "experiment=smoke",
        "model.depth=1",
        "model.width=8",
        f"data.cache_dir={cache_dir}",
    ]
    runs = [
        subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for _ in range(2)
    ]
    for run in runs:
        _, err = run.communicate(timeout=600)
        assert run.returncode == 0, err[-3000:]
    folders = sorted((tmp_path / "outputs" / "temporal" / "mlp").iterdir())
    assert len(folders) == 2
    for folder in folders:
        results = json.loads((folder / "results.json").read_text())
        assert results["output_dir"] == str(folder)


def _logged_steps(run_dir: Path, tag: str = "loss/train") -> list[list[int]]:
    """The steps of `tag` in each TensorBoard event file of the run, oldest file first."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    steps = []
    for events_file in sorted(run_dir.glob("events*"), key=lambda p: p.stat().st_mtime):
        events = EventAccumulator(str(events_file))
        events.Reload()
        if tag in events.Tags()["scalars"]:
            steps.append([e.step for e in events.Scalars(tag)])
    return steps


def _start_until_first_checkpoint(tmp_path, cache_dir, max_steps, every):
    """A smoke run of the temporal task started in `tmp_path`, returned once its first periodic
    checkpoint exists, with its command; its output goes to out.txt and err.txt there (files, as
    a full pipe would stall the run)."""
    import time

    command = [
        sys.executable,
        "-m",
        "sn.run",
        "task=temporal",
        "model=dirac",
        "experiment=smoke",
        f"data.cache_dir={cache_dir}",
        f"trainer.max_steps={max_steps}",
        f"trainer.val_check_interval={max_steps // 2}",
        f"checkpoint_every_n_steps={every}",
    ]
    run = subprocess.Popen(
        command, cwd=tmp_path, stdout=open(tmp_path / "out.txt", "w"), stderr=open(tmp_path / "err.txt", "w")
    )
    deadline = time.monotonic() + 300
    while not list((tmp_path / "outputs").glob("temporal/dirac/*/checkpoints/last.ckpt")):
        assert run.poll() is None, (tmp_path / "err.txt").read_text()[-3000:]
        assert time.monotonic() < deadline, "no periodic checkpoint within 300 s"
        time.sleep(0.02)
    return run, command


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_a_killed_run_resumes_in_place_from_its_periodic_checkpoint(tmp_path, cache_dir):
    import signal

    import torch

    run, command = _start_until_first_checkpoint(tmp_path, cache_dir, max_steps=40, every=10)
    run.send_signal(signal.SIGKILL)
    run.wait()
    [run_dir] = (tmp_path / "outputs" / "temporal" / "dirac").iterdir()
    saved = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert saved % 10 == 0 and 10 <= saved < 40 and not (run_dir / "results.json").exists()

    done = subprocess.run(command + [f"resume={run_dir}"], cwd=tmp_path, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr[-3000:]
    assert [p.name for p in (tmp_path / "outputs" / "temporal" / "dirac").iterdir()] == [run_dir.name]
    results = json.loads((run_dir / "results.json").read_text())
    assert results["steps"] == 40
    before, after = _logged_steps(run_dir)
    assert before[0] == 0 and after[0] == saved and after[-1] == 39, (saved, before, after)


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_sigterm_saves_a_checkpoint_and_exits_non_zero_with_the_resume_command(tmp_path, cache_dir):
    import signal
    import time

    import torch

    run, _ = _start_until_first_checkpoint(tmp_path, cache_dir, max_steps=400, every=5)
    time.sleep(1.0)  # into the steps after the periodic checkpoint
    run.send_signal(signal.SIGTERM)
    run.wait(timeout=120)
    out = (tmp_path / "out.txt").read_text()
    assert run.returncode == 128 + signal.SIGTERM, (tmp_path / "err.txt").read_text()[-3000:]
    [run_dir] = (tmp_path / "outputs" / "temporal" / "dirac").iterdir()
    step = torch.load(run_dir / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=False)["global_step"]
    assert f"SIGTERM at step {step}: saved" in out and f"resume={run_dir}" in out
    assert 0 < step < 400 and not (run_dir / "results.json").exists()


def _run(*overrides, env=None, cwd=None):
    import os

    return subprocess.run(
        [sys.executable, "-m", "sn.run", *overrides],
        capture_output=True,
        text=True,
        cwd=cwd,
        env={**os.environ, **(env or {})},
    )


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_a_user_error_prints_one_message_and_the_traceback_only_on_request(tmp_path):
    done = _run("task=temporal", "model=dirac", "model.width=30", "experiment=smoke", cwd=tmp_path)
    assert done.returncode == 1
    lines = [line for line in done.stderr.splitlines() if line.strip() and line != "Seed set to 0"]
    assert "Traceback" not in done.stderr and len(lines) == 1, done.stderr
    assert lines[0].startswith("error: model.width=30: the Dirac model"), done.stderr
    full = _run(
        "task=temporal",
        "model=dirac",
        "model.width=30",
        "experiment=smoke",
        cwd=tmp_path,
        env={"HYDRA_FULL_ERROR": "1"},
    )
    assert full.returncode == 1 and "Traceback" in full.stderr and "model.width=30" in full.stderr


def test_bad_settings_name_their_keys(tmp_path, cache_dir):
    from sn.errors import ConfigError

    smoke = ["task=temporal", "model=mlp", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    with pytest.raises(ConfigError, match=r"optimizer refuses.*Invalid learning rate: -1.*optimizer.lr=-1"):
        train(load_config(smoke + ["optimizer.lr=-1"]), tmp_path / "lr")
    for schedule in ("paper", "constant"):
        with pytest.raises(ConfigError, match="trainer.max_steps=0"):
            train(load_config(smoke + ["trainer.max_steps=0", f"schedule={schedule}"]), tmp_path / "steps")
    with pytest.raises(ConfigError, match="resume=.*holds no checkpoints/last.ckpt"):
        train(load_config(smoke + [f"resume={tmp_path}"]), tmp_path / "resume")


def test_resuming_with_another_model_names_both(tmp_path, cache_dir):
    from sn.errors import ConfigError

    smoke = ["task=temporal", "experiment=smoke", f"data.cache_dir={cache_dir}", "model.depth=2", "model.width=8"]
    train(load_config(smoke + ["model=mlp"]), tmp_path / "mlp")
    with pytest.raises(ConfigError, match=r"trained with model .*name=mlp.*asks for model .*name=dirac"):
        train(load_config(smoke + ["model=dirac", f"resume={tmp_path / 'mlp'}"]), tmp_path / "dirac")


def test_one_name_for_two_files_in_a_source_folder_is_refused(tmp_path):
    import trimesh

    from sn.data.sources import source_file
    from sn.geometry import MeshError

    box = trimesh.creation.box()
    box.export(tmp_path / "cow.off")
    box.export(tmp_path / "cow.obj")
    with pytest.raises(MeshError, match=r"'cow' names 2 files, cow.obj, cow.off"):
        source_file("cow", str(tmp_path))


def test_stores_follow_the_umask_and_the_default_cache_is_the_users(tmp_path, monkeypatch):
    import os
    import stat

    import numpy as np

    from sn.data.cache import read_store, write_store

    old = os.umask(0o022)
    try:
        write_store(tmp_path / "store", {"a": np.arange(3)}, {"format_version": 1})
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "store").stat().st_mode) == 0o755
    assert stat.S_IMODE((tmp_path / "store" / "a.npy").stat().st_mode) == 0o644
    assert read_store(tmp_path / "store", 1)[0]["a"].tolist() == [0, 1, 2]

    from sn.config import build_data, build_task

    cfg = load_config(["task=temporal", "model=mlp", "experiment=smoke"])
    assert cfg.data.cache_dir is None
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert build_data(cfg, build_task(cfg)).cache_dir == tmp_path / "xdg" / "sn"
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert build_data(cfg, build_task(cfg)).cache_dir == tmp_path / "home" / ".cache" / "sn"


def test_sweep_runs_are_named_by_what_varies_short_and_safe():
    from sn.names import MAX_RUN_NAME, sweep_run_name

    sources = "[" + ",".join(f"mesh_number_{k}" for k in range(40)) + "]"
    argv = [
        "--multirun",
        "model=mlp,dirac",
        "seed=range(2)",
        f"data.train_sources={sources}",
        "data.source_folder=/home/me/my meshes/set",
        "experiment=quick",
    ]
    job = [
        "model=dirac",
        "seed=1",
        f"data.train_sources={sources}",
        "data.source_folder=/home/me/my meshes/set",
        "experiment=quick",
    ]
    assert sweep_run_name(job, None, argv=argv) == "model=dirac,seed=1"
    # The sweep file's own params vary too; a path that varies is made safe.
    assert sweep_run_name(["model=mlp", "seed=0"], {"model": "mlp,dirac"}, argv=["experiment=quick"]) == "model=mlp"
    named = sweep_run_name(["data.source_folder=/a/b c"], None, argv=["data.source_folder=/a/b c,/d"])
    assert named == "data.source_folder=_a_b_c"
    long = sweep_run_name([f"data.train_sources={sources}"], None, argv=[f"data.train_sources={sources},[a]"])
    assert len(long) == MAX_RUN_NAME and "/" not in long
    other = sweep_run_name([f"data.train_sources={sources[:-2]}]"], None, argv=[f"data.train_sources={sources},[a]"])
    assert long != other


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
# MLP, the cheapest; the learned operator, whose blocks own parameters inside their operators; and
# GraphNorm on PointCloud, whose per-mesh statistics are each rank's own meshes' (nothing to reduce).
@pytest.mark.parametrize(("model", "norm"), [("mlp", "batch"), ("learned", "batch"), ("pointcloud", "graph")])
def test_ddp_on_cpu_trains_in_two_processes_into_one_run_and_counts_each_test_sample_once(
    model, norm, tmp_path, cache_dir
):
    done = _run(
        "task=temporal",
        f"model={model}",
        f"model.norm={norm}",
        "experiment=smoke",
        "model.depth=1",
        "model.width=8",
        "trainer=ddp",
        "trainer.accelerator=cpu",
        "trainer.devices=2",
        "data.test_sequences=7",
        f"data.cache_dir={cache_dir}",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    assert "Initializing distributed: GLOBAL_RANK: 1, MEMBER: 2/2" in done.stderr + done.stdout
    [run_dir] = (tmp_path / "outputs" / "temporal" / model).iterdir()
    results = json.loads((run_dir / "results.json").read_text())
    assert results["test"]["count"] == 7 and results["steps"] == 4


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_a_submitit_sweep_runs_every_job_and_records_the_one_that_fails(tmp_path, cache_dir):
    # Hydra's submitit launcher with submitit's local executor: the SLURM path without a cluster.
    done = subprocess.run(
        [
            sys.executable,
            "-m",
            "sn.run",
            "--multirun",
            "hydra/launcher=submitit_local",
            "task=temporal",
            "model=mlp,dirac",
            "experiment=smoke",
            "model.depth=1",
            "model.width=6",
            f"data.cache_dir={cache_dir}",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode != 0, "a failed job fails the sweep"
    [sweep] = (tmp_path / "outputs" / "temporal" / "multirun").iterdir()
    results = json.loads((sweep / "model=mlp" / "results.json").read_text())
    assert results["model"] == "mlp" and results["steps"] == 4
    failure = json.loads((sweep / "model=dirac" / "failed.json").read_text())
    assert failure["error"] == "ConfigError" and failure["message"].startswith("model.width=6")
    assert not (sweep / "model=dirac" / "results.json").exists()


def test_a_source_too_small_for_a_patch_names_the_mesh_and_the_keys(tmp_path):
    import trimesh

    from sn.geometry import MeshError

    for name in ("ball", "other"):
        trimesh.creation.icosphere(subdivisions=2).export(tmp_path / f"{name}.off")
    cfg = load_config(
        [
            "task=temporal",
            "model=mlp",
            "experiment=smoke",
            f"data.source_folder={tmp_path}",
            "data.train_sources=[ball]",
            "data.test_sources=[other]",
            "data.source_edge_length=null",
            f"data.cache_dir={tmp_path / 'cache'}",
            "data.generation_workers=1",
        ]
    )
    with pytest.raises(
        MeshError,
        match=r"source 'ball': found no 15-ring patch.*data.source_edge_length.*"
        r"data.patch.rings.*data.patch.min_vertices",
    ):
        train(cfg, tmp_path / "run")


@pytest.mark.slow  # 20-120 s on 2 cores (sn.run processes or generation): keeps the default suite under 10 min
def test_run_log_holds_the_config_the_data_generation_the_results_and_errors(tmp_path):
    done = _run(
        "task=temporal",
        "model=mlp",
        "experiment=smoke",
        "model.depth=1",
        "model.width=8",
        f"data.cache_dir={tmp_path / 'cache'}",
        "data.generation_workers=1",
        cwd=tmp_path,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    [run_dir] = (tmp_path / "outputs" / "temporal" / "mlp").iterdir()
    log = (run_dir / "run.log").read_text()
    for expected in (
        ".hydra/config.yaml",
        "simulating train sequences: 40 seqs",
        "`Trainer.fit` stopped",
        "test smooth L1, mean per sequence: mean ",
    ):
        assert expected in log, (expected, log)
    failed = _run("task=temporal", "model=dirac", "model.width=30", "experiment=smoke", cwd=tmp_path)
    [failed_dir] = (tmp_path / "outputs" / "temporal" / "dirac").iterdir()
    assert "ConfigError: model.width=30" in (failed_dir / "run.log").read_text()
    assert failed.stdout.count("model.width=30") + failed.stderr.count("model.width=30") == 1


def test_threads_sets_torchs_cpu_threads_for_the_run(tmp_path, cache_dir):
    import torch

    from sn.errors import ConfigError

    before = torch.get_num_threads()
    smoke = [
        "task=temporal",
        "model=mlp",
        "experiment=smoke",
        "model.depth=1",
        "model.width=8",
        f"data.cache_dir={cache_dir}",
    ]
    try:
        assert train(load_config(smoke + ["threads=1"]), tmp_path / "one")["threads"] == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ConfigError, match="threads=0"):
        train(load_config(smoke + ["threads=0"]), tmp_path / "zero")


@pytest.mark.parametrize("suffix", [".off", ".obj", ".ply"])
def test_quad_faces_split_on_loading_are_logged(tmp_path, caplog, suffix):
    import logging

    import trimesh

    from sn.geometry import load_mesh

    V = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]]
    if suffix == ".off":
        text = "OFF\n5 2 0\n" + "".join(f"{x} {y} {z}\n" for x, y, z in V) + "4 0 1 2 3\n3 0 1 4\n"
    elif suffix == ".obj":
        text = "".join(f"v {x} {y} {z}\n" for x, y, z in V) + "f 1 2 3 4\nf 1 2 5\n"
    else:
        text = (
            "ply\nformat ascii 1.0\nelement vertex 5\nproperty float x\nproperty float y\nproperty float z\n"
            "element face 2\nproperty list uchar int vertex_indices\nend_header\n"
            + "".join(f"{x} {y} {z}\n" for x, y, z in V)
            + "4 0 1 2 3\n3 0 1 4\n"
        )
    path = tmp_path / f"quad{suffix}"
    path.write_text(text)
    with caplog.at_level(logging.WARNING, logger="sn.geometry.mesh"):
        V_loaded, F = load_mesh(path)
    assert len(F) == 3
    assert f"{path}: its 2 faces include polygons of more than 3 corners, split into 3 triangles" in caplog.text
    caplog.clear()
    trimesh.creation.box().export(tmp_path / f"box{suffix}")
    with caplog.at_level(logging.WARNING, logger="sn.geometry.mesh"):
        load_mesh(tmp_path / f"box{suffix}")
    assert "polygons" not in caplog.text


def test_checkpoints_are_replaced_whole_or_not_at_all(tmp_path, cache_dir, monkeypatch):
    """A kill while RunCheckpoints writes a run's checkpoint keeps the previous one whole (the
    trainer's checkpoint IO writes through an fsspec transaction: a temporary file, renamed)."""
    import fsspec.implementations.local as local

    from sn.checkpoints import CHECKPOINT, load_checkpoint

    smoke = ["model=mlp", "model.depth=1", "model.width=8", "experiment=smoke", f"data.cache_dir={cache_dir}"]
    run = tmp_path / "run"
    train(load_config([*smoke, "trainer.max_steps=2"]), run)
    before = (run / CHECKPOINT).read_bytes()
    assert load_checkpoint(run / CHECKPOINT)["global_step"] == 2
    write = local.LocalFileOpener.write

    def killed_halfway(self, data):
        write(self, data[: len(data) // 2])
        raise KeyboardInterrupt("killed while writing")

    monkeypatch.setattr(local.LocalFileOpener, "write", killed_halfway)
    with pytest.raises((KeyboardInterrupt, SystemExit)):  # Lightning turns the interrupt into an exit
        train(load_config([*smoke, "trainer.max_steps=4", f"resume={run}"]), run)
    monkeypatch.undo()
    assert (run / CHECKPOINT).read_bytes() == before
    assert [p.name for p in (run / CHECKPOINT).parent.iterdir()] == ["last.ckpt"]


def test_a_sigterm_while_a_config_node_is_built_is_the_commands_own_exception():
    """Hydra wraps whatever a constructor raises; a SIGTERM that lands there must still reach the
    command as the exception it handles (sn.evaluate's Terminated), with no Hydra traceback."""
    import os
    import signal
    import threading

    from hydra.errors import InstantiationException

    from sn.config import instantiate
    from sn.signals import sigterm_raises

    class Stopped(Exception):
        pass

    timer = threading.Timer(0.2, lambda: os.kill(os.getpid(), signal.SIGTERM))
    with pytest.raises(Stopped, match="SIGTERM") as caught, sigterm_raises(Stopped):
        timer.start()
        instantiate({"_target_": "time.sleep", "_args_": [5]})
    assert not isinstance(caught.value, InstantiationException)
