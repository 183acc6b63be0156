"""torchflow.expm.expm_multiply against dense scipy.linalg.expm references (float64).

Criterion (the documented tolerance): for every output time t_i and column c,
‖X̃_c(t_i) − X_c(t_i)‖ ≤ SLACK · tol · max_{s between 0 and t_i} ‖X_c(s)‖, the maximum
taken on a fine grid; and for "krylov"/"taylor" the reported estimate bounds the
measured relative error up to ESTIMATE_FACTOR.
"""
import functools

import numpy as np
import pytest
import scipy.linalg
import scipy.sparse
import torch

from helpers import SHARED_MESHES, MatrixFree, load_script
from torchflow.expm import METHODS, ExpmInfo, expm_multiply

SLACK = 2.0


pytestmark = pytest.mark.usefixtures("single_thread")

ESTIMATE_FACTOR = 2.0
METHOD_SETTINGS = {
    "krylov-auto": ("krylov", {"small": "krylov"}),
    "krylov-default": ("krylov", {}),  # may run "dense" on these small problems
    "krylov-full": ("krylov", {"orth": "full"}),
    "krylov-incomplete": ("krylov", {"orth": "incomplete"}),
    "taylor": ("taylor", {}),
    "ode": ("ode", {}),
    "dense": ("dense", {}),
}


def _random(n, seed):
    return np.random.default_rng(seed).standard_normal((n, n))


def _case(name):
    """(A as float64 ndarray, B (n, k) or (n,), times) of a named test problem."""
    rng = np.random.default_rng(7)
    if name == "random_dense":
        return _random(40, 1) / np.sqrt(40), rng.standard_normal((40, 3)), np.linspace(0, 2, 9)
    if name == "random_sparse":
        A = scipy.sparse.random(120, 120, density=0.05, random_state=2).toarray() * 2
        return A - np.diag(A.sum(1)) * 0.1, rng.standard_normal((120, 2)), np.linspace(0.1, 1.5, 8)
    if name == "nonnormal_hump":
        A = np.triu(_random(30, 3) * 4, 1) - np.diag(np.linspace(1, 3, 30))
        return A, rng.standard_normal((30, 2)), np.linspace(0, 3, 13)
    if name == "stiff_laplacian":
        n = 20  # ‖tA‖₂ ≈ 4(n+1)² t = 176 at the last time
        A = (n + 1) ** 2 * (np.diag(-2 * np.ones(n)) + np.diag(np.ones(n - 1), 1) + np.diag(np.ones(n - 1), -1))
        return A, rng.standard_normal((n, 2)), np.array([0.01, 0.02, 0.05, 0.1])
    if name == "rotation":
        return np.array([[0.0, 1.0], [-1.0, 0.0]]), np.array([[1.0], [0.5]]), np.linspace(0, 3000, 100)
    if name == "start_not_zero":
        return _random(40, 4) / np.sqrt(40), rng.standard_normal((40, 3)), np.linspace(1.0, 2.0, 5)
    if name == "negative_times":
        return _random(40, 5) / np.sqrt(40), rng.standard_normal((40, 2)), np.linspace(-2.0, -0.5, 6)
    if name == "decreasing_through_zero":
        return _random(40, 6) / np.sqrt(40), rng.standard_normal((40, 2)), np.linspace(2.0, -1.0, 7)
    if name == "zero_A":
        return np.zeros((20, 20)), rng.standard_normal((20, 2)), np.linspace(0, 1, 4)
    if name == "zero_B":
        return _random(20, 8), np.zeros((20, 2)), np.linspace(0, 1, 4)
    if name == "idempotent_rank_one":
        u = rng.standard_normal(25)
        return np.outer(u, u) / (u @ u), rng.standard_normal((25, 3)), np.linspace(0, 5, 6)
    if name == "single_column":
        return _random(40, 9) / np.sqrt(40), rng.standard_normal((40, 1)), np.linspace(0, 1, 5)
    if name == "vector_B":
        return _random(40, 10) / np.sqrt(40), rng.standard_normal(40), np.linspace(0, 1, 5)
    raise KeyError(name)


