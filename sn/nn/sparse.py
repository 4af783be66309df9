"""Products of packed sparse mesh fields (Δ, D, incidences) with dense features."""

from __future__ import annotations

import torch

from sn.batch import SparseMatrix


def csr_product(matrix: torch.Tensor, x: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """matrix @ x for a sparse CSR matrix and dense x, on CPU written into `out` (by default a new
    uninitialised tensor), whatever it holds. On CPU, `matrix @ x` zero-fills a result and then
    copies the product into it; writing into an empty tensor with beta = 0 (which ignores its
    contents) skips both passes, which cost more than the product itself at the Dirac operator's
    size (docs/results/performance.md)."""
    if x.device.type != "cpu":
        return matrix @ x
    out = x.new_empty(matrix.shape[0], x.shape[1]) if out is None else out
    return torch.addmm(out, matrix, x, beta=0, out=out)


class _SparseProduct(torch.autograd.Function):
    """An fp32 island under mixed precision: the sparse fields are stored in float32 and torch has no
    bfloat16 or half sparse CSR product on CPU (MKL's addmm_out_sparse_csr_impl_mkl) nor on several
    CUDA backends (PyTorch issue 56231). The product is in the wider of the features' and the
    matrix's dtypes (float64 features, in the gradient checks, widen the matrix); narrower
    features are cast for it and the result back, forward and backward: two casts each way."""

    @staticmethod
    def forward(ctx, x, matrix, transpose):
        ctx.save_for_backward(transpose)
        ctx.dtype = x.dtype
        compute = torch.promote_types(x.dtype, matrix.dtype)
        with torch.autocast(x.device.type, enabled=False):
            return csr_product(matrix.to(compute), x.to(compute)).to(x.dtype)

    @staticmethod
    def backward(ctx, grad):
        (transpose,) = ctx.saved_tensors
        compute = torch.promote_types(grad.dtype, transpose.dtype)
        with torch.autocast(grad.device.type, enabled=False):
            return csr_product(transpose.to(compute), grad.to(compute).contiguous()).to(ctx.dtype), None, None


def sparse_matmul(op: SparseMatrix, x: torch.Tensor) -> torch.Tensor:
    """op.matrix @ x with the gradient taken through the stored transpose (the
    matrices are constants; only x receives a gradient)."""
    return _SparseProduct.apply(x.contiguous(), op.matrix, op.transpose)


def quaternion_matmul(op: SparseMatrix, x: torch.Tensor) -> torch.Tensor:
    """Apply a (4R, 4C) real-block quaternion matrix to features x of shape (C, 4q).

    Channels are read component-major: channel a·q + k is component a of quaternion
    k. Then the row-major view (4C, q) has row 4j + a = component a at element j,
    exactly the layout of the 4×4 blocks, so no copy is needed; the learned linear
    layers make the choice of channel-to-quaternion assignment immaterial.
    """
    rows, channels = x.shape
    if channels % 4:
        raise ValueError(f"quaternion features need a multiple of 4 channels, got {channels}")
    q = channels // 4
    out = sparse_matmul(op, x.reshape(rows * 4, q))
    return out.reshape(op.shape[0] // 4, channels)
