"""The fast setup paths (issue 12) against plain, independent formulations of the same quantities."""
import importlib
import warnings

import pytest
import torch

from helpers import bumpy_sphere, random_tangent_field
from torchflow.flow import FlowlineEscapeWarning, escaped_flowlines

# The module, not the function of the same name that torchflow exports.
flowlines_module = importlib.import_module("torchflow.flow")


def escaped_reference(mesh, v, points, times, factor):
    """The escape test written out over the whole (n, |V|, 3) array at once."""
    speed = torch.linalg.vector_norm(v, dim=1).max()
    excess = (points.double() - mesh.vertices).abs() - (times.abs() * speed).view(-1, 1, 1)
    return ~(excess.amax(dim=(0, 2)) <= factor * mesh.local_edge_lengths)


@pytest.mark.parametrize("block", [7, 2**17])
@pytest.mark.parametrize("sample_dtype", [torch.float64, torch.float32])
def test_escape_check_in_blocks_matches_the_whole_array_test(monkeypatch, block, sample_dtype):
    mesh = bumpy_sphere(2)
    v = random_tangent_field(mesh)
    times = torch.linspace(-0.05, 0.1, 5, dtype=torch.float64)
    generator = torch.Generator().manual_seed(1)
    noise = torch.randn(5, mesh.n_vertices, 3, generator=generator, dtype=torch.float64)
    points = mesh.vertices + 0.6 * mesh.mean_edge_length * noise
    points[4, 11, 2] = float("nan")
    points[0, 40, 0] = float("inf")
    points = points.to(sample_dtype)
    monkeypatch.setattr(flowlines_module, "_ESCAPE_BLOCK_ELEMENTS", block)
    expected = escaped_reference(mesh, v, points, times, 1.5)
    assert 0 < int(expected.sum()) < mesh.n_vertices  # some escape, some do not
    with pytest.warns(FlowlineEscapeWarning, match=f"{int(expected.sum())} of {mesh.n_vertices} flowlines"):
        escaped = escaped_flowlines(mesh, v, points, times, factor=1.5)
    assert torch.equal(escaped, expected) and bool(escaped[11]) and bool(escaped[40])


def test_escape_check_is_silent_when_nothing_escapes():
    mesh = bumpy_sphere(2)
    v = random_tangent_field(mesh)
    times = torch.linspace(0, 0.1, 3, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        escaped = escaped_flowlines(mesh, v, mesh.vertices.expand(3, -1, -1), times)
    assert not bool(escaped.any())


# ---------------------------------------------------------------------------- validation hands its geometry over
def test_a_validated_mesh_keeps_the_geometry_its_validation_computed():
    from torchflow import TriMesh

    bumpy = bumpy_sphere(2)
    validated = TriMesh(bumpy.vertices, bumpy.faces)
    assert {"_face_cross", "face_areas", "face_normals", "hat_gradients"} <= set(validated.cache.names())
    # An independent computation: corners by advanced indexing, the cross product written out.
    corners = bumpy.vertices[bumpy.faces]
    a, b = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    cross = torch.stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1], a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                         a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]], dim=1)
    double_area = cross.norm(dim=1)
    torch.testing.assert_close(validated.face_areas, double_area / 2, rtol=1e-14, atol=0)
    torch.testing.assert_close(validated.face_normals, cross / double_area[:, None], rtol=1e-14, atol=1e-15)
    unvalidated = TriMesh(bumpy.vertices, bumpy.faces, validate=False)
    for name in ("_face_cross", "face_areas", "face_normals", "hat_gradients"):
        assert torch.equal(getattr(validated, name), getattr(unvalidated, name)), name


