"""Why a mesh's locality maximum (Fig. 6.7) is above the thesis's: its worst centres, measured.

Runs ``locality.py``'s experiment (same seeds, centres and fields) twice: as Fig. 6.7 (v_in used
on F_in, the faces with a vertex at exact geodesic distance < d = 0.4 r_M) and with the same
v_in used out to ``--agree`` r_M (default 0.6, the fields agree further out; v_in, v_out and
the centres unchanged). If the error of a centre whose flowlines stay inside F_in falls when the
fields agree further out, it came from the fields beyond d, not from the inside field.

For the ``--top`` worst centres the table gives the error both ways, the extent (furthest exact
geodesic distance either flowline reaches / r_M), the gap between the flowline and the ball's
edge in rings ((d − extent) / mean edge length on F_in), |v_in| at the centre (v_in has mean norm
1 on F_in), the mesh there (smallest angle and largest ratio of the longest to the shortest edge
of a face of F_in, the centre's valence, mean edge / r_M on F_in). A summary row per mesh gives
the percentiles both ways, where the thesis's max falls in our distribution (share of our centres
above it, and how often the max of 200 of our centres drawn at random is at or below it) and the
Spearman rank correlation of the error with the extent, with |v_in| at the centre and with the
smallest angle of F_in over all centres.

    OMP_NUM_THREADS=1 python benchmarks/experiments/locality_causes.py                # teddy, 3 × 200 centres
    OMP_NUM_THREADS=1 python benchmarks/experiments/locality_causes.py --meshes cat   # another mesh
    python benchmarks/experiments/locality_causes.py --quick                          # bunny, 10 centres, k = 20
    python benchmarks/experiments/locality_causes.py --mesh-stats --meshes hands cat teddy bunny bunny-sub1 teddy-sub1
"""
import sys
from pathlib import Path

import numpy as np
import scipy.stats
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, markdown_table, write_report  # noqa: E402
from locality import RADIUS, REACH, SUBDIVIDED, THESIS, centre_options, load, locality_errors  # noqa: E402
from torchflow import fields  # noqa: E402
from torchflow.geodesic import geodesic_distance  # noqa: E402

#: Draws of THESIS_CENTRES of our centres (fewer in a small run), to see how often such a max
#: is at or below the thesis's.
DRAWS = 10000
THESIS_CENTRES = 200
#: Centres whose flowlines come closer to the ball's edge than this many mean edge lengths.
CLOSE = 3.0


def face_angles(mesh):
    """(|F|, 3) interior angles in degrees."""
    corners = mesh.vertices[mesh.faces]
    angles = []
    for i in range(3):
        a, b = corners[:, (i + 1) % 3] - corners[:, i], corners[:, (i + 2) % 3] - corners[:, i]
        cosine = (a * b).sum(1) / (a.norm(dim=1) * b.norm(dim=1))
        angles.append(torch.rad2deg(torch.arccos(cosine.clamp(-1, 1))))
    return torch.stack(angles, 1)


def ball_quality(mesh, centre, angles, edges):
    """Smallest angle, largest edge ratio of a face and mean edge length / r_M on the centre's F_in."""
    r_M = mesh.characteristic_length
    distance = geodesic_distance(mesh, centre, method="exact", max_distance=REACH * r_M)
    ball = (distance[mesh.faces] < RADIUS * r_M).any(1)
    lengths = edges[ball]
    ratio = (lengths.amax(1) / lengths.amin(1)).max()
    return float(angles[ball].min()), float(ratio), float(lengths.mean() / r_M)


def mesh_statistics(names, k):
    """Rows of the meshes' resolution and quality and of how fine v_LB's finest eigenfunction is."""
    rows = []
    for name in names:
        mesh = load(name)
        r_M = mesh.characteristic_length
        eigenvalues, _ = fields.laplace_beltrami_eigenpairs(mesh, k)
        edges = mesh.edge_lengths
        valence = torch.bincount(mesh.faces.flatten(), minlength=mesh.n_vertices)
        rows.append([name, mesh.n_vertices, f"{eigenvalues[k] * r_M ** 2:.1f}", f"{eigenvalues[k] * edges.mean() ** 2:.3f}",
                     f"{edges.mean() / r_M:.4f}", f"{edges.max() / edges.min():.2f}", f"{face_angles(mesh).min():.1f}",
                     f"{int(valence.min())}–{int(valence.max())}"])
    return rows


