"""Topology on hand-made meshes and on the real meshes of /work/shared/meshes.

Expected numbers for the real meshes come from shared/meshes/SOURCES.md, measured independently
(networkx, per-vertex Python loops) by shared/meshes/measure_stats.py.
"""

from functools import lru_cache
from pathlib import Path

import numpy as np
import pytest
import torch

from torchflow import topology

MESH_DIR = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


@lru_cache(maxsize=None)
def load_raw_mesh(name):
    """(vertices float64 (V,3), faces long (F,3)) exactly as in the file: nothing merged or dropped.

    Our own reader because trimesh drops unreferenced vertices even with process=False. Handles the
    subset the shared meshes use: OBJ ``v``/``f`` lines (1-based, ``i/j/k`` tokens) and plain OFF.
    """
    path = MESH_DIR / name
    if not path.is_file():
        pytest.skip(f"shared test mesh {path} not available")
    lines = path.read_text(errors="replace").splitlines()
    if path.suffix == ".off":
        rows = [row for row in (line.split("#")[0].split() for line in lines) if row]
        n_vertices, n_faces = int(rows[1][0]), int(rows[1][1])
        vertices = np.array(rows[2 : 2 + n_vertices], dtype=float)[:, :3]
        faces = np.array([row[1:4] for row in rows[2 + n_vertices : 2 + n_vertices + n_faces]], dtype=int)
    else:
        vertices = np.array([line.split()[1:4] for line in lines if line.startswith("v ")], dtype=float)
        faces = np.array(
            [[token.split("/")[0] for token in line.split()[1:4]] for line in lines if line.startswith("f ")],
            dtype=int,
        ) - 1
    return torch.from_numpy(vertices), torch.from_numpy(faces).long()


# Outward-oriented unit tetrahedron.
TETRA = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
TRIANGLE = torch.tensor([[0, 1, 2]])


def assert_walks_boundary(loop, faces):
    """Consecutive loop vertices (cyclically) are exactly the boundary half-edges, each used once."""
    steps = sorted(zip(loop.tolist(), torch.roll(loop, -1).tolist()))
    assert steps == sorted(map(tuple, topology.boundary_edges(faces).tolist()))


def test_edge_table_of_tetrahedron():
    topo = topology.edge_topology(TETRA)
    assert topo.edges.tolist() == [[0, 1], [0, 2], [0, 3], [1, 2], [1, 3], [2, 3]]
    assert topo.edge_face_count.tolist() == [2] * 6
    half_edges = torch.stack([TETRA, TETRA[:, [1, 2, 0]]], dim=-1)
    assert torch.equal(topo.edges[topo.face_edges], half_edges.sort(dim=-1).values)
    assert torch.equal(topo.halfedge_forward, half_edges[..., 0] < half_edges[..., 1])


def test_tetrahedron_is_closed_sphere():
    assert topology.euler_characteristic(TETRA, 4) == 2
    assert topology.boundary_edges(TETRA).shape == (0, 2)
    assert topology.boundary_loops(TETRA) == []
    assert topology.connected_components(TETRA, 4)[0] == 1
    assert len(topology.inconsistent_edges(TETRA)) == 0
    assert len(topology.nonmanifold_edges(TETRA)) == 0
    assert topology.vertex_fan_count(TETRA, 4).tolist() == [1, 1, 1, 1]
    pairs = topology.face_adjacency(TETRA)
    assert pairs.shape == (6, 2)
    # Every pair of tetrahedron faces shares exactly one edge.
    assert sorted(map(tuple, pairs.tolist())) == [(a, b) for a in range(4) for b in range(a + 1, 4)]


def test_single_triangle_has_one_boundary_loop():
    assert topology.boundary_edges(TRIANGLE).tolist() == [[0, 1], [1, 2], [2, 0]]
    loops = topology.boundary_loops(TRIANGLE)
    assert [loop.tolist() for loop in loops] == [[0, 1, 2]]
    assert topology.euler_characteristic(TRIANGLE, 3) == 1
    assert topology.face_adjacency(TRIANGLE).shape == (0, 2)


def test_flipped_neighbour_is_inconsistent():
    flipped = torch.tensor([[0, 1, 2], [1, 2, 3]])
    topo = topology.edge_topology(flipped)
    assert topo.edges[topology.inconsistent_edges(flipped)].tolist() == [[1, 2]]
    assert len(topology.inconsistent_edges(torch.tensor([[0, 1, 2], [2, 1, 3]]))) == 0


