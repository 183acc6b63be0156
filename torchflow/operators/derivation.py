"""The covariant derivative of vertex functions along a face field: D_v ∈ R^{|V|×|V|}.

    D_v = I_FV [v]•ᵀ grad

takes the gradient of a piecewise-linear function, dots it with the field on each
face and averages back to the vertices with the area weights of I_FV:

    (D_v u)_p = Σ_{f ∋ p} A_f / (3 A_V(p)) ⟨v_f, Σ_b u(f_b) ∇φ_b⟩.

The sparsity pattern is the 1-ring (about 7 non-zeros per row on a regular mesh),
read off the mesh's edge table. Each off-diagonal entry (p, q) sums the terms of the
faces of edge pq (two on a manifold interior edge, one on the boundary), and since the
hat gradients of a face sum to zero, each diagonal entry is minus the rest of its row:

    (D_v)_pp = −Σ_{q ≠ p} (D_v)_pq,

so constants are in the kernel of D_v to rounding.
A_V D_v is the Galerkin matrix C_pq = ∫ φ_p ⟨v, ∇φ_q⟩, which is exactly skew-symmetric
for a discretely divergence-free field such as J grad f; constants are in its kernel.

:class:`CovariantDerivative` precomputes the pattern (CSR row pointers and columns),
for every stored entry the half-edge terms it sums, and the geometric factors once per
mesh, so a new D_v costs one batched dot product, a gather per face of an edge and one
segment sum per row: gathers instead of a scatter of the 9|F| face-corner pairs, which on
the CPU costs several times as much (163842 vertices: 75 ms against about 15).
"""
from typing import NamedTuple

import torch

from .._gather import gather_rows
from ..field_checks import check_face_field, check_tangent
from ..sparse import csr_tensor
from .averaging import face_to_vertex_weights
from .gradient import hat_gradients

# Faces, or stored entries, per chunk of a D_v built outside autograd (see _half_edge_terms).
_CHUNK = 2**16


class CovariantDerivative:
    """Builds D_v = I_FV [v]•ᵀ grad for many fields on one mesh.

    Parameters
    ----------
    mesh : TriMesh
        The pattern and index maps are computed once from ``mesh.faces``. The geometric
        factors are cached too, unless ``mesh.vertices`` requires grad (then they are
        recomputed on every call, so gradients reach the positions).

    Examples
    --------
    >>> build = CovariantDerivative(mesh)
    >>> D = build(v)            # (|V|, |V|) torch.sparse_csr, differentiable in v
    >>> D @ mesh.vertices       # (|V|, 3): the flow's velocity at t = 0
    """

    def __init__(self, mesh):
        self.mesh = mesh
        self.crow_indices, self.col_indices, self.terms, self.diagonal_slots = _one_ring_pattern(mesh)
        self._cached_geometry = None if mesh.vertices.requires_grad else self._geometry(mesh.vertices)

    @classmethod
    def of(cls, mesh):
        """The builder cached on ``mesh`` (made on first use), so the pattern is computed once per mesh."""
        return mesh.cache.get("covariant_derivative", lambda: cls(mesh))

    @property
    def nnz(self) -> int:
        return self.col_indices.shape[0]

    def _geometry(self, vertices):
        if vertices is self.mesh.vertices:
            return self.mesh.hat_gradients, face_to_vertex_weights(self.mesh)
        return hat_gradients(vertices, self.mesh.faces), face_to_vertex_weights(self.mesh.with_vertices(vertices))

    def __call__(self, v, *, vertices=None, strict=False, check=True):
        """D_v as a ``torch.sparse_csr`` tensor of shape (|V|, |V|).

        Parameters
        ----------
        v : (|F|, 3) tensor, the mesh's dtype and device
            One tangent vector per face. A normal component has no effect on D_v
            (gradients are tangent); it triggers a :class:`NonTangentFieldWarning`, or a
            ``ValueError`` when ``strict=True``.
        vertices : (|V|, 3) tensor, optional
            Positions to use instead of the mesh's (same connectivity), e.g. ones that
            require grad.
        check : bool, default True
            Validate ``v`` (shape, dtype, finiteness, tangency). Costs one host sync.
        """
        if check:
            check_face_field(self.mesh, v, finite=False)
            mesh = self.mesh if vertices is None else self.mesh.with_vertices(vertices)
            check_tangent(mesh, v, strict=strict, finite=True)
        if vertices is not None:
            gradients, weights = self._geometry(vertices)
        elif self._cached_geometry is not None:
            gradients, weights = self._cached_geometry
        else:
            gradients, weights = self._geometry(self.mesh.vertices)
        half_edge_terms = _half_edge_terms(weights, gradients, v)
        off_diagonal = half_edge_terms.index_select(0, self.terms[0])
        for face_terms in self.terms[1:]:
            _add_gathered(off_diagonal, half_edge_terms, face_terms)
        row_sums = torch.segment_reduce(off_diagonal, "sum", offsets=self.crow_indices)
        rows = self.diagonal_slots
        sums_at_diagonal = gather_rows(row_sums, rows.vertex)
        if off_diagonal.requires_grad:
            # segment_reduce's backward reads its input: the diagonal goes into a copy.
            values = off_diagonal.index_add(0, rows.slot, sums_at_diagonal, alpha=-1)
        else:
            # No gradient to keep: in place, one (nnz,) buffer fewer (147 MB at 2.6M vertices).
            values = off_diagonal.index_add_(0, rows.slot, sums_at_diagonal, alpha=-1)
        n = self.mesh.n_vertices
        return csr_tensor(self.crow_indices, self.col_indices, values, (n, n))


