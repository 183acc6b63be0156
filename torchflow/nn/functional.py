"""The flow layer as a function of the mesh: exp(s_i D_v) · features on any mesh, per call.

    flow(mesh, v, features)[i] = exp(s_i D_v) · features,   D_v = I_FV [v]•ᵀ grad

Nothing is bound to a mesh: the per-mesh work (D_v's CSR pattern, the hat gradients
and the I_FV weights) is cached on each :class:`~torchflow.TriMesh` by
:meth:`~torchflow.CovariantDerivative.of`, so a dataset that keeps its meshes pays it
once per mesh, and every later call costs one gather and segment sum per field plus
the solve.

Schemes (:mod:`torchflow.schemes`): ``scheme="auto"`` (default) keeps the thesis's D_v for a
field whose output stays within its features' range widened by twice the range on either side
(column by column; for the default features, the positions, within the bounding box widened by
10 % of its diagonal, as :func:`torchflow.flowlines`), and solves the others with the monotone
S_v, which keeps every output within its features' range. So no field's output leaves its
features' range by more than twice the range, whatever the mesh: max|out| ≤ 5 max|features|.
``return_info=True`` says which ran for each field, and why.

Batches: a (B, |F|, 3) stack of fields on one mesh, or lists of meshes, fields and
features. ``batch="block"`` solves the whole batch as one block-diagonal system
diag(D_1, …, D_B) (one Krylov basis, one product per step for all fields);
``batch="loop"`` solves the fields one by one. Which is faster is measured in
benchmarks/bench_training.py (see ``batch="auto"``).
"""
import math
import warnings
from dataclasses import dataclass
from typing import List

import torch

from .. import time_grid
from .._eager import eager_under_compile
from .._stack import outside_stacklevel
from ..expm import default_tol, expm_multiply, refuse_transforms, tolerance_floor
from ..mesh import TriMesh
from ..operators import CovariantDerivative, StableDerivative, csr_tensor
from ..schemes import SchemeChoice, SchemeWarning, check_scheme, range_certificate, stable_flow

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


@dataclass
class FlowInfo:
    """What one call of :func:`flow` did, field by field.

    Fields are in the order of the batch (B fields on one mesh), or of the list of meshes
    and each one's batch.

    Attributes
    ----------
    schemes : list of :class:`~torchflow.schemes.SchemeChoice`
        The derivation each field ran (``.scheme``), why (``.reason``), and the rows of the
        thesis's output that left their range (``.escaped``, (|V|,) bool; None where the
        thesis's flow was not computed).
    amplification : list of float
        max|output| / max|features| of each field (1 for all-zero features).
    """

    schemes: List[SchemeChoice]
    amplification: List[float]