def test_three_faces_on_one_edge_are_nonmanifold():
    fin = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    topo = topology.edge_topology(fin)
    nonmanifold = topology.nonmanifold_edges(fin)
    assert topo.edges[nonmanifold].tolist() == [[0, 1]]
    assert topo.edge_face_count[nonmanifold].tolist() == [3]
    assert topology.face_adjacency(fin).shape == (0, 2)
    # Orientation is only judged on two-face edges.
    assert len(topology.inconsistent_edges(fin)) == 0


def test_tetrahedra_sharing_a_vertex_pinch_it():
    pinched = torch.cat([TETRA, TETRA + 3])
    assert topology.nonmanifold_vertices(pinched, 7).tolist() == [3]
    assert topology.vertex_fan_count(pinched, 7)[3] == 2
    assert topology.connected_components(pinched, 7)[0] == 1
    assert topology.euler_characteristic(pinched, 7) == 7 - 12 + 8
    assert len(topology.nonmanifold_edges(pinched)) == 0


def test_bow_tie_boundary_is_one_walk_through_the_pinch():
    bow_tie = torch.tensor([[0, 1, 2], [0, 3, 4]])
    loops = topology.boundary_loops(bow_tie)
    assert len(loops) == 1 and len(loops[0]) == 6
    assert loops[0].tolist().count(0) == 2
    assert_walks_boundary(loops[0], bow_tie)
    assert topology.nonmanifold_vertices(bow_tie, 5).tolist() == [0]


def test_annulus_has_two_loops_walked_along_the_faces():
    # Square ring of 8 outer and 4 inner vertices around a square hole, 12 counter-clockwise faces.
    outer = torch.arange(8)
    inner = 8 + torch.arange(4)
    faces = []
    for side in range(4):
        o0, o1, o2 = outer[2 * side], outer[2 * side + 1], outer[(2 * side + 2) % 8]
        i0, i1 = inner[side], inner[(side + 1) % 4]
        faces += [[o0, o1, i0], [o1, i1, i0], [o1, o2, i1]]
    faces = torch.tensor(faces)
    loops = topology.boundary_loops(faces)
    assert [loop.tolist() for loop in loops] == [list(range(8)), [8, 11, 10, 9]]
    steps = sorted((int(a), int(b)) for loop in loops for a, b in zip(loop, torch.roll(loop, -1)))
    assert steps == sorted(map(tuple, topology.boundary_edges(faces).tolist()))
    assert topology.euler_characteristic(faces, 12) == 0


def test_unreferenced_vertices_are_in_no_component():
    n_components, labels = topology.connected_components(torch.cat([TRIANGLE, TRIANGLE + 4]), 8)
    assert n_components == 2
    assert labels.tolist() == [0, 0, 0, -1, 1, 1, 1, -1]
    assert topology.euler_characteristic(TRIANGLE, 5) == 1
    assert topology.vertex_fan_count(TRIANGLE, 5).tolist() == [1, 1, 1, 0, 0]


def test_repeated_index_is_rejected():
    with pytest.raises(ValueError, match="repeat a vertex index"):
        topology.edge_topology(torch.tensor([[0, 1, 2], [3, 3, 1]]))


# ---------------------------------------------------------------- real meshes (SOURCES.md)


def test_teddy_is_a_closed_sphere():
    vertices, faces = load_raw_mesh("teddy.off")
    topo = topology.edge_topology(faces)
    assert topology.euler_characteristic(faces, len(vertices), topology=topo) == 2
    assert topology.boundary_loops(faces, topology=topo) == []
    assert topology.connected_components(faces, len(vertices), topology=topo)[0] == 1
    assert len(topology.inconsistent_edges(faces, topology=topo)) == 0


def test_camelhead_has_one_loop_of_56_edges():
    vertices, faces = load_raw_mesh("camelhead.off")
    loops = topology.boundary_loops(faces)
    assert [len(loop) for loop in loops] == [56]
    assert len(set(loops[0].tolist())) == 56
    assert_walks_boundary(loops[0], faces)
    assert topology.euler_characteristic(faces, len(vertices)) == 1


def test_rocker_arm_is_a_torus():
    vertices, faces = load_raw_mesh("rocker_arm.obj")
    assert topology.euler_characteristic(faces, len(vertices)) == 0
    assert topology.boundary_loops(faces) == []


def test_plane_holes_has_27_loops():
    vertices, faces = load_raw_mesh("plane_holes.obj")
    loops = topology.boundary_loops(faces)
    assert sorted(len(loop) for loop in loops) == [12] * 25 + [13, 28]
    assert topology.euler_characteristic(faces, len(vertices)) == -25


