"""The face-walking tracer: exact answers on flat and cylindrical meshes, degenerate cases, input errors."""
import math

import numpy as np
import pytest
import torch
import trimesh

from helpers import bumpy_sphere, random_tangent_field
from torchflow import TriMesh, fields, meshes, operators
from torchflow import StopReason, Tracer, trace

SECTIONS = 32
RADIUS = 0.5


def constant_field(mesh, vector):
    return torch.tensor(vector, dtype=mesh.dtype).expand(mesh.n_faces, 3).contiguous()


def height_gradient(mesh):
    return (operators.grad(mesh) @ mesh.vertices[:, 2]).view(-1, 3)


def rotated(mesh, field):
    return (operators.rotation(mesh) @ field.reshape(-1)).view(-1, 3)


def point_seed(mesh, point):
    """(face ids, barycentric) of a point of the flat grid (z = 0), inside or on a face."""
    corners = mesh.vertices[mesh.faces][:, :, :2]
    origin, first, second = corners.unbind(1)
    frame = torch.stack([first - origin, second - origin], dim=2)
    local = torch.linalg.solve(frame, torch.as_tensor(point, dtype=mesh.dtype)[:2] - origin)
    bary = torch.cat([1 - local.sum(1, keepdim=True), local], dim=1)
    inside = (bary >= -1e-12).all(1)
    face = int(inside.nonzero()[0])
    return torch.tensor([face]), bary[face : face + 1].clamp_min(0)


def cylinder_side_edge_seed(mesh, height_fraction=0.4, near_height=0.7):
    """A seed on a slanted side edge of the cylinder (one barycentric coordinate 0), near z = near_height."""
    corners = mesh.vertices[mesh.faces]
    on_side = (torch.linalg.vector_norm(corners[:, :, :2], dim=2) - RADIUS).abs().amax(1) < 1e-12
    lowest = corners[:, :, 2].amin(1)
    rings = lowest[on_side].unique()
    band_bottom = rings[rings <= near_height].max()
    face = int((on_side & (lowest == band_bottom)).nonzero()[0])
    z = corners[face, :, 2]
    low, high = int(z.argmin()), int(z.argmax())
    bary = torch.zeros(1, 3, dtype=mesh.dtype)
    bary[0, low], bary[0, high] = 1 - height_fraction, height_fraction
    return torch.tensor([face]), bary


# ------------------------------------------------------------------ flat grid, constant field
@pytest.fixture
def grid():
    return meshes.grid(8, 8, size=(1.0, 1.0))


def test_constant_field_gives_straight_line_of_requested_length(grid):
    velocity = torch.tensor([0.7, 0.25, 0.0], dtype=torch.float64)
    start = torch.tensor([-0.31, -0.17, 0.0], dtype=torch.float64)
    result = trace(grid, constant_field(grid, velocity.tolist()), point_seed(grid, start), max_length=0.6)
    direction = velocity / velocity.norm()
    path = result.polylines()[0]
    assert result.stop_reasons == [StopReason.LENGTH]
    assert path.shape[0] > 3  # crossed several faces
    along = (path - start) @ direction
    torch.testing.assert_close(path, start + along[:, None] * direction, rtol=0, atol=1e-14)
    torch.testing.assert_close(path[-1], start + 0.6 * direction, rtol=0, atol=1e-14)
    assert float(result.lengths[0]) == 0.6
    torch.testing.assert_close(result.times[0, : path.shape[0]], along / velocity.norm(), rtol=0, atol=1e-14)


def test_boundary_is_hit_at_the_right_point(grid):
    velocity = [0.7, 0.25, 0.0]
    result = trace(grid, constant_field(grid, velocity), point_seed(grid, [-0.31, -0.17, 0.0]))
    # The line leaves the square [-1/2, 1/2]^2 through x = 1/2 after travelling 0.81 in x.
    expected = torch.tensor([0.5, -0.17 + 0.81 * 0.25 / 0.7, 0.0], dtype=torch.float64)
    assert result.stop_reasons == ["boundary"]
    torch.testing.assert_close(result.polylines()[0][-1], expected, rtol=0, atol=1e-14)
    torch.testing.assert_close(result.lengths[0], torch.tensor(0.81 / 0.7 * math.hypot(0.7, 0.25), dtype=torch.float64))


