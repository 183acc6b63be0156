"""Locality of the functional flowlines (Fig. 6.7; single vertices, Fig. 6.8: locality_pictures.py).

For a random vertex p of a mesh, the faces near p, F_in = {faces with a vertex at geodesic
distance < d = 0.4 r_M from p}, carry one random field v_in (v_LB normalized on F_in); the other
faces carry one of two random fields v_out1, v_out2 (each normalized on F_out). The flowlines
from p of v_in ∪ v_out1 and of v_in ∪ v_out2 (t = 0.2 r_M, n = 60) should agree: the error at p
is the largest distance between corresponding samples / r_M (Eq. 6.1's units; §6.2.1 does not
say whether the thesis's Fig. 6.7 divides by r_M). Every flowline is one exponential for all
vertices, so centres at least 3 d apart share one field pair (see ``locality_errors``): two
exponentials per batch instead of per centre, ~10× fewer.

The distance is exact (``torchflow.geodesic``, method "exact", out to 0.6 r_M) by default; the
thesis used the heat method [CWW13] (``--geodesic heat``), which on the frog's slivers puts
vertices far outside the ball into it. Each centre's *extent* is the furthest geodesic
distance from p that either flowline reaches (samples projected to the closest point of the
mesh, distance interpolated in its face); a centre is *near the edge* when its extent is
within 0.05 r_M of d: there the two v_out reach the flowline.

    python benchmarks/experiments/locality.py            # 6 meshes (bunny also subdivided), 200 vertices, 3 seeds
    python benchmarks/experiments/locality.py --meshes teddy-sub1 --seeds 1   # the teddy once subdivided
    python benchmarks/experiments/locality.py --quick    # bunny, 10 vertices, k = 20, one seed
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch
import trimesh.proximity
import trimesh.triangles
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, curve, load_shared, markdown_table, parser, quiet_flowlines, subdivide, write_report  # noqa: E402
from torchflow import CovariantDerivative, fields  # noqa: E402
from torchflow.fields.spectral import combine_eigenfunction_gradients, eigenfunction_gradients  # noqa: E402
from torchflow.geodesic import METHODS, geodesic_distance  # noqa: E402
from torchflow.metrics import sample_errors  # noqa: E402
from torchflow.viz.plots import plot_error_curves  # noqa: E402

#: Max locality errors of the thesis's Fig. 6.7 and its meshes' vertex counts.
THESIS = {"hands": 6.8e-3, "bunny": 1.05e-3, "cat": 7.8e-4, "frog": 3.2e-3, "teddy": 5.8e-4}
THESIS_VERTICES = {"hands": 3978, "bunny": 6358, "cat": 9447, "frog": 11966, "teddy": 12647}
FILES = {"hands": "hand.obj", "bunny": "bunny.obj", "cat": "cat.obj", "frog": "frog.obj", "teddy": "teddy.off"}
#: Meshes refined by midpoint subdivision: name -> (shared mesh, levels). One level takes the
#: bunny from 3301 vertices (about half the thesis's 6358) to 13198, the teddy from 14905 to 59614.
SUBDIVIDED = {"bunny-sub1": ("bunny", 1), "teddy-sub1": ("teddy", 1)}
RADIUS = 0.4
#: Centres whose flowline reaches further than RADIUS - EDGE from p are "near the edge".
EDGE = 0.05
#: How far the exact distance is propagated (r_M): extents beyond it are reported as "> REACH".
REACH = 0.6
SAMPLES = 60


def load(name):
    """The experiment's mesh ``name`` (a key of FILES or SUBDIVIDED)."""
    if name in SUBDIVIDED:
        base, levels = SUBDIVIDED[name]
        return subdivide(load_shared(FILES[base]), levels)[-1][0]
    return load_shared(FILES[name])


