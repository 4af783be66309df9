"""model.norm (sn.nn.norms): GraphNorm and LayerNorm against references written out here, and the
property they are for: a mesh's output does not depend on the batch it is in."""

import json
import math
import shutil

import numpy as np
import pytest
import torch
from conftest import shipped_network, smoke_run

from sn.data.collate import pack_meshes
from sn.geometry.fields import mesh_fields
from sn.errors import ConfigError
from sn.nn import SurfaceNetwork, count_parameters
from sn.nn.blocks import NormLinear
from sn.nn.norms import GraphNorm
from sn.nn.operators import PerMesh
from sn.config import build_task, load_config, model_names, task_names

MODELS = model_names()  # every model of conf/model


def _batch(patches, fields):
    return pack_meshes(
        [F for _, F in patches], [len(V) for V, _ in patches], [mesh_fields(V, F, fields) for V, F in patches]
    )


def _network(model: str, norm: str) -> SurfaceNetwork:
    torch.manual_seed(0)
    return shipped_network(model, 6, 12, depth=4, width=16, norm=norm)


def _graph_norm_reference(x: np.ndarray, counts, gamma, beta, alpha, eps=1e-5) -> np.ndarray:
    """Cai et al.'s GraphNorm, mesh by mesh, in float64."""
    out, start = [], 0
    for n in counts:
        rows = x[start : start + n]
        start += n
        centred = rows - alpha * rows.mean(0)
        out.append(gamma * centred / np.sqrt((centred**2).mean(0) + eps) + beta)
    return np.concatenate(out)


