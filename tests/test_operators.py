"""Operator identities, exactness on linear functions, and D_v's structure."""
import math

import numpy as np
import pytest
import scipy.sparse
import torch

from helpers import bumpy_sphere, random_tangent_field, shared_mesh_path
from torchflow import CovariantDerivative, TriMesh, covariant_derivative, meshes, operators
from torchflow.operators import NonTangentFieldWarning


def dense(matrix):
    return matrix.to_dense()


def project(mesh, vectors):
    normals = mesh.face_normals
    return vectors - (vectors * normals).sum(1, keepdim=True) * normals


def test_grad_is_exact_on_linear_functions(bumpy):
    a = torch.tensor([0.3, -1.2, 0.7], dtype=torch.float64)
    u = bumpy.vertices @ a + 2.5
    per_face = (operators.grad(bumpy) @ u).view(-1, 3)
    expected = project(bumpy, a.expand(bumpy.n_faces, 3))
    torch.testing.assert_close(per_face, expected, rtol=0, atol=1e-12)


def test_grad_of_constants_is_zero(bumpy):
    ones = torch.ones(bumpy.n_vertices, dtype=torch.float64)
    assert float((operators.grad(bumpy) @ ones).abs().max()) < 1e-12


def test_div_is_minus_grad_transpose_times_face_mass(bumpy):
    expected = -dense(operators.grad(bumpy)).T @ dense(operators.face_mass_matrix(bumpy))
    torch.testing.assert_close(dense(operators.div(bumpy)), expected, rtol=0, atol=1e-13)


def test_divergence_theorem_on_closed_mesh(bumpy):
    v = random_tangent_field(bumpy)
    integrated = operators.div(bumpy) @ v.reshape(-1)
    assert abs(float(integrated.sum())) < 1e-12 * float(integrated.abs().sum())


def test_cotan_laplacian_equals_grad_transpose_mass_grad(bumpy):
    g = dense(operators.grad(bumpy))
    expected = g.T @ dense(operators.face_mass_matrix(bumpy)) @ g
    torch.testing.assert_close(dense(operators.cotan_laplacian(bumpy)), expected, rtol=0, atol=1e-12)


def test_div_grad_is_minus_laplacian(bumpy):
    torch.testing.assert_close(
        dense(operators.div(bumpy)) @ dense(operators.grad(bumpy)),
        -dense(operators.cotan_laplacian(bumpy)),
        rtol=0,
        atol=1e-12,
    )


def independent_cotan_laplacian(vertices, faces):
    """Cotangent Laplacian from angles (arccos), per-face loop in numpy: an independent formula."""
    n = len(vertices)
    rows, cols, values = [], [], []
    for face in faces:
        for a in range(3):
            i, j, k = face[a], face[(a + 1) % 3], face[(a + 2) % 3]
            u, w = vertices[j] - vertices[i], vertices[k] - vertices[i]
            angle = math.acos(np.dot(u, w) / (np.linalg.norm(u) * np.linalg.norm(w)))
            weight = 0.5 / math.tan(angle)
            rows += [j, k, j, k]
            cols += [k, j, j, k]
            values += [-weight, -weight, weight, weight]
    return scipy.sparse.coo_matrix((values, (rows, cols)), shape=(n, n)).toarray()


def test_cotan_laplacian_matches_independent_formula(bumpy):
    expected = independent_cotan_laplacian(bumpy.vertices.numpy(), bumpy.faces.numpy())
    np.testing.assert_allclose(dense(operators.cotan_laplacian(bumpy)).numpy(), expected, atol=1e-11)


def test_laplacian_is_symmetric_psd_with_constants_in_kernel(bumpy):
    L = dense(operators.cotan_laplacian(bumpy))
    torch.testing.assert_close(L, L.T, rtol=0, atol=1e-13)
    assert float((L @ torch.ones(bumpy.n_vertices, dtype=torch.float64)).abs().max()) < 1e-12
    assert float(torch.linalg.eigvalsh(L).min()) > -1e-10


def test_mass_matrices_sum_to_total_area(bumpy):
    assert math.isclose(float(dense(operators.mass_matrix(bumpy)).sum()), float(bumpy.total_area), rel_tol=1e-13)
    assert math.isclose(float(dense(operators.face_mass_matrix(bumpy)).sum()), 3 * float(bumpy.total_area), rel_tol=1e-13)