def test_bunny_scan_counts_referenced_vertices_only():
    vertices, faces = load_raw_mesh("bunny_scan.obj")
    assert len(vertices) == 35947
    n_components, labels = topology.connected_components(faces, len(vertices))
    assert n_components == 1
    assert int((labels == -1).sum()) == 1113
    assert topology.euler_characteristic(faces, len(vertices)) == -3
    assert sorted(len(loop) for loop in topology.boundary_loops(faces)) == [22, 39, 40, 42, 80]


def test_teapot_has_bow_tie_boundary_vertices_but_no_nonmanifold_edges():
    vertices, faces = load_raw_mesh("teapot.obj")
    topo = topology.edge_topology(faces)
    pinches = topology.nonmanifold_vertices(faces, len(vertices), topology=topo)
    assert len(pinches) == 38
    assert len(topology.nonmanifold_edges(faces, topology=topo)) == 0
    # SOURCES.md: all 38 lie on the boundary, where several boundary loops touch.
    boundary_degree = torch.bincount(topology.boundary_edges(faces, topology=topo).flatten(), minlength=len(vertices))
    assert set(boundary_degree[pinches].tolist()) <= {4, 6, 8}
    loops = topology.boundary_loops(faces, topology=topo)
    assert len(loops) == 10
    for loop in loops:
        steps = list(zip(loop.tolist(), torch.roll(loop, -1).tolist()))
        assert len(set(steps)) == len(steps)
    assert sum(len(loop) for loop in loops) == len(topology.boundary_edges(faces, topology=topo))
    assert topology.connected_components(faces, len(vertices), topology=topo)[0] == 4
    assert topology.euler_characteristic(faces, len(vertices), topology=topo) == -34


def test_cow_pinch_vertex_253():
    vertices, faces = load_raw_mesh("cow.obj")
    fans = topology.vertex_fan_count(faces, len(vertices))
    assert (fans > 1).nonzero().flatten().tolist() == [253]
    assert fans[253] == 2
    assert int((faces == 253).any(dim=1).sum()) == 10
    assert topology.boundary_loops(faces) == []
    assert topology.euler_characteristic(faces, len(vertices)) == 1


def test_boundary_of_inconsistent_mesh_still_lists_each_loop():
    flipped = torch.tensor([[0, 1, 2], [1, 2, 3]])
    loops = topology.boundary_loops(flipped)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2, 3]


FAN_CASES = {
    "tetrahedron": TETRA,
    "two tetrahedra pinched at a vertex": torch.cat([TETRA, TETRA + 3]),
    "bow-tie of two triangles (two open fans)": torch.tensor([[0, 1, 2], [0, 3, 4]]),
    "open fan and closed fan at one vertex": torch.cat([TETRA, torch.tensor([[0, 4, 5]])]),
    "single triangle": TRIANGLE,
}


@pytest.mark.parametrize("name", FAN_CASES)
def test_rotation_fans_equal_corner_graph_fans(name):
    faces = FAN_CASES[name]
    n_vertices = int(faces.max()) + 2  # one unreferenced vertex too
    topo = topology.edge_topology(faces)
    expected = topology._corner_graph_fan_count(faces, n_vertices, topo)
    assert torch.equal(topology._rotation_fan_count(faces, n_vertices, topo), expected)
    assert expected[-1] == 0


@pytest.mark.parametrize("name", ["cow.obj", "teapot.obj", "camelhead.off", "bunny_scan.obj"])
def test_rotation_fans_equal_corner_graph_fans_on_real_meshes(name):
    vertices, faces = load_raw_mesh(name)
    topo = topology.edge_topology(faces)
    expected = topology._corner_graph_fan_count(faces, len(vertices), topo)
    assert torch.equal(topology._rotation_fan_count(faces, len(vertices), topo), expected)


@pytest.mark.parametrize("closed", [True, False])
def test_two_face_edges_and_their_half_edges_match_a_loop_over_the_edges(closed):
    # A closed mesh takes the views of every edge's pair; an open one the search for
    # two-face edges: both must list each two-face edge's half-edges, lower id first.
    from torchflow import meshes

    faces = meshes.icosphere(2).faces.long()
    if not closed:
        faces = faces[5:]
    topo = topology.edge_topology(faces)
    edge_ids, first, second = topology._two_face_halfedges(topo)
    expected = [
        (e, topo.halfedges_by_edge[start].item(), topo.halfedges_by_edge[start + 1].item())
        for e, (start, count) in enumerate(zip(topo.edge_start.tolist(), topo.edge_face_count.tolist()))
        if count == 2
    ]
    assert list(zip(edge_ids.tolist(), first.tolist(), second.tolist())) == expected
    assert all(a < b for _, a, b in expected) and (len(expected) == topo.n_edges) == closed
