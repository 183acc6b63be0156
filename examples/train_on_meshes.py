"""One network for the flows of many meshes, trained in one process or under torchrun.

Every mesh m of a generated dataset (spheres, tori and flat grids of random sizes and
resolutions, plus the shared bunny and spot when ../shared/meshes is present) spins
about the z axis through its centroid c_m at its own angular speed ω_m:

    v*_m = P (ω_m ẑ × (x − c_m)),   targets X*_m(s_i) = exp(s_i D_{v*_m}) X_m

(a rigid rotation on the spheres and tori, its tangent part elsewhere). One
``MLPField`` sees each face's position, normal and the vertex feature ω_m and predicts
v_m; the loss is the mean squared distance between ``Flow``'s flowlines of v_m and the
targets, / r_M², averaged over the meshes. The loss is also reported on meshes the
network never trained on.

The meshes come from a ``torchflow.data.MeshDataset`` (each prepared once for the layer;
with ``--cache-dir`` the shared files are kept parsed on disk between runs) and are
batched by a ``DataLoader`` whose ``collate`` keeps meshes of different sizes as lists.

    python examples/train_on_meshes.py [--epochs 30] [--out examples/out] [--quick] [--cache-dir DIR]
    torchrun --standalone --nproc_per_node 2 examples/train_on_meshes.py --quick

Under torchrun each process takes every W-th training mesh and the model is wrapped
in ``DistributedDataParallel`` (gloo on the CPU, NCCL on GPUs), which averages the
gradients: the same steps as one process on all meshes.
"""
import argparse
import os
import time
from pathlib import Path

import torch
from torch.utils.data import DataLoader

import torchflow as tf
from torchflow import fields
from torchflow.data import MeshDataset, collate
from torchflow.nn import Flow, MLPField

SHARED_MESHES = Path(__file__).resolve().parents[1].parent / "shared" / "meshes"
FLOW_TIME, SAMPLES = 0.6, 4