def random_lb_fields(mesh, gradients, generator, count):
    """``count`` unnormalized v_LB fields (α_k, β_k ~ U(−0.5, 0.5), as random_lb_field draws them).

    ``gradients`` are the mesh's (|F|, 3, k) eigenfunction gradients, computed once per mesh
    by the caller: ``random_lb_field`` recomputes them for every field (0.1–0.6 s each here).
    """
    coefficients = torch.from_numpy(generator.uniform(-0.5, 0.5, size=(count, 2, gradients.shape[2])))
    return [combine_eigenfunction_gradients(gradients, mesh.face_normals, a, b) for a, b in coefficients.to(mesh.dtype)]


def batches(points, separation):
    """Greedy groups of the rows of ``points`` (C, 3) at least ``separation`` apart in space.

    The straight line is never longer than the geodesic, so the groups' centres are at least
    ``separation`` apart geodesically too, whatever method measured the balls.
    """
    gaps = torch.cdist(points, points)
    groups = []
    for i in range(len(points)):
        for group in groups:
            if bool((gaps[group, i] >= separation).all()):
                group.append(i)
                break
        else:
            groups.append([i])
    return groups


def extents(mesh, surface, lines, distances):
    """(B,) furthest geodesic distance from each centre that its flowlines reach.

    ``lines`` are (L, n, B, 3) samples of L flowlines from B centres, ``distances`` (B, |V|) the
    centres' geodesic distances; each sample is moved to the closest point of the mesh and the
    distance interpolated linearly in that face (inf where a corner is beyond the propagation).
    """
    L, n, B, _ = lines.shape
    flat = lines.permute(2, 0, 1, 3).reshape(-1, 3).numpy()
    closest, _, triangle = trimesh.proximity.closest_point(surface, flat)
    corners = mesh.faces[torch.from_numpy(triangle)].view(B, L * n, 3)
    weights = trimesh.triangles.points_to_barycentric(mesh.vertices.numpy()[mesh.faces.numpy()[triangle]], closest)
    weights = torch.from_numpy(weights).view(B, L * n, 3)
    values = distances.gather(1, corners.reshape(B, -1)).view(B, L * n, 3)
    # An infinite corner with weight 0 would give nan: the sample is beyond the propagation.
    inside = torch.isfinite(values).all(2)
    reached = torch.where(inside, (torch.where(torch.isfinite(values), values, 0) * weights).sum(2), torch.inf)
    return reached.max(1).values


def locality_errors(mesh, centres, k, generator, method, agree=RADIUS):
    """Per-centre locality errors and extents (len(centres),) / r_M; mean |F_in|, escaped, batches, speeds.

    Two exponentials per batch of centres instead of per centre: the centres of a batch are at
    least 3 d apart, so their balls are disjoint with a gap of about d; each ball carries its own
    v_in, and the two v_out are drawn on (and normalized over) the faces outside all of them.
    ``agree`` (r_M, ≤ 1.5 d) is how far out v_in is used: v_in is normalized on F_in as always,
    so a larger value makes the two fields agree further out without changing v_in or the draws
    (the same generator state gives the same fields). Speeds are (len(centres),) area-weighted
    mean |v_in| on the faces at the centre: v_in has mean norm 1 on F_in.
    """
    r_M = mesh.characteristic_length
    t = 0.2 * r_M
    operator = CovariantDerivative(mesh)
    gradients = eigenfunction_gradients(mesh, k)
    surface = mesh.to_trimesh()
    options = {"max_distance": REACH * r_M} if method == "exact" else {}
    distances = torch.stack([geodesic_distance(mesh, p, method=method, **options) for p in centres.tolist()])
    groups = batches(mesh.vertices[centres], 3 * RADIUS * r_M)
    errors = torch.empty(len(centres), dtype=torch.float64)
    reach = torch.empty(len(centres), dtype=torch.float64)
    speeds = torch.empty(len(centres), dtype=torch.float64)
    ball_sizes, escaped = [], 0
    for number, group in enumerate(groups):
        print(f"  batch {number + 1} of {len(groups)}: {len(group)} centres", file=sys.stderr)
        balls = (distances[group][:, mesh.faces] < RADIUS * r_M).any(2)  # (B, |F|)
        wide = (distances[group][:, mesh.faces] < agree * r_M).any(2)
        # Balls wider than 1.5 d may share a face: it belongs to the first.
        wide &= wide.cumsum(0) == 1
        outside = ~wide.any(0)
        v_ins = [fields.normalize(mesh, v, faces=ball)[0] for v, ball in zip(random_lb_fields(mesh, gradients, generator, len(group)), balls)]
        inner = sum(v * used.unsqueeze(1) for v, used in zip(v_ins, wide))
        at_centre = (mesh.faces.unsqueeze(0) == centres[group].view(-1, 1, 1)).any(2)  # (B, |F|)
        weights = mesh.face_areas * at_centre
        speeds[group] = torch.stack([(v.norm(dim=1) * w).sum() / w.sum() for v, w in zip(v_ins, weights)])
        lines = []
        for v_out in random_lb_fields(mesh, gradients, generator, 2):
            v = inner + fields.normalize(mesh, v_out, faces=outside)[0] * outside.unsqueeze(1)
            flow = quiet_flowlines(mesh, v, t, SAMPLES, operator=operator)
            lines.append(flow.points[:, centres[group]])
            escaped += int(flow.escaped[centres[group]].sum())
        errors[group] = sample_errors(lines[0], lines[1], r_M).max(0).values
        reach[group] = extents(mesh, surface, torch.stack(lines), distances[group]) / r_M
        ball_sizes += balls.sum(1).tolist()
    return errors, reach, float(np.mean(ball_sizes)), escaped, len(groups), speeds


