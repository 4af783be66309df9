"""bf16 mixed precision (trainer.precision=bf16-mixed, torch.autocast): each task's training step
against float32, the float32 islands (sparse products, statistics, losses) and the casts a step makes."""

import json
import math

import pytest
import torch
from conftest import GRADIENT_COSINE, LOSS_TOLERANCE, net_and_batch, smoke_run
from torch.utils._python_dispatch import TorchDispatchMode

import sn.batch
import sn.nn.blocks
import sn.nn.fused
import sn.nn.sparse
from sn.nn import TABLE_1

from sn.config import model_names, task_names

TASKS = task_names()


# One step of a fresh network at width 32, depth 4, on 8 real patches: bfloat16's 8-bit mantissa
# moves the loss by well under 1 %.
def _step(net, batch, bf16: bool) -> tuple[float, torch.Tensor]:
    net.zero_grad(set_to_none=True)
    torch.manual_seed(1)  # the VAE's posterior sample
    with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
        loss = net.loss(batch).mean()
    assert loss.dtype == torch.float32
    loss.backward()
    grads = [p.grad.flatten() for p in net.parameters() if p.grad is not None]
    assert all(p.grad.dtype == torch.float32 for p in net.parameters() if p.grad is not None)
    return float(loss), torch.cat(grads)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("model", model_names())
def test_a_bf16_mixed_step_gives_the_float32_loss_and_gradient(task, model, patches):
    net, batch, _ = net_and_batch(task, model, patches)
    loss32, grad32 = _step(net, batch, bf16=False)
    loss16, grad16 = _step(net, batch, bf16=True)
    assert math.isfinite(loss16) and abs(loss16 / loss32 - 1) < LOSS_TOLERANCE
    assert torch.nn.functional.cosine_similarity(grad32, grad16, dim=0) > GRADIENT_COSINE
    assert all(p.dtype == torch.float32 for p in net.parameters())  # parameters stay float32


@pytest.mark.parametrize(("task", "head"), [("vae", "posterior"), ("classification", "head")])
def test_the_per_mesh_heads_run_in_float32_with_autocast_off_in_a_bf16_mixed_step(task, head, patches):
    net, batch, _ = net_and_batch(task, "mlp", patches)
    seen = []
    getattr(net, head).register_forward_hook(
        lambda module, inputs, output: seen.append((torch.is_autocast_enabled("cpu"), inputs[0].dtype, output.dtype))
    )
    _step(net, batch, bf16=True)
    assert seen == [(False, torch.float32, torch.float32)]


def test_the_sparse_products_compute_in_float32_under_autocast(monkeypatch, patches):
    seen = []
    product = sn.nn.sparse.csr_product

    def recording(matrix, x, out=None):
        seen.append((matrix.dtype, x.dtype))
        return product(matrix, x, out)

    monkeypatch.setattr(sn.nn.sparse, "csr_product", recording)
    for model in ("laplace", "dirac"):
        net, batch, _ = net_and_batch("temporal", model, patches, meshes=4)
        seen_building = len(seen)  # each block tries its operator once when it is built, in float32
        _step(net, batch, bf16=True)
        assert len(seen) - seen_building == 2 * 4  # 2 blocks of its operator, 2 products each, forward and backward
    assert set(seen) == {(torch.float32, torch.float32)}


class _RowCasts(TorchDispatchMode):
    """The dtype casts of tensors with a row per vertex, face or face corner (or per quaternion
    component), each marked by whether it was made inside a float32 island: the sparse products,
    the fused BatchNorm-GEMMs, and the geometry an operator derives once per batch (MeshBatch.derived)."""

    def __init__(self, rows: set[int], monkeypatch):
        super().__init__()
        self.rows, self.casts, self.depth = rows, [], 0
        for owner, name in (
            (sn.nn.sparse._SparseProduct, "forward"),
            (sn.nn.sparse._SparseProduct, "backward"),
            (sn.nn.fused._FoldedNormLinear, "forward"),
            (sn.nn.fused._FoldedNormLinear, "backward"),
        ):
            monkeypatch.setattr(owner, name, staticmethod(self._island(getattr(owner, name))))
        monkeypatch.setattr(sn.batch.MeshBatch, "derived", self._island(sn.batch.MeshBatch.derived))

    def _island(self, function):
        def inside(*args, **kwargs):
            self.depth += 1
            try:
                return function(*args, **kwargs)
            finally:
                self.depth -= 1

        return inside

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        if func is torch.ops.aten._to_copy.default and args[0].dim() and args[0].shape[0] in self.rows:
            self.casts.append((tuple(args[0].shape), args[0].dtype, out.dtype, self.depth > 0))
        return out


