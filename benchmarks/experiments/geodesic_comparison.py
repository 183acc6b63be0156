"""Geodesic distance on the shared meshes: the methods of ``torchflow.geodesic`` against exact.

For the locality experiment's centres (the same 200 random vertices as ``locality.py``'s seed 0)
every method's distance is compared with exact polyhedral geodesics (tvb-gdist, MMP) on the
ball that matters there, the vertices within 0.6 r_M of the centre:

- error = |d − d_exact| / r_M over those vertices (median over centres of each centre's max,
  and the max over all centres);
- the smallest ratio d / |x − x_p| to the straight-line distance (below 1 is impossible);
- the ball F_in = {faces with a vertex at d < 0.4 r_M}: mean |F_in| and the largest number of
  faces by which a centre's ball differs from the exact one;
- time per source after the first call (the cached precomputation) and the first call.

    python benchmarks/experiments/geodesic_comparison.py            # 5 meshes, 200 centres
    python benchmarks/experiments/geodesic_comparison.py --quick    # bunny, 5 centres
"""
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, load_shared, markdown_table, parser, write_report  # noqa: E402
from locality import FILES, RADIUS  # noqa: E402
from torchflow.geodesic import geodesic_distance  # noqa: E402

#: The ball on which the distances are compared, in units of r_M.
COMPARED = 0.6
APPROXIMATE = ("heat", "robust")


def compare(mesh, centres):
    """Per method: statistics over ``centres`` (see the module docstring) as a dict."""
    r_M = mesh.characteristic_length
    points = mesh.vertices
    results = {}
    exact, timings = [], {}
    for method in ("exact",) + APPROXIMATE:
        options = {"max_distance": COMPARED * r_M} if method == "exact" else {}
        start = time.perf_counter()
        geodesic_distance(mesh, int(centres[0]), method=method, **options)
        first = time.perf_counter() - start
        start = time.perf_counter()
        distances = [geodesic_distance(mesh, int(p), method=method, **options) for p in centres]
        timings[method] = (first, (time.perf_counter() - start) / len(centres))
        if method == "exact":
            exact = distances
            continue
        errors, ratios, differences, sizes = [], [], [], []
        for p, distance, reference in zip(centres.tolist(), distances, exact):
            near = torch.isfinite(reference)
            errors.append(float((distance[near] - reference[near]).abs().max()) / r_M)
            straight = (points[near] - points[p]).norm(dim=1)
            positive = straight > 0
            ratios.append(float((distance[near][positive] / straight[positive]).min()))
            ball = (distance[mesh.faces] < RADIUS * r_M).any(1)
            reference_ball = (reference[mesh.faces] < RADIUS * r_M).any(1)
            differences.append(int((ball ^ reference_ball).sum()))
            sizes.append(int(ball.sum()))
        results[method] = dict(errors=np.array(errors), ratios=np.array(ratios), differences=np.array(differences),
                               sizes=np.array(sizes))
    exact_sizes = [int((reference[mesh.faces] < RADIUS * r_M).any(1).sum()) for reference in exact]
    results["exact"] = dict(sizes=np.array(exact_sizes))
    return results, timings


def main(argv=None):
    """Run the comparison; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--meshes", nargs="+", choices=sorted(FILES), default=None)
    args_parser.add_argument("--vertices", type=int, default=None, help="random centre vertices per mesh")
    args = args_parser.parse_args(argv)
    names = args.meshes or (["bunny"] if args.quick else list(FILES))
    n_centres = args.vertices or (5 if args.quick else 200)
    rows = []
    for name in names:
        mesh = load_shared(FILES[name])
        # The centres of locality.py's first seed.
        centres = torch.from_numpy(np.random.default_rng(0).choice(mesh.n_vertices, n_centres, replace=False))
        results, timings = compare(mesh, centres)
        for method in ("exact",) + APPROXIMATE:
            result = results[method]
            first, each = timings[method]
            if method == "exact":
                row = ["–", "–", "–", "–"]
            else:
                worst = int(result["ratios"].argmin())
                row = [f"{np.median(result['errors']):.2e}", f"{result['errors'].max():.2e}",
                       f"{result['ratios'].min():.2f} (vertex {int(centres[worst])})", int(result["differences"].max())]
            rows.append([name, mesh.n_vertices, method, *row, f"{result['sizes'].mean():.0f}",
                         f"{1e3 * each:.1f}", f"{first:.2f}"])
        print(f"{name} done", file=sys.stderr)
    header = ["mesh", "|V|", "method", "median of max error / r_M", "max error / r_M", "min d / straight line",
              "max faces of F_in wrong", "mean |F_in|", "ms per source", "first call (s)"]
    write_report(args.out, "geodesic_comparison", command_line("geodesic_comparison.py", argv), [
        f"{n_centres} centres per mesh (locality.py's seed 0); distances compared with exact (tvb-gdist, propagated "
        f"to {COMPARED} r_M) on the vertices within {COMPARED} r_M of the centre; F_in = faces with a vertex at "
        f"d < {RADIUS} r_M. Times: the exact method propagates only to {COMPARED} r_M; the first call includes "
        "the method's cached precomputation.",
        "",
        *markdown_table(header, rows),
    ])
    return rows


if __name__ == "__main__":
    main()