def plot_error_against_extent(results, path):
    """Each centre's error against its extent / d, one colour per mesh; the edge band shaded."""
    figure = Figure(figsize=(5.5, 3.8), dpi=150, layout="constrained")
    FigureCanvasAgg(figure)
    ax = figure.add_subplot()
    for name, (errors, reach) in results.items():
        # Extents beyond the propagation are drawn at its end.
        shown = torch.where(torch.isfinite(reach), reach, torch.full_like(reach, REACH)) / RADIUS
        ax.scatter(shown.numpy(), errors.clamp_min(1e-12).numpy(), s=4, label=name)
    ax.axvspan((RADIUS - EDGE) / RADIUS, REACH / RADIUS, color="0.85", zorder=0, label=f"within {EDGE} r_M of d or beyond")
    ax.set_yscale("log")
    ax.set_xlabel("extent of the flowlines / d")
    ax.set_ylabel("locality error / $r_M$")
    ax.set_title(f"locality error against extent, d = {RADIUS} r_M")
    ax.legend(frameon=False, fontsize=7, markerscale=2)
    ax.grid(True, alpha=0.3)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path


def centre_options(description):
    """The command line of the locality experiments: meshes, centres per seed, seeds, k."""
    args_parser = parser(description)
    args_parser.add_argument("--meshes", nargs="+", choices=sorted(FILES) + sorted(SUBDIVIDED), default=None)
    args_parser.add_argument("--vertices", type=int, default=None, help="random centre vertices per mesh and seed")
    args_parser.add_argument("--seeds", type=int, default=None, help="random seeds 0, 1, ... (default 3, quick 1)")
    args_parser.add_argument("--k", type=int, default=None, help="eigenfunctions in v_LB")
    return args_parser


