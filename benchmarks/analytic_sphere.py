"""The thesis's analytic validation (Fig. 6.2) and the end-to-end speed on icospheres.

Unit icospheres |V| = 642 … 163842, v = β grad Z and v = β J grad Z (normalized),
t = 0.2 r_M, 30 equally spaced samples; error of every sample against the exact flow
in units of r_M. Writes the E(e_th) curves (percentage of vertices whose max sample
error is below e_th) as a PNG and a markdown table, and times the whole computation
(build D_v + exponential + escape check) next to scipy's expm_multiply on the same operator
and grid: for a new field on a mesh whose D_v pattern is cached, and for a first call that
builds the pattern too. The same flowlines with ``scheme="stable"`` (docs/STABLE.md) give
the stable scheme's error beside the thesis's.

    python benchmarks/analytic_sphere.py                 # levels 3..7, PNG in benchmarks/out
    python benchmarks/analytic_sphere.py --levels 3 4 --repeats 1
"""
import argparse
import platform
import sys
from datetime import date
from pathlib import Path

import numpy as np
import scipy.sparse
import scipy.sparse.linalg
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from torchflow import CovariantDerivative, fields, flowlines, meshes  # noqa: E402
from torchflow.metrics import error_curve, sample_errors  # noqa: E402
from torchflow.viz.plots import plot_error_curves  # noqa: E402

from experiments.common import median_time  # noqa: E402

THRESHOLDS = np.logspace(-5, -1.5, 60)
CASES = {"grad Z": fields.sphere.height_gradient, "J grad Z": fields.sphere.height_rotation}


def run_level(level, repeats, n_samples=30):
    mesh = meshes.icosphere(level)
    t = 0.2 * mesh.characteristic_length
    row = {"n_vertices": mesh.n_vertices}
    curves = {}
    for name, make in CASES.items():
        case = make(mesh)
        # A new field on a mesh whose D_v pattern is cached (the library's default path),
        # and a first call that also builds the pattern.
        flowlines(mesh, case.field, t, n_samples)
        seconds, result = median_time(lambda: flowlines(mesh, case.field, t, n_samples), repeats)
        first_seconds, _ = median_time(
            lambda: flowlines(mesh, case.field, t, n_samples, operator=CovariantDerivative(mesh)), repeats
        )
        exact = case.exact_flow(mesh.vertices, result.times)
        worst = sample_errors(result.points, exact, mesh.characteristic_length).max(0).values
        stable_seconds, stable = median_time(lambda: flowlines(mesh, case.field, t, n_samples, scheme="stable"), repeats)
        stable_worst = sample_errors(stable.points, exact, mesh.characteristic_length).max()
        row[name] = {"max": float(worst.max()), "seconds": seconds, "first": first_seconds, "matvecs": result.info.matvecs,
                     "scheme": result.scheme.scheme, "stable_max": float(stable_worst), "stable_seconds": stable_seconds}
        curves[f"{name}, {mesh.n_vertices} vertices"] = (THRESHOLDS, error_curve(worst, THRESHOLDS).numpy())
        if name == "grad Z":
            D = CovariantDerivative(mesh)(case.field)
            D_scipy = scipy.sparse.csr_matrix(
                (D.values().numpy(), D.col_indices().numpy(), D.crow_indices().numpy()), shape=D.shape
            )
            X = mesh.vertices.numpy()
            scipy_seconds, reference = median_time(
                lambda: scipy.sparse.linalg.expm_multiply(D_scipy, X, start=0.0, stop=t, num=n_samples, endpoint=True),
                repeats,
            )
            row["scipy_seconds"] = scipy_seconds
            row["vs_scipy"] = float(np.abs(result.points.numpy() - reference).max()) / mesh.characteristic_length
    return row, curves


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--levels", type=int, nargs="+", default=[3, 4, 5, 6, 7])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    rows, curves = [], {}
    for level in args.levels:
        row, level_curves = run_level(level, args.repeats)
        rows.append(row)
        curves.update(level_curves)
        print(f"|V| = {row['n_vertices']} done", file=sys.stderr)
    png = args.out / "analytic_sphere.png"
    plot_error_curves(curves, png, title="unit sphere, t = 0.2 r_M, n = 30")
    lines = [
        f"{date.today()}, torch {torch.__version__}, {torch.get_num_threads()} threads, {platform.machine()}, float64, "
        f"median of {args.repeats}; plot: {png.name}",
        "",
        "| |V| | max error β grad Z | max error β J grad Z | torchflow, grad Z (s) | first call, with pattern (s) | products | scipy expm_multiply (s) | scipy / torchflow | torchflow vs scipy (r_M) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        g, j = r["grad Z"], r["J grad Z"]
        lines.append(
            f"| {r['n_vertices']} | {g['max']:.2e} | {j['max']:.2e} | {g['seconds']:.3f} | {g['first']:.3f} | {g['matvecs']} | "
            f"{r['scipy_seconds']:.3f} | {r['scipy_seconds'] / g['seconds']:.1f}× | {r['vs_scipy']:.1e} |"
        )
    lines += ["", "The schemes (`flowlines(scheme=...)`): which derivation the default `auto` ran, the thesis's D_v beside "
              "`stable`, the monotone S_v with its normal drift removed. Max error in r_M, seconds for a new field:", "",
              "| |V| | auto ran | thesis, grad Z | stable, grad Z | ratio | thesis, J grad Z | stable, J grad Z | ratio "
              "| auto (s), grad Z | stable (s), grad Z |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        g, j = r["grad Z"], r["J grad Z"]
        lines.append(
            f"| {r['n_vertices']} | {g['scheme']}, {j['scheme']} | {g['max']:.2e} | {g['stable_max']:.2e} | "
            f"{g['stable_max'] / g['max']:.2f} | {j['max']:.2e} | {j['stable_max']:.2e} | {j['stable_max'] / j['max']:.2f} | "
            f"{g['seconds']:.3f} | {g['stable_seconds']:.3f} |"
        )
    lines += ["", "E(e_th), percentage of vertices with max error below e_th:", ""]
    probes = [1e-4, 3e-4, 1e-3, 3e-3]
    lines.append("| case | " + " | ".join(f"e_th = {p:g}" for p in probes) + " |")
    lines.append("|---|" + "---|" * len(probes))
    for label, (thresholds, percentages) in curves.items():
        values = np.interp(np.log(probes), np.log(thresholds), percentages)
        lines.append(f"| {label} | " + " | ".join(f"{v:.1f}%" for v in values) + " |")
    table = "\n".join(lines)
    (args.out / "analytic_sphere.md").write_text(table + "\n")
    print(table)
    return rows


if __name__ == "__main__":
    main()