def generated_meshes(count, quick, generator):
    """``count`` spheres, tori and grids of random sizes (and resolutions unless quick)."""
    meshes = []
    for i in range(count):
        u = torch.rand(3, generator=generator, dtype=torch.float64).tolist()
        scale = 0.5 + 1.5 * u[0]
        if i % 3 == 0:
            mesh = tf.meshes.icosphere(2 if quick else 2 + (i // 3) % 2, radius=scale)
        elif i % 3 == 1:
            sections = 12 if quick else 24 + 12 * ((i // 3) % 2)
            mesh = tf.meshes.torus(scale, scale * (0.25 + 0.3 * u[1]), major_sections=2 * sections, minor_sections=sections)
        else:
            cells = 8 if quick else 16 + 8 * ((i // 3) % 2)
            mesh = tf.meshes.grid(cells, cells, size=(scale, scale * (0.6 + 0.8 * u[1])))
        shift = torch.tensor([u[2] - 0.5, 0.5 - u[2], 0.0], dtype=torch.float64)
        meshes.append(mesh.with_vertices(mesh.vertices + shift))
    return meshes


def shared_meshes():
    """The files of the clean closed shared meshes that are small (bunny, spot), where present."""
    return [SHARED_MESHES / name for name in ("bunny.obj", "spot.obj") if (SHARED_MESHES / name).is_file()]


def with_target(mesh, generator, flow):
    """(mesh, vertex features (|V|, 1) holding ω, target flowlines (n, |V|, 3))."""
    omega = 0.5 + torch.rand((), generator=generator, dtype=torch.float64)
    areas = mesh.face_areas.unsqueeze(1)
    centre = (mesh.face_centroids * areas).sum(0) / areas.sum()
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=mesh.dtype).expand(mesh.n_faces, 3)
    spin = fields.project(mesh, omega * torch.linalg.cross(axis, mesh.face_centroids - centre, dim=1))
    with torch.no_grad():
        target = flow(mesh, spin)
    return mesh, torch.full((mesh.n_vertices, 1), float(omega), dtype=mesh.dtype), target


def loss(network, flow, batch):
    """Mean over the batch's meshes of the mean squared flowline distance / r_M².

    ``batch`` is what :func:`torchflow.data.collate` makes of (mesh, features, target)
    items: a list of meshes, a list of features and a list of targets.
    """
    meshes, features, targets = batch
    predicted = flow(meshes, network(meshes, features))
    terms = [((p - target) ** 2).sum(-1).mean() / mesh.characteristic_length**2
             for p, mesh, target in zip(predicted, meshes, targets)]
    return sum(terms) / len(terms)


def setup_distributed():
    """(rank, world size); joins the process group that torchrun describes in the environment."""
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size == 1:
        return 0, 1
    import torch.distributed as dist

    dist.init_process_group("nccl" if torch.cuda.is_available() else "gloo")
    return dist.get_rank(), world_size


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--meshes", type=int, default=12, help="generated training meshes (default 12)")
    parser.add_argument("--epochs", type=int, default=30, help="passes over the training meshes (default 30)")
    parser.add_argument("--batch", type=int, default=3, help="meshes per step and process (default 3)")
    parser.add_argument("--lr", type=float, default=1e-2, help="Adam's learning rate (default 1e-2)")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per process (default 1: on meshes this small more threads only add "
                             "overhead; 30 epochs took 34 s with 1 and ~30 s an epoch with 2 on a busy 2-core machine)")
    parser.add_argument("--out", type=Path, default=Path("examples/out"))
    parser.add_argument("--no-shared", action="store_true", help="leave out the shared meshes")
    parser.add_argument("--quick", action="store_true", help="6 small meshes, 12 epochs: seconds")
    parser.add_argument("--cache-dir", type=Path, default=None,
                        help="keep the parsed mesh files on disk in this folder between runs (default: no disk cache)")
    args = parser.parse_args(argv)
    n_meshes, epochs = (6, 12) if args.quick else (args.meshes, args.epochs)
    torch.set_num_threads(args.threads)
    rank, world_size = setup_distributed()
    main_process = rank == 0

    generator = torch.Generator().manual_seed(0)
    flow = Flow(t=FLOW_TIME, n=SAMPLES)
    sources = generated_meshes(n_meshes, args.quick, generator)
    if not (args.quick or args.no_shared):
        sources += shared_meshes()
    held_out = generated_meshes(3, args.quick, torch.Generator().manual_seed(1))
    # The dataset keeps its meshes, so their per-mesh precomputation is paid once for all epochs.
    train = [with_target(mesh, generator, flow) for mesh in MeshDataset(sources, cache_dir=args.cache_dir)]
    held_out = [with_target(mesh, generator, flow) for mesh in MeshDataset(held_out)]
    # Equal shares, so every process takes the same number of steps (DDP syncs each one).
    share = len(train) // world_size
    mine = train[rank::world_size][:share]

    torch.manual_seed(0)
    network = MLPField(vertex_features=1, hidden=(32, 32))
    model = network
    if world_size > 1:
        from torch.nn.parallel import DistributedDataParallel

        model = DistributedDataParallel(network)
    optimizer = torch.optim.Adam(model.parameters(), lr=args.lr)
    if main_process:
        sizes = sorted(mesh.n_vertices for mesh, _, _ in train)
        print(f"{len(train)} training meshes ({sizes[0]}–{sizes[-1]} vertices), {len(held_out)} held out, "
              f"{world_size} process(es), {share} meshes each, batches of {args.batch}")

    from tqdm import tqdm

    history = {"train": [], "held out": []}
    start = time.perf_counter()
    for epoch in tqdm(range(epochs), desc="epochs", disable=not main_process, leave=False):
        # In this process (no workers): the items keep their caches, and each epoch's order is
        # the permutation seeded by the epoch, as in every process.
        order = torch.randperm(len(mine), generator=torch.Generator().manual_seed(epoch)).tolist()
        total = 0.0
        for batch in DataLoader(mine, batch_size=args.batch, sampler=order, collate_fn=collate):
            optimizer.zero_grad()
            value = loss(model, flow, batch)
            value.backward()
            optimizer.step()
            total += float(value.detach()) * len(batch[0])
        history["train"].append(total / len(mine))
        with torch.no_grad():
            history["held out"].append(float(loss(network, flow, collate(held_out))))
    elapsed = time.perf_counter() - start
    if world_size > 1:
        import torch.distributed as dist

        # Each process saw its own meshes: average their training losses for the report.
        losses = torch.tensor(history["train"], dtype=torch.float64)
        dist.all_reduce(losses)
        history["train"] = (losses / world_size).tolist()
        dist.destroy_process_group()
    if not main_process:
        return None
    for name, values in history.items():
        print(f"{name:>8} loss: epoch 0 {values[0]:.3e} → epoch {epochs - 1} {values[-1]:.3e} "
              f"({values[-1] / values[0]:.2g}×)")
    print(f"{epochs} epochs in {elapsed:.1f} s")
    plot(history, network, flow, held_out, args.out, small=args.quick)
    return history


def plot(history, network, flow, held_out, out, *, small):
    """Loss curves and the learned flowlines on a held-out mesh, written to ``out/train_on_meshes.png``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from torchflow import viz

    out.mkdir(parents=True, exist_ok=True)
    mesh, h, target = held_out[1]
    with torch.no_grad():
        v = network(mesh, h)
        lines = flow(mesh, v)
    size = (320, 280) if small else (640, 560)
    error = torch.linalg.vector_norm(lines[-1] - target[-1], dim=1) / mesh.characteristic_length
    image = viz.render(mesh, lines, face_values=torch.linalg.vector_norm(v, dim=1), size=size, colorbar_title="|v|")
    figure, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    for name, values in history.items():
        axes[0].semilogy(values, label=name)
    axes[0].set(title="loss (mean squared flowline distance / r_M²)", xlabel="epoch")
    axes[0].legend()
    axes[1].imshow(image)
    axes[1].set_title(f"held-out torus, learned flowlines (max error {float(error.max()):.1e} r_M)")
    axes[1].axis("off")
    figure.tight_layout()
    path = out / "train_on_meshes.png"
    partial = path.with_name(path.name + ".partial.png")
    figure.savefig(partial, dpi=100)
    plt.close(figure)
    os.replace(partial, path)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