@pytest.mark.parametrize("case", ["float32", "requires_grad"])
def test_geometry_is_not_handed_over_where_it_would_differ_from_the_meshs_own(case):
    from torchflow import TriMesh

    bumpy = bumpy_sphere(2)
    vertices = bumpy.vertices.float() if case == "float32" else bumpy.vertices.clone().requires_grad_()
    mesh = TriMesh(vertices, bumpy.faces)
    assert "_face_cross" not in mesh.cache and "hat_gradients" not in mesh.cache
    assert mesh.face_normals.dtype == vertices.dtype
    if case == "requires_grad":
        mesh.face_areas.sum().backward()
        assert vertices.grad is not None and bool(vertices.grad.abs().sum() > 0)


def test_fold_overs_are_found_at_any_scale():
    from torchflow.validation import MeshWarning, check_mesh

    vertices = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 0.9, 0.1]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [1, 0, 3]])
    for scale in (1.0, 1e-7, 1e7):
        with pytest.warns(MeshWarning, match=r"1 fold-over .* first faces 0 & 1 \(cos -0.99"):
            check_mesh(vertices * scale, faces)


# ---------------------------------------------------------------------------- topology
def pinched_open_mesh():
    """Two icospheres glued at two vertices (pinches), seven faces of the second dropped (holes,
    so open fans), and the second's last vertex left unreferenced."""
    from torchflow import meshes

    sphere = meshes.icosphere(2)
    n = sphere.n_vertices
    second = sphere.faces + n - 1  # its vertex 0 is the first sphere's vertex n - 1
    second = torch.where(second == 2 * n - 2, torch.zeros_like(second), second)  # its last is vertex 0
    faces = torch.cat([sphere.faces, second[7:]])
    return faces, 2 * n - 1


def test_rotation_fan_count_matches_the_corner_graph_components():
    from torchflow import topology

    faces, n_vertices = pinched_open_mesh()
    topo = topology.edge_topology(faces)
    assert len(topology.nonmanifold_edges(faces, topology=topo)) == 0
    assert len(topology.inconsistent_edges(faces, topology=topo)) == 0
    fast = topology._rotation_fan_count(faces, n_vertices, topo)
    graph = topology._corner_graph_fan_count(faces, n_vertices, topo)  # scipy connected components
    assert torch.equal(fast, graph) and int(fast.max()) == 2 and int((fast == 0).sum()) >= 1


def test_inconsistent_edges_are_the_two_face_edges_traversed_one_way():
    from torchflow import topology

    faces, _ = pinched_open_mesh()
    flipped = faces.clone()
    flipped[[3, 50]] = flipped[[3, 50]].flip(1)
    topo = topology.edge_topology(flipped)
    forward = topo.halfedge_forward.reshape(-1).long()
    # Independent: count the forward half-edges of each edge with a Python loop over the half-edges.
    per_edge = [0] * topo.n_edges
    for halfedge, edge in enumerate(topo.face_edges.reshape(-1).tolist()):
        per_edge[edge] += int(forward[halfedge])
    expected = [e for e in range(topo.n_edges) if int(topo.edge_face_count[e]) == 2 and per_edge[e] != 1]
    assert topology.inconsistent_edges(flipped, topology=topo).tolist() == expected and len(expected) == 6


# ---------------------------------------------------------------------------- geometry
def test_hat_gradients_are_the_rotated_opposite_edges_over_twice_the_area():
    from torchflow.operators.gradient import hat_gradients, rotated_edges

    mesh = bumpy_sphere(2)
    gradients = hat_gradients(mesh.vertices, mesh.faces)
    expected = rotated_edges(mesh.vertices, mesh.faces) / (2 * mesh.face_areas).view(-1, 1, 1)
    torch.testing.assert_close(gradients, expected, rtol=0, atol=1e-13 * float(expected.abs().max()))
    assert torch.equal(gradients[:, 0], -(gradients[:, 1] + gradients[:, 2]))  # the hat functions sum to 1
    # and the mesh's copy, from the cross product validation computed, is the same
    torch.testing.assert_close(mesh.hat_gradients, gradients, rtol=0, atol=0)


