"""The monotone derivation S_v and the schemes "thesis", "stable" and "auto".

References: the Metzler structure read off the matrix; exp(t S_v) from the dense
``torch.linalg.matrix_exp``; the exact flows of β grad Z and β J grad Z on the unit sphere;
the thesis's D_v solved directly for the bit-for-bit checks.
"""
import warnings

import numpy as np
import pytest
import torch
import trimesh

import torchflow as tf
from torchflow import fields, meshes
from torchflow.metrics import sample_errors
from torchflow.nn import functional
from torchflow.operators import StableDerivative, face_to_vertex
from torchflow.expm import ExpmOverflowWarning
from torchflow.schemes import FEATURE_RANGE_MARGIN, NORMAL_DRIFT_LIMIT, SchemeWarning, stable_flow

from helpers import SHARED_MESHES, shared_mesh_path

ALL_SHARED = sorted(p.name for p in SHARED_MESHES.glob("*")) if SHARED_MESHES.is_dir() else []
ALL_SHARED = [name for name in ALL_SHARED if name.endswith((".obj", ".off"))]
CLEAN = ["bunny.obj", "hand.obj", "spot.obj"]
BROKEN = ["camelhead.off", "cow.obj", "demosthenes.obj", "frog.obj"]


def rotation_field(mesh, axis):
    """The rotation about ``axis`` through the centroid, projected to the faces and normalized."""
    axis = torch.as_tensor(axis, dtype=mesh.dtype)
    axis = axis / axis.norm()
    arm = mesh.face_centroids - mesh.vertices.mean(0)
    return fields.normalize(mesh, fields.project(mesh, torch.linalg.cross(axis.expand_as(arm), arm)))[0]


def jittered_icosphere(level, fraction, seed):
    """An icosphere whose vertices moved by up to ``fraction`` of the mean edge length (fold-overs allowed)."""
    mesh = meshes.icosphere(level)
    generator = torch.Generator().manual_seed(seed)
    step = torch.rand(mesh.n_vertices, 3, generator=generator, dtype=torch.float64) * 2 - 1
    step = step / step.norm(dim=1, keepdim=True).clamp_min(1e-12) * torch.rand(mesh.n_vertices, 1, generator=generator,
                                                                                dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tf.MeshWarning)
        return tf.TriMesh(mesh.vertices + fraction * mesh.mean_edge_length * step, mesh.faces)


def load_quietly(name):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tf.MeshWarning)
        return tf.TriMesh.load(shared_mesh_path(name))


def outside_box(mesh, points, margin=0.1):
    """(|V|,) bool: flowlines with a sample outside the bounding box enlarged by margin · diagonal (or not finite)."""
    low, high = mesh.vertices.min(0).values, mesh.vertices.max(0).values
    pad = margin * mesh.bbox_diagonal
    inside = (points >= low - pad) & (points <= high + pad)
    return ~inside.all(2).all(0)


def off_diagonal(S):
    dense = S.to_dense()
    return dense - torch.diag(torch.diag(dense))


@pytest.mark.parametrize("make", [lambda: meshes.icosphere(2), lambda: jittered_icosphere(2, 0.4, 1),
                                  lambda: meshes.cylinder()])
def test_stable_derivation_is_metzler_with_zero_row_sums(make):
    mesh = make()
    S = StableDerivative(mesh)(rotation_field(mesh, [0.3, -0.5, 1.0]))
    assert bool((off_diagonal(S) >= 0).all())
    scale = S.values().abs().max()
    assert float((S.to_dense().sum(1)).abs().max()) <= 1e-13 * float(scale)


def test_stable_exponential_is_row_stochastic():
    mesh = jittered_icosphere(1, 0.4, 2)
    S = StableDerivative(mesh)(rotation_field(mesh, [1.0, 0.2, 0.1])).to_dense()
    for t in (0.05, 0.5, 3.0):
        P = torch.linalg.matrix_exp(t * S)
        assert float(P.min()) >= -1e-12
        torch.testing.assert_close(P.sum(1), torch.ones(mesh.n_vertices, dtype=torch.float64), rtol=0, atol=1e-12)