def test_face_to_vertex_rows_average(bumpy):
    I_FV = dense(operators.face_to_vertex(bumpy))
    torch.testing.assert_close(I_FV.sum(1), torch.ones(bumpy.n_vertices, dtype=torch.float64), rtol=0, atol=1e-13)
    # Weighted by the vertex areas, averaging preserves the integral of a face function.
    s = torch.rand(bumpy.n_faces, dtype=torch.float64)
    assert math.isclose(float(bumpy.vertex_areas @ (I_FV @ s)), float(bumpy.face_areas @ s), rel_tol=1e-12)


def test_face_dot_and_face_scale(bumpy):
    v, w = random_tangent_field(bumpy, seed=1), random_tangent_field(bumpy, seed=2)
    torch.testing.assert_close(operators.face_dot(v) @ w.reshape(-1), (v * w).sum(1), rtol=0, atol=1e-14)
    s = torch.rand(bumpy.n_faces, dtype=torch.float64)
    torch.testing.assert_close((operators.face_scale(v) @ s).view(-1, 3), v * s.unsqueeze(1), rtol=0, atol=1e-14)
    torch.testing.assert_close(dense(operators.face_scale(v)), dense(operators.face_dot(v)).T)


def test_rotation_squares_to_minus_one_on_tangent_fields(bumpy):
    v = random_tangent_field(bumpy)
    J = operators.rotation(bumpy)
    Jv = (J @ v.reshape(-1)).view(-1, 3)
    torch.testing.assert_close(Jv, torch.linalg.cross(bumpy.face_normals, v), rtol=0, atol=1e-14)
    assert float((Jv * v).sum(1).abs().max()) < 1e-13
    torch.testing.assert_close((J @ Jv.reshape(-1)).view(-1, 3), -v, rtol=0, atol=1e-13)


def test_rotated_gradient_is_divergence_free(bumpy):
    f = torch.sin(3 * bumpy.vertices[:, 0]) + bumpy.vertices[:, 1] ** 2
    rotated = operators.rotation(bumpy) @ (operators.grad(bumpy) @ f)
    assert float((operators.div(bumpy) @ rotated).abs().max()) < 1e-12


def test_edge_operator_is_twice_area_weighted_gradient(bumpy):
    a = torch.tensor([1.0, 2.0, -0.5], dtype=torch.float64)
    u = bumpy.vertices @ a
    E_u = (operators.edge_operator(bumpy) @ u).view(-1, 3)
    expected = 2 * bumpy.face_areas.unsqueeze(1) * project(bumpy, a.expand(bumpy.n_faces, 3))
    torch.testing.assert_close(E_u, expected, rtol=0, atol=1e-12)


# ---------------------------------------------------------------------------- D_v


def test_covariant_derivative_equals_product_of_operators(bumpy):
    v = random_tangent_field(bumpy)
    product = dense(operators.face_to_vertex(bumpy)) @ dense(operators.face_dot(v)) @ dense(operators.grad(bumpy))
    D = covariant_derivative(bumpy, v)
    assert D.layout == torch.sparse_csr and D.shape == (bumpy.n_vertices, bumpy.n_vertices)
    torch.testing.assert_close(dense(D), product, rtol=0, atol=1e-12)


def _fin_mesh():
    """Three triangles on the edge (0, 1) (non-manifold, so built unvalidated) and an unused vertex."""
    vertices = torch.tensor(
        [[0.0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -0.7, 0.7], [0.5, -0.6, -0.8], [9, 9, 9]], dtype=torch.float64
    )
    return TriMesh(vertices, torch.tensor([[0, 1, 2], [1, 0, 3], [0, 1, 4], [1, 2, 3]]), validate=False)


@pytest.mark.parametrize(
    "make", [lambda: meshes.grid(5, 4), _fin_mesh], ids=["boundary edges", "an edge of three faces"]
)
def test_covariant_derivative_equals_product_of_operators_off_closed_manifolds(make):
    mesh = make()
    v = random_tangent_field(mesh, seed=1)
    product = dense(operators.face_to_vertex(mesh)) @ dense(operators.face_dot(v)) @ dense(operators.grad(mesh))
    torch.testing.assert_close(dense(covariant_derivative(mesh, v)), product, rtol=0, atol=1e-12)