@pytest.mark.parametrize("model", model_names())
def test_a_bf16_mixed_step_casts_rows_only_at_its_float32_islands(model, patches, monkeypatch):
    net, batch, packed = net_and_batch("temporal", model, patches, meshes=4)
    n, f = packed.num_vertices, packed.num_faces
    fused_parts = []
    folded = sn.nn.blocks.folded_norm_linear

    def counting(parts, *args, **kwargs):
        fused_parts.append(len(parts))
        return folded(parts, *args, **kwargs)

    monkeypatch.setattr(sn.nn.blocks, "folded_norm_linear", counting)
    counter = _RowCasts({n, f, 3 * f, 4 * n, 4 * f}, monkeypatch)
    with counter:
        _step(net, batch, bf16=True)
    assert fused_parts
    # Outside the islands: the input to bfloat16, the output to float32 and its gradient back.
    # The stream is bfloat16 everywhere else.
    outside = [cast for cast in counter.casts if not cast[3]]
    assert len(outside) == 3, outside
    if model in TABLE_1:
        # The paper's operators, exactly: each sparse product's features to float32 and back,
        # forward and backward. The fused BatchNorm-GEMMs centre their bfloat16 rows in bfloat16
        # arithmetic, without a cast (sn.nn.fused.centred).
        products = sum(2 for block in net.backbone.blocks if block.operator.fields)
        assert len(counter.casts) == 3 + 4 * products, counter.casts


def test_bf16_mixed_on_a_cpu_without_bf16_units_is_warned_of_naming_the_flags_and_the_fix():
    from sn.hardware import slow_bf16_warning

    without = {"cpu": "AMD EPYC", "cpu_bf16_flags": []}
    message = slow_bf16_warning("bf16-mixed", "cpu", without)
    assert (
        "without amx_bf16 or avx512_bf16 (AMD EPYC)" in message
        and "an order of magnitude longer than a float32 step" in message
    )
    assert message.endswith("trainer.precision=32-true is the fast choice here")
    assert slow_bf16_warning("bf16-mixed", "cpu", {"cpu": "Xeon", "cpu_bf16_flags": ["amx_bf16"]}) is None
    assert slow_bf16_warning("bf16-mixed", "cuda", without) is None
    assert slow_bf16_warning("32-true", "cpu", without) is None


def test_a_bf16_mixed_smoke_run_writes_finite_results(tmp_path, cache_dir, caplog):
    from sn.hardware import cpu_name_and_bf16_flags
    from sn.quiet import warn_of_slow_bf16

    warn_of_slow_bf16.cache_clear()
    overrides = ["task=temporal", "model=dirac", "experiment=smoke", "model.depth=2", "model.width=8"]
    overrides.append("trainer.precision=bf16-mixed")
    with caplog.at_level("WARNING", logger="sn.quiet"):
        run = smoke_run(tmp_path / "bf16", overrides, cache_dir)
    warned = [r for r in caplog.records if "trainer.precision=bf16-mixed on a CPU without" in r.getMessage()]
    assert len(warned) == (0 if cpu_name_and_bf16_flags()["cpu_bf16_flags"] else 1)
    results = json.loads((run / "results.json").read_text())
    assert math.isfinite(results["test"]["mean"]) and results["precision"] == "bf16-mixed"
    # sn.evaluate tests at the run's own precision, so the as-trained evaluation is the run's test.
    from sn.evaluate import evaluate_run

    evaluated = json.loads(evaluate_run(run, []).read_text())
    assert evaluated["precision"] == "bf16-mixed" and evaluated["test"] == results["test"]


