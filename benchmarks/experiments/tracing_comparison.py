"""Functional flowlines against the face-walking tracer on refinements of the teddy (Figs. 6.3–6.4).

One random v_LB field is built on the teddy and carried unchanged to its midpoint subdivisions
(every child face lies in its parent's plane, so the piecewise-constant field is the same field).
From the same seed vertices, the functional flowline (t = 0.2 r_M, 60 samples) and the traced
path for the same time are cut to the shorter of the two lengths and resampled to 29 points at
equal arc length; the error of a seed is the largest distance between corresponding samples,
in units of r_M. The tracer is exact for this field, so the error is the functional method's.

A seed vertex sits where the piecewise-constant field is discontinuous, and where the fields of
its faces leave it in diverging directions the (Filippov) path from it is not unique: the tracer
takes one branch (the most central wedge), the functional flowline follows another, and carrying
the same field to finer meshes keeps that branch point. The "nearest branch" columns therefore
also trace, for every seed whose error exceeds 1e-2 r_M, the paths from just inside each face
around its vertex, and take the error against the nearest of those paths.

    python benchmarks/experiments/tracing_comparison.py            # levels 0 1 2, 3000 seeds
    python benchmarks/experiments/tracing_comparison.py --quick    # levels 0 1, 200 seeds, k = 10
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import (  # noqa: E402
    PROBES, below, command_line, curve, load_shared, markdown_table, parser, polyline_lengths,
    quiet_flowlines, resample_by_arc_length, subdivide, write_report,
)
from torchflow import Tracer, fields  # noqa: E402
from torchflow.metrics import sample_errors  # noqa: E402
from torchflow.viz.plots import plot_error_curves  # noqa: E402

RESAMPLED = 29
FLOW_SAMPLES = 60
BRANCH_THRESHOLD = 1e-2
#: Barycentric offset of a branch's start from the seed vertex into one of its faces.
BRANCH_OFFSET = 1e-9


def path_errors(functional, traced, r_M):
    """(S,) max sample error of functional lines (S, n, 3) against a TraceResult of S paths."""
    length = torch.minimum(polyline_lengths(functional), traced.lengths)
    ours = resample_by_arc_length(functional, RESAMPLED, length)
    reference = traced.resample(RESAMPLED, length=length)
    return sample_errors(ours.transpose(0, 1), reference.transpose(0, 1), r_M).max(0).values


def nearest_branch_errors(tracer, v, seeds, functional, errors, t, r_M):
    """(S,) error against the nearest branch: for seeds above BRANCH_THRESHOLD, the minimum over
    the paths from just inside each face at the seed vertex (and the traced path itself)."""
    unsure = (errors > BRANCH_THRESHOLD).nonzero().flatten()
    corner_vertex = tracer.mesh.faces.reshape(-1)
    corners = torch.isin(corner_vertex, seeds[unsure]).nonzero().flatten()
    owner = torch.searchsorted(seeds, corner_vertex[corners])  # seeds are sorted
    corner = (torch.arange(3) == (corners % 3)[:, None]).to(v.dtype)
    bary = corner * (1 - 2 * BRANCH_OFFSET) + (1 - corner) * BRANCH_OFFSET
    branches = tracer(v, (corners // 3, bary), max_time=t)
    branch_errors = path_errors(functional[owner], branches, r_M)
    return errors.scatter_reduce(0, owner, branch_errors, "amin")


def compare(mesh, v, seeds, t, r_M):
    """Max sample errors (S,) of the functional flowlines against the traced paths and against
    the nearest branch, timings, and the counts of paths that stopped before t."""
    start = time.perf_counter()
    flow = quiet_flowlines(mesh, v, t, FLOW_SAMPLES)
    flow_seconds = time.perf_counter() - start
    start = time.perf_counter()
    tracer = Tracer(mesh)
    traced = tracer(v, seeds, max_time=t)
    trace_seconds = time.perf_counter() - start
    functional = flow.points[:, seeds].transpose(0, 1)
    errors = path_errors(functional, traced, r_M)
    branch = nearest_branch_errors(tracer, v, seeds, functional, errors, t, r_M)
    early = int((~traced.stopped_by("time")).sum())
    sinks = int(traced.stopped_by("sink").sum())
    return errors, branch, flow_seconds, trace_seconds, early, sinks, int(flow.escaped[seeds].sum())


def main(argv=None):
    """Run the comparison; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--levels", type=int, default=None, help="subdivision levels after the original")
    args_parser.add_argument("--seeds", type=int, default=None, help="random seed vertices (of the original mesh)")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    args = args_parser.parse_args(argv)
    levels = args.levels if args.levels is not None else (1 if args.quick else 2)
    n_seeds = args.seeds or (200 if args.quick else 3000)
    k = args.k or (10 if args.quick else 100)

    coarse = load_shared("teddy.off")
    r_M = coarse.characteristic_length
    t = 0.2 * r_M
    v = fields.random_lb_field(coarse, k=k, seed=0)
    seeds = torch.from_numpy(np.sort(np.random.default_rng(0).choice(coarse.n_vertices, n_seeds, replace=False)))
    rows, curves = [], {}
    for level, (mesh, parents) in enumerate(subdivide(coarse, levels)):
        errors, branch, flow_seconds, trace_seconds, early, sinks, escaped = compare(mesh, v[parents], seeds, t, r_M)
        curves[f"|V| = {mesh.n_vertices}"] = curve(errors)
        rows.append(
            [level, mesh.n_vertices, f"{errors.median():.2e}", f"{errors.quantile(0.9):.2e}", f"{errors.max():.2e}"]
            + [f"{below(errors, p):.1f}%" for p in PROBES]
            + [f"{branch.quantile(0.9):.2e}", f"{branch.max():.2e}", int((branch < errors).sum())]
            + [f"{flow_seconds:.2f}", f"{trace_seconds:.2f}", early, sinks, escaped]
        )
        print(f"level {level}: |V| = {mesh.n_vertices} done", file=sys.stderr)

    args.out.mkdir(parents=True, exist_ok=True)
    png = plot_error_curves(
        curves, args.out / "tracing_comparison.png", xlabel="max sample error / $r_M$",
        title=f"teddy, v_LB (k={k}), t = 0.2 r_M, {RESAMPLED} samples",
    )
    header = ["level", "|V|", "median", "90th pct", "max"] + [f"E({p:g})" for p in PROBES] + [
        "90th pct, nearest branch", "max, nearest branch", "seeds nearer another branch", "flowlines (s)", "tracer (s)", "stopped early", "of which sinks", "escaped"]
    write_report(args.out, "tracing_comparison", command_line("tracing_comparison.py", argv), [
        f"Teddy ({coarse.n_vertices} V) and {levels} midpoint subdivision(s); one v_LB field (k = {k}, seed 0) "
        f"carried to every level; {n_seeds} random seed vertices of the original mesh; t = 0.2 r_M, "
        f"{FLOW_SAMPLES} flowline samples; both lines cut to the shorter length and resampled to {RESAMPLED} "
        f"points; error = max sample distance / r_M (r_M = {r_M:.4f}). Plot: {png.name}.",
        "",
        *markdown_table(header, rows),
    ])
    return rows


if __name__ == "__main__":
    main()
