"""Memory the Krylov basis may take: what the device has free, and the basis size that fits.

The basis of :func:`~torchflow.expm.krylov.expm_multiply_krylov` is (m + 1) blocks of n × k
elements; at |V| = 2621442, k = 3 and m = 84 that is 5.3 GB in float64, more than the
flow's output. :func:`basis_size` caps m by a byte budget; the stepper then takes shorter
steps on the smaller basis.
"""
import os

import torch

#: Fraction of the available memory the basis may take under ``max_memory="auto"``.
AUTO_FRACTION = 0.125
#: Fewest blocks a memory budget may leave (below that, steps become too short to pay).
MIN_BLOCKS = 8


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
        Byte budget for the m + 1 blocks; ``"auto"``: :data:`AUTO_FRACTION` of
        :func:`available_memory`; None: unlimited. A budget never goes below
        :data:`MIN_BLOCKS` blocks.
    """
    size, reason = min(m_max, n), f"m_max = {m_max}" if m_max <= n else f"n = {n} (the whole space)"
    if max_memory is None:
        return size, reason
    if max_memory == "auto":
        budget, source = AUTO_FRACTION * available_memory(device), f"{AUTO_FRACTION:g} of the available memory"
    elif isinstance(max_memory, (int, float)) and not isinstance(max_memory, bool) and max_memory > 0:
        budget, source = float(max_memory), "max_memory"
    else:
        raise ValueError(f"max_memory must be a positive number of bytes, 'auto' or None, got {max_memory!r}")
    block = n * k * torch.empty((), dtype=dtype).element_size()
    fitting = max(MIN_BLOCKS, int(budget // block) - 1)
    if fitting < size:
        return fitting, (
            f"memory: {source} is {_gigabytes(budget)}, room for {fitting + 1} blocks of {_gigabytes(block)} "
            f"(m_max {m_max} would need {_gigabytes((min(m_max, n) + 1) * block)})"
        )
    return size, reason
