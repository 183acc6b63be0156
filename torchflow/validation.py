"""Checking, repairing and describing triangle meshes before a flow is computed on them.

* :func:`check_mesh` raises :class:`MeshError` on meshes the flow cannot be computed on and warns
  (:class:`MeshWarning`) on meshes where it can, but may blow up or be meaningless locally.
* :func:`repair_mesh` makes the explicit, reported repairs: dropping degenerate faces, removing
  unreferenced vertices, merging vertices at identical positions.
* :func:`mesh_report` counts everything above plus basic statistics (backs ``torchflow info``).

Conventions shared by all three, so that they agree with each other:

* The mesh scale is the diagonal of the bounding box of the *referenced* vertices, so that removing
  unreferenced vertices never changes a verdict.
* A face is degenerate when it repeats a vertex index or its area is <= 1e-12 * bbox_diag^2.
* Unreferenced vertices are not a problem: they have no area and the flow leaves them where they
  are. They are counted by :func:`mesh_report` and removed by :func:`repair_mesh`, never warned
  about (a raw scan such as the Stanford bunny would warn on every load).

Geometry is evaluated in float64 on detached copies: float32 rounding alone would give exactly
collinear triangles an area of ~1e-8 relative to the mesh scale and hide them from the check.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from typing import List, Optional, Tuple

import torch

from . import _pages, topology
from ._gather import gather_rows

__all__ = [
    "MeshError",
    "MeshWarning",
    "ZERO_AREA_FACTOR",
    "check_mesh",
    "checked_mesh",
    "FaceGeometry",
    "repair_mesh",
    "RepairReport",
    "mesh_report",
    "MeshReport",
]

ZERO_AREA_FACTOR = 1e-12
"""A face is zero-area when its area is <= ZERO_AREA_FACTOR * bbox_diag**2."""

# Edges per chunk of the fold-over check (see _fold_overs).
_CHUNK = 2**16

_LISTED = 5
_REPAIR_HINT = "call TriMesh.repair(drop_degenerate=True) or torchflow.validation.repair_mesh"


class MeshError(ValueError):
    """A mesh the flow cannot be computed on (broken input or topology)."""


class MeshWarning(UserWarning):
    """A mesh the flow can be computed on, but whose result may be unreliable in places."""


def _listing(items, total: Optional[int] = None) -> str:
    """The first few items, comma-separated, with "..." when there are more than shown."""
    items = items.tolist() if isinstance(items, torch.Tensor) else list(items)
    total = len(items) if total is None else total
    shown = ", ".join(str(item) for item in items[:_LISTED])
    return shown + (", ..." if total > _LISTED else "")


def _plural(count: int, singular: str, plural: Optional[str] = None) -> str:
    return f"{count} {singular if count == 1 else (plural or singular + 's')}"


def _as_checked_tensors(vertices, faces) -> Tuple[torch.Tensor, torch.Tensor]:
    """Shape, dtype and emptiness checks; returns the vertices and the faces as long."""
    vertices = torch.as_tensor(vertices)
    faces = torch.as_tensor(faces)
    if vertices.ndim != 2 or vertices.shape[1] != 3:
        raise MeshError(f"vertices must have shape (V, 3), got {tuple(vertices.shape)}")
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise MeshError(f"faces must have shape (F, 3) (triangles only), got {tuple(faces.shape)}")
    if vertices.dtype not in (torch.float32, torch.float64):
        raise MeshError(f"vertices must be float32 or float64, got {vertices.dtype}")
    if faces.dtype.is_floating_point or faces.dtype.is_complex or faces.dtype == torch.bool:
        raise MeshError(f"faces must be an integer tensor, got {faces.dtype}")
    if vertices.shape[0] == 0 or faces.shape[0] == 0:
        raise MeshError(f"empty mesh: {vertices.shape[0]} vertices, {faces.shape[0]} faces")
    return vertices, faces.long()


def _out_of_range_problem(faces: torch.Tensor, n_vertices: int) -> Optional[str]:
    # One reduction clears the usual mesh; the masks that name the offenders only on a failure.
    lowest, highest = torch.aminmax(faces)
    if int(lowest) >= 0 and int(highest) < n_vertices:
        return None
    outside = (faces < 0) | (faces >= n_vertices)
    bad_faces = outside.any(dim=1).nonzero().flatten()
    if len(bad_faces) == 0:
        return None
    first_bad_corner = outside[bad_faces].long().argmax(dim=1)
    examples = [
        f"face {f} (index {i})"
        for f, i in zip(bad_faces[:_LISTED].tolist(), faces[bad_faces, first_bad_corner][:_LISTED].tolist())
    ]
    return (
        f"faces reference vertex indices out of range [0, {n_vertices}): {_plural(len(bad_faces), 'face')}, "
        f"first: {_listing(examples, len(bad_faces))}"
    )


def _raise_if_out_of_range(faces: torch.Tensor, n_vertices: int) -> None:
    problem = _out_of_range_problem(faces, n_vertices)
    if problem:
        raise MeshError(problem)


def _raise_if_any(problems: List[str]) -> None:
    if problems:
        raise MeshError("; ".join(problems))


def _non_finite_vertices(vertices: torch.Tensor) -> torch.Tensor:
    # A finite sum clears the usual mesh in one pass with no temporary (NaN and inf propagate;
    # an overflowing sum only sends it to the per-vertex check).
    if math.isfinite(float(vertices.detach().sum())):
        return vertices.new_empty((0,), dtype=torch.long)
    return (~torch.isfinite(vertices).all(dim=1)).nonzero().flatten()


def _repeated_index_mask(faces: torch.Tensor) -> torch.Tensor:
    return (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])


def _bbox_diag(points: torch.Tensor, corner_index: torch.Tensor, extent: torch.Tensor) -> float:
    """Bounding-box diagonal of the referenced vertices with finite positions.

    ``extent`` (3,): the corners' extent by coordinate, max − min over every referenced vertex;
    where it is finite, so is every corner, and it is the answer. Otherwise the corners are
    gathered again, (3, 3F) from ``points`` (3, V) at ``corner_index`` (3F,), and the vertices
    with a non-finite coordinate left out (repair and reports see such meshes; the checks refuse
    them before measuring anything).
    """
    if not bool(torch.isfinite(extent).all()):
        corners = points.index_select(1, corner_index)
        counted = torch.isfinite(corners).all(dim=0)
        # Masked in place of a compaction (a copy of the corners): the others are ±inf, never extremes.
        extent = torch.where(counted, corners, -math.inf).amax(1) - torch.where(counted, corners, math.inf).amin(1)
        if not bool(torch.isfinite(extent).all()):
            return float("nan")
    return float(torch.linalg.vector_norm(extent))


def _face_vectors(vertices: torch.Tensor, faces: torch.Tensor) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor, float]:
    """(F, 3) float64 each: the edges x0 − x2 and x1 − x0, and their cross product
    (x1 − x0) × (x2 − x0), whose norm is twice the face area; and the mesh scale, :func:`_bbox_diag`.

    Each on its own buffer from :func:`torchflow._pages.empty` (a mesh keeps the cross product).
    The corners are gathered a coordinate at a time from a (3, V) copy of the positions (at
    millions of vertices three gathers from separate coordinate arrays take half the time of
    one of rows of three: fewer cache misses), into one (3F,) buffer that each coordinate
    reuses once its edges are written: a third of the fresh memory of all corners at once
    (at 2.6M vertices 126 MB in place of 377, a page fault per 4 KiB). The cross product is
    −((x1 − x0) × (x0 − x2)), exactly the mesh's own ``_face_cross`` (negating a factor of
    a cross product negates it exactly), with no buffer for x2 − x0.
    """
    n_faces = faces.shape[0]
    points = vertices.detach().t().double().contiguous()

    def buffer(*shape):
        return _pages.empty(shape, dtype=torch.float64, device=vertices.device)

    corner_index = faces.reshape(-1)
    corners = buffer(n_faces, 3)
    from_last, to_second, cross = buffer(n_faces, 3), buffer(n_faces, 3), buffer(n_faces, 3)
    extent = points.new_empty(3)
    for coordinate, (x0, x1, x2), edge_to_first, edge_to_second, span in zip(
        points, [corners.unbind(1)] * 3, from_last.unbind(1), to_second.unbind(1), extent
    ):
        torch.index_select(coordinate, 0, corner_index, out=corners.view(-1))
        # Coordinate by coordinate: aminmax along a dimension is several times slower on the CPU.
        lowest, highest = torch.aminmax(corners)
        span.copy_(highest - lowest)
        torch.sub(x0, x2, out=edge_to_first)
        torch.sub(x1, x0, out=edge_to_second)
    bbox_diag = _bbox_diag(points, corner_index, extent)
    torch.linalg.cross(to_second, from_last, dim=1, out=cross).neg_()
    return from_last, to_second, cross, bbox_diag


def _zero_area_mask(face_cross: torch.Tensor, repeated: torch.Tensor, bbox_diag: float) -> Tuple[torch.Tensor, float, torch.Tensor]:
    """Faces without repeated indices whose area is <= ZERO_AREA_FACTOR * bbox_diag^2, the threshold, the areas."""
    threshold = ZERO_AREA_FACTOR * bbox_diag * bbox_diag
    area = torch.linalg.vector_norm(face_cross, dim=1).mul_(0.5)
    return (area <= threshold) & ~repeated, threshold, area


def _unit_normals(face_cross: torch.Tensor, areas: torch.Tensor) -> torch.Tensor:
    """(F, 3): face_cross / (2 * areas), the formula of ``TriMesh.face_normals`` (NaN on zero-area faces)."""
    normals = _pages.empty(face_cross.shape, dtype=face_cross.dtype, device=face_cross.device)
    return torch.div(face_cross, (2.0 * areas).unsqueeze(1), out=normals)


def _fold_overs(normals: torch.Tensor, two_face_halfedges, fold_cos: float) -> Tuple[torch.Tensor, torch.Tensor]:
    """Neighbouring face pairs (K, 2) whose unit normals have cosine < fold_cos, and those cosines.

    Across each edge with exactly two faces (``topology._two_face_halfedges``: the edges, their
    lower and upper half-edges), each pair once, lower face first, in face order (of the pair's
    lower half-edge): one cosine per edge, not one per half-edge. By chunks of ``_CHUNK`` edges
    into work buffers of a few MB, reused from chunk to chunk (at millions of faces whole-array
    ones are fresh memory, a page fault per 4 KiB); a bool per edge marks the folds, whose
    cosines are then computed again, on the few.
    """
    _, lower, upper = two_face_halfedges
    n_pairs = lower.numel()
    folded = torch.empty(n_pairs, dtype=torch.bool, device=lower.device)
    size = min(_CHUNK, n_pairs)
    work = (torch.empty((2, size), dtype=lower.dtype, device=lower.device),
            torch.empty((3, size), dtype=normals.dtype, device=normals.device))
    for start in range(0, n_pairs, _CHUNK):
        rows = slice(start, start + _CHUNK)
        _, _, cosines = _pair_cosines(normals, lower[rows], upper[rows], work)
        # Zero-area faces have NaN normals, and NaN < fold_cos is false: they never count as
        # folds (they are reported as degenerate instead).
        torch.lt(cosines, fold_cos, out=folded[rows])
    folds = folded.nonzero().flatten()
    folds = folds.index_select(0, lower.index_select(0, folds).argsort())
    face, other, cosines = _pair_cosines(normals, lower.index_select(0, folds), upper.index_select(0, folds))
    return torch.stack([face, other], dim=1), cosines


def _pair_cosines(normals, lower, upper, work=None):
    """The faces of half-edges ``lower`` and ``upper`` (P,) each and their normals' cosines (P,).

    ``work``: buffers (2, ≥ P) of the index dtype and (3, ≥ P) of the normals' for the results
    and the gathered columns; new ones by default.
    """
    count = lower.numel()
    if work is None:
        work = (lower.new_empty((2, count)), normals.new_empty((3, count)))
    face, other = work[0][:, :count]
    cosines, own, theirs = work[1][:, :count]
    # Half-edge ids are non-negative: truncation is the floor, and cheaper.
    torch.div(lower, 3, rounding_mode="trunc", out=face)
    torch.div(upper, 3, rounding_mode="trunc", out=other)
    # dot_rows' sum, a coordinate at a time into the work buffers: no (P, 3) gathers.
    first, *rest = normals.unbind(1)
    torch.mul(torch.index_select(first, 0, face, out=own), torch.index_select(first, 0, other, out=theirs), out=cosines)
    for column in rest:
        cosines.addcmul_(torch.index_select(column, 0, face, out=own), torch.index_select(column, 0, other, out=theirs))
    return face, other, cosines


def _edge_faces(topo: topology.EdgeTopology, edge_ids: torch.Tensor) -> List[List[int]]:
    starts, counts = topo.edge_start[edge_ids].tolist(), topo.edge_face_count[edge_ids].tolist()
    by_edge = topo.halfedges_by_edge
    return [(by_edge[start : start + count] // 3).tolist() for start, count in zip(starts, counts)]


def _edge_names(topo: topology.EdgeTopology, edge_ids: torch.Tensor, what: str) -> str:
    shown = edge_ids[:_LISTED]
    names = [
        f"edge ({a}, {b}) {what} {', '.join(map(str, faces))}"
        for (a, b), faces in zip(topo.edges[shown].tolist(), _edge_faces(topo, shown))
    ]
    return _listing(names, len(edge_ids))


#: Headroom kept from the dtype's limits by the squares of areas and of squared edge lengths.
_RANGE_MARGIN = 10.0


def _dtype_range_problem(dtype, faces, face_cross, vertices, bbox_diag) -> Optional[str]:
    """Areas or squared edge lengths whose squares overflow or underflow in the mesh's dtype.

    The checks above run in float64; the operators do not, and they form squares of areas
    and of squared lengths (norms of cross products, cotangent weights). A float32 mesh
    at scale 1e12 gets inf or NaN there, one at scale 1e-12 zeros, deep inside the first
    operator; scales 1e-8 to 1e8 (areas 1e-18 to 1e16) work.

    Faces that pass the zero-area check have area > 1e-12 d² and squared edges > 4e-24 d²
    (d the bounding-box diagonal), and none exceeds d²; where those bounds already keep the
    squares in range (float64 at any everyday scale) no pass over the faces is needed.
    """
    limits = torch.finfo(dtype)
    # Products, not powers: a Python float's ** raises OverflowError where * gives inf.
    squared_diag = bbox_diag * bbox_diag
    if (4e-24 * squared_diag) * (4e-24 * squared_diag) > limits.tiny * _RANGE_MARGIN and (
        squared_diag * squared_diag * _RANGE_MARGIN < limits.max
    ):
        return None
    area = 0.5 * torch.linalg.vector_norm(face_cross, dim=1)
    corners = gather_rows(vertices.detach().double(), faces)
    squared_edges = (corners - corners.roll(-1, dims=1)).square().sum(2)
    largest = max(float(area.max()), float(squared_edges.max()))
    # Norms square their entries: areas of 1e-180 already come out as 0 in float64.
    smallest = min(
        float(torch.where(area > 0, area, math.inf).min()), float(torch.where(squared_edges > 0, squared_edges, math.inf).min())
    )
    name = str(dtype).replace("torch.", "")
    hint = "rescale the vertices (e.g. to unit size)" + (" or use float64" if dtype != torch.float64 else "")
    if not largest * largest * _RANGE_MARGIN < limits.max:
        return (
            f"the mesh is too large for {name}: face areas and squared edge lengths reach "
            f"{f'{largest:.3g}' if math.isfinite(largest) else 'beyond float64'}, and "
            f"their squares overflow {name} (largest {limits.max:.3g}) inside the operators — {hint}"
        )
    if not smallest * smallest > limits.tiny * _RANGE_MARGIN:
        return (
            f"the mesh is too small for {name}: face areas or squared edge lengths go down to {smallest:.3g}, and their squares "
            f"underflow {name} (smallest normal {limits.tiny:.3g}) inside the operators — {hint}"
        )
    return None


def _zero_area_problem(zero_area: torch.Tensor, threshold: float) -> Optional[str]:
    ids = zero_area.nonzero().flatten()
    if len(ids) == 0:
        return None
    return (
        f"{_plural(len(ids), 'zero-area face')} (area <= 1e-12 * bbox_diag^2 = {threshold:.3g}): "
        f"first {_listing(ids)} — {_REPAIR_HINT}"
    )


def _pinch_caution(fan_count: torch.Tensor) -> Optional[str]:
    ids = (fan_count > 1).nonzero().flatten()
    if len(ids) == 0:
        return None
    examples = [f"{v} ({n} fans)" for v, n in zip(ids[:_LISTED].tolist(), fan_count[ids[:_LISTED]].tolist())]
    return (
        f"{_plural(len(ids), 'non-manifold (pinch) vertex', 'non-manifold (pinch) vertices')} whose faces form "
        f"separate fans: first {_listing(examples, len(ids))} — flowlines through them "
        "can jump between sheets; split these vertices (one copy per fan) to make the surface manifold"
    )


def _fold_caution(pairs: torch.Tensor, cosines: torch.Tensor, fold_cos: float) -> Optional[str]:
    if len(pairs) == 0:
        return None
    examples = [f"faces {a} & {b} (cos {c:.3f})" for (a, b), c in zip(pairs[:_LISTED].tolist(), cosines[:_LISTED].tolist())]
    return (
        f"{_plural(len(pairs), 'fold-over')} (neighbouring faces with normal cosine < {fold_cos}): first "
        f"{_listing(examples, len(pairs))} — the surface doubles back there, which can make "
        "the thesis's flow blow up (scheme='auto' checks for that)"
    )


@dataclass(frozen=True)
class FaceGeometry:
    """The float64 face geometry :func:`check_mesh` computed, for :class:`~torchflow.TriMesh` to keep.

    Attributes
    ----------
    cross : (F, 3) float64, (x1 - x0) x (x2 - x0)
    areas : (F,) float64, |cross| / 2
    normals : (F, 3) float64, cross / |cross|
    from_last, to_second : (F, 3) float64, the edges x0 - x2 and x1 - x0 (for the hat
        gradients, :func:`torchflow.operators.gradient.hat_gradients_from_edges`)
    """

    cross: torch.Tensor
    areas: torch.Tensor
    normals: torch.Tensor
    from_last: torch.Tensor
    to_second: torch.Tensor


def check_mesh(vertices, faces, *, strict: bool = False, fold_cos: float = -0.9) -> topology.EdgeTopology:
    """Raise on meshes the flow cannot be computed on; warn on ones where it may misbehave.

    Sizes: vertices (V, 3) float32/float64, faces (F, 3) integer.

    Returns the edge table it built (``topology.edge_topology(faces)``), which
    :class:`~torchflow.TriMesh` keeps, so that validation is the one pass over the topology.

    Parameters
    ----------
    vertices : (V, 3) float32 or float64 tensor
    faces : (F, 3) integer tensor
    strict : bool, default False
        Turn the warnings (pinch vertices, fold-overs) into errors.
    fold_cos : float, default -0.9
        Neighbouring faces whose unit normals have a cosine below this are a fold-over.

    Raises
    ------
    MeshError
        Naming each problem, its count and the first few offending indices, checked in stages
        (each stage needs the previous one to pass): shapes, dtypes, empty mesh; then non-finite
        positions, indices out of [0, V), faces repeating an index; then areas or squared edge
        lengths whose squares overflow or underflow the vertices' dtype (float32: areas
        outside about 1e-18 to 1e18; rescale or use float64); then zero-area faces
        (area <= 1e-12 * bbox_diag^2), edges with more than two faces, neighbouring faces that
        traverse their shared edge in the same direction. With ``strict``, also the warnings below.

    Warns
    -----
    MeshWarning
        Non-manifold (pinch) vertices, whose faces form several fans; fold-overs.

    Notes
    -----
    Unreferenced vertices are accepted silently: the flow leaves them fixed.
    """
    return checked_mesh(vertices, faces, strict=strict, fold_cos=fold_cos, stacklevel=3)[0]


def checked_mesh(vertices, faces, *, strict: bool = False, fold_cos: float = -0.9, stacklevel: int = 2):
    """:func:`check_mesh`, returning the float64 face geometry it computed as well.

    Returns
    -------
    topology : EdgeTopology
    geometry : FaceGeometry
        Computed from ``vertices.detach().double()``: for float64 vertices that do not require
        grad these are exactly the mesh's ``_face_cross``, ``face_areas`` and ``face_normals``.
    """
    vertices, faces = _as_checked_tensors(vertices, faces)
    non_finite = _non_finite_vertices(vertices)
    repeated = _repeated_index_mask(faces)
    problems = []
    if len(non_finite):
        problems.append(
            f"{_plural(len(non_finite), 'vertex', 'vertices')} with non-finite positions (NaN or inf): "
            f"first {_listing(non_finite)}"
        )
    out_of_range = _out_of_range_problem(faces, vertices.shape[0])
    if out_of_range:
        problems.append(out_of_range)
    if bool(repeated.any()):
        ids = repeated.nonzero().flatten()
        examples = [f"{f} {tuple(faces[f].tolist())}" for f in ids[:_LISTED].tolist()]
        problems.append(
            f"{_plural(len(ids), 'face')} repeating a vertex index: first "
            f"{_listing(examples, len(ids))} — {_REPAIR_HINT}"
        )
    _raise_if_any(problems)

    from_last, to_second, face_cross, bbox_diag = _face_vectors(vertices, faces)
    range_problem = _dtype_range_problem(vertices.dtype, faces, face_cross, vertices, bbox_diag)
    _raise_if_any([range_problem] if range_problem else [])
    zero_area, threshold, areas = _zero_area_mask(face_cross, repeated, bbox_diag)
    # Faces repeating an index were refused above: the table needs no second look for them.
    topo = topology._edge_table(faces)
    nonmanifold = topology.nonmanifold_edges(faces, topology=topo)
    # Shared by the orientation check and the fold-overs.
    two_face_halfedges = topology._two_face_halfedges(topo)
    inconsistent = topology._same_direction(topo, *two_face_halfedges)
    problems = [_zero_area_problem(zero_area, threshold)]
    if len(nonmanifold):
        problems.append(
            f"{_plural(len(nonmanifold), 'non-manifold edge')} (used by more than 2 faces): first "
            f"{_edge_names(topo, nonmanifold, 'with faces')} — the flow needs at most two faces per edge"
        )
    if len(inconsistent):
        problems.append(
            f"{_plural(len(inconsistent), 'inconsistently oriented edge')} (both faces traverse it in the same "
            f"direction): first {_edge_names(topo, inconsistent, 'between faces')} — reorient the "
            "faces so that neighbours agree, e.g. with trimesh.repair.fix_winding"
        )
    _raise_if_any([problem for problem in problems if problem])

    normals = _unit_normals(face_cross, areas)
    pairs, cosines = _fold_overs(normals, two_face_halfedges, fold_cos)
    cautions = [
        caution
        for caution in (
            # Every edge has at most two faces, consistently oriented (checked above): the
            # rotation's orbits are the fans, with no second pass over the orientation.
            _pinch_caution(topology._rotation_fan_count(faces, vertices.shape[0], topo)),
            _fold_caution(pairs, cosines, fold_cos),
        )
        if caution
    ]
    if strict:
        _raise_if_any(cautions)
    for caution in cautions:
        warnings.warn(caution, MeshWarning, stacklevel=stacklevel)
    return topo, FaceGeometry(face_cross, areas, normals, from_last, to_second)


@dataclass
class RepairReport:
    """What :func:`repair_mesh` changed.

    Attributes
    ----------
    n_vertices_before, n_vertices_after, n_faces_before, n_faces_after : int
    removed_faces : (K,) long
        Old ids of the dropped faces (repeated index or zero area), ascending.
    n_repeated_index_faces, n_zero_area_faces : int
        The two kinds of dropped faces (a face counts once, as repeated-index if it is both).
    merged_vertices : (M,) long
        Old ids of vertices whose faces were redirected to an earlier vertex at the same position.
    removed_vertices : (R,) long
        Old ids of vertices absent from the output (unreferenced, including merged duplicates when
        ``remove_unreferenced``), ascending.
    vertex_map : (V_before,) long
        New index of each old vertex's position: for a merged duplicate the index of the vertex it
        was merged into; -1 where no output vertex has it.
    face_map : (F_before,) long
        New index of each old face, -1 for dropped faces.
    """

    n_vertices_before: int
    n_vertices_after: int
    n_faces_before: int
    n_faces_after: int
    removed_faces: torch.Tensor
    n_repeated_index_faces: int
    n_zero_area_faces: int
    merged_vertices: torch.Tensor
    removed_vertices: torch.Tensor
    vertex_map: torch.Tensor
    face_map: torch.Tensor

    @property
    def changed(self) -> bool:
        return bool(len(self.removed_faces) or len(self.merged_vertices) or len(self.removed_vertices))

    def __str__(self) -> str:
        if not self.changed:
            return f"mesh repair: nothing to change ({self.n_vertices_before} vertices, {self.n_faces_before} faces)"
        lines = [
            f"mesh repair: {self.n_vertices_before} -> {self.n_vertices_after} vertices, "
            f"{self.n_faces_before} -> {self.n_faces_after} faces"
        ]
        if len(self.removed_faces):
            lines.append(
                f"  dropped {_plural(len(self.removed_faces), 'degenerate face')} "
                f"({self.n_repeated_index_faces} repeating an index, {self.n_zero_area_faces} of zero area): "
                f"{_listing(self.removed_faces)}"
            )
        if len(self.merged_vertices):
            lines.append(
                f"  merged {_plural(len(self.merged_vertices), 'vertex', 'vertices')} into earlier ones at the same "
                f"position: {_listing(self.merged_vertices)}"
            )
        if len(self.removed_vertices):
            n_merged_removed = int(torch.isin(self.removed_vertices, self.merged_vertices).sum())
            lines.append(
                f"  removed {_plural(len(self.removed_vertices), 'vertex', 'vertices')} that no face uses"
                + (f" ({n_merged_removed} of them merged duplicates)" if n_merged_removed else "")
                + f": {_listing(self.removed_vertices)}"
            )
        return "\n".join(lines)


def repair_mesh(
    vertices,
    faces,
    *,
    drop_degenerate: bool = True,
    remove_unreferenced: bool = True,
    merge_duplicates: bool = False,
) -> Tuple[torch.Tensor, torch.Tensor, RepairReport]:
    """Explicit, reported repair: degenerate faces, unreferenced and duplicate vertices.

    Sizes: vertices (V, 3), faces (F, 3) -> vertices (V', 3), faces (F', 3), report.

    Steps, in this order: merge duplicates (so that faces collapsed by the merge are then dropped as
    degenerate), drop degenerate faces, remove the vertices no remaining face uses. The order of the
    remaining vertices and faces is kept.

    Parameters
    ----------
    vertices : (V, 3) float32 or float64 tensor
    faces : (F, 3) integer tensor, indices in [0, V)
    drop_degenerate : bool, default True
        Drop faces that repeat a vertex index or have area <= 1e-12 * bbox_diag^2.
    remove_unreferenced : bool, default True
        Remove vertices that no (remaining) face uses.
    merge_duplicates : bool, default False
        Redirect faces from each vertex to the first vertex with bit-for-bit the same position
        (patch seams in tessellated CAD models, STL files). Nearby but unequal positions are kept.

    Returns
    -------
    vertices : (V', 3) tensor, same dtype and device
    faces : (F', 3) long tensor
    report : RepairReport

    Raises
    ------
    MeshError
        On wrong shapes or dtypes, an empty mesh, or indices out of range (nothing sensible to repair).
    """
    vertices, faces = _as_checked_tensors(vertices, faces)
    n_vertices, n_faces = vertices.shape[0], faces.shape[0]
    _raise_if_out_of_range(faces, n_vertices)
    vertex_ids = torch.arange(n_vertices, device=faces.device)

    representative = vertex_ids
    if merge_duplicates:
        _, group = torch.unique(vertices.detach(), dim=0, return_inverse=True)
        first_of_group = torch.full((int(group.max()) + 1,), n_vertices, device=faces.device)
        first_of_group = first_of_group.scatter_reduce(0, group, vertex_ids, reduce="amin")
        representative = first_of_group[group]
        faces = representative[faces]
    merged = (representative != vertex_ids).nonzero().flatten()

    repeated = _repeated_index_mask(faces)
    _, _, face_cross, bbox_diag = _face_vectors(vertices, faces)
    zero_area, _, _ = _zero_area_mask(face_cross, repeated, bbox_diag)
    keep_face = ~(repeated | zero_area) if drop_degenerate else torch.ones_like(repeated)
    face_map = torch.full((n_faces,), -1, dtype=torch.long, device=faces.device)
    face_map[keep_face] = torch.arange(int(keep_face.sum()), device=faces.device)
    faces = faces[keep_face]

    if remove_unreferenced:
        keep_vertex = torch.bincount(faces.reshape(-1), minlength=n_vertices) > 0
    else:
        keep_vertex = torch.ones(n_vertices, dtype=torch.bool, device=faces.device)
    new_index = torch.full((n_vertices,), -1, dtype=torch.long, device=faces.device)
    new_index[keep_vertex] = torch.arange(int(keep_vertex.sum()), device=faces.device)

    report = RepairReport(
        n_vertices_before=n_vertices,
        n_vertices_after=int(keep_vertex.sum()),
        n_faces_before=n_faces,
        n_faces_after=int(faces.shape[0]),
        removed_faces=(~keep_face).nonzero().flatten(),
        n_repeated_index_faces=int((repeated & ~keep_face).sum()),
        n_zero_area_faces=int((zero_area & ~keep_face).sum()),
        merged_vertices=merged,
        removed_vertices=(~keep_vertex).nonzero().flatten(),
        vertex_map=new_index[representative],
        face_map=face_map,
    )
    return vertices[keep_vertex], new_index[faces], report


@dataclass
class MeshReport:
    """Counts and statistics of a mesh, as printed by ``torchflow info``.

    Topological counts (edges, loops, components, χ, genus, non-manifold and inconsistent elements,
    fold-overs) ignore faces that repeat a vertex index, which have no proper edges. ``genus`` is
    the total genus (2·components − χ − boundary_loops) / 2, given only for manifold, consistently
    oriented meshes without such faces, and ``None`` otherwise. Lengths are in the file's units;
    ``min_angle_deg`` and lengths skip faces with non-finite positions.
    """

    n_vertices: int
    n_unreferenced_vertices: int
    n_non_finite_vertices: int
    n_faces: int
    n_edges: int
    n_boundary_edges: int
    n_boundary_loops: int
    n_components: int
    euler_characteristic: int
    genus: Optional[int]
    n_repeated_index_faces: int
    n_zero_area_faces: int
    n_nonmanifold_edges: int
    n_nonmanifold_vertices: int
    n_inconsistent_edges: int
    n_fold_overs: int
    min_angle_deg: float
    min_edge_length: float
    max_edge_length: float
    bbox_diag: float
    range_problem: Optional[str] = None
    """Why the operators would overflow or underflow in the vertices' dtype at this scale, or None."""

    @property
    def n_degenerate_faces(self) -> int:
        return self.n_repeated_index_faces + self.n_zero_area_faces

    @property
    def is_closed(self) -> bool:
        return self.n_boundary_edges == 0

    def __str__(self) -> str:
        referenced = self.n_vertices - self.n_unreferenced_vertices
        vertices = f"{self.n_vertices} vertices"
        if self.n_unreferenced_vertices:
            vertices += f" ({referenced} used by faces, {self.n_unreferenced_vertices} unreferenced)"
        if self.is_closed:
            shape = "closed (no boundary)"
        else:
            shape = f"open: {_plural(self.n_boundary_loops, 'boundary loop')} of {self.n_boundary_edges} edges in total"
        genus = "genus not defined (non-manifold or inconsistent)" if self.genus is None else f"genus {self.genus}"
        defects = [
            (self.n_non_finite_vertices, "vertex with NaN/inf position", "vertices with NaN/inf positions"),
            (self.n_repeated_index_faces, "face repeating a vertex index", "faces repeating a vertex index"),
            (self.n_zero_area_faces, "zero-area face", None),
            (self.n_nonmanifold_edges, "non-manifold edge (more than 2 faces)", "non-manifold edges (more than 2 faces)"),
            (self.n_nonmanifold_vertices, "pinch vertex (several fans)", "pinch vertices (several fans)"),
            (self.n_inconsistent_edges, "inconsistently oriented edge", None),
            (self.n_fold_overs, "fold-over (neighbouring faces nearly opposite)", "fold-overs (neighbouring faces nearly opposite)"),
        ]
        found = [_plural(count, singular, plural) for count, singular, plural in defects if count]
        if self.range_problem:
            found.append(self.range_problem)
        return "\n".join(
            [
                f"{vertices}, {self.n_faces} faces, {self.n_edges} edges",
                f"{_plural(self.n_components, 'connected component')}, {shape}",
                f"Euler characteristic {self.euler_characteristic}, {genus}",
                "defects: " + ("; ".join(found) if found else "none"),
                f"bounding-box diagonal {self.bbox_diag:.4g}, edge lengths {self.min_edge_length:.3g} to "
                f"{self.max_edge_length:.3g}, smallest angle {self.min_angle_deg:.3g}°",
            ]
        )


def _finite_min_max(values: torch.Tensor) -> Tuple[float, float]:
    values = values[torch.isfinite(values)]
    if len(values) == 0:
        return float("nan"), float("nan")
    return float(values.min()), float(values.max())


def mesh_report(vertices, faces, *, fold_cos: float = -0.9) -> MeshReport:
    """Describe a mesh, problems included, without raising on them.

    Sizes: vertices (V, 3) float32/float64, faces (F, 3) integer -> MeshReport.

    Parameters
    ----------
    vertices : (V, 3) float32 or float64 tensor
    faces : (F, 3) integer tensor, indices in [0, V)
    fold_cos : float, default -0.9
        Cosine threshold for fold-overs, as in :func:`check_mesh`.

    Returns
    -------
    MeshReport

    Raises
    ------
    MeshError
        On wrong shapes or dtypes, an empty mesh or indices out of range, where nothing can be counted.
    """
    vertices, faces = _as_checked_tensors(vertices, faces)
    n_vertices = vertices.shape[0]
    _raise_if_out_of_range(faces, n_vertices)
    repeated = _repeated_index_mask(faces)
    _, _, face_cross, bbox_diag = _face_vectors(vertices, faces)
    zero_area, _, areas = _zero_area_mask(face_cross, repeated, bbox_diag)

    proper = faces[~repeated]
    topo = topology.edge_topology(proper)
    n_boundary_loops = len(topology.boundary_loops(proper, topology=topo))
    n_components, _ = topology.connected_components(proper, n_vertices, topology=topo)
    chi = topology.euler_characteristic(proper, n_vertices, topology=topo)
    n_nonmanifold_edges = len(topology.nonmanifold_edges(proper, topology=topo))
    n_nonmanifold_vertices = len(topology.nonmanifold_vertices(proper, n_vertices, topology=topo))
    n_inconsistent = len(topology.inconsistent_edges(proper, topology=topo))
    folds, _ = _fold_overs(_unit_normals(face_cross, areas)[~repeated], topology._two_face_halfedges(topo), fold_cos)

    genus = None
    if not (n_nonmanifold_edges or n_nonmanifold_vertices or n_inconsistent or bool(repeated.any())):
        twice_genus = 2 * n_components - chi - n_boundary_loops
        genus = twice_genus // 2 if twice_genus % 2 == 0 else None

    corners = vertices.detach().double()[proper]
    # atan2(|a x b|, a . b) stays accurate for the near-0° and near-180° angles of slivers.
    angles = []
    for corner in range(3):
        to_next = corners[:, (corner + 1) % 3] - corners[:, corner]
        to_prev = corners[:, (corner + 2) % 3] - corners[:, corner]
        cross_norm = torch.linalg.vector_norm(torch.linalg.cross(to_next, to_prev, dim=1), dim=1)
        angles.append(torch.atan2(cross_norm, (to_next * to_prev).sum(dim=1)))
    min_angle, _ = _finite_min_max(torch.cat(angles))
    edge_vectors = vertices.detach().double()[topo.edges[:, 1]] - vertices.detach().double()[topo.edges[:, 0]]
    min_edge, max_edge = _finite_min_max(torch.linalg.vector_norm(edge_vectors, dim=1))
    range_problem = None
    if not len(_non_finite_vertices(vertices)):
        range_problem = _dtype_range_problem(vertices.dtype, proper, face_cross[~repeated], vertices, bbox_diag)

    return MeshReport(
        n_vertices=n_vertices,
        n_unreferenced_vertices=int((torch.bincount(faces.reshape(-1), minlength=n_vertices) == 0).sum()),
        n_non_finite_vertices=len(_non_finite_vertices(vertices)),
        n_faces=int(faces.shape[0]),
        n_edges=topo.n_edges,
        n_boundary_edges=int((topo.edge_face_count == 1).sum()),
        n_boundary_loops=n_boundary_loops,
        n_components=n_components,
        euler_characteristic=chi,
        genus=genus,
        n_repeated_index_faces=int(repeated.sum()),
        n_zero_area_faces=int(zero_area.sum()),
        n_nonmanifold_edges=n_nonmanifold_edges,
        n_nonmanifold_vertices=n_nonmanifold_vertices,
        n_inconsistent_edges=n_inconsistent,
        n_fold_overs=len(folds),
        min_angle_deg=math.degrees(min_angle),
        min_edge_length=min_edge,
        max_edge_length=max_edge,
        bbox_diag=bbox_diag,
        range_problem=range_problem,
    )
