"""Hand-fused forms of the block's elementwise work, each checked in tests/test_nn.py
against the straightforward torch composition and by gradcheck.

BatchNorm followed by a linear layer has the normalisation folded into the GEMM. On rows
x (n, k) with per-channel batch statistics μ, s = 1/√(σ² + ε), BatchNorm's affine γ, β
and the linear layer W (m, k), b:

    W·BN(x) + b = x·(W diag(γs))ᵀ + (b + W(β − μγs))

so the forward pass is one statistics pass and one GEMM on the raw rows, and nothing
of size (n, k) is written. The backward pass needs xᵀ·dout for the weights (the same
GEMM as a linear layer's) and gets BatchNorm's input gradient from it with (k, m)
work, plus one elementwise pass over x for the statistics' share:

    dx = dout·W diag(γs) + x ⊙ α + c,   α = −γs²·Σ(dy x̂)/n,   c = γs·(μ s Σ(dy x̂) − Σdy)/n

where dy = dout·W is the gradient of BN's output and x̂ = (x − μ)s, whose sums over
rows are Σ dy = (Σ dout)·W and Σ(dy x̂) = Σ_m W ⊙ (s ⊙ (xᵀdout − μ Σdout))ᵀ.
"""

from __future__ import annotations

import itertools

import torch


# Row dtypes whose mantissa cannot hold the folded mean's cancellation (see _FoldedNormLinear).
_NARROW = (torch.bfloat16, torch.float16)

# forward's argument positions (ctx.needs_input_grad is indexed by them): the residual, then the parts.
_RESIDUAL_ARGUMENT = 10
_FIRST_PART_ARGUMENT = 11


class _FoldedNormLinear(torch.autograd.Function):
    """out = residual + bias + Σ_p Linear_p(BatchNorm_p(x_p)) over dense parts x_p holding
    the channel ranges `spans` of one BatchNorm and one linear layer. The residual (or None)
    starts the GEMMs' accumulator, which saves a pass over the rows to add it afterwards."""

    @staticmethod
    def forward(
        ctx, spans, training, momentum, eps, weight, bias, gamma, beta, running_mean, running_var, residual, *parts
    ):
        # Mixed precision: the rows' dtype (bfloat16 under autocast) is the GEMMs'; the statistics,
        # the folded weights and the shift are computed in the parameters' float32 and only the
        # (k, m) folded weights, the shift and the centred rows are cast. Autocast is off inside:
        # every dtype is explicit.
        _shared_dtype(parts, residual)  # TypeError unless one dtype; _forward reads it again
        with torch.autocast(parts[0].device.type, enabled=False):
            return _FoldedNormLinear._forward(
                ctx,
                spans,
                training,
                momentum,
                eps,
                weight,
                bias,
                gamma,
                beta,
                running_mean,
                running_var,
                residual,
                parts,
            )

    @staticmethod
    def _forward(
        ctx, spans, training, momentum, eps, weight, bias, gamma, beta, running_mean, running_var, residual, parts
    ):
        compute = parts[0].dtype
        shift = bias.clone()
        scaled_weights, stats, gemm_rows = [], [], []
        for (start, stop), x in zip(spans, parts):
            if training:
                # ATen's fused statistics kernel (CPU and CUDA): the batch mean and biased variance,
                # with the running statistics updated in place (unbiased variance, as BatchNorm
                # does); on CPU far faster than torch.var_mean over dim 0 (docs/results/performance.md).
                mean, var = torch.batch_norm_update_stats(
                    x, running_mean[start:stop], running_var[start:stop], momentum
                )
            else:
                mean, var = running_mean[start:stop], running_var[start:stop]
            if compute in _NARROW:
                # Folding μ into the shift cancels x·Ŵ against μ·Ŵ, terms |μ|/σ times the output,
                # which an 8-bit mantissa rounds away (2 % error at |μ| = 10σ); narrow rows are
                # centred first, and the formulas below then see what mean the rows keep.
                x, mean = centred(x, mean)
            gemm_rows.append(x)
            invstd = torch.rsqrt(var + eps)
            scale = gamma[start:stop] * invstd
            w = weight[:, start:stop]
            shift += w @ (beta[start:stop] - mean * scale)
            scaled_weights.append((w * scale).t().to(compute))
            stats.append((mean, invstd))
        shift = shift.to(compute)
        out = shift.expand(parts[0].shape[0], -1).clone() if residual is None else residual + shift
        for x, scaled in zip(gemm_rows, scaled_weights):
            out.addmm_(x, scaled)
        ctx.spans, ctx.training = spans, training
        ctx.save_for_backward(weight, gamma, beta, *gemm_rows, *(t for pair in stats for t in pair))
        return out

    @staticmethod
    def backward(ctx, dout):
        spans, count = ctx.spans, len(ctx.spans)
        weight, gamma, beta, *rest = ctx.saved_tensors
        parts, stats = rest[:count], rest[count:]
        dout = dout.contiguous()
        compute = dout.dtype  # the forward's rows' dtype; sums and statistics in the parameters'
        exact = torch.promote_types(compute, weight.dtype)
        dout_sum = dout.sum(0, dtype=exact)
        # Channels outside `spans` (per-mesh parts) get their gradients through autograd.
        grad_weight = torch.zeros_like(weight)
        grad_gamma, grad_beta = torch.zeros_like(gamma), torch.zeros_like(beta)
        grad_parts = []
        for i, ((start, stop), x) in enumerate(zip(spans, parts)):
            mean, invstd = stats[2 * i], stats[2 * i + 1]
            w = weight[:, start:stop]
            # x̂ᵀ·dout without centring x: (xᵀdout − μ Σdout) s.
            xhat_dout = ((x.t() @ dout).to(exact) - mean[:, None] * dout_sum) * invstd[:, None]  # (k, m)
            dy_sum = dout_sum @ w  # Σ dy, (k,)
            dy_xhat_sum = (xhat_dout * w.t()).sum(1)  # Σ dy x̂, (k,)
            grad_gamma[start:stop] = dy_xhat_sum
            grad_beta[start:stop] = dy_sum
            g = gamma[start:stop]
            grad_weight[:, start:stop] = (xhat_dout * g[:, None]).t() + dout_sum[:, None] * beta[start:stop]
            if not ctx.needs_input_grad[_FIRST_PART_ARGUMENT + i]:
                grad_parts.append(None)
                continue
            scale = g * invstd
            if ctx.training:
                rows = x.shape[0]
                alpha = -scale * invstd * dy_xhat_sum / rows
                offset = scale * (mean * invstd * dy_xhat_sum - dy_sum) / rows
                # The statistics' share first, then the GEMM accumulates onto it: one pass fewer
                # over the rows than adding both shares to the GEMM's result.
                dx = torch.addcmul(offset.to(compute), x, alpha.to(compute)).addmm_(dout, (w * scale).to(compute))
            else:
                dx = dout @ (w * scale).to(compute)
            grad_parts.append(dx)
        grad_residual = dout if ctx.needs_input_grad[_RESIDUAL_ARGUMENT] else None
        return (
            None,
            None,
            None,
            None,
            grad_weight,
            dout_sum,
            grad_gamma,
            grad_beta,
            None,
            None,
            grad_residual,
            *grad_parts,
        )


