"""Combinatorial topology of triangle meshes: edges, adjacency, boundary, components, defects.

All functions take ``faces`` as an (F, 3) integer tensor of vertex indices (they need no positions)
and return torch tensors (long). Each face must have three distinct vertex indices: faces with a
repeated index have no well-defined edges, and :func:`edge_topology` rejects them (remove them
first with ``torchflow.validation.repair_mesh``). Index range is not checked here; that is
``torchflow.validation.check_mesh``'s job.

Half-edge ``h = 3 * f + a`` of face ``f`` runs from ``faces[f, a]`` to ``faces[f, (a + 1) % 3]``.

The per-element work is vectorised in torch. Graph traversals (components, loop ordering, fans)
run on numpy copies with ``scipy.sparse.csgraph``: they are load-time work, not on the flow's hot
path. Every function accepts a precomputed ``topology=edge_topology(faces)`` so that callers which
cache it (``TriMesh``) do not rebuild the edge table for each query.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Tuple

import numpy as np
import scipy.sparse as sp
import torch
from scipy.sparse.csgraph import connected_components as _csgraph_components
from scipy.sparse.csgraph import depth_first_order

from . import _pages

__all__ = [
    "EdgeTopology",
    "edge_topology",
    "face_adjacency",
    "boundary_edges",
    "boundary_loops",
    "connected_components",
    "euler_characteristic",
    "nonmanifold_edges",
    "vertex_fan_count",
    "nonmanifold_vertices",
    "inconsistent_edges",
]


@dataclass(frozen=True)
class EdgeTopology:
    """Undirected edge table of a triangle mesh, with the half-edges grouped per edge.

    Attributes
    ----------
    edges : (E, 2) long
        Unique undirected edges, ``edges[:, 0] < edges[:, 1]``, sorted lexicographically.
    face_edges : (F, 3) long
        ``face_edges[f, a]`` is the index of the edge of half-edge ``faces[f, a] -> faces[f, (a+1)%3]``.
    edge_face_count : (E,) long
        Number of faces using each edge (1: boundary, 2: manifold interior, > 2: non-manifold).
    halfedge_forward : (F, 3) bool
        True where the half-edge runs ``edges[e, 0] -> edges[e, 1]`` (from the lower index).
    halfedges_by_edge : (3F,) long
        Half-edge ids ``3 * f + a`` grouped by edge (edges in index order, ids ascending within an edge).
    edge_start : (E,) long
        Position in ``halfedges_by_edge`` of each edge's first half-edge; its half-edges occupy
        ``edge_start[e] : edge_start[e] + edge_face_count[e]``.
    halfedge_twin : (F, 3) long
        The other half-edge ``3 * g + b`` of the same edge where the edge has exactly two
        faces; -1 on boundary and non-manifold edges.
    """

    edges: torch.Tensor
    face_edges: torch.Tensor
    edge_face_count: torch.Tensor
    halfedge_forward: torch.Tensor
    halfedges_by_edge: torch.Tensor
    edge_start: torch.Tensor
    halfedge_twin: torch.Tensor

    @property
    def n_edges(self) -> int:
        return int(self.edges.shape[0])


def _as_faces(faces) -> torch.Tensor:
    faces = torch.as_tensor(faces)
    if faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {tuple(faces.shape)}")
    return faces.long()


def _topology(faces: torch.Tensor, topology: Optional[EdgeTopology]) -> EdgeTopology:
    return edge_topology(faces) if topology is None else topology


def edge_topology(faces) -> EdgeTopology:
    """Build the undirected edge table of a triangle mesh.

    Sizes: faces (F, 3) -> edges (E, 2), face_edges (F, 3), edge_face_count (E,), see
    :class:`EdgeTopology`.

    Parameters
    ----------
    faces : (F, 3) integer tensor
        Vertex indices of each triangle; the three indices of a face must be distinct.

    Returns
    -------
    EdgeTopology

    Raises
    ------
    ValueError
        If faces is not (F, 3) or a face repeats a vertex index.
    """
    faces = _as_faces(faces)
    repeated = (faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2]) | (faces[:, 2] == faces[:, 0])
    if bool(repeated.any()):
        first = repeated.nonzero().flatten()[:5].tolist()
        raise ValueError(
            f"{int(repeated.sum())} faces repeat a vertex index (first: {first}); "
            "remove them with torchflow.validation.repair_mesh before building the topology"
        )
    return _edge_table(faces)


def _edge_table(faces: torch.Tensor) -> EdgeTopology:
    """:func:`edge_topology` of long faces that repeat no index (checked by the caller)."""
    n_faces, device = faces.shape[0], faces.device
    n_halfedges = 3 * n_faces
    # One integer key per undirected edge, lower << bits | upper: a single stable sort groups
    # the half-edges by edge (ascending ids within an edge), and the edge table, counts and
    # inverse follow from it; the ends come back out of the keys by a shift and a mask.
    bits = max(int(faces.max()), 1).bit_length() if n_faces else 1
    keys = _pages.empty((n_faces, 3), dtype=torch.long, device=device)
    halfedge_forward = torch.empty((n_faces, 3), dtype=torch.bool, device=device)
    # Half-edge 3f + a runs from faces[f, a] to faces[f, (a + 1) % 3]: columns 0-1 and 2 by
    # shifted views of the faces, in place of a gathered copy of the heads.
    for columns, tails, heads in ((slice(0, 2), faces[:, :2], faces[:, 1:]), (slice(2, 3), faces[:, 2:], faces[:, :1])):
        key = keys[:, columns]
        # lower * (2^bits - 1) + lower + upper, written without a second temporary.
        torch.minimum(tails, heads, out=key).mul_((1 << bits) - 1).add_(tails).add_(heads)
        torch.lt(tails, heads, out=halfedge_forward[:, columns])
    sorted_keys = _pages.empty((n_halfedges,), dtype=torch.long, device=device)
    halfedges_by_edge = _pages.empty((n_halfedges,), dtype=torch.long, device=device)
    torch.sort(keys.view(-1), stable=True, out=(sorted_keys, halfedges_by_edge))
    # The keys' buffer, spent, marks the first half-edge of each edge as a long: its running sum
    # is then each sorted half-edge's edge, with no bool-to-long copy for the cumsum.
    is_first = keys.view(-1)
    is_first[:1] = 1
    torch.ne(sorted_keys[1:], sorted_keys[:-1], out=is_first[1:])
    edge_start = is_first.nonzero().flatten()
    n_edges = edge_start.numel()
    edges = _pages.empty((n_edges, 2), dtype=torch.long, device=device)
    lower_end, upper_end = edges.unbind(1)
    torch.index_select(sorted_keys, 0, edge_start, out=upper_end)
    del sorted_keys
    torch.bitwise_right_shift(upper_end, bits, out=lower_end)
    upper_end.bitwise_and_((1 << bits) - 1)
    counts = torch.empty_like(edge_start)
    torch.sub(edge_start[1:], edge_start[:-1], out=counts[:-1])
    counts[-1:] = n_halfedges - edge_start[-1:]
    edge_of_sorted = is_first.cumsum_(0).sub_(1)
    face_edges = _pages.empty((n_halfedges,), dtype=torch.long, device=device).index_copy_(0, halfedges_by_edge, edge_of_sorted)
    del keys, is_first, edge_of_sorted
    # Each of the two half-edges of a two-face edge is the other's twin: two scatters over
    # the edges rather than one over the sorted half-edges.
    _, first, second = _pairs(counts, edge_start, halfedges_by_edge)
    twin = _pages.empty((n_halfedges,), dtype=torch.long, device=device).fill_(-1)
    twin.index_copy_(0, first, second).index_copy_(0, second, first)
    return EdgeTopology(
        edges=edges,
        face_edges=face_edges.view(-1, 3),
        edge_face_count=counts,
        halfedge_forward=halfedge_forward,
        halfedges_by_edge=halfedges_by_edge,
        edge_start=edge_start,
        halfedge_twin=twin.view(-1, 3),
    )


def face_adjacency(faces, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Pairs of faces that share a manifold edge.

    Sizes: faces (F, 3) -> (P, 2), P = number of edges used by exactly two faces.

    Parameters
    ----------
    faces : (F, 3) integer tensor
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    (P, 2) long tensor
        Row ``i`` holds the two faces (lower id first) of the ``i``-th manifold edge, i.e. of edge
        ``(topology.edge_face_count == 2).nonzero()[i]``. Non-manifold edges (> 2 faces) are left
        out: their faces have no single neighbour across the edge.
    """
    _, first, second = _two_face_halfedges(_topology(faces, topology))
    return torch.stack([first // 3, second // 3], dim=1)


def _two_face_halfedges(topo: EdgeTopology) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The edges with exactly two faces, (P,), and their two half-edges, (P,) each, lower id first."""
    return _pairs(topo.edge_face_count, topo.edge_start, topo.halfedges_by_edge)


def _pairs(counts, edge_start, halfedges_by_edge) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`_two_face_halfedges` from the arrays of an :class:`EdgeTopology`: the two half-edges
    of such an edge sit next to each other in ``halfedges_by_edge``. Where every edge has
    two (a closed surface), they are its even and odd entries, as views."""
    if 2 * counts.numel() == halfedges_by_edge.numel() and bool((counts == 2).all()):
        pairs = halfedges_by_edge.view(-1, 2)
        return torch.arange(counts.numel(), device=counts.device), pairs[:, 0], pairs[:, 1]
    edge_ids = (counts == 2).nonzero().flatten()
    starts = edge_start.index_select(0, edge_ids)
    # One buffer for both, on huge pages where they pay (see _pages).
    first, second = _pages.empty((2, edge_ids.numel()), dtype=halfedges_by_edge.dtype, device=halfedges_by_edge.device)
    torch.index_select(halfedges_by_edge, 0, starts, out=first)
    torch.index_select(halfedges_by_edge[1:], 0, starts, out=second)
    return edge_ids, first, second


def boundary_edges(faces, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Edges used by exactly one face, oriented as in that face.

    Sizes: faces (F, 3) -> (B, 2).

    Parameters
    ----------
    faces : (F, 3) integer tensor
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    (B, 2) long tensor
        ``(tail, head)`` of each boundary half-edge, in face order. With counter-clockwise faces the
        surface lies to the left of each boundary edge.
    """
    faces = _as_faces(faces)
    topo = _topology(faces, topology)
    face_id, corner = (topo.edge_face_count[topo.face_edges] == 1).nonzero(as_tuple=True)
    return torch.stack([faces[face_id, corner], faces[face_id, (corner + 1) % 3]], dim=1)


def _component_labels(edges: np.ndarray, n_nodes: int) -> np.ndarray:
    graph = sp.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n_nodes, n_nodes))
    return _csgraph_components(graph, directed=False)[1]


def _closed_walk_successor(tails: np.ndarray, heads: np.ndarray, loop_of_edge: np.ndarray) -> Optional[np.ndarray]:
    """Successor of each directed boundary edge in one closed walk per loop, or None if impossible.

    A closed walk through every edge of a loop exists when each vertex has as many outgoing as
    incoming boundary edges, which holds for consistently oriented meshes.
    """
    by_tail = np.argsort(tails, kind="stable")
    by_head = np.argsort(heads, kind="stable")
    if not np.array_equal(tails[by_tail], heads[by_head]):
        return None
    successor = np.empty(len(tails), dtype=np.int64)
    successor[by_head] = by_tail
    # The pairing above may split a loop into several cycles where it touches itself (bow-tie
    # vertices). Swapping the successors of two edges entering the same vertex from different
    # cycles joins those cycles; doing it at every shared vertex leaves one cycle per loop.
    n_cycles, cycle_of_edge = _csgraph_components(
        sp.coo_matrix((np.ones(len(tails)), (np.arange(len(tails)), successor)), shape=(len(tails),) * 2),
        directed=True,
        connection="weak",
    )
    if n_cycles == loop_of_edge.max() + 1:
        return successor
    parent = np.arange(n_cycles)

    def root(cycle: int) -> int:
        while parent[cycle] != cycle:
            parent[cycle] = parent[parent[cycle]]
            cycle = parent[cycle]
        return cycle

    incoming_sorted = heads[by_head]
    shared = np.flatnonzero(incoming_sorted[1:] == incoming_sorted[:-1])
    for position in shared:
        first, second = by_head[position], by_head[position + 1]
        first_root, second_root = root(cycle_of_edge[first]), root(cycle_of_edge[second])
        if first_root != second_root:
            successor[first], successor[second] = successor[second], successor[first]
            parent[second_root] = first_root
    return successor


def boundary_loops(faces, *, topology: Optional[EdgeTopology] = None) -> List[torch.Tensor]:
    """Boundary loops, each as its vertices in walking order.

    Sizes: faces (F, 3) -> list of L tensors of shape (n_l,), n_l = number of edges of loop l.

    A loop is a connected component of the graph of boundary edges (edges used by one face). Loops
    that touch themselves at a vertex (bow-tie boundary vertices) are returned as one closed walk in
    which that vertex appears more than once. The first vertex is not repeated at the end.

    Parameters
    ----------
    faces : (F, 3) integer tensor
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    list of (n_l,) long tensors
        Sorted by their lowest vertex id, and each starting at that vertex. On consistently
        oriented meshes consecutive entries are joined by boundary edges, walked as in the faces
        (surface on the left). If the orientation is inconsistent no such walk need exist; each loop
        then lists its vertices in depth-first order from its lowest vertex.
    """
    faces = _as_faces(faces)
    edges = boundary_edges(faces, topology=topology).cpu().numpy()
    if len(edges) == 0:
        return []
    tails, heads = edges[:, 0], edges[:, 1]
    # Compact node ids keep the graph proportional to the boundary, not to the whole mesh.
    boundary_vertices, local = np.unique(edges, return_inverse=True)
    local = local.reshape(-1, 2)
    vertex_loop = _component_labels(local, len(boundary_vertices))
    loop_of_edge = vertex_loop[local[:, 0]]
    successor = _closed_walk_successor(tails, heads, loop_of_edge)
    if successor is None:
        loops = [_depth_first_loop(local, boundary_vertices, vertex_loop, loop) for loop in range(vertex_loop.max() + 1)]
        return [loop.to(faces.device) for loop in loops]
    order = np.lexsort((np.arange(len(tails)), tails, loop_of_edge))
    is_root = np.r_[True, loop_of_edge[order][1:] != loop_of_edge[order][:-1]]
    position = _walk_positions_from_roots(successor, order[is_root])
    walk = np.lexsort((position, loop_of_edge))
    split_at = np.flatnonzero(np.diff(loop_of_edge[walk])) + 1
    return [torch.from_numpy(part).to(faces.device) for part in np.split(tails[walk], split_at)]


def _walk_positions_from_roots(successor: np.ndarray, roots: np.ndarray) -> np.ndarray:
    """Steps from the root of each element's cycle to the element, for all cycles at once."""
    predecessor = np.empty_like(successor)
    predecessor[successor] = np.arange(len(successor))
    jump = successor.copy()
    jump[predecessor[roots]] = -1
    steps_to_end = (jump >= 0).astype(np.int64)
    while (jump >= 0).any():
        active = jump >= 0
        target = np.where(active, jump, 0)
        steps_to_end = np.where(active, steps_to_end + steps_to_end[target], steps_to_end)
        jump = np.where(active, jump[target], jump)
    # Sorting by descending distance to the cycle's end is sorting by distance from its root.
    return -steps_to_end


def _depth_first_loop(local_edges, boundary_vertices, vertex_loop, loop) -> torch.Tensor:
    graph = sp.coo_matrix(
        (np.ones(len(local_edges)), (local_edges[:, 0], local_edges[:, 1])), shape=(len(boundary_vertices),) * 2
    )
    start = int(np.flatnonzero(vertex_loop == loop)[0])
    visited = depth_first_order(graph, start, directed=False, return_predecessors=False)
    return torch.from_numpy(boundary_vertices[visited])


def connected_components(
    faces, n_vertices: int, *, topology: Optional[EdgeTopology] = None
) -> Tuple[int, torch.Tensor]:
    """Vertex-connected components of the referenced vertices.

    Sizes: faces (F, 3) -> (int, labels (V,)), V = n_vertices.

    Parameters
    ----------
    faces : (F, 3) integer tensor
    n_vertices : int
        Number of vertices V (may exceed the largest index: trailing vertices are unreferenced).
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    n_components : int
        Number of components, counting referenced vertices only.
    labels : (V,) long tensor
        Component of each vertex, numbered ``0 .. n_components - 1`` in order of each component's
        lowest vertex id; ``-1`` for unreferenced vertices, which belong to no surface component.
    """
    faces = _as_faces(faces)
    topo = _topology(faces, topology)
    raw = _component_labels(topo.edges.cpu().numpy(), n_vertices)
    referenced = torch.bincount(faces.reshape(-1), minlength=n_vertices).cpu().numpy() > 0
    # csgraph numbers components by their lowest node, so np.unique keeps that order.
    kept, compact = np.unique(raw[referenced], return_inverse=True)
    labels = np.full(n_vertices, -1, dtype=np.int64)
    labels[referenced] = compact
    return len(kept), torch.from_numpy(labels).to(faces.device)


def euler_characteristic(faces, n_vertices: int, *, topology: Optional[EdgeTopology] = None) -> int:
    """Euler characteristic V_referenced - E + F.

    Sizes: faces (F, 3) -> int.

    Parameters
    ----------
    faces : (F, 3) integer tensor
    n_vertices : int
        Number of vertices; unreferenced ones do not count.
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    int
    """
    faces = _as_faces(faces)
    topo = _topology(faces, topology)
    n_referenced = int((torch.bincount(faces.reshape(-1), minlength=n_vertices) > 0).sum())
    return n_referenced - topo.n_edges + int(faces.shape[0])


def nonmanifold_edges(faces, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Edges used by more than two faces.

    Sizes: faces (F, 3) -> (K,) indices into ``edge_topology(faces).edges``.
    """
    topo = _topology(faces, topology)
    return (topo.edge_face_count > 2).nonzero().flatten()


def vertex_fan_count(faces, n_vertices: int, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Number of edge-connected fans of faces around each vertex.

    Sizes: faces (F, 3) -> (V,), V = n_vertices.

    Two faces around a vertex ``v`` belong to the same fan when they are joined by a chain of faces
    around ``v`` in which consecutive faces share an edge that contains ``v``. A manifold vertex has
    one fan; a pinch (bow-tie) vertex has more. Unreferenced vertices have 0.

    Where every edge has at most two faces that traverse it in opposite directions (every mesh
    ``check_mesh`` accepts), the fans are the orbits of the rotation about each vertex and are
    counted in torch (:func:`_rotation_fan_count`); elsewhere they are the components of the graph
    of corners that share an edge (scipy).

    Parameters
    ----------
    faces : (F, 3) integer tensor
    n_vertices : int
    topology : EdgeTopology, optional
        Precomputed ``edge_topology(faces)``.

    Returns
    -------
    (V,) long tensor
    """
    faces = _as_faces(faces)
    topo = _topology(faces, topology)
    if bool((topo.edge_face_count > 2).any()) or len(inconsistent_edges(faces, topology=topo)):
        return _corner_graph_fan_count(faces, n_vertices, topo)
    return _rotation_fan_count(faces, n_vertices, topo)


def _rotation_fan_count(faces: torch.Tensor, n_vertices: int, topo: EdgeTopology) -> torch.Tensor:
    """Fans as orbits of the rotation about each vertex; needs manifold, consistently oriented edges.

    Corner 3f + a sits at v = ``faces[f, a]``; its outgoing half-edge is 3f + a and its incoming one
    3f + (a + 2) % 3. The rotation moves a corner across its incoming half-edge u -> v to the twin
    v -> u, which is the outgoing half-edge of the next corner at v: the successor of corner 3f + a
    is the twin of half-edge 3f + (a + 2) % 3, the twins' columns rolled by one (no division by 3).
    A boundary half-edge has no twin and ends the orbit (an open fan, which begins at a corner
    whose outgoing half-edge has no twin). One walk per vertex, from a corner that begins an open
    fan where there is one, covers all the vertex's corners exactly when the vertex has one fan;
    the few vertices where it does not (pinch vertices) are counted on the faces around them by
    :func:`_corner_graph_fan_count`.
    """
    twin = topo.halfedge_twin
    n_corners = twin.numel()
    # A sentinel corner `stop`, its own successor, where a walk stays once it is over: the walks
    # move in place, and the arrays are compacted only when half of them have ended (masking
    # them at every step costs more than the steps themselves).
    stop = n_corners
    successor = _pages.empty((n_corners + 1,), dtype=torch.long, device=faces.device)
    by_corner = successor[:-1].view(-1, 3)
    by_corner[:, 0] = twin[:, 2]
    by_corner[:, 1:] = twin[:, :2]
    successor[-1] = stop
    successor.masked_fill_(successor < 0, stop)
    begins = twin < 0
    vertex = faces.reshape(-1)
    valence = torch.bincount(vertex, minlength=n_vertices)
    # Each vertex's walk starts at any of its corners (a vertex of one closed fan has them all on
    # its orbit), or at its lowest corner that begins an open fan where it has one (those are
    # few: a reduction over them alone). Any corner: the faces' corners a = 0, 1, 2 written in
    # turn, no reduction over all 3|F| (a scatter-min took twice as long at millions of faces).
    start = torch.full((n_vertices,), n_corners, device=faces.device)
    corner = torch.arange(faces.shape[0], device=faces.device).mul_(3)
    for column in faces.unbind(1):
        start.index_copy_(0, column, corner)
        corner.add_(1)
    del corner
    opening = begins.view(-1).nonzero().flatten()
    start_open = torch.full_like(start, n_corners).scatter_reduce_(0, vertex.index_select(0, opening), opening, reduce="amin")
    start = torch.where(start_open < n_corners, start_open, start)
    walking = (valence > 0).nonzero().flatten()
    first = start.index_select(0, walking)
    current = successor.index_select(0, first)
    # Steps go back and forth between two buffers, and `moving` is a long so that adding it
    # converts nothing: at millions of vertices a fresh array per step is paid in page faults.
    following = torch.empty_like(current)
    moving = torch.empty_like(current)
    length = torch.ones_like(walking)
    covered = torch.zeros_like(valence)
    while True:
        # A closed fan's walk is over when it is back at its first corner, an open one at its end.
        current.masked_fill_(current == first, stop)
        torch.ne(current, stop, out=moving)
        count = int(moving.sum())
        if count == 0:
            covered.index_copy_(0, walking, length)
            break
        if count <= walking.numel() // 2:
            keep = moving.bool()
            covered.index_copy_(0, walking[~keep], length[~keep])
            walking, first, length, current = walking[keep], first[keep], length[keep] + 1, current[keep]
            following, moving = torch.empty_like(current), torch.empty_like(current)
        else:
            length += moving
        current, following = torch.index_select(successor, 0, current, out=following), current
    fans = (valence > 0).long()
    pinched = ((covered != valence) & (valence > 0)).nonzero().flatten()
    if pinched.numel():
        around = torch.isin(faces, pinched).any(dim=1)
        exact = _corner_graph_fan_count(faces[around], n_vertices, edge_topology(faces[around]))
        fans.index_copy_(0, pinched, exact.index_select(0, pinched))
    return fans


def _corner_graph_fan_count(faces: torch.Tensor, n_vertices: int, topo: EdgeTopology) -> torch.Tensor:
    """Fans as connected components of the corners that share an edge at their vertex (any mesh)."""
    n_corners = 3 * faces.shape[0]
    halfedge = torch.arange(n_corners, device=faces.device)
    # Corner 3f + a is the corner of face f at faces[f, a], the tail of half-edge 3f + a.
    tail_corner = halfedge
    head_corner = halfedge - halfedge % 3 + (halfedge + 1) % 3
    forward = topo.halfedge_forward.reshape(-1)
    lower_corner = torch.where(forward, tail_corner, head_corner)
    upper_corner = torch.where(forward, head_corner, tail_corner)
    # Joining every half-edge of an edge to that edge's first half-edge links, at each endpoint, all
    # corners of faces sharing the edge: that is exactly the "share an edge containing v" relation.
    first = topo.halfedges_by_edge[topo.edge_start[topo.face_edges.reshape(-1)]]
    links = torch.cat(
        [
            torch.stack([lower_corner, lower_corner[first]], dim=1),
            torch.stack([upper_corner, upper_corner[first]], dim=1),
        ]
    ).cpu().numpy()
    fan_of_corner = _component_labels(links, n_corners)
    vertex_of_fan = np.empty(fan_of_corner.max() + 1 if n_corners else 0, dtype=np.int64)
    vertex_of_fan[fan_of_corner] = faces.reshape(-1).cpu().numpy()
    return torch.bincount(torch.from_numpy(vertex_of_fan), minlength=n_vertices).to(faces.device)


def nonmanifold_vertices(faces, n_vertices: int, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Pinch (bow-tie) vertices: vertices whose incident faces form more than one fan.

    Sizes: faces (F, 3) -> (K,) vertex ids, ascending. See :func:`vertex_fan_count`.
    """
    return (vertex_fan_count(faces, n_vertices, topology=topology) > 1).nonzero().flatten()


def inconsistent_edges(faces, *, topology: Optional[EdgeTopology] = None) -> torch.Tensor:
    """Manifold edges whose two faces traverse them in the same direction.

    Sizes: faces (F, 3) -> (K,) indices into ``edge_topology(faces).edges``.

    Consistently oriented neighbours traverse their shared edge in opposite directions. Edges with
    more than two faces are reported by :func:`nonmanifold_edges` instead, since no orientation can
    make three faces pairwise consistent.
    """
    topo = _topology(faces, topology)
    return _same_direction(topo, *_two_face_halfedges(topo))


def _same_direction(topo: EdgeTopology, edge_ids, first, second) -> torch.Tensor:
    """:func:`inconsistent_edges` from :func:`_two_face_halfedges`."""
    forward = topo.halfedge_forward.reshape(-1)
    return edge_ids[forward.index_select(0, first) == forward.index_select(0, second)]
