r"""A 2-D Schrödinger wave packet in a harmonic trap: ψ(t) = exp(−i t H) ψ₀ by torchflow and by scipy.

    i ∂ψ/∂t = H ψ,   H = −Δ_h + ω² |x|²   on [−½, ½]², Dirichlet, 256 × 256 interior points,

with the 5-point Laplacian Δ_h (h = 1/257): A = −iH is a complex CSR, skew-Hermitian,
‖tA‖₁ ≈ 548 at t = 1e-3, so exp(tA) is unitary and ‖ψ(t)‖ = ‖ψ₀‖. torchflow finds that
structure (``structure="auto"``) and runs the Lanczos recurrence on the real H (the work
column says which recurrence ran; ``--structure general`` runs Arnoldi). ψ₀ is a Gaussian
packet moving to the upper right; 30 frames on t ∈ [0, 1e-3] in one call. Printed: the
time of torchflow (default tol 1e-8 and tol 1e-12) and of scipy's ``expm_multiply``
(medians of ``--repeats``), each one's error against a tol-1e-13 torchflow reference
(Arnoldi's recurrence; cross-checked against scipy), and the norm drift max_t |‖ψ(t)‖/‖ψ₀‖ − 1|. Writes the
frames |ψ|² as one PNG.

    python examples/schrodinger.py [--grid 256] [--repeats 3] [--threads 1] [--structure auto] [--out examples/out]
"""
import argparse
import os
import statistics
import time
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

import torchflow as tf

FRAMES = 30
T_END = 1e-3
OMEGA = 200.0


def hamiltonian(grid):
    """H = −Δ_h + ω²|x|² on the grid × grid interior points of [−½, ½]² (scipy CSR) and the coordinates."""
    h = 1.0 / (grid + 1)
    x = -0.5 + h * np.arange(1, grid + 1)
    second = scipy.sparse.diags([np.ones(grid - 1), -2 * np.ones(grid), np.ones(grid - 1)], [-1, 0, 1]) / h**2
    eye = scipy.sparse.identity(grid)
    laplacian = scipy.sparse.kron(second, eye) + scipy.sparse.kron(eye, second)
    X, Y = np.meshgrid(x, x, indexing="ij")
    potential = OMEGA**2 * (X**2 + Y**2)
    return (-laplacian + scipy.sparse.diags(potential.ravel())).tocsr(), X, Y


def packet(X, Y):
    """A normalised Gaussian at (−0.15, −0.1), width 0.04, momentum (120, 90)."""
    psi = np.exp(-((X + 0.15) ** 2 + (Y + 0.1) ** 2) / (2 * 0.04**2)) * np.exp(1j * (120 * X + 90 * Y))
    return (psi / np.linalg.norm(psi)).ravel()


def to_torch(A):
    A = A.tocsr()
    A.sort_indices()
    return tf.sparse.csr_tensor(
        torch.from_numpy(A.indptr.astype(np.int64)), torch.from_numpy(A.indices.astype(np.int64)),
        torch.from_numpy(A.data), A.shape,
    )


def timed(run, repeats):
    seconds, output = [], None
    for _ in range(repeats):
        start = time.perf_counter()
        output = run()
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds), output


def relative_error(psi, reference):
    """max over frames of ‖ψ − ψ_ref‖ / ‖ψ₀‖ (‖ψ₀‖ = 1)."""
    return float(np.abs(np.linalg.norm(psi - reference, axis=1)).max())


def drift(psi):
    return float(np.abs(np.linalg.norm(psi, axis=1) - 1).max())


def save_frames(frames, path, shape):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    columns = 6
    rows = -(-len(frames) // columns)
    figure, axes = plt.subplots(rows, columns, figsize=(2 * columns, 2 * rows))
    times = np.linspace(0, T_END, len(frames))
    for axis in axes.flat:
        axis.set_axis_off()
    for axis, frame, t in zip(axes.flat, frames, times):
        axis.imshow(np.abs(frame.reshape(shape).T) ** 2, origin="lower", cmap="magma", extent=(-0.5, 0.5, -0.5, 0.5))
        axis.set_title(f"t = {t * 1e3:.2f}e-3", fontsize=8)
    figure.suptitle("|ψ(t)|², 2-D harmonic trap, exp(−itH)ψ₀ by torchflow.expm_multiply", fontsize=10)
    figure.tight_layout()
    temporary = path.with_name(path.name + ".tmp.png")
    figure.savefig(temporary, dpi=80)
    plt.close(figure)
    os.replace(temporary, path)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--grid", type=int, default=256)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--no-scipy", action="store_true", help="skip the scipy timing (slow)")
    parser.add_argument(
        "--threads", type=int, default=None,
        help="torch threads (default: torch's own); on a machine shared with other jobs 1 avoids oversubscription",
    )
    parser.add_argument(
        "--structure", default="auto", choices=["auto", "general", "hermitian", "skew-hermitian"],
        help="structure= of expm_multiply (auto: Lanczos for this skew-Hermitian A; general: Arnoldi)",
    )
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.threads:
        torch.set_num_threads(args.threads)

    H, X, Y = hamiltonian(args.grid)
    A_scipy = (-1j * H).tocsr()
    A = to_torch(A_scipy)
    psi0 = packet(X, Y)
    B = torch.from_numpy(psi0)
    times = torch.linspace(0, T_END, FRAMES, dtype=torch.float64)
    norm = float(abs(A_scipy).sum(0).max())
    print(
        f"n = {A.shape[0]}, nnz = {A_scipy.nnz}, ‖tA‖₁ = {T_END * norm:.0f} at t = {T_END:g}, {FRAMES} frames, "
        f"{torch.get_num_threads()} torch thread(s)"
    )

    # The reference runs Arnoldi's recurrence, independent of the Lanczos runs it judges.
    reference = tf.expm_multiply(A, B, times, tol=1e-13, structure="general").numpy()
    rows = []
    for tol in (1e-8, 1e-12):
        seconds, (psi, info) = timed(
            lambda: tf.expm_multiply(A, B, times, tol=tol, structure=args.structure, return_info=True), args.repeats
        )
        psi = psi.numpy()
        rows.append((f"torchflow krylov tol={tol:g}", seconds, relative_error(psi, reference), drift(psi),
                     f"{info.matvecs} products, {info.accepted_steps} steps, {info.recurrence}"))
    if not args.no_scipy:
        def scipy_run():
            return scipy.sparse.linalg.expm_multiply(A_scipy, psi0, start=0, stop=T_END, num=FRAMES, endpoint=True)

        seconds, psi = timed(scipy_run, args.repeats)
        rows.append(("scipy expm_multiply", seconds, relative_error(psi, reference), drift(psi), ""))
    print("| method | time (s, median) | error vs reference | norm drift | work |")
    print("|---|---|---|---|---|")
    for name, seconds, error, norm_drift, work in rows:
        print(f"| {name} | {seconds:.3f} | {error:.1e} | {norm_drift:.1e} | {work} |")
    if not args.no_scipy:
        scipy_seconds = rows[-1][1]
        for name, seconds, error, *_ in rows[:-1]:
            print(f"scipy / {name}: {scipy_seconds / seconds:.1f}x (error {error:.1e} vs scipy's {rows[-1][2]:.1e})")
    path = args.out / "schrodinger.png"
    save_frames(reference, path, (args.grid, args.grid))
    print(f"frames: {path}")
    return rows


if __name__ == "__main__":
    main()
