"""The data model of a call: validation of (A, B, t) into the Problem every method solves.

Every method receives a :class:`Problem`: ``A`` wrapped as a counting
:class:`~.linear_operator.Operator`,
``B`` as an (n, k) matrix, and the time grid split into at most two *sweeps* that start
at t = 0 and move outward (one over the positive times, one over the negative ones), so
that no method ever integrates through a requested time twice or starts anywhere but
at the known value X(0) = B.

Complex A or B is accepted; a real operand meeting a complex one is promoted to the
complex dtype of the pair (float32 with complex64, float64 with either complex dtype
gives complex128), as scipy does. A sparse B is made dense once.

Two rules every method shares live here: the smallest tolerance a dtype can be asked
for (:func:`tolerance_floor`), and the time unit of a grid at extreme times
(:attr:`Problem.time_unit`), in which ‖tA‖ rather than ‖A‖ sets the size of what a
method computes.
"""
import math
import numbers
from dataclasses import dataclass
from typing import List, Optional

import torch
from torch.autograd import forward_ad

from .linear_operator import Operator

SUPPORTED_DTYPES = (torch.float32, torch.float64, torch.complex64, torch.complex128)

#: The smallest tolerance, in units of the working precision's ε: 64ε (float32 and
#: complex64 7.6e-6, below their default 1e-5; float64 and complex128 1.4e-14). The
#: rounding of a solve alone is several ε (a product sums n terms, Krylov combines its
#: basis, Taylor's terms cancel, the ODE method's local errors add up over its steps;
#: against dense exponentials of 60 × 60 sparse A at ‖tA‖₁ = 4: 2–26ε for "krylov",
#: "taylor" and "dense", 11–230ε for "ode"), so a smaller tol cannot be met, and
#: chasing it costs without end (the ODE method's step control then resolves rounding).
TOLERANCE_FLOOR_EPS = 64
#: Grids whose largest |t| lies within 2^±FREE_TIME_EXPONENT run in the caller's time
#: units (see :attr:`Problem.time_unit`).
FREE_TIME_EXPONENT = 16


@dataclass
class Sweep:
    """Times on one side of t = 0, ordered by distance from 0.

    ``sign`` is +1 or −1, ``times`` the absolute values |t_i| (increasing, all > 0) as
    Python floats, ``indices`` the positions of those times in the caller's grid.
    """

    sign: float
    times: List[float]
    indices: List[int]


@dataclass
class Problem:
    """A validated call: the operator, B as (n, k), the grid and how to shape the result."""

    operator: Operator
    B: torch.Tensor
    times: List[float]
    sweeps: List[Sweep]
    zero_indices: List[int]
    scalar_time: bool
    vector_B: bool
    out: Optional[torch.Tensor] = None

    @property
    def dtype(self):
        return self.B.dtype

    @property
    def time_unit(self):
        """The power of two u near max|t_i| in which a method may run, or 1.0 for moderate times.

        exp(tA) = exp((t/u)(uA)): with times of order 1 the blocks a method forms are of
        the size of ‖tA‖, not ‖A‖. At ‖A‖ = 1e200 and t = 1e-200 the squares in a norm of
        A·V overflow (at ‖A‖ = 1e-200 and t = 1e200 they underflow), which a Krylov
        recurrence reads as a breakdown and an ODE step control as a step of 0; in units
        of u every such norm is of order ‖tA‖. Powers of two scale exactly. Where max|t| is within
        2^±``FREE_TIME_EXPONENT``, ‖A‖ = ‖tA‖/|t| leaves no such room for any ‖tA‖ a
        method can resolve, and the unit is 1 (no extra pass over the products).
        """
        longest = max(map(abs, self.times), default=0.0)
        if longest == 0:
            return 1.0
        exponent = math.frexp(longest)[1]  # longest in [2^(e-1), 2^e)
        if abs(exponent) <= FREE_TIME_EXPONENT:
            return 1.0
        # u and 1/u must be normal numbers of the working dtype (float32: |e| ≤ 125).
        limits = torch.finfo(self.dtype)
        bound = min(-math.frexp(limits.tiny)[1], math.frexp(limits.max)[1] - 1) - 1
        return math.ldexp(1.0, max(-bound, min(bound, exponent)))

    def new_result(self):
        """(len(t), n, k) output buffer with X(0) = B already written where t_i = 0.

        The caller's ``out`` (viewed as (len(t), n, k)) when one was given; its dtype may be
        narrower than the solve's (float32 samples of a float64 solve).
        """
        shape = (len(self.times),) + tuple(self.B.shape)
        if self.out is None:
            # 4 KiB pages, as the basis (see workspace): on advised huge pages a call took 2.73
            # against 2.39 s at 655362 vertices (in one process, alternating).
            result = torch.empty(shape, dtype=self.B.dtype, device=self.B.device)
        else:
            result = self.out.view(shape)
        for i in self.zero_indices:
            result[i] = self.B
        return result

    def shape_result(self, result):
        """Drop the time axis for a scalar t and the column axis for a 1-D B."""
        if self.vector_B:
            result = result[..., 0]
        if self.scalar_time:
            result = result[0]
        return result