def test_max_time_uses_the_field_norm_as_speed(grid):
    velocity = torch.tensor([-0.2, 0.5, 0.0], dtype=torch.float64)
    start = torch.tensor([0.13, -0.27, 0.0], dtype=torch.float64)
    result = trace(grid, constant_field(grid, velocity.tolist()), point_seed(grid, start), max_time=0.9)
    assert result.stop_reasons == ["time"]
    torch.testing.assert_close(result.polylines()[0][-1], start + 0.9 * velocity, rtol=0, atol=1e-14)
    assert float(result.end_times[0]) == 0.9


def test_backward_traces_minus_v(grid):
    v = constant_field(grid, [0.3, -0.4, 0.0])
    seed = point_seed(grid, [0.05, 0.11, 0.0])
    backward = trace(grid, v, seed, max_length=0.5, direction="backward")
    forward = trace(grid, -v, seed, max_length=0.5)
    torch.testing.assert_close(backward.points, forward.points, rtol=0, atol=0)
    assert backward.direction == "backward" and bool((backward.times[0].diff() >= 0).all())


# ------------------------------------------------------------------ vertices and edges
def test_vertex_seed_starts_into_the_face_whose_wedge_contains_the_field(grid):
    centre = 4 * 9 + 4  # vertex (4, 4) at the origin
    velocity = torch.tensor([0.9, -0.35, 0.0], dtype=torch.float64)
    result = trace(grid, constant_field(grid, velocity.tolist()), torch.tensor([centre]), max_length=0.4)
    path = result.polylines()[0]
    direction = velocity / velocity.norm()
    torch.testing.assert_close(path[0], grid.vertices[centre])
    torch.testing.assert_close(path, ((path @ direction)[:, None]) * direction, rtol=0, atol=1e-14)
    torch.testing.assert_close(path[-1], 0.4 * direction, rtol=0, atol=1e-14)
    # The start face lies in the quadrant the field points to (x > 0, y < 0).
    centroid = grid.face_centroids[result.faces[0, 0]]
    assert float(centroid[0]) > 0 and float(centroid[1]) < 0


