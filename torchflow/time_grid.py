"""The sample times of a flow: ``linspace(0, t, n)`` with the thesis's default n, or given times.

One rule for :func:`torchflow.flowlines` and the layers of :mod:`torchflow.nn`:
t a finite real number, n an integer ≥ 2 (default round(300 |t| / r_M), at least 2),
or explicit finite 1-D ``times`` instead of both.
"""
import math
import numbers

import torch

#: The largest float64: an integer t beyond it is not finite for any dtype.
_LARGEST = torch.finfo(torch.float64).max
#: Samples per flowline per unit of t / r_M (thesis ch. 5: n r_M / t ≈ 300 is ample).
SAMPLES_PER_CHARACTERISTIC_LENGTH = 300


def default_sample_count(mesh, t):
    """n = round(300 · |t| / r_M), at least 2 (the thesis's rule).

    Raises a ValueError where that count is not a number a grid could have (|t| of 1e300 r_M).
    """
    count = SAMPLES_PER_CHARACTERISTIC_LENGTH * abs(t) / mesh.characteristic_length
    if not count < 2**62:
        raise ValueError(f"t = {t:g} is {abs(t) / mesh.characteristic_length:.3g} r_M: the default n = round(300 |t| / r_M) "
                         "is beyond any grid; give n (or times)")
    return max(2, round(count))


#: Why the layers of torchflow.nn take no default n.
_N_REQUIRED = ("give n (the number of samples) with t, or times: in torchflow.nn the output's size is part of the "
               "model, and the thesis's default round(300 |t| / r_M) would change it with each mesh's size")


def check_grid(t=None, n=None, times=None, *, require_n=False):
    """Validate a grid without a mesh: t finite, n an integer ≥ 2, or finite 1-D times.

    Returns
    -------
    (t, n, times)
        t a float, a 0-d tensor where it was given as a tensor that requires grad (a learnable
        time keeps its gradient), or None; n an int (or None); times a tensor (float64 unless
        given as a float tensor) or None.
    """
    if times is None:
        if t is None:
            raise ValueError("give the flow time t or explicit times (e.g. t = 0.1 * mesh.characteristic_length)")
        learnable = None
        if isinstance(t, torch.Tensor):
            if t.numel() != 1:
                raise ValueError(f"t must be a single number, got a tensor of shape {tuple(t.shape)}")
            if t.is_complex() or t.dtype == torch.bool:
                raise TypeError(f"t must be a real number, got a tensor of dtype {t.dtype}")
            if t.requires_grad:
                learnable = t if t.ndim == 0 else t.reshape(())
            t = t.item()
        if isinstance(t, bool) or not isinstance(t, numbers.Real):
            raise TypeError(f"t must be a real number, got {type(t).__name__}")
        if not (abs(t) <= _LARGEST if isinstance(t, numbers.Integral) else math.isfinite(t)):
            raise ValueError(f"t must be finite, got {t}")
        if n is not None:
            if isinstance(n, bool) or not isinstance(n, numbers.Real) or not math.isfinite(n) or int(n) != n:
                raise TypeError(f"n must be an integer, got {n!r}")
            if n < 2:
                raise ValueError(f"n must be at least 2 (the start and the end), got {n}")
            n = int(n)
        elif require_n:
            raise ValueError(_N_REQUIRED)
        return (float(t) if learnable is None else learnable), n, None
    if t is not None or n is not None:
        raise ValueError("give either t (and optionally n) or times, not both")
    if not isinstance(times, torch.Tensor):
        times = torch.as_tensor(times, dtype=torch.float64)
    if times.ndim != 1 or times.numel() == 0:
        raise ValueError(f"times must be a non-empty 1-D sequence, got shape {tuple(times.shape)}")
    if not bool(torch.isfinite(times).all()):
        raise ValueError("times must be finite")
    return None, None, times


def sample_times(mesh, t=None, n=None, times=None, *, check_memory=None, require_n=False):
    """(n,) times of the mesh's dtype and device: ``linspace(0, t, n)`` or ``times``.

    A ``t`` (or ``times``) that requires grad gives times that carry its gradient.

    ``check_memory(n)``, when given, runs before the grid is allocated (n = 1e11 must be
    refused, not allocated).
    """
    t, n, times = check_grid(t, n, times, require_n=require_n)
    largest = torch.finfo(mesh.dtype).max
    if times is not None:
        if times.is_complex():
            raise TypeError(f"times must be real, got dtype {times.dtype}")
        if bool((times.detach().abs() > largest).any()):
            raise ValueError(f"times beyond the range of the mesh's {mesh.dtype} (largest {largest:.3g})")
        return times.to(dtype=mesh.dtype, device=mesh.device)
    if not abs(float(t)) <= largest:
        raise ValueError(f"t = {float(t):g} is beyond the range of the mesh's {mesh.dtype} (largest {largest:.3g})")
    n = default_sample_count(mesh, float(t)) if n is None else n
    if check_memory is not None:
        check_memory(n)
    if isinstance(t, torch.Tensor):
        # s_i = (i / (n − 1)) · t: differentiable in t.
        return torch.linspace(0.0, 1.0, n, dtype=mesh.dtype, device=mesh.device) * t.to(mesh.dtype)
    return torch.linspace(0.0, t, n, dtype=mesh.dtype, device=mesh.device)