@pytest.mark.slow
@pytest.mark.parametrize("task", [task for task in task_names() if task != "temporal"])  # temporal: above
def test_a_bf16_mixed_smoke_run_of_every_other_task_writes_finite_results(task, tmp_path, cache_dir):
    overrides = [f"task={task}", "model=dirac", "experiment=smoke", "trainer.precision=bf16-mixed"]
    run = smoke_run(tmp_path / "bf16", overrides, cache_dir)
    results = json.loads((run / "results.json").read_text())
    assert math.isfinite(results["test"]["mean"]) and results["precision"] == "bf16-mixed"


def test_the_predicted_correspondences_are_argmaxes_of_float32_logits_under_autocast():
    from sn.nn.similarity import most_similar

    # Smooth embeddings along a curve, logits of about 70: bfloat16 would round neighbouring
    # targets' logits to one value.
    t = torch.linspace(0, 1, 2000)
    E2 = torch.stack([torch.cos(2 * math.pi * k * t) for k in range(1, 33)], 1) * 2.0
    E1 = E2[::2] + 0.01 * torch.randn(1000, 32, generator=torch.Generator().manual_seed(0))
    exact = (E1 @ E2.t()).argmax(1)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        rounded = (E1 @ E2.t()).argmax(1)
        predicted = most_similar(E1, E2, chunk=300)
    assert (rounded != exact).float().mean() > 0.5, "bfloat16 logits would change most predictions"
    assert torch.equal(predicted, exact)


@pytest.mark.parametrize("mean", [0.0, 30.0])
def test_the_fused_batchnorm_gemm_in_bf16_is_as_accurate_when_channel_means_dwarf_their_spread(mean):
    """Against float64 on the same bfloat16 rows: output, weight, γ and input gradients within a
    few bfloat16 roundings (2⁻⁸ = 3.9e-3), whatever the channels' mean. Folding the mean into the
    shift without centring gave 8e-2, 5e-2, 6e-2 and 4e-3 at a mean of 30 σ."""
    from sn.nn.fused import folded_norm_linear

    torch.manual_seed(0)
    norm, linear = torch.nn.BatchNorm1d(64), torch.nn.Linear(64, 64)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 1.5)
        norm.bias.uniform_(-1, 1)
    x = (torch.randn(2000, 64) * torch.rand(64).add(0.5) + mean).to(torch.bfloat16).requires_grad_()
    dout = torch.randn(2000, 64)
    out = folded_norm_linear([x], [(0, 64)], norm, linear, 0.1)
    assert out.dtype == torch.bfloat16
    out.backward(dout.to(out.dtype))

    w, g, b = (t.detach().double().requires_grad_() for t in (linear.weight, norm.weight, norm.bias))
    x64 = x.detach().double().requires_grad_()
    reference = torch.nn.functional.batch_norm(x64, None, None, g, b, training=True, eps=norm.eps) @ w.t()
    (reference + linear.bias.detach().double()).backward(dout.double())
    pairs = {
        "output": (out, reference + linear.bias.detach().double()),
        "weight gradient": (linear.weight.grad, w.grad),
        "gamma gradient": (norm.weight.grad, g.grad),
        "input gradient": (x.grad, x64.grad),
    }
    for name, (value, exact) in pairs.items():
        error = float((value.detach().double() - exact.detach()).norm() / exact.detach().norm())
        assert error < 3.9e-3, f"{name}: relative error {error:.1e}"


def test_narrow_rows_are_centred_on_their_rounded_mean_with_one_rounding_and_keep_the_rest_of_it():
    from sn.nn.fused import centred

    torch.manual_seed(0)
    x = (torch.randn(500, 16) + 30 * torch.randn(16)).to(torch.bfloat16)
    mean = x.float().mean(0)
    rows, kept = centred(x, mean)
    centre = mean.to(torch.bfloat16).float()
    assert rows.dtype == torch.bfloat16 and kept.dtype == torch.float32
    assert torch.equal(rows, (x.float() - centre).to(torch.bfloat16))  # each difference rounded once
    assert torch.equal(kept, mean - centre)
    assert float(kept.abs().max()) <= float(mean.abs().max()) * 2**-8
    assert torch.allclose(rows.float().mean(0), kept, atol=2e-2)  # what the rows keep is their mean
