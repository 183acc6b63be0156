"""TriMesh: construction, loading without silent changes, cached geometry, conversions."""
import math

import numpy as np
import pytest
import torch
import trimesh

from helpers import bumpy_sphere, shared_mesh_path
from torchflow import MeshError, TriMesh, meshes

TETRAHEDRON = (
    np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]),
    np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]),
)


def test_construction_from_numpy_and_torch():
    vertices, faces = TETRAHEDRON
    mesh = TriMesh(vertices, faces.astype(np.int32))
    assert mesh.faces.dtype == torch.long and mesh.vertices.dtype == torch.float64
    assert (mesh.n_vertices, mesh.n_faces) == (4, 4)
    same = TriMesh(torch.from_numpy(vertices).float(), torch.from_numpy(faces))
    assert same.dtype == torch.float32
    torch.testing.assert_close(same.face_areas.double(), mesh.face_areas, rtol=1e-6, atol=0)


def test_geometry_of_the_tetrahedron():
    mesh = TriMesh(*TETRAHEDRON)
    expected_areas = torch.tensor([0.5, 0.5, 0.5, math.sqrt(3) / 2], dtype=torch.float64)
    torch.testing.assert_close(mesh.face_areas, expected_areas)
    # Outward normals: the three axis faces point to −x, −y, −z.
    torch.testing.assert_close(mesh.face_normals[:3], -torch.eye(3, dtype=torch.float64)[[2, 1, 0]])
    torch.testing.assert_close(mesh.vertex_areas.sum(), mesh.total_area)
    assert math.isclose(mesh.characteristic_length, math.sqrt(float(mesh.total_area) / (4 * math.pi)))
    assert mesh.is_closed and mesh.euler_characteristic == 2 and mesh.n_components == 1 and mesh.genus == 0
    assert mesh.edges.shape == (6, 2) and mesh.face_adjacency.shape == (6, 2)


def test_unit_sphere_characteristic_length_tends_to_one():
    assert abs(meshes.icosphere(5).characteristic_length - 1.0) < 1e-3


def test_to_changes_dtype_and_keeps_faces():
    mesh = meshes.icosphere(1)
    single = mesh.to(dtype=torch.float32)
    assert single.dtype == torch.float32 and single.faces is not None
    torch.testing.assert_close(single.vertices.double(), mesh.vertices, rtol=1e-7, atol=0)
    with pytest.raises(MeshError, match="float32 or torch.float64"):
        mesh.to(dtype=torch.float16)


def test_trimesh_round_trip_keeps_order():
    mesh = meshes.icosphere(2)
    back = TriMesh.from_trimesh(mesh.to_trimesh())
    torch.testing.assert_close(back.vertices, mesh.vertices, rtol=0, atol=0)
    assert torch.equal(back.faces, mesh.faces)


@pytest.mark.parametrize("suffix", [".obj", ".off", ".ply"])
def test_load_round_trip_through_files(tmp_path, suffix):
    mesh = meshes.torus(major_sections=12, minor_sections=8)
    path = tmp_path / f"torus{suffix}"
    mesh.to_trimesh().export(path)
    loaded = TriMesh.load(path)
    assert torch.equal(loaded.faces, mesh.faces)
    torch.testing.assert_close(loaded.vertices, mesh.vertices, rtol=0, atol=1e-6)
    assert loaded.euler_characteristic == 0 and loaded.genus == 1


def test_load_stl_merges_coincident_corners(tmp_path):
    """STL stores 3 corners per triangle; loading must restore the shared vertices."""
    mesh = meshes.icosphere(1)
    path = tmp_path / "sphere.stl"
    mesh.to_trimesh().export(path)
    assert len(trimesh.load(path, process=False).vertices) == 3 * mesh.n_faces
    loaded = TriMesh.load(path)
    assert loaded.n_faces == mesh.n_faces and loaded.n_vertices == mesh.n_vertices
    assert loaded.is_closed and loaded.n_components == 1 and loaded.genus == 0
    assert loaded.load_notes == (f"STL has no shared vertices: merged its {3 * mesh.n_faces} triangle corners into {mesh.n_vertices} vertices",)
    obj = tmp_path / "sphere.obj"
    mesh.to_trimesh().export(obj)
    assert TriMesh.load(obj).load_notes == ()


