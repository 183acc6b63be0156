"""The flow layer as a function of the mesh: exp(s_i D_v) · features on any mesh, per call.

    flow(mesh, v, features)[i] = exp(s_i D_v) · features,   D_v = I_FV [v]•ᵀ grad

Nothing is bound to a mesh: the per-mesh work (D_v's CSR pattern, the hat gradients
and the I_FV weights) is cached on each :class:`~torchflow.TriMesh` by
:meth:`~torchflow.CovariantDerivative.of`, so a dataset that keeps its meshes pays it
once per mesh, and every later call costs one gather and segment sum per field plus
the solve.

Batches: a (B, |F|, 3) stack of fields on one mesh, or lists of meshes, fields and
features. ``batch="block"`` solves the whole batch as one block-diagonal system
diag(D_1, …, D_B) (one Krylov basis, one product per step for all fields);
``batch="loop"`` solves the fields one by one. Which is faster is measured in
benchmarks/bench_training.py (see ``batch="auto"``).
"""
import math

import torch

from .. import time_grid
from ..expm import default_tol, expm_multiply
from ..mesh import TriMesh
from ..operators import CovariantDerivative, csr_tensor

BATCH_MODES = ("auto", "block", "loop")

# batch="auto" solves a batch as one block-diagonal system up to this many vertices in
# all. bench_training (benchmarks/RESULTS.md, one thread, forward + backward): block took
# 0.24-0.54x the loop's time on batches of 4-16 meshes of 128-162 vertices (per-solve
# overheads dominate there), 0.84-1.43x on meshes of ~2600 and 1.05-2.37x on 10k-40k,
# with up to 1.84x the memory.
BLOCK_MAX_VERTICES = 5_000


def _check_tensor(name, x, mesh, shape_text, shapes):
    """Type, dtype, device and shape of one argument; ``shapes`` are the allowed shapes (None = any size)."""
    if not isinstance(x, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape {shape_text}, got {type(x).__name__}")
    if x.dtype != mesh.dtype:
        raise TypeError(f"{name} has dtype {x.dtype} but the mesh is {mesh.dtype}; convert one of them")
    if x.device != mesh.device:
        raise ValueError(f"{name} is on {x.device} but the mesh is on {mesh.device}")
    fits = any(
        x.ndim == len(shape) and all(want is None or want == got for want, got in zip(shape, x.shape)) for shape in shapes
    )
    if not fits:
        raise ValueError(f"{name} must have shape {shape_text}, got {tuple(x.shape)}")


def _check_one_mesh(mesh, v, features):
    """(B, |F|, 3) fields and (B, |V|, C) features, and whether v came batched."""
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"mesh must be a torchflow.TriMesh or a list of them, got {type(mesh).__name__}")
    n_faces, n_vertices = mesh.n_faces, mesh.n_vertices
    _check_tensor("v", v, mesh, f"(|F|, 3) or (B, |F|, 3) with |F| = {n_faces}", [(n_faces, 3), (None, n_faces, 3)])
    batched = v.ndim == 3
    fields = v if batched else v.unsqueeze(0)
    if fields.shape[0] == 0:
        raise ValueError("v is an empty batch (B = 0): give at least one field")
    if features is None:
        features = mesh.vertices.expand(fields.shape[0], -1, -1)
    else:
        B = fields.shape[0]
        _check_tensor(
            "features",
            features,
            mesh,
            f"(|V|, C) or (B, |V|, C) with |V| = {n_vertices} and B = {B}",
            [(n_vertices, None), (B, n_vertices, None)],
        )
        if features.ndim == 2:
            features = features.expand(B, -1, -1)
    return fields, features, batched


def flow(mesh, v, features=None, *, t=None, n=None, times=None, method="krylov", tol=None, batch="auto"):
    """Transport features along tangent fields: exp(s_i D_v) · features at n times.

    Parameters
    ----------
    mesh : TriMesh, or a list of TriMesh
    v : (|F|, 3) or (B, |F|, 3) tensor, the mesh's dtype and device; a list (one per mesh) for a list of meshes
        The field's normal component does not enter D_v.
    features : (|V|, C) or (B, |V|, C) tensor, optional; a list (or None) for a list of meshes
        Default the vertex positions (C = 3: the flowlines from every vertex).
    t : float, optional
        Final time; samples at ``linspace(0, t, n)``, n default round(300 |t| / r_M) per mesh.
    n : int, optional
    times : 1-D sequence, optional
        Explicit times instead of t and n.
    method, tol : passed to :func:`torchflow.expm_multiply` (tol default 1e-8 for
        float64, 1e-5 for float32, relative to each field's feature columns).
    batch : {"auto", "block", "loop"}
        How B fields (or a list of meshes with equal times) are solved: ``"block"`` as one
        block-diagonal system, ``"loop"`` one after the other, ``"auto"`` block while the
        batch has at most ``BLOCK_MAX_VERTICES`` vertices in all.

    Returns
    -------
    (n, |V|, C) tensor, (B, n, |V|, C) for a batch, or a list of these for a list of meshes.

    Gradients reach v, the features, and the vertex positions where ``mesh.vertices``
    requires grad.
    """
    if batch not in BATCH_MODES:
        raise ValueError(f"batch must be one of {BATCH_MODES}, got {batch!r}")
    if isinstance(mesh, (list, tuple)):
        return _flow_list(mesh, v, features, t, n, times, method, tol, batch)
    fields, features, batched = _check_one_mesh(mesh, v, features)
    sample_times = time_grid.sample_times(mesh, t, n, times)
    builder = CovariantDerivative.of(mesh)
    operators = [builder(field, check=False) for field in fields]
    outputs = _solve([(D, X) for D, X in zip(operators, features)], sample_times, method, tol, batch)
    return torch.stack(outputs) if batched else outputs[0]


