"""Locality of the functional flowlines (Fig. 6.7).

For a random vertex p of a mesh, the faces near p, F_in = {faces with a vertex at geodesic
distance < d = 0.4 r_M from p} (heat-method distance, as the thesis's [CWW13]), carry one
random field v_in (v_LB normalized on F_in); the other faces carry one of two random fields
v_out1, v_out2 (each normalized on F_out). The flowlines from p of v_in ∪ v_out1 and of
v_in ∪ v_out2 (t = 0.2 r_M, n = 60) should agree: the error at p is the largest distance between
corresponding samples / r_M. Every flowline is one exponential for all vertices, so centres at
least 3 d apart share one field pair (see ``locality_errors``): two exponentials per batch
instead of per centre, ~10× fewer.

    python benchmarks/experiments/locality.py            # 5 meshes, 200 vertices each
    python benchmarks/experiments/locality.py --quick    # bunny, 10 vertices, k = 20
"""
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, curve, load_shared, markdown_table, parser, write_report  # noqa: E402
from torchflow import CovariantDerivative, FlowlineEscapeWarning, fields, flowlines  # noqa: E402
from torchflow.fields.spectral import combine_eigenfunction_gradients, eigenfunction_gradients  # noqa: E402
from torchflow.geodesic import heat_geodesic  # noqa: E402
from torchflow.metrics import sample_errors  # noqa: E402
from torchflow.viz.plots import plot_error_curves  # noqa: E402

#: Max locality errors of the thesis's Fig. 6.7 (its meshes have other vertex counts).
THESIS = {"hands": 6.8e-3, "bunny": 1.05e-3, "cat": 7.8e-4, "frog": 3.2e-3, "teddy": 5.8e-4}
FILES = {"hands": "hand.obj", "bunny": "bunny.obj", "cat": "cat.obj", "frog": "frog.obj", "teddy": "teddy.off"}
RADIUS = 0.4
SAMPLES = 60


def random_lb_fields(mesh, gradients, generator, count):
    """``count`` unnormalized v_LB fields (α_k, β_k ~ U(−0.5, 0.5), as random_lb_field draws them).

    ``gradients`` are the mesh's (|F|, 3, k) eigenfunction gradients, computed once per mesh
    by the caller: ``random_lb_field`` recomputes them for every field (0.1–0.6 s each here).
    """
    coefficients = torch.from_numpy(generator.uniform(-0.5, 0.5, size=(count, 2, gradients.shape[2])))
    return [combine_eigenfunction_gradients(gradients, mesh.face_normals, a, b) for a, b in coefficients.to(mesh.dtype)]


def batches(distances, centres, separation):
    """Greedy groups of centres whose pairwise geodesic distance is at least ``separation``.

    ``distances`` is (C, |V|), the distance from each of the C ``centres``; returns lists of
    indices into ``centres``.
    """
    groups = []
    for i, vertex in enumerate(centres.tolist()):
        for group in groups:
            if all(distances[j, vertex] >= separation for j in group):
                group.append(i)
                break
        else:
            groups.append([i])
    return groups


def locality_errors(mesh, centres, k, generator):
    """Locality error (len(centres),) / r_M, mean |F_in|, escaped flowlines and the batch count.

    Two exponentials per batch of centres instead of per centre: the centres of a batch are at
    least 3 d apart, so their balls are disjoint with a gap of about d; each ball carries its own
    v_in, and the two v_out are drawn on (and normalized over) the faces outside all of them.
    """
    r_M = mesh.characteristic_length
    t = 0.2 * r_M
    operator = CovariantDerivative(mesh)
    gradients = eigenfunction_gradients(mesh, k)
    distances = torch.stack([heat_geodesic(mesh, p) for p in centres.tolist()])
    groups = batches(distances, centres, 3 * RADIUS * r_M)
    errors = torch.empty(len(centres), dtype=torch.float64)
    ball_sizes, escaped = [], 0
    for number, group in enumerate(groups):
        print(f"  batch {number + 1} of {len(groups)}: {len(group)} centres", file=sys.stderr)
        balls = (distances[group][:, mesh.faces] < RADIUS * r_M).any(2)  # (B, |F|)
        outside = ~balls.any(0)
        v_ins = random_lb_fields(mesh, gradients, generator, len(group))
        inner = sum(fields.normalize(mesh, v, faces=ball)[0] * ball.unsqueeze(1) for v, ball in zip(v_ins, balls))
        lines = []
        for v_out in random_lb_fields(mesh, gradients, generator, 2):
            v = inner + fields.normalize(mesh, v_out, faces=outside)[0] * outside.unsqueeze(1)
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", FlowlineEscapeWarning)
                flow = flowlines(mesh, v, t, SAMPLES, operator=operator)
            lines.append(flow.points[:, centres[group]])
            escaped += int(flow.escaped[centres[group]].sum())
        errors[group] = sample_errors(lines[0], lines[1], r_M).max(0).values
        ball_sizes += balls.sum(1).tolist()
    return errors, float(np.mean(ball_sizes)), escaped, len(groups)


def main(argv=None):
    """Run the experiment; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--meshes", nargs="+", choices=sorted(FILES), default=None)
    args_parser.add_argument("--vertices", type=int, default=None, help="random centre vertices per mesh")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    args = args_parser.parse_args(argv)
    names = args.meshes or (["bunny"] if args.quick else list(FILES))
    n_centres = args.vertices or (10 if args.quick else 200)
    k = args.k or (20 if args.quick else 100)
    args.out.mkdir(parents=True, exist_ok=True)

    rows, curves = [], {}
    for name in names:
        mesh = load_shared(FILES[name])
        fields.laplace_beltrami_eigenpairs(mesh, k)  # the eigensolve is precomputation: not timed
        generator = np.random.default_rng(0)
        centres = torch.from_numpy(generator.choice(mesh.n_vertices, n_centres, replace=False))
        start = time.perf_counter()
        errors, ball, escaped, n_batches = locality_errors(mesh, centres, k, generator)
        seconds = time.perf_counter() - start
        curves[f"{name}, |V| = {mesh.n_vertices}, max {errors.max():.1e}"] = curve(errors)
        rows.append([
            name, mesh.n_vertices, n_centres, n_batches, f"{ball:.0f}", f"{errors.median():.2e}", f"{errors.max():.2e}",
            f"{THESIS[name]:.2e}", f"{errors.max() / THESIS[name]:.2f}", escaped, f"{seconds:.1f}",
        ])
        print(f"{name} done", file=sys.stderr)
    png = plot_error_curves(
        curves, args.out / "locality.png", xlabel="locality error / $r_M$",
        title=f"locality, d = {RADIUS} r_M, t = 0.2 r_M, n = {SAMPLES}",
    )
    header = ["mesh", "|V|", "vertices", "batches", "mean |F_in|", "median", "max", "thesis max", "max / thesis",
              "escaped", "time (s)"]
    write_report(args.out, "locality", command_line("locality.py", argv), [
        f"v_LB fields with k = {k}; F_in = faces with a vertex at heat-method geodesic distance < {RADIUS} r_M; "
        "centres batched (pairwise ≥ 3d apart, each ball its own v_in, v_out normalized outside all balls of "
        "the batch), two exponentials per batch, t = 0.2 r_M, "
        f"n = {SAMPLES}; error = max distance between corresponding samples / r_M. The thesis's meshes have "
        f"other vertex counts (hands 3978, bunny 6358, cat 9447, frog 11966, teddy 12647). Plot: {png.name}.",
        "",
        *markdown_table(header, rows),
    ])
    return rows


if __name__ == "__main__":
    main()