def _check_dtype(name, dtype):
    if dtype not in SUPPORTED_DTYPES:
        raise TypeError(
            f"{name} has dtype {dtype}; expm_multiply supports float32, float64, complex64 and complex128"
        )


def _check_finite(name, values):
    if values is None or not values.numel():
        return
    if values.is_complex():
        # Both parts on the real view (no |z| pass); detach() makes a CSR's values viewable.
        values = torch.view_as_real(values.detach().resolve_conj())
    # A finite sum clears the usual operand in one reduction with no temporary (NaN and inf
    # propagate); only a sum that overflows takes the elementwise test.
    if math.isfinite(float(values.detach().sum())):
        return
    if not bool(torch.isfinite(values).all()):
        raise ValueError(f"{name} contains NaN or inf")


def _finite_float(value):
    """float(value), or inf for an integer beyond the float range (which float() refuses)."""
    try:
        return float(value)
    except OverflowError:
        return math.inf


def _time_grid(t, dtype, device):
    """Return (times as Python floats, scalar flag) after checking type, shape and order."""
    if isinstance(t, (bool, str, bytes)):
        raise TypeError(f"t must be a float or a 1-D sequence/tensor of times, got {type(t).__name__} {t!r}")
    if getattr(t, "ndim", None) == 0 and not isinstance(t, torch.Tensor):
        t = t.item()  # a 0-d numpy array is a scalar time
    if isinstance(t, numbers.Real):
        if not math.isfinite(_finite_float(t)):
            raise ValueError(f"t must be finite, got {t}")
        return [float(t)], True
    if isinstance(t, torch.Tensor):
        real = dtype.to_real()
        if t.dtype.is_complex or not t.dtype.is_floating_point:
            raise TypeError(f"t has dtype {t.dtype}; pass real floating-point times ({real})")
        if t.dtype != real:
            raise TypeError(f"t has dtype {t.dtype} but A and B are {dtype}; convert t (t.to({real}))")
        if t.device != device:
            raise ValueError(f"t is on {t.device} but A and B are on {device}")
        if t.ndim > 1:
            raise ValueError(f"t must be a scalar or 1-D, got shape {tuple(t.shape)}")
        scalar = t.ndim == 0
        times = t.detach().reshape(-1).to("cpu", torch.float64).tolist()
    else:
        if getattr(t, "ndim", 1) > 1:
            raise ValueError(f"t must be a scalar or 1-D, got shape {tuple(t.shape)}")
        try:
            times = [_time_value(x) for x in t]
        except (TypeError, ValueError) as error:
            raise TypeError(f"t must be a float or a 1-D sequence/tensor of floats ({error})") from None
        scalar = False
    if not all(math.isfinite(x) for x in times):
        raise ValueError("t contains NaN or inf")
    steps = [b - a for a, b in zip(times[:-1], times[1:])]
    if not (all(s > 0 for s in steps) or all(s < 0 for s in steps)):
        raise ValueError("t must be strictly monotone (increasing or decreasing, no repeated times)")
    return times, scalar


def _time_value(x):
    """One entry of a sequence of times as a float (no strings: "01" is not the times 0, 1)."""
    if isinstance(x, torch.Tensor) and x.ndim == 0 and x.dtype.is_floating_point:
        return float(x)
    if isinstance(x, (bool, str, bytes)) or not isinstance(x, numbers.Real):
        raise TypeError(f"every time must be a real number, got {type(x).__name__} {x!r}")
    return float(x)


def _sweeps(times):
    """Split the grid into the sweeps from t = 0 outward, plus the indices where t = 0."""
    sweeps = []
    for sign in (1.0, -1.0):
        side = sorted((abs(x), i) for i, x in enumerate(times) if x * sign > 0)
        if side:
            sweeps.append(Sweep(sign, [x for x, _ in side], [i for _, i in side]))
    return sweeps, [i for i, x in enumerate(times) if x == 0]


