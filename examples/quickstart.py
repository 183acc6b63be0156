"""A tour of the Python API on built-in meshes: fields, flowlines, the exponential, a picture.

    python examples/quickstart.py [--out examples/out]
"""
import argparse
from pathlib import Path

import torchflow as tf
from torchflow import fields


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    parser.add_argument("--subdivisions", type=int, default=4)
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)

    mesh = tf.meshes.icosphere(args.subdivisions)
    print(mesh, f"r_M = {mesh.characteristic_length:.4f}")

    # The thesis's analytic case: β grad Z on the unit sphere, against its exact flow.
    case = fields.sphere.height_gradient(mesh)
    lines = tf.flowlines(mesh, case.field, 0.2 * mesh.characteristic_length, 30)
    exact = case.exact_flow(mesh.vertices, lines.times)
    error = float((lines.points - exact).norm(dim=-1).max()) / mesh.characteristic_length
    print(f"β grad Z: max error {error:.2e} r_M with {lines.info.matvecs} products with D_v")

    # A random Laplace–Beltrami field, its flowlines and a picture coloured by |v|.
    v = fields.random_lb_field(mesh, k=50, seed=1)
    lines = tf.flowlines(mesh, v, 0.1 * mesh.characteristic_length)
    print(f"v_LB: {lines.n_samples} samples from each of {mesh.n_vertices} vertices, {int(lines.escaped.sum())} escaped")
    lines.save(args.out / "lines.ply")

    # The same exponential by hand, and the independent ODE cross-check.
    D = tf.covariant_derivative(mesh, v)
    krylov = tf.expm_multiply(D, mesh.vertices, lines.times)
    ode = tf.expm_multiply(D, mesh.vertices, lines.times, method="ode", rtol=1e-10, atol=1e-12)
    print(f"krylov vs torchdiffeq: {float((krylov - ode).abs().max()):.1e}")

    try:
        from torchflow.viz import render
    except ImportError:
        print("install torchflow[viz] for pictures")
        return
    image = render(mesh, lines, face_values=fields.norm(mesh, v), path=args.out / "quickstart.png", colorbar_title="|v|")
    print(f"picture: {args.out / 'quickstart.png'} ({image.backend})")


if __name__ == "__main__":
    main()
