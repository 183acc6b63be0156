"""Faults of ``expm_multiply`` at the edges of its inputs, every method, against independent references.

* a tol below what the dtype can reach is clamped to ``tolerance_floor(dtype)`` with one
  :class:`ExpmToleranceWarning`, and the result then meets the floor;
* a matrix-free A whose product has the wrong shape, dtype or device is refused on its first product;
* ‖tA‖, not ‖A‖, decides: ‖A‖ = 1e±200 with t = 1e∓200 (float32: 1e±30) solves like ‖A‖ = 3, t = 1;
* a B with no columns, or a 0 × 0 A, has the empty result of the right shape (also into ``out=``);
* an ``out`` that shares memory with B or with A's tensors is refused (it would overwrite them);
* meta tensors (no values) are refused, naming the input.

References are ``torch.linalg.matrix_exp`` of the well-scaled t·A in float64 / complex128.
"""
import warnings

import pytest
import torch

import torchflow as tf
from helpers import MatrixFree
from torchflow.expm import METHODS, ExpmToleranceWarning, expm_multiply, tolerance_floor

pytestmark = pytest.mark.usefixtures("single_thread")

N = 16
TIMES = [0.5, 1.0]
DTYPES = [torch.float32, torch.float64, torch.complex64, torch.complex128]
# Options that make each method run itself (the default Krylov call may run "dense" on small A).
OPTIONS = {"krylov": {"small": "krylov"}}


def _base(dtype, seed=0, symmetric=False):
    """A sparse-patterned (N, N) matrix with ‖A‖₁ = 3 and a (N, 2) B, in float64 / complex128."""
    generator = torch.Generator().manual_seed(seed)
    wide = torch.complex128 if dtype.is_complex else torch.float64
    A = torch.randn(N, N, generator=generator, dtype=torch.float64) * (torch.rand(N, N, generator=generator) < 0.3)
    if symmetric:
        A = A + A.T
    if dtype.is_complex and not symmetric:
        A = A + 1j * torch.randn(N, N, generator=generator, dtype=torch.float64) * (A != 0)
    A = (A + torch.eye(N, dtype=torch.float64)).to(wide)
    A = A / A.abs().sum(0).max() * 3
    B = torch.randn(N, 2, generator=generator, dtype=torch.float64).to(wide)
    return A, B


def _reference(A, B, times):
    return torch.stack([torch.linalg.matrix_exp(t * A) @ B for t in times])


def _relative_error(X, reference):
    """Largest relative column error over the times."""
    X = X.to(reference.dtype)
    return float(((X - reference).norm(dim=-2) / reference.norm(dim=-2)).max())


def _methods():
    return sorted(METHODS)


# --- 1. tolerances below what the dtype can reach ------------------------------------------


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("method", _methods())
def test_a_tolerance_below_the_floor_is_clamped_with_one_warning_and_met(method, dtype):
    A, B = _base(dtype)
    floor = tolerance_floor(dtype)
    options = dict(OPTIONS.get(method, {}))
    if method == "ode":
        # Bounded work: a solve that chases an unreachable tol runs out of steps and raises.
        options["ode_options"] = {"max_num_steps": 5000}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        X, info = expm_multiply(A.to(dtype).to_sparse_csr(), B.to(dtype), TIMES, method=method, tol=1e-30,
                                return_info=True, **options)
    tolerance_warnings = [w for w in caught if issubclass(w.category, ExpmToleranceWarning)]
    assert len(tolerance_warnings) == 1, [str(w.message) for w in caught]
    assert "1e-30" in str(tolerance_warnings[0].message) and f"{floor:.3g}" in str(tolerance_warnings[0].message)
    assert info.tol == floor
    assert _relative_error(X, _reference(A, B, TIMES)) <= floor


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64], ids=str)
def test_the_floor_is_a_small_multiple_of_eps_below_the_default(dtype):
    floor = tolerance_floor(dtype)
    eps = torch.finfo(dtype).eps
    assert 10 * eps <= floor <= 100 * eps
    assert tolerance_floor(dtype.to_complex()) == floor
    assert floor < tf.expm.default_tol(dtype, None)


