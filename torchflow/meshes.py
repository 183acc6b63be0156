"""Procedurally generated triangle meshes, so tests and experiments need no files.

Every generator returns a :class:`~torchflow.mesh.TriMesh` whose faces are
ordered counter-clockwise seen from outside (outward normals), built with
vectorised torch operations.  Positions are computed in float64 and then cast
to the requested ``dtype``, so a float32 mesh is the float64 mesh rounded once.
"""

from __future__ import annotations

import math
from typing import Optional, Tuple, Union

import torch

from torchflow.mesh import TriMesh

__all__ = ["icosphere", "cylinder", "torus", "grid"]

DeviceLike = Optional[Union[str, torch.device]]

_GOLDEN = (1.0 + math.sqrt(5.0)) / 2.0
_ICOSAHEDRON_VERTICES = (
    (-1.0, _GOLDEN, 0.0), (1.0, _GOLDEN, 0.0), (-1.0, -_GOLDEN, 0.0), (1.0, -_GOLDEN, 0.0),
    (0.0, -1.0, _GOLDEN), (0.0, 1.0, _GOLDEN), (0.0, -1.0, -_GOLDEN), (0.0, 1.0, -_GOLDEN),
    (_GOLDEN, 0.0, -1.0), (_GOLDEN, 0.0, 1.0), (-_GOLDEN, 0.0, -1.0), (-_GOLDEN, 0.0, 1.0),
)
_ICOSAHEDRON_FACES = (
    (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
    (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
    (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
    (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
)


def _finish(vertices: torch.Tensor, faces: torch.Tensor, dtype: torch.dtype) -> TriMesh:
    # Valid by construction (tests/test_meshes.py runs check_mesh on every
    # generator); validating here would cost ~6x the build of icosphere(9).
    return TriMesh(vertices.to(dtype), faces, validate=False)


def icosphere(
    subdivisions: int = 3,
    *,
    radius: float = 1.0,
    dtype: torch.dtype = torch.float64,
    device: DeviceLike = None,
) -> TriMesh:
    """Sphere made by repeated 4-to-1 midpoint subdivision of an icosahedron.

    Parameters
    ----------
    subdivisions : int, default 3
        Number of subdivision levels ``k >= 0``.
    radius : float, default 1.0
        Sphere radius; every vertex lies exactly on it (up to rounding).
    dtype : torch.dtype, default torch.float64
        Floating dtype of the vertices.
    device : str or torch.device, optional
        Device on which the mesh is built and stored.

    Returns
    -------
    TriMesh
        ``|V| = 10 * 4**k + 2`` vertices and ``|F| = 20 * 4**k`` faces
        (642 / 1280 at ``k = 3``, 163842 / 327680 at ``k = 7``), closed, genus 0.

    Notes
    -----
    Vertex order is hierarchical: the 12 icosahedron vertices come first, then
    the midpoints created at level 1, then those of level 2, and so on.  Hence
    the first ``10 * 4**j + 2`` vertices of ``icosphere(k)`` are exactly the
    vertices of ``icosphere(j)`` for every ``j <= k``, which makes refinement
    studies (comparing values at coarse vertices) a matter of slicing.
    Midpoints are projected onto the sphere at every level, as in
    ``trimesh.creation.icosphere``.
    """
    if subdivisions < 0:
        raise ValueError(f"subdivisions must be >= 0, got {subdivisions}")
    vertices = torch.tensor(_ICOSAHEDRON_VERTICES, dtype=torch.float64, device=device)
    vertices = vertices / vertices.norm(dim=1, keepdim=True)
    faces = torch.tensor(_ICOSAHEDRON_FACES, dtype=torch.long, device=device)
    for _ in range(subdivisions):
        vertices, faces = _subdivide_on_unit_sphere(vertices, faces)
    return _finish(vertices * radius, faces, dtype)


def _subdivide_on_unit_sphere(vertices: torch.Tensor, faces: torch.Tensor):
    n_vertices = vertices.shape[0]
    corner_a, corner_b, corner_c = faces.unbind(1)
    # Half-edges ab, bc, ca; both faces sharing an edge must get the same
    # midpoint, so edges are identified by the key min * |V| + max.
    edge_start = torch.cat([corner_a, corner_b, corner_c])
    edge_end = torch.cat([corner_b, corner_c, corner_a])
    low = torch.minimum(edge_start, edge_end)
    high = torch.maximum(edge_start, edge_end)
    edge_keys, edge_of_half_edge = torch.unique(low * n_vertices + high, return_inverse=True)
    midpoints = vertices[edge_keys // n_vertices] + vertices[edge_keys % n_vertices]
    midpoints = midpoints / midpoints.norm(dim=1, keepdim=True)
    mid_ab, mid_bc, mid_ca = (n_vertices + edge_of_half_edge).view(3, -1)
    # Corner triangles keep the parent's orientation, the central one too.
    refined_faces = torch.cat(
        [
            torch.stack([corner_a, mid_ab, mid_ca], dim=1),
            torch.stack([corner_b, mid_bc, mid_ab], dim=1),
            torch.stack([corner_c, mid_ca, mid_bc], dim=1),
            torch.stack([mid_ab, mid_bc, mid_ca], dim=1),
        ]
    )
    return torch.cat([vertices, midpoints]), refined_faces


def _exclusive_cumsum(counts: torch.Tensor) -> torch.Tensor:
    return torch.cumsum(counts, 0) - counts


def _stitch_rings(
    ring_sizes: torch.Tensor,
    ring_phases: torch.Tensor,
    lower_rings: torch.Tensor,
    upper_rings: torch.Tensor,
) -> torch.Tensor:
    """Triangulate the bands between pairs of vertex rings, all bands at once.

    Ring ``r`` owns the consecutive vertex indices starting at
    ``ring_sizes[:r].sum()``; its vertex ``i`` sits at the angle
    ``2 pi (i + ring_phases[r]) / ring_sizes[r]``.  Band ``b`` joins ring
    ``lower_rings[b]`` to ring ``upper_rings[b]`` by merging the two rings in
    angular order, each triangle advancing one ring by one vertex, so rings of
    different sizes and phases are joined without slivers.  A ring of size 1
    is a pole and its band becomes a fan.  Every face is counter-clockwise
    about ``e_angle x e_up`` (increasing angle, lower -> upper ring).
    """
    device = ring_sizes.device
    ring_starts = _exclusive_cumsum(ring_sizes)
    side_ring = torch.stack([lower_rings, upper_rings], dim=1).flatten()  # band b: 2b, 2b + 1
    # Advancing a pole would only repeat the pole vertex.
    side_steps = torch.where(ring_sizes[side_ring] == 1, 0, ring_sizes[side_ring])
    step_side = torch.repeat_interleave(torch.arange(side_ring.numel(), device=device), side_steps)
    step_ring = side_ring[step_side]
    step_index = torch.arange(step_side.numel(), device=device) - _exclusive_cumsum(side_steps)[step_side]
    # Moving from vertex i to i + 1 happens at the angle of vertex i + 1,
    # measured in turns: those lie in (0, 2), so 2 * band + turn sorts by band
    # first and by angle within the band.
    step_turn = (step_index + 1 + ring_phases[step_ring]) / ring_sizes[step_ring]
    step_band = step_side // 2
    order = torch.argsort(step_band.to(torch.float64) * 2 + step_turn, stable=True)
    step_band = step_band[order]
    step_is_upper = (step_side[order] % 2) == 1
    band_steps = side_steps.view(-1, 2).sum(1)
    band_first_step = _exclusive_cumsum(band_steps)

    def vertices_passed(upper: bool) -> torch.Tensor:
        """How far the ring has advanced in this band before each step."""
        before = _exclusive_cumsum((step_is_upper == upper).long())
        return before - before[band_first_step][step_band]

    def vertex(ring: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        return ring_starts[ring] + index % ring_sizes[ring]

    lower = lower_rings[step_band]
    upper = upper_rings[step_band]
    lower_passed = vertices_passed(upper=False)
    upper_passed = vertices_passed(upper=True)
    advanced = torch.where(
        step_is_upper, vertex(upper, upper_passed + 1), vertex(lower, lower_passed + 1)
    )
    return torch.stack([vertex(lower, lower_passed), advanced, vertex(upper, upper_passed)], dim=1)


def _ring_vertex_angles(ring_sizes: torch.Tensor, ring_phases: torch.Tensor):
    """Ring id and angle of every vertex, in the layout `_stitch_rings` expects."""
    device = ring_sizes.device
    vertex_ring = torch.repeat_interleave(torch.arange(ring_sizes.numel(), device=device), ring_sizes)
    ring_starts = _exclusive_cumsum(ring_sizes)
    index_in_ring = torch.arange(vertex_ring.numel(), device=device) - ring_starts[vertex_ring]
    angle = 2 * math.pi * (index_in_ring + ring_phases[vertex_ring]) / ring_sizes[vertex_ring]
    return vertex_ring, angle


def _alternating_half_step(n_rings: int, device: DeviceLike) -> torch.Tensor:
    # Shifting every other ring by half a step turns the quads of a regular
    # ring strip into near-equilateral triangles instead of right triangles.
    return 0.5 * (torch.arange(n_rings, device=device) % 2).to(torch.float64)


def cylinder(
    radius: float = 0.5,
    height: float = 2.0,
    *,
    sections: int = 32,
    stacks: Optional[int] = None,
    capped: bool = True,
    z0: float = 0.0,
    dtype: torch.dtype = torch.float64,
    device: DeviceLike = None,
) -> TriMesh:
    """Cylinder about the z axis, side surface ``z0 <= z <= z0 + height``.

    The side is ``stacks + 1`` rings of ``sections`` vertices, alternate rings
    shifted by half a step so the triangles are near-equilateral.  Each cap is
    a disk of concentric rings ``k = 1 .. K`` of ``round(sections * k / K)``
    vertices around a centre vertex, ``K = max(1, round(sections / (pi sqrt 3)))``,
    so the caps have the same edge length as the side and no slivers.

    Parameters
    ----------
    radius : float, default 0.5
        Radius of the side surface.
    height : float, default 2.0
        Length along z.
    sections : int, default 32
        Vertices around each ring of the side, ``>= 3``.
    stacks : int, optional
        Number of bands of triangles along z (the side has ``stacks + 1``
        rings).  Defaults to ``max(1, round(height / h))`` with
        ``h = (sqrt 3 / 2) * 2 pi radius / sections``, the height of an
        equilateral triangle on the ring spacing.
    capped : bool, default True
        Close both ends with disks (closed, genus 0, ``chi = 2``); otherwise
        the mesh is an open tube with two boundary loops (``chi = 0``).
    z0 : float, default 0.0
        Height of the bottom ring.
    dtype : torch.dtype, default torch.float64
        Floating dtype of the vertices.
    device : str or torch.device, optional
        Device on which the mesh is built and stored.

    Returns
    -------
    TriMesh
        Uncapped: ``|V| = sections * (stacks + 1)``, ``|F| = 2 * sections * stacks``.
        Capped: each cap adds ``1 + sum_{k=1}^{K-1} round(sections * k / K)``
        vertices and ``sections + 2 * that sum`` faces.

    Examples
    --------
    Six uniform refinements, each with about four times the faces of the
    previous one (the default ``stacks`` follows ``sections``), as in the
    thesis's distance experiment (radius 0.5, ``z`` in ``[0, 2]``):

    >>> cylinders = [cylinder(0.5, 2.0, sections=16 * 2**i) for i in range(6)]
    """
    if sections < 3:
        raise ValueError(f"sections must be >= 3, got {sections}")
    equilateral_height = math.sqrt(3.0) / 2.0 * 2.0 * math.pi * radius / sections
    if stacks is None:
        stacks = max(1, round(height / equilateral_height))
    if stacks < 1:
        raise ValueError(f"stacks must be >= 1, got {stacks}")

    side_sizes = [sections] * (stacks + 1)
    side_radii = [radius] * (stacks + 1)
    side_heights = [z0 + height * j / stacks for j in range(stacks + 1)]
    if capped:
        n_cap_rings = max(1, round(radius / equilateral_height))
        # Centre first; the outermost cap ring is the side's end ring.
        cap_sizes = [1] + [round(sections * k / n_cap_rings) for k in range(1, n_cap_rings)]
        cap_radii = [radius * k / n_cap_rings for k in range(n_cap_rings)]
        ring_sizes = cap_sizes + side_sizes + cap_sizes[::-1]
        ring_radii = cap_radii + side_radii + cap_radii[::-1]
        ring_heights = [z0] * n_cap_rings + side_heights + [z0 + height] * n_cap_rings
    else:
        ring_sizes, ring_radii, ring_heights = side_sizes, side_radii, side_heights

    # Rings run bottom centre -> side -> top centre, so e_angle x e_up points
    # outward everywhere: -z on the bottom cap, radially on the side, +z on top.
    sizes = torch.tensor(ring_sizes, dtype=torch.long, device=device)
    phases = _alternating_half_step(len(ring_sizes), device)
    vertex_ring, angle = _ring_vertex_angles(sizes, phases)
    vertex_radius = torch.tensor(ring_radii, dtype=torch.float64, device=device)[vertex_ring]
    vertex_z = torch.tensor(ring_heights, dtype=torch.float64, device=device)[vertex_ring]
    vertices = torch.stack(
        [vertex_radius * torch.cos(angle), vertex_radius * torch.sin(angle), vertex_z], dim=1
    )
    bands = torch.arange(len(ring_sizes) - 1, device=device)
    faces = _stitch_rings(sizes, phases, bands, bands + 1)
    return _finish(vertices, faces, dtype)


def torus(
    major_radius: float = 1.0,
    minor_radius: float = 0.4,
    *,
    major_sections: int = 48,
    minor_sections: int = 24,
    staggered: bool = True,
    dtype: torch.dtype = torch.float64,
    device: DeviceLike = None,
) -> TriMesh:
    """Ring torus about the z axis, centred at the origin.

    Vertex ``(k, i)`` sits at major angle ``u = 2 pi k / major_sections`` and
    minor angle ``v = 2 pi (i + s_k) / minor_sections`` (``s_k`` is 1/2 on odd
    rings when ``staggered``, for near-equilateral triangles, else 0), at
    ``((R + r cos v) cos u, (R + r cos v) sin u, r sin v)``.

    Parameters
    ----------
    major_radius : float, default 1.0
        Distance ``R`` from the z axis to the centre of the tube.
    minor_radius : float, default 0.4
        Tube radius ``r < R``.
    major_sections : int, default 48
        Rings around the z axis, ``>= 3``.
    minor_sections : int, default 24
        Vertices around each ring, ``>= 3``.
    staggered : bool, default True
        Shift every other ring by half a step. ``False`` gives the regular grid of
        quads split along a diagonal, whose circles of constant ``v`` (about the z
        axis) are chains of edges.
    dtype : torch.dtype, default torch.float64
        Floating dtype of the vertices.
    device : str or torch.device, optional
        Device on which the mesh is built and stored.

    Returns
    -------
    TriMesh
        ``|V| = major_sections * minor_sections`` and ``|F| = 2 |V|``; closed,
        genus 1, ``chi = 0``, area close to ``4 pi^2 R r``.
    """
    if major_sections < 3 or minor_sections < 3:
        raise ValueError("major_sections and minor_sections must be >= 3")
    if not 0 < minor_radius < major_radius:
        raise ValueError("need 0 < minor_radius < major_radius for a ring torus")
    sizes = torch.full((major_sections,), minor_sections, dtype=torch.long, device=device)
    phases = _alternating_half_step(major_sections, device)
    if not staggered:
        phases = torch.zeros_like(phases)
    vertex_ring, minor_angle = _ring_vertex_angles(sizes, phases)
    major_angle = 2 * math.pi * vertex_ring.to(torch.float64) / major_sections
    distance_to_axis = major_radius + minor_radius * torch.cos(minor_angle)
    vertices = torch.stack(
        [
            distance_to_axis * torch.cos(major_angle),
            distance_to_axis * torch.sin(major_angle),
            minor_radius * torch.sin(minor_angle),
        ],
        dim=1,
    )
    rings = torch.arange(major_sections, device=device)
    faces = _stitch_rings(sizes, phases, rings, (rings + 1) % major_sections)
    # Here e_v x e_u points into the tube, so flip the stitched faces.
    return _finish(vertices, faces[:, [0, 2, 1]], dtype)


def grid(
    nx: int = 10,
    ny: int = 10,
    *,
    size: Tuple[float, float] = (1.0, 1.0),
    dtype: torch.dtype = torch.float64,
    device: DeviceLike = None,
) -> TriMesh:
    """Flat rectangle ``[-sx/2, sx/2] x [-sy/2, sy/2]`` in the plane z = 0.

    Each of the ``nx * ny`` cells is split along its diagonal from
    ``(x_min, y_min)`` to ``(x_max, y_max)``; all normals are +z.

    Parameters
    ----------
    nx, ny : int, default 10
        Number of cells along x and y, ``>= 1``.
    size : (float, float), default (1.0, 1.0)
        Side lengths ``(sx, sy)``.
    dtype : torch.dtype, default torch.float64
        Floating dtype of the vertices.
    device : str or torch.device, optional
        Device on which the mesh is built and stored.

    Returns
    -------
    TriMesh
        ``|V| = (nx + 1) * (ny + 1)``, ``|F| = 2 * nx * ny``; one boundary
        loop, ``chi = 1``.  Vertex ``(i, j)`` (``i`` along x) has index
        ``j * (nx + 1) + i``.
    """
    if nx < 1 or ny < 1:
        raise ValueError(f"nx and ny must be >= 1, got {nx}, {ny}")
    size_x, size_y = size
    xs = torch.linspace(-size_x / 2, size_x / 2, nx + 1, dtype=torch.float64, device=device)
    ys = torch.linspace(-size_y / 2, size_y / 2, ny + 1, dtype=torch.float64, device=device)
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    vertices = torch.stack([grid_x.flatten(), grid_y.flatten(), torch.zeros_like(grid_x).flatten()], 1)
    cell_i, cell_j = torch.meshgrid(
        torch.arange(nx, device=device), torch.arange(ny, device=device), indexing="xy"
    )
    corner = (cell_j * (nx + 1) + cell_i).flatten()
    right, up, up_right = corner + 1, corner + nx + 1, corner + nx + 2
    faces = torch.cat(
        [torch.stack([corner, right, up_right], 1), torch.stack([corner, up_right, up], 1)]
    )
    return _finish(vertices, faces, dtype)
