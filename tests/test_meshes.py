import math

import numpy as np
import pytest
import torch
import trimesh
from scipy.spatial import cKDTree

from torchflow import meshes
from torchflow.validation import check_mesh


def min_corner_angle_degrees(mesh):
    corners = mesh.vertices[mesh.faces].double()
    to_next = corners.roll(-1, dims=1) - corners
    to_previous = corners.roll(1, dims=1) - corners
    cosine = (to_next * to_previous).sum(-1) / (to_next.norm(dim=-1) * to_previous.norm(dim=-1))
    return math.degrees(torch.acos(cosine.clamp(-1, 1)).min())


def signed_volume(mesh):
    corners = mesh.vertices[mesh.faces].double()
    return float(torch.linalg.det(corners).sum() / 6)


def assert_normals_point_away_from(mesh, centre):
    # Only valid for shapes star-shaped about `centre` (sphere, cylinder).
    outward = mesh.face_centroids - torch.as_tensor(centre, dtype=mesh.dtype)
    assert bool(((mesh.face_normals * outward).sum(1) > 0).all())


def assert_error_quarters(errors):
    """A second-order discretisation loses ~4x error per halving of the edge length."""
    ratios = [coarse / fine for coarse, fine in zip(errors, errors[1:])]
    assert all(3.5 < ratio < 4.5 for ratio in ratios), ratios


# ---------------------------------------------------------------- icosphere


@pytest.mark.parametrize("k", range(6))
def test_icosphere_counts(k):
    mesh = meshes.icosphere(k)
    assert mesh.vertices.shape == (10 * 4**k + 2, 3)
    assert mesh.faces.shape == (20 * 4**k, 3)


def test_icosphere_k7_has_the_thesis_finest_vertex_count():
    assert meshes.icosphere(7).n_vertices == 163842


def test_icosphere_vertices_lie_on_the_sphere():
    mesh = meshes.icosphere(4, radius=2.5)
    assert torch.allclose(mesh.vertices.norm(dim=1), torch.tensor(2.5, dtype=torch.float64), atol=1e-13)


def test_icosphere_is_a_closed_sphere_with_outward_normals():
    mesh = meshes.icosphere(3)
    assert mesh.is_closed
    assert mesh.euler_characteristic == 2
    assert mesh.n_components == 1
    assert_normals_point_away_from(mesh, (0.0, 0.0, 0.0))
    assert signed_volume(mesh) > 0


def test_icosphere_area_converges_to_four_pi_at_second_order():
    errors = [4 * math.pi - float(meshes.icosphere(k).total_area) for k in range(1, 6)]
    assert all(error > 0 for error in errors)  # inscribed polyhedra
    assert_error_quarters(errors)


def test_icosphere_keeps_coarse_vertices_first_and_in_order():
    levels = [meshes.icosphere(k) for k in range(5)]
    for coarse, fine in zip(levels, levels[1:]):
        assert torch.equal(fine.vertices[: coarse.n_vertices], coarse.vertices)


@pytest.mark.parametrize("k", [0, 2, 3])
def test_icosphere_matches_trimesh_vertex_set(k):
    ours = meshes.icosphere(k).vertices.numpy()
    reference = trimesh.creation.icosphere(subdivisions=k).vertices
    assert len(np.unique(reference.round(10), axis=0)) == len(ours)
    distances, _ = cKDTree(reference).query(ours)
    assert distances.max() < 1e-9


def test_icosphere_rejects_negative_subdivisions():
    with pytest.raises(ValueError):
        meshes.icosphere(-1)


# ---------------------------------------------------------------- cylinder


def test_capped_cylinder_is_closed_with_outward_normals():
    mesh = meshes.cylinder(0.5, 2.0, sections=32)
    assert mesh.is_closed
    assert mesh.euler_characteristic == 2
    assert mesh.n_components == 1
    assert_normals_point_away_from(mesh, (0.0, 0.0, 1.0))
    assert signed_volume(mesh) == pytest.approx(math.pi * 0.25 * 2.0, rel=0.02)