def test_a_tolerance_at_or_above_the_floor_is_kept_without_warning():
    A, B = _base(torch.float64)
    for tol in (None, tolerance_floor(torch.float64), 1e-10):
        with warnings.catch_warnings():
            warnings.simplefilter("error", ExpmToleranceWarning)
            _, info = expm_multiply(A.to_sparse_csr(), B, 1.0, tol=tol, return_info=True)
        assert info.tol == (1e-8 if tol is None else tol)


def test_default_tol_clamps_to_the_floor_silently():
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert tf.expm.default_tol(torch.float32, 1e-12) == tolerance_floor(torch.float32)
    with pytest.raises(ValueError, match="tol must be a positive finite float"):
        tf.expm.default_tol(torch.float64, 0.0)


# --- 2. matrix-free operators whose products are wrong -------------------------------------


class _Wrong(MatrixFree):
    """An operator whose product is reshaped, cast or moved by ``spoil``."""

    def __init__(self, matrix, spoil):
        super().__init__(matrix)
        self.spoil = spoil

    def matmul(self, X):
        return self.spoil(self.matrix @ X)


@pytest.mark.parametrize("method", ["krylov", "ode", "dense"])
@pytest.mark.parametrize(
    "spoil, message",
    [
        (lambda Y: Y[:, :1], r"shape \(16, 1\).*expected \(16, {k}\)"),
        (lambda Y: Y[:-1], r"shape \(15, {k}\).*expected \(16, {k}\)"),
        (lambda Y: Y.reshape(-1), r"shape \({n},\).*expected \(16, {k}\)"),
        (lambda Y: Y.to(torch.float32), r"dtype torch.float32.*expected torch.float64"),
        (lambda Y: torch.empty(Y.shape, dtype=Y.dtype, device="meta"), r"device meta.*expected cpu"),
    ],
    ids=["columns", "rows", "flat", "dtype", "device"],
)
def test_a_matrix_free_product_of_the_wrong_shape_dtype_or_device_is_refused(method, spoil, message):
    A, B = _base(torch.float64)
    k = N if method == "dense" else 2  # "dense" applies A to the identity
    with pytest.raises(ValueError, match=message.format(k=k, n=N * k)):
        expm_multiply(_Wrong(A, spoil), B, TIMES, method=method)


def test_a_matrix_free_product_that_is_no_tensor_is_refused():
    A, B = _base(torch.float64)
    with pytest.raises(TypeError, match="returned a list"):
        expm_multiply(_Wrong(A, lambda Y: Y.tolist()), B, 1.0)


def test_a_real_matrix_free_operator_still_acts_on_complex_blocks():
    A, B = _base(torch.float64)
    C = B * (1 + 0.5j)
    operator = MatrixFree(A)
    operator.dtype = torch.float64  # declared: its products take the real and imaginary parts as columns
    X = expm_multiply(operator, C, TIMES)
    assert _relative_error(X, _reference(A.to(torch.complex128), C, TIMES)) < 1e-7


# --- 3. ‖tA‖ decides, not ‖A‖ ---------------------------------------------------------------

_SCALES = {torch.float64: (1e200, 1e-200), torch.complex128: (1e250, 1e-250), torch.float32: (1e30, 1e-30),
           torch.complex64: (1e30, 1e-30)}


def _forms(A):
    return {"sparse": A.to_sparse_csr(), "dense": A, "operator": MatrixFree(A)}


@pytest.mark.parametrize("dtype", DTYPES, ids=str)
@pytest.mark.parametrize("large", [True, False], ids=["large A", "small A"])
@pytest.mark.parametrize("form", ["sparse", "dense", "operator"])
@pytest.mark.parametrize("method", _methods())
def test_extreme_norms_with_a_product_of_order_one_solve_like_the_scaled_product(method, form, large, dtype):
    if method == "taylor" and form == "operator":
        pytest.skip("taylor needs a stored A")
    A, B = _base(dtype, symmetric=dtype in (torch.float64, torch.complex64))  # the Lanczos path too
    big, small = _SCALES[dtype]
    scale = big if large else small
    times = [t / scale for t in TIMES]
    stored = _forms((A * scale).to(dtype))[form]
    X, info = expm_multiply(stored, B.to(dtype), times, return_info=True, method=method, **OPTIONS.get(method, {}))
    error = _relative_error(X, _reference(A, B, TIMES))
    tol = tf.expm.default_tol(dtype, None)
    assert error <= 10 * tol
    if info.error_estimate is not None:
        assert info.error_estimate <= 10 * tol


