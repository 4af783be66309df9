"""The CUDA branches (packed fields, the fused BatchNorm-GEMM, every backbone's step) against
the CPU. Marked `gpu`; skipped where torch sees no CUDA device (run with `pytest -m gpu`)."""

import pytest
import torch

from sn.data.collate import pack_meshes
from sn.geometry.fields import FIELD_FAMILIES, mesh_fields

from sn.nn.sparse import sparse_matmul, quaternion_matmul
from sn.config import build_task, load_config, model_names, task_names

pytestmark = [pytest.mark.gpu, pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")]

TASKS = task_names()


@pytest.fixture(autouse=True)
def exact_float32():
    # TF32 would make the CUDA products differ from the CPU's by ~1e-3 by design.
    before = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    yield
    torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = before


def _close(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().cpu() - b.detach().cpu()).abs().max() / b.detach().cpu().abs().max().clamp_min(1e-12))


def test_packed_fields_and_their_gradients_on_cuda_match_the_cpu(patches):
    meshes = pack_meshes(
        [F for _, F in patches],
        [len(V) for V, _ in patches],
        [mesh_fields(V, F, tuple(FIELD_FAMILIES)) for V, F in patches],
    )
    on_cuda = meshes.to("cuda")
    torch.manual_seed(0)
    x_vertices = torch.randn(meshes.num_vertices, 8, requires_grad=True)
    x_faces = torch.randn(meshes.num_faces, 4 * 8, requires_grad=True)
    x_quaternions = torch.randn(meshes.num_vertices, 4 * 8, requires_grad=True)
    cases = [
        (lambda m, x: sparse_matmul(m.field("laplacian"), x), x_vertices),
        (lambda m, x: quaternion_matmul(m.field("dirac"), x), x_quaternions),
        (lambda m, x: quaternion_matmul(m.field("dirac_adj"), x), x_faces),
    ]
    for apply, x in cases:
        cpu = apply(meshes, x)
        (grad_cpu,) = torch.autograd.grad(cpu.square().sum(), x)
        x_cuda = x.detach().cuda().requires_grad_()
        gpu = apply(on_cuda, x_cuda)
        (grad_gpu,) = torch.autograd.grad(gpu.square().sum(), x_cuda)
        assert gpu.is_cuda and _close(gpu, cpu) < 1e-5 and _close(grad_gpu, grad_cpu) < 1e-5


@pytest.mark.parametrize("model", model_names())
@pytest.mark.parametrize("task", TASKS)
def test_a_training_step_on_cuda_matches_the_cpu(task, model, monkeypatch):
    # The VAE's reparameterisation noise is drawn on the CPU on both sides, so that the two match.
    cpu_normal = torch.randn_like
    monkeypatch.setattr(torch, "randn_like", lambda x: cpu_normal(x, device="cpu").to(x.device))
    torch.manual_seed(0)
    net = build_task(load_config([f"task={task}", f"model={model}", "model.depth=2", "model.width=16"]))
    patches = type(net).bench_meshes(4, 200)  # even: correspondence pairs its meshes
    meshes = pack_meshes(
        [F for _, F in patches],
        [len(V) for V, _ in patches],
        [mesh_fields(V, F, net.required_fields) for V, F in patches],
    )
    batch = net.random_batch(meshes)
    torch.manual_seed(1)
    loss_cpu = net.loss(batch).mean()
    grads_cpu = torch.autograd.grad(loss_cpu, list(net.parameters()), allow_unused=True)
    net = net.cuda()
    torch.manual_seed(1)
    loss_gpu = net.loss(batch.to("cuda")).mean()
    grads_gpu = torch.autograd.grad(loss_gpu, list(net.parameters()), allow_unused=True)
    assert loss_gpu.is_cuda and torch.isfinite(loss_gpu)
    assert abs(float(loss_gpu) - float(loss_cpu)) <= 1e-4 * max(1.0, abs(float(loss_cpu)))
    for g_cpu, g_gpu in zip(grads_cpu, grads_gpu):
        if g_cpu is not None:
            assert _close(g_gpu, g_cpu) < 1e-3


@pytest.mark.parametrize("model", model_names())
@pytest.mark.parametrize("task", TASKS)
def test_a_bf16_mixed_step_on_cuda_gives_the_float32_loss_and_gradient(task, model, monkeypatch, patches):
    """tests/test_precision.py's step test, on CUDA: bf16 autocast against float32 on the GPU."""
    from conftest import GRADIENT_COSINE, LOSS_TOLERANCE, net_and_batch

    cpu_normal = torch.randn_like
    monkeypatch.setattr(torch, "randn_like", lambda x: cpu_normal(x, device="cpu").to(x.device))
    net, batch, _ = net_and_batch(task, model, patches)
    net, batch = net.cuda(), batch.to("cuda")
    found = {}
    for bf16 in (False, True):
        net.zero_grad(set_to_none=True)
        torch.manual_seed(1)
        with torch.autocast("cuda", dtype=torch.bfloat16, enabled=bf16):
            loss = net.loss(batch).mean()
        loss.backward()
        found[bf16] = float(loss), torch.cat([p.grad.flatten() for p in net.parameters() if p.grad is not None])
    (loss32, grad32), (loss16, grad16) = found[False], found[True]
    assert abs(loss16 / loss32 - 1) < LOSS_TOLERANCE
    assert torch.nn.functional.cosine_similarity(grad32, grad16, dim=0) > GRADIENT_COSINE
