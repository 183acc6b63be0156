"""Small helpers to build torch sparse CSR matrices from (row, col, value) triplets."""
import contextlib
import warnings

import torch

_CSR_NOTICE = "Sparse CSR tensor support is in beta"


@contextlib.contextmanager
def _without_csr_notice():
    """Silence torch's one-time notice that CSR support is beta, here only (not process-wide).

    The operations torchflow uses are stable; the host's own warning filters are left alone.
    """
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_CSR_NOTICE, category=UserWarning)
        yield


_notice_raised = False


def _without_first_notice(make):
    """``make()``, silencing torch's CSR beta notice on the first call only.

    torch raises the notice once per process, and entering ``warnings.catch_warnings`` resets
    Python's record of the warnings already shown: on every call it would make the host's
    once-per-place warnings (and torchflow's) repeat.
    """
    global _notice_raised
    if _notice_raised:
        return make()
    with _without_csr_notice():
        result = make()
    _notice_raised = True
    return result


def unchecked_csr(crow, col, values, shape):
    """``torch.sparse_csr_tensor`` of a pattern known to be valid: no invariant checks, no beta notice."""
    return _without_first_notice(lambda: torch.sparse_csr_tensor(crow, col, values, shape, check_invariants=False))


def mm_into(matrix, X, out):
    """``out`` ← ``matrix`` @ X (dense X and ``out``), written in place; returns ``out``.

    For a sparse CSR ``matrix`` as ``out.addmm_(matrix, X, beta=0)`` (bitwise the product):
    ``torch.mm(matrix, X, out=out)`` computes into a fresh buffer and copies it over, which at
    2.6M vertices (a 63 MB block) costs a page fault per 4 KiB and doubles the product's time
    (0.21 s against 0.095 s on one thread; 4.7 ms against 3.0 ms at 163842 vertices).
    ``beta=0`` ignores whatever ``out`` held, NaN included. Dense matrices: ``torch.mm``.
    """
    if matrix.layout == torch.sparse_csr:
        return out.addmm_(matrix, X, beta=0)
    return torch.mm(matrix, X, out=out)


def coo_to_csr(matrix):
    """A sparse COO tensor as CSR (duplicates summed)."""
    return _without_first_notice(lambda: matrix.coalesce().to_sparse_csr())


class _CSRFromValues(torch.autograd.Function):
    """A CSR matrix from its values on a fixed pattern; the gradient stays on the pattern."""

    @staticmethod
    def forward(ctx, values, crow, col, shape):
        ctx.save_for_backward(crow, col)
        return unchecked_csr(crow, col, values, shape)

    @staticmethod
    def backward(ctx, grad):
        crow, col = ctx.saved_tensors
        same_pattern = grad.layout == torch.sparse_csr and torch.equal(grad.crow_indices(), crow)
        if same_pattern and torch.equal(grad.col_indices(), col):
            return grad.values(), None, None, None
        return grad.to_dense()[csr_rows(crow), col], None, None, None


def csr_rows(crow):
    """(nnz,) long: the row of every stored entry of a CSR with row pointers ``crow`` (|rows| + 1,)."""
    return torch.repeat_interleave(torch.arange(len(crow) - 1, device=crow.device), (crow[1:] - crow[:-1]).long())


def csr_tensor(crow, col, values, shape):
    """``torch.sparse_csr_tensor(crow, col, values, shape)`` whose gradient reaches ``values`` on the pattern.

    torch's own constructor differentiates through a dense n × n matrix (sparse_mask and
    to_dense in its backward), which does not fit in memory for a mesh; here a gradient
    arriving as a CSR on the same pattern (from ``A.values()``, e.g. in
    :func:`torchflow.expm_multiply`) costs O(nnz). Other gradients are gathered on the pattern.

    Parameters
    ----------
    crow : (n_rows + 1,) int64 tensor
    col : (nnz,) int64 tensor, sorted within each row, no duplicates (not checked)
    values : (nnz,) float tensor, may require grad
    shape : (n_rows, n_cols)
    """
    return _CSRFromValues.apply(values, crow, col, tuple(shape))


def csr_from_triplets(rows, cols, values, shape):
    """Sum duplicate (row, col) entries and return a ``torch.sparse_csr`` tensor of ``shape``.

    ``values`` may require grad; the result is differentiable with respect to it.
    """
    return coo_to_csr(torch.sparse_coo_tensor(torch.stack([rows, cols]), values, shape, check_invariants=False))


def block_diagonal_csr(blocks):
    """(m, r, c) dense blocks → sparse CSR of shape (m·r, m·c), block i at rows i·r…, cols i·c…."""
    m, r, c = blocks.shape
    block = torch.arange(m, device=blocks.device).view(m, 1, 1)
    cols = (block * c + torch.arange(c, device=blocks.device).view(1, 1, c)).expand(m, r, c)
    crow = torch.arange(0, m * r * c + 1, c, device=blocks.device)
    return unchecked_csr(crow, cols.reshape(-1), blocks.reshape(-1), (m * r, m * c))


def diagonal_csr(diagonal):
    """(n,) → sparse CSR n×n diagonal matrix."""
    n = diagonal.shape[0]
    index = torch.arange(n + 1, device=diagonal.device)
    return unchecked_csr(index, index[:-1], diagonal, (n, n))


def face_corner_csr(faces, values, n_vertices, *, transpose=False):
    """Assemble per-face, per-corner 3-vectors into a 3|F|×|V| sparse CSR matrix.

    ``values[f, a, c]`` goes to row 3f + c (face-major) and column ``faces[f, a]``;
    with ``transpose=True`` the |V|×3|F| transpose is built instead.
    """
    n_faces = faces.shape[0]
    face_rows = 3 * torch.arange(n_faces, device=faces.device).view(-1, 1, 1) + torch.arange(3, device=faces.device).view(1, 1, 3)
    face_rows = face_rows.expand(n_faces, 3, 3).reshape(-1)
    vertex_cols = faces.view(n_faces, 3, 1).expand(n_faces, 3, 3).reshape(-1)
    if transpose:
        return csr_from_triplets(vertex_cols, face_rows, values.reshape(-1), (n_vertices, 3 * n_faces))
    return csr_from_triplets(face_rows, vertex_cols, values.reshape(-1), (3 * n_faces, n_vertices))


def to_scipy(matrix):
    """A torch sparse CSR matrix as a ``scipy.sparse.csr_matrix`` on the CPU (for precomputation)."""
    import scipy.sparse

    matrix = matrix.detach().cpu()
    return scipy.sparse.csr_matrix(
        (matrix.values().numpy(), matrix.col_indices().numpy(), matrix.crow_indices().numpy()), shape=matrix.shape
    )
