"""The Siamese similarity s_ij = softmax_j ⟨E1_i, E2_j⟩ of the correspondence task, computed in
row chunks so that the N1 × N2 logits of a pair never exist at once."""

from __future__ import annotations

import torch

from sn.errors import ConfigError
from sn.nn.fused import widened


class _ChunkedCrossEntropy(torch.autograd.Function):
    """mean over labelled i of −log softmax_j(E1_i · E2_j)[labels_i], one chunk of rows of logits
    at a time. The loss is a scalar, so when a gradient is wanted the forward also computes it for
    an upstream gradient of one, from the same chunk of logits, and the backward only scales it:
    three products per chunk (logits, P E2, Pᵀ E1), not the four of a backward that recomputes
    the logits. dE1_i = (Σ_j p_ij E2_j − E2_{l(i)}) / n and dE2_j = Σ_i (p_ij − [j = l(i)]) E1_i / n."""

    @staticmethod
    def forward(ctx, E1, E2, labels, chunk, with_grad):
        n = len(E1)
        lse = torch.empty(n, dtype=E1.dtype, device=E1.device)
        if with_grad:
            dE1, dE2 = torch.empty_like(E1), torch.zeros_like(E2)
        for start in range(0, n, chunk):
            rows = slice(start, start + chunk)
            # In place on the chunk's logits: no further chunk-sized tensors.
            p = E1[rows] @ E2.t()
            top = p.amax(1, keepdim=True)
            total = p.sub_(top).exp_().sum(1, keepdim=True)
            lse[rows] = (total.log() + top).squeeze(1)
            if with_grad:
                p.mul_(total.reciprocal_().div_(n))
                torch.mm(p, E2, out=dE1[rows])
                dE2.addmm_(p.t(), E1[rows])
        target = (E1 * E2[labels]).sum(1)
        if with_grad:
            dE1.sub_(E2[labels], alpha=1 / n)
            dE2.index_add_(0, labels, E1, alpha=-1 / n)
            ctx.save_for_backward(dE1, dE2)
        return (lse - target).mean()

    @staticmethod
    def backward(ctx, grad):
        dE1, dE2 = ctx.saved_tensors
        return dE1 * grad, dE2 * grad, None, None, None


def correspondence_cross_entropy(
    E1: torch.Tensor, E2: torch.Tensor, labels: torch.Tensor, chunk: int = 1024
) -> torch.Tensor:
    """The cross-entropy of s_ij = softmax_j ⟨E1_i, E2_j⟩ against `labels` (target vertex of each
    row of E1, -1 where unlabelled), averaged over labelled rows; peak memory grows with
    chunk × N2, not N1 × N2."""
    keep = labels >= 0
    if not bool(keep.any()):
        raise ConfigError("a pair has no labelled vertices: raise data.label_tolerance")
    # ctx.needs_input_grad ignores torch.no_grad(), so the caller decides (validation wants no gradient).
    with_grad = torch.is_grad_enabled() and (E1.requires_grad or E2.requires_grad)
    # An fp32 island under mixed precision: the log-sum-exp over thousands of logits, and the
    # softmax probabilities of about 1/N2 that its gradient subtracts from one-hot labels, need
    # float32; autocast would run the logits' product, and so all that follows, in bfloat16.
    with torch.autocast(E1.device.type, enabled=False):
        return _ChunkedCrossEntropy.apply(widened(E1[keep]), widened(E2), labels[keep], chunk, with_grad)


@torch.no_grad()
def most_similar(E1: torch.Tensor, E2: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """ĵ(i) = argmax_j s_ij = argmax_j ⟨E1_i, E2_j⟩ (the softmax keeps the order), in row chunks.
    In float32 under mixed precision, as the loss: bfloat16 logits of about 70 lie 0.5 apart, so
    neighbouring target vertices would tie and the argmax would pick among them."""
    with torch.autocast(E1.device.type, enabled=False):
        E1, E2 = widened(E1), widened(E2)
        return torch.cat([(E1[start : start + chunk] @ E2.t()).argmax(1) for start in range(0, len(E1), chunk)])