CASES = [
    "random_dense",
    "random_sparse",
    "nonnormal_hump",
    "stiff_laplacian",
    "rotation",
    "start_not_zero",
    "negative_times",
    "decreasing_through_zero",
    "zero_A",
    "zero_B",
    "idempotent_rank_one",
    "single_column",
    "vector_B",
]
# Cases a method does not accept, with the reason.
NOT_ACCEPTED = {
    ("ode", "stiff_laplacian"): "explicit dopri5 on a stiff problem needs ~1e5 steps",
    ("ode", "rotation"): "dopri5 over 3000 time units at rtol 1e-10 is too slow for the suite",
    ("taylor", "rotation"): "3000 time units need ~1e4 Taylor products",
}


def _as_format(A, fmt, dtype):
    dense = torch.tensor(A, dtype=dtype)
    if fmt == "dense":
        return dense
    if fmt == "csr":
        return dense.to_sparse_csr()
    if fmt == "coo":
        return dense.to_sparse_coo()
    if fmt == "operator":
        return MatrixFree(dense)
    raise KeyError(fmt)


def _reference(A, B, times):
    """Exact values (T, n, k) and the path maxima max_{s in [0, t_i]} ‖X_c(s)‖ (T, k), float64."""
    B2 = B.reshape(len(B), -1)
    exact = np.stack([scipy.linalg.expm(t * A) @ B2 for t in times])
    maxima = np.empty((len(times), B2.shape[1]))
    for i, t in enumerate(times):
        fine = np.linspace(0, t, 21)
        step = scipy.linalg.expm((fine[1] - fine[0]) * A)
        X, largest = B2.copy(), np.linalg.norm(B2, axis=0)
        for _ in fine[1:]:
            X = step @ X
            largest = np.maximum(largest, np.linalg.norm(X, axis=0))
        maxima[i] = np.maximum(largest, np.linalg.norm(exact[i], axis=0))
    return exact, maxima


def _growth(A, times):
    """max ‖exp(sA)‖₂ for s between 0 and the farthest time."""
    far = max(times, key=abs)
    return max(np.linalg.norm(scipy.linalg.expm(s * A), 2) for s in np.linspace(0, far, 31))


@functools.lru_cache(maxsize=None)
def _prepared(case, single):
    """Inputs (rounded to float32 when ``single``), references and growth of a case, cached."""
    A, B, times = _case(case)
    if single:
        # Measure the solver, not the rounding of the data: reference from the rounded inputs.
        A, B, times = (np.asarray(x, dtype=np.float32).astype(np.float64) for x in (A, B, times))
    exact, maxima = _reference(A, B, times)
    return A, B, times, exact, maxima, _growth(A, times)