@pytest.mark.parametrize("make", [bumpy_sphere, _fin_mesh], ids=["closed", "an edge of three faces"])
def test_covariant_derivative_built_by_chunks_equals_product_of_operators(monkeypatch, make):
    """Outside autograd D_v is built in chunks of faces and entries (the path of millions of
    vertices), here of 7 (the last one short): the same matrix."""
    from torchflow.operators import derivation

    mesh = make()
    v = random_tangent_field(mesh, seed=2)
    monkeypatch.setattr(derivation, "_CHUNK", 7)
    product = dense(operators.face_to_vertex(mesh)) @ dense(operators.face_dot(v)) @ dense(operators.grad(mesh))
    torch.testing.assert_close(dense(CovariantDerivative(mesh)(v)), product, rtol=0, atol=1e-12)


@pytest.mark.parametrize("where", ["first", "last"])
def test_tangent_check_by_chunks_finds_one_bad_face(monkeypatch, bumpy, where):
    """The tangency and finiteness checks run in chunks of faces (here 7): one tilted or one
    NaN face, in the first chunk or the last, is found and named all the same."""
    from torchflow import field_checks

    monkeypatch.setattr(field_checks, "_CHUNK", 7)
    face = 0 if where == "first" else bumpy.n_faces - 1
    tilted = random_tangent_field(bumpy)
    tilted[face] += 0.3 * bumpy.face_normals[face]
    with pytest.warns(NonTangentFieldWarning, match=rf"not tangent on 1 of {bumpy.n_faces} faces .*first faces \[{face}\]"):
        covariant_derivative(bumpy, tilted)
    broken = random_tangent_field(bumpy)
    broken[face, 1] = float("nan")
    with pytest.raises(ValueError, match=rf"NaN or inf on 1 faces, first: \[{face}\]"):
        covariant_derivative(bumpy, broken)


def test_covariant_derivative_matches_scipy_construction(bumpy):
    """Assemble D_v with scipy.sparse from the formula, face by face in numpy."""
    X, F = bumpy.vertices.numpy(), bumpy.faces.numpy()
    v = random_tangent_field(bumpy, seed=3).numpy()
    corners = X[F]
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    area = 0.5 * np.linalg.norm(normal, axis=1)
    normal /= 2 * area[:, None]
    vertex_area = np.bincount(F.ravel(), np.repeat(area / 3, 3), minlength=len(X))
    rows, cols, values = [], [], []
    for a in range(3):
        opposite = corners[:, (a + 2) % 3] - corners[:, (a + 1) % 3]
        gradient = np.cross(normal, opposite) / (2 * area[:, None])
        for p in range(3):
            rows.append(F[:, p])
            cols.append(F[:, a])
            values.append(area / (3 * vertex_area[F[:, p]]) * (gradient * v).sum(1))
    expected = scipy.sparse.csr_matrix(
        (np.concatenate(values), (np.concatenate(rows), np.concatenate(cols))), shape=(len(X), len(X))
    )
    D = covariant_derivative(bumpy, torch.from_numpy(v))
    np.testing.assert_allclose(dense(D).numpy(), expected.toarray(), atol=1e-12)


def test_constants_are_in_the_kernel(bumpy):
    D = covariant_derivative(bumpy, random_tangent_field(bumpy))
    assert float((D @ torch.ones(bumpy.n_vertices, dtype=torch.float64)).abs().max()) < 1e-12


def test_exact_on_linear_functions(bumpy):
    """(D_v u)_p for u = ⟨a, x⟩ is the I_FV average of ⟨v_f, a⟩."""
    v = random_tangent_field(bumpy)
    a = torch.tensor([0.2, -0.4, 1.1], dtype=torch.float64)
    expected = operators.face_to_vertex(bumpy) @ (v @ a)
    torch.testing.assert_close(covariant_derivative(bumpy, v) @ (bumpy.vertices @ a), expected, rtol=0, atol=1e-12)


def test_galerkin_matrix_is_skew_for_rotated_gradients(bumpy):
    f = torch.cos(2 * bumpy.vertices[:, 2]) + bumpy.vertices[:, 0] * bumpy.vertices[:, 1]
    gradient = (operators.grad(bumpy) @ f).view(-1, 3)
    v = torch.linalg.cross(bumpy.face_normals, gradient)
    C = bumpy.vertex_areas.unsqueeze(1) * dense(covariant_derivative(bumpy, v))
    assert float((C + C.T).abs().max()) < 1e-13 * float(C.abs().max())
    # A gradient field is not divergence-free: the same test must fail for it.
    C_grad = bumpy.vertex_areas.unsqueeze(1) * dense(covariant_derivative(bumpy, gradient))
    assert float((C_grad + C_grad.T).abs().max()) > 1e-3 * float(C_grad.abs().max())


