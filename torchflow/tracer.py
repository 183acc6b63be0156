r"""Face-walking tracer for piecewise-constant tangent fields, sliding along edges (Filippov).

A face field v (|F|, 3) is constant on each triangle, so its integral curves are exact
polylines: inside face f the path is p + τ v_f until it reaches an edge, then it goes on
in the neighbour from the same point; |v_f| is the speed. Where both faces' fields push
onto their shared edge the path slides along it with the Filippov velocity

    w = (p_g v_f + p_f v_g) / (p_f + p_g),   p_f, p_g > 0 the speeds onto the edge.

Motion is in barycentric coordinates: with velocity w corner a's coordinate changes at
r_a = ⟨∇φ_a, w⟩, and the path leaves through the edge opposite argmin over r_a < 0 of
b_a / (−r_a). Seeds advance together on the device, one host sync per step. A trace
returns a :class:`TraceResult` (points, faces, barycentric coordinates, why each path
stopped: :class:`StopReason`). It is not differentiable (runs under ``torch.no_grad()``).
The rules on edges and vertices and every degenerate case: docs/TRACER.md.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum
from typing import List, Optional, Union

import numpy as np
import torch

from ._gather import gather_rows
from .mesh import TriMesh
from .field_checks import check_face_field, check_tangent
from .fields.ops import tangential
from .operators.gradient import hat_gradients
from .vertex_ids import as_vertex_ids

__all__ = ["StopReason", "TraceResult", "Tracer", "trace"]

DIRECTIONS = ("forward", "backward")

# Relative size, in units of machine epsilon, below which a rate cosine counts as "parallel" and a
# barycentric coordinate as "on the edge": far above the rounding of one step, far below any
# geometric feature a path could resolve.
_SNAP_EPS = 128

_RUNNING = -1


class StopReason(str, Enum):
    """Why a path stopped. Members compare equal to their strings (``reason == "sink"``)."""

    LENGTH = "length"
    TIME = "time"
    BOUNDARY = "boundary"
    SINK = "sink"
    STEP_LIMIT = "step limit"

    def __str__(self):
        return self.value


_REASONS = tuple(StopReason)
_CODE = {reason: code for code, reason in enumerate(_REASONS)}


@dataclass
class TraceResult:
    """Paths traced from S seeds, padded to a common number K of points.

    Point ``k`` of seed ``s`` is valid for ``k < counts[s]``; entries past it repeat the last valid
    point (so every padded row is itself a valid, stationary path).

    Attributes
    ----------
    points : (S, K, 3) tensor
        Polyline vertices: the seed, then the end of each straight segment (in a face or sliding
        along an edge).
    faces : (S, K) long tensor
        Face of each point: for point 0 the face the path starts into, for later points the face
        of the segment that reached them (for a point on an edge, the face it was reached in; for
        a segment sliding along an edge, one of the edge's two faces).
    barycentric : (S, K, 3) tensor
        Barycentric coordinates of each point in ``faces``, in the corner order of ``mesh.faces``.
    counts : (S,) long tensor
        Number of valid points per seed (1 for a path that never moved).
    lengths : (S,) tensor
        Path length.
    times : (S, K) tensor
        Cumulative time at each point, |v| being the speed (≥ 0, also for ``"backward"``).
    arc_lengths : (S, K) tensor
        Cumulative length at each point.
    stop_codes : (S,) long tensor
        Index into ``tuple(StopReason)`` of each seed's stop reason; see :attr:`stop_reasons`.
    direction : str
        ``"forward"`` (along v) or ``"backward"`` (along −v).
    """

    points: torch.Tensor
    faces: torch.Tensor
    barycentric: torch.Tensor
    counts: torch.Tensor
    lengths: torch.Tensor
    times: torch.Tensor
    arc_lengths: torch.Tensor
    stop_codes: torch.Tensor
    direction: str

    @property
    def n_seeds(self) -> int:
        return self.points.shape[0]

    @property
    def stop_reasons(self) -> List[StopReason]:
        """List of S :class:`StopReason` (one host transfer)."""
        return [_REASONS[code] for code in self.stop_codes.tolist()]

    def stopped_by(self, reason: Union[str, StopReason]) -> torch.Tensor:
        """(S,) bool tensor: which seeds stopped for ``reason``."""
        return self.stop_codes == _CODE[StopReason(reason)]

    @property
    def end_times(self) -> torch.Tensor:
        """(S,) tensor: time at which each path stopped."""
        return self.times[:, -1]

    def polylines(self) -> List[torch.Tensor]:
        """The S paths without padding: a list of (counts[s], 3) tensors."""
        return [row[:count] for row, count in zip(self.points, self.counts.tolist())]

    def resample(self, n: int, length=None) -> torch.Tensor:
        """Points equally spaced in arc length along each path.

        Parameters
        ----------
        n : int
            Samples per path (≥ 1), from the seed (arc length 0) to ``length``.
        length : float or (S,) tensor, optional
            Arc length to cut each path to, e.g. a common length to compare lines of equal
            length. Default: each path's own length. A path shorter than ``length`` stays at
            its end point for the samples past it.

        Returns
        -------
        (S, n, 3) tensor
        """
        if not isinstance(n, int) or n < 1:
            raise ValueError(f"n must be a positive integer, got {n!r}")
        if length is None:
            target = self.lengths
        else:
            target = torch.as_tensor(length, dtype=self.lengths.dtype, device=self.lengths.device)
            target = target.expand(self.n_seeds)
            if not bool(torch.isfinite(target).all()) or bool((target < 0).any()):
                raise ValueError("length must be finite and non-negative")
        fractions = torch.linspace(0, 1, n, dtype=target.dtype, device=target.device)
        return _interpolate(self.arc_lengths, self.points, target[:, None] * fractions)

    def at_times(self, times) -> torch.Tensor:
        """Positions at given times, |v| being the speed (compares with X(t) = exp(t D_v) X).

        Exact for the piecewise-constant field (each segment is run at constant speed).

        Parameters
        ----------
        times : (n,) tensor or sequence of floats
            Non-negative times (time elapsed along the traced direction). A path that stopped
            before a time (sink, boundary, limit) stays at its end point.

        Returns
        -------
        (n, S, 3) tensor
        """
        times = torch.as_tensor(times, dtype=self.times.dtype, device=self.times.device)
        if times.ndim != 1:
            raise ValueError(f"times must be 1-D, got shape {tuple(times.shape)}")
        if not bool(torch.isfinite(times).all()) or bool((times < 0).any()):
            raise ValueError("times must be finite and non-negative")
        query = times.expand(self.n_seeds, -1)
        return _interpolate(self.times, self.points, query).transpose(0, 1)


def _interpolate(keys, values, query):
    """Piecewise-linear interpolation of values (S, K, 3) at query (S, n) on non-decreasing keys (S, K)."""
    n_seeds, n_points = keys.shape
    if n_points == 1:
        return values[:, :1].expand(n_seeds, query.shape[1], 3)
    upper = torch.searchsorted(keys.contiguous(), query.contiguous()).clamp(1, n_points - 1)
    lower = upper - 1
    key_low, key_high = keys.gather(1, lower), keys.gather(1, upper)
    span = key_high - key_low
    # Zero spans only occur in the padding, where both ends are the same point.
    weight = torch.where(span > 0, (query - key_low) / torch.where(span > 0, span, 1), 1).clamp(0, 1)
    value_low = values.gather(1, lower[..., None].expand(-1, -1, 3))
    value_high = values.gather(1, upper[..., None].expand(-1, -1, 3))
    return value_low + weight[..., None] * (value_high - value_low)


def _is_point_pair(seeds):
    """Whether ``seeds`` is (face ids, barycentric): a pair whose second item is 2-D, (S, 3).

    Two integers, of whatever integer type, are two vertex ids.
    """
    if not (isinstance(seeds, (tuple, list)) and len(seeds) == 2):
        return False
    second = seeds[1]
    if isinstance(second, (torch.Tensor, np.ndarray)):
        return second.ndim == 2
    return isinstance(second, (tuple, list)) and len(second) > 0 and all(isinstance(row, (tuple, list)) for row in second)


class Tracer:
    """Face-walking tracer bound to one mesh; the mesh tables are built once.

    Parameters
    ----------
    mesh : TriMesh

    Examples
    --------
    >>> tracer = Tracer(mesh)
    >>> result = tracer(v, torch.arange(mesh.n_vertices), max_length=0.2)
    >>> result.resample(29)      # (|V|, 29, 3)
    """

    def __init__(self, mesh: TriMesh):
        if not isinstance(mesh, TriMesh):
            raise TypeError(f"mesh must be a TriMesh, got {type(mesh).__name__}")
        self.mesh = mesh
        with torch.no_grad():
            vertices = mesh.vertices.detach()
            faces = mesh.faces
            self.corners = vertices[faces]
            self.gradients = hat_gradients(vertices, faces)
            self.gradient_norms = torch.linalg.vector_norm(self.gradients, dim=2)
            # Edge opposite corner a, directed from corner a+1 to corner a+2: (|F|, 3, 3) and (|F|, 3).
            edges = self.corners[:, [2, 0, 1]] - self.corners[:, [1, 2, 0]]
            self.edge_lengths = torch.linalg.vector_norm(edges, dim=2)
            self.edge_directions = edges / self.edge_lengths[..., None]
            self._build_neighbours()
            self._build_vertex_fans()

    def _build_neighbours(self):
        """neighbour_face[f, a]: face across the edge opposite corner a (−1: boundary or
        non-manifold); neighbour_corner[f, a]: that face's corner opposite the same edge."""
        n_halfedges = 3 * self.mesh.n_faces
        twin = self.mesh.edge_topology.halfedge_twin  # −1 on boundary and non-manifold edges
        # Half-edge 3f + k joins corners k and k+1, so it is the edge opposite corner (k + 2) % 3.
        face_across = torch.where(twin >= 0, twin // 3, -1)
        corner_across = (twin % 3 + 2) % 3
        opposite_to_halfedge = torch.tensor([1, 2, 0], device=self.mesh.device)
        self.neighbour_face = face_across[:, opposite_to_halfedge]
        self.neighbour_corner = corner_across[:, opposite_to_halfedge]
        # The walk addresses corners by flat id 3f + a (a gather from a flat table is far
        # cheaper than 2-D advanced indexing): the neighbour's corner across the edge
        # opposite 3f + a (−1: none), and the next and previous corner of the same face.
        self.across_corner = torch.where(
            self.neighbour_face >= 0, 3 * self.neighbour_face + self.neighbour_corner, -1
        ).reshape(-1)
        corner = torch.arange(n_halfedges, device=self.mesh.device)
        self.next_corner = corner - corner % 3 + (corner + 1) % 3
        self.previous_corner = corner - corner % 3 + (corner + 2) % 3

    def _build_vertex_fans(self):
        """vertex_corners[i]: the corners 3f + a at vertex i, padded with −1."""
        mesh = self.mesh
        corner_vertex = mesh.faces.reshape(-1)
        order = torch.argsort(corner_vertex, stable=True)
        valence = torch.bincount(corner_vertex, minlength=mesh.n_vertices)
        first_slot = torch.cumsum(valence, 0) - valence
        sorted_vertex = corner_vertex[order]
        slot = torch.arange(order.numel(), device=mesh.device) - first_slot[sorted_vertex]
        self.vertex_corners = torch.full(
            (mesh.n_vertices, max(int(valence.max()), 1)), -1, dtype=torch.long, device=mesh.device
        )
        self.vertex_corners[sorted_vertex, slot] = order
        self.vertex_used = valence > 0
        self.boundary_vertex = torch.zeros(mesh.n_vertices, dtype=torch.bool, device=mesh.device)
        self.boundary_vertex[mesh.boundary_edges.reshape(-1)] = True

    def __call__(self, v, seeds, *, max_length=None, max_time=None, max_steps=None, direction="forward"):
        """Trace; see :func:`trace` for the parameters."""
        mesh = self.mesh
        if direction not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, got {direction!r}")
        check_face_field(mesh, v)
        check_tangent(mesh, v.detach())
        max_length = _check_limit("max_length", max_length)
        max_time = _check_limit("max_time", max_time)
        if max_steps is None:
            max_steps = 10 * math.ceil(math.sqrt(mesh.n_faces))
        elif isinstance(max_steps, bool) or not isinstance(max_steps, int) or not 1 <= max_steps < 2**62:
            raise ValueError(f"max_steps must be a positive integer below 2**62, got {max_steps!r}")
        with torch.no_grad():
            face, bary = self._seed_locations(seeds)
            return _Walk(self, v.detach(), direction, max_length, max_time, max_steps, face, bary).run()

    def _seed_locations(self, seeds):
        mesh = self.mesh
        if _is_point_pair(seeds):
            return self._point_seeds(*seeds)
        vertex = as_vertex_ids(seeds, mesh.n_vertices, name="vertex seeds", device=mesh.device)
        out_of_range = (vertex < 0) | (vertex >= mesh.n_vertices)
        if bool(out_of_range.any()):
            raise IndexError(
                f"vertex ids out of range [0, {mesh.n_vertices}): {vertex[out_of_range][:5].tolist()}"
            )
        unused = ~self.vertex_used[vertex]
        if bool(unused.any()):
            raise ValueError(f"seed vertices used by no face: {vertex[unused][:5].tolist()}")
        corner = self.vertex_corners[vertex, 0]
        return corner // 3, _unit_barycentric(corner % 3, mesh.dtype)

    def _point_seeds(self, face, bary):
        mesh = self.mesh
        face = torch.as_tensor(face, device=mesh.device)
        bary = torch.as_tensor(bary, device=mesh.device)
        for name, value in (("seed face ids", face), ("barycentric coordinates", bary)):
            if value.layout != torch.strided:
                raise TypeError(f"{name} must be a dense tensor, got layout {value.layout} (use .to_dense())")
        if face.dtype.is_floating_point or face.dtype == torch.bool or face.is_complex():
            raise TypeError(f"seed face ids must be an integer tensor, got {face.dtype}")
        if face.ndim != 1:
            raise ValueError(f"seed face ids must be 1-D (S,), got shape {tuple(face.shape)}")
        if bary.shape != (face.shape[0], 3):
            raise ValueError(
                f"barycentric coordinates must have shape (S, 3) = ({face.shape[0]}, 3), got {tuple(bary.shape)}"
            )
        if not bary.dtype.is_floating_point:
            raise TypeError(f"barycentric coordinates must be floating point, got {bary.dtype}")
        face = face.long()
        out_of_range = (face < 0) | (face >= mesh.n_faces)
        if bool(out_of_range.any()):
            raise IndexError(f"seed face ids out of range [0, {mesh.n_faces}): {face[out_of_range][:5].tolist()}")
        bary = bary.to(mesh.dtype)
        if not bool(torch.isfinite(bary).all()):
            raise ValueError("barycentric coordinates must be finite")
        tolerance = 1e-5 if mesh.dtype == torch.float32 else 1e-10
        if bool((bary < -tolerance).any()):
            raise ValueError(f"barycentric coordinates must be non-negative (a seed outside its face), min {float(bary.min()):.3g}")
        sums = bary.sum(1)
        if bool(((sums - 1).abs() > tolerance).any()):
            worst = float((sums - 1).abs().max())
            raise ValueError(f"barycentric coordinates must sum to 1 (largest deviation {worst:.3g})")
        return face, _snap(bary)


def _check_limit(name, value):
    if value is None:
        return None
    try:
        value = float(value)
    except OverflowError:  # an integer beyond the float range
        value = math.inf
    if not value >= 0 or math.isinf(value):
        raise ValueError(f"{name} must be a finite non-negative number, got {value}")
    return value


def _unit_barycentric(corner, dtype):
    """(n,) corner indices → (n, 3) coordinates of those corners (no one_hot: it syncs on CUDA)."""
    return (torch.arange(3, device=corner.device) == corner[:, None]).to(dtype)


def _snap(bary):
    """Snap coordinates within rounding of 0 to exactly 0 and renormalise."""
    bary = torch.where(bary < _SNAP_EPS * torch.finfo(bary.dtype).eps, 0, bary)
    return bary / bary.sum(1, keepdim=True)


class _Walk:
    """The state of one tracing run: per-seed location, clocks and the recorded points."""

    def __init__(self, tracer, v, direction, max_length, max_time, max_steps, face, bary):
        self.tracer = tracer
        self.faces = tracer.mesh.faces
        # No limit is an infinite one: it is then never the first to be reached.
        self.max_length = math.inf if max_length is None else max_length
        self.max_time = math.inf if max_time is None else max_time
        self.max_steps = max_steps
        self.direction = direction
        velocity = -v if direction == "backward" else v
        velocity = tangential(velocity, tracer.mesh.face_normals.detach())
        self.speed = torch.linalg.vector_norm(velocity, dim=1)
        rates = torch.einsum("fac,fc->fa", tracer.gradients, velocity)
        scale = tracer.gradient_norms * self.speed[:, None]
        self.cosines = torch.where(scale > 0, rates / torch.where(scale > 0, scale, 1), 0)
        parallel = self.cosines.abs() < _SNAP_EPS * torch.finfo(rates.dtype).eps
        self.rates = torch.where(parallel, 0, rates)
        self.cosines = torch.where(parallel, 0, self.cosines)
        self.slide_speed = self._slide_speeds(velocity)
        self.moving_corner = (self.speed > 0).repeat_interleave(3)

        n_seeds = face.shape[0]
        self.face, self.bary = face.clone(), bary.clone()
        zeros = torch.zeros(n_seeds, dtype=v.dtype, device=v.device)
        self.length, self.time = zeros.clone(), zeros.clone()
        self.steps = torch.zeros(n_seeds, dtype=torch.long, device=v.device)
        self.counts = torch.zeros(n_seeds, dtype=torch.long, device=v.device)
        self.code = torch.full((n_seeds,), _RUNNING, dtype=torch.long, device=v.device)
        # Barycentric rates and speed of the segment each running seed moves on next.
        self.motion_rates = torch.zeros(n_seeds, 3, dtype=v.dtype, device=v.device)
        self.motion_speed = zeros.clone()
        self.records = []

    def _slide_speeds(self, velocity):
        """(|F|, 3) Filippov speed along the edge opposite corner a (signed, + from corner a+1 to
        a+2); 0 where the fields of the two faces do not both push onto the edge.

        With p_f, p_g > 0 the speeds at which v_f and v_g push onto the edge (normal to it, each in
        its own face) and t_f, t_g their components along it, the convex combination parallel to
        the edge is (p_g v_f + p_f v_g) / (p_f + p_g), of speed (p_g t_f + p_f t_g) / (p_f + p_g).
        """
        tracer = self.tracer
        across, entry = tracer.neighbour_face, tracer.neighbour_corner
        push = -self.rates / tracer.gradient_norms
        push_across = push[across.clamp_min(0), entry]
        along = torch.einsum("fac,fc->fa", tracer.edge_directions, velocity)
        along_across = torch.einsum("fac,fac->fa", tracer.edge_directions, velocity[across.clamp_min(0)])
        slides = (across >= 0) & (push > 0) & (push_across > 0)
        total = torch.where(slides, push + push_across, 1)
        speed = (push_across * along + push * along_across) / total
        # A sliding speed within rounding of 0 is a resting point on the edge (a sink).
        scale = torch.maximum(self.speed[:, None], self.speed[across.clamp_min(0)])
        resting = speed.abs() <= _SNAP_EPS * torch.finfo(speed.dtype).eps * scale
        return torch.where(slides & ~resting, speed, 0)

    def _slide_rates(self, corner, speed):
        """(n, 3) barycentric rates of a motion at ``speed`` along the edge opposite the flat
        corner ids ``corner`` (+ from corner+1 to corner+2)."""
        per_length = (speed / gather_rows(self.tracer.edge_lengths.reshape(-1), corner))[:, None]
        slot = (torch.arange(3, device=corner.device) - corner[:, None] % 3) % 3
        return torch.where(slot == 1, -per_length, torch.where(slot == 2, per_length, 0))

    def run(self) -> TraceResult:
        everyone = torch.arange(self.face.shape[0], device=self.face.device)
        self._resolve(everyone)
        self._record(everyone)
        for limit, reason in ((self.max_length, StopReason.LENGTH), (self.max_time, StopReason.TIME)):
            if limit == 0:
                self._stop(everyone, self.code == _RUNNING, reason)
        while True:
            running = (self.code == _RUNNING).nonzero().flatten()
            if running.numel() == 0:
                break
            self._move(running)
            self._record(running)
            running = running[self.code[running] == _RUNNING]
            self._resolve(running)
        return self._result()

    def _stop(self, index, mask, reason):
        self.code.index_copy_(0, index, torch.where(mask, _CODE[reason], self.code.index_select(0, index)))

    def _resolve(self, index):
        """Put the seeds in ``index`` on the segment they move along next (a face's field, or
        sliding along an edge), or stop them."""
        tracer = self.tracer
        rates, cosines, slide = self.rates.reshape(-1), self.cosines.reshape(-1), self.slide_speed.reshape(-1)
        face, bary = self.face.index_select(0, index), self.bary.index_select(0, index)
        on_zero = bary == 0
        n_zero = on_zero.sum(1)
        corners = 3 * face[:, None] + torch.arange(3, device=face.device)

        # On a vertex: the face around it whose wedge contains its own field ...
        vertex = gather_rows(self.faces.reshape(-1), corners.gather(1, bary.argmax(1, keepdim=True)).squeeze(1))
        fan = tracer.vertex_corners.index_select(0, vertex)
        in_fan = fan >= 0
        fan = fan.clamp_min(0)
        following, preceding = gather_rows(tracer.next_corner, fan), gather_rows(tracer.previous_corner, fan)
        next_cosine, previous_cosine = gather_rows(cosines, following), gather_rows(cosines, preceding)
        enters = in_fan & (gather_rows(rates, fan) < 0) & (next_cosine >= 0) & (previous_cosine >= 0)
        centrality = torch.where(enters, torch.minimum(next_cosine, previous_cosine), -math.inf)
        entered = fan.gather(1, centrality.argmax(1, keepdim=True)).squeeze(1)
        on_vertex = n_zero == 2
        vertex_enters = on_vertex & enters.any(1)
        # ... else the edge at it whose sliding velocity leaves it fastest. Of a fan corner's two
        # edges, the one opposite the preceding corner starts at the vertex, the one opposite the
        # following corner ends there.
        edges = torch.cat([preceding, following], 1)
        outward = torch.where(
            torch.cat([in_fan, in_fan], 1), torch.cat([gather_rows(slide, preceding), -gather_rows(slide, following)], 1), 0
        )
        best_edge = outward.argmax(1, keepdim=True)
        vertex_slides = on_vertex & ~vertex_enters & (outward.gather(1, best_edge).squeeze(1) > 0)
        vertex_stuck = on_vertex & ~vertex_enters & ~vertex_slides
        slide_edge = edges.gather(1, best_edge).squeeze(1)
        slide_start = fan.gather(1, best_edge % fan.shape[1]).squeeze(1)

        # On an edge with the field pointing out of the face: cross it now, no segment, unless the
        # neighbour's field pushes back, when the path slides along the edge.
        edge = corners.gather(1, on_zero.to(torch.int8).argmax(1, keepdim=True)).squeeze(1)
        leaves_face = (n_zero == 1) & (gather_rows(rates, edge) < 0)
        across = gather_rows(tracer.across_corner, edge)
        hits_boundary = leaves_face & (across < 0)
        across = across.clamp_min(0)
        pushed_back = leaves_face & ~hits_boundary & (gather_rows(rates, across) < 0)
        edge_slides = pushed_back & (gather_rows(slide, edge) != 0)
        crosses = leaves_face & ~hits_boundary & ~pushed_back
        across_face = across // 3
        same_vertex = self.faces.index_select(0, face)[:, :, None] == self.faces.index_select(0, across_face)[:, None, :]
        across_bary = (bary[:, :, None] * same_vertex).sum(1)

        face = torch.where(
            vertex_enters, entered // 3,
            torch.where(vertex_slides, slide_edge // 3, torch.where(crosses, across_face, face)),
        )
        vertex_corner = torch.where(vertex_enters, entered, slide_start) % 3
        bary = torch.where(
            on_vertex[:, None] & ~vertex_stuck[:, None], _unit_barycentric(vertex_corner, bary.dtype),
            torch.where(crosses[:, None], across_bary, bary),
        )
        self.face.index_copy_(0, index, face)
        self.bary.index_copy_(0, index, bary)
        slides = vertex_slides | edge_slides
        along = torch.where(vertex_slides, slide_edge, edge)
        slide_speed = gather_rows(slide, along)
        motion = torch.where(slides[:, None], self._slide_rates(along, slide_speed), self.rates.index_select(0, face))
        self.motion_rates.index_copy_(0, index, motion)
        self.motion_speed.index_copy_(0, index, torch.where(slides, slide_speed.abs(), gather_rows(self.speed, face)))

        still_field = ~(gather_rows(self.moving_corner, fan) & in_fan).any(1)
        boundary = hits_boundary | (vertex_stuck & gather_rows(tracer.boundary_vertex, vertex) & ~still_field)
        no_exit = ~(motion < 0).any(1)
        sink = (pushed_back & ~edge_slides) | (vertex_stuck & ~boundary) | no_exit
        running = self.code.index_select(0, index) == _RUNNING
        self._stop(index, running & boundary, StopReason.BOUNDARY)
        self._stop(index, running & ~boundary & sink, StopReason.SINK)

    def _move(self, index):
        """One straight segment for each seed in ``index``: to the face's exit edge or a limit."""
        bary = self.bary.index_select(0, index)
        rates = self.motion_rates.index_select(0, index)
        exit_times = torch.where(rates < 0, bary / -torch.where(rates < 0, rates, -1), math.inf)
        # argmin and a gather: min(dim) with indices is ~1000× slower on small CPU tensors (torch 2.13).
        exit_corner = exit_times.argmin(1)
        exit_time = exit_times.gather(1, exit_corner[:, None]).squeeze(1)
        speed = self.motion_speed.index_select(0, index)
        length, time = self.length.index_select(0, index), self.time.index_select(0, index)
        length_left = (self.max_length - length) / speed
        time_left = self.max_time - time
        reaches_length = length_left <= torch.minimum(exit_time, time_left)
        reaches_time = ~reaches_length & (time_left <= exit_time)
        duration = torch.minimum(exit_time, torch.minimum(length_left, time_left))

        moved = bary + duration[:, None] * rates
        exits = ~reaches_length & ~reaches_time
        exit_mask = exits[:, None] & (torch.arange(3, device=index.device) == exit_corner[:, None])
        self.bary.index_copy_(0, index, _snap(torch.where(exit_mask, 0, moved.clamp_min(0))))
        self.length.index_copy_(0, index, torch.where(reaches_length, self.max_length, length + duration * speed))
        self.time.index_copy_(0, index, torch.where(reaches_time, self.max_time, time + duration))
        self.steps.index_add_(0, index, torch.ones_like(index))
        self._stop(index, reaches_length, StopReason.LENGTH)
        self._stop(index, reaches_time, StopReason.TIME)
        steps_out = (self.code.index_select(0, index) == _RUNNING) & (self.steps.index_select(0, index) >= self.max_steps)
        self._stop(index, steps_out, StopReason.STEP_LIMIT)

    def _record(self, index):
        face, bary = self.face.index_select(0, index), self.bary.index_select(0, index)
        point = torch.einsum("sa,sac->sc", bary, self.tracer.corners.index_select(0, face))
        time, length = self.time.index_select(0, index), self.length.index_select(0, index)
        self.records.append((index, self.counts.index_select(0, index), point, face, bary, time, length))
        self.counts.index_add_(0, index, torch.ones_like(index))

    def _result(self) -> TraceResult:
        seed, slot, point, face, bary, time, length = (torch.cat(column) for column in zip(*self.records))
        counts = self.counts
        offsets = torch.cumsum(counts, 0) - counts
        order = torch.empty_like(seed)
        order[offsets[seed] + slot] = torch.arange(seed.numel(), device=seed.device)
        n_points = int(counts.max()) if counts.numel() else 0
        k = torch.arange(n_points, device=seed.device)
        # Padding repeats each path's last point, so rows stay valid stationary paths.
        gather = order[offsets[:, None] + torch.minimum(k[None, :], counts[:, None] - 1)]
        return TraceResult(
            points=point[gather],
            faces=face[gather],
            barycentric=bary[gather],
            counts=counts,
            lengths=self.length,
            times=time[gather],
            arc_lengths=length[gather],
            stop_codes=self.code,
            direction=self.direction,
        )


def trace(
    mesh: TriMesh,
    v: torch.Tensor,
    seeds,
    *,
    max_length: Optional[float] = None,
    max_time: Optional[float] = None,
    max_steps: Optional[int] = None,
    direction: str = "forward",
) -> TraceResult:
    """Trace the flowlines of a piecewise-constant face field by walking across faces.

    Exact for the piecewise-constant field: straight segments along v_f inside each face, joined
    on the edges, and Filippov sliding along the edges that both neighbouring fields push onto
    (see the module documentation for which rule runs where: seeds and paths on edges and
    vertices, sinks, boundaries, zero fields).

    Parameters
    ----------
    mesh : TriMesh
    v : (|F|, 3) tensor, the mesh's dtype and device
        One tangent vector per face (a normal component is dropped, with a warning).
    seeds : (S,) integers, (|V|,) bool mask, or tuple (face_ids, barycentric)
        Vertex ids (of any integer type; a bool mask selects where it is True), or points given
        as face ids (S,) with barycentric coordinates (S, 3) in the corner order of
        ``mesh.faces`` (non-negative, summing to 1; zeros put a seed on an edge or vertex). A
        pair is read as points only when its second item is 2-D, (S, 3).
    max_length : float, optional
        Stop each path at this length (reason ``"length"``).
    max_time : float, optional
        Stop each path at this time, |v| being the speed (reason ``"time"``).
    max_steps : int, optional
        Most straight segments per path (one per face visit, so at most ``max_steps + 1``
        points); reason ``"step limit"``. Default ``10·⌈√|F|⌉``, several times the number of
        faces a path crosses going once around a regular mesh; raise it for long paths.
    direction : {"forward", "backward"}
        Along v, or along −v (times are then still counted positive).

    Returns
    -------
    TraceResult
        Padded points (S, K, 3), faces (S, K), barycentric (S, K, 3), counts (S,), lengths (S,),
        times (S, K), arc_lengths (S, K), stop reasons; ``polylines()``, ``resample(n)``,
        ``at_times(times)``.

    Raises
    ------
    TypeError, ValueError, IndexError
        On a field of the wrong shape/dtype/device, malformed or out-of-range seeds,
        barycentric coordinates that are negative or do not sum to 1, negative limits, a
        non-positive ``max_steps`` or an unknown ``direction``.

    Notes
    -----
    For many fields on one mesh, build a :class:`Tracer` once and call it.
    """
    return Tracer(mesh)(
        v, seeds, max_length=max_length, max_time=max_time, max_steps=max_steps, direction=direction
    )