class _GraphNormLinear(torch.autograd.Function):
    """out = residual + bias + Σ_p Linear_p(GraphNorm_p(x_p)) over dense parts x_p holding the
    channel ranges `spans` of one GraphNorm (sn.nn.norms) and one linear layer, each mesh's rows
    (`counts`, contiguous) normalised by their own statistics. Per mesh and channel, with μ, σ² the
    rows' mean and biased variance, GraphNorm is y = γ·s·(x − αμ) + β, s = (σ² + ((1−α)μ)² + ε)^−½
    (the mean square of x − αμ), so the forward pass is one statistics pass and one pass writing y
    before the GEMM. The backward pass, with dy = dout·W and per mesh A = Σ dy, B = Σ dy ⊙ (x − αμ):

        dx = γs·dy + (2/n)·dv·(x − αμ) − (α/n)·Σdc,   dv = −½ s³ γ B,   Σdc = γ s A + 2 dv (1−α) μ
        dγ = Σ s·B,   dβ = Σ A,   dα = −Σ μ·Σdc

    where n is the mesh's row count. Narrow rows (bfloat16 under autocast) are centred on their
    rounded αμ first (as `centred` does), so that no large mean cancels in the narrow arithmetic.
    tests/test_norms.py checks forward and gradients against GraphNorm then Linear, and by gradcheck."""

    @staticmethod
    def forward(ctx, spans, counts, eps, weight, bias, gamma, beta, alpha, residual, *parts):
        compute = _shared_dtype(parts, residual)
        with torch.autocast(parts[0].device.type, enabled=False):
            rows = _mesh_rows(counts)
            out = (
                bias.to(compute).expand(parts[0].shape[0], -1).clone()
                if residual is None
                else residual + bias.to(compute)
            )
            saved = []
            for (start, stop), x in zip(spans, parts):
                g, b, a = gamma[start:stop], beta[start:stop], alpha[start:stop]
                mean, var = _per_mesh_statistics(x, rows, gamma.dtype)
                centre = a * mean
                invstd = torch.rsqrt(var + ((1 - a) * mean).square() + eps)
                scale = g * invstd
                if compute in _NARROW:
                    rounded = centre.to(compute)
                    z = torch.empty_like(x)
                    for m, r in enumerate(rows):
                        torch.sub(x[r], rounded[m], out=z[r])
                    offset = centre - rounded.to(centre.dtype)  # αμ − the centre z is taken from
                else:
                    z, offset = x, centre
                shift = (b - scale * offset).to(compute)
                y = torch.empty_like(z)
                for m, r in enumerate(rows):
                    torch.addcmul(shift[m], z[r], scale[m].to(compute), out=y[r])
                out.addmm_(y, weight[:, start:stop].t().to(compute))
                saved += [z, y, mean, invstd, offset]
        ctx.spans, ctx.counts = spans, counts
        ctx.save_for_backward(weight, gamma, alpha, *saved)
        return out

    @staticmethod
    def backward(ctx, dout):
        weight, gamma, alpha, *saved = ctx.saved_tensors
        dout = dout.contiguous()
        compute, exact = dout.dtype, torch.promote_types(dout.dtype, weight.dtype)
        rows = _mesh_rows(ctx.counts)
        n = torch.tensor(ctx.counts, dtype=exact, device=dout.device)[:, None]
        grad_weight = torch.zeros_like(weight)
        grads = {name: torch.zeros_like(gamma) for name in ("gamma", "beta", "alpha")}
        grad_parts = []
        for i, (start, stop) in enumerate(ctx.spans):
            z, y, mean, invstd, offset = saved[5 * i : 5 * i + 5]
            w, g, a = weight[:, start:stop], gamma[start:stop], alpha[start:stop]
            grad_weight[:, start:stop] = (dout.t() @ y).to(exact)
            dy = dout @ w.to(compute)
            sum_dy = torch.stack([dy[r].sum(0, dtype=exact) for r in rows])
            sum_dy_z = torch.stack([(dy[r] * z[r]).sum(0, dtype=exact) for r in rows])
            sum_dy_centred = sum_dy_z - offset * sum_dy  # Σ dy ⊙ (x − αμ), as z = x − αμ + offset
            grads["gamma"][start:stop] = (invstd * sum_dy_centred).sum(0)
            grads["beta"][start:stop] = sum_dy.sum(0)
            dv = -0.5 * invstd**3 * g * sum_dy_centred
            sum_dc = invstd * g * sum_dy + 2 * dv * (1 - a) * mean
            grads["alpha"][start:stop] = -(mean * sum_dc).sum(0)
            if not ctx.needs_input_grad[_GRAPH_FIRST_PART_ARGUMENT + i]:
                grad_parts.append(None)
                continue
            along_dy, along_z = (g * invstd).to(compute), (2 * dv / n).to(compute)
            rest = (-(2 * dv / n) * offset - a * sum_dc / n).to(compute)
            dx = torch.empty_like(z)
            for m, r in enumerate(rows):
                torch.addcmul(rest[m], z[r], along_z[m], out=dx[r]).addcmul_(dy[r], along_dy[m])
            grad_parts.append(dx)
        grad_residual = dout if ctx.needs_input_grad[_GRAPH_RESIDUAL_ARGUMENT] else None
        return (
            None,
            None,
            None,
            grad_weight,
            dout.sum(0, dtype=exact),
            grads["gamma"],
            grads["beta"],
            grads["alpha"],
            grad_residual,
            *grad_parts,
        )


