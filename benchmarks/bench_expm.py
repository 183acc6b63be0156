"""Work–precision benchmark of torchflow.expm_multiply on covariant derivatives D_v.

X(t_i) = exp(t_i D_v) X for the vertex positions X (3 columns), v = β grad Z normalised
to area-weighted mean norm 1, 30 equally spaced times on [0, 0.2 r_M].  Methods:
torchflow krylov and taylor at several tolerances, scipy ``expm_multiply`` (float64),
torchdiffeq dopri5 (several rtol) and rk4 (several fixed steps).  Error: largest
relative column error max_{i,c} ‖X̃_c(t_i) − X_c(t_i)‖ / max_i ‖X_c(t_i)‖ against a
reference = krylov at tol 1e-13 with full orthogonalisation in float64, cross-checked
against scipy's expm_multiply (the discrepancy is printed with the table).

The complex row (``--dtypes complex128``): A = e^{iπ/4} D_v (a complex, non-normal CSR),
B = X, against its own tol-1e-13 reference; scipy runs on the same complex matrix.

Timing: median of ``--repeats`` runs (default 3), wall clock, one process.  Memory:
the Krylov basis size is reported analytically, (m_max_used + 1)·n·k·bytes: torch's
allocations are not seen by tracemalloc and ru_maxrss only ever grows.

Usage::

    python benchmarks/bench_expm.py [--sizes 2562 163842 ...] [--meshes teddy.off frog.obj]
                                    [--quick] [--repeats 3] [--out benchmarks/out]
"""
import argparse
import datetime
import os
import sys

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

sys.path[:0] = [os.path.dirname(os.path.dirname(os.path.abspath(__file__))), os.path.dirname(os.path.abspath(__file__))]
import torchflow  # noqa: E402
from torchflow import fields  # noqa: E402
from torchflow.expm import expm_multiply  # noqa: E402
from torchflow.sparse import to_scipy, unchecked_csr  # noqa: E402

from experiments.common import median_time  # noqa: E402

SHARED_MESHES = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "meshes")
ICOSPHERE_SUBDIVISIONS = {642: 3, 2562: 4, 10242: 5, 40962: 6, 163842: 7, 655362: 8}
N_TIMES = 30
FLOW_TIME = 0.2  # in units of r_M


def covariant_derivative_problem(vertices, faces, dtype=torch.float64):
    """(D_v as torch CSR, X = vertex positions (n, 3), r_M) for v = β grad Z (normalized)."""
    mesh = torchflow.TriMesh(
        torch.from_numpy(np.asarray(vertices, dtype=np.float64)), torch.from_numpy(np.asarray(faces, dtype=np.int64)),
        validate=False,
    )
    v = fields.normalize(mesh, fields.gradient(mesh, mesh.vertices[:, 2].contiguous()))[0]
    matrix = torchflow.covariant_derivative(mesh, v).to(dtype)
    return matrix, mesh.vertices.to(dtype), mesh.characteristic_length


ROTATION = complex(np.exp(1j * np.pi / 4))


def _rotated(matrix):
    """e^{iπ/4} D_v as a complex CSR: the complex case of the work–precision table."""
    return unchecked_csr(
        matrix.crow_indices(), matrix.col_indices(), matrix.values().to(torch.complex128) * ROTATION, matrix.shape
    )


def load_case(name):
    """(label, vertices, faces) of an icosphere size (int) or a shared mesh file name."""
    import trimesh

    if isinstance(name, int):
        mesh = trimesh.creation.icosphere(subdivisions=ICOSPHERE_SUBDIVISIONS[name])
        return f"icosphere {name}", mesh.vertices, mesh.faces
    mesh = trimesh.load(os.path.join(SHARED_MESHES, name), process=False)
    return f"{name} ({len(mesh.vertices)})", mesh.vertices, mesh.faces


def relative_error(X, reference):
    """max_{i,c} ‖X_c(t_i) − ref_c(t_i)‖ / max_i ‖ref_c(t_i)‖ for (T, n, k) arrays."""
    difference = np.linalg.norm(np.asarray(X).astype(reference.dtype) - reference, axis=1)
    return float((difference / np.linalg.norm(reference, axis=1).max(0)).max())