def _half_edge_terms(weights, gradients, v):
    """(6|F| + 1,): every half-edge's entry in its tail's row, then in its head's row, then a zero.

    Half-edge a of face f runs from corner a to corner a + 1; its entry in the tail's row is
    w_a ⟨v, ∇φ_{a+1}⟩, in the head's row w_{a+1} ⟨v, ∇φ_a⟩ (``weights`` w (|F|, 3), the hat
    ``gradients`` ∇φ (|F|, 3, 3), ``v`` (|F|, 3)). Written by column slices into one buffer: a
    gather of the next corners' columns, or products concatenated afterwards, cost 1.5–3× as
    much on the CPU. Outside autograd by chunks of ``_CHUNK`` faces, whose ⟨v, ∇φ⟩ (a few MB)
    is reused from chunk to chunk, where one for all faces is fresh memory at millions of
    vertices (126 MB at 2.6M: a page fault per 4 KiB, see :mod:`torchflow._pages`).
    """
    n_faces = v.shape[0]
    terms = v.new_empty(6 * n_faces + 1)
    in_tail_row = terms[: 3 * n_faces].view(n_faces, 3)
    in_head_row = terms[3 * n_faces : -1].view(n_faces, 3)
    tracked = torch.is_grad_enabled() and (weights.requires_grad or gradients.requires_grad or v.requires_grad)

    def product_into(out, a, b):
        # Straight into the strided slice where no gradient is kept (no (|F|, 2) temporary);
        # under autograd a copy into the slice, which autograd records.
        if tracked:
            out.copy_(a * b)
        else:
            torch.mul(a, b, out=out)

    step = n_faces if tracked else _CHUNK
    for start in range(0, n_faces, step):
        rows = slice(start, start + step)
        w, tail, head = weights[rows], in_tail_row[rows], in_head_row[rows]
        directional = torch.einsum("fbc,fc->fb", gradients[rows], v[rows])
        product_into(tail[:, :2], w[:, :2], directional[:, 1:])
        product_into(tail[:, 2], w[:, 2], directional[:, 0])
        product_into(head[:, :2], w[:, 1:], directional[:, :2])
        product_into(head[:, 2], w[:, 0], directional[:, 2])
    terms[-1] = 0
    return terms


def _add_gathered(out, source, index):
    """``out += source[index]`` in place (a gather's backward does not read its output).

    Outside autograd by chunks of ``_CHUNK`` entries: one gathered chunk at a time (a few MB,
    reused), not a temporary of all of them (147 MB of fresh memory at 2.6M vertices).
    """
    if out.requires_grad:
        out.add_(source.index_select(0, index))
        return
    chunk = torch.empty(min(_CHUNK, index.numel()), dtype=source.dtype, device=source.device)
    for start in range(0, index.numel(), _CHUNK):
        part = index[start : start + _CHUNK]
        gathered = torch.index_select(source, 0, part, out=chunk[: part.numel()])
        out[start : start + part.numel()].add_(gathered)