def test_time_valued_ode_options_are_given_in_the_callers_times():
    A, B = _base(torch.float64)
    X, info = expm_multiply((A * 1e200).to_sparse_csr(), B, [t * 1e-200 for t in TIMES], method="ode",
                            ode_method="rk4", ode_options={"step_size": 0.01e-200}, return_info=True)
    assert info.matvecs == 4 * 100
    assert _relative_error(X, _reference(A, B, TIMES)) < 1e-8


def test_extreme_norms_take_the_same_work_as_the_scaled_product():
    A, B = _base(torch.float64)
    _, plain = expm_multiply(A.to_sparse_csr(), B, TIMES, small="krylov", return_info=True)
    _, scaled = expm_multiply((A * 1e200).to_sparse_csr(), B, [t * 1e-200 for t in TIMES], small="krylov",
                              return_info=True)
    assert scaled.krylov_sizes == plain.krylov_sizes and not scaled.exhausted


@pytest.mark.parametrize("adjoint", ["solver", "chebyshev"])
@pytest.mark.parametrize("method", ["krylov", "taylor"])
def test_the_gradients_of_extreme_norms_match_those_of_the_scaled_product(method, adjoint):
    A, B = _base(torch.float64)
    weights = torch.randn((len(TIMES),) + tuple(B.shape), generator=torch.Generator().manual_seed(1), dtype=B.dtype)

    def gradients(scale):
        Ag, Bg = (A * scale).requires_grad_(True), B.clone().requires_grad_(True)
        t = torch.tensor([time / scale for time in TIMES], dtype=torch.float64, requires_grad=True)
        X = expm_multiply(Ag, Bg, t, method=method, adjoint=adjoint, **OPTIONS.get(method, {}))
        (X * weights).sum().backward()
        # d/d(sA) = (1/s) d/dA and d/d(t/s) = s d/dt: back in the units of the scaled product.
        return Ag.grad * scale, Bg.grad, t.grad / scale

    expected = gradients(1.0)
    for scale in (1e200, 1e-200):
        for got, want in zip(gradients(scale), expected):
            assert float((got - want).norm() / want.norm()) < 1e-7


# --- 4. empty inputs -------------------------------------------------------------------------


def _empty_cases():
    A, B = _base(torch.float64)
    none = torch.zeros(0, 0, dtype=torch.float64)
    return {
        "no columns, sparse": (A.to_sparse_csr(), B[:, :0]),
        "no columns, dense": (A, B[:, :0]),
        "no columns, operator": (MatrixFree(A), B[:, :0]),
        "0 x 0, sparse": (none.to_sparse_csr(), torch.zeros(0, 3, dtype=torch.float64)),
        "0 x 0 COO, vector": (none.to_sparse_coo(), torch.zeros(0, dtype=torch.float64)),
        "0 x 0, dense": (none, torch.zeros(0, 3, dtype=torch.float64)),
    }


@pytest.mark.parametrize("case", list(_empty_cases()))
@pytest.mark.parametrize("method", _methods())
def test_empty_inputs_give_the_empty_result_of_the_right_shape(method, case):
    A, B = _empty_cases()[case]
    if method == "taylor" and isinstance(A, MatrixFree):
        pytest.skip("taylor needs a stored A")
    X, info = expm_multiply(A, B, TIMES, method=method, return_info=True)
    assert X.shape == (len(TIMES),) + tuple(B.shape) and X.dtype == B.dtype
    assert info.matvecs == 0 and info.error_estimate == 0.0
    assert expm_multiply(A, B, 0.7, method=method).shape == B.shape
    out = torch.empty((len(TIMES),) + tuple(B.shape), dtype=B.dtype)
    assert expm_multiply(A, B, TIMES, method=method, out=out).data_ptr() == out.data_ptr()