def _check_accuracy(method_name, case, dtype, fmt="csr"):
    method, options = METHOD_SETTINGS[method_name]
    if (method, case) in NOT_ACCEPTED:
        pytest.skip(NOT_ACCEPTED[(method, case)])
    if dtype == torch.float32 and case == "rotation":
        pytest.skip("float32 is ill-conditioned here: eps32·‖tA‖ = 2e-4 exceeds tol 1e-5")
    A, B, times, exact, maxima, growth = _prepared(case, dtype == torch.float32)
    tol = 1e-8 if dtype == torch.float64 else 1e-5
    t = torch.tensor(times, dtype=dtype)
    result, info = expm_multiply(
        _as_format(A, fmt, dtype), torch.tensor(B, dtype=dtype), t, method=method, return_info=True, **options
    )
    assert result.shape == (len(times),) + B.shape
    assert result.dtype == dtype
    error = np.linalg.norm(result.double().numpy().reshape(exact.shape) - exact, axis=1)  # (T, k)
    scale = np.where(maxima > 0, maxima, 1.0)
    relative = (error / scale).max(1)
    allowed = SLACK * tol
    if method == "krylov" and dtype == torch.float32 and case == "nonnormal_hump":
        # Growth 2.9e6 times ε₃₂ exceeds 1: no float32 method can promise 1e-5 here. The
        # shared basis reaches 3.2e-5 (per-column bases reached 1.2e-5); documented.
        allowed = 5 * tol
    assert relative.max() <= allowed, f"{method_name} on {case}: error {relative.max():.2e} > tol {tol:g}"
    assert info.tol == tol
    if method in ("krylov", "taylor"):
        # Below this the float64 reference itself is not trusted (its conditioning ε|t|‖A‖).
        floor = 10 * torch.finfo(dtype).eps + 100 * np.finfo(np.float64).eps * np.abs(times) * np.linalg.norm(A, 2)
        # For non-normal A the estimate may be short by the growth max ‖exp(sA)‖ (documented).
        factor = ESTIMATE_FACTOR * max(1.0, growth)
        bounded = relative <= factor * info.error_estimates.numpy() + floor
        assert bounded.all(), f"estimate {info.error_estimates.numpy()} below the error {relative}"
        if method == "krylov" or dtype == torch.float64:
            # (Taylor's float32 rounding estimate adds ε·max term over every substep: pessimistic.)
            assert info.error_estimate <= SLACK * tol
    return info


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("method_name", list(METHOD_SETTINGS))
@pytest.mark.parametrize("case", CASES)
def test_accuracy_against_scipy_expm(case, method_name, dtype):
    _check_accuracy(method_name, case, dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("method_name", ["krylov-incomplete", "krylov-full"])
@pytest.mark.parametrize("case", ["random_sparse", "nonnormal_hump", "rotation", "single_column"])
def test_long_block_dot_products_and_norms(monkeypatch, case, method_name, dtype):
    """Gram–Schmidt by one dot product per row and the norm as √(x·x), the paths of blocks of
    millions of entries, forced on these small ones: as accurate as the dense reference."""
    from torchflow.expm import krylov

    monkeypatch.setattr(krylov, "_LONG_DOTS", 1)
    monkeypatch.setattr(krylov, "_LONG_NORM", 1)
    _check_accuracy(method_name, case, dtype)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("method_name", list(METHOD_SETTINGS))
@pytest.mark.parametrize("fmt", ["dense", "csr", "coo", "operator"])
def test_input_formats(fmt, method_name, dtype):
    if fmt == "operator" and method_name == "taylor":
        with pytest.raises(TypeError, match="taylor.*needs"):
            _check_accuracy(method_name, "random_sparse", dtype, fmt)
        return
    _check_accuracy(method_name, "random_sparse", dtype, fmt)


def test_scalar_time_and_vector_B_shapes():
    A = torch.tensor(_random(10, 11) / 4)
    B = torch.randn(10, 2, dtype=torch.float64)
    assert expm_multiply(A, B, 0.5).shape == (10, 2)
    assert expm_multiply(A, B[:, 0], 0.5).shape == (10,)
    assert expm_multiply(A, B[:, 0], [0.1, 0.5]).shape == (2, 10)
    expected = torch.linalg.matrix_exp(0.5 * A) @ B
    assert torch.allclose(expm_multiply(A, B, torch.tensor(0.5, dtype=torch.float64)), expected, atol=1e-9)


def test_nonnormal_switches_auto_to_full_orthogonalisation():
    # Non-normal with a hump max ‖exp(sA)‖ ≈ 2.5e9: the short recurrence cancels badly,
    # "auto" must notice, fall back to full Gram–Schmidt and still meet tol.
    A = np.triu(np.random.default_rng(12).standard_normal((60, 60)) * 20, 1) - np.diag(np.linspace(1, 30, 60))
    B = np.random.default_rng(0).standard_normal((60, 2))
    times = [0.5, 1.0]
    # (At n = 60 ≤ krylov.FULL_BELOW "auto" is full from the start.)
    result, info = expm_multiply(torch.tensor(A), torch.tensor(B), times, small="krylov", return_info=True)
    assert info.orthogonalization == "full"
    exact, maxima = _reference(A, B, times)
    assert (np.linalg.norm(result.numpy() - exact, axis=1) / maxima).max() <= SLACK * 1e-8


def test_dense_output_uses_one_step_for_many_times():
    A = torch.tensor(_random(50, 13) / 10)
    B = torch.randn(50, 3, dtype=torch.float64)
    _, few = expm_multiply(A, B, [0.0, 1.0], small="krylov", return_info=True)
    _, many = expm_multiply(A, B, torch.linspace(0, 1, 200, dtype=torch.float64), small="krylov", return_info=True)
    assert many.matvecs == few.matvecs
    assert many.accepted_steps == few.accepted_steps


@pytest.mark.parametrize("orth", ["auto", "full"])
def test_krylov_columns_of_very_different_scales_each_meet_tol(orth):
    # The k columns share one basis; the weighted inner product must still give every
    # column its own relative accuracy: scales 1, 1e-7 and 1e4, one zero column.
    A = _random(60, 16) / np.sqrt(60) - 0.3 * np.eye(60)
    B = np.random.default_rng(3).standard_normal((60, 4)) * np.array([1.0, 1e-7, 1e4, 0.0])
    times = np.linspace(0, 2, 7)
    exact, maxima = _reference(A, B, times)
    result, info = expm_multiply(torch.tensor(A), torch.tensor(B), torch.tensor(times), orth=orth, return_info=True)
    error = np.linalg.norm(result.numpy() - exact, axis=1)  # (T, k)
    assert np.all(result.numpy()[:, :, 3] == 0)
    relative = error[:, :3] / maxima[:, :3]
    assert relative.max() <= SLACK * 1e-8
    assert (relative.max(1) <= ESTIMATE_FACTOR * info.error_estimates.numpy() + 1e-15).all()


@pytest.mark.parametrize("method, options", [
    ("krylov", {"structure": "general"}), ("krylov", {"structure": "hermitian"}),
    ("taylor", {}), ("ode", {}), ("dense", {}),
])
@pytest.mark.parametrize("dtype, scale", [
    (torch.float64, 1e-170), (torch.float64, 1e160), (torch.float64, 1e-310),
    (torch.float32, 1e-25), (torch.float32, 1e25), (torch.float32, 1e-40),
    (torch.complex128, 1e-170), (torch.complex128, 1e-310), (torch.complex64, 1e-40),
])
def test_B_whose_squared_norms_leave_the_float_range(dtype, scale, method, options):
    # ‖B‖² under- or overflows the dtype (torch's norms do not rescale), or B is subnormal
    # (so is every tolerance relative to it): the solve is linear in B, so the result is
    # scale × exp(tA)B of the unscaled B, not zeros, NaN or an early stop.
    A = _random(300, 17)
    A = (A + A.T) / np.sqrt(300)  # symmetric: the hermitian structure runs Lanczos
    rng = np.random.default_rng(5)
    B = rng.standard_normal((300, 2)) * np.array([1.0, 1e-3])
    if dtype.is_complex:
        B = B + 1j * rng.standard_normal((300, 2)) * np.array([1.0, 1e-3])
    times = np.linspace(0, 2, 5)
    exact, maxima = _reference(A, B, times)
    real = dtype.to_real()
    sparse = torch.tensor(A, dtype=dtype).to_sparse_csr()  # sparse: n = 300 takes Krylov, not the dense rule
    # Scaled part by part: a complex product with a subnormal factor is not exact in torch.
    scaled = torch.tensor(B.real, dtype=real) * scale
    if dtype.is_complex:
        scaled = torch.complex(scaled, torch.tensor(B.imag, dtype=real) * scale)
    arguments = (sparse, scaled, torch.tensor(times, dtype=real))
    result, info = expm_multiply(*arguments, method=method, return_info=True, **options)
    if method == "krylov":
        assert info.recurrence == ("lanczos" if options["structure"] == "hermitian" else "arnoldi")
    values = result.numpy()
    # Unscaled part by part too (numpy's complex division by 1e-310 squares it to 0).
    unscaled = values.real.astype(np.float64) / scale
    if dtype.is_complex:
        unscaled = unscaled + 1j * (values.imag.astype(np.float64) / scale)
    relative = np.linalg.norm(unscaled - exact, axis=1) / maxima
    tol = 1e-8 if real == torch.float64 else 1e-5
    # A subnormal column keeps only the digits above the smallest subnormal, in B as in
    # the result: 1e-3 × 1e-40 in float32 is 70 times 1.4e-45, two digits.
    finfo = torch.finfo(real)
    resolution = finfo.tiny * finfo.eps / (scale * np.abs(B).max(axis=0))
    assert (relative <= SLACK * np.maximum(tol, 10 * resolution)).all()


@pytest.mark.parametrize("method", ["krylov", "taylor", "ode", "dense"])
def test_flow_that_grows_past_the_range_of_its_squares(method):
    # A = M + 450 I: X(t) = e^{450 t} exp(tM) B reaches 1e274 (squares overflow float64 past 1e154),
    # from a B of norm about 1: norms taken along the way must still rescale.
    rng = np.random.default_rng(3)
    M = rng.standard_normal((200, 200))
    M = (M + M.T) / np.sqrt(200) / 3
    B = rng.standard_normal((200, 2))
    times = np.linspace(0, 1.4, 6)
    exact = np.stack([scipy.linalg.expm(t * M) @ B for t in times])
    A = torch.tensor(M + 450 * np.eye(200)).to_sparse_csr()
    result = expm_multiply(A, torch.tensor(B), torch.tensor(times), method=method).numpy()
    scaled = result / np.exp(450 * times)[:, None, None]
    # "ode" meets tol per step (rtol = tol / 100), not over the sweep: 1.8e-8 here.
    tol = 1e-7 if method == "ode" else 1e-8
    assert np.abs(scaled - exact).max() <= SLACK * tol * np.abs(exact).max()


@pytest.mark.parametrize("method", ["krylov", "taylor", "ode"])
def test_info_counts(method):
    A = torch.tensor(_random(30, 14) / 5)
    options = {"small": "krylov"} if method == "krylov" else {}
    _, info = expm_multiply(
        A, torch.randn(30, 2, dtype=torch.float64), [0.5, 1.0], method=method, return_info=True, **options
    )
    assert isinstance(info, ExpmInfo)
    assert info.method == method
    assert info.matvecs > 0
    if method != "ode":
        assert info.accepted_steps >= 1
        assert info.rejected_steps >= 0
        assert 0 <= info.error_estimate <= 2e-8
    if method == "krylov":
        assert len(info.krylov_sizes) == info.accepted_steps and min(info.krylov_sizes) >= 1


def test_krylov_rejections_cost_no_products():
    # A long interval forces the step size down on full bases.
    A = torch.tensor(_random(200, 15))
    _, info = expm_multiply(A, torch.randn(200, 1, dtype=torch.float64), 5.0, m_max=20, return_info=True)
    assert info.rejected_steps > 0
    assert info.matvecs == sum(info.krylov_sizes)


def test_registry_and_unknown_method():
    assert set(METHODS) == {"krylov", "taylor", "ode", "dense"}
    with pytest.raises(ValueError, match=r"unknown method 'nope'.*dense.*krylov.*ode.*taylor"):
        expm_multiply(torch.eye(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64), 1.0, method="nope")


def _bad_inputs():
    eye = torch.eye(4, dtype=torch.float64)
    ones = torch.ones(4, 2, dtype=torch.float64)
    nan_A = eye.clone()
    nan_A[0, 0] = float("nan")
    inf_B = ones.clone()
    inf_B[1, 1] = float("inf")
    return [
        ((torch.ones(4, 3, dtype=torch.float64), ones, 1.0), {}, ValueError, "A must be square"),
        ((torch.ones(4, dtype=torch.float64), ones, 1.0), {}, ValueError, "A must be 2-D"),
        ((eye, torch.ones(5, 2, dtype=torch.float64), 1.0), {}, ValueError, "B has 5 rows but A is 4 x 4"),
        ((eye, torch.ones(4, 2, 1, dtype=torch.float64), 1.0), {}, ValueError, "B must be 1-D .* or 2-D"),
        ((eye, ones, torch.ones(2, 2, dtype=torch.float64)), {}, ValueError, "t must be a scalar or 1-D"),
        ((eye, ones, [0.0, 1.0, 0.5]), {}, ValueError, "strictly monotone"),
        ((eye, ones, [0.0, 1.0, 1.0]), {}, ValueError, "strictly monotone"),
        ((eye, ones.float(), 1.0), {}, TypeError, "A has dtype torch.float64 but B has dtype torch.float32"),
        ((eye, ones, torch.tensor([0.0, 1.0])), {}, TypeError, "t has dtype torch.float32 but A and B"),
        ((eye, ones, torch.tensor([0, 1])), {}, TypeError, "t has dtype torch.int64"),
        ((eye.long(), ones.long(), 1.0), {}, TypeError, "B has dtype torch.int64"),
        ((eye, ones.long(), 1.0), {}, TypeError, "B has dtype torch.int64"),
        ((nan_A, ones, 1.0), {}, ValueError, "A contains NaN or inf"),
        ((eye, inf_B, 1.0), {}, ValueError, "B contains NaN or inf"),
        ((eye, ones, [0.0, float("nan")]), {}, ValueError, "t contains NaN or inf"),
        ((eye.numpy(), ones, 1.0), {}, TypeError, "A must be a torch tensor .* or a linear operator"),
        ((eye, ones.numpy(), 1.0), {}, TypeError, "B must be a torch.Tensor"),
        ((eye, ones, "abc"), {}, TypeError, "t must be a float or a 1-D sequence"),
        ((eye, ones, 1.0), {"tol": -1.0}, ValueError, "tol must be a positive finite float"),
        ((eye, ones, 1.0), {"orth": "partial"}, ValueError, "orth must be one of"),
        ((eye, ones, 1.0), {"m_max": 0}, ValueError, "m_max must be a positive integer"),
        ((eye, ones, 1.0), {"method": "dense", "max_size": 3}, ValueError, "limited to n <= 3"),
    ]


@pytest.mark.parametrize("args, kwargs, error, message", _bad_inputs())
def test_error_messages(args, kwargs, error, message):
    with pytest.raises(error, match=message):
        expm_multiply(*args, **kwargs)


def test_dense_refuses_large_n():
    A = torch.sparse_csr_tensor(
        torch.arange(6001), torch.arange(6000), torch.ones(6000, dtype=torch.float64), size=(6000, 6000),
        check_invariants=False,
    )
    with pytest.raises(ValueError, match=r"'dense' .* limited to n <= 5000 \(got n = 6000\)"):
        expm_multiply(A, torch.ones(6000, dtype=torch.float64), 1.0, method="dense")


def test_device_mismatch_is_reported():
    class OnOtherDevice(MatrixFree):
        device = torch.device("meta")

    with pytest.raises(ValueError, match="A is on meta but B is on cpu"):
        expm_multiply(OnOtherDevice(torch.eye(3, dtype=torch.float64)), torch.ones(3, dtype=torch.float64), 1.0)


def _bench_module():
    return load_script("benchmarks/bench_expm.py")


def _mesh_cases():
    cases = [pytest.param(642, id="icosphere642")]
    bunny = SHARED_MESHES / "bunny.obj"
    marks = [] if bunny.is_file() else [pytest.mark.skip(reason=f"shared mesh {bunny} not present")]
    cases.append(pytest.param("bunny.obj", id="bunny", marks=marks))
    return cases


@pytest.mark.parametrize("mesh", _mesh_cases())
def test_krylov_agrees_with_dopri5_on_covariant_derivative(mesh):
    bench = _bench_module()
    _, vertices, faces = bench.load_case(mesh)
    D, X, radius = bench.covariant_derivative_problem(vertices, faces)
    times = torch.linspace(0, 0.2 * radius, 30, dtype=torch.float64)
    krylov, info = expm_multiply(D, X, times, tol=1e-10, return_info=True)
    ode = expm_multiply(D, X, times, method="ode", rtol=1e-10, atol=1e-10)
    difference = torch.linalg.vector_norm(krylov - ode, dim=1) / torch.linalg.vector_norm(ode, dim=1).amax(0)
    assert float(difference.max()) <= 1e-8
    assert info.error_estimate <= 2e-10


@pytest.mark.parametrize("method", ["krylov", "taylor", "dense"])
def test_overflow_warns_instead_of_returning_silent_infinities(method):
    from torchflow.expm import ExpmOverflowWarning

    A = torch.diag(torch.tensor([800.0, -1.0], dtype=torch.float64))
    B = torch.ones(2, 1, dtype=torch.float64)
    # exp(800) is beyond float64: no method can return a right answer here.
    with pytest.warns(ExpmOverflowWarning, match="NaN or inf entries or no finite error estimate"):
        result, info = expm_multiply(A, B, 1.0, method=method, return_info=True)
    assert info.error_estimate == float("inf")


def test_pooled_basis_is_reused_safely_across_sizes_and_released():
    from torchflow.expm import release_workspace, workspace

    release_workspace()
    small, large = (torch.tensor(_random(n, n) / np.sqrt(n)) for n in (20, 80))
    B_small, B_large = torch.randn(20, 2, dtype=torch.float64), torch.randn(80, 3, dtype=torch.float64)
    expected_small = torch.linalg.matrix_exp(small) @ B_small
    expected_large = torch.linalg.matrix_exp(large) @ B_large
    for A, B, expected in [(large, B_large, expected_large), (small, B_small, expected_small), (large, B_large, expected_large)]:
        error = torch.linalg.vector_norm(expm_multiply(A, B, 1.0, small="krylov") - expected, dim=0)
        assert (error <= SLACK * 1e-8 * torch.linalg.vector_norm(expected, dim=0)).all()
    assert sum(len(held) for held in workspace._POOL.values()) == 1
    release_workspace()
    assert not workspace._POOL


def test_workspace_replace_frees_the_largest_buffer_that_is_too_small():
    from torchflow.expm import release_workspace, workspace

    release_workspace()
    for numel in (10, 30):
        workspace.give(torch.empty(numel, dtype=torch.float64))
    assert workspace.take(20, torch.float64, "cpu").numel() == 30  # the smallest that fits
    workspace.give(torch.empty(30, dtype=torch.float64))
    grown = workspace.take(50, torch.float64, "cpu", replace=True)
    assert grown.numel() == 50
    assert [b.numel() for b in workspace._POOL[(torch.float64, torch.device("cpu"))]] == [10]
    assert workspace.take(40, torch.float64, "cpu").numel() == 40  # without replace nothing is freed
    assert [b.numel() for b in workspace._POOL[(torch.float64, torch.device("cpu"))]] == [10]
    release_workspace()


def test_finite_entries_whose_sum_overflows_are_accepted_and_a_nan_among_them_is_not():
    # The finiteness check is one sum; a sum that overflows (finite entries near the
    # largest float) must fall back to the elementwise test, not refuse the input.
    huge = torch.full((4, 2), 1e308, dtype=torch.float64)
    result = expm_multiply(torch.zeros(4, 4, dtype=torch.float64), huge, 1.0)
    torch.testing.assert_close(result, huge)
    huge[2, 1] = float("nan")
    with pytest.raises(ValueError, match="B contains NaN or inf"):
        expm_multiply(torch.zeros(4, 4, dtype=torch.float64), huge, 1.0)
