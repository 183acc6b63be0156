r"""A mesh renumbered so that neighbours lie close in memory: vertices along a Z-order curve.

Validation, the one-ring pattern, D_v and its products read, for every face or vertex,
the rows of its neighbours. Where the numbering scatters neighbours across the arrays
and the arrays outgrow the cache, each of those reads is a cache miss. The hierarchical
order of :func:`torchflow.meshes.icosphere` (each level's midpoints after every vertex of
the levels before), and subdivided or remeshed models in general, are numbered that way;
scans and marching-cubes meshes mostly are not. Measured at |V| = 2621442 (2 threads,
float64): a product of D_v with the (|V|, 3) coordinates takes 57 ms in the icosphere's
order, 24 ms in spatial order and 157 ms in a random one; below a few hundred thousand
vertices the blocks fit in the cache and the order hardly matters. torchflow never
renumbers a mesh behind the caller's back: :func:`spatially_ordered` is asked for, once,
and says how to map values back.

Vertices are sorted by the Morton code of their position (21 bits per axis in the
bounding cube: a 63-bit key), faces by their smallest new vertex index; each face keeps
its corners' cyclic order, so orientation and normals are unchanged. Ties keep the
original order (a stable sort), so the result is deterministic.
"""
from dataclasses import dataclass

import torch

from ._gather import gather_rows
from .mesh import TriMesh
from .validation import MeshError

_BITS = 21
#: From this many vertices on, a scattered numbering costs the products dearly: the (|V|, 3)
#: blocks outgrow the caches (at 163842 vertices the order made no difference, at 2621442 2.4×).
LARGE_MESH = 2**19
#: A median index gap along the edges above this (rows of three float64 96 KiB apart) is scattered.
SCATTERED_GAP = 4096


@dataclass
class SpatialOrder:
    """A mesh renumbered in spatial order, and the maps between the two numberings.

    Attributes
    ----------
    mesh : TriMesh
        The renumbered mesh: ``mesh.vertices == original.vertices[vertex_order]`` and
        face i is original face ``face_order[i]``, its corners relabelled.
    vertex_order : (|V|,) long
        New → original: new vertex i is original vertex ``vertex_order[i]``.
    vertex_rank : (|V|,) long
        Original → new, the inverse permutation: a per-vertex array ``x_new`` computed on
        ``mesh`` (e.g. ``flowlines(...).points``, shape (n, |V|, 3)) is
        ``x_new[..., vertex_rank, :]`` on the original vertices.
    face_order : (|F|,) long
        New → original for faces: a face field ``v`` of the original mesh is
        ``v[face_order]`` on the renumbered one.
    """

    mesh: TriMesh
    vertex_order: torch.Tensor
    vertex_rank: torch.Tensor
    face_order: torch.Tensor


def morton_codes(points, bits=_BITS):
    """(n,) int64 Z-order codes of ``points`` (n, 3), quantised to ``bits`` ≤ 21 bits per axis.

    The bounding box is scaled uniformly into the cube [0, 2^bits − 1]³ (a flat or
    degenerate box gives equal codes where the points coincide); bit 3b + c of a code is
    bit b of coordinate c.
    """
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"points must have shape (n, 3), got {tuple(points.shape)}")
    if not 1 <= bits <= _BITS:
        raise ValueError(f"bits must be between 1 and {_BITS}, got {bits}")
    points = points.detach().to(torch.float64)
    if not bool(torch.isfinite(points).all()):
        raise ValueError(f"points must be finite: NaN or inf in {int((~torch.isfinite(points).all(1)).sum())} rows")
    return _codes(points, bits)


def _codes(points, bits):
    """:func:`morton_codes` of finite float64 points (n, 3)."""
    if points.shape[0] == 0:
        return torch.zeros(0, dtype=torch.long, device=points.device)
    low = points.min(0).values
    extent = float((points.max(0).values - low).max())
    scale = (2**bits - 1) / extent if extent > 0 else 0.0
    codes = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
    for axis in range(3):
        cells = (points[:, axis] - low[axis]).mul_(scale).long()
        codes.bitwise_or_(_spread_bits_(cells).bitwise_left_shift_(axis))
    return codes