def random_rotation(seed=0):
    q, _ = torch.linalg.qr(torch.randn(3, 3, generator=torch.Generator().manual_seed(seed), dtype=torch.float64))
    return q * torch.sign(torch.linalg.det(q))


def test_invariant_under_rigid_motion_and_scale(bumpy):
    """Theorem 4.1: D_v unchanged when mesh and field move by x → sRx + b, v → sRv."""
    v = random_tangent_field(bumpy)
    R, s, b = random_rotation(), 3.7, torch.tensor([1.0, -2.0, 0.5], dtype=torch.float64)
    moved = TriMesh(s * bumpy.vertices @ R.T + b, bumpy.faces)
    torch.testing.assert_close(
        dense(covariant_derivative(moved, s * v @ R.T)), dense(covariant_derivative(bumpy, v)), rtol=0, atol=1e-11
    )


def test_linear_in_the_field(bumpy):
    v, w = random_tangent_field(bumpy, seed=4), random_tangent_field(bumpy, seed=5)
    build = CovariantDerivative(bumpy)
    torch.testing.assert_close(dense(build(2.0 * v - 0.5 * w)), 2.0 * dense(build(v)) - 0.5 * dense(build(w)), rtol=0, atol=1e-12)


def test_float32_agrees_with_float64(bumpy):
    v = random_tangent_field(bumpy)
    D64 = dense(covariant_derivative(bumpy, v))
    D32 = dense(covariant_derivative(bumpy.to(dtype=torch.float32), v.float()))
    assert D32.dtype == torch.float32
    assert float((D32.double() - D64).abs().max()) < 1e-5 * float(D64.abs().max())


def test_rebuilding_reuses_the_pattern(bumpy):
    build = CovariantDerivative(bumpy)
    D1, D2 = build(random_tangent_field(bumpy, seed=6)), build(random_tangent_field(bumpy, seed=7))
    assert D1.crow_indices() is D2.crow_indices() or torch.equal(D1.crow_indices(), D2.crow_indices())
    # A 1-ring pattern: the diagonal plus one entry per neighbour.
    assert build.nnz == bumpy.n_vertices + 2 * bumpy.edges.shape[0]


def test_gradcheck_with_respect_to_field():
    mesh = bumpy_sphere(0)
    v = random_tangent_field(mesh).requires_grad_()
    u = torch.randn(mesh.n_vertices, dtype=torch.float64)
    build = CovariantDerivative(mesh)
    assert torch.autograd.gradcheck(lambda field: (build(field, check=False) @ u).pow(2).sum(), (v,))


def test_gradcheck_with_respect_to_positions():
    mesh = bumpy_sphere(0)
    v = random_tangent_field(mesh)
    u = torch.randn(mesh.n_vertices, dtype=torch.float64)
    build = CovariantDerivative(mesh)

    def energy(vertices):
        # The ambient field is re-projected on the moving faces, as a user's field would be.
        moved = mesh.with_vertices(vertices)
        return (build(project(moved, v), vertices=vertices, check=False) @ u).pow(2).sum()

    assert torch.autograd.gradcheck(energy, (mesh.vertices.clone().requires_grad_(),))


def test_grad_tracking_mesh_recomputes_geometry():
    mesh = bumpy_sphere(0)
    vertices = mesh.vertices.clone().requires_grad_()
    moving = TriMesh(vertices, mesh.faces)
    v = random_tangent_field(mesh)
    loss = (covariant_derivative(moving, v).to_dense() ** 2).sum()
    loss.backward()
    assert vertices.grad is not None and torch.isfinite(vertices.grad).all()


def test_non_tangent_field_warns_and_strict_raises(bumpy):
    v = random_tangent_field(bumpy)
    tilted = v + 0.3 * bumpy.face_normals
    with pytest.warns(NonTangentFieldWarning, match=rf"not tangent on {bumpy.n_faces} of {bumpy.n_faces} faces"):
        D = covariant_derivative(bumpy, tilted)
    torch.testing.assert_close(dense(D), dense(covariant_derivative(bumpy, v)), rtol=0, atol=1e-13)
    with pytest.raises(ValueError, match="not tangent"):
        covariant_derivative(bumpy, tilted, strict=True)


