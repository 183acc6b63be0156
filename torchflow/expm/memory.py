"""Memory a solve takes: what the device has free, the Krylov basis that fits, and the check.

The basis of :func:`~torchflow.expm.krylov.expm_multiply_krylov` is (m + 1) blocks of n × k
elements; at |V| = 2621442, k = 3 and m = 84 that is 5.3 GB in float64, more than the
flow's output. :func:`basis_size` caps m by a byte budget; the stepper then takes shorter
steps on the smaller basis. Before a solve starts, :func:`check_solve_memory` refuses one
whose estimate

    estimate = len(t) · n · k · itemsize(output) + blocks · n · k · itemsize

(the output plus the method's working blocks, for Krylov the basis) exceeds what the
device has: an allocation failure minutes in, or a machine pushed into swap, is worse.
"""
import math
import os

import torch

from . import workspace

#: Fraction of the available memory the basis may take under ``max_memory="auto"``: at
#: 2621442 vertices on 24 GB, 0.11 keeps the job's peak under 8 GB (0.125 gave 8.09 GB and a
#: 13% faster exponential; benchmarks/RESULTS.md, bench_scale).
AUTO_FRACTION = 0.11
#: A pooled buffer at least this share of the automatic budget is reused as the whole basis
#: (see :func:`_automatic_budget`).
_REUSE_SHARE = 0.9
#: Fewest blocks a memory budget may leave (below that, steps become too short to pay).
MIN_BLOCKS = 8
#: Refuse a solve whose estimate exceeds this share of the memory available now: the
#: operator, the mesh and the caller's own tensors need the rest.
AVAILABLE_SHARE = 0.9
#: Solves below this many bytes are not checked: any machine that runs torch has that much.
SMALL_SOLVE = 64 * 2**20
#: Working (n, k) blocks besides the output, per method; Krylov's follow :func:`basis_size`.
_WORKING_BLOCKS = {"taylor": 4, "ode": 12}


def available_memory(device) -> int:
    """Bytes that can still be allocated on ``device``: free GPU memory, or MemAvailable on Linux."""
    device = torch.device(device)
    if device.type == "cuda":
        return int(torch.cuda.mem_get_info(device)[0])
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def _gigabytes(count: float) -> str:
    return f"{count / 1e9:.2f} GB"


