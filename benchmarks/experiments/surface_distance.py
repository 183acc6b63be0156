"""Distance of the functional flowlines from the surface under refinement (Figs. 6.5–6.6).

* Capped cylinders (radius 0.5, z in [0, 2]) with ``sections = 16·2**i``; v = J grad Z
  normalized, t = 1 r_M with the thesis's r_M = 0.5 (the radius, not √(A/4π) = 0.79);
  flowlines from the vertices with 0.5 < z < 1.5 (away from the caps); error = distance of
  the end point to the mesh / r_M (the thesis's "last value").
* The teddy and its Loop subdivisions; v = β(grad Z + J grad Y) with β set on the finest level
  (as in the thesis) and used on all, t = 0.5 r_M; error = the largest distance of a sample to
  the mesh / r_M, on a random subset of the original vertices (closest points cost ~40 µs a
  sample on the CPU). Loop, not midpoint, subdivision: midpoint subdivision keeps every
  crease of the coarse surface, so the flowlines' distance to it cannot vanish, while Loop
  refinements approach a smooth surface, like the thesis's finer teddies.

    python benchmarks/experiments/surface_distance.py          # 6 cylinders, teddy levels 0 1 2
    python benchmarks/experiments/surface_distance.py --quick  # 3 cylinders, teddy levels 0 1
"""
import sys
from pathlib import Path

import numpy as np
import torch
import trimesh.remesh

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, curve, load_shared, markdown_table, parser, quiet_flowlines, write_report  # noqa: E402
from torchflow import TriMesh, fields, meshes  # noqa: E402
from torchflow.flow import closest_points  # noqa: E402
from torchflow.viz.plots import plot_error_curves  # noqa: E402

#: Samples per teddy flowline; fewer than the default 150 keeps the finest level's (n, |V|, 3)
#: output in memory, and the maximum over 50 samples of a smooth drift is hardly lower.
TEDDY_SAMPLES = 50
#: The thesis measures the cylinders in units of their radius.
CYLINDER_R_M = 0.5


def cylinder_errors(sections):
    """End-point distances / r_M of the flowlines from 0.5 < z < 1.5, and the mesh."""
    mesh = meshes.cylinder(radius=0.5, height=2.0, sections=sections, capped=True)
    v, _ = fields.normalize(mesh, fields.rotate(mesh, fields.gradient(mesh, mesh.vertices[:, 2])))
    flow = quiet_flowlines(mesh, v, CYLINDER_R_M, 2)
    z = mesh.vertices[:, 2]
    middle = (z > 0.5) & (z < 1.5)
    _, distance = closest_points(mesh, flow.points[-1, middle])
    return distance / CYLINDER_R_M, mesh, int(flow.escaped[middle].sum())


def teddy_field(mesh):
    """grad Z + J grad Y, not normalized."""
    return fields.gradient(mesh, mesh.vertices[:, 2]) + fields.rotate(mesh, fields.gradient(mesh, mesh.vertices[:, 1]))


def loop_refinements(mesh, levels):
    """``mesh`` and ``levels`` Loop subdivisions of it (the original vertices keep their ids)."""
    vertices, faces = mesh.vertices.numpy(), mesh.faces.numpy()
    result = [mesh]
    for _ in range(levels):
        vertices, faces = trimesh.remesh.subdivide_loop(vertices, faces)
        result.append(TriMesh(vertices, faces, dtype=mesh.dtype))
    return result


def teddy_errors(mesh, beta, samples):
    """Max sample distance / r_M of the flowlines of teddy_field / β from ``samples`` (vertex ids)."""
    flow = quiet_flowlines(mesh, teddy_field(mesh) / beta, 0.5 * mesh.characteristic_length, TEDDY_SAMPLES)
    _, distance = closest_points(mesh, flow.points[:, samples])
    return distance.max(0).values / mesh.characteristic_length, int(flow.escaped[samples].sum())


