"""Large CPU buffers on transparent huge pages, where Linux offers them for the asking.

A fresh CPU tensor costs one page fault per 4 KiB page when it is first written: about
4 µs each on the 2-core machines this was measured on, so 0.1 s for the (30, 163842, 3)
float64 samples of one flowline call (a fifth of the call) and about 1.5 s for the 1.9 GB
of samples at 2.6M vertices, every call, because a buffer that large goes back to the
system when it is freed. Where transparent huge pages are enabled in ``madvise`` mode (the
default of many distributions), advising a buffer ``MADV_HUGEPAGE`` before its first touch
turns those into 2 MiB faults, 512 times fewer (the 118 MB buffer: 150 ms → 30 ms to
allocate and fill).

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