def refuse_transforms(*inputs):
    """NotImplementedError for inputs under torch.func transforms (vmap, jvp, jacfwd) or forward AD.

    The solve writes into buffers and steps adaptively by values, which neither batching
    rules nor forward-mode AD can follow; torch's own errors there name internal ops.
    """
    # torch.func wraps its tensors; torch offers no public test for that (torch 2.1 and later).
    wrapped = getattr(torch._C._functorch, "is_functorch_wrapped_tensor", lambda tensor: False)
    for value in inputs:
        if not isinstance(value, torch.Tensor):
            continue
        if wrapped(value):
            raise NotImplementedError(
                "torchflow's solves do not run under torch.func transforms (vmap, jvp, jacfwd, grad): for many "
                "fields stack them into one call (torchflow.nn.functional.flow takes a (B, |F|, 3) batch), and "
                "differentiate with reverse-mode autograd (loss.backward, torch.autograd.grad)"
            )
        if not value.is_sparse and forward_ad.unpack_dual(value).tangent is not None:
            raise NotImplementedError(
                "torchflow's solves have no forward-mode derivative (forward_ad dual tensors): use reverse-mode "
                "autograd (loss.backward, torch.autograd.grad, torch.autograd.functional.jacobian)"
            )


def check_out(out, B, n_times, scalar_time, inputs=()):
    """``out`` must be a contiguous tensor of the result's shape, on B's device, of a float dtype no wider than B's,
    and share no memory with B or with the tensors of ``inputs``.

    Parameters
    ----------
    out : tensor or None
    B : tensor
        The caller's B, as given (not a promoted or densified copy: its memory is what
        the result must not overwrite); a sparse B's index and value tensors count.
    n_times : int
    scalar_time : bool
    inputs : sequence of (name, tensor or object)
        Further inputs the solve reads while it writes ``out`` (A: a dense or sparse
        tensor; other objects are not inspected), checked before B and named in the
        error: a caller whose B is its own input (the mesh's vertices of a flowline) may
        give it here under its own name.

    Raises
    ------
    TypeError, ValueError
        Not a dense tensor, wrong shape, dtype or device, not contiguous, requires grad,
        a meta tensor, or memory shared with B or an input (their bytes overlap).
    """
    if out is None:
        return None
    if not isinstance(out, torch.Tensor) or out.layout != torch.strided:
        raise TypeError(f"out must be a dense torch.Tensor, got {type(out).__name__}")
    _check_not_meta("out", out)
    expected = tuple(B.shape) if scalar_time else (n_times,) + tuple(B.shape)
    if tuple(out.shape) != expected:
        raise ValueError(f"out must have the result's shape {expected}, got {tuple(out.shape)}")
    if out.dtype not in (torch.float32, torch.float64) or out.element_size() > B.element_size():
        raise TypeError(f"out must be float32 or float64 and no wider than B ({B.dtype}), got {out.dtype}")
    if out.device != B.device:
        raise ValueError(f"out is on {out.device} but B is on {B.device}")
    if not out.is_contiguous():
        raise ValueError("out must be contiguous")
    if out.requires_grad:
        raise ValueError("out= cannot be used with tensors that require grad (the result would not be differentiable)")
    span = _byte_span(out)
    for name, value in tuple(inputs) + (("B", B),):
        if span is not None and any(_overlap(span, _byte_span(part)) for part in _stored_tensors(value)):
            raise ValueError(
                f"out shares memory with {name}: the result would overwrite {name} while the solve still reads it; "
                "pass a separate buffer"
            )
    return out


def _stored_tensors(value):
    """The strided tensors that hold a dense or sparse tensor's data (none for other objects)."""
    if not isinstance(value, torch.Tensor) or value.is_meta:
        return []
    if value.layout == torch.strided:
        return [value]
    if value.layout == torch.sparse_coo:
        return [value._indices(), value._values()]
    if value.layout in (torch.sparse_csr, torch.sparse_bsr):
        return [value.crow_indices(), value.col_indices(), value.values()]
    if value.layout in (torch.sparse_csc, torch.sparse_bsc):
        return [value.ccol_indices(), value.row_indices(), value.values()]
    return []