def main(argv=None):
    """Run the experiment; returns the table rows."""
    args_parser = centre_options(__doc__)
    args_parser.add_argument("--geodesic", choices=METHODS, default="exact", help="distance that defines F_in")
    args = args_parser.parse_args(argv)
    names = args.meshes or (["bunny"] if args.quick else [*FILES, "bunny-sub1"])
    n_centres = args.vertices or (10 if args.quick else 200)
    n_seeds = args.seeds or (1 if args.quick else 3)
    k = args.k or (20 if args.quick else 100)
    args.out.mkdir(parents=True, exist_ok=True)

    rows, curves, scatter = [], {}, {}
    for name in names:
        mesh = load(name)
        fields.laplace_beltrami_eigenpairs(mesh, k)  # the eigensolve is precomputation: not timed
        per_seed, start = [], time.perf_counter()
        for seed in range(n_seeds):
            generator = np.random.default_rng(seed)
            centres = torch.from_numpy(generator.choice(mesh.n_vertices, n_centres, replace=False))
            per_seed.append((*locality_errors(mesh, centres, k, generator, args.geodesic), centres))
        seconds = time.perf_counter() - start
        errors = torch.cat([result[0] for result in per_seed])
        reach = torch.cat([result[1] for result in per_seed])
        near = reach > RADIUS - EDGE
        worst = int(errors.argmax())
        thesis = THESIS[SUBDIVIDED.get(name, (name,))[0]]
        label = f"{name}, |V| = {mesh.n_vertices}"
        curves[f"{label}, max {errors.max():.1e}"] = curve(errors)
        scatter[label] = (errors, reach)
        quantiles = torch.quantile(errors, torch.tensor([0.5, 0.95, 0.99], dtype=errors.dtype))
        rows.append([
            name, mesh.n_vertices, f"{n_seeds}×{n_centres}", f"{np.mean([result[2] for result in per_seed]):.0f}",
            *(f"{q:.2e}" for q in quantiles), f"{errors.max():.2e}",
            " / ".join(f"{result[0].max():.1e}" for result in per_seed),
            f"{int(per_seed[worst // n_centres][-1][worst % n_centres])} (seed {worst // n_centres}, extent "
            f"{reach[worst]:.2f})",
            f"{thesis:.2e} ({THESIS_VERTICES[SUBDIVIDED.get(name, (name,))[0]]} V)",
            f"{errors.max() / thesis:.2f}", f"{errors.max() * mesh.characteristic_length:.2e}",
            f"{int(near.sum())} ({int((reach > RADIUS).sum())})",
            f"{errors[~near].max():.2e}" if (~near).any() else "–",
            f"{errors[near].max():.2e}" if near.any() else "–",
            f"{reach[torch.isfinite(reach)].max():.2f}" + (f" (+{int(torch.isinf(reach).sum())} > {REACH})" if torch.isinf(reach).any() else ""),
            sum(result[3] for result in per_seed), f"{seconds:.1f}",
        ])
        print(f"{name} done", file=sys.stderr)
        # Plots and table after every mesh: an interrupted run keeps what it measured.
        png = plot_error_curves(
            curves, args.out / "locality.png", xlabel="locality error / $r_M$",
            title=f"locality, d = {RADIUS} r_M, t = 0.2 r_M, n = {SAMPLES}, {n_seeds} seed(s)",
        )
        extent_png = plot_error_against_extent(scatter, args.out / "locality_extent.png")
        header = ["mesh", "|V|", "centres", "mean |F_in|", "median", "95th pct", "99th pct", "max", "max per seed",
                  "worst centre", "thesis max (its |V|)", "max / thesis", "max × r_M (not divided)", "near edge (crossing d)",
                  "max, not near edge", "max, near edge", "largest extent / r_M", "escaped", "time (s)"]
        write_report(args.out, "locality", command_line("locality.py", argv), [
            f"v_LB fields with k = {k}; F_in = faces with a vertex at {args.geodesic} geodesic distance < {RADIUS} r_M; "
            f"seeds 0–{n_seeds - 1}, {n_centres} random centres each; centres batched (pairwise ≥ 3d apart in space, "
            "each ball its own v_in, v_out normalized outside all balls of the batch), two exponentials per batch, "
            f"t = 0.2 r_M, n = {SAMPLES}; error = max distance between corresponding samples / r_M (Eq. 6.1; "
            "\"max × r_M\" is the same max not divided, in the mesh's units, in case the thesis's Fig. 6.7 is not divided). "
            f"Extent = furthest geodesic distance either flowline reaches from its centre / r_M; near edge = extent > "
            f"{RADIUS - EDGE:g} r_M (crossing: > {RADIUS:g} r_M). bunny-sub1, teddy-sub1 = bunny, teddy after one midpoint subdivision "
            f"(same surface). Plots: {png.name} (E(e_th), seeds pooled), {extent_png.name} (error against extent).",
            "",
            *markdown_table(header, rows),
        ])
    return rows


if __name__ == "__main__":
    main()
