"""A as a linear operator that counts its products: sparse CSR, dense or matrix-free.

One call of :meth:`Operator.matmul` with an (n, k) block is one product, whatever k is.
A CSR A is applied with 32-bit indices where they fit, and a complex CSR as two real
ones (:class:`SplitComplexCSR`), the faster forms on the CPU.
"""
import torch

from ..sparse import coo_to_csr, csr_rows, csr_tensor, mm_into, unchecked_csr


class Operator:
    """``A`` as a linear operator that counts its products.

    One call of :meth:`matmul` with an (n, k) matrix is one product, whatever k is.

    Parameters
    ----------
    A : torch sparse CSR / COO tensor, dense tensor, or object with ``shape`` and ``matmul``/``@``
        COO input is converted to CSR once here.
    """

    def __init__(self, A):
        if isinstance(A, torch.Tensor):
            if A.layout != torch.strided and A.ndim != 2:
                raise ValueError(f"A must be a 2-D (square) matrix, got a sparse tensor of shape {tuple(A.shape)}")
            if A.layout == torch.sparse_coo:
                A = coo_to_csr(A)
                self.kind = "sparse"
            elif A.layout == torch.sparse_csr:
                self.kind = "sparse"
            elif A.layout == torch.strided:
                self.kind = "dense"
            else:
                raise TypeError(f"A has unsupported sparse layout {A.layout}; use CSR, COO or a dense tensor")
        elif type(A).__module__.startswith("numpy"):
            raise TypeError(
                "A must be a torch tensor (dense, sparse CSR or COO) or a linear operator; got a numpy "
                "array: convert it with torch.as_tensor"
            )
        elif hasattr(A, "shape") and (hasattr(A, "matmul") or hasattr(A, "__matmul__")):
            self.kind = "operator"
        else:
            raise TypeError(
                "A must be a torch tensor (dense, sparse CSR or COO) or a linear operator with "
                f"`.shape` and `matmul(X)` / `@`; got {type(A).__name__}"
            )
        shape = tuple(A.shape)
        if len(shape) != 2:
            raise ValueError(f"A must be 2-D, got shape {shape}")
        if shape[0] != shape[1]:
            raise ValueError(f"A must be square, got shape {shape}")
        self.A = A
        self.n = shape[0]
        self.dtype = getattr(A, "dtype", None)
        self.device = getattr(A, "device", None)
        self.matvecs = 0
        self.operand_dtype = None
        self.promoted_values = None
        self._product_matrix = None
        self._norm1 = None
        self._output_checked = False

    @property
    def product_matrix(self):
        """A in the form its products use (:func:`product_form` for a CSR A), built on first use.

        Lazily: a skew-Hermitian A's Lanczos recurrence applies iA instead (:meth:`rotated`).
        """
        if self._product_matrix is None:
            self._product_matrix = product_form(self.A) if self.kind == "sparse" else self.A
        return self._product_matrix

    def matmul(self, X):
        """A @ X for X of shape (n, k); counts one product."""
        self.matvecs += 1
        if self.kind == "operator":
            own = self.operand_dtype
            if own is None:
                return self._apply(X)
            if not own.is_complex:
                # A real operator on a complex block: real and imaginary parts as 2k real columns.
                n, k = X.shape
                real = self._apply(torch.view_as_real(X).reshape(n, 2 * k).to(own))
                return torch.view_as_complex(real.to(self.dtype.to_real()).reshape(n, k, 2).contiguous())
            return self._apply(X.to(own)).to(self.dtype)
        if isinstance(self.product_matrix, SplitComplexCSR):
            return self.product_matrix.mm(X)
        return self.product_matrix @ X

    def _apply(self, X):
        product = self.A.matmul(X) if hasattr(self.A, "matmul") else self.A @ X
        if not self._output_checked:
            _check_product(X, product)
            self._output_checked = True
        return product

    def promote(self, dtype):
        """Make A act in the complex ``dtype`` (differentiably for stored A).

        A stored A is converted; a matrix-free one keeps its own dtype, and a real one
        takes the real and imaginary parts of a complex block as separate columns.
        """
        if self.dtype == dtype:
            return
        if self.kind == "dense":
            self.A = self.A.to(dtype)
            self._product_matrix = None
        elif self.kind == "sparse":
            # torch's CSR .to() has no backward; rebuilding from the values keeps the pattern's gradient.
            # The promoted values, not A.values(), carry the gradient: a complex CSR's values
            # view has no real part for the backward of .to() to take.
            self.promoted_values = self.A.values().to(dtype)
            self.A = csr_tensor(self.A.crow_indices(), self.A.col_indices(), self.promoted_values, self.A.shape)
            self._product_matrix = None
        else:
            self.operand_dtype = self.dtype  # applied in its own dtype (see matmul)
        self.dtype = dtype

    def matmul_into(self, X, out):
        """``out`` ← A @ X for X and ``out`` of shape (n, k); counts one product.

        A stored A writes straight into ``out``: no new (n, k) buffer per product.
        """
        if self.kind == "operator":
            return out.copy_(self.matmul(X))
        self.matvecs += 1
        if isinstance(self.product_matrix, SplitComplexCSR):
            return self.product_matrix.mm(X, out=out)
        return mm_into(self.product_matrix, X, out)

    def rotated(self):
        """iA as an operator (``matmul_into``) whose products count on this one.

        For the Lanczos recurrence of a skew-Hermitian A, which runs on the Hermitian iA
        (:mod:`.lanczos`). A CSR A is rotated once, entry by entry: A = −iH with H real
        becomes the real H, one real product with the real view of the block (no complex
        multiply pass); a dense A is copied once as iA; a matrix-free A gets i·(A X).
        """
        return RotatedOperator(self)

    def values(self):
        """The stored entries (for finiteness checks), or None for a matrix-free operator."""
        if self.kind == "sparse":
            return self.A.values()
        if self.kind == "dense":
            return self.A
        return None

    def _coordinates(self):
        """(rows, cols, values) of the stored entries of a sparse CSR A."""
        crow = self.A.crow_indices()
        return csr_rows(crow), self.A.col_indices(), self.A.values()

    def trace(self):
        """tr(A) as a 0-d tensor, or None for a matrix-free operator."""
        if self.kind == "dense":
            return torch.diagonal(self.A).sum()
        if self.kind == "sparse":
            rows, cols, values = self._coordinates()
            return torch.where(rows == cols, values, torch.zeros_like(values)).sum()
        return None

    def norm1(self):
        """‖A‖₁ as a float, computed once (the dense method and its choice both read it); None if matrix-free."""
        if self._norm1 is None and self.kind != "operator":
            self._norm1 = float(self.shifted_norm1(0.0))
        return self._norm1

    def shifted_norm1(self, shift):
        """‖A − shift·I‖₁ (max column sum of |entries|) as a 0-d float64 tensor, None if matrix-free.

        Summed in float64: float32 entries near their largest value (1e37, with t = 1e-37)
        have column sums beyond float32's range.
        """
        if self.kind == "dense":
            shifted = self.A if shift == 0 else self.A - shift * torch.eye(self.n, dtype=self.A.dtype, device=self.A.device)
            if not self.n:
                return torch.zeros((), dtype=torch.float64, device=self.A.device)
            return shifted.abs().sum(0, dtype=torch.float64).max()
        if self.kind == "sparse":
            rows, cols, values = self._coordinates()
            on_diagonal = rows == cols
            shifted = torch.where(on_diagonal, values - shift, values).abs()
            column_sums = torch.zeros(self.n, dtype=torch.float64, device=values.device)
            column_sums.index_add_(0, cols, shifted.to(torch.float64))
            # Columns without a stored diagonal entry still carry |shift| on it (a float64
            # tensor: a Python float beside the scalar 0.0 would be made a float32 one).
            has_diagonal = torch.zeros(self.n, dtype=torch.bool, device=values.device)
            has_diagonal[cols[on_diagonal]] = True
            column_sums = column_sums + torch.where(has_diagonal, 0.0, column_sums.new_tensor(float(abs(shift))))
            return column_sums.max() if self.n else column_sums.new_zeros(())
        return None

    def to_dense(self):
        """A as a dense (n, n) tensor (a matrix-free operator is applied to the identity)."""
        if self.kind == "dense":
            return self.A
        if self.kind == "sparse":
            return self.A.to_dense()
        return self.matmul(torch.eye(self.n, dtype=self.dtype, device=self.device))


