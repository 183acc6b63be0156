"""The memory a solve will hold, checked before it starts against what the device has.

    estimate = (len(t) + blocks) · n · k · itemsize

the output X(t_i) for every time plus the method's working blocks of n × k (the Krylov
basis: m_max + 1 blocks, capped at n + 1). Refusing up front beats an allocation failure
minutes in, or a machine pushed into swap.
"""
import math
import os

import torch

#: Refuse a solve whose estimate exceeds this share of the memory available now: the
#: operator, the mesh and the caller's own tensors need the rest.
AVAILABLE_SHARE = 0.9

#: Solves below this many bytes are not checked: any machine that runs torch has that much.
SMALL_SOLVE = 64 * 2**20

#: Working (n, k) blocks besides the output, per method; Krylov's follows m_max.
_WORKING_BLOCKS = {"taylor": 4, "ode": 12}


class SolveMemoryError(MemoryError):
    """A solve would need more memory than the device has available (or than allowed)."""


def available_memory(device):
    """Bytes available for new tensors on ``device`` now, or None when unknown.

    CUDA: the driver's free memory plus what torch's caching allocator holds unused.
    CPU: ``MemAvailable`` of /proc/meminfo (Linux), else the free physical pages.
    """
    device = torch.device(device)
    if device.type == "cuda":
        cached = torch.cuda.memory_reserved(device) - torch.cuda.memory_allocated(device)
        return torch.cuda.mem_get_info(device)[0] + cached
    if device.type != "cpu":
        return None
    try:
        with open("/proc/meminfo") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    try:
        return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, ValueError, OSError):
        return None


def working_blocks(method, n, options=None):
    """(n, k) blocks a method holds besides its output (Krylov: min(m_max, n) + 1)."""
    options = options or {}
    if method == "krylov":
        m_max = options.get("m_max") or (32 if options.get("orth") == "full" else 128)
        return min(int(m_max), n) + 1
    if method == "dense":
        return n  # the n × n exponential
    return _WORKING_BLOCKS.get(method, 4)


def format_bytes(count):
    """1.2 GB, 340 MB, 12 kB: decimal units, three significant digits at most."""
    for unit, size in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if count >= size:
            return f"{count / size:.3g} {unit}"
    return f"{count} B"


def check_solve_memory(n, k, n_times, dtype, device, *, method="krylov", options=None, limit=None):
    """Raise :class:`SolveMemoryError` when a solve will not fit; return the estimate in bytes.

    Parameters
    ----------
    n, k : int
        B is (n, k): rows (|V| for flowlines) and columns (3 coordinates).
    n_times : int
        Output times (samples per flowline).
    dtype, device
        Of the output and the basis.
    method, options
        The solver and its options (``m_max``, ``orth``), which size the working blocks.
    limit : int, optional
        A budget in bytes below what the device has (the command line's --max-memory).

    Raises
    ------
    SolveMemoryError
        The estimate exceeds ``AVAILABLE_SHARE`` of :func:`available_memory` or ``limit``;
        the message gives the estimate, what it is made of and how to lower it.
    """
    itemsize = torch.empty((), dtype=dtype).element_size()
    blocks = working_blocks(method, n, options)
    block = n * k * itemsize
    estimate = (n_times + blocks) * block
    if limit is None and estimate < SMALL_SOLVE:
        return estimate  # no system query on every small call (training loops)
    available = available_memory(device)
    budgets = [b for b in (limit, None if available is None else AVAILABLE_SHARE * available) if b is not None]
    budget = min(budgets, default=math.inf)
    if estimate > budget:
        where = f"the limit of {format_bytes(limit)}" if budget == limit else (
            f"the {format_bytes(available)} available on {torch.device(device)}")
        raise SolveMemoryError(
            f"this solve needs about {format_bytes(estimate)} ({n_times} output times x {n} x {k} "
            f"{str(dtype).replace('torch.', '')}: {format_bytes(n_times * block)}, plus {blocks} working blocks "
            f"({method}): {format_bytes(blocks * block)}), more than {where}: use fewer sample times"
            + (", float32" if dtype == torch.float64 else "")
            + (" or a smaller m_max" if method == "krylov" else "")
        )
    return estimate
