"""check_mesh errors and warnings, repair_mesh and mesh_report, on hand-made and real meshes.

Real-mesh expectations come from shared/meshes/SOURCES.md (measured independently).
"""

import re
import warnings

import pytest
import torch

from test_topology import load_raw_mesh
from torchflow.validation import MeshError, MeshWarning, check_mesh, mesh_report, repair_mesh

TETRA_VERTICES = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=torch.float64)
TETRA_FACES = torch.tensor([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
SQUARE_VERTICES = torch.tensor([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=torch.float64)
SQUARE_FACES = torch.tensor([[0, 1, 2], [0, 2, 3]])


def check_silently(vertices, faces, **options):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_mesh(vertices, faces, **options)


def warnings_of(vertices, faces):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_mesh(vertices, faces)
    return [str(warning.message) for warning in caught if issubclass(warning.category, MeshWarning)]


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_clean_meshes_pass_silently(dtype):
    check_silently(TETRA_VERTICES.to(dtype), TETRA_FACES)
    check_silently(SQUARE_VERTICES.to(dtype), SQUARE_FACES.int())


def test_unreferenced_vertices_are_accepted_silently():
    check_silently(torch.cat([TETRA_VERTICES, torch.ones(2, 3, dtype=torch.float64)]), TETRA_FACES)


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (torch.zeros(4, 2), TETRA_FACES, r"vertices must have shape \(V, 3\), got \(4, 2\)"),
        (TETRA_VERTICES, torch.zeros(2, 4, dtype=torch.long), r"faces must have shape \(F, 3\).*got \(2, 4\)"),
        (TETRA_VERTICES.long(), TETRA_FACES, "vertices must be float32 or float64, got torch.int64"),
        (TETRA_VERTICES.half(), TETRA_FACES, "vertices must be float32 or float64, got torch.float16"),
        (TETRA_VERTICES, TETRA_FACES.double(), "faces must be an integer tensor, got torch.float64"),
        (TETRA_VERTICES, TETRA_FACES[:0], "empty mesh: 4 vertices, 0 faces"),
    ],
)
def test_malformed_input_is_rejected(vertices, faces, message):
    with pytest.raises(MeshError, match=message):
        check_mesh(vertices, faces)


def test_non_finite_positions():
    vertices = TETRA_VERTICES.clone()
    vertices[2, 1] = float("nan")
    vertices[3, 0] = float("inf")
    with pytest.raises(MeshError, match=r"2 vertices with non-finite positions \(NaN or inf\): first 2, 3"):
        check_mesh(vertices, TETRA_FACES)


def test_finite_positions_whose_sum_overflows_are_not_reported_as_non_finite():
    """The one-sum shortcut of the finiteness check only sends such meshes to the per-vertex check."""
    from torchflow.validation import _non_finite_vertices

    vertices = TETRA_VERTICES * 1e308
    assert not torch.isfinite(vertices.sum())
    assert len(_non_finite_vertices(vertices)) == 0
    vertices[1, 2] = float("-inf")
    assert _non_finite_vertices(vertices).tolist() == [1]


def test_indices_out_of_range():
    faces = torch.tensor([[0, 2, 1], [0, 1, 7], [-1, 3, 2], [1, 2, 3]])
    expected = re.escape("faces reference vertex indices out of range [0, 4): 2 faces, first: face 1 (index 7), face 2 (index -1)")
    with pytest.raises(MeshError, match=expected):
        check_mesh(TETRA_VERTICES, faces)


def test_repeated_index():
    faces = torch.tensor([[0, 1, 2], [0, 2, 2]])
    with pytest.raises(MeshError, match=r"1 face repeating a vertex index: first 1 \(0, 2, 2\) — call TriMesh.repair"):
        check_mesh(SQUARE_VERTICES, faces)


def test_zero_area_face_relative_to_mesh_scale():
    # A collinear face on a mesh of size 1e3: its area 0 is below 1e-12 * bbox_diag^2, while the
    # small (area 5e-5) but healthy triangle is not.
    vertices = torch.tensor(
        [[0.0, 0, 0], [1e3, 0, 0], [0, 1e3, 0], [2e3, 0, 0], [0, 0, 5], [1e-2, 0, 5], [0, 1e-2, 5]], dtype=torch.float64
    )
    faces = torch.tensor([[0, 1, 2], [1, 0, 3], [4, 5, 6]])
    pattern = r"1 zero-area face \(area <= 1e-12 \* bbox_diag\^2 = [0-9.e+-]+\): first 1 — call TriMesh\.repair\(drop_degenerate=True\)"
    with pytest.raises(MeshError, match=pattern):
        check_mesh(vertices, faces)
    check_silently(vertices, faces[[0, 2]])


def test_zero_area_is_found_in_float32():
    vertices = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0.3, 0.7, 0]], dtype=torch.float32)
    with pytest.raises(MeshError, match="1 zero-area face"):
        check_mesh(vertices, torch.tensor([[0, 1, 2], [2, 1, 3]]))