def _check_product(X, product):
    """A matrix-free A's product must be a tensor of X's shape, dtype and device (checked on its first product).

    A product of another shape would be broadcast into the basis, or cast on the way,
    without an error; the first product tells.
    """
    if not isinstance(product, torch.Tensor):
        raise TypeError(
            f"A (a matrix-free operator) returned a {type(product).__name__} from matmul; expected a torch.Tensor "
            f"of shape {tuple(X.shape)}"
        )
    for what, got, expected in (("shape", tuple(product.shape), tuple(X.shape)), ("dtype", product.dtype, X.dtype),
                                ("device", product.device, X.device)):
        if got != expected:
            raise ValueError(
                f"A (a matrix-free operator) returned a product of {what} {got} for X of shape {tuple(X.shape)}, "
                f"{X.dtype} on {X.device}; expected {expected}: A.matmul(X) must return A @ X, of X's shape, "
                "dtype and device"
            )


class RotatedOperator:
    """iA for an :class:`Operator` A (see :meth:`Operator.rotated`); products count on A."""

    def __init__(self, operator):
        self.operator = operator
        A = operator.A
        if operator.kind == "sparse":
            crow, col = product_indices(A)
            values = A.values().detach()
            if values.is_complex():
                # iA = −Im A + i Re A: the parts of the split taken directly, no complex multiply.
                self.matrix = SplitComplexCSR(crow, col, -values.imag, values.real, A.shape)
            else:
                self.matrix = SplitComplexCSR(crow, col, torch.zeros_like(values), values, A.shape)
        elif operator.kind == "dense":
            self.matrix = A.detach() * 1j
        else:
            self.matrix = None

    def matmul_into(self, X, out):
        """``out`` ← iA @ X for X and ``out`` of shape (n, k); counts one product of A."""
        if self.matrix is None:
            return out.copy_(self.operator.matmul(X)).mul_(1j)
        self.operator.matvecs += 1
        if isinstance(self.matrix, SplitComplexCSR):
            return self.matrix.mm(X, out=out)
        return torch.mm(self.matrix, X, out=out)


