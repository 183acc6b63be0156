"""Flowlines around singular points (Fig. 6.9): a source, a sink, a vortex and a saddle.

On a flat square grid ([-1, 1]², centred at the singular point) with f = x² + y²:
source v = grad f, sink v = −grad f, vortex v = J grad f, and saddle v = grad(x² − y²), each
normalized; flowlines from every vertex for t = 0.2 r_M (the thesis's value), drawn over the
field norm. Writes one PNG per case and a 2×2 composite; the table gives, per case, the length
of the flowline from the singular vertex (it should be ~0) and the median length.

    python benchmarks/experiments/singularities.py           # 40×40 cells
    python benchmarks/experiments/singularities.py --quick   # 16×16 cells, small images
"""
import sys
from pathlib import Path

import numpy as np

sys.path[:0] = [str(Path(__file__).resolve().parents[2]), str(Path(__file__).resolve().parent)]
from common import command_line, markdown_table, parser, quiet_flowlines, write_report  # noqa: E402
from matplotlib.image import imsave  # noqa: E402
from torchflow import fields, meshes  # noqa: E402
from torchflow.viz import render  # noqa: E402


def cases(mesh):
    """Name -> unnormalized field."""
    x, y = mesh.vertices[:, 0], mesh.vertices[:, 1]
    bowl = fields.gradient(mesh, x**2 + y**2)
    return {
        "source": bowl,
        "sink": -bowl,
        "vortex": fields.rotate(mesh, bowl),
        "saddle": fields.gradient(mesh, x**2 - y**2),
    }


def main(argv=None):
    """Render the four cases; returns the table rows."""
    args_parser = parser(__doc__)
    args_parser.add_argument("--cells", type=int, default=None, help="grid cells per side (even)")
    args = args_parser.parse_args(argv)
    cells = args.cells or (16 if args.quick else 40)
    size = (320, 320) if args.quick else (800, 800)
    args.out.mkdir(parents=True, exist_ok=True)

    mesh = meshes.grid(cells, cells, size=(2.0, 2.0))
    centre = (cells // 2) * (cells + 1) + cells // 2  # the vertex at the origin
    t = 0.2 * mesh.characteristic_length
    rows, images = [], []
    for name, raw in cases(mesh).items():
        v, _ = fields.normalize(mesh, raw)
        # The source's lines leave the square at its border: that is the field, not a blow-up.
        flow = quiet_flowlines(mesh, v, t)
        lengths = flow.lengths()
        image = render(
            mesh, flow, fields.norm(mesh, v), path=args.out / f"singularity_{name}.png", camera="top", size=size,
            title=f"{name}, t = 0.2 r_M", colorbar_title="|v|",
        )
        images.append(np.asarray(image))
        rows.append([name, f"{lengths[centre]:.1e}", f"{lengths.median():.3f}", f"{lengths.max():.3f}",
                     int(flow.escaped.sum()), image.backend])
        print(f"{name} done", file=sys.stderr)
    composite = np.concatenate([np.concatenate(images[:2], 1), np.concatenate(images[2:], 1)], 0)
    png = args.out / "singularities.png"
    imsave(png, composite)
    write_report(args.out, "singularities", command_line("singularities.py", argv), [
        f"Flat grid [-1, 1]², {cells}×{cells} cells ({mesh.n_vertices} V), fields normalized, t = 0.2 r_M "
        f"(r_M = {mesh.characteristic_length:.4f}), {flow.n_samples} samples, flowlines from every vertex. "
        f"Images: singularity_<case>.png and the composite {png.name}.",
        "",
        *markdown_table(["case", "length at the singular vertex", "median length", "max length", "escaped",
                         "renderer"], rows),
    ])
    return rows


if __name__ == "__main__":
    main()