# A graph break for torch.compile: a compiled model runs the solve eagerly, gradients included.
@eager_under_compile
def flow(mesh, v, features=None, *, t=None, n=None, times=None, method="krylov", tol=None, batch="auto",
         scheme="auto", return_info=False):
    """Transport features along tangent fields: exp(s_i D_v) · features at n times.

    Parameters
    ----------
    mesh : TriMesh, or a list of TriMesh
    v : (|F|, 3) or (B, |F|, 3) tensor, the mesh's dtype and device; a list (one per mesh) for a list of meshes
        The field's normal component does not enter D_v. One (|F|, 3) field with (B, |V|, C)
        features flows each of the B feature sets (in one solve; FlowInfo then has one entry).
    features : (|V|, C) or (B, |V|, C) tensor, optional; a list (or None) for a list of meshes
        Default the vertex positions (C = 3: the flowlines from every vertex).
    t : float or 0-d tensor, optional
        Final time; samples at ``linspace(0, t, n)``. A tensor that requires grad keeps it:
        the output is differentiable in t.
    n : int
        Samples, at least 2; required with t (a layer's output size must not depend on the
        mesh, as :func:`torchflow.flowlines`'s default round(300 |t| / r_M) does).
    times : 1-D sequence, optional
        Explicit times instead of t and n.
    method, tol : passed to :func:`torchflow.expm_multiply` (tol default 1e-8 for
        float64, 1e-5 for float32, relative to each field's feature columns).
    batch : {"auto", "block", "loop"}
        How B fields (or a list of meshes with equal times) are solved: ``"block"`` as one
        block-diagonal system, ``"loop"`` one after the other, ``"auto"`` block while the
        batch has at most ``BLOCK_MAX_VERTICES`` vertices in all.
    scheme : {"auto", "thesis", "stable"}
        The derivation (see the module notes): ``"thesis"`` D_v, ``"stable"`` the monotone
        S_v (outputs within the features' range), ``"auto"`` the thesis's where its output
        stays within the range widened as the module notes say, with a
        :class:`~torchflow.schemes.SchemeWarning` for the fields that fell back to S_v.
    return_info : bool
        Also return a :class:`FlowInfo`.

    Returns
    -------
    (n, |V|, C) tensor, (B, n, |V|, C) for a batch, or a list of these for a list of meshes;
    with ``return_info=True`` a pair (that, FlowInfo).

    Gradients reach v, the features, and the vertex positions where ``mesh.vertices``
    requires grad (through the scheme that ran).

    Inside a ``torch.autocast`` region the solve runs in the mesh's dtype with autocast off
    (as torch runs its numerically sensitive ops in float32): fields and features of a lower
    precision (bfloat16, float16) are cast up, and the output has the mesh's dtype. Outside
    one, a dtype other than the mesh's is refused.
    """
    devices = {m.device.type for m in (mesh if isinstance(mesh, (list, tuple)) else [mesh]) if isinstance(m, TriMesh)}
    if any(_autocast_enabled(device) for device in devices):
        with torch.autocast(devices.pop(), enabled=False):
            return flow(*_in_mesh_dtype(mesh, v, features), t=t, n=n, times=times, method=method, tol=tol,
                        batch=batch, scheme=scheme, return_info=return_info)
    if batch not in BATCH_MODES:
        raise ValueError(f"batch must be one of {BATCH_MODES}, got {batch!r}")
    check_scheme(scheme)
    refuse_transforms(*(v if isinstance(v, (list, tuple)) else [v]),
                      *(features if isinstance(features, (list, tuple)) else [features]), t, times)
    if _one_field_many_features(mesh, v, features):
        # One operator and one solve for all of them: the B feature sets side by side as columns.
        B, n_vertices, C = features.shape
        columns = features.permute(1, 0, 2).reshape(n_vertices, B * C)
        solved = flow(mesh, v, columns, t=t, n=n, times=times, method=method, tol=tol, batch=batch, scheme=scheme,
                      return_info=return_info)
        out, info = solved if return_info else (solved, None)
        out = out.view(out.shape[0], n_vertices, B, C).permute(2, 0, 1, 3)
        return (out, info) if return_info else out
    if isinstance(mesh, (list, tuple)):
        result, outputs, choices, pieces = _flow_list(mesh, v, features, t, n, times, method, tol, batch, scheme)
    else:
        positions = features is None
        fields, features, batched = _check_one_mesh(mesh, v, features)
        sample_times = time_grid.sample_times(mesh, t, n, times, require_n=True)
        pieces = [(mesh, field, X, positions) for field, X in zip(fields, features)]
        outputs, choices = _solve_schemes(pieces, sample_times, method, tol, batch, scheme)
        result = torch.stack(outputs) if batched else outputs[0]
    if not return_info:
        return result
    amplification = [_amplification(X, out) for (_, _, X, _), out in zip(pieces, outputs)]
    return result, FlowInfo(choices, amplification)


def _autocast_enabled(device_type):
    try:
        return torch.is_autocast_enabled(device_type)
    except TypeError:  # torch before 2.4: one query per device type
        return torch.is_autocast_cpu_enabled() if device_type == "cpu" else torch.is_autocast_enabled()


def _in_mesh_dtype(mesh, v, features):
    """(mesh, v, features) with floating tensors of a lower precision cast to their mesh's dtype."""
    def cast(x, target):
        if isinstance(x, torch.Tensor) and x.is_floating_point() and x.dtype != target.dtype and x.element_size() < target.vertices.element_size():
            return x.to(target.dtype)
        return x

    if isinstance(mesh, (list, tuple)):
        features = [None] * len(mesh) if features is None else features
        if isinstance(v, (list, tuple)) and isinstance(features, (list, tuple)) and len(v) == len(features) == len(mesh):
            v = [cast(field, m) for field, m in zip(v, mesh)]
            features = [cast(x, m) for x, m in zip(features, mesh)]
        return mesh, v, features
    return mesh, cast(v, mesh), cast(features, mesh)


def _one_field_many_features(mesh, v, features):
    """Whether the call is one (|F|, 3) field on one mesh with (B, |V|, C) features."""
    return (isinstance(mesh, TriMesh) and isinstance(v, torch.Tensor) and v.ndim == 2
            and isinstance(features, torch.Tensor) and features.ndim == 3 and features.shape[1] == mesh.n_vertices)


def _amplification(features, output):
    largest = float(features.detach().abs().max())
    return float(output.detach().abs().max()) / largest if largest > 0 else 1.0