def summarise(errors, previous_max):
    """Median, max, and whether the max fell against the previous refinement."""
    falls = "–" if previous_max is None else ("yes" if errors.max() < previous_max else "**no**")
    return [f"{errors.median():.2e}", f"{errors.max():.2e}", falls]


def main(argv=None):
    """Run both parts; returns the table rows (cylinders, teddy)."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--cylinders", type=int, default=None, help="number of cylinder refinements")
    args_parser.add_argument("--teddy-levels", type=int, default=None, help="teddy subdivisions after the original")
    args_parser.add_argument("--teddy-samples", type=int, default=None, help="teddy vertices whose distance is measured")
    args = args_parser.parse_args(argv)
    n_cylinders = args.cylinders or (3 if args.quick else 6)
    teddy_levels = args.teddy_levels if args.teddy_levels is not None else (1 if args.quick else 2)
    n_samples = args.teddy_samples or (200 if args.quick else 1500)
    args.out.mkdir(parents=True, exist_ok=True)

    cylinder_rows, cylinder_curves, previous = [], {}, None
    for i in range(n_cylinders):
        errors, mesh, escaped = cylinder_errors(16 * 2**i)
        cylinder_curves[f"|V| = {mesh.n_vertices}"] = curve(errors)
        cylinder_rows.append([16 * 2**i, mesh.n_vertices, len(errors)] + summarise(errors, previous) + [escaped])
        previous = float(errors.max())
        print(f"cylinder {16 * 2**i} sections done", file=sys.stderr)
    cylinder_png = plot_error_curves(
        cylinder_curves, args.out / "surface_distance_cylinder.png", xlabel="end-point distance / $r_M$",
        title="capped cylinders, v = J grad Z, t = 1 r_M",
    )

    coarse = load_shared("teddy.off")
    samples = torch.from_numpy(np.sort(np.random.default_rng(0).choice(coarse.n_vertices, n_samples, replace=False)))
    teddy_rows, teddy_curves, previous = [], {}, None
    refinements = loop_refinements(coarse, teddy_levels)
    _, beta = fields.normalize(refinements[-1], teddy_field(refinements[-1]))
    for level, mesh in enumerate(refinements):
        errors, escaped = teddy_errors(mesh, beta, samples)
        teddy_curves[f"|V| = {mesh.n_vertices}"] = curve(errors)
        teddy_rows.append([level, mesh.n_vertices, n_samples] + summarise(errors, previous) + [escaped])
        previous = float(errors.max())
        print(f"teddy level {level} done", file=sys.stderr)
    teddy_png = plot_error_curves(
        teddy_curves, args.out / "surface_distance_teddy.png", xlabel="max sample distance / $r_M$",
        title="teddy, v = β(grad Z + J grad Y), t = 0.5 r_M",
    )

    write_report(args.out, "surface_distance", command_line("surface_distance.py", argv), [
        f"Capped cylinders (radius 0.5, z in [0, 2]), v = J grad Z normalized, t = 1 r_M with r_M = {CYLINDER_R_M} "
        "(the radius, as in the thesis), flowlines from the vertices with 0.5 < z < 1.5, error = end-point "
        f"distance to the mesh / r_M. Plot: {cylinder_png.name}.",
        "",
        *markdown_table(["sections", "|V|", "flowlines", "median", "max", "max falls?", "escaped"], cylinder_rows),
        "",
        f"Teddy and its Loop subdivisions, v = β(grad Z + J grad Y) with β of the finest level, t = 0.5 r_M, "
        f"{TEDDY_SAMPLES} samples, error = max sample distance to the mesh / r_M over {n_samples} random "
        f"original vertices. Plot: {teddy_png.name}.",
        "",
        *markdown_table(["level", "|V|", "flowlines", "median", "max", "max falls?", "escaped"], teddy_rows),
    ])
    return cylinder_rows, teddy_rows


if __name__ == "__main__":
    main()