def test_nonmanifold_edge():
    vertices = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4]])
    with pytest.raises(MeshError, match=r"1 non-manifold edge \(used by more than 2 faces\): first edge \(0, 1\) with faces 0, 1, 2"):
        check_mesh(vertices, faces)


def test_inconsistent_orientation():
    with pytest.raises(MeshError, match=r"1 inconsistently oriented edge .*: first edge \(0, 2\) between faces 0, 1"):
        check_mesh(SQUARE_VERTICES, torch.tensor([[0, 1, 2], [0, 3, 2]]))


def test_errors_of_one_stage_are_reported_together():
    vertices = SQUARE_VERTICES.clone()
    vertices[3, 2] = float("nan")
    with pytest.raises(MeshError, match="1 vertex with non-finite.*; faces reference vertex indices out of range"):
        check_mesh(vertices, torch.tensor([[0, 1, 2], [0, 2, 9]]))


def test_pinch_vertex_warns_and_fails_when_strict():
    vertices = torch.cat([TETRA_VERTICES, TETRA_VERTICES[1:] + TETRA_VERTICES[3]])
    faces = torch.cat([TETRA_FACES, TETRA_FACES + 3])
    with pytest.warns(MeshWarning, match=r"1 non-manifold \(pinch\) vertex whose faces form separate fans: first 3 \(2 fans\)"):
        check_mesh(vertices, faces)
    with pytest.raises(MeshError, match="pinch"):
        check_mesh(vertices, faces, strict=True)


FOLD_VERTICES = torch.tensor([[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, 0.9, 0.1]], dtype=torch.float64)
FOLD_FACES = torch.tensor([[0, 1, 2], [1, 0, 3]])


def test_fold_over_warns_and_fails_when_strict():
    with pytest.warns(MeshWarning, match=r"1 fold-over \(neighbouring faces with normal cosine < -0.9\): first faces 0 & 1 \(cos -0.99"):
        check_mesh(FOLD_VERTICES, FOLD_FACES)
    with pytest.raises(MeshError, match="fold-over"):
        check_mesh(FOLD_VERTICES, FOLD_FACES, strict=True)
    check_silently(FOLD_VERTICES, FOLD_FACES, fold_cos=-0.999)
    unfolded = FOLD_VERTICES.clone()
    unfolded[3, 1] = -0.9
    check_silently(unfolded, FOLD_FACES)


def test_repair_drops_degenerate_and_unreferenced_keeping_order():
    vertices = torch.cat([SQUARE_VERTICES, torch.tensor([[5.0, 5, 5], [2, 0, 0]], dtype=torch.float64)])
    faces = torch.tensor([[0, 1, 2], [1, 1, 2], [1, 0, 5], [0, 2, 3]])
    new_vertices, new_faces, report = repair_mesh(vertices, faces)
    assert new_faces.tolist() == [[0, 1, 2], [0, 2, 3]]
    assert torch.equal(new_vertices, SQUARE_VERTICES)
    assert report.removed_faces.tolist() == [1, 2]
    assert (report.n_repeated_index_faces, report.n_zero_area_faces) == (1, 1)
    assert report.removed_vertices.tolist() == [4, 5]
    assert report.vertex_map.tolist() == [0, 1, 2, 3, -1, -1]
    assert report.face_map.tolist() == [0, -1, -1, 1]
    text = str(report)
    assert "6 -> 4 vertices, 4 -> 2 faces" in text
    assert "dropped 2 degenerate faces (1 repeating an index, 1 of zero area): 1, 2" in text
    check_silently(new_vertices, new_faces)


def test_repair_can_keep_unreferenced_and_degenerate():
    vertices = torch.cat([SQUARE_VERTICES, torch.ones(1, 3, dtype=torch.float64)])
    faces = torch.tensor([[0, 1, 2], [2, 2, 3], [0, 2, 3]])
    new_vertices, new_faces, report = repair_mesh(vertices, faces, drop_degenerate=False, remove_unreferenced=False)
    assert torch.equal(new_vertices, vertices) and torch.equal(new_faces, faces)
    assert not report.changed
    assert "nothing to change" in str(report)


