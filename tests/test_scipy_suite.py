"""scipy's own ``test_expm_multiply.py``, run against ``torchflow.expm_multiply`` through an adapter.

The test file installed with scipy is located at test time (never copied here), loaded
as a private module, and its ``expm_multiply``, ``_expm_multiply_simple`` and
``_expm_multiply_interval`` are replaced by the adapters below, which translate scipy's
signature (numpy / scipy.sparse / LinearOperator inputs, ``start, stop, num, endpoint``
time grids, ``traceA``) into one torchflow call and return numpy arrays. Every case of
that file is then collected as a test of this module. What stays scipy's own:

* the cases that test scipy's private helpers (``_theta``, ``_compute_p_max``,
  ``_onenormest_matrix_power``), which do not call ``expm_multiply``;
* ``status_only=True`` of ``_expm_multiply_interval``: the number (0, 1, 2) of scipy's
  internal algorithm branch, which the status cases use to pick their inputs; the
  results they then check come from torchflow;
* the UserWarning "Trace of LinearOperator not available", part of scipy's interface
  for a LinearOperator without ``traceA``: the adapter emits it (torchflow needs no
  trace), so that the cases asserting it hold.

Skipped with a reason when scipy's tests are not installed.
"""
import importlib.util
import warnings
from pathlib import Path

import numpy as np
import pytest
import scipy
import scipy.sparse
import scipy.sparse.linalg
import torch

import torchflow

SUITE = Path(scipy.__file__).parent / "sparse" / "linalg" / "tests" / "test_expm_multiply.py"
if not SUITE.is_file():
    pytest.skip(f"{SUITE} not found: this scipy was installed without its tests", allow_module_level=True)

# Tiny matrices (n ≤ 40): one torch thread, as in the project's other expm test modules.
pytestmark = pytest.mark.usefixtures("single_thread")

# tol for 64-bit inputs: scipy's cases compare entrywise at rtol 1e-7 (norm-wise tol is not entrywise).
TOL64 = 1e-13


def _working_dtype(dtype):
    """The torch-supported dtype for a numpy dtype: integers and longdouble as float64, clongdouble as complex128."""
    dtype = np.dtype(dtype)
    if dtype.kind == "c":
        return np.dtype(np.complex64 if dtype == np.complex64 else np.complex128)
    if dtype == np.float32:
        return np.dtype(np.float32)
    return np.dtype(np.float64)


class _LinearOperator:
    """A scipy LinearOperator as a matrix-free torch operator (numpy round trip per product)."""

    def __init__(self, operator, dtype):
        self.operator, self.shape = operator, operator.shape
        self.numpy_dtype, self.dtype = dtype, getattr(torch, dtype.name)

    def matmul(self, X):
        return torch.from_numpy(np.asarray(self.operator.matmat(X.numpy()), dtype=self.numpy_dtype))


def _torch_A(A, dtype):
    if isinstance(A, scipy.sparse.linalg.LinearOperator):
        return _LinearOperator(A, dtype)
    if scipy.sparse.issparse(A):
        A = A.tocsr()
        A.sort_indices()
        return torch.sparse_csr_tensor(
            torch.from_numpy(A.indptr.astype(np.int64)), torch.from_numpy(A.indices.astype(np.int64)),
            torch.from_numpy(A.data.astype(dtype)), A.shape, check_invariants=True,
        )
    return torch.from_numpy(np.ascontiguousarray(A, dtype=dtype))


def _torch_B(B, dtype):
    if scipy.sparse.issparse(B):  # handed over as a torch sparse B, which torchflow densifies once
        return torch.from_numpy(np.asarray(B.toarray(), dtype=dtype)).to_sparse_csr()
    return torch.from_numpy(np.ascontiguousarray(B, dtype=dtype))


def _solve(A, B, times, traceA, scalar):
    """exp(t A) B on ``times`` by torchflow, as numpy; scipy's dtype promotion of A and B."""
    if isinstance(A, scipy.sparse.linalg.LinearOperator) and traceA is None:
        warnings.warn(
            "Trace of LinearOperator not available, it will be estimated. Provide `traceA` to ensure performance.",
            UserWarning,
            stacklevel=3,
        )
    a_dtype, b_dtype = _working_dtype(A.dtype), _working_dtype(B.dtype)
    if (a_dtype.kind == "c") == (b_dtype.kind == "c"):
        a_dtype = b_dtype = np.result_type(a_dtype, b_dtype)
    # else: real against complex, promoted by torchflow itself
    common = np.result_type(a_dtype, b_dtype)
    tol = TOL64 if common in (np.float64, np.complex128) else None
    t = float(times) if scalar else torch.tensor(times, dtype=torch.float64 if tol else torch.float32)
    return torchflow.expm_multiply(_torch_A(A, a_dtype), _torch_B(B, b_dtype), t, tol=tol).numpy()


def expm_multiply(A, B, start=None, stop=None, num=None, endpoint=None, traceA=None):
    """scipy.sparse.linalg.expm_multiply's signature on torchflow."""
    if all(argument is None for argument in (start, stop, num, endpoint)):
        return _expm_multiply_simple(A, B, traceA=traceA)
    return _solve(A, B, _grid(start, stop, num, endpoint), traceA, scalar=False)


def _expm_multiply_simple(A, B, t=1.0, traceA=None, balance=False):
    return _solve(A, B, t, traceA, scalar=True)


def _expm_multiply_interval(
    A, B, start=None, stop=None, num=None, endpoint=None, traceA=None, balance=False, status_only=False
):
    status = _SCIPY_INTERVAL(A, B, start, stop, num, endpoint, traceA=traceA, status_only=True)
    if status_only:
        return status
    return _solve(A, B, _grid(start, stop, num, endpoint), traceA, scalar=False), status


def _grid(start, stop, num, endpoint):
    """scipy's time grid: ``numpy.linspace`` with its defaults where an argument is None."""
    linspace = {"num": num} if num is not None else {}
    if endpoint is not None:
        linspace["endpoint"] = endpoint
    return np.linspace(start, stop, **linspace)


_spec = importlib.util.spec_from_file_location("_scipy_test_expm_multiply", SUITE)
_suite = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_suite)
_SCIPY_INTERVAL = _suite._expm_multiply_interval
_suite.expm_multiply = expm_multiply
_suite._expm_multiply_simple = _expm_multiply_simple
_suite._expm_multiply_interval = _expm_multiply_interval

for _name in dir(_suite):
    if _name.startswith(("test_", "Test")):
        globals()[_name] = getattr(_suite, _name)


def test_the_adapter_reaches_torchflow(monkeypatch):
    # The suite must exercise torchflow, not scipy: count the calls that reach it.
    calls = []
    original = torchflow.expm_multiply
    monkeypatch.setattr(torchflow, "expm_multiply", lambda *a, **k: calls.append(1) or original(*a, **k))
    _suite.TestExpmActionSimple().test_complex()
    assert len(calls) == 2