def test_empty_inputs_have_zero_gradients():
    A, B = _base(torch.float64)
    A = A.clone().requires_grad_(True)
    B0 = B[:, :0].clone().requires_grad_(True)
    t = torch.tensor(TIMES, dtype=torch.float64, requires_grad=True)
    expm_multiply(A, B0, t).sum().backward()
    assert torch.equal(A.grad, torch.zeros_like(A)) and B0.grad.shape == B0.shape
    assert torch.equal(t.grad, torch.zeros_like(t))


# --- 5. out= that aliases the inputs ---------------------------------------------------------


def test_an_out_that_holds_B_is_refused():
    A, B = _base(torch.float64)
    buffer = torch.empty(1, N, 2, dtype=torch.float64)
    buffer[0] = B
    with pytest.raises(ValueError, match="out shares memory with B"):
        expm_multiply(A.to_sparse_csr(), buffer[0], [1.0], out=buffer)
    assert torch.equal(buffer[0], B)
    with pytest.raises(ValueError, match="out shares memory with B"):
        expm_multiply(A.to_sparse_csr(), buffer[0], 1.0, out=buffer[0])


def test_an_out_that_overlaps_part_of_B_is_refused():
    A, B = _base(torch.float64)
    flat = torch.empty(3 * N * 2, dtype=torch.float64)
    first = flat[: N * 2].view(N, 2)
    first.copy_(B)
    with pytest.raises(ValueError, match="out shares memory with B"):
        expm_multiply(A.to_sparse_csr(), first, TIMES, out=flat[N: N + 2 * N * 2].view(2, N, 2))


def test_an_out_beside_B_in_the_same_storage_is_accepted():
    A, B = _base(torch.float64)
    buffer = torch.empty(3, N, 2, dtype=torch.float64)
    buffer[0] = B
    X = expm_multiply(A.to_sparse_csr(), buffer[0], TIMES, out=buffer[1:])
    assert _relative_error(X, _reference(A, B, TIMES)) < 1e-7 and torch.equal(buffer[0], B)


def test_an_out_that_holds_a_sparse_B_or_a_promoted_B_is_refused():
    A, B = _base(torch.float64)
    sparse = B.to_sparse()
    with pytest.raises(ValueError, match="out shares memory with B"):
        expm_multiply(A.to_sparse_csr(), sparse, 1.0, out=sparse.values().view(N, 2))
    with pytest.raises(ValueError, match="out shares memory with B"):
        # B real against a complex A is promoted (copied): out is checked against the caller's B.
        expm_multiply(A.to(torch.complex128), B, 1.0, out=B)


def test_an_out_that_holds_A_is_refused():
    A, B = _base(torch.float64)
    dense = A.clone()
    with pytest.raises(ValueError, match="out shares memory with A"):
        expm_multiply(dense, torch.randn(N, N, dtype=torch.float64), 1.0, out=dense)
    with pytest.raises(ValueError, match="out shares memory with A"):
        expm_multiply(dense, B, 1.0, out=dense.view(-1)[: 2 * N].view(N, 2))
    sparse = A.to_sparse_csr()
    assert sparse.values().numel() >= 2 * N
    with pytest.raises(ValueError, match="out shares memory with A"):
        expm_multiply(sparse, B, 1.0, out=sparse.values()[: 2 * N].view(N, 2))
    assert torch.equal(sparse.to_dense(), A) and torch.equal(dense, A)


# --- 6. meta tensors ---------------------------------------------------------------------------


@pytest.mark.parametrize("which", ["A", "B", "out", "sparse A"])
def test_meta_tensors_are_refused_naming_the_input(which):
    A, B = _base(torch.float64)
    out = None
    if which == "A":
        A = A.to("meta")
    elif which == "sparse A":
        A = A.to_sparse_csr().to("meta")
    elif which == "B":
        B = B.to("meta")
    else:
        out = torch.empty(N, 2, dtype=torch.float64, device="meta")
    with pytest.raises(ValueError, match=f"{which.split()[-1]} is a meta tensor"):
        expm_multiply(A, B, 1.0, out=out)