# _GraphNormLinear.forward's argument positions, as ctx.needs_input_grad indexes them.
_GRAPH_RESIDUAL_ARGUMENT = 8
_GRAPH_FIRST_PART_ARGUMENT = 9


def _shared_dtype(parts, residual) -> torch.dtype:
    """The one dtype of a fused NormLinear's parts and residual, which its GEMMs run in; TypeError otherwise."""
    compute = parts[0].dtype
    if any(x.dtype != compute for x in parts) or (residual is not None and residual.dtype != compute):
        raise TypeError(f"NormLinear's parts and residual must share one dtype, got {[x.dtype for x in parts]}")
    return compute


def _mesh_rows(counts: tuple[int, ...]) -> list[slice]:
    """Each mesh's contiguous rows."""
    ends = list(itertools.accumulate(counts))
    return [slice(end - count, end) for count, end in zip(counts, ends)]


def _per_mesh_statistics(x: torch.Tensor, rows: list[slice], dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """Each mesh's mean and biased variance per channel, (meshes, channels) in `dtype` (float32):
    ATen's fused statistics kernel, given `dtype` buffers that momentum 0 leaves as they are, so that
    narrow rows' statistics come back in `dtype` too."""
    keep_mean, keep_var = (
        torch.zeros(x.shape[1], dtype=dtype, device=x.device),
        torch.ones(x.shape[1], dtype=dtype, device=x.device),
    )
    stats = [torch.batch_norm_update_stats(x[r], keep_mean, keep_var, 0.0) for r in rows]
    return torch.stack([m for m, _ in stats]), torch.stack([v for _, v in stats])


def graph_norm_linear(
    parts: list[torch.Tensor],
    spans: list[tuple[int, int]],
    counts: tuple[int, ...],
    norm: torch.nn.Module,
    linear: torch.nn.Linear,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """residual + Linear(GraphNorm(concatenation of `parts`)) restricted to the channel ranges `spans`
    of `norm` (sn.nn.norms.GraphNorm) and `linear`, each mesh's `counts` rows by their own statistics."""
    return _GraphNormLinear.apply(
        tuple(spans),
        tuple(counts),
        norm.eps,
        linear.weight,
        linear.bias,
        norm.weight,
        norm.bias,
        norm.mean_scale,
        residual,
        *parts,
    )


def centred(x: torch.Tensor, mean: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Narrow rows x less c, for c the float32 `mean` rounded to x's dtype, and the mean they keep,
    mean − c (under |mean|·2⁻⁸, so folding it into the shift cancels nothing that matters). One
    pass: narrow arithmetic computes each difference in float32 and rounds it once, as centring in
    float32 would, where subtracting the float32 mean promotes and takes three passes
    (docs/results/performance.md)."""
    centre = mean.to(x.dtype)
    return x - centre, mean - centre.to(mean.dtype)


class _ELU(torch.autograd.Function):
    """ELU(x) = max(exp(min(x, 0)) − 1, x), since exp(x) − 1 ≥ x everywhere. This CPU build's
    expm1, which F.elu uses, is not vectorised, so this form is faster at the block's sizes
    (docs/results/performance.md), within float32 rounding near 0⁻. The backward is ATen's, from the output."""

    @staticmethod
    def forward(ctx, x):
        y = x.clamp(max=0)
        y.exp_().sub_(1)
        y = torch.maximum(y, x, out=y)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.elu_backward(grad, 1.0, 1.0, 1.0, True, y)


def widened(x: torch.Tensor) -> torch.Tensor:
    """x in float32 when it is in a narrower type (bfloat16 under mixed precision), else x as it is
    (float64 in the gradient checks): what the float32 islands compute in."""
    return x.float() if x.dtype in _NARROW else x


def widened_linear(layer: torch.nn.Linear, x: torch.Tensor) -> torch.Tensor:
    """layer(x) with autocast off and x widened: a float32 island for the per-mesh heads (a GEMM of
    one row a mesh), whose outputs are exponentiated or enter a log-sum-exp."""
    with torch.autocast(x.device.type, enabled=False):
        return layer(widened(x))


def elu(x: torch.Tensor) -> torch.Tensor:
    """F.elu with α = 1: the exp form on CPU (see _ELU); elsewhere F.elu, which is one fused
    kernel on CUDA where the exp form would be four."""
    return _ELU.apply(x) if x.device.type == "cpu" else torch.nn.functional.elu(x)


def folded_norm_linear(
    parts: list[torch.Tensor],
    spans: list[tuple[int, int]],
    norm: torch.nn.BatchNorm1d,
    linear: torch.nn.Linear,
    momentum: float,
    residual: torch.Tensor | None = None,
) -> torch.Tensor:
    """residual + Linear(BatchNorm(concatenation of `parts`)) restricted to the channel ranges
    `spans` of `norm` and `linear`, updating norm's running statistics in training mode."""
    return _FoldedNormLinear.apply(
        tuple(spans),
        norm.training,
        momentum,
        norm.eps,
        linear.weight,
        linear.bias,
        norm.weight,
        norm.bias,
        norm.running_mean,
        norm.running_var,
        residual,
        *parts,
    )
