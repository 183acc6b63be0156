"""What ``expm_multiply`` keeps between calls: pooled buffers and the last transposed pattern.

On the CPU a fresh tensor of hundreds of MB costs a page fault per page on first touch:
about 45 ms for the 177 MB basis at |V| = 163842 (3 columns, 44 blocks), a fifth of a
whole call. New buffers are plain ``torch.empty`` (4 KiB pages), not advised onto huge
pages as :mod:`torchflow._pages` does for the setup's: a block is first written by the
sparse product on all threads, and on huge pages the first call took 0.47 s against
0.39 s at 163842 vertices (fresh processes, four pairs; benchmarks/RESULTS.md, tenth
session). Repeated calls (new fields in a training loop, benchmarks) and the adjoint
(which needs a forward basis, a λ basis and an accumulator of the same size at once)
therefore reuse buffers: a call takes the smallest pooled buffer that is large enough,
or a new one, and hands it back when done. (On an empty pool a sweep's first basis is
built in the output rows it will fill, and takes a buffer only if it outgrows them: see
:func:`torchflow.expm.krylov._output_rows_for_basis`.) The pool keeps at most ``CAPACITY`` buffers
per (dtype, device) between calls, the largest ones; :func:`release_workspace` frees
them. On CUDA the caching allocator does the same already and the pool changes nothing.

The adjoint of a CSR A needs the pattern of Aᵀ; a training loop or a benchmark calls
again with new values on the same pattern (``CovariantDerivative`` reuses its indices),
so the last pattern's transpose is kept too (:func:`for_pattern`), and a hit, checked by
comparing the indices, turns a sort into one gather. :func:`release_workspace` drops
everything kept here (a mesh's own operators are kept on the mesh, ``TriMesh.cache``).
"""
import torch

CAPACITY = 3
_POOL = {}
_PATTERN = {}


def take(numel, dtype, device, replace=False):
    """A 1-D buffer of at least ``numel`` elements, from the pool when it holds one large enough.

    ``replace``: when none is large enough, first free the largest pooled buffer (too
    small for this call). The adjoint's Chebyshev blocks outgrow the forward's Krylov
    basis, which the pool holds at that point: replaced, one buffer serves both from the
    next call on, instead of two being kept.
    """
    held = _POOL.get((dtype, torch.device(device)), [])
    fitting = [i for i, buffer in enumerate(held) if buffer.numel() >= numel]
    if fitting:
        return held.pop(min(fitting, key=lambda i: held[i].numel()))
    if replace and held:
        held.pop(max(range(len(held)), key=lambda i: held[i].numel()))
    return torch.empty(numel, dtype=dtype, device=device)


def give(buffer):
    """Return a buffer from :func:`take` to the pool, which keeps its ``CAPACITY`` largest."""
    held = _POOL.setdefault((buffer.dtype, buffer.device), [])
    held.append(buffer)
    held.sort(key=torch.Tensor.numel, reverse=True)
    del held[CAPACITY:]


def largest_pooled_bytes(dtype, device) -> int:
    """Bytes of the largest pooled buffer of this dtype and device (0 if none).

    Memory a call may count as its own besides what the system reports free: the pool hands
    that buffer to the next call that fits in it.
    """
    held = _POOL.get((dtype, torch.device(device)), [])
    return max((buffer.numel() * buffer.element_size() for buffer in held), default=0)


def for_pattern(crow, col, build):
    """``build()`` for the CSR pattern (crow, col), or what it gave last time for the same pattern."""
    last = _PATTERN.get("last")
    if not (
        last is not None and last[0].shape == crow.shape and last[1].shape == col.shape
        and last[0].device == crow.device and torch.equal(last[0], crow) and torch.equal(last[1], col)
    ):
        last = _PATTERN["last"] = (crow, col, build())
    return last[2]


def release_workspace():
    """Free the pooled buffers and the kept pattern."""
    _POOL.clear()
    _PATTERN.clear()
