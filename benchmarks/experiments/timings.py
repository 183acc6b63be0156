"""Time to compute the flowlines from every vertex against the mesh size (Fig. 6.13).

The time is that of building D_v (a fresh builder, sparsity pattern included) and the
exponential for t = 0.1 r_M at n = 30 samples, median of 3; building the field is not timed.
Fields: on the closed genus-0 shared meshes a random v_LB with k = 30 eigenfunctions (α, β
drawn as in the thesis, seed 0); on the icospheres, where an eigensolve at 655k vertices would
dwarf the flow itself, v = J grad(z + xy), normalized.

    python benchmarks/experiments/timings.py           # 6 meshes, icospheres 642 … 655362
    python benchmarks/experiments/timings.py --quick   # bunny, spot, icospheres 642 … 10242
"""
import sys
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, load_shared, markdown_table, median_time, parser, write_report  # noqa: E402
from torchflow import CovariantDerivative, FlowlineEscapeWarning, fields, flowlines, meshes  # noqa: E402
from torchflow.viz.plots import plot_series  # noqa: E402

SHARED = ("teddy.off", "bunny.obj", "cat.obj", "frog.obj", "hand.obj", "spot.obj")
SAMPLES = 30
K = 30


def shared_field(mesh):
    """A random v_LB field with K eigenfunctions."""
    generator = np.random.default_rng(0)
    alpha, beta = (torch.from_numpy(generator.uniform(-0.5, 0.5, size=K)) for _ in range(2))
    return fields.lb_field(mesh, alpha, beta)


def sphere_field(mesh):
    """J grad(z + xy), normalized: smooth, divergence-free, no eigensolve."""
    x, y, z = mesh.vertices.unbind(1)
    return fields.normalize(mesh, fields.rotate(mesh, fields.gradient(mesh, z + x * y)))[0]


def time_flow(mesh, v, repeats):
    """(median seconds of D_v + exponential, matrix products, escaped flowlines, the solver's ExpmInfo)."""
    t = 0.1 * mesh.characteristic_length

    def run():
        return flowlines(mesh, v, t, SAMPLES, operator=CovariantDerivative(mesh))

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FlowlineEscapeWarning)
        seconds, flow = median_time(run, repeats)
    return seconds, flow.info.matvecs, int(flow.escaped.sum()), flow.info


def main(argv=None):
    """Time every mesh; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--repeats", type=int, default=None)
    args_parser.add_argument("--levels", type=int, nargs="+", default=None, help="icosphere levels (3 = 642 V)")
    args = args_parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 3)
    levels = args.levels or ([3, 4, 5] if args.quick else [3, 4, 5, 6, 7, 8])
    names = ("bunny.obj", "spot.obj") if args.quick else SHARED
    args.out.mkdir(parents=True, exist_ok=True)

    rows = []
    for name in names:
        mesh = load_shared(name)
        rows.append(("shared", Path(name).stem, mesh.n_vertices, *time_flow(mesh, shared_field(mesh), repeats)))
        print(f"{name} done", file=sys.stderr)
    for level in levels:
        mesh = meshes.icosphere(level)
        rows.append(("icosphere", f"icosphere({level})", mesh.n_vertices, *time_flow(mesh, sphere_field(mesh), repeats)))
        print(f"icosphere({level}) done", file=sys.stderr)

    rows.sort(key=lambda row: row[2])
    sizes = [row[2] for row in rows]
    series = {
        group: [row[3] if row[0] == group else np.nan for row in rows] for group in ("shared", "icosphere")
    }
    png = plot_series(sizes, series, args.out / "timings.png", ylabel="D_v + exponential (s)",
                      title=f"t = 0.1 r_M, n = {SAMPLES}, median of {repeats}")
    # Steps, basis sizes and the basis limit say where the products go when they grow with |V|.
    table = [[name, n_vertices, f"{seconds:.3f}", products, f"{1e3 * seconds / products:.2f}", info.accepted_steps,
              max(info.krylov_sizes, default="–"), f"{info.krylov_m_max} ({info.krylov_m_max_reason})",
              info.orthogonalization, escaped]
             for _, name, n_vertices, seconds, products, escaped, info in rows]
    write_report(args.out, "timings", command_line("timings.py", argv), [
        f"Time of D_v (fresh builder) + exponential (Krylov, default tolerance), t = 0.1 r_M, n = {SAMPLES}, "
        f"median of {repeats}; field construction not timed. Shared meshes: random v_LB, k = {K}; icospheres: "
        f"J grad(z + xy), normalized. Plot: {png.name}.",
        "",
        *markdown_table(["mesh", "|V|", "time (s)", "products", "ms per product", "Krylov steps", "largest basis",
                         "basis limit (why)", "orthogonalization", "escaped"], table),
    ])
    return rows


if __name__ == "__main__":
    main()