def basis_size(m_max: int, n: int, k: int, dtype, device, max_memory="auto"):
    """The Krylov size m for n × k blocks and why: ``(m, reason)``.

    Parameters
    ----------
    m_max : int
        The size asked for (the option or the method's default).
    n, k : int
        Block shape.
    dtype, device
        Of the basis.
    max_memory : int, float, "auto" or None
        Byte budget for the m + 1 blocks; ``"auto"``: :data:`AUTO_FRACTION` of what is
        available (:func:`_automatic_budget`); None: unlimited. A budget never goes below
        :data:`MIN_BLOCKS` blocks.
    """
    size, reason = min(m_max, n), f"m_max = {m_max}" if m_max <= n else f"n = {n} (the whole space)"
    if max_memory is None:
        return size, reason
    block = n * k * torch.empty((), dtype=dtype).element_size()
    if max_memory == "auto":
        budget, source = _automatic_budget(dtype, device)
    elif isinstance(max_memory, (int, float)) and not isinstance(max_memory, bool) and max_memory > 0:
        if math.isinf(max_memory):
            return size, reason  # no limit
        budget, source = float(max_memory), "max_memory"
    else:
        raise ValueError(f"max_memory must be a positive number of bytes, 'auto' or None, got {max_memory!r}")
    fitting = max(MIN_BLOCKS, int(budget // block) - 1)
    if fitting < size:
        return fitting, (
            f"memory: {source} is {_gigabytes(budget)}, room for {fitting + 1} blocks of {_gigabytes(block)} "
            f"(m_max {m_max} would need {_gigabytes((min(m_max, n) + 1) * block)})"
        )
    return size, reason


def _automatic_budget(dtype, device):
    """Bytes the basis may take under ``max_memory="auto"``, and where they come from (words).

    :data:`AUTO_FRACTION` of :func:`available_memory` plus the largest buffer pooled for
    reuse (:func:`.workspace.largest_pooled_bytes`): the previous call's basis, held in the
    pool, is not in what the system reports free, yet the Krylov solver either takes it
    over or, when it is too small, frees it before allocating a larger one
    (``workspace.take(replace=True)``). A pooled buffer within :data:`_REUSE_SHARE` of the
    budget is the budget: a new basis a few blocks larger would be fresh memory, a page
    fault per page again (at 2.6M vertices a second or more on the machines measured).
    """
    available = available_memory(device)
    pooled = workspace.largest_pooled_bytes(dtype, device)
    budget = AUTO_FRACTION * (available + pooled)
    share = f"{AUTO_FRACTION:g} of the available memory"
    if _REUSE_SHARE * budget <= pooled < budget:
        return pooled, f"the pooled basis of an earlier call, reused ({share} would be {_gigabytes(budget)})"
    return budget, share + (" (the pooled basis of an earlier call included)" if pooled else "")


class SolveMemoryError(MemoryError):
    """A solve would need more memory than the device has available (or than allowed)."""


def working_blocks(method, n, k, dtype, device, options=None):
    """(n, k) blocks a method holds besides its output (Krylov: m + 1 of :func:`basis_size`)."""
    options = options or {}
    if method == "krylov":
        m_max = options.get("m_max") or (32 if options.get("orth") == "full" else 128)
        return basis_size(int(m_max), n, k, dtype, device, options.get("max_memory", "auto"))[0] + 1
    if method == "dense":
        return n  # the n × n exponential
    return _WORKING_BLOCKS.get(method, 4)


def format_bytes(count):
    """1.2 GB, 340 MB, 12 kB: decimal units, three significant digits at most."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{count} B"


def check_solve_memory(n, k, n_times, dtype, device, *, method="krylov", options=None, limit=None, output_dtype=None):
    """Raise :class:`SolveMemoryError` when a solve will not fit; return the estimate in bytes.

    Parameters
    ----------
    n, k : int
        B is (n, k): rows (|V| for flowlines) and columns (3 coordinates).
    n_times : int
        Output times to allocate (samples per flowline; 0 when the caller gave ``out=``).
    dtype, device
        Of the solve and its basis.
    method, options
        The solver and its options (``m_max``, ``max_memory``, ``orth``), which size the
        working blocks.
    limit : int, optional
        A budget in bytes below what the device has (the command line's --max-memory).
    output_dtype : torch.dtype, optional
        Of the samples, when narrower than the solve's (float32 samples); default dtype.

    Raises
    ------
    SolveMemoryError
        The estimate exceeds ``AVAILABLE_SHARE`` of :func:`available_memory` or ``limit``;
        the message gives the estimate, what it is made of and how to lower it.
    """
    itemsize = torch.empty((), dtype=dtype).element_size()
    sample_size = torch.empty((), dtype=output_dtype or dtype).element_size()
    output = n_times * n * k * sample_size
    options = options or {}
    block = n * k * itemsize
    uncapped = working_blocks(method, n, k, dtype, device, {**options, "max_memory": None})
    if limit is None and output + uncapped * block < SMALL_SOLVE:
        return output + uncapped * block  # small even with an uncapped basis: no system query per call
    blocks = working_blocks(method, n, k, dtype, device, options)
    basis = blocks * block
    estimate = output + basis
    available = available_memory(device)
    if method == "krylov":
        # Its basis takes over the largest pooled buffer, or frees it first (see _automatic_budget).
        available += workspace.largest_pooled_bytes(dtype, device)
    budget = min(AVAILABLE_SHARE * available, math.inf if limit is None else limit)
    if estimate > budget:
        hints = ["fewer sample times"]
        if sample_size == 8:
            hints.append("float32 samples (out= or sample_dtype=)")
        if method == "krylov":
            hints.append("a smaller max_memory (a smaller basis)")
        where = f"the limit of {format_bytes(limit)}" if budget == limit else (
            f"the {format_bytes(available)} available on {torch.device(device)}")
        raise SolveMemoryError(
            f"this solve needs about {format_bytes(estimate)} ({n_times} output times x {n} x {k} "
            f"{str(output_dtype or dtype).replace('torch.', '')}: {format_bytes(output)}, plus {blocks} working blocks "
            f"({method}): {format_bytes(basis)}), more than {where}: use " + " or ".join(hints)
        )
    return estimate
