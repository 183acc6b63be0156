"""torchflow.trace beside VTK's surface streamline tracer on the rotation of a regular torus.

The torus is ``meshes.torus(1, 0.4, staggered=False)`` (its circles about the z axis are chains
of edges), the field the rotation about the axis, v(x) = e_z × x, whose flowlines are exactly
those circles. torchflow traces the piecewise-constant face field (v at the centroids, projected
to the faces); VTK (``streamlines_from_source``, ``surface_streamlines=True``) integrates the
point-interpolated field (v at the vertices, tangent there) with RK4 at fixed steps given in cell
lengths. Same seed vertices, same length. Reported: median wall time of repeats (after a
warm-up call) and its ratio to torchflow's in the same run, paths that stop before the length
(a seed VTK starts no line from counts as stopped), and drift = the largest distance of a
path's points from its seed's circle, in mean edge lengths (max and median over paths).
torch runs on its default threads, VTK on one.

    python benchmarks/bench_trace.py                  # 160 × 60 torus, 40 seeds, length 2
    python benchmarks/bench_trace.py --quick          # 48 × 18 torus, 10 seeds, 1 repeat
"""
import argparse
import platform
import sys
from pathlib import Path

import numpy as np
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
from torchflow import Tracer, fields, meshes, trace  # noqa: E402

from experiments.common import median_time  # noqa: E402

RUNGE_KUTTA_4 = 4
#: vtkStreamTracer's ReasonForTermination of a line that reached its maximum length.
VTK_OUT_OF_LENGTH = 4


def timed(function, repeats):
    """Median wall time of ``repeats`` calls after one untimed warm-up, and the last result."""
    function()
    return median_time(function, repeats)


def rotation(points):
    """e_z × x for (n, 3) points."""
    return torch.stack([-points[:, 1], points[:, 0], torch.zeros_like(points[:, 0])], 1)


def drift(paths, seeds_xyz, edge):
    """Per path, the largest distance of its points from its seed's circle about z, in edges."""
    out = []
    for path, seed in zip(paths, seeds_xyz):
        radial = np.hypot(path[:, 0], path[:, 1]) - np.hypot(seed[0], seed[1])
        out.append(np.hypot(radial, path[:, 2] - seed[2]).max() / edge)
    return np.array(out)


def vtk_streamlines(mesh, seeds_xyz, length, step):
    """Polylines (list of (n, 3) arrays, one per seed; empty where VTK started none) and
    whether each reached ``length``."""
    import pyvista

    vertices = mesh.vertices.numpy()
    cells = np.hstack([np.full((mesh.n_faces, 1), 3), mesh.faces.numpy()]).ravel()
    surface = pyvista.PolyData(vertices, cells)
    surface.point_data["v"] = rotation(mesh.vertices).numpy()
    lines = surface.streamlines_from_source(
        pyvista.PolyData(seeds_xyz), vectors="v", integrator_type=RUNGE_KUTTA_4,
        integration_direction="forward", surface_streamlines=True, initial_step_length=step,
        step_unit="cl", max_steps=10**6, max_length=length, compute_vorticity=False,
        interpolator_type="point",
    )
    paths = [np.zeros((0, 3))] * len(seeds_xyz)
    full = np.zeros(len(seeds_xyz), dtype=bool)
    if lines.n_cells == 0:
        return paths, full
    seed_ids = lines.cell_data["SeedIds"]
    reasons = lines.cell_data["ReasonForTermination"]
    for cell in range(lines.n_cells):
        paths[seed_ids[cell]] = lines.get_cell(cell).points
        full[seed_ids[cell]] = reasons[cell] == VTK_OUT_OF_LENGTH
    return paths, full


def main(argv=None):
    """Run the benchmark; returns the markdown table."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sections", type=int, nargs=2, default=None, help="major and minor sections")
    parser.add_argument("--seeds", type=int, default=None, help="random seed vertices")
    parser.add_argument("--length", type=float, default=2.0, help="path length")
    parser.add_argument("--steps", type=float, nargs="+", default=[0.5, 0.2, 0.05], help="VTK RK4 steps, in cell lengths")
    parser.add_argument("--repeats", type=int, default=None)
    parser.add_argument("--quick", action="store_true", help="a small version that runs in seconds")
    args = parser.parse_args(argv)
    major, minor = args.sections or ((48, 18) if args.quick else (160, 60))
    n_seeds = args.seeds or (10 if args.quick else 40)
    repeats = args.repeats or (1 if args.quick else 5)

    mesh = meshes.torus(1.0, 0.4, major_sections=major, minor_sections=minor, staggered=False)
    v = fields.from_function(mesh, rotation)
    seeds = torch.from_numpy(np.random.default_rng(0).choice(mesh.n_vertices, n_seeds, replace=False))
    seeds_xyz = mesh.vertices[seeds].numpy()
    edge = float(mesh.edge_lengths.mean())

    ours_seconds, result = timed(lambda: trace(mesh, v, seeds, max_length=args.length), repeats)
    tracer = Tracer(mesh)
    call_seconds, _ = timed(lambda: tracer(v, seeds, max_length=args.length), repeats)
    ours_drift = drift([path.numpy() for path in result.polylines()], seeds_xyz, edge)
    early = int((~result.stopped_by("length")).sum())
    rows = [[
        "torchflow.trace (face field, exact + sliding)", "–", f"{ours_seconds:.3f}", "1.00",
        f"{early}/{n_seeds}", f"{ours_drift.max():.3f}", f"{np.median(ours_drift):.3f}",
        f"{int(result.counts.sum())}",
    ], [
        "Tracer(mesh) built once, call only", "–", f"{call_seconds:.3f}", f"{call_seconds / ours_seconds:.2f}",
        "", "", "", "",
    ]]
    for step in args.steps:
        seconds, (paths, full) = timed(lambda: vtk_streamlines(mesh, seeds_xyz, args.length, step), repeats)
        started = [path for path in paths if len(path)]
        vtk_drift = drift(started, seeds_xyz[[len(path) > 0 for path in paths]], edge)
        rows.append([
            "VTK surface streamlines (point field, RK4)", f"{step:g}", f"{seconds:.3f}",
            f"{seconds / ours_seconds:.2f}", f"{int((~full).sum())}/{n_seeds}",
            *([f"{vtk_drift.max():.3f}", f"{np.median(vtk_drift):.3f}"] if len(vtk_drift) else ["–", "–"]),
            f"{sum(len(path) for path in paths)}",
        ])
    header = ["tracer", "RK4 step (cells)", "time (s)", "time / torchflow", "stopped early",
              "drift max (edges)", "drift median (edges)", "points"]
    table = "\n".join(
        [f"Torus {major} × {minor} (|V| = {mesh.n_vertices}, mean edge {edge:.4f}), rotation about z, "
         f"{n_seeds} random seed vertices, length {args.length:g}; medians of {repeats} repeats; "
         f"{platform.machine()}, torch {torch.__version__}, {torch.get_num_threads()} threads.", "",
         "| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
        + ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    )
    print(table)
    return table


if __name__ == "__main__":
    main()