def test_graph_norm_is_cai_et_al_mesh_by_mesh_on_vertex_and_face_rows(patches):
    meshes = _batch(patches, ())
    norm = GraphNorm(5)
    with torch.no_grad():
        for p in norm.parameters():
            p.copy_(torch.randn(5))
    for stream, counts in (("vertices", meshes.vertex_counts), ("faces", meshes.face_counts)):
        x = torch.randn(sum(counts), 5) * 3 + 7
        params = [p.detach().double().numpy() for p in (norm.weight, norm.bias, norm.mean_scale)]
        expected = _graph_norm_reference(x.double().numpy(), counts, *params)
        np.testing.assert_allclose(norm(x, meshes.segments(stream)).detach().numpy(), expected, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("norm", ["graph", "layer"])
def test_norm_linear_equals_its_norm_then_linear_on_the_concatenation(norm, patches):
    """Dense parts and a per-mesh part (the average operator's), against the broadcast concatenation;
    a per-mesh part under GraphNorm is normalised across its channels (sn.nn.norms.GraphNorm.per_mesh)."""
    torch.manual_seed(1)
    meshes = _batch(patches, ())
    layer = NormLinear(9, 4, norm)
    with torch.no_grad():
        for p in layer.norm.parameters():
            p.copy_(torch.randn_like(p))
    x, y = torch.randn(meshes.num_vertices, 3) * 2 + 1, torch.randn(meshes.num_vertices, 2)
    pooled = torch.randn(meshes.num_meshes, 4) * 5
    residual = torch.randn(meshes.num_vertices, 4)
    out = layer([x, PerMesh(pooled, meshes), y], residual=residual, rows=meshes.segments("vertices"))
    broadcast = meshes.broadcast(pooled)
    if norm == "layer":
        normed = torch.nn.functional.layer_norm(
            torch.cat([x, broadcast, y], 1), (9,), layer.norm.weight, layer.norm.bias, layer.norm.eps
        )
    else:
        g = layer.norm
        params = [p.detach().double().numpy() for p in (g.weight, g.bias, g.mean_scale)]
        dense = _graph_norm_reference(
            torch.cat([x, y], 1).double().numpy(), meshes.vertex_counts, *(np.delete(p, [3, 4, 5, 6]) for p in params)
        )
        row = pooled.double().numpy()
        gamma, beta, alpha = (p[3:7] for p in params)
        centred = row - alpha * row.mean(1, keepdims=True)
        pooled_normed = gamma * centred / np.sqrt((centred**2).mean(1, keepdims=True) + g.eps) + beta
        normed = torch.from_numpy(
            np.concatenate([dense[:, :3], np.repeat(pooled_normed, meshes.vertex_counts, 0), dense[:, 3:]], 1)
        ).float()
    torch.testing.assert_close(out, residual + layer.linear(normed), rtol=1e-4, atol=1e-4)


def test_graph_norm_needs_the_rows_meshes(patches):
    meshes = _batch(patches, ())
    with pytest.raises(ValueError, match="pass `rows`"):
        NormLinear(3, 2, "graph")([torch.randn(meshes.num_vertices, 3)])


@pytest.mark.parametrize("norm", ["graph", "layer"])
@pytest.mark.parametrize("model", MODELS)
def test_a_mesh_gives_the_same_output_in_two_different_batches_in_training_and_eval(model, norm, patches):
    net = _network(model, norm)
    fields = net.required_fields
    inputs = [torch.randn(len(V), 6) for V, _ in patches]
    batches = {
        "all three": (_batch(patches, fields), torch.cat(inputs)),
        "with the first only": (_batch([patches[2], patches[0]], fields), torch.cat([inputs[2], inputs[0]])),
    }
    first = len(patches[0][0])  # the first mesh's rows: first in one batch, last in the other
    for mode in ("train", "eval"):
        net.train(mode == "train")
        with torch.no_grad():
            together = net(batches["all three"][1], batches["all three"][0])[:first]
            other = net(batches["with the first only"][1], batches["with the first only"][0])[-first:]
        torch.testing.assert_close(together, other, rtol=1e-5, atol=1e-5, msg=f"{model} {norm} {mode}")


def test_the_same_mesh_in_two_batches_differs_under_batchnorm_in_training(patches):
    """The control of the test above: BatchNorm's batch statistics make the output the batch's."""
    net = _network("laplace", "batch")
    fields = net.required_fields
    inputs = [torch.randn(len(V), 6) for V, _ in patches]
    with torch.no_grad():
        together = net(torch.cat(inputs), _batch(patches, fields))[: len(patches[0][0])]
        alone = net(inputs[0], _batch(patches[:1], fields))
    assert (together - alone).abs().max() > 1e-2


@pytest.mark.parametrize("norm", ["graph", "layer"])
@pytest.mark.parametrize("model", MODELS)
def test_every_parameter_of_a_norm_gets_a_gradient(model, norm, patches):
    """DDP (with find_unused_parameters off, Lightning's default) refuses a parameter that no loss reaches."""
    net = _network(model, norm)
    meshes = _batch(patches, net.required_fields)
    net(torch.randn(meshes.num_vertices, 6), meshes).square().mean().backward()
    silent = [name for name, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not silent
    assert not any(isinstance(m, torch.nn.modules.batchnorm._BatchNorm) for m in net.modules())


@pytest.mark.parametrize(("norm", "extra"), [("batch", 0), ("layer", 0), ("graph", 1)])
@pytest.mark.parametrize(("model", "counted"), [("mlp", 519_672), ("dirac", 1_018_872)])
def test_parameter_counts_are_table_1s_but_for_graph_norms_shift(model, counted, norm, extra):
    net = shipped_network(model, 6, 120, depth=15, width=128, norm=norm)
    normalised = sum(block.half1.linear.in_features + block.half2.linear.in_features for block in net.blocks) + 128
    assert count_parameters(net) == counted + extra * normalised


def test_an_unknown_norm_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match="model.norm='instance'"):
        shipped_network("mlp", 6, 12, depth=1, width=8, norm="instance")


SMOKE = ["experiment=smoke", "model=dirac", "model.depth=2", "model.width=8"]


@pytest.mark.parametrize("norm", ["graph", "layer"])
@pytest.mark.parametrize("task", task_names())
def test_a_run_without_batchnorm_tests_the_same_in_any_test_batch_size_in_every_task(
    task, norm, tmp_path, cache_dir, monkeypatch
):
    """The test is the network's: it has no BatchNorm statistics to lag or to take from the batch."""
    from sn.evaluate import evaluate_run, parse_overrides

    # The VAE's test draws a posterior sample per mesh from one random stream, which another batch
    # size cuts into other draws; with the draws at zero every task's test is a function of the network.
    monkeypatch.setattr(torch, "randn_like", torch.zeros_like)
    run = smoke_run(tmp_path / "run", [f"task={task}", *SMOKE, f"model.norm={norm}"], cache_dir)
    results = json.loads((run / "results.json").read_text())
    assert results["batchnorm"]["test"] == "none" and math.isfinite(results["test"]["mean"])
    [other_batches] = parse_overrides(["data.batch_size=3"])  # the smoke presets test in batches of 4 or more
    again = json.loads(evaluate_run(run, other_batches).read_text())["test"]
    assert again["mean"] == pytest.approx(results["test"]["mean"], rel=1e-5)
    assert again["median"] == pytest.approx(results["test"]["median"], rel=1e-5)
    with pytest.raises(ConfigError, match=f"has no BatchNorm .model.norm={norm}., so --batch-statistics"):
        evaluate_run(run, [], batch_statistics=True)


def test_sn_report_compares_a_run_without_batchnorm_with_a_run_of_any_protocol(tmp_path, cache_dir):
    from sn.report import report

    sweep = tmp_path / "sweep"
    smoke_run(sweep / "batch", ["task=temporal", *SMOKE], cache_dir)
    smoke_run(sweep / "graph", ["task=temporal", *SMOKE, "model.norm=graph"], cache_dir)
    text = report([sweep])
    assert "BatchNorm at test: precise (the running statistics recomputed over 3 training batches); " in text
    assert "Dirac (model.norm=graph): none (model.norm=graph or layer: no BatchNorm" in text
    assert "differs between the rows" not in text
    shutil.rmtree(sweep / "batch")
    assert "BatchNorm at test: none (model.norm=graph or layer" in report([sweep])


@pytest.mark.parametrize("norm", ["graph", "layer"])
@pytest.mark.parametrize("task", task_names())
def test_a_bf16_mixed_step_of_a_per_mesh_norm_gives_the_float32_loss_and_gradient(task, norm, patches):
    torch.manual_seed(0)
    overrides = [f"task={task}", "model=dirac", "model.width=32", "model.depth=4", f"model.norm={norm}"]
    net = build_task(load_config(overrides))
    meshes = _batch([patches[k % 3] for k in range(8)], net.required_fields)
    batch = net.random_batch(meshes)
    steps = []
    for bf16 in (False, True):
        net.zero_grad(set_to_none=True)
        torch.manual_seed(1)  # the VAE's posterior sample
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            loss = net.loss(batch).mean()
        loss.backward()
        gradient = torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
        steps.append((float(loss.detach()), gradient))
    (loss32, grad32), (loss16, grad16) = steps
    assert math.isfinite(loss16) and abs(loss16 / loss32 - 1) < 1e-2
    assert torch.nn.functional.cosine_similarity(grad32, grad16, dim=0) > 0.99


def _graph_norm_linear_by_autograd(layer: NormLinear, parts, rows, residual):
    """GraphNorm (the module, differentiated by autograd) then Linear, part by part."""
    out, start = residual + layer.linear.bias, 0
    for x in parts:
        channels = slice(start, start + x.shape[1])
        start = channels.stop
        out = out + layer.norm(x, rows, channels) @ layer.linear.weight[:, channels].t()
    return out


def test_the_fused_graph_norm_gemm_has_graph_norms_gradients(patches):
    """Forward and every gradient (input parts, residual, weight, bias, γ, β, α) against GraphNorm and
    Linear differentiated by autograd, in float64 on face rows with means far from zero; and gradcheck."""
    torch.manual_seed(2)
    meshes = _batch(patches, ())
    rows = meshes.segments("faces")
    layer = NormLinear(7, 5, "graph").double()
    with torch.no_grad():
        for p in layer.norm.parameters():
            p.copy_(torch.rand_like(p) + 0.5)
    inputs = [torch.randn(meshes.num_faces, c, dtype=torch.float64) * 3 + 20 for c in (4, 3)]
    residual = torch.randn(meshes.num_faces, 5, dtype=torch.float64)
    dout = torch.randn(meshes.num_faces, 5, dtype=torch.float64)
    results = []
    for fused in (True, False):
        leaves = [x.clone().requires_grad_() for x in inputs] + [residual.clone().requires_grad_()]
        layer.zero_grad()
        if fused:
            out = layer(leaves[:2], residual=leaves[2], rows=rows)
        else:
            out = _graph_norm_linear_by_autograd(layer, leaves[:2], rows, leaves[2])
        out.backward(dout)
        results.append([out.detach()] + [t.grad for t in leaves] + [p.grad.clone() for p in layer.parameters()])
    for fused, reference in zip(*results):
        torch.testing.assert_close(fused, reference, rtol=1e-9, atol=1e-9)

    small = _batch(patches[:2], ())
    small_rows = small.segments("vertices")
    tiny = NormLinear(3, 2, "graph").double()
    x = torch.randn(small.num_vertices, 3, dtype=torch.float64, requires_grad=True)
    parameters = list(tiny.parameters())

    def function(x, *_):
        return tiny([x], rows=small_rows)

    assert torch.autograd.gradcheck(function, (x, *parameters))


def test_the_fused_graph_norm_gemm_in_bf16_keeps_its_accuracy_when_means_dwarf_the_spread(patches):
    """bfloat16 rows of channels at a mean of 30 σ, against float64 on the same rows: output and input
    gradient within a few bfloat16 roundings (2⁻⁸), as the BatchNorm fold (tests/test_precision.py)."""
    torch.manual_seed(3)
    meshes = _batch(patches, ())
    rows = meshes.segments("vertices")
    layer = NormLinear(16, 8, "graph")
    x = (torch.randn(meshes.num_vertices, 16) + 30).to(torch.bfloat16).requires_grad_()
    dout = torch.randn(meshes.num_vertices, 8)
    out = layer([x], rows=rows)
    assert out.dtype == torch.bfloat16
    out.backward(dout.to(torch.bfloat16))
    x64 = x.detach().double().requires_grad_()
    reference = _graph_norm_linear_by_autograd(layer.double(), [x64], rows, torch.zeros(1, dtype=torch.float64))
    reference.backward(dout.double())
    for value, exact in ((out, reference), (x.grad, x64.grad)):
        error = float((value.detach().double() - exact.detach()).norm() / exact.detach().norm())
        assert error < 3.9e-3, error