def test_row_dot_products_by_columns_are_the_plain_ones():
    from torchflow._gather import dot_rows

    generator = torch.Generator().manual_seed(3)
    a, b = torch.randn(2, 1000, 3, generator=generator, dtype=torch.float64).requires_grad_().unbind(0)
    torch.testing.assert_close(dot_rows(a, b), (a * b).sum(1), rtol=1e-15, atol=1e-15)
    (grad_a,) = torch.autograd.grad(dot_rows(a, b).sum(), a)
    assert torch.equal(grad_a, b.detach())


# ---------------------------------------------------------------------------- mesh files
def shared_meshes():
    from helpers import SHARED_MESHES

    found = sorted(SHARED_MESHES.glob("*.obj")) + sorted(SHARED_MESHES.glob("*.off"))
    if not found:
        pytest.skip("the shared meshes are not next to this checkout")
    return found


def test_plain_files_are_read_vectorised_exactly_as_line_by_line_and_as_trimesh_reads_them():
    import numpy as np
    import trimesh

    import torchflow.mesh as mesh_module

    for path in shared_meshes():
        plain = (mesh_module._read_obj_plain if path.suffix == ".obj" else mesh_module._read_off_plain)(path)
        lines = (mesh_module._read_obj_lines if path.suffix == ".obj" else mesh_module._read_off_lines)(path)
        assert plain is not None, path.name  # the shared meshes are all in the plain layout
        assert np.array_equal(plain[0], lines[0]) and np.array_equal(plain[1], lines[1]), path.name
        other = trimesh.load(str(path), process=False, force="mesh")
        if len(other.vertices) == len(plain[0]):  # trimesh drops unreferenced vertices (bunny_scan)
            np.testing.assert_allclose(plain[0], np.asarray(other.vertices), rtol=0, atol=1e-12)
            assert np.array_equal(plain[1], np.asarray(other.faces)), path.name


@pytest.mark.parametrize(
    "name, content",
    [
        ("quad.obj", "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nf 1 2 3 4\n"),
        ("relative.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf -3 -2 -1\n"),
        ("textured.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1 2/1 3/1\n"),
        ("indented.obj", "v 0 0 0\n  v 1 0 0\nv 0 1 0\nf 1 2 3\n"),
        ("comment.off", "OFF\n# a comment\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
        ("blank.off", "OFF\n\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
        ("colour.off", "COFF\n3 1 0\n0 0 0 1 1 1\n1 0 0 1 1 1\n0 1 0 1 1 1\n3 0 1 2\n"),
        ("quad.off", "OFF\n4 1 0\n0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"),
        ("oneline.off", "OFF 3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n"),
        ("crlf.off", "OFF\r\n3 1 0\r\n0 0 0\r\n1 0 0\r\n0 1 0\r\n3 0 1 2\r\n"),
    ],
)
def test_every_file_reads_as_line_by_line_whichever_reader_takes_it(tmp_path, name, content):
    import numpy as np

    import torchflow.mesh as mesh_module

    path = tmp_path / name
    path.write_bytes(content.encode())
    read = mesh_module._read_obj if path.suffix == ".obj" else mesh_module._read_off
    lines = mesh_module._read_obj_lines if path.suffix == ".obj" else mesh_module._read_off_lines
    (vertices, faces), (expected_vertices, expected_faces) = read(path), lines(path)
    assert np.array_equal(vertices, expected_vertices) and np.array_equal(faces, expected_faces)
    assert faces.dtype == np.int64 and vertices.dtype == np.float64


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("layout", ["csr", "dense"])
def test_products_in_place_are_bitwise_torch_mm_whatever_out_held(dtype, layout):
    from torchflow import covariant_derivative
    from torchflow.sparse import mm_into

    bumpy = bumpy_sphere(2)
    D = covariant_derivative(bumpy, random_tangent_field(bumpy)).to(dtype)
    matrix = D if layout == "csr" else D.to_dense()
    X = torch.randn(bumpy.n_vertices, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64).to(dtype)
    out = torch.full_like(X, float("nan"))
    assert mm_into(matrix, X, out) is out
    assert torch.equal(out, torch.mm(matrix, X))
