"""Learning through the flow: recover a hidden v_LB field from its flowlines.

A field v* = Σ_k α*_k grad φ_k + β*_k J grad φ_k (k Laplace–Beltrami eigenfunctions)
on the Stanford bunny moves every vertex along its flowline; only those
samples X*(t_i) = exp(t_i D_v*) X are observed. A ``SpectralField`` started from random
coefficients is fitted by L-BFGS to the mean squared distance between its flowlines
(``Flow``) and the observed ones: every gradient goes through ``expm_multiply``'s adjoint.

The field is not normalized (``normalized=False``): a normalized v_LB is the same field
for every length of (α, β), a flat direction of the loss on which L-BFGS takes huge
steps and stalls. Unnormalized, the flowlines fix (α, β) itself.

    python examples/learn_field.py [--k 12] [--out examples/out] [--quick]
"""
import argparse
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

import torchflow as tf  # noqa: E402
from torchflow import viz  # noqa: E402
from torchflow.nn import Flow, SpectralField  # noqa: E402

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"


def load_mesh(quick):
    """The bunny from ../shared/meshes, or an ellipsoid when absent (or with --quick).

    An ellipsoid with three different axes rather than a sphere: the sphere's
    Laplace–Beltrami eigenvalues are repeated, so which eigenfunctions span a truncated
    basis (and hence the field to learn) would depend on the eigensolver's rounding.
    """
    path = SHARED_MESHES / "bunny.obj"
    if quick or not path.is_file():
        sphere = tf.meshes.icosphere(2 if quick else 3)
        axes = torch.tensor([1.0, 0.8, 0.6], dtype=sphere.dtype)
        return sphere.with_vertices(sphere.vertices * axes), "ellipsoid"
    return tf.TriMesh.load(path), "bunny"


def coefficients(field):
    """(2k,): the concatenated (α, β)."""
    return torch.cat([field.alpha, field.beta]).detach()


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--k", type=int, default=12, help="eigenfunctions in the field (default 12)")
    parser.add_argument("--iterations", type=int, default=60, help="L-BFGS iterations (default 60)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    parser.add_argument("--quick", action="store_true", help="small sphere, k = 4, a few iterations: seconds")
    args = parser.parse_args(argv)
    k, iterations = (4, 15) if args.quick else (args.k, args.iterations)
    args.out.mkdir(parents=True, exist_ok=True)

    mesh, name = load_mesh(args.quick)
    t = 0.2 * mesh.characteristic_length
    flow = Flow(mesh, t, 10)
    generator = torch.Generator().manual_seed(0)
    truth = SpectralField(mesh, k, normalized=False, alpha=torch.rand(k, generator=generator, dtype=torch.float64) - 0.5,
                          beta=torch.rand(k, generator=generator, dtype=torch.float64) - 0.5)
    with torch.no_grad():
        observed = flow(truth())
    model = SpectralField(mesh, k, normalized=False, alpha=torch.rand(k, generator=generator, dtype=torch.float64) - 0.5,
                          beta=torch.rand(k, generator=generator, dtype=torch.float64) - 0.5)
    scale = mesh.characteristic_length**2
    print(f"{name}: {mesh.n_vertices} vertices, k = {k}, {flow.times.numel()} samples over t = 0.2 r_M")

    # The loss is small near the optimum: no early stop on small changes.
    optimizer = torch.optim.LBFGS(
        model.parameters(), lr=1, max_iter=1, tolerance_grad=0, tolerance_change=0, line_search_fn="strong_wolfe"
    )
    losses = []

    def closure():
        optimizer.zero_grad()
        loss = ((flow(model()) - observed) ** 2).sum(-1).mean() / scale
        loss.backward()
        return loss.detach()

    start = time.perf_counter()
    for iteration in range(iterations):
        losses.append(float(optimizer.step(closure)))
        if iteration % 10 == 0 or iteration == iterations - 1:
            print(f"  iteration {iteration:3d}: loss {losses[-1]:.3e}")
    elapsed = time.perf_counter() - start
    error = float((coefficients(model) - coefficients(truth)).norm() / coefficients(truth).norm())
    print(f"{iterations} L-BFGS iterations in {elapsed:.1f} s; coefficient error |c - c*| / |c*| = {error:.2e}")

    with torch.no_grad():
        norms = [torch.linalg.vector_norm(field(), dim=1) for field in (truth, model)]
    clim = (0.0, float(max(n.max() for n in norms)))
    size = (320, 280) if args.quick else (640, 560)
    images = [viz.render(mesh, face_values=n, clim=clim, size=size, colorbar_title="|v|") for n in norms]
    figure, axes = plt.subplots(1, 4, figsize=(18, 4.5))
    axes[0].semilogy(losses)
    axes[0].set(title="loss (mean squared flowline distance / r_M²)", xlabel="L-BFGS iteration")
    axes[1].scatter(coefficients(truth), coefficients(model))
    axes[1].plot([-1, 1], [-1, 1], color="grey", lw=0.5)
    axes[1].set(title=f"(α, β): relative error {error:.1e}", xlabel="true", ylabel="recovered",
                xlim=(-0.7, 0.7), ylim=(-0.7, 0.7))
    for axis, image, title in zip(axes[2:], images, ("true |v|", "recovered |v|")):
        axis.imshow(image)
        axis.set_title(title)
        axis.axis("off")
    figure.tight_layout()
    path = args.out / "learn_field.png"
    figure.savefig(path, dpi=100)
    print(f"wrote {path}")
    return error


if __name__ == "__main__":
    main()