def test_open_cylinder_has_two_boundary_loops_at_the_ends():
    mesh = meshes.cylinder(0.5, 2.0, sections=24, stacks=7, capped=False, z0=-1.0)
    assert mesh.euler_characteristic == 0
    assert not mesh.is_closed
    loops = mesh.boundary_loops
    assert len(loops) == 2
    loop_heights = sorted(float(mesh.vertices[loop, 2].mean()) for loop in loops)
    assert loop_heights == pytest.approx([-1.0, 1.0])
    assert all(len(loop) == 24 for loop in loops)
    assert mesh.n_vertices == 24 * 8
    assert mesh.n_faces == 2 * 24 * 7
    assert_normals_point_away_from(mesh, (0.0, 0.0, 0.0))


def test_cylinder_side_vertices_lie_at_the_radius_and_span_the_height():
    mesh = meshes.cylinder(0.7, 3.0, sections=40, z0=1.0)
    z = mesh.vertices[:, 2]
    assert float(z.min()) == pytest.approx(1.0)
    assert float(z.max()) == pytest.approx(4.0)
    inside = (z > 1.0 + 1e-12) & (z < 4.0 - 1e-12)
    assert int(inside.sum()) > 0
    distance_to_axis = mesh.vertices[inside, :2].norm(dim=1)
    assert torch.allclose(distance_to_axis, torch.tensor(0.7, dtype=torch.float64), atol=1e-13)


def test_cylinder_area_converges_at_second_order():
    radius, height = 0.5, 2.0
    exact = 2 * math.pi * radius * height + 2 * math.pi * radius**2
    errors = [exact - float(meshes.cylinder(radius, height, sections=16 * 2**i).total_area) for i in range(5)]
    assert all(error > 0 for error in errors)
    assert_error_quarters(errors)


def test_cylinder_refinement_sequence_refines_uniformly_without_slivers():
    face_counts = []
    for i in range(6):
        mesh = meshes.cylinder(0.5, 2.0, sections=16 * 2**i)
        assert min_corner_angle_degrees(mesh) > 20
        face_counts.append(mesh.n_faces)
    growth = [fine / coarse for coarse, fine in zip(face_counts, face_counts[1:])]
    assert all(3.6 < ratio < 4.4 for ratio in growth), growth


@pytest.mark.parametrize("sections", [10, 25, 33, 100])
def test_cylinder_min_angle_for_odd_section_counts(sections):
    assert min_corner_angle_degrees(meshes.cylinder(sections=sections)) > 20


def test_cylinder_default_stacks_give_near_equilateral_sides():
    mesh = meshes.cylinder(0.5, 2.0, sections=64, capped=False)
    assert min_corner_angle_degrees(mesh) > 55


def test_cylinder_rejects_too_few_sections():
    with pytest.raises(ValueError):
        meshes.cylinder(sections=2)


# ---------------------------------------------------------------- torus


def test_torus_is_closed_genus_one():
    mesh = meshes.torus(1.0, 0.4, major_sections=48, minor_sections=24)
    assert mesh.n_vertices == 48 * 24
    assert mesh.n_faces == 2 * 48 * 24
    assert mesh.is_closed
    assert mesh.euler_characteristic == 0
    assert mesh.n_components == 1
    assert signed_volume(mesh) == pytest.approx(2 * math.pi**2 * 1.0 * 0.4**2, rel=0.02)


def test_torus_normals_point_out_of_the_tube():
    mesh = meshes.torus(1.0, 0.4, major_sections=30, minor_sections=13)
    centroids = mesh.face_centroids
    tube_centre = torch.nn.functional.pad(
        centroids[:, :2] / centroids[:, :2].norm(dim=1, keepdim=True), (0, 1)
    )
    assert bool(((mesh.face_normals * (centroids - tube_centre)).sum(1) > 0).all())


def test_torus_area_converges_at_second_order():
    exact = 4 * math.pi**2 * 1.0 * 0.4
    errors = [
        exact - float(meshes.torus(1.0, 0.4, major_sections=24 * 2**i, minor_sections=12 * 2**i).total_area)
        for i in range(4)
    ]
    assert all(error > 0 for error in errors)
    assert_error_quarters(errors)


