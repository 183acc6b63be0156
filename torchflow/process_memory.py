"""Let the process keep the memory it frees, for its next large tensors: an opt-in setting.

glibc's ``malloc`` serves every request above 32 MiB with a mapping of its own and unmaps
it on free, so the next large tensor of the same size starts on pages the system must
fault in and zero again. At millions of vertices the setup (validation, fields, the D_v
pattern) allocates and frees several GB that way, and on this project's VMs, whose
balloon hands freed memory back to the host, a fresh page costs about 1 s per GB when a
kernel first writes it: a sparse product of D_v into a fresh (|V|, 3) output took 131–135 ms
against 57–65 ms into a reused one at 2621442 vertices.

:func:`keep_freed_memory` sets two ``mallopt`` parameters: ``M_MMAP_MAX`` 0 (every block
comes from the heap, so freed ones are reused) and ``M_TRIM_THRESHOLD`` 2³¹ − 1 (the heap
gives back only the free memory above 2 GiB at its top). At 2621442 vertices (icosphere(9),
bench_scale, three pairs of processes; benchmarks/RESULTS.md, eleventh session) the whole
job then page-faulted 1.24–1.35 million times against 1.94–1.97 million, and its setup
stages (validation, field, pattern, D_v) took 5.7 s against 7.6 s (medians), and in a faster
spell of the host the whole job 13.7–16.6 s (median 14.6) against 15.9–17.1 s (16.4). The first
exponential gained nothing: its Krylov basis and samples, one block of GBs each, are new
memory either way. With ``THP_MEM_ALLOC_ENABLE=1`` as well (the ``torchflow`` program's
setting) the whole job took 15.0–15.6 s against 14.0–22.6 s (medians 15.3 and 16.7).

The price: memory the process frees stays with it until it exits, and blocks split by
smaller allocations leave holes, so the peak rises: 7.3–7.6 GB against 7.1 GB for that job,
and 9.2–9.7 GB against 7.4 GB after three more ``flowlines`` calls on the mesh (likely
because smaller allocations split the 1.9 GB the samples of one call freed, which the next
call's then did not fit). It suits a process that runs one large job
and exits, not a training loop.

It changes the whole process's allocator, like ``torch.set_num_threads`` its threads, so
torchflow never calls it for its host; the ``torchflow`` program does for its own process.
"""
import ctypes
import sys

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_INT_MAX = 2**31 - 1


def keep_freed_memory() -> bool:
    """Keep freed memory in this process for its later allocations (see the module notes).

    For the rest of the process: there is no undo. Call it first thing in a script that
    runs one large job and exits.

    Returns
    -------
    bool
        True when the allocator took the setting (Linux with glibc); False elsewhere (macOS,
        Windows, musl), where it changes nothing.
    """
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None)
        libc.gnu_get_libc_version  # glibc only: musl's mallopt accepts every call and does nothing
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    mallopt.restype = ctypes.c_int
    return bool(mallopt(_M_MMAP_MAX, 0)) and bool(mallopt(_M_TRIM_THRESHOLD, _INT_MAX))
