"""The package as pip builds it: configs travel with it, and a non-editable install runs."""

import json
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    """A wheel built from a clean copy of the tree (an in-tree build would reuse build/lib)."""
    out = tmp_path_factory.mktemp("wheel")
    source = out / "source"
    shutil.copytree(
        ROOT,
        source,
        ignore=shutil.ignore_patterns(".venv", ".cache", ".git", "outputs", "build", "*.egg-info", "__pycache__"),
    )
    done = subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(out), str(source)],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return next(out.glob("sn-*.whl"))


def test_wheel_carries_every_config(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    configs = {f"sn/conf/{p.relative_to(ROOT / 'conf')}" for p in (ROOT / "conf").rglob("*.yaml")}
    assert "sn/conf/config.yaml" in configs and "sn/conf/preset/temporal/quick.yaml" in configs
    assert configs <= names, sorted(configs - names)
    assert "sn/conf/__init__.py" in names
    modules = {f"sn/{p.relative_to(ROOT / 'sn')}" for p in (ROOT / "sn").rglob("*.py")}
    assert {n for n in names if n.endswith(".py") and not n.startswith("sn/conf/")} == modules


@pytest.mark.slow
def test_non_editable_install_runs_outside_the_repo(wheel, tmp_path):
    """A fresh venv with the wheel installed (its dependencies taken from this environment's
    site-packages, without this environment's editable `sn`), run from a directory outside
    the repository."""
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", str(venv)], check=True, timeout=120)
    python = venv / "bin" / "python"
    site = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    # A plain path line adds the dependencies; the editable finder's .pth there is not processed.
    (Path(site) / "dependencies.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
    subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)], check=True, timeout=300)
    where = subprocess.run(
        [str(python), "-c", "import sn.conf; print(sn.conf.__file__)"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert where.startswith(site), where
    run = tmp_path / "elsewhere"
    run.mkdir()
    done = subprocess.run(
        [
            str(python),
            "-m",
            "sn.run",
            "task=temporal",
            "model=mlp",
            "experiment=smoke",
            "model.depth=2",
            "model.width=16",
        ],
        cwd=run,
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads(next(run.glob("outputs/temporal/mlp/*/results.json")).read_text())
    assert results["test"]["count"] == 8 and results["steps"] == 4