def test_repair_merges_identical_positions():
    # The square's second triangle uses copies of vertices 0 and 2.
    vertices = torch.cat([SQUARE_VERTICES, SQUARE_VERTICES[[0, 2]]])
    faces = torch.tensor([[0, 1, 2], [4, 5, 3]])
    new_vertices, new_faces, report = repair_mesh(vertices, faces, merge_duplicates=True)
    assert new_faces.tolist() == SQUARE_FACES.tolist()
    assert report.merged_vertices.tolist() == [4, 5]
    assert report.vertex_map.tolist() == [0, 1, 2, 3, 0, 2]
    assert "merged 2 vertices" in str(report)


def test_repair_rejects_out_of_range():
    with pytest.raises(MeshError, match="out of range"):
        repair_mesh(SQUARE_VERTICES, torch.tensor([[0, 1, 4]]))


def test_report_of_tetrahedron():
    report = mesh_report(TETRA_VERTICES, TETRA_FACES)
    assert (report.n_vertices, report.n_faces, report.n_edges) == (4, 4, 6)
    assert (report.euler_characteristic, report.genus, report.n_components, report.n_boundary_loops) == (2, 0, 1, 0)
    assert report.min_angle_deg == pytest.approx(45.0)
    assert report.max_edge_length == pytest.approx(2**0.5)
    text = str(report)
    assert "closed (no boundary)" in text and "genus 0" in text and "defects: none" in text


def test_report_counts_problems_instead_of_raising():
    vertices = torch.cat([FOLD_VERTICES, torch.zeros(1, 3, dtype=torch.float64)])
    faces = torch.tensor([[0, 1, 2], [1, 0, 3], [2, 2, 3]])
    report = mesh_report(vertices, faces)
    assert report.n_fold_overs == 1
    assert report.n_repeated_index_faces == 1
    assert report.n_unreferenced_vertices == 1
    assert report.genus is None
    assert "1 fold-over" in str(report) and "1 face repeating a vertex index" in str(report)


# ---------------------------------------------------------------- real meshes (SOURCES.md)


def test_teddy_report_matches_sources():
    vertices, faces = load_raw_mesh("teddy.off")
    check_silently(vertices, faces)
    report = mesh_report(vertices, faces)
    assert (report.n_vertices, report.n_faces, report.euler_characteristic, report.genus) == (14905, 29806, 2, 0)
    assert (report.n_boundary_loops, report.n_components, report.n_degenerate_faces) == (0, 1, 0)
    assert report.min_angle_deg == pytest.approx(28.48, abs=0.01)
    assert report.bbox_diag == pytest.approx(1.26, abs=0.01)


def test_bunny_scan_repair_removes_exactly_the_unreferenced_vertices():
    vertices, faces = load_raw_mesh("bunny_scan.obj")
    check_silently(vertices, faces)
    assert mesh_report(vertices, faces).n_unreferenced_vertices == 1113
    new_vertices, new_faces, report = repair_mesh(vertices, faces)
    unreferenced = torch.ones(len(vertices), dtype=torch.bool)
    unreferenced[faces.flatten()] = False
    assert torch.equal(report.removed_vertices, unreferenced.nonzero().flatten())
    assert (len(new_vertices), len(new_faces)) == (34834, 69451)
    assert torch.equal(new_vertices[new_faces], vertices[faces])
    report_after = mesh_report(new_vertices, new_faces)
    assert (report_after.euler_characteristic, report_after.n_boundary_loops, report_after.genus) == (-3, 5, 0)


def test_teapot_warns_about_its_38_bow_tie_vertices():
    vertices, faces = load_raw_mesh("teapot.obj")
    caught = warnings_of(vertices, faces)
    assert len(caught) == 1 and caught[0].startswith("38 non-manifold (pinch) vertices")
    with pytest.raises(MeshError, match="38 non-manifold"):
        check_mesh(vertices, faces, strict=True)
    report = mesh_report(vertices, faces)
    assert (report.n_nonmanifold_edges, report.n_nonmanifold_vertices, report.n_inconsistent_edges) == (0, 38, 0)
    assert (report.n_components, report.n_boundary_loops, report.euler_characteristic, report.genus) == (4, 10, -34, None)


def test_teapot_merge_matches_trimesh_processing():
    # SOURCES.md: trimesh's position merge gives V = 3241, 3 components, 6 loops, 1 pinch vertex.
    vertices, faces = load_raw_mesh("teapot.obj")
    new_vertices, new_faces, _ = repair_mesh(vertices, faces, merge_duplicates=True)
    report = mesh_report(new_vertices, new_faces)
    assert (report.n_vertices, report.n_components, report.n_boundary_loops, report.n_nonmanifold_vertices) == (3241, 3, 6, 1)


