"""Products of packed sparse operators with dense features."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from sn.batch import SparseOperator, quiet_sparse_csr_warnings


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
    """An fp32 island under mixed precision: the operators are stored in float32 and torch has no
    bfloat16 or half sparse CSR product on CPU (MKL's addmm_out_sparse_csr_impl_mkl) nor on several
    CUDA backends (PyTorch issue 56231). The product is in the wider of the features' and the
    operator's dtypes (float64 features, in the gradient checks, widen the operator); narrower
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


def apply_operator(op: SparseOperator, x: torch.Tensor) -> torch.Tensor:
    """op.matrix @ x with the gradient taken through the stored transpose (the
    operators are constants; only x receives a gradient)."""
    return _SparseProduct.apply(x.contiguous(), op.matrix, op.transpose)


def apply_quaternion_operator(op: SparseOperator, x: torch.Tensor) -> torch.Tensor:
    """Apply a (4R, 4C) real-block quaternion operator to features x of shape (C, 4q).

    Channels are read component-major: channel a·q + k is component a of quaternion
    k. Then the row-major view (4C, q) has row 4j + a = component a at element j,
    exactly the layout of the 4×4 blocks, so no copy is needed; the learned linear
    layers make the choice of channel-to-quaternion assignment immaterial.
    """
    rows, channels = x.shape
    if channels % 4:
        raise ValueError(f"quaternion features need a multiple of 4 channels, got {channels}")
    q = channels // 4
    out = apply_operator(op, x.reshape(rows * 4, q))
    return out.reshape(op.shape[0] // 4, channels)


@dataclass(frozen=True)
class CornerBlockLayout:
    """Where each face corner's 4 x 4 block goes in the two block-CSR matrices an operator with one
    coefficient block K_c per corner c = 3f + j makes (rows, then columns, in units of 4):

        faces from vertices   (4m x 4n): block (f, v(c)) is K_c, so y_f = Σ_j K_fj x_{v(f,j)};
        vertices from faces   (4n x 4m): block (v(c), f) is K_c, so x_v = Σ_{c at v} K_c y_f.

    Both are laid out once per batch from the corner incidence, as Dirac's quaternion CSR is at
    packing; per product only the values are gathered from K (3m, 4, 4). `face_rows` holds the
    columns of the first layout and `vertex_rows` the second's; `*_direct` index K's flattened
    entries [c, r, s] for block entry (r, s), and `*_swapped` index [c, s, r]: the transposed blocks,
    so the first layout with swapped values is the second matrix's transpose and vice versa."""

    corner_vertex: torch.Tensor  # (3m,) v(c), int64
    face_rows: tuple[torch.Tensor, torch.Tensor]  # crow, col of the (4m x 4n) layout
    vertex_rows: tuple[torch.Tensor, torch.Tensor]  # crow, col of the (4n x 4m) layout
    face_rows_direct: torch.Tensor
    face_rows_swapped: torch.Tensor
    vertex_rows_direct: torch.Tensor
    vertex_rows_swapped: torch.Tensor
    vertices: int

    @classmethod
    def of(cls, incidence: SparseOperator) -> CornerBlockLayout:
        """From the (n x 3m) corner incidence, whose rows list each vertex's corners in order."""
        by_vertex, by_corner = incidence.matrix, incidence.transpose
        index = by_vertex.col_indices().dtype
        corner_vertex = by_corner.col_indices().long()
        faces, vertices = corner_vertex.numel() // 3, by_vertex.shape[0]
        device = corner_vertex.device
        four = torch.arange(4, device=device)
        # Faces from vertices: row 4f + r holds, for f's corners in vertex order, s = 0..3.
        order = corner_vertex.view(faces, 3).argsort(dim=1)
        corner = (torch.arange(faces, device=device)[:, None] * 3 + order)[:, None, :, None]  # [f, r, jj, s]
        r, s = four[None, :, None, None], four[None, None, None, :]
        face_cols = (4 * corner_vertex[corner] + s).expand(faces, 4, 3, 4).flatten()
        face_crow = torch.arange(4 * faces + 1, device=device) * 12
        # Vertices from faces: row 4v + r holds, for v's corners in face order, s = 0..3.
        starts, corners = by_vertex.crow_indices().long(), by_vertex.col_indices().long()
        degree = starts.diff()
        owner = torch.repeat_interleave(torch.arange(vertices, device=device), degree, output_size=corners.numel())
        k = torch.arange(corners.numel(), device=device) - starts[owner]
        e, a, t = corners[:, None, None], four[None, :, None], four[None, None, :]
        position = (16 * starts[owner] + 4 * k)[:, None, None] + 4 * a * degree[owner][:, None, None] + t
        position = position.flatten()
        vertex_cols = torch.empty_like(position)
        vertex_cols[position] = (4 * (e // 3) + t).expand(-1, 4, 4).flatten()
        vertex_direct, vertex_swapped = torch.empty_like(position), torch.empty_like(position)
        vertex_direct[position] = ((e * 4 + a) * 4 + t).flatten()
        vertex_swapped[position] = ((e * 4 + t) * 4 + a).flatten()
        row_starts = 16 * starts[:-1, None] + 4 * four[None, :] * degree[:, None]
        vertex_crow = torch.cat([row_starts.flatten(), starts[-1:] * 16])
        return cls(
            corner_vertex,
            (face_crow.to(index), face_cols.to(index)),
            (vertex_crow.to(index), vertex_cols.to(index)),
            ((corner * 4 + r) * 4 + s).flatten(),
            ((corner * 4 + s) * 4 + r).flatten(),
            vertex_direct,
            vertex_swapped,
            vertices,
        )

    def matrix(self, rows: str, values: torch.Tensor, columns: int) -> torch.Tensor:
        crow, col = self.face_rows if rows == "faces" else self.vertex_rows
        shape = (crow.numel() - 1, columns)
        with quiet_sparse_csr_warnings():
            return torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False)


class _CornerBlockProduct(torch.autograd.Function):
    """y = B(K) x for a block-CSR matrix whose 4 x 4 blocks are per-corner coefficients K (3m, 4, 4)
    (CornerBlockLayout), differentiable in both x and K: the gradient in x is the transpose's CSR
    product, and the gradient in K_c, G_row(c) X_col(c)ᵀ, one batched product over the faces with
    the features' q channels as its inner dimension. An fp32 island, as _SparseProduct is."""

    @staticmethod
    def forward(ctx, x, coefficients, layout: CornerBlockLayout, to_faces: bool):
        compute = torch.promote_types(x.dtype, torch.float32)
        with torch.autocast(x.device.type, enabled=False):
            x4 = x.to(compute).reshape(-1, x.shape[1] // 4)
            values = coefficients.to(compute).flatten()
            if to_faces:
                matrix = layout.matrix("faces", values[layout.face_rows_direct], 4 * layout.vertices)
            else:
                matrix = layout.matrix("vertices", values[layout.vertex_rows_direct], 4 * (values.numel() // 48))
            out = csr_product(matrix, x4)
        ctx.save_for_backward(x4, values)
        ctx.layout, ctx.to_faces, ctx.dtypes = layout, to_faces, (x.dtype, coefficients.dtype)
        return out.reshape(-1, x.shape[1]).to(x.dtype)

    @staticmethod
    def backward(ctx, grad):
        x4, values = ctx.saved_tensors
        layout, faces = ctx.layout, values.numel() // 48
        q = x4.shape[1]
        with torch.autocast(grad.device.type, enabled=False):
            g4 = grad.to(x4.dtype).reshape(-1, q).contiguous()
            if ctx.to_faces:  # x on vertices, g on faces
                transpose = layout.matrix("vertices", values[layout.vertex_rows_swapped], 4 * faces)
                by_corner = x4.view(-1, 4, q)[layout.corner_vertex].view(faces, 12, q)
                blocks = torch.bmm(g4.view(faces, 4, q), by_corner.transpose(1, 2))  # [f, r, (j, s)]
                grad_k = blocks.view(faces, 4, 3, 4).transpose(1, 2)
            else:  # x on faces, g on vertices
                transpose = layout.matrix("faces", values[layout.face_rows_swapped], 4 * layout.vertices)
                by_corner = g4.view(-1, 4, q)[layout.corner_vertex].view(faces, 12, q)
                grad_k = torch.bmm(by_corner, x4.view(faces, 4, q).transpose(1, 2)).view(faces, 3, 4, 4)
            grad_x = csr_product(transpose, g4)
        x_dtype, k_dtype = ctx.dtypes
        return grad_x.reshape(-1, 4 * q).to(x_dtype), grad_k.reshape(-1, 4, 4).to(k_dtype), None, None


def corner_block_product(x: torch.Tensor, coefficients: torch.Tensor, layout: CornerBlockLayout, to_faces: bool):
    """Quaternion features x (rows, 4q), channels component-major as apply_quaternion_operator's,
    through the block-CSR matrix of per-corner blocks `coefficients` (3m, 4, 4): faces from
    vertices when `to_faces`, else vertices from faces."""
    if x.shape[1] % 4:
        raise ValueError(f"quaternion features need a multiple of 4 channels, got {x.shape[1]}")
    return _CornerBlockProduct.apply(x.contiguous(), coefficients.contiguous(), layout, to_faces)
