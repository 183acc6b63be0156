"""Reusable buffers for the Krylov bases of :func:`~torchflow.expm.expm_multiply`.

On the CPU a fresh tensor of hundreds of MB costs a page fault per page on first touch:
about 45 ms for the 177 MB basis at |V| = 163842 (3 columns, 44 blocks), a fifth of a
whole call. Repeated calls (new fields in a training loop, benchmarks) and the adjoint
(which needs a forward basis, a λ basis and an accumulator of the same size at once)
therefore reuse buffers: a call takes the smallest pooled buffer that is large enough,
or a new one, and hands it back when done. The pool keeps at most ``CAPACITY`` buffers
per (dtype, device) between calls, the largest ones; :func:`release_workspace` frees
them. On CUDA the caching allocator does the same already and the pool changes nothing.
"""
import torch

CAPACITY = 3
_POOL = {}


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


def release_workspace():
    """Free the pooled buffers."""
    _POOL.clear()