def _byte_span(tensor):
    """[first, stop) addresses of the bytes a strided tensor's elements lie in, or None if it has none.

    From its storage's address, its offset and strides: a tensor whose elements interleave
    with another's (columns of one buffer) counts as overlapping it.
    """
    if tensor.numel() == 0:
        return None
    size = tensor.element_size()
    first = tensor.untyped_storage().data_ptr() + tensor.storage_offset() * size
    reach = sum((length - 1) * abs(stride) for length, stride in zip(tensor.shape, tensor.stride()))
    return first, first + (reach + 1) * size


def _overlap(span, other):
    return span is not None and other is not None and span[0] < other[1] and other[0] < span[1]


def _check_not_meta(name, value):
    """A meta tensor has a shape but no values: nothing can be computed from it."""
    if isinstance(value, torch.Tensor) and value.is_meta:
        raise ValueError(
            f"{name} is a meta tensor (shape and dtype only, no values): expm_multiply needs its values; "
            "pass it on a real device (e.g. cpu or cuda)"
        )


def make_problem(A, B, t, out=None):
    """Validate the inputs of :func:`expm_multiply` and return a :class:`Problem`."""
    _check_not_meta("A", A)
    given_A, given_B = A, B  # what ``out`` must not overlap (A becomes CSR, B dense or promoted)
    operator = Operator(A)
    if not isinstance(B, torch.Tensor):
        raise TypeError(f"B must be a torch.Tensor, got {type(B).__name__}")
    _check_not_meta("B", B)
    if B.layout in (torch.sparse_coo, torch.sparse_csr, torch.sparse_csc, torch.sparse_bsr, torch.sparse_bsc):
        B = B.to_dense()  # the result is dense anyway (as in scipy): one conversion
    elif B.layout != torch.strided:
        raise TypeError(f"B must be a dense or sparse tensor, got layout {B.layout}")
    _check_dtype("B", B.dtype)
    if operator.dtype is not None:
        _check_dtype("A", operator.dtype)
        if operator.dtype != B.dtype:
            if operator.dtype.is_complex == B.dtype.is_complex:
                raise TypeError(f"A has dtype {operator.dtype} but B has dtype {B.dtype}; convert one of them")
            common = torch.promote_types(operator.dtype, B.dtype)
            operator.promote(common)
            B = B.to(common)
    else:
        operator.dtype = B.dtype
    if operator.device is not None and torch.device(operator.device) != B.device:
        raise ValueError(f"A is on {operator.device} but B is on {B.device}")
    operator.device = B.device
    if B.ndim not in (1, 2):
        raise ValueError(f"B must be 1-D (n,) or 2-D (n, k), got shape {tuple(B.shape)}")
    if B.shape[0] != operator.n:
        raise ValueError(f"B has {B.shape[0]} rows but A is {operator.n} x {operator.n}")
    _check_finite("A", operator.values())
    _check_finite("B", B)
    times, scalar = _time_grid(t, B.dtype, B.device)
    out = check_out(out, B, len(times), scalar, inputs=[("B", given_B), ("A", given_A)])
    sweeps, zero_indices = _sweeps(times)
    vector_B = B.ndim == 1
    matrix_B = B.unsqueeze(1) if vector_B else B
    return Problem(operator, matrix_B, times, sweeps, zero_indices, scalar, vector_B, out)


def trusted_problem(operator, B, times):
    """A :class:`Problem` from an Operator, an (n, k) B and float times that were validated before.

    For the adjoint's own solves: no pass over A or B, no checks.
    """
    sweeps, zero_indices = _sweeps(times)
    return Problem(operator, B, list(times), sweeps, zero_indices, False, False)


def tolerance_floor(dtype):
    """The smallest tolerance a solve in ``dtype`` is run at: ``TOLERANCE_FLOOR_EPS`` · ε (float).

    float32 and complex64: 7.6e-6; float64 and complex128: 1.4e-14 (complex dtypes have
    the ε of their parts).
    """
    return TOLERANCE_FLOOR_EPS * torch.finfo(dtype).eps


def default_tol(dtype, tol: Optional[float]):
    """The documented per-dtype default, or a checked user value, at least :func:`tolerance_floor`.

    A smaller value is raised to the floor silently here; :func:`~torchflow.expm.expm_multiply`
    warns (:class:`~torchflow.expm.ExpmToleranceWarning`) when it does so.
    """
    if tol is None:
        return 1e-8 if dtype in (torch.float64, torch.complex128) else 1e-5
    tol = float(tol)
    if not (tol > 0 and math.isfinite(tol)):
        raise ValueError(f"tol must be a positive finite float, got {tol}")
    return max(tol, tolerance_floor(dtype))