def _spread_bits_(x):
    """Bits 0 … 20 of the int64 tensor x moved to bits 0, 3, 6, … 60, in place (a 64-bit 'part by two')."""
    x.bitwise_and_(0x1FFFFF)
    for shift, mask in ((32, 0x1F00000000FFFF), (16, 0x1F0000FF0000FF), (8, 0x100F00F00F00F00F),
                        (4, 0x10C30C30C30C30C3), (2, 0x1249249249249249)):
        x.bitwise_or_(x << shift).bitwise_and_(mask)
    return x


def median_index_gap(faces):
    """Median of |i − j| over the three edges (i, j) of every face (int): how far apart neighbours are numbered.

    About a third of |V| for :func:`torchflow.meshes.icosphere`'s hierarchical order, a few
    after :func:`spatially_ordered`.
    """
    if faces.numel() == 0:
        return 0
    gaps = torch.cat([(faces[:, a] - faces[:, (a + 1) % 3]).abs_() for a in range(3)])
    return int(gaps.median())


def renumbering_pays(mesh, gap=None):
    """Whether :func:`spatially_ordered` is likely to speed up work on ``mesh`` (bool).

    True for a mesh of at least :data:`LARGE_MESH` vertices whose :func:`median_index_gap`
    (``gap``, when the caller has it already) exceeds :data:`SCATTERED_GAP`.
    """
    if mesh.n_vertices < LARGE_MESH:
        return False
    return (median_index_gap(mesh.faces) if gap is None else gap) > SCATTERED_GAP


def spatially_ordered(mesh, *, validate=True):
    """``mesh`` renumbered in spatial order (see the module docstring).

    Parameters
    ----------
    mesh : TriMesh
        Any mesh; to renumber arrays before paying for their validation, pass
        ``TriMesh(V, F, validate=False)`` and keep ``validate=True`` here.
    validate : bool, default True
        Validate the renumbered mesh (:class:`TriMesh`'s checks, which also build the
        edge table and face geometry the mesh keeps, faster in the new order).

    Returns
    -------
    SpatialOrder
        The renumbered mesh and the vertex and face maps.

    Examples
    --------
    >>> ordered = spatially_ordered(TriMesh(V, F, validate=False))
    >>> lines = flowlines(ordered.mesh, v[ordered.face_order], t)
    >>> points = lines.points[:, ordered.vertex_rank]     # (n, |V|, 3), original numbering
    """
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"mesh must be a TriMesh, got {type(mesh).__name__}")
    vertices, faces = mesh.vertices, mesh.faces
    n = vertices.shape[0]
    finite = torch.isfinite(vertices).all(1)
    if not bool(finite.all()):
        bad = torch.nonzero(~finite).flatten()
        raise MeshError(f"non-finite vertex positions (NaN or inf) at {bad.numel()} of {n} vertices, first "
                        f"{bad[:5].tolist()}: a spatial order needs finite ones")
    if faces.numel() and not (0 <= int(faces.min()) and int(faces.max()) < n):
        raise MeshError(f"face indices must lie in [0, {n}), got {int(faces.min())} … {int(faces.max())}")
    vertex_order = torch.sort(_codes(vertices.detach().to(torch.float64), _BITS), stable=True).indices
    vertex_rank = torch.empty_like(vertex_order)
    vertex_rank.index_copy_(0, vertex_order, torch.arange(n, device=vertices.device))
    relabelled = gather_rows(vertex_rank, faces)
    # Column by column: a reduction over the size-3 axis is many times slower on the CPU.
    first_corner = torch.minimum(torch.minimum(relabelled[:, 0], relabelled[:, 1]), relabelled[:, 2])
    if n < 2**31:
        # 32-bit keys: half the bytes to sort.
        first_corner = first_corner.to(torch.int32)
    face_order = torch.sort(first_corner, stable=True).indices
    renumbered = TriMesh(vertices.index_select(0, vertex_order), relabelled.index_select(0, face_order), validate=validate)
    return SpatialOrder(renumbered, vertex_order, vertex_rank, face_order)