def _flow_list(meshes, fields, features, t, n, times, method, tol, batch):
    if len(meshes) == 0:
        raise ValueError("mesh is an empty list: give at least one mesh")
    if not isinstance(fields, (list, tuple)) or len(fields) != len(meshes):
        raise ValueError(f"with a list of {len(meshes)} meshes, v must be a list of as many fields")
    if features is None:
        features = [None] * len(meshes)
    elif not isinstance(features, (list, tuple)) or len(features) != len(meshes):
        raise ValueError(f"with a list of {len(meshes)} meshes, features must be None or a list of as many tensors")
    problems, grids, batched = [], [], []
    for mesh, v, feature in zip(meshes, fields, features):
        stack, feature, was_batched = _check_one_mesh(mesh, v, feature)
        grids.append(time_grid.sample_times(mesh, t, n, times))
        builder = CovariantDerivative.of(mesh)
        problems.append([(builder(field, check=False), X) for field, X in zip(stack, feature)])
        batched.append(was_batched)
    shared = all(g.shape == grids[0].shape and g.dtype == grids[0].dtype and bool((g == grids[0]).all()) for g in grids)
    channels = {X.shape[-1] for pieces in problems for _, X in pieces}
    if shared and len(channels) == 1:
        flat = _solve([piece for pieces in problems for piece in pieces], grids[0], method, tol, batch)
        per_mesh, start = [], 0
        for pieces in problems:
            per_mesh.append(flat[start : start + len(pieces)])
            start += len(pieces)
    else:
        per_mesh = [_solve(pieces, grid, method, tol, batch) for pieces, grid in zip(problems, grids)]
    return [torch.stack(outs) if was_batched else outs[0] for outs, was_batched in zip(per_mesh, batched)]


def _solve(pieces, times, method, tol, batch):
    """[exp(s D_b) X_b for each (D_b, X_b)], each (n, |V_b|, C), in one block solve or a loop."""
    n_rows = sum(D.shape[0] for D, _ in pieces)
    block = len(pieces) > 1 and (batch == "block" or (batch == "auto" and n_rows <= BLOCK_MAX_VERTICES))
    if not block:
        return [expm_multiply(D, X, times, method=method, tol=tol) for D, X in pieces]
    D = block_diagonal([D for D, _ in pieces])
    # expm_multiply's tol is relative to a whole column: scale every block's columns to unit
    # norm and ask for tol / sqrt(B), so each block meets tol relative to its own columns.
    # The scales are constants (exact for a linear map), so they carry no gradient.
    scales = [torch.linalg.vector_norm(X.detach(), dim=0).clamp_min(torch.finfo(X.dtype).tiny) for _, X in pieces]
    X = torch.cat([X / scale for (_, X), scale in zip(pieces, scales)])
    tolerance = default_tol(X.dtype, tol) / math.sqrt(len(pieces))
    out = expm_multiply(D, X, times, method=method, tol=tolerance)
    sizes = [D.shape[0] for D, _ in pieces]
    return [part * scale for part, scale in zip(torch.split(out, sizes, dim=1), scales)]


def block_diagonal(matrices):
    """diag(A_1, …, A_B) of square sparse CSR matrices, differentiable in their values.

    Parameters
    ----------
    matrices : list of (n_b, n_b) torch sparse CSR tensors, one dtype and device

    Returns
    -------
    (Σ n_b, Σ n_b) sparse CSR tensor
    """
    crow, col, offset_rows, offset_nnz = [], [], 0, 0
    for A in matrices:
        crow.append(A.crow_indices()[:-1] + offset_nnz)
        col.append(A.col_indices() + offset_rows)
        offset_rows += A.shape[0]
        offset_nnz += A.col_indices().shape[0]
    crow.append(crow[0].new_full((1,), offset_nnz))
    values = torch.cat([A.values() for A in matrices])
    return csr_tensor(torch.cat(crow), torch.cat(col), values, (offset_rows, offset_rows))
