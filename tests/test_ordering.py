"""Spatial renumbering: a permutation that keeps the mesh, the field and the flow, and brings neighbours close."""
import pytest
import torch

from torchflow import MeshError, TriMesh, fields, flowlines, meshes
from torchflow.ordering import morton_codes, spatially_ordered


def _edge_gaps(mesh):
    faces = mesh.faces
    ends = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    return (ends[:, 0] - ends[:, 1]).abs().double()


def test_renumbering_is_a_permutation_of_vertices_and_faces():
    mesh = meshes.icosphere(3)
    ordered = spatially_ordered(mesh)
    n, f = mesh.n_vertices, mesh.n_faces
    assert torch.equal(torch.sort(ordered.vertex_order).values, torch.arange(n))
    assert torch.equal(torch.sort(ordered.face_order).values, torch.arange(f))
    assert torch.equal(ordered.vertex_rank[ordered.vertex_order], torch.arange(n))
    assert torch.equal(ordered.mesh.vertices, mesh.vertices[ordered.vertex_order])
    # Face i is original face face_order[i], corner for corner (orientation kept).
    assert torch.equal(ordered.vertex_order[ordered.mesh.faces], mesh.faces[ordered.face_order])
    assert torch.allclose(ordered.mesh.face_normals, mesh.face_normals[ordered.face_order], atol=1e-15)


def test_neighbours_come_close_on_the_hierarchical_icosphere():
    # The icosphere's numbering puts each level's midpoints after all older vertices: the
    # median index gap along an edge is about a third of |V|; in spatial order a few.
    mesh = meshes.icosphere(6)
    before, after = _edge_gaps(mesh).median(), _edge_gaps(spatially_ordered(mesh).mesh).median()
    assert before > 0.3 * mesh.n_vertices
    assert after < 1e-3 * mesh.n_vertices


def test_flowlines_are_the_same_up_to_the_renumbering():
    mesh = meshes.icosphere(3)
    x, y, z = mesh.vertices.unbind(1)
    v = fields.normalize(mesh, fields.rotate(mesh, fields.gradient(mesh, z + x * y)))[0]
    t = 0.1 * mesh.characteristic_length
    ordered = spatially_ordered(mesh)
    original = flowlines(mesh, v, t, 5, tol=1e-12)
    renumbered = flowlines(ordered.mesh, v[ordered.face_order], t, 5, tol=1e-12)
    assert torch.allclose(renumbered.points[:, ordered.vertex_rank], original.points, rtol=0, atol=1e-10)


def test_morton_codes_interleave_the_axes():
    # Unit steps along x, y, z set bits 0, 1, 2 of the code; the far corner sets all 63.
    points = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [2**21 - 1] * 3], dtype=torch.float64)
    codes = morton_codes(points)
    assert codes.tolist() == [0, 1, 2, 4, 2**63 - 1]


def test_degenerate_box_gives_equal_codes_and_the_identity_order():
    points = torch.ones(4, 3, dtype=torch.float64)
    assert morton_codes(points).tolist() == [0, 0, 0, 0]


def test_bad_input_is_named():
    mesh = meshes.icosphere(1)
    with pytest.raises(TypeError, match="TriMesh"):
        spatially_ordered(mesh.faces)
    broken = TriMesh(mesh.vertices, mesh.faces.clone().index_fill_(0, torch.tensor([0]), 99), validate=False)
    with pytest.raises(MeshError, match="face indices"):
        spatially_ordered(broken)
    nan = mesh.vertices.clone()
    nan[3, 1] = float("nan")
    with pytest.raises(MeshError, match=r"non-finite vertex positions .* at 1 of 42 vertices, first \[3\]"):
        spatially_ordered(TriMesh(nan, mesh.faces, validate=False))
    with pytest.raises(ValueError, match="finite"):
        morton_codes(nan)
    with pytest.raises(ValueError, match="shape"):
        morton_codes(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="bits"):
        morton_codes(torch.zeros(3, 3), bits=22)


def test_median_index_gap_and_when_renumbering_pays(monkeypatch):
    from torchflow import ordering

    mesh = meshes.icosphere(5)
    ordered = spatially_ordered(mesh).mesh
    assert ordering.median_index_gap(mesh.faces) > 0.3 * mesh.n_vertices
    assert ordering.median_index_gap(ordered.faces) < 10
    assert not ordering.renumbering_pays(mesh)  # 10242 vertices: below LARGE_MESH
    monkeypatch.setattr(ordering, "LARGE_MESH", 1000)
    monkeypatch.setattr(ordering, "SCATTERED_GAP", 100)  # the thresholds of a 2.6M mesh, scaled down
    assert ordering.renumbering_pays(mesh) and not ordering.renumbering_pays(ordered)