def test_load_keeps_unreferenced_vertices():
    """trimesh drops bunny_scan's 1113 unreferenced vertices; TriMesh.load must not."""
    path = shared_mesh_path("bunny_scan.obj")
    mesh = TriMesh.load(path)
    assert mesh.n_vertices == 35947 and mesh.n_faces == 69451
    assert int((mesh.vertex_areas == 0).sum()) == 1113
    assert len(trimesh.load(path, process=False).vertices) == 34834
    repaired, report = mesh.repair()
    assert repaired.n_vertices == 34834 and "1113" in str(report)


def test_load_real_mesh_statistics():
    teddy = TriMesh.load(shared_mesh_path("teddy.off"))
    assert (teddy.n_vertices, teddy.n_faces) == (14905, 29806)
    assert teddy.is_closed and teddy.euler_characteristic == 2
    camel = TriMesh.load(shared_mesh_path("camelhead.off"), validate=False)
    assert not camel.is_closed and len(camel.boundary_loops) == 1 and len(camel.boundary_loops[0]) == 56


def test_load_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="mesh file not found"):
        TriMesh.load(tmp_path / "missing.obj")
    (tmp_path / "mesh.xyz").write_text("1 2 3\n")
    with pytest.raises(MeshError, match="unsupported mesh format '.xyz'"):
        TriMesh.load(tmp_path / "mesh.xyz")
    (tmp_path / "empty.obj").write_text("v 0 0 0\n")
    with pytest.raises(MeshError, match="no triangles"):
        TriMesh.load(tmp_path / "empty.obj")
    (tmp_path / "bad.off").write_text("COFF\n3 1 0\n")
    with pytest.raises(MeshError, match="not an OFF file|shorter"):
        TriMesh.load(tmp_path / "bad.off")


def test_obj_polygons_are_fanned_and_negative_indices_resolved(tmp_path):
    path = tmp_path / "quad.obj"
    path.write_text("v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\nf -4 -2 -1\n")
    mesh = TriMesh.load(path, validate=False)
    assert mesh.faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 2, 3]]


def test_with_vertices_checks_shape():
    mesh = meshes.icosphere(1)
    moved = mesh.with_vertices(2 * mesh.vertices)
    torch.testing.assert_close(moved.total_area, 4 * mesh.total_area)
    with pytest.raises(MeshError, match="vertices must have shape"):
        mesh.with_vertices(mesh.vertices[:-1])


def test_local_edge_lengths_average_the_edges_at_each_vertex():
    mesh = meshes.torus(major_sections=12, minor_sections=8)
    edges, lengths = mesh.edges.reshape(-1), mesh.edge_lengths.repeat_interleave(2)
    total = torch.zeros(mesh.n_vertices, dtype=torch.float64).index_add(0, edges, lengths)
    torch.testing.assert_close(mesh.local_edge_lengths, total / torch.bincount(edges), rtol=1e-14, atol=0)


@pytest.mark.parametrize("make", [lambda: bumpy_sphere(), lambda: meshes.grid(5, 4)], ids=["closed", "open"])
def test_local_edge_lengths_average_each_faces_edges(make):
    mesh = make()
    total = torch.zeros(mesh.n_vertices, dtype=torch.float64)
    count = torch.zeros(mesh.n_vertices, dtype=torch.float64)
    for face in mesh.faces.tolist():
        for a in range(3):
            i, j = face[a], face[(a + 1) % 3]
            length = float(torch.linalg.vector_norm(mesh.vertices[i] - mesh.vertices[j]))
            for end in (i, j):
                total[end] += length
                count[end] += 1
    torch.testing.assert_close(mesh.local_edge_lengths, total / count, rtol=1e-13, atol=0)
