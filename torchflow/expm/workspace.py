"""A reusable buffer for the Krylov basis of :func:`~torchflow.expm.expm_multiply`.

On the CPU a fresh tensor of hundreds of MB costs a page fault per page on first touch:
about 45 ms for the 177 MB basis at |V| = 163842 (3 columns, 44 blocks), a fifth of a
whole call. Repeated calls (new fields in a training loop, benchmarks) therefore reuse one
buffer per (dtype, device): a call takes the pooled buffer if it is large enough, and
hands its buffer back when done, where the larger of the two is kept. The pool holds at
most one buffer per (dtype, device) between calls; :func:`release_workspace` frees them.
On CUDA the caching allocator does the same already and the pool changes nothing.
"""
import torch

_POOL = {}


def take(numel, dtype, device):
    """A 1-D buffer of at least ``numel`` elements, from the pool when it holds one large enough."""
    key = (dtype, torch.device(device))
    buffer = _POOL.pop(key, None)
    if buffer is not None and buffer.numel() >= numel:
        return buffer
    if buffer is not None:
        _POOL[key] = buffer
    return torch.empty(numel, dtype=dtype, device=device)


def give(buffer):
    """Return a buffer from :func:`take` to the pool (kept if larger than the pooled one)."""
    key = (buffer.dtype, buffer.device)
    held = _POOL.get(key)
    if held is None or held.numel() < buffer.numel():
        _POOL[key] = buffer


def release_workspace():
    """Free the pooled buffers (the memory of the largest basis used per dtype and device)."""
    _POOL.clear()
