"""The Siamese similarity s_ij = softmax_j ⟨E1_i, E2_j⟩ of the correspondence task, computed in
row chunks so that the N1 × N2 logits of a pair never exist at once, forward or backward."""
from __future__ import annotations

import torch

from sn.errors import ConfigError


class _ChunkedCrossEntropy(torch.autograd.Function):
    """mean over labelled i of −log softmax_j(E1_i · E2_j)[labels_i]. The forward keeps only each
    row's log-sum-exp; the backward recomputes one chunk of logits at a time:
    dE1_i = (Σ_j p_ij E2_j − E2_{l(i)}) / n and dE2_j = Σ_i (p_ij − [j = l(i)]) E1_i / n."""

    @staticmethod
    def forward(ctx, E1, E2, labels, chunk):
        lse = torch.empty(len(E1), dtype=E1.dtype, device=E1.device)
        for start in range(0, len(E1), chunk):
            # log Σ exp in place on the chunk's logits: no further chunk-sized tensors.
            logits = E1[start:start + chunk] @ E2.t()
            top = logits.amax(1, keepdim=True)
            lse[start:start + chunk] = logits.sub_(top).exp_().sum(1).log_().add_(top.squeeze(1))
        target = (E1 * E2[labels]).sum(1)
        ctx.chunk = chunk
        ctx.save_for_backward(E1, E2, labels, lse)
        return (lse - target).mean()

    @staticmethod
    def backward(ctx, grad):
        E1, E2, labels, lse = ctx.saved_tensors
        scale = grad / len(E1)
        dE1, dE2 = torch.empty_like(E1), torch.zeros_like(E2)
        for start in range(0, len(E1), ctx.chunk):
            rows = slice(start, start + ctx.chunk)
            p = (E1[rows] @ E2.t()).sub_(lse[rows, None]).exp_().mul_(scale)
            torch.mm(p, E2, out=dE1[rows])
            dE2.addmm_(p.t(), E1[rows])
        dE1.sub_(E2[labels] * scale)
        dE2.index_add_(0, labels, E1 * -scale)
        return dE1, dE2, None, None


def correspondence_cross_entropy(E1: torch.Tensor, E2: torch.Tensor, labels: torch.Tensor,
                                 chunk: int = 1024) -> torch.Tensor:
    """The cross-entropy of s_ij = softmax_j ⟨E1_i, E2_j⟩ against `labels` (target vertex of each
    row of E1, -1 where unlabelled), averaged over labelled rows; peak memory grows with
    chunk × N2, not N1 × N2."""
    keep = labels >= 0
    if not bool(keep.any()):
        raise ConfigError("a pair has no labelled vertices: raise data.label_tolerance")
    return _ChunkedCrossEntropy.apply(E1[keep], E2, labels[keep], chunk)


@torch.no_grad()
def most_similar(E1: torch.Tensor, E2: torch.Tensor, chunk: int = 1024) -> torch.Tensor:
    """ĵ(i) = argmax_j s_ij = argmax_j ⟨E1_i, E2_j⟩ (the softmax keeps the order), in row chunks."""
    return torch.cat([(E1[start:start + chunk] @ E2.t()).argmax(1) for start in range(0, len(E1), chunk)])