def _one_ring_pattern(mesh):
    """CSR pattern of the 1-ring and, for each stored entry, the half-edge terms it sums.

    Row p holds the lower neighbours q < p, then p itself (if a face uses it), then the
    upper neighbours q > p: already in column order, so the pattern comes from the mesh's
    sorted edge table and one stable sort of |E| keys, not from sorting the 9|F| pairs.

    Returns
    -------
    crow_indices : (|V| + 1,) int32 (long past 2³¹ non-zeros, as the other two)
    col_indices : (nnz,) int32, nnz = 2|E| + #referenced vertices
    terms : (k, nnz) int32, k = the most faces on one edge (2 on a manifold mesh): for
        each stored entry the index of the half-edge term each of its edge's faces adds,
        6|F| (a zero) where the edge has fewer faces and on the diagonal
    diagonal : DiagonalSlots, the diagonal entries, which are minus their rows' sums
    """
    topo, faces, n = mesh.edge_topology, mesh.faces, mesh.n_vertices
    device = faces.device
    lower, upper = topo.edges[:, 0], topo.edges[:, 1]
    n_upper = torch.bincount(lower, minlength=n)
    n_lower = torch.bincount(upper, minlength=n)
    # A face's three vertices are distinct, so a vertex is referenced exactly when it has an edge.
    has_diagonal = ((n_upper + n_lower) > 0).long()
    row_counts = n_lower + has_diagonal + n_upper
    crow = torch.cat([row_counts.new_zeros(1), torch.cumsum(row_counts, 0)])
    nnz = int(crow[-1])
    # 32-bit indices halve the pattern and are what the CSR products
    # run on anyway (expm's Operator would otherwise keep a 32-bit copy of its own).
    index_dtype = torch.int32 if nnz < 2**31 else torch.long
    row_start = crow[:-1]
    edge_id = torch.arange(topo.n_edges, device=device)
    # Edges are sorted by (lower, upper): row `lower`'s upper neighbours come in column order,
    # edge e at row_start + n_lower + has_diagonal + (e − the row's first edge). The per-row
    # offsets are summed on the |V| rows, then gathered once over the |E| edges.
    first_upper_edge = torch.cumsum(n_upper, 0) - n_upper
    upper_slot = gather_rows(row_start + n_lower + has_diagonal - first_upper_edge, lower).add_(edge_id)
    # A stable sort by `upper` orders the edges by (upper, lower): row `upper`'s lower neighbours,
    # the i-th of them (in that order) at row_start + i. (On 32-bit keys where they fit: half the
    # bytes to move, about twice as fast on the CPU.)
    upper_index = upper.to(index_dtype)
    upper_sorted, by_upper = torch.sort(upper_index, stable=True)
    first_lower_edge = torch.cumsum(n_lower, 0) - n_lower
    lower_slot_sorted = gather_rows(row_start - first_lower_edge, upper_sorted).add_(edge_id)
    lower_slot = torch.empty_like(edge_id).index_copy_(0, by_upper, lower_slot_sorted)
    diagonal_slot = row_start + n_lower

    col = torch.empty(nnz, dtype=index_dtype, device=device)
    col.index_copy_(0, upper_slot, upper_index).index_copy_(0, lower_slot, lower.to(index_dtype))
    referenced = has_diagonal.nonzero().flatten()
    col.index_copy_(0, gather_rows(diagonal_slot, referenced), referenced.to(index_dtype))

    # Each off-diagonal slot sums one term per face of its edge (see CovariantDerivative.__call__
    # for the layout of the terms: tail-row terms at h, head-row terms at 3|F| + h, zero at 6|F|).
    n_half_edges = 3 * faces.shape[0]
    zero = 2 * n_half_edges
    term_dtype = index_dtype if zero < 2**31 else torch.long
    faces_per_edge = int(topo.edge_face_count.max()) if topo.n_edges else 1
    forward = topo.halfedge_forward.reshape(-1)
    terms = torch.full((faces_per_edge, nnz), zero, dtype=term_dtype, device=device)
    # Row k: the k-th face's term of every edge, written to the edge's upper and lower slots.
    # On a closed surface every edge has two faces, its half-edges the pairs of the table.
    paired = topo.halfedges_by_edge.view(-1, 2) if 2 * topo.n_edges == n_half_edges and faces_per_edge == 2 else None
    for k in range(faces_per_edge):
        if paired is not None:
            half_edge = paired[:, k].to(term_dtype)
        else:
            # Every edge has a first face; a k-th one only where it has that many.
            position = topo.edge_start + k
            if k:
                position.clamp_max_(n_half_edges - 1)
            half_edge = gather_rows(topo.halfedges_by_edge, position).to(term_dtype)
        # A half-edge that runs lower -> upper has its tail in row `lower`: the upper slot takes its
        # tail-row term (at h), the lower slot its head-row term (at 3|F| + h); the other way round
        # where it runs down.
        runs_up = gather_rows(forward, half_edge)
        missing = (topo.edge_face_count <= k) if k and paired is None else None
        for slot, in_head_row in ((upper_slot, ~runs_up), (lower_slot, runs_up)):
            term = torch.add(half_edge, in_head_row, alpha=n_half_edges)
            if missing is not None:
                term.masked_fill_(missing, zero)
            terms[k].index_copy_(0, slot, term)
    diagonal = DiagonalSlots(slot=gather_rows(diagonal_slot, referenced), vertex=referenced)
    return crow.to(index_dtype), col, terms, diagonal


class DiagonalSlots(NamedTuple):
    """The CSR positions ``slot`` (r,) of the diagonal entries of the ``vertex`` (r,) rows that have one."""

    slot: torch.Tensor
    vertex: torch.Tensor


def covariant_derivative(mesh, v, *, strict=False):
    """D_v = I_FV [v]•ᵀ grad, a ``torch.sparse_csr`` tensor of shape (|V|, |V|).

    Parameters
    ----------
    mesh : TriMesh
    v : (|F|, 3) tensor of the mesh's dtype (float32 or float64) and device
        Tangent vector per face. Differentiable with respect to ``v`` and, when
        ``mesh.vertices`` requires grad, to the positions.
    strict : bool
        Raise instead of warning when ``v`` is not tangent.

    The pattern is computed on the first call for a mesh and kept in ``mesh.cache``
    (see :meth:`CovariantDerivative.of`).
    """
    return CovariantDerivative.of(mesh)(v, strict=strict)