def test_cow_warns_about_pinch_vertex_253():
    vertices, faces = load_raw_mesh("cow.obj")
    pinch, *others = warnings_of(vertices, faces)
    assert re.match(r"1 non-manifold \(pinch\) vertex .*: first 253 \(2 fans\) — ", pinch)
    # Its sharp creases also count as fold-overs at the default fold_cos.
    assert [re.match(r"7 fold-overs ", message) is not None for message in others] == [True]
    report = mesh_report(vertices, faces)
    assert (report.euler_characteristic, report.n_boundary_loops, report.genus) == (1, 0, None)


def test_frog_passes_but_report_shows_slivers():
    vertices, faces = load_raw_mesh("frog.obj")
    # Its sharp creases are fold-overs at the default fold_cos; it has no pinch vertex and no error.
    assert all(re.match(r"\d+ fold-overs? ", message) for message in warnings_of(vertices, faces))
    report = mesh_report(vertices, faces)
    assert report.min_angle_deg == pytest.approx(0.11, abs=0.005)
    assert report.min_edge_length == pytest.approx(4.38e-5, rel=0.01)
    assert (report.euler_characteristic, report.genus, report.n_degenerate_faces) == (2, 0, 0)


def test_rocker_arm_and_camelhead_genus():
    vertices, faces = load_raw_mesh("rocker_arm.obj")
    assert mesh_report(vertices, faces).genus == 1
    vertices, faces = load_raw_mesh("camelhead.off")
    report = mesh_report(vertices, faces)
    assert (report.euler_characteristic, report.n_boundary_loops, report.n_boundary_edges, report.genus) == (1, 1, 56, 0)


@pytest.mark.parametrize("chunk", [None, 7], ids=["one chunk", "chunks of 7 edges"])
def test_fold_overs_are_every_folded_neighbour_pair_once(monkeypatch, chunk):
    """The fold-over pairs of a crumpled sphere against pairs found edge by edge in plain Python."""
    from torchflow import meshes, topology, validation
    from torchflow.validation import _fold_overs

    if chunk:
        monkeypatch.setattr(validation, "_CHUNK", chunk)

    sphere = meshes.icosphere(2)
    generator = torch.Generator().manual_seed(4)
    vertices = sphere.vertices + 0.3 * torch.randn(sphere.vertices.shape, generator=generator, dtype=torch.float64)
    faces = sphere.faces
    cross = torch.linalg.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]], vertices[faces[:, 2]] - vertices[faces[:, 0]])
    normals = cross / torch.linalg.vector_norm(cross, dim=1, keepdim=True)
    faces_of_edge = {}
    for f, face in enumerate(faces.tolist()):
        for a in range(3):
            faces_of_edge.setdefault(frozenset((face[a], face[(a + 1) % 3])), []).append(f)
    expected = {
        (f, g): float(normals[f] @ normals[g]) for f, g in faces_of_edge.values() if float(normals[f] @ normals[g]) < -0.5
    }
    pairs, cosines = _fold_overs(normals, topology._two_face_halfedges(topology.edge_topology(faces)), -0.5)
    found = dict(zip(map(tuple, pairs.tolist()), cosines.tolist()))
    assert len(expected) > 3 and len(found) == len(pairs)
    assert found.keys() == expected.keys()
    assert all(abs(found[pair] - expected[pair]) < 1e-12 for pair in expected)


@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_mesh_scale_leaves_out_vertices_with_a_non_finite_coordinate(bad):
    # Repair and reports measure such meshes: the scale is the box of the finite vertices alone.
    from torchflow.validation import _face_vectors

    vertices = torch.tensor([[0.0, 0, 0], [2, 0, 0], [0, 1, 0], [9, 9, 9], [0, 0, 3]], dtype=torch.float64)
    faces = torch.tensor([[0, 1, 2], [1, 3, 2], [0, 2, 4]])
    vertices[3, 1] = bad
    *_, bbox_diag = _face_vectors(vertices, faces)
    assert bbox_diag == pytest.approx((2**2 + 1**2 + 3**2) ** 0.5, rel=1e-15)
    vertices[3] = 9.0
    *_, bbox_diag = _face_vectors(vertices, faces)
    assert bbox_diag == pytest.approx(3 * 9**0.5 * 3**0.5, rel=1e-15)