def main(argv=None):
    """Run the comparison; returns the table rows (summary rows first, then the worst centres)."""
    args_parser = centre_options(__doc__)
    args_parser.add_argument("--agree", type=float, default=REACH, help=f"how far the fields agree (r_M, ≤ {REACH})")
    args_parser.add_argument("--top", type=int, default=10, help="worst centres listed per mesh")
    args_parser.add_argument("--mesh-stats", action="store_true", help="only the meshes' table (seconds)")
    args = args_parser.parse_args(argv)
    if not RADIUS < args.agree <= REACH:
        args_parser.error(f"--agree must be in ({RADIUS}, {REACH}]: the exact distance is propagated to {REACH} r_M")
    names = args.meshes or (["bunny"] if args.quick else ["teddy"])
    n_centres = args.vertices or (10 if args.quick else 200)
    n_seeds = args.seeds or (1 if args.quick else 3)
    k = args.k or (20 if args.quick else 100)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.mesh_stats:
        rows = mesh_statistics(names, k)
        write_report(args.out, "locality_meshes", command_line("locality_causes.py", argv), [
            f"λ_k r_M²: how fine v_LB's finest eigenfunction (k = {k}) is in units of r_M (Weyl's law: about k on any "
            "surface); λ_k h², h = mean edge: how well the mesh resolves it.",
            "",
            *markdown_table(["mesh", "|V|", "λ_k r_M²", "λ_k h²", "mean edge / r_M", "longest / shortest edge",
                             "smallest angle (°)", "valence"], rows),
        ])
        return rows
    summary, worst_rows = [], []
    for name in names:
        mesh = load(name)
        fields.laplace_beltrami_eigenpairs(mesh, k)
        runs = {RADIUS: [], args.agree: []}
        seeds, centres = [], []
        for seed in range(n_seeds):
            for agree, results in runs.items():
                # A fresh generator per run: the same centres and the same fields both ways.
                generator = np.random.default_rng(seed)
                drawn = torch.from_numpy(generator.choice(mesh.n_vertices, n_centres, replace=False))
                results.append(locality_errors(mesh, drawn, k, generator, "exact", agree=agree))
            seeds += [seed] * n_centres
            centres.append(drawn)
        centres = torch.cat(centres)
        errors = torch.cat([result[0] for result in runs[RADIUS]])
        agreeing = torch.cat([result[0] for result in runs[args.agree]])
        reach = torch.cat([result[1] for result in runs[RADIUS]])
        speeds = torch.cat([result[5] for result in runs[RADIUS]])
        angles = face_angles(mesh)
        corners = mesh.vertices[mesh.faces]
        edges = (corners - corners.roll(1, dims=1)).norm(dim=2)  # (|F|, 3) side lengths
        qualities = [ball_quality(mesh, int(c), angles, edges) for c in centres]
        smallest_angle = torch.tensor([q[0] for q in qualities], dtype=errors.dtype)
        spacing = torch.tensor([q[2] for q in qualities], dtype=errors.dtype)
        gaps = (RADIUS - reach) / spacing  # -inf beyond the propagation
        close = gaps < CLOSE
        valence = torch.bincount(mesh.faces.flatten(), minlength=mesh.n_vertices)
        thesis = THESIS[SUBDIVIDED.get(name, (name,))[0]]
        rng = np.random.default_rng(0)
        size = min(THESIS_CENTRES, len(errors))
        maxima = np.array([errors.numpy()[rng.choice(len(errors), size, replace=False)].max() for _ in range(DRAWS)])
        quantiles = torch.tensor([0.5, 0.99], dtype=errors.dtype)
        finite = torch.isfinite(reach)

        def rank_correlation(values):
            return f"{scipy.stats.spearmanr(errors[finite].numpy(), values[finite].numpy())[0]:+.2f}"

        summary.append([
            name, mesh.n_vertices, len(errors),
            " / ".join(f"{q:.1e}" for q in torch.quantile(errors, quantiles)) + f" / {errors.max():.1e}",
            " / ".join(f"{q:.1e}" for q in torch.quantile(agreeing, quantiles)) + f" / {agreeing.max():.1e}",
            f"{thesis:.1e}", f"{100 * float((errors > thesis).double().mean()):.1f} %",
            f"{100 * float((maxima <= thesis).mean()):.0f} %", f"{np.median(maxima):.1e}",
            rank_correlation(reach), rank_correlation(speeds), rank_correlation(smallest_angle),
            f"{int(close.sum())}", f"{errors[~close].max():.1e}" if (~close).any() else "–",
        ])
        for i in errors.argsort(descending=True)[: args.top].tolist():
            angle, ratio, _ = qualities[i]
            worst_rows.append([
                name, int(centres[i]), seeds[i], f"{errors[i]:.2e}", f"{agreeing[i]:.2e}",
                f"{errors[i] / agreeing[i]:.0f}", f"{reach[i]:.2f}", f"{gaps[i]:.1f}", f"{speeds[i]:.2f}",
                f"{angle:.1f}", f"{ratio:.2f}", int(valence[centres[i]]), f"{spacing[i]:.4f}",
            ])
        print(f"{name} done", file=sys.stderr)
    agree = f"agreeing to {args.agree:g} r_M"
    write_report(args.out, "locality_causes", command_line("locality_causes.py", argv), [
        f"locality.py's experiment (exact balls, d = {RADIUS} r_M, v_LB with k = {k}, seeds 0–{n_seeds - 1}, "
        f"{n_centres} centres each, t = 0.2 r_M, n = 60), once as Fig. 6.7 and once with the same v_in used out to "
        f"{args.agree:g} r_M. Errors / r_M. \"max of 200 ≤ thesis\": share of {DRAWS} draws of 200 of our centres "
        "whose max is at or below the thesis's max; ρ: Spearman rank correlation with the error over all centres.",
        "",
        *markdown_table(["mesh", "|V|", "centres", "median / 99th pct / max", f"the same, {agree}", "thesis max",
                         "ours above it", "max of 200 ≤ thesis", "median max of 200", "ρ(extent)",
                         "ρ(\\|v_in\\| at centre)", "ρ(smallest angle of F_in)", f"centres < {CLOSE:g} rings from d",
                         f"max, ≥ {CLOSE:g} rings from d"], summary),
        "",
        f"The {args.top} worst centres per mesh (gap = (d − extent) / mean edge length on F_in, in rings):",
        "",
        *markdown_table(["mesh", "centre", "seed", "error", f"error, {agree}", "ratio", "extent / r_M", "gap (rings)",
                         "\\|v_in\\| at centre", "smallest angle of F_in (°)", "largest edge ratio of a face",
                         "valence", "mean edge / r_M"], worst_rows),
    ])
    return summary + worst_rows


if __name__ == "__main__":
    main()
