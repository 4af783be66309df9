import numpy as np
import pytest

from sn.geometry.patches import PatchParams, random_patch
from sn.geometry.sources import load_cgal_mesh, prepare_source


@pytest.fixture(scope="session")
def camel():
    """The CGAL camel, normalised and remeshed as a temporal source."""
    return prepare_source(*load_cgal_mesh("camel"))


@pytest.fixture(scope="session")
def patches(camel):
    """Three real open patches of different sizes."""
    rng = np.random.default_rng(3)
    V, F = camel
    return [
        random_patch(V, F, rng, PatchParams(rings=rings, target_vertices=target, min_vertices=30))
        for rings, target in ((6, 120), (9, 200), (12, 330))
    ]


@pytest.fixture
def scratch_registries():
    """The operator and mesh-field registries as they are, restored after the test: for a test that
    defines an operator or registers a field of its own."""
    from sn.geometry.fields import FIELD_FAMILIES
    from sn.nn.operators import OPERATORS

    operators, families = dict(OPERATORS), dict(FIELD_FAMILIES)
    yield
    OPERATORS.clear()
    OPERATORS.update(operators)
    FIELD_FAMILIES.clear()
    FIELD_FAMILIES.update(families)


@pytest.fixture(scope="session")
def cache_dir(tmp_path_factory):
    """One data cache for the runs of all test files (the smoke data is generated once)."""
    return tmp_path_factory.mktemp("cache")


def tensorboard_meshes(folder) -> dict[str, dict[str, np.ndarray]]:
    """The meshes of TensorBoard's mesh plugin in the event files below `folder`:
    {tag: {"VERTEX": (1, n, 3), "FACE": (1, m, 3), "COLOR": (1, n, 3)} at the last step}."""
    from pathlib import Path

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.util.tensor_util import make_ndarray

    meshes: dict[str, dict[str, np.ndarray]] = {}
    for events_file in Path(folder).rglob("events.out.tfevents.*"):
        events = EventAccumulator(str(events_file), size_guidance={"tensors": 0})
        events.Reload()
        for tag in events.Tags()["tensors"]:
            name, _, part = tag.rpartition("_")
            if part in ("VERTEX", "FACE", "COLOR"):
                meshes.setdefault(name, {})[part] = make_ndarray(events.Tensors(tag)[-1].tensor_proto)
    return meshes


def tensorboard_images(folder) -> dict[str, tuple[int, int]]:
    """{tag: (height, width)} of the last image of every image tag in the event files below `folder`."""
    from pathlib import Path

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    images: dict[str, tuple[int, int]] = {}
    for events_file in Path(folder).rglob("events.out.tfevents.*"):
        events = EventAccumulator(str(events_file), size_guidance={"images": 0})
        events.Reload()
        for tag in events.Tags()["images"]:
            last = events.Images(tag)[-1]
            images[tag] = (last.height, last.width)
    return images


def smoke_run(folder, overrides, cache_dir):
    """Train the config of `overrides` (with the shared data cache) into the run folder `folder`,
    with the .hydra files that Hydra would save; returns the folder."""
    from omegaconf import OmegaConf

    from sn.config import load_config
    from sn.train import train

    cfg = load_config(list(overrides) + [f"data.cache_dir={cache_dir}"])
    (folder / ".hydra").mkdir(parents=True)
    (folder / ".hydra" / "config.yaml").write_text(OmegaConf.to_yaml(cfg))
    (folder / ".hydra" / "overrides.yaml").write_text("".join(f"- {o}\n" for o in overrides))
    train(cfg, folder)
    return folder


def first_table_rows(text: str) -> list[str]:
    """The body rows of the first Markdown table in `text` (sn.report's model table; the robustness and
    trend tables follow it), without its header and separator."""
    lines = text.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    end = next((i for i in range(start, len(lines)) if not lines[i].startswith("|")), len(lines))
    return lines[start + 2 : end]


def one_shape_store(V: np.ndarray, F: np.ndarray):
    """A StoredShapes of the one shape (V, F), with its heat geodesics as a test shape's are stored."""
    from sn.data.ragged import Ragged
    from sn.data.shapes import StoredShapes
    from sn.geometry.correspondence import geodesic_distances

    D = geodesic_distances(V, F)
    arrays = {
        **Ragged.pack([V], np.float32).store_arrays("vertices", "vertex_offsets"),
        **Ragged.pack([F], np.int32).store_arrays("faces", "face_offsets"),
        "family": np.zeros(1, dtype=np.int64),
        "subject": np.zeros(1, dtype=np.int64),
    }
    geodesics = {
        **Ragged.pack([D.reshape(-1).astype(np.float16)]).store_arrays("distances", "offsets"),
        "diameters": np.array([float(D.max())]),
        "shapes": np.array([0]),
    }
    return StoredShapes(arrays, geodesics)


def shipped_network(name: str, in_channels: int, out_channels: int, **settings):
    """The shipped model `name` (conf/model/<name>.yaml: its pattern, label and face update) as a
    SurfaceNetwork, with `settings` (depth, width, norm ...) given here."""
    from sn.nn import SurfaceNetwork, shipped_model

    shipped = {k: v for k, v in shipped_model(name).items() if k in ("pattern", "label", "face_update")}
    return SurfaceNetwork(name, in_channels, out_channels, **{**shipped, **settings})


# How near a bf16-mixed step must come to the float32 one (tests/test_precision.py, tests/test_cuda.py).
LOSS_TOLERANCE = 1e-2
GRADIENT_COSINE = 0.99


def net_and_batch(task: str, model: str, patches, meshes: int = 8):
    """A fresh network of `task` and a random batch of it on `meshes` real patches (the three of
    conftest in turn: 120 to 330 vertices)."""
    import torch

    from sn.config import build_task, load_config
    from sn.data.collate import pack_meshes
    from sn.geometry.fields import mesh_fields

    torch.manual_seed(0)
    net = build_task(load_config([f"task={task}", f"model={model}", "model.width=32", "model.depth=4"]))
    patches = [patches[k % len(patches)][:2] for k in range(meshes)]
    ops = [mesh_fields(V, F, net.required_fields) for V, F in patches]
    packed = pack_meshes([F for _, F in patches], [len(V) for V, _ in patches], ops)
    return net, net.random_batch(packed), packed


def temporal_module(cache_dir, **overrides):
    """A small TemporalDataModule (camel to train, dino to test, 42 frames) computing Δ, D and D*."""
    from sn.data.temporal import TemporalDataModule

    settings = dict(
        train_sources=["camel"],
        test_sources=["dino"],
        condition_frames=2,
        predict_frames=40,
        train_sequences=6,
        test_sequences=2,
        val_fraction=0.34,
        batch_size=2,
        num_workers=0,
        generation_workers=2,
        simulation={"frames": 42},
        cache_dir=str(cache_dir),
    )
    settings.update(overrides)
    dm = TemporalDataModule(**settings)
    dm.request_fields(("laplacian", "dirac", "dirac_adj"))
    return dm