def _flow_list(meshes, fields, features, t, n, times, method, tol, batch, scheme):
    """(per-mesh results, the flat outputs, their SchemeChoices, the flat pieces)."""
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
        stack, stacked_features, was_batched = _check_one_mesh(mesh, v, feature)
        grids.append(time_grid.sample_times(mesh, t, n, times, require_n=True))
        problems.append([(mesh, field, X, feature is None) for field, X in zip(stack, stacked_features)])
        batched.append(was_batched)
    shared = all(g.shape == grids[0].shape and g.dtype == grids[0].dtype and bool((g == grids[0]).all()) for g in grids)
    channels = {X.shape[-1] for pieces in problems for _, _, X, _ in pieces}
    flat_pieces = [piece for pieces in problems for piece in pieces]
    if shared and len(channels) == 1:
        flat, choices = _solve_schemes(flat_pieces, grids[0], method, tol, batch, scheme)
    else:
        flat, choices = [], []
        for pieces, grid in zip(problems, grids):
            outs, mesh_choices = _solve_schemes(pieces, grid, method, tol, batch, scheme)
            flat += outs
            choices += mesh_choices
    per_mesh, start = [], 0
    for pieces in problems:
        per_mesh.append(flat[start : start + len(pieces)])
        start += len(pieces)
    result = [torch.stack(outs) if was_batched else outs[0] for outs, was_batched in zip(per_mesh, batched)]
    return result, flat, choices, flat_pieces


def _solve_schemes(pieces, times, method, tol, batch, scheme):
    """Outputs (n, |V_b|, C) of the pieces (mesh, v, features, whether the features are the
    positions) under ``scheme``, and a SchemeChoice for each."""
    if scheme == "stable":
        return _solve_stable(pieces, times, method, tol, batch), [SchemeChoice("stable", "asked for")] * len(pieces)
    operators = [CovariantDerivative.of(mesh)(v, check=False) for mesh, v, _, _ in pieces]
    outputs = _solve([(D, X) for D, (_, _, X, _) in zip(operators, pieces)], times, method, tol, batch)
    if scheme == "thesis":
        return outputs, [SchemeChoice("thesis", "asked for")] * len(pieces)
    choices, redo = [], []
    for index, ((mesh, _, X, positions), out) in enumerate(zip(pieces, outputs)):
        # Positions get the bounding box's diagonal as every axis's extent, as in flowlines.
        extent = mesh.bbox_diagonal if positions else None
        widened = "by 10 % of the bounding box's diagonal" if positions else "by twice the range"
        failed = range_certificate(X, out, default_tol(X.dtype, tol), extent=extent)
        count = int(failed.sum())
        if count:
            first = torch.nonzero(failed).flatten()[:5].tolist()
            choices.append(SchemeChoice("stable", f"{count} of {mesh.n_vertices} rows of the thesis's output left "
                                        f"their features' range widened {widened} (first rows {first})", failed))
            redo.append(index)
        else:
            choices.append(SchemeChoice("thesis", "every row of the thesis's output stayed within its features' range "
                                        f"widened {widened}", failed))
    if redo:
        which = f" (fields {redo[:5]}); field {redo[0]}:" if len(pieces) > 1 else ":"
        warnings.warn(f"scheme='auto' ran the stable derivation for {len(redo)} of {len(pieces)} fields{which} "
                      f"{choices[redo[0]].reason}. FlowInfo.schemes (return_info=True) has each field's scheme.",
                      SchemeWarning, stacklevel=outside_stacklevel())
        for index, out in zip(redo, _solve_stable([pieces[i] for i in redo], times, method, tol, batch)):
            outputs[index] = out
    return outputs, choices


def _solve_stable(pieces, times, method, tol, batch):
    """exp(s S_v) · features for each piece; negative times through :func:`~torchflow.schemes.stable_flow`."""
    if bool((times >= 0).all()):
        operators = [StableDerivative.of(mesh)(v, check=False) for mesh, v, _, _ in pieces]
        return _solve([(S, X) for S, (_, _, X, _) in zip(operators, pieces)], times, method, tol, batch)
    return [stable_flow(mesh, v, X, times, check=False, method=method, tol=tol)[0] for mesh, v, X, _ in pieces]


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
    tolerance = max(default_tol(X.dtype, tol) / math.sqrt(len(pieces)), tolerance_floor(X.dtype))
    out = expm_multiply(D, X, times, method=method, tol=tolerance)
    sizes = [D.shape[0] for D, _ in pieces]
    return [part * scale for part, scale in zip(torch.split(out, sizes, dim=1), scales)]


def samples_as_channels(out):
    """The time samples of :func:`flow`'s output moved into the channels, for a per-vertex next layer.

    Parameters
    ----------
    out : (n, |V|, C) or (B, n, |V|, C) tensor

    Returns
    -------
    (|V|, n·C) or (B, |V|, n·C) tensor
        Channel s·C + c is channel c at time s_s.
    """
    if not isinstance(out, torch.Tensor) or out.ndim not in (3, 4):
        raise ValueError(f"out must be flow's (n, |V|, C) or (B, n, |V|, C) output, got {getattr(out, 'shape', type(out))}")
    moved = out.movedim(-3, -2)
    return moved.reshape(*moved.shape[:-2], -1)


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