def method_runs(matrix, X, times, dtype, quick):
    """(label, run) pairs; run() returns (result as numpy (T, n, 3), products, memory note)."""
    A = _rotated(matrix) if dtype.is_complex else matrix.to(dtype)
    B = X.to(dtype)
    t = times.to(dtype.to_real())
    span = float(times[-1])
    double = dtype in (torch.float64, torch.complex128)
    tols = [1e-5] if quick else ([1e-4, 1e-6, 1e-8, 1e-10] if double else [1e-3, 1e-5])
    runs = []

    def torchflow_run(method, **options):
        def run():
            result, info = expm_multiply(A, B, t, method=method, return_info=True, **options)
            basis = ""
            if info.krylov_sizes:
                bytes_ = (max(info.krylov_sizes) + 1) * B.shape[0] * B.shape[1] * B.element_size()
                basis = f"basis {bytes_ / 2**20:.0f} MiB"
            return result.numpy(), info.matvecs, basis

        return run

    for tol in tols:
        runs.append((f"krylov tol={tol:g}", torchflow_run("krylov", tol=tol)))
    for tol in tols[-2:]:
        runs.append((f"taylor tol={tol:g}", torchflow_run("taylor", tol=tol)))
    ode_rtols = [1e-5] if quick else ([1e-5, 1e-7, 1e-9, 1e-10] if double else [1e-3, 1e-5])
    for rtol in ode_rtols:
        atol = rtol * float(B.abs().max())
        runs.append((f"dopri5 rtol={rtol:g}", torchflow_run("ode", rtol=rtol, atol=atol)))
    for steps in [60] if quick else [120, 480]:
        options = {"ode_method": "rk4", "ode_options": {"step_size": span / steps}}
        runs.append((f"rk4 {steps} steps", torchflow_run("ode", **options)))
    if double:
        scipy_matrix = to_scipy(A if A.dtype.is_complex else A.to(torch.float64))

        def scipy_run():
            result = scipy.sparse.linalg.expm_multiply(
                scipy_matrix, X.numpy(), start=0.0, stop=span, num=len(times), endpoint=True
            )
            return result, None, ""

        runs.append(("scipy expm_multiply", scipy_run))
    return runs


def benchmark_case(name, dtypes, repeats, quick):
    """Rows of the work–precision table for one mesh."""
    label, vertices, faces = load_case(name)
    matrix, X, radius = covariant_derivative_problem(vertices, faces)
    times = torch.linspace(0, FLOW_TIME * radius, N_TIMES, dtype=torch.float64)
    reference = expm_multiply(matrix, X, times, tol=1e-13, orth="full").numpy()
    rows = []
    if any(dtype.is_complex for dtype in dtypes):
        rotated_reference = expm_multiply(_rotated(matrix), X.to(torch.complex128), times, tol=1e-13, orth="full")
    for dtype in dtypes:
        target = rotated_reference.numpy() if dtype.is_complex else reference
        for method, run in method_runs(matrix, X, times, dtype, quick):
            try:
                seconds, (result, products, memory) = median_time(run, repeats)
            except RuntimeError as failure:
                # A solver that gives up (torchdiffeq's step-size underflow) is a result too.
                rows.append({"mesh": label, "n": X.shape[0], "dtype": str(dtype).replace("torch.", ""), "method": method,
                             "seconds": float("nan"), "error": float("nan"), "products": None,
                             "memory": f"failed: {str(failure).split(':')[0]}"})
                print(_format_row(rows[-1]), flush=True)
                continue
            rows.append(
                {
                    "mesh": label,
                    "n": X.shape[0],
                    "dtype": str(dtype).replace("torch.", ""),
                    "method": method,
                    "seconds": seconds,
                    "error": relative_error(result, target),
                    "products": products,
                    "memory": memory,
                }
            )
            print(_format_row(rows[-1]), flush=True)
    return rows


def _format_row(row):
    products = "" if row["products"] is None else str(row["products"])
    return (
        f"| {row['mesh']} | {row['dtype']} | {row['method']} | {row['seconds']:.3f} | "
        f"{row['error']:.1e} | {products} | {row['memory']} |"
    )


