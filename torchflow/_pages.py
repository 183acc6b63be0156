"""Large CPU buffers on transparent huge pages, where Linux offers them for the asking.

A fresh CPU tensor costs one page fault per 4 KiB page when it is first written, every
time, because a buffer of more than a few MB goes back to the system when it is freed.
Where transparent huge pages are enabled in ``madvise`` mode (the default of many
distributions), advising a buffer ``MADV_HUGEPAGE`` before its first touch turns those
into 2 MiB faults, 512 times fewer. The setup's buffers (validation, the edge table, the
face gradients) use it: at 2.6M vertices the D_v pattern stage took 1.3–1.6 s against
2.3–2.4 s on 4 KiB pages (two pairs of fresh processes). The exponential's basis and
samples do not: they are first written by the sparse and dense products on all threads,
and there huge pages were slower (see :mod:`torchflow.expm.workspace`). Which wins depends on the host: on a VM whose
balloon reports freed memory to the host, a fresh huge page is a host fault too (126 MB
filled: 122 ms on huge pages against 42 ms on 4 KiB pages after the 2 s reporting delay,
18 against 32 ms when refilled at once); benchmarks/RESULTS.md, tenth session.

The advice concerns the buffer alone: no process-wide setting changes. Anywhere else
(other systems, THP ``always`` or ``never``, CUDA, small buffers) :func:`empty` is
``torch.empty``.
"""
import ctypes
import sys

import torch

_HUGE_PAGE = 2 << 20
_MADV_HUGEPAGE = 14
#: Smaller buffers are left alone: a 2 MiB page at each end is lost to alignment anyway.
MIN_BYTES = 4 * _HUGE_PAGE
_MADVISE = None


def _madvise():
    """libc's ``madvise``, or None where advising huge pages has no use or no meaning."""
    global _MADVISE
    if _MADVISE is None:
        _MADVISE = False
        if sys.platform.startswith("linux"):
            try:
                with open("/sys/kernel/mm/transparent_hugepage/enabled") as mode:
                    asked_for = "[madvise]" in mode.read()
                if asked_for:
                    function = ctypes.CDLL(None, use_errno=True).madvise
                    function.argtypes = [ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int]
                    function.restype = ctypes.c_int
                    _MADVISE = function
            except (OSError, AttributeError):
                pass
    return _MADVISE or None


def empty(shape, *, dtype, device):
    """``torch.empty(shape, dtype=dtype, device=device)``, on huge pages where that pays (see the module)."""
    tensor = torch.empty(shape, dtype=dtype, device=device)
    size = tensor.numel() * tensor.element_size()
    if tensor.device.type != "cpu" or size < MIN_BYTES:
        return tensor
    madvise = _madvise()
    if madvise is not None:
        start = tensor.data_ptr()
        first = -(-start // _HUGE_PAGE) * _HUGE_PAGE
        last = (start + size) // _HUGE_PAGE * _HUGE_PAGE
        if last > first:
            # Advice only: a refusal (an old kernel, a locked-down container) leaves 4 KiB pages.
            madvise(first, last - first, _MADV_HUGEPAGE)
    return tensor