@pytest.mark.parametrize("staggered", [True, False])
def test_torus_is_closed_and_outward_staggered_or_not(staggered):
    mesh = meshes.torus(1.0, 0.4, major_sections=20, minor_sections=9, staggered=staggered)
    assert mesh.is_closed and mesh.euler_characteristic == 0 and mesh.n_faces == 2 * 20 * 9
    assert signed_volume(mesh) > 0


def test_unstaggered_torus_has_its_circles_about_the_axis_as_edges():
    mesh = meshes.torus(1.0, 0.4, major_sections=20, minor_sections=9, staggered=False)
    ends = mesh.vertices[mesh.edges]
    same_circle = ((ends[:, 0, 2] - ends[:, 1, 2]).abs() < 1e-12) & (
        (ends[:, 0, :2].norm(dim=1) - ends[:, 1, :2].norm(dim=1)).abs() < 1e-12
    )
    # Each of the 9 circles has 20 edges.
    assert int(same_circle.sum()) == 9 * 20


def test_torus_rejects_a_self_intersecting_tube():
    with pytest.raises(ValueError):
        meshes.torus(0.5, 0.6)


# ---------------------------------------------------------------- grid


def test_grid_is_a_flat_disk_facing_up():
    mesh = meshes.grid(5, 3, size=(2.0, 1.5))
    assert mesh.n_vertices == 6 * 4
    assert mesh.n_faces == 2 * 5 * 3
    assert mesh.euler_characteristic == 1
    loops = mesh.boundary_loops
    assert len(loops) == 1 and len(loops[0]) == 2 * (5 + 3)
    assert torch.equal(mesh.face_normals, torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64).expand(15 * 2, 3))
    assert float(mesh.total_area) == pytest.approx(3.0)
    assert mesh.vertices[:, 0].min() == -1.0 and mesh.vertices[:, 1].max() == 0.75


def test_grid_vertex_index_layout():
    mesh = meshes.grid(4, 2, size=(4.0, 2.0))
    i, j = 3, 1
    assert mesh.vertices[j * 5 + i].tolist() == [1.0, 0.0, 0.0]


# ---------------------------------------------------------------- dtype and device

GENERATORS = {
    "icosphere": lambda **kw: meshes.icosphere(2, **kw),
    "cylinder": lambda **kw: meshes.cylinder(sections=12, **kw),
    "open_cylinder": lambda **kw: meshes.cylinder(sections=12, capped=False, **kw),
    "torus": lambda **kw: meshes.torus(major_sections=12, minor_sections=6, **kw),
    "grid": lambda **kw: meshes.grid(3, 2, **kw),
    "icosphere_k5": lambda **kw: meshes.icosphere(5, **kw),
    "odd_torus": lambda **kw: meshes.torus(major_sections=7, minor_sections=5, **kw),
}


@pytest.mark.parametrize("name", GENERATORS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_dtype_and_device_are_respected(name, dtype):
    mesh = GENERATORS[name](dtype=dtype, device="cpu")
    assert mesh.vertices.dtype == dtype
    assert mesh.faces.dtype == torch.long
    assert mesh.vertices.device.type == "cpu"


@pytest.mark.parametrize("name", GENERATORS)
def test_generated_meshes_pass_strict_validation(name):
    mesh = GENERATORS[name]()
    check_mesh(mesh.vertices, mesh.faces, strict=True)


@pytest.mark.parametrize("i", range(6))
def test_cylinder_refinement_sequence_passes_strict_validation(i):
    mesh = meshes.cylinder(0.5, 2.0, sections=16 * 2**i)
    check_mesh(mesh.vertices, mesh.faces, strict=True)


@pytest.mark.parametrize("name", GENERATORS)
def test_float32_is_the_float64_mesh_rounded(name):
    single = GENERATORS[name](dtype=torch.float32)
    double = GENERATORS[name](dtype=torch.float64)
    assert torch.equal(single.vertices, double.vertices.float())
    assert torch.equal(single.faces, double.faces)


def test_default_dtype_is_float64():
    assert meshes.torus().vertices.dtype == torch.float64
