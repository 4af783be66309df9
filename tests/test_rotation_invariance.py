"""Which correspondence models are rotation-invariant with heat kernel signature inputs: a rigid
motion of a shape leaves the HKS and Δ as they were, so MLP, PointCloud and Laplace embed it as
before; the Dirac operator's entries are world-frame edge vectors and its features' quaternion
components are mixed by real weights, so Dirac and the learned operator (built on D) embed it
differently."""

import numpy as np
import pytest
import torch

from sn.data.correspondence import collate_pairs
from sn.geometry.correspondence import random_rotation, rotate_about_centroid
from sn.config import build_task, load_config

INVARIANT = ("mlp", "pointcloud", "laplace")
NOT_INVARIANT = ("dirac", "learned")


@pytest.fixture(scope="module")
def man_and_moved():
    from sn.geometry.sources import load_cgal_mesh, prepare_source

    V, F = prepare_source(*load_cgal_mesh("man"), edge_length=0.04)
    moved = rotate_about_centroid(V, random_rotation(np.random.default_rng(3), "so3")) + np.array([0.3, -0.2, 0.5])
    return V, moved, F


def embeddings(model: str, meshes) -> list[torch.Tensor]:
    """The HKS-input backbone's per-vertex output for each mesh (V, F), at one seeded initialisation.
    BatchNorm normalises by the batch (a network at its initialisation has no running statistics
    of these operators); both ways are as invariant as their inputs."""
    cfg = load_config(["task=correspondence", f"model={model}", "experiment=smoke", "task.inputs=hks"])
    torch.manual_seed(0)
    task = build_task(cfg).train()
    outputs = []
    for V, F in meshes:
        batch = collate_pairs([task.sample_from_meshes([(V, F), (V, F)], task.required_fields)])
        with torch.no_grad():
            outputs.append(task.backbone(task.inputs(batch), batch.meshes))
    return outputs


@pytest.mark.parametrize("model", INVARIANT + NOT_INVARIANT)
def test_hks_models_are_rotation_invariant_where_their_operator_is_intrinsic(model, man_and_moved):
    V, moved, F = man_and_moved
    still, turned = embeddings(model, [(V, F), (moved, F)])
    change = float((still - turned).abs().max())
    scale = float(still.abs().max())
    assert np.isfinite(scale) and scale > 0.1
    if model in INVARIANT:
        assert change <= 1e-4 * scale, f"{model}: a rigid motion changed its output by {change:.3g}"
    else:
        # Not a rounding difference: the embedding of a moved shape is another one.
        assert float((still - turned).norm() / still.norm()) > 0.3