@pytest.mark.parametrize(
    "field, error, message",
    [
        (lambda m: torch.zeros(m.n_faces, 2, dtype=torch.float64), ValueError, r"shape \(\|F\|, 3\)"),
        (lambda m: torch.zeros(m.n_vertices, 3, dtype=torch.float64), ValueError, r"shape \(\|F\|, 3\)"),
        (lambda m: torch.zeros(m.n_faces, 3, dtype=torch.float32), TypeError, "dtype torch.float32 but the mesh is torch.float64"),
        (lambda m: torch.full((m.n_faces, 3), float("nan"), dtype=torch.float64), ValueError, "NaN or inf on"),
        (lambda m: m.vertices.numpy(), TypeError, "must be a torch.Tensor"),
    ],
)
def test_bad_fields_raise(bumpy, field, error, message):
    with pytest.raises(error, match=message):
        covariant_derivative(bumpy, field(bumpy))


def test_real_mesh_identities():
    mesh = TriMesh.load(shared_mesh_path("bunny.obj"))
    f = mesh.vertices[:, 1] ** 2
    gradient = (operators.grad(mesh) @ f).view(-1, 3)
    v = torch.linalg.cross(mesh.face_normals, gradient)
    D = covariant_derivative(mesh, v)
    assert float((D @ torch.ones(mesh.n_vertices, dtype=torch.float64)).abs().max()) < 1e-10
    # Skew Galerkin matrix, checked without densifying: x^T A_V D x = 0 for any x.
    x = torch.randn(mesh.n_vertices, dtype=torch.float64)
    assert abs(float(x @ (mesh.vertex_areas * (D @ x)))) < 1e-12 * float(x.abs() @ (mesh.vertex_areas * (D.to_sparse_coo().abs() @ x.abs())))


@pytest.mark.parametrize(
    "make",
    [
        lambda: bumpy_sphere(),
        lambda: meshes.grid(6, 5),
        # Two unreferenced vertices, one before and one after the used ones.
        lambda: TriMesh(
            torch.tensor([[5.0, 5, 5], [0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0], [7, 7, 7]], dtype=torch.float64),
            torch.tensor([[1, 2, 3], [2, 4, 3]]),
        ),
    ],
    ids=["closed", "open grid", "unreferenced vertices"],
)
def test_covariant_derivative_pattern_is_the_canonical_one_ring_csr(make):
    mesh = make()
    F = mesh.faces.numpy()
    rows = np.repeat(F, 3, axis=1).ravel()
    cols = np.tile(F, (1, 3)).ravel()
    expected = scipy.sparse.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(mesh.n_vertices,) * 2)
    expected.sum_duplicates()
    expected.sort_indices()
    build = CovariantDerivative(mesh)
    np.testing.assert_array_equal(build.crow_indices.numpy(), expected.indptr)
    np.testing.assert_array_equal(build.col_indices.numpy(), expected.indices)
    # Every half-edge adds its two terms, each once, to the slot of its (row, column).
    slot_rows = np.repeat(np.arange(mesh.n_vertices), np.diff(expected.indptr))
    terms = build.terms.numpy()
    n_half_edges = 3 * len(F)
    stored = terms < 2 * n_half_edges
    _, slot = np.nonzero(stored)
    term = terms[stored]
    half_edge = term % n_half_edges
    tail = F.reshape(-1)[half_edge]
    head = F[:, [1, 2, 0]].reshape(-1)[half_edge]
    in_head_row = term >= n_half_edges
    np.testing.assert_array_equal(slot_rows[slot], np.where(in_head_row, head, tail))
    np.testing.assert_array_equal(expected.indices[slot], np.where(in_head_row, tail, head))
    np.testing.assert_array_equal(np.sort(term), np.arange(2 * n_half_edges))
    diagonal = build.diagonal_slots
    np.testing.assert_array_equal(slot_rows[diagonal.slot.numpy()], diagonal.vertex.numpy())
    np.testing.assert_array_equal(expected.indices[diagonal.slot.numpy()], diagonal.vertex.numpy())
    np.testing.assert_array_equal(np.unique(F), diagonal.vertex.numpy())


def test_import_leaves_the_warning_filters_alone_and_no_csr_notice_escapes():
    """torch's beta notice is silenced where torchflow builds a CSR, not by a process-wide filter."""
    import subprocess
    import sys

    script = (
        "import warnings\n"
        "import torchflow as tf\n"
        "assert not any(f[1] is not None and 'Sparse CSR' in f[1].pattern for f in warnings.filters), warnings.filters\n"
        "m = tf.meshes.icosphere(2)\n"
        "v = tf.fields.normalize(m, tf.fields.rotate(m, tf.fields.gradient(m, m.vertices[:, 2])))[0]\n"
        "tf.flowlines(m, v, 0.1, n=5)\n"
    )
    done = subprocess.run([sys.executable, "-W", "error::UserWarning", "-c", script], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