def markdown_table(rows):
    header = "| mesh | dtype | method | time (s, median) | rel. error | products | Krylov basis |\n"
    header += "|---|---|---|---|---|---|---|\n"
    return header + "\n".join(_format_row(row) for row in rows) + "\n"


def speedups(rows):
    """Per mesh (float64): scipy time and dopri5-at-matched-accuracy time over krylov tol 1e-8."""
    lines = []
    for mesh in dict.fromkeys(row["mesh"] for row in rows):
        case = {r["method"]: r for r in rows if r["mesh"] == mesh and r["dtype"] == "float64"}
        krylov = case.get("krylov tol=1e-08")
        if not krylov:
            continue
        parts = [f"{mesh}: krylov tol=1e-8 {krylov['seconds']:.3f} s (error {krylov['error']:.1e})"]
        if "scipy expm_multiply" in case:
            parts.append(f"scipy/krylov = {case['scipy expm_multiply']['seconds'] / krylov['seconds']:.1f}x")
        matched = [r for m, r in case.items() if m.startswith("dopri5") and r["error"] <= max(krylov["error"], 1e-8)]
        if matched:
            best = min(matched, key=lambda r: r["seconds"])
            parts.append(f"{best['method']} (error {best['error']:.1e})/krylov = {best['seconds'] / krylov['seconds']:.1f}x")
        lines.append("- " + ", ".join(parts))
    return "\n".join(lines) + "\n"


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cases = list(dict.fromkeys((row["mesh"], row["dtype"]) for row in rows))
    columns = min(4, len(cases))
    lines = -(-len(cases) // columns)
    figure, axes = plt.subplots(lines, columns, figsize=(4.5 * columns, 3.6 * lines), squeeze=False)
    for axis in axes.flat[len(cases):]:
        axis.set_visible(False)
    for axis, (mesh, dtype) in zip(axes.flat, cases):
        families = {}
        for row in rows:
            if (row["mesh"], row["dtype"]) == (mesh, dtype):
                families.setdefault(row["method"].split()[0], []).append(row)
        for family, points in families.items():
            axis.loglog(
                [max(p["error"], 1e-17) for p in points], [p["seconds"] for p in points], "o-", label=family
            )
        axis.set_title(f"{mesh}, {dtype}", fontsize=9)
        axis.set_xlabel("relative error")
        axis.set_ylabel("time (s)")
        axis.legend(fontsize=7)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--sizes", type=int, nargs="*", default=[2562, 10242, 40962, 163842, 655362])
    parser.add_argument("--meshes", nargs="*", default=["teddy.off", "frog.obj"])
    parser.add_argument("--dtypes", nargs="*", default=["float64", "float32"])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="smoke run: 642 vertices, one setting per method")
    parser.add_argument("--out", default=os.path.join("benchmarks", "out"))
    args = parser.parse_args(argv)
    if args.quick:
        args.sizes, args.meshes, args.repeats = [642], [], 1
    torch.set_num_threads(max(1, torch.get_num_threads()))
    dtypes = [getattr(torch, name) for name in args.dtypes]
    cases = list(args.sizes) + [m for m in args.meshes if os.path.exists(os.path.join(SHARED_MESHES, m))]
    skipped = [m for m in args.meshes if m not in cases]
    if skipped:
        print(f"skipped (not found under {SHARED_MESHES}): {skipped}")
    rows = []
    for case in cases:
        rows.extend(benchmark_case(case, dtypes, args.repeats, args.quick))
    os.makedirs(args.out, exist_ok=True)
    report = (
        f"command: python benchmarks/bench_expm.py {' '.join(argv if argv is not None else sys.argv[1:])}\n"
        f"date: {datetime.date.today()}, machine: {os.cpu_count()}-core CPU, torch {torch.__version__}\n\n"
        + markdown_table(rows)
        + "\n"
        + speedups(rows)
    )
    with open(os.path.join(args.out, "bench_expm.md"), "w") as handle:
        handle.write(report)
    plot(rows, os.path.join(args.out, "bench_expm.png"))
    print(report)
    return rows


if __name__ == "__main__":
    main()