def test_stable_derivation_reproduces_the_tangent_vertex_velocity():
    """S_v X = u_p − ⟨u_p, n_p⟩ n_p + (a normal part), u = I_FV v, in every row on a regular sphere."""
    mesh = meshes.icosphere(3)
    v = rotation_field(mesh, [0.2, 0.4, 1.0])
    S = StableDerivative(mesh)(v)
    u = face_to_vertex(mesh) @ v
    # Area-weighted vertex normals, from trimesh's face normals and areas (an independent sum).
    surface = trimesh.Trimesh(mesh.vertices.numpy(), mesh.faces.numpy(), process=False)
    weighted = surface.face_normals * surface.area_faces[:, None]
    normals = np.zeros_like(surface.vertices)
    for corner in range(3):
        np.add.at(normals, surface.faces[:, corner], weighted)
    n = torch.from_numpy(normals / np.linalg.norm(normals, axis=1, keepdims=True))
    velocity = S @ mesh.vertices

    def tangent(w):
        return w - (w * n).sum(1, keepdim=True) * n

    torch.testing.assert_close(tangent(velocity), tangent(u), rtol=0, atol=1e-12 * float(u.norm(dim=1).max()))


def test_stable_flowlines_keep_constants_exactly():
    mesh = jittered_icosphere(2, 0.3, 3)
    S = StableDerivative(mesh)(rotation_field(mesh, [0.0, 1.0, 1.0]))
    ones = torch.ones(mesh.n_vertices, 2, dtype=torch.float64) * torch.tensor([1.0, -7.5], dtype=torch.float64)
    out = tf.expm_multiply(S, ones, torch.linspace(0, 1, 5, dtype=torch.float64))
    torch.testing.assert_close(out, ones.expand(5, -1, -1), rtol=1e-12, atol=0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("fraction", [0.0, 0.2, 0.4])
def test_stable_flowlines_stay_in_the_box_on_jittered_spheres(seed, fraction):
    mesh = jittered_icosphere(3, fraction, seed)
    generator = torch.Generator().manual_seed(seed)
    axis = torch.randn(3, generator=generator, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lb = fields.random_lb_field(mesh, k=20, seed=seed)
    for v in (rotation_field(mesh, axis), lb):
        for t in (0.4, 1.0):
            lines = tf.flowlines(mesh, v, t * mesh.characteristic_length, 9, scheme="stable")
            assert lines.scheme.scheme == "stable"
            assert int(outside_box(mesh, lines.points).sum()) == 0
            assert int(lines.escaped.sum()) == 0


@pytest.mark.parametrize("name", ALL_SHARED or ["bunny.obj"])
def test_stable_flowlines_stay_in_the_box_on_every_shared_mesh(name):
    mesh = load_quietly(name)
    generator = torch.Generator().manual_seed(len(name))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lb = fields.random_lb_field(mesh, k=10, seed=len(name))
    cases = [(rotation_field(mesh, [0.0, 0.0, 1.0]), 0.4), (rotation_field(mesh, torch.randn(3, generator=generator,
             dtype=torch.float64)), 1.0), (lb, 1.0)]
    for v, t in cases:
        lines = tf.flowlines(mesh, v, t * mesh.characteristic_length, 7, scheme="stable")
        assert int(outside_box(mesh, lines.points).sum()) == 0
        # The drift removed is at most NORMAL_DRIFT_LIMIT · t · max|v| from the convex combination.
        speed = float(v.norm(dim=1).max())
        low, high = mesh.vertices.min(0).values, mesh.vertices.max(0).values
        pad = NORMAL_DRIFT_LIMIT * t * mesh.characteristic_length * speed + 1e-9
        assert bool(((lines.points >= low - pad) & (lines.points <= high + pad)).all())


@pytest.mark.parametrize("name", BROKEN)
def test_auto_cures_the_broken_meshes(name):
    mesh = load_quietly(name)
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    # frog's thesis flow leaves the box by 0.1 r_M already (and each solve of it is slow).
    t = (0.1 if name == "frog.obj" else 0.4) * mesh.characteristic_length
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        thesis = tf.flowlines(mesh, v, t, 13, scheme="thesis")
    assert int(outside_box(mesh, thesis.points).sum()) > 0  # the failure is real
    with pytest.warns(SchemeWarning, match="stable"):
        auto = tf.flowlines(mesh, v, t, 13)
    assert auto.scheme.scheme == "stable" and int(auto.scheme.escaped.sum()) > 0
    assert int(outside_box(mesh, auto.points).sum()) == 0
    assert int(auto.escaped.sum()) == 0


@pytest.mark.parametrize("name", CLEAN)
def test_auto_is_the_thesis_bit_for_bit_on_clean_meshes(name):
    mesh = load_quietly(name)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lb = fields.random_lb_field(mesh, k=30, seed=0)
    for v, t in ((rotation_field(mesh, [0.0, 0.0, 1.0]), 0.4), (lb, 0.2)):
        with warnings.catch_warnings():
            warnings.simplefilter("error", SchemeWarning)
            auto = tf.flowlines(mesh, v, t * mesh.characteristic_length, 13)
        thesis = tf.flowlines(mesh, v, t * mesh.characteristic_length, 13, scheme="thesis")
        assert auto.scheme.scheme == "thesis"
        assert torch.equal(auto.points, thesis.points)


@pytest.mark.parametrize("level", [3, 4])
def test_auto_is_the_thesis_bit_for_bit_on_the_analytic_sphere(level):
    mesh = meshes.icosphere(level)
    for case in (fields.sphere.height_gradient(mesh), fields.sphere.height_rotation(mesh)):
        times = torch.linspace(0, 0.2 * mesh.characteristic_length, 30, dtype=torch.float64)
        with warnings.catch_warnings():
            warnings.simplefilter("error", SchemeWarning)
            auto = tf.flowlines(mesh, case.field, times=times)
        D = tf.CovariantDerivative(mesh)(case.field)
        direct = tf.expm_multiply(D, mesh.vertices, times)
        assert auto.scheme.scheme == "thesis"
        assert torch.equal(auto.points, direct)


def test_thesis_scheme_is_the_covariant_derivative_bit_for_bit():
    mesh = jittered_icosphere(2, 0.3, 5)
    v = rotation_field(mesh, [1.0, 1.0, 0.0])
    times = torch.linspace(0, 0.3, 7, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        lines = tf.flowlines(mesh, v, times=times, scheme="thesis")
    assert torch.equal(lines.points, tf.expm_multiply(tf.covariant_derivative(mesh, v), mesh.vertices, times))


def test_stable_scheme_converges_on_the_analytic_sphere():
    """First order at least, and within 5x of the thesis's error at every level."""
    errors = {"thesis": [], "stable": []}
    for level in (2, 3, 4):
        mesh = meshes.icosphere(level)
        for case in (fields.sphere.height_gradient(mesh), fields.sphere.height_rotation(mesh)):
            t = 0.2 * mesh.characteristic_length
            for scheme in errors:
                lines = tf.flowlines(mesh, case.field, t, 30, scheme=scheme)
                exact = case.exact_flow(mesh.vertices, lines.times)
                errors[scheme].append(float(sample_errors(lines.points, exact, mesh.characteristic_length).max()))
    stable, thesis = np.array(errors["stable"]).reshape(3, 2), np.array(errors["thesis"]).reshape(3, 2)
    assert (stable[:-1] / stable[1:] >= 1.6).all(), stable  # the edge length halves per level
    assert (stable <= 5 * thesis).all(), (stable, thesis)


def test_negative_times_flow_the_reversed_field():
    mesh = jittered_icosphere(2, 0.3, 6)
    v = rotation_field(mesh, [0.3, 0.1, 1.0])
    X = torch.randn(mesh.n_vertices, 2, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    times = torch.tensor([-0.4, -0.1, 0.0, 0.2, 0.5], dtype=torch.float64)
    out, _ = stable_flow(mesh, v, X, times)
    forward = torch.linalg.matrix_exp
    S_plus = StableDerivative(mesh)(v).to_dense()
    S_minus = StableDerivative(mesh)(-v).to_dense()
    for i, s in enumerate(times.tolist()):
        expected = forward(abs(s) * (S_plus if s >= 0 else S_minus)) @ X
        torch.testing.assert_close(out[i], expected, rtol=1e-7, atol=1e-7 * float(X.abs().max()))
        assert bool((out[i] <= X.max(0).values + 1e-7).all() and (out[i] >= X.min(0).values - 1e-7).all())


def test_stable_values_gradcheck_in_the_field_and_the_positions():
    mesh = jittered_icosphere(1, 0.3, 7)
    v = rotation_field(mesh, [0.2, 0.3, 1.0]).clone().requires_grad_(True)
    build = StableDerivative(mesh)
    torch.autograd.gradcheck(lambda field: build(field, check=False).values(), (v,))
    vertices = mesh.vertices.clone().requires_grad_(True)
    torch.autograd.gradcheck(lambda x: build(v.detach(), vertices=x, check=False).values(), (vertices,))


def test_stable_flowline_gradients_match_finite_differences():
    mesh = jittered_icosphere(1, 0.2, 8)
    v = rotation_field(mesh, [0.0, 0.4, 1.0])
    times = torch.tensor([0.0, 0.2, 0.5], dtype=torch.float64)

    def end_points(field):
        return stable_flow(mesh, field, mesh.vertices, times, flowlines=True, check=False)[0]

    torch.autograd.gradcheck(end_points, (v.clone().requires_grad_(True),), atol=1e-6)


@pytest.mark.parametrize("name", BROKEN + CLEAN)
def test_layer_reports_its_scheme_and_bounds_amplification(name):
    mesh = load_quietly(name)
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    features = torch.randn(mesh.n_vertices, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    features = features + mesh.vertices[:, :1] * 3
    t = 0.4 * mesh.characteristic_length
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SchemeWarning)
        out, info = functional.flow(mesh, v, features, t=t, n=9, return_info=True)
    stable, stable_info = functional.flow(mesh, v, features, t=t, n=9, scheme="stable", return_info=True)
    low, high = features.min(0).values, features.max(0).values
    span = high - low
    tol = 1e-7 * features.abs().max(0).values
    assert bool(((out >= low - FEATURE_RANGE_MARGIN * span - tol) & (out <= high + FEATURE_RANGE_MARGIN * span + tol)).all())
    assert bool(((stable >= low - tol) & (stable <= high + tol)).all())
    assert stable_info.schemes[0].scheme == "stable" and stable_info.amplification[0] <= 1 + 1e-7
    assert info.schemes[0].scheme in ("thesis", "stable")
    if info.schemes[0].scheme == "stable":
        assert int(info.schemes[0].escaped.sum()) > 0
        torch.testing.assert_close(out, stable)


def test_layer_falls_back_per_field_in_a_batch():
    mesh = load_quietly("camelhead.off")
    broken = rotation_field(mesh, [0.0, 0.0, 1.0])
    fine = 1e-6 * broken  # too slow to leave the box in this time
    t = 0.4 * mesh.characteristic_length
    with pytest.warns(SchemeWarning, match="1 of 2 fields"):
        out, info = functional.flow(mesh, torch.stack([fine, broken]), t=t, n=5, return_info=True)
    assert [choice.scheme for choice in info.schemes] == ["thesis", "stable"]
    assert out.shape == (2, 5, mesh.n_vertices, 3)
    assert int(outside_box(mesh, out[1]).sum()) == 0


def test_unknown_scheme_is_refused():
    mesh = meshes.icosphere(1)
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="scheme must be one of"):
        tf.flowlines(mesh, v, 0.1, scheme="upwind")
    with pytest.raises(ValueError, match="scheme must be one of"):
        functional.flow(mesh, v, t=0.1, scheme="upwind")


def test_an_overflowing_krylov_flow_ends_with_non_finite_samples():
    """Once a step's end overflows, the later samples are NaN at once: their step size is NaN
    and would never advance the solve."""
    mesh = load_quietly("frog.obj")
    D = tf.CovariantDerivative(mesh)(rotation_field(mesh, [0.0, 0.0, 1.0]))
    features = torch.randn(mesh.n_vertices, 4, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    times = torch.linspace(0, 0.4 * mesh.characteristic_length, 9, dtype=torch.float64)
    with pytest.warns(ExpmOverflowWarning):
        out, info = tf.expm_multiply(D, features, times, return_info=True)
    assert not bool(torch.isfinite(out[-1]).all())
    assert info.matvecs < 5000


@pytest.mark.parametrize("scheme", ["thesis", "stable", "auto"])
def test_command_line_says_which_scheme_ran(capsys, scheme):
    from torchflow.cli import main

    path = shared_mesh_path("cow.obj")
    status = main(["flow", str(path), "--field", "rot-z", "--t", "0.4", "--n", "5", "--out", "", "--quiet",
                   "--scheme", scheme])
    out = capsys.readouterr().out
    ran = "thesis" if scheme == "thesis" else "stable"
    assert status == 0 and f"scheme: {ran} (" in out
    assert ("escaped flowlines: 0" in out) == (scheme != "thesis")


def test_flow_module_passes_scheme_and_info():
    mesh = load_quietly("cow.obj")
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    layer = tf.nn.Flow(mesh, 0.4 * mesh.characteristic_length, 5, scheme="stable", return_info=True)
    out, info = layer(v)
    assert info.schemes[0].scheme == "stable" and "scheme='stable'" in repr(layer)
    assert int(outside_box(mesh, out).sum()) == 0
    with pytest.raises(ValueError, match="scheme must be one of"):
        tf.nn.Flow(mesh, 0.1, scheme="monotone")


def test_an_operator_with_the_stable_scheme_is_refused():
    mesh = meshes.icosphere(1)
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="operator builds the thesis's D_v"):
        tf.flowlines(mesh, v, 0.1, scheme="stable", operator=tf.CovariantDerivative(mesh))


def test_stable_rows_do_not_jump_under_rounding_on_a_straight_boundary():
    mesh = meshes.grid(12, 12)
    v = fields.normalize(mesh, fields.project(mesh, torch.tensor([1.0, 0.3, 0.0], dtype=torch.float64)
                                              .expand(mesh.n_faces, 3).clone()))[0]
    noise = torch.randn(mesh.vertices.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
    noise[:, 2] = 0
    moved = tf.TriMesh(mesh.vertices + 1e-12 * noise, mesh.faces)
    before = StableDerivative(mesh)(v).to_dense()
    after = StableDerivative(moved)(v).to_dense()
    assert float((before - after).abs().max()) <= 1e-6 * float(before.abs().max())


@pytest.mark.parametrize("short_edge", [False, True])
def test_stable_vertex_gradients_match_finite_differences_on_open_meshes(short_edge):
    """On an open cylinder, and on a grid with one edge a tenth of the others (its row at the
    rate limit, whose mean edge length must carry the positions' gradient too)."""
    if short_edge:
        grid = meshes.grid(6, 6)
        vertices = grid.vertices.clone()
        vertices[14] += 0.9 * (vertices[15] - vertices[14])
        mesh = tf.TriMesh(vertices, grid.faces)
        direction = torch.tensor([1.0, 0.2, 0.0], dtype=torch.float64).expand(mesh.n_faces, 3)
        v = fields.normalize(mesh, fields.project(mesh, direction.clone()))[0]
    else:
        mesh = meshes.cylinder(sections=12, capped=False)
        v = rotation_field(mesh, [0.3, 0.2, 1.0])
    assert not mesh.is_closed
    build = StableDerivative(mesh)
    torch.autograd.gradcheck(lambda x: build(v.detach(), vertices=x, check=False).values(),
                             (mesh.vertices.clone().requires_grad_(True),))


def test_scheme_warning_shows_once_per_place_under_the_default_filters():
    mesh = load_quietly("cow.obj")
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.resetwarnings()
        warnings.simplefilter("default")
        for _ in range(3):
            tf.flowlines(mesh, v, 0.4 * mesh.characteristic_length, 5)
    assert sum(issubclass(w.category, SchemeWarning) for w in caught) == 1


def test_stable_flow_checks_out_and_times():
    mesh = meshes.icosphere(1)
    v = rotation_field(mesh, [0.0, 0.0, 1.0])
    with pytest.raises(ValueError, match="out must have the result's shape"):
        tf.flowlines(mesh, v, 0.2, 5, scheme="stable", out=torch.empty(4, mesh.n_vertices, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="strictly monotone"):
        stable_flow(mesh, v, mesh.vertices, torch.tensor([0.1, -0.1, 0.05], dtype=torch.float64))