def product_indices(A):
    """(crow, col) of the CSR A, 32-bit where they fit.

    Sparse × dense products read an index per stored entry; 32-bit indices make them
    about 25% faster on the CPU (|V| = 163842, 3 columns: 1.9 ms instead of 2.5 ms).
    """
    if A.crow_indices().dtype == torch.int32 or max(A.shape[0], A.values().numel()) >= 2**31 - 1:
        return A.crow_indices(), A.col_indices()
    return A.crow_indices().to(torch.int32), A.col_indices().to(torch.int32)


def product_form(A):
    """The CSR A with 32-bit indices when they fit (:func:`product_indices`), detached: for
    products only. A complex A becomes a :class:`SplitComplexCSR`."""
    crow, col = product_indices(A)
    # detach() gives a strided view of the values, which has real and imaginary views.
    values = A.values().detach()
    if values.is_complex():
        return SplitComplexCSR(crow, col, values.real, values.imag, A.shape)
    return unchecked_csr(crow, col, values, A.shape)


class SplitComplexCSR:
    """A complex CSR as two real ones, A = A_re + i A_im (a part that is all zero is left out).

    ``real`` and ``imag`` are the parts' values (nnz,) on the pattern (crow, col).

    A X = A_re X + i A_im X, each a real sparse product with the (n, 2k) real view of X:
    torch's complex sparse × dense product is about 4× slower on the CPU (n = 65536, 5
    entries a row, one column: 9 ms against 2.3 ms for a real product with 2 columns).
    """

    def __init__(self, crow, col, real, imag, shape):
        self.parts = [
            (unchecked_csr(crow, col, part.contiguous(), shape), factor)
            for part, factor in ((real, 1), (imag, 1j))
            if bool(part.ne(0).any())
        ]

    def mm(self, X, out=None):
        """A @ X for a complex (n, k) X, into ``out`` (contiguous) when given."""
        n, k = X.shape
        if out is None:
            out = torch.empty((n, k), dtype=X.dtype, device=X.device)
        flat = torch.view_as_real(X).reshape(n, 2 * k)
        target = torch.view_as_real(out).view(n, 2 * k)
        if not self.parts:
            return out.zero_()
        (first, factor), rest = self.parts[0], self.parts[1:]
        mm_into(first, flat, target)
        if factor != 1:
            out.mul_(factor)
        for part, factor in rest:
            out.add_(torch.view_as_complex(torch.mm(part, flat).view(n, k, 2)), alpha=factor)
        return out
