"""One process of the DDP gradient test (test_ddp.py), or its single-process reference.

    python tests/ddp_worker.py RANK WORLD_SIZE PORT OUT.pt

joins a gloo group on tcp://127.0.0.1:PORT, takes the meshes rank, rank + W, … of
:func:`dataset`, runs one forward and backward of :func:`loss` under
DistributedDataParallel and saves the (all-reduced, averaged) parameter gradients.
"""
import os
import sys
from datetime import timedelta

import torch

import torchflow as tf
from torchflow import fields
from torchflow.nn import MLPField
from torchflow.nn.functional import flow

TIMES = dict(t=0.4, n=3)


def dataset():
    """Four small meshes with the flowlines of the rotation about z through their centre as targets."""
    meshes = [
        tf.meshes.icosphere(1),
        tf.meshes.torus(major_sections=12, minor_sections=6),
        tf.meshes.grid(4, 4),
        tf.meshes.icosphere(2, radius=0.5),
    ]
    targets = []
    for mesh in meshes:
        axis = torch.tensor([0.0, 0.0, 1.0], dtype=mesh.dtype).expand(mesh.n_faces, 3)
        spin = torch.linalg.cross(axis, mesh.face_centroids, dim=1)
        targets.append(flow(mesh, fields.project(mesh, spin), tol=1e-12, batch="loop", **TIMES))
    return meshes, targets


def model():
    torch.manual_seed(0)
    return MLPField(hidden=(16,))


def loss(network, meshes, targets):
    """Mean over the meshes of the mean squared distance of their flowlines to the targets."""
    predictions = flow(meshes, network(meshes), tol=1e-12, batch="loop", **TIMES)
    return sum(((p - q) ** 2).sum(-1).mean() for p, q in zip(predictions, targets)) / len(meshes)


def gradients(network, meshes, targets):
    network.zero_grad()
    loss(network, meshes, targets).backward()
    return [p.grad.detach().clone() for p in network.parameters()]


def main(rank, world_size, port, out):
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel

    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world_size, timeout=timedelta(seconds=60)
    )
    try:
        meshes, targets = dataset()
        network = DistributedDataParallel(model())
        grads = gradients(network, meshes[rank::world_size], targets[rank::world_size])
    finally:
        dist.destroy_process_group()
    partial = f"{out}.partial"
    torch.save(grads, partial)
    os.replace(partial, out)


if __name__ == "__main__":
    main(int(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