@pytest.mark.parametrize("velocity", [[1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [1.0, 0.5, 0.0]])
def test_paths_through_vertices_and_along_edges_stay_straight(grid, velocity):
    # Along a grid line, along the cells' diagonals (edges), and through every second vertex.
    start = 0 * 9 + 0
    result = trace(grid, constant_field(grid, velocity), torch.tensor([start]))
    path = result.polylines()[0]
    direction = torch.tensor(velocity, dtype=torch.float64) / math.hypot(*velocity)
    offset = path - grid.vertices[start]
    torch.testing.assert_close(offset, (offset @ direction)[:, None] * direction, rtol=0, atol=1e-14)
    assert bool((offset @ direction).diff().gt(0).all())
    end = grid.vertices[start] + direction / max(abs(float(direction[0])), abs(float(direction[1])))
    torch.testing.assert_close(path[-1], end, rtol=0, atol=1e-14)
    assert result.stop_reasons == ["boundary"]


def test_edge_seed_crosses_into_the_face_the_field_points_into(grid):
    # Face 0 = (vertex 0, 1, 10) has its right side x = -3/8 on the edge 1 -> 10; the field points
    # out of face 0 across it.
    velocity = torch.tensor([1.0, 0.2, 0.0], dtype=torch.float64)
    seed = (torch.tensor([0]), torch.tensor([[0.0, 0.25, 0.75]], dtype=torch.float64))
    result = trace(grid, constant_field(grid, velocity.tolist()), seed, max_length=0.1)
    assert int(result.faces[0, 0]) != 0
    start = 0.25 * grid.vertices[1] + 0.75 * grid.vertices[10]
    torch.testing.assert_close(result.points[0, 0], start, rtol=0, atol=1e-15)
    torch.testing.assert_close(result.polylines()[0][-1], start + 0.1 * velocity / velocity.norm(), rtol=0, atol=1e-14)
    assert result.stop_reasons == ["length"]


def two_triangles():
    vertices = torch.tensor([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    return TriMesh(vertices, torch.tensor([[0, 1, 2], [0, 2, 3]]))


def test_fields_pushing_straight_onto_an_edge_from_both_sides_rest_there_as_a_sink():
    mesh = two_triangles()
    # Face 0 lies below the diagonal y = x, face 1 above it; both fields point at the diagonal,
    # with no component along it: the Filippov (sliding) velocity is 0, a resting point.
    v = torch.tensor([[-1.0, 1.0, 0.0], [1.0, -1.0, 0.0]], dtype=torch.float64)
    inside = trace(mesh, v, (torch.tensor([0]), torch.tensor([[0.2, 0.5, 0.3]], dtype=torch.float64)))
    # From (0.8, 0.3) along (-1, 1) to the diagonal.
    assert inside.stop_reasons == ["sink"]
    torch.testing.assert_close(
        inside.polylines()[0][-1], torch.tensor([0.55, 0.55, 0.0], dtype=torch.float64), rtol=0, atol=1e-15
    )
    on_edge = trace(mesh, v, (torch.tensor([1]), torch.tensor([[0.5, 0.5, 0.0]], dtype=torch.float64)))
    assert on_edge.stop_reasons == ["sink"] and int(on_edge.counts[0]) == 1


def test_field_converging_on_a_vertex_stops_there_as_a_sink(grid):
    centre = 4 * 9 + 4
    v = grid.vertices[centre] - grid.face_centroids
    around = (grid.faces == centre).any(1).nonzero().flatten()
    seeds = (around, torch.full((around.numel(), 3), 1 / 3, dtype=torch.float64))
    result = trace(grid, v, seeds)
    assert set(result.stop_reasons) == {StopReason.SINK}
    torch.testing.assert_close(result.points[:, -1], grid.vertices[centre].expand(around.numel(), 3), rtol=0, atol=1e-14)


def test_zero_field_is_a_sink_without_motion(grid):
    # Vertex 3 is on the boundary: with no field around it that is still a sink, not a boundary stop.
    result = trace(grid, torch.zeros(grid.n_faces, 3, dtype=torch.float64), torch.tensor([3, 40]), max_length=1.0)
    assert result.stop_reasons == ["sink", "sink"]
    assert result.counts.tolist() == [1, 1] and result.lengths.tolist() == [0.0, 0.0]


def test_boundary_edge_seed_pointing_out_stops_at_once(grid):
    seed = (torch.tensor([0]), torch.tensor([[0.5, 0.5, 0.0]], dtype=torch.float64))  # on y = -1/2
    result = trace(grid, constant_field(grid, [0.0, -1.0, 0.0]), seed)
    assert result.stop_reasons == ["boundary"] and int(result.counts[0]) == 1


# ------------------------------------------------------------------ sliding (Filippov)
def fields_pushing_onto_x_zero(mesh, right, left):
    """Field ``right`` on the faces with x > 0, ``left`` on those with x < 0."""
    on_right = mesh.face_centroids[:, :1] > 0
    return torch.where(on_right, mesh.vertices.new_tensor(right), mesh.vertices.new_tensor(left))


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_path_pushed_onto_a_line_of_edges_slides_along_it_to_its_end(dtype):
    # Both sides push onto the grid line x = 0, at normal speeds 1 (right) and 3 (left). The
    # Filippov velocity (3/4 v_right + 1/4 v_left) is (0, 0.25): up the line, through its vertices,
    # to the boundary vertex (0, 1/2).
    grid = meshes.grid(8, 8, size=(1.0, 1.0), dtype=dtype)
    v = fields_pushing_onto_x_zero(grid, [-1.0, 0.5, 0.0], [3.0, -0.5, 0.0])
    atol = 1e-14 if dtype == torch.float64 else 1e-6
    result = trace(grid, v, point_seed(grid, [0.3, -0.42, 0.0]))
    path = result.polylines()[0]
    # From (0.3, -0.42) along (-1, 0.5) to the edge at (0, -0.27) in time 0.3, then 0.77 up at
    # speed 0.25, one segment per edge (the first from mid-edge to the vertex (0, -1/4)).
    on_line = path[:, 0].abs() <= atol
    arrival = int(on_line.to(torch.int8).argmax())
    assert result.stop_reasons == ["boundary"] and bool(on_line[arrival:].all())
    torch.testing.assert_close(path[arrival], torch.tensor([0.0, -0.27, 0.0], dtype=dtype), rtol=0, atol=atol)
    assert bool((path[arrival:, 1].diff() > 0).all()) and path.shape[0] == arrival + 1 + 7
    torch.testing.assert_close(path[-1], torch.tensor([0.0, 0.5, 0.0], dtype=dtype), rtol=0, atol=atol)
    torch.testing.assert_close(float(result.lengths[0]), math.hypot(0.3, 0.15) + 0.77, rtol=0, atol=atol)
    torch.testing.assert_close(float(result.end_times[0]), 0.3 + 0.77 / 0.25, rtol=0, atol=10 * atol)
    at = result.at_times([1.3])[0, 0]
    torch.testing.assert_close(at, torch.tensor([0.0, -0.27 + 0.25, 0.0], dtype=dtype), rtol=0, atol=10 * atol)


def test_vertex_and_edge_seeds_on_the_line_slide_and_stop_at_the_limits():
    grid = meshes.grid(8, 8, size=(1.0, 1.0))
    v = fields_pushing_onto_x_zero(grid, [-1.0, 0.5, 0.0], [3.0, -0.5, 0.0])
    vertex = 2 * 9 + 4  # (0, -1/4)
    by_time = trace(grid, v, torch.tensor([vertex]), max_time=2.0)
    assert by_time.stop_reasons == ["time"]
    torch.testing.assert_close(by_time.polylines()[0][-1], torch.tensor([0.0, 0.25, 0.0], dtype=torch.float64), rtol=0, atol=1e-14)
    torch.testing.assert_close(by_time.lengths[0], torch.tensor(0.5, dtype=torch.float64), rtol=0, atol=1e-14)
    # A seed on a vertical edge of the line, given in either neighbouring face.
    edge = (grid.vertices[grid.faces][:, :, 0] == 0).sum(1) == 2
    for face in edge.nonzero().flatten()[:2].tolist():
        bary = (grid.vertices[grid.faces[face], 0] == 0).to(torch.float64) * 0.5
        result = trace(grid, v, (torch.tensor([face]), bary[None]), max_length=0.1)
        start = result.points[0, 0]
        assert result.stop_reasons == ["length"]
        torch.testing.assert_close(result.polylines()[0][-1], start + torch.tensor([0.0, 0.1, 0.0], dtype=torch.float64), rtol=0, atol=1e-14)


def test_saddle_vertex_leaves_along_its_unstable_edges():
    # v = (x, -y) sampled at the centroids: both sides push onto the x axis, which carries the
    # flow away from the saddle at the origin; no face's field leaves the origin into its wedge,
    # so a path there slides out along the axis, as do paths that reach the axis from off it.
    grid = meshes.grid(8, 8, size=(1.0, 1.0))
    centroids = grid.face_centroids
    v = torch.stack([centroids[:, 0], -centroids[:, 1], torch.zeros_like(centroids[:, 0])], 1)
    origin = 4 * 9 + 4
    off_axis = [point_seed(grid, point) for point in ([0.2, 0.02, 0.0], [-0.3, -0.01, 0.0])]
    seeds = (torch.cat([face for face, _ in off_axis]), torch.cat([bary for _, bary in off_axis]))
    vertex_result = trace(grid, v, torch.tensor([origin]))
    end = vertex_result.polylines()[0][-1]
    assert vertex_result.stop_reasons == ["boundary"] and int(vertex_result.counts[0]) == 1 + 4
    assert float(vertex_result.points[0, :, 1].abs().max()) == 0.0
    torch.testing.assert_close(end.abs(), torch.tensor([0.5, 0.0, 0.0], dtype=torch.float64), rtol=0, atol=1e-15)
    result = trace(grid, v, seeds)
    ends = result.points[torch.arange(2), result.counts - 1]
    assert result.stop_reasons == ["boundary"] * 2
    torch.testing.assert_close(ends, torch.tensor([[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]], dtype=torch.float64), rtol=0, atol=1e-14)


def test_rotation_field_on_a_regular_torus_runs_every_vertex_seed_along_its_circle():
    # The unstaggered torus has the circles of the rotation as edges, the field pushing onto them.
    torus = meshes.torus(1.0, 0.4, major_sections=80, minor_sections=30, staggered=False)
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=torch.float64)
    v = fields.project(torus, torch.linalg.cross(axis.expand(torus.n_faces, 3), torus.face_centroids, dim=1))
    seeds = torch.from_numpy(np.random.default_rng(0).choice(torus.n_vertices, 40, replace=False))
    result = trace(torus, v, seeds, max_length=2.0)
    assert result.stop_reasons == ["length"] * 40
    start = torus.vertices[seeds]
    points = result.points
    off_circle = torch.hypot(
        torch.linalg.vector_norm(points[..., :2], dim=2) - torch.linalg.vector_norm(start[:, None, :2], dim=2),
        points[..., 2] - start[:, None, 2],
    )
    assert float(off_circle.max()) < 0.3 * float(torus.edge_lengths.mean())


def irregular_sphere(subdivisions, *, seed=0, jitter=0.12):
    """An icosphere with its vertices moved by ``jitter`` mean spacings along the sphere."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    spacing = math.sqrt(4 * math.pi / len(sphere.vertices))
    vertices = sphere.vertices + jitter * spacing * rng.normal(size=sphere.vertices.shape)
    return TriMesh(vertices / np.linalg.norm(vertices, axis=1, keepdims=True), sphere.faces)


def test_gradient_flow_ends_at_the_single_minimum_from_every_vertex():
    sphere = irregular_sphere(3)
    height = sphere.vertices[:, 2]
    lowest = int(height.argmin())
    neighbours_above = torch.full_like(height, math.inf)
    for a, b in ((0, 1), (1, 2), (2, 0), (1, 0), (2, 1), (0, 2)):
        neighbours_above.scatter_reduce_(0, sphere.faces[:, a], height[sphere.faces[:, b]], "amin")
    assert (height < neighbours_above).nonzero().flatten().tolist() == [lowest]  # one minimum
    v = -(operators.grad(sphere) @ height).view(-1, 3)
    result = trace(sphere, v, torch.arange(sphere.n_vertices), max_steps=2000)
    ends = result.points[torch.arange(sphere.n_vertices), result.counts - 1]
    assert result.stop_reasons == ["sink"] * sphere.n_vertices
    torch.testing.assert_close(ends, sphere.vertices[lowest].expand_as(ends), rtol=0, atol=1e-14)
    # Descent: the height falls along every path, in faces and sliding along edges.
    heights = torch.einsum("ska,ska->sk", result.barycentric, height[sphere.faces[result.faces]])
    assert float(heights.diff(dim=1).max()) <= 1e-15


# ------------------------------------------------------------------ cylinder
@pytest.fixture(params=[False, True], ids=["open", "capped"])
def cylinder(request):
    return meshes.cylinder(RADIUS, 2.0, sections=SECTIONS, capped=request.param)


def test_rotating_field_goes_once_around_the_polygon_at_constant_height(cylinder):
    v = rotated(cylinder, height_gradient(cylinder))
    seed = cylinder_side_edge_seed(cylinder)
    # A horizontal loop crosses each of the 2·sections triangles of its band once.
    result = trace(cylinder, v, seed, max_steps=2 * SECTIONS)
    path = result.polylines()[0]
    assert result.stop_reasons == ["step limit"] and path.shape[0] == 2 * SECTIONS + 1
    assert float((path[:, 2] - path[0, 2]).abs().max()) < 1e-12
    distance_to_axis = torch.linalg.vector_norm(path[:, :2], dim=1)
    assert float(distance_to_axis.min()) > RADIUS * math.cos(math.pi / SECTIONS) - 1e-12
    assert float(distance_to_axis.max()) < RADIUS + 1e-12
    torch.testing.assert_close(path[-1], path[0], rtol=0, atol=1e-12)


def test_rotating_field_step_limit_stops_a_cycle(cylinder):
    v = rotated(cylinder, height_gradient(cylinder))
    result = trace(cylinder, v, cylinder_side_edge_seed(cylinder), max_steps=10)
    assert result.stop_reasons == ["step limit"] and int(result.counts[0]) == 11


def test_height_gradient_from_a_ring_vertex_moves_straight_up():
    cylinder = meshes.cylinder(RADIUS, 2.0, sections=SECTIONS, capped=False)
    bottom = int(((cylinder.vertices[:, 2] == 0) & (cylinder.vertices[:, 1] == 0) & (cylinder.vertices[:, 0] > 0)).nonzero()[0])
    result = trace(cylinder, height_gradient(cylinder), torch.tensor([bottom]), max_steps=1000)
    path = result.polylines()[0]
    # By symmetry the path stays in the plane y = 0, alternating between ring vertices and the
    # midpoints of the edges between them: through a vertex at every second step.
    assert result.stop_reasons == ["boundary"]
    assert float(path[:, 1].abs().max()) < 1e-12
    assert bool((path[:, 2].diff() > 0).all())
    torch.testing.assert_close(path[-1], torch.tensor([RADIUS, 0.0, 2.0], dtype=torch.float64), rtol=0, atol=1e-12)
    n_bands = path.shape[0] - 1
    band = 2.0 / n_bands
    step = math.hypot(band, RADIUS * (1 - math.cos(math.pi / SECTIONS)))
    torch.testing.assert_close(result.lengths[0], torch.tensor(n_bands * step, dtype=torch.float64), rtol=1e-13, atol=0)


# ------------------------------------------------------------------ precision, batching, results
def test_float32_and_float64_trace_the_same_paths():
    mesh64 = bumpy_sphere()
    mesh32 = mesh64.to(dtype=torch.float32)
    v = random_tangent_field(mesh64, seed=3)
    seeds = (torch.arange(0, 300, 7), torch.tensor([[0.2, 0.3, 0.5]], dtype=torch.float64).expand(43, 3))
    wide = trace(mesh64, v, seeds, max_length=0.5)
    narrow = trace(mesh32, v.float(), (seeds[0], seeds[1].float()), max_length=0.5)
    assert torch.equal(wide.faces, narrow.faces)
    torch.testing.assert_close(narrow.points.double(), wide.points, rtol=0, atol=1e-5)
    assert narrow.stop_reasons == wide.stop_reasons


def test_many_seeds_match_one_at_a_time():
    mesh = bumpy_sphere()
    v = random_tangent_field(mesh, seed=1)
    seeds = torch.arange(0, mesh.n_vertices, 11)
    tracer = Tracer(mesh)
    together = tracer(v, seeds, max_length=0.8)
    for i, seed in enumerate(seeds.tolist()):
        alone = tracer(v, torch.tensor([seed]), max_length=0.8)
        assert torch.equal(alone.points[0], together.polylines()[i])
        assert together.stop_reasons[i] == alone.stop_reasons[0]
    assert together.points.shape == (seeds.numel(), int(together.counts.max()), 3)


def test_points_faces_and_barycentric_coordinates_agree():
    mesh = bumpy_sphere()
    result = trace(mesh, random_tangent_field(mesh, seed=2), torch.arange(mesh.n_vertices), max_time=0.3)
    corners = mesh.vertices[mesh.faces[result.faces]]
    torch.testing.assert_close(torch.einsum("ska,skac->skc", result.barycentric, corners), result.points, rtol=0, atol=1e-14)
    assert float(result.barycentric.min()) >= 0
    torch.testing.assert_close(result.barycentric.sum(2), torch.ones_like(result.times), rtol=0, atol=1e-14)
    euclidean = torch.linalg.vector_norm(result.points.diff(dim=1), dim=2).cumsum(1)
    torch.testing.assert_close(result.arc_lengths[:, 1:], euclidean, rtol=1e-12, atol=1e-14)
    torch.testing.assert_close(result.lengths, result.arc_lengths[:, -1], rtol=0, atol=0)
    # A random piecewise-constant field has edges that both sides point into.
    assert set(result.stop_reasons) == {StopReason.TIME, StopReason.SINK}


def test_resample_and_at_times_follow_the_straight_line(grid):
    velocity = torch.tensor([0.4, 0.3, 0.0], dtype=torch.float64)  # |v| = 0.5
    starts = torch.tensor([[-0.33, -0.21, 0.0], [0.02, -0.4, 0.0]], dtype=torch.float64)
    seed_faces, seed_bary = zip(*(point_seed(grid, start) for start in starts))
    result = trace(grid, constant_field(grid, velocity.tolist()), (torch.cat(seed_faces), torch.cat(seed_bary)), max_length=0.6)
    direction = velocity / 0.5
    fractions = torch.linspace(0, 1, 29, dtype=torch.float64)
    expected = starts[:, None] + 0.6 * fractions[None, :, None] * direction
    torch.testing.assert_close(result.resample(29), expected, rtol=0, atol=1e-14)
    torch.testing.assert_close(result.resample(29, length=0.3), starts[:, None] + 0.3 * fractions[None, :, None] * direction, rtol=0, atol=1e-14)
    times = torch.tensor([0.0, 0.35, 1.0, 5.0], dtype=torch.float64)  # the paths end at t = 1.2 ...
    expected_at = starts[None] + times[:, None, None].clamp_max(1.2) * velocity
    torch.testing.assert_close(result.at_times(times), expected_at, rtol=0, atol=1e-14)


# ------------------------------------------------------------------ input errors
@pytest.mark.parametrize(
    "seeds, error, message",
    [
        (torch.tensor([[0, 1]]), ValueError, "1-D tensor of vertex ids"),
        (torch.tensor([0.5]), TypeError, "integer tensor"),
        (torch.tensor([81]), IndexError, r"vertex ids out of range \[0, 81\)"),
        (torch.tensor([-1]), IndexError, "vertex ids out of range"),
        ((torch.tensor([128]), torch.tensor([[0.2, 0.3, 0.5]])), IndexError, r"face ids out of range \[0, 128\)"),
        ((torch.tensor([[0]]), torch.tensor([[0.2, 0.3, 0.5]])), ValueError, r"must be 1-D \(S,\)"),
        ((torch.tensor([0, 1]), torch.tensor([[0.2, 0.3, 0.5]])), ValueError, r"shape \(S, 3\) = \(2, 3\)"),
        ((torch.tensor([0]), torch.tensor([[0.2, 0.3, 0.4]])), ValueError, "sum to 1"),
        ((torch.tensor([0]), torch.tensor([[-0.2, 0.7, 0.5]])), ValueError, "non-negative"),
        ((torch.tensor([0]), torch.tensor([[math.nan, 0.5, 0.5]])), ValueError, "finite"),
    ],
)
def test_bad_seeds_are_rejected(grid, seeds, error, message):
    with pytest.raises(error, match=message):
        trace(grid, constant_field(grid, [1.0, 0.0, 0.0]), seeds)


def test_bad_arguments_are_rejected(grid):
    v = constant_field(grid, [1.0, 0.0, 0.0])
    seeds = torch.tensor([0])
    with pytest.raises(ValueError, match=r"direction must be one of \('forward', 'backward'\)"):
        trace(grid, v, seeds, direction="sideways")
    with pytest.raises(ValueError, match=r"shape \(\|F\|, 3\) = \(128, 3\)"):
        trace(grid, v[:10], seeds)
    with pytest.raises(TypeError, match="dtype torch.float32 but the mesh is torch.float64"):
        trace(grid, v.float(), seeds)
    with pytest.raises(ValueError, match="max_length must be a finite non-negative number"):
        trace(grid, v, seeds, max_length=-1.0)
    with pytest.raises(ValueError, match="max_steps must be a positive integer"):
        trace(grid, v, seeds, max_steps=0)
    with pytest.raises(ValueError, match="times must be finite and non-negative"):
        trace(grid, v, seeds, max_length=0.1).at_times([-0.5])
    with pytest.raises(TypeError, match="mesh must be a TriMesh"):
        trace(grid.vertices, v, seeds)


def test_unreferenced_vertex_seed_is_rejected():
    vertices = torch.cat([two_triangles().vertices, torch.tensor([[5.0, 5.0, 0.0]], dtype=torch.float64)])
    mesh = TriMesh(vertices, two_triangles().faces)
    with pytest.raises(ValueError, match=r"seed vertices used by no face: \[4\]"):
        trace(mesh, torch.zeros(2, 3, dtype=torch.float64), torch.tensor([4]))


def test_field_parallel_to_an_edge_slides_along_it():
    # J grad z is parallel to the cylinder's horizontal ring edges on both sides (up to rounding):
    # a seed on such an edge runs around the ring, neither crossing nor stopping as a sink.
    cylinder = meshes.cylinder(RADIUS, 2.0, sections=SECTIONS, capped=False)
    v = rotated(cylinder, height_gradient(cylinder))
    corners = cylinder.vertices[cylinder.faces]
    ring = corners[:, :, 2] == corners[:, :, 2].new_tensor(1.0)
    face = int((ring.sum(1) == 2).nonzero()[0])
    bary = ring[face].to(torch.float64) * 0.5
    result = trace(cylinder, v, (torch.tensor([face]), bary[None]), max_steps=3 * SECTIONS)
    path = result.polylines()[0]
    assert result.stop_reasons == ["step limit"]
    assert float((path[:, 2] - 1.0).abs().max()) == 0.0
    assert float((torch.linalg.vector_norm(path[:, :2], dim=1) - RADIUS * math.cos(math.pi / SECTIONS)).min()) > -1e-12


@pytest.mark.parametrize(
    "angles, expected_angle",
    [((16.7, 135.0), 135.0), ((22.5, 100.0), 22.5)],
    ids=["upper-left wedge wins", "lower-right wedge wins"],
)
def test_vertex_with_two_admissible_faces_takes_the_more_central_field(grid, angles, expected_angle):
    # Around the origin the grid has wedges [0°, 45°] (face lower right of the diagonal) and
    # [90°, 180°] among others. Each of the two faces gets a field inside its own wedge; the one
    # farther from its wedge's sides is followed.
    centre = 4 * 9 + 4
    v = torch.zeros(grid.n_faces, 3, dtype=torch.float64)
    around = (grid.faces == centre).any(1).nonzero().flatten()
    centroid_angle = torch.rad2deg(torch.atan2(grid.face_centroids[around, 1], grid.face_centroids[around, 0])) % 360
    for angle, wedge_centre in zip(angles, (26.57, 153.43)):  # centroid directions of the two faces
        face = around[(centroid_angle - wedge_centre).abs().argmin()]
        v[face] = torch.tensor([math.cos(math.radians(angle)), math.sin(math.radians(angle)), 0.0], dtype=torch.float64)
    result = trace(grid, v, torch.tensor([centre]), max_length=0.05)
    step = result.polylines()[0][-1]
    assert result.stop_reasons == ["length"]
    assert abs(math.degrees(math.atan2(float(step[1]), float(step[0]))) - expected_angle) < 1e-9


def test_zero_limits_and_no_seeds(grid):
    v = constant_field(grid, [1.0, 0.0, 0.0])
    still = trace(grid, v, torch.tensor([40, 41]), max_time=0.0)
    assert still.stop_reasons == ["time", "time"] and still.counts.tolist() == [1, 1]
    assert still.stopped_by("time").all() and not still.stopped_by("length").any()
    empty = trace(grid, v, torch.tensor([], dtype=torch.long), max_length=0.1)
    assert empty.points.shape == (0, 0, 3) and empty.resample(29).shape == (0, 29, 3)
