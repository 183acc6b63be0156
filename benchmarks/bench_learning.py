"""A learned flow on meshes it was not trained on: the thesis's derivation, the stable one, ``auto``.

Task: a network predicts a tangent field from local geometry, and the flow of the vertex
positions along it must land where the exact flowlines of a known field land. The known
field is the rotation about the z axis through the mesh's centroid, projected onto the faces
and normalized (eq. 5.3); its exact flowlines are traced face by face
(:func:`torchflow.trace`, exact for the piecewise-constant field) for t = 0.2 r_M.

Model: ``MLPField(hidden=(32, 32), normalized=True)`` (face centroid and normal in, a face
vector out), then ``nn.functional.flow`` of the positions with ``scheme`` = ``thesis``,
``stable`` or ``auto``; the baseline replaces the flow by a diffusion block
exp(−τ M⁻¹ L) X with a learned τ (DiffusionNet's). Training: Adam (lr 1e-2) on the clean
meshes bunny, spot and hand, the loss the mean over them of the squared end-point error in
units of r_M. Error of a mesh: RMS of |X̂(t) − X*(t)| over the vertices divided by the RMS
of the exact displacement |X*(t) − X|, so 1 is "no better than not moving".

Held out: cow (pinch vertex, fold-overs), camelhead (open, slivers), demosthenes (open),
frog (slivers) and icospheres of 2562 vertices jittered by 0.3 and 0.4 of the edge length.

    python benchmarks/bench_learning.py              # the table, in benchmarks/out/bench_learning.md
    python benchmarks/bench_learning.py --quick      # seconds: few steps, small meshes
"""
import argparse
import math
import sys
import time
import warnings
from datetime import date
from pathlib import Path

import torch

sys.path[:0] = [str(Path(__file__).resolve().parents[1]), str(Path(__file__).resolve().parent)]
import torchflow as tf  # noqa: E402
from torchflow import fields, meshes  # noqa: E402
from torchflow.nn import MLPField, functional  # noqa: E402
from torchflow.operators import cotan_laplacian, csr_tensor  # noqa: E402

from experiments.common import SHARED_MESHES, load_shared  # noqa: E402

TRAIN = ("bunny.obj", "spot.obj", "hand.obj")
HELD_OUT = ("cow.obj", "camelhead.off", "demosthenes.obj", "frog.obj")
MODELS = ("thesis", "stable", "auto", "diffusion")
FLOW_TIME = 0.2  # in units of r_M


def rotation_field(mesh):
    """The rotation about z through the centroid, projected onto the faces and normalized."""
    arm = mesh.face_centroids - mesh.vertices.mean(0)
    axis = torch.tensor([0.0, 0.0, 1.0], dtype=mesh.dtype).expand_as(arm)
    return fields.normalize(mesh, fields.project(mesh, torch.linalg.cross(axis, arm)))[0]


def jittered_icosphere(level, fraction, seed=0):
    """An icosphere whose vertices moved by up to ``fraction`` of the mean edge length."""
    mesh = meshes.icosphere(level)
    generator = torch.Generator().manual_seed(seed)
    step = torch.rand(mesh.n_vertices, 3, generator=generator, dtype=torch.float64) * 2 - 1
    step = step / step.norm(dim=1, keepdim=True).clamp_min(1e-12)
    step = step * torch.rand(mesh.n_vertices, 1, generator=generator, dtype=torch.float64)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", tf.MeshWarning)
        return tf.TriMesh(mesh.vertices + fraction * mesh.mean_edge_length * step, mesh.faces)


class Case:
    """A mesh, its exact end points X*(t) and the flow time."""

    def __init__(self, name, mesh):
        self.name, self.mesh = name, mesh
        self.t = FLOW_TIME * mesh.characteristic_length
        paths = tf.trace(mesh, rotation_field(mesh), torch.arange(mesh.n_vertices), max_time=self.t)
        last = (paths.counts - 1).clamp_min(0)
        self.target = paths.points[torch.arange(mesh.n_vertices), last]
        self.scale = float(torch.linalg.vector_norm(self.target - mesh.vertices, dim=1).square().mean().sqrt())
        self._diffusion = None

    def diffusion_operator(self):
        """−M⁻¹ L as CSR (pattern, values): the diffusion baseline's generator at τ = 1."""
        if self._diffusion is None:
            L = cotan_laplacian(self.mesh).to_sparse_csr()
            inverse_mass = 1.0 / self.mesh.vertex_areas  # the lumped mass matrix's diagonal
            rows = torch.repeat_interleave(torch.arange(self.mesh.n_vertices), (L.crow_indices()[1:] - L.crow_indices()[:-1]))
            self._diffusion = (L.crow_indices(), L.col_indices(), -L.values() * inverse_mass[rows])
        return self._diffusion


def predict(model, case, network, log_tau):
    """X̂(t) (|V|, 3) of one model on one case, and the scheme that ran."""
    mesh = case.mesh
    if model == "diffusion":
        crow, col, values = case.diffusion_operator()
        A = csr_tensor(crow, col, values * torch.exp(log_tau), (mesh.n_vertices, mesh.n_vertices))
        return tf.expm_multiply(A, mesh.vertices, torch.tensor([0.0, case.t], dtype=mesh.dtype))[-1], "diffusion"
    out, info = functional.flow(mesh, network(mesh), t=case.t, n=2, scheme=model, return_info=True)
    return out[-1], info.schemes[0].scheme


def error(model, case, network, log_tau):
    """(the case's relative end-point error, the scheme that ran)."""
    with torch.no_grad():
        prediction, scheme = predict(model, case, network, log_tau)
    distance = torch.linalg.vector_norm(prediction - case.target, dim=1)
    return float(distance.square().mean().sqrt()) / case.scale, scheme


def train(model, cases, steps, seed=0):
    """A network (and τ) trained on ``cases``; returns them and the median step time."""
    torch.manual_seed(seed)
    network = MLPField(hidden=(32, 32), normalized=True)
    log_tau = torch.tensor(math.log(1e-3), dtype=torch.float64, requires_grad=True)
    parameters = [log_tau] if model == "diffusion" else list(network.parameters())
    optimizer = torch.optim.Adam(parameters, lr=1e-2)
    seconds = []
    for _ in range(steps):
        start = time.perf_counter()
        optimizer.zero_grad()
        loss = sum(
            (torch.linalg.vector_norm(predict(model, case, network, log_tau)[0] - case.target, dim=1) / case.scale)
            .square().mean()
            for case in cases
        ) / len(cases)
        loss.backward()
        optimizer.step()
        seconds.append(time.perf_counter() - start)
    return network, log_tau, sorted(seconds)[len(seconds) // 2]


def cases_for(quick):
    if quick:
        return [Case("icosphere 642", meshes.icosphere(3))], [Case("jittered 642 (0.4)", jittered_icosphere(3, 0.4))]
    if not SHARED_MESHES.is_dir():
        raise SystemExit(f"{SHARED_MESHES} not found: the benchmark needs the shared meshes")
    train_cases = [Case(name, load_shared(name)) for name in TRAIN]
    held_out = [Case(name, load_shared(name)) for name in HELD_OUT]
    held_out += [Case(f"icosphere 2562, jitter {f}", jittered_icosphere(4, f)) for f in (0.3, 0.4)]
    return train_cases, held_out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "out")
    args = parser.parse_args(argv)
    steps = 3 if args.quick else args.steps
    train_cases, held_out = cases_for(args.quick)
    results = {}
    for model in MODELS:
        # The thesis's flow blows up on the held-out meshes and auto says so on every call: the
        # table reports both, so their warnings are not repeated here.
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            network, log_tau, step_seconds = train(model, train_cases, steps)
            errors = {case.name: error(model, case, network, log_tau) for case in train_cases + held_out}
        results[model] = (errors, step_seconds)
        print(f"{model} done ({step_seconds:.3f} s a step)", file=sys.stderr)
    names = [case.name for case in train_cases + held_out]
    header = ["mesh", "role"] + list(MODELS)
    lines = [
        f"{date.today()}, torch {torch.__version__}, {torch.get_num_threads()} threads, float64, {steps} Adam steps; "
        f"command: `python benchmarks/bench_learning.py{' --quick' if args.quick else ''} --steps {steps}`",
        "",
        "Error of the end points, RMS |X̂(t) − X*(t)| / RMS |X*(t) − X| (1 = no better than not moving); "
        "for auto, the scheme it ran on that mesh:",
        "",
        "| " + " | ".join(header) + " |",
        "|" + "---|" * len(header),
    ]
    training = {case.name for case in train_cases}
    for name in names:
        cells = []
        for model in MODELS:
            value, scheme = results[model][0][name]
            cells.append(f"{value:.3g}" + (f" ({scheme})" if model == "auto" else ""))
        lines.append(f"| {name} | {'train' if name in training else 'held out'} | " + " | ".join(cells) + " |")
    lines.append("| step time (s), median | | " + " | ".join(f"{results[m][1]:.3f}" for m in MODELS) + " |")
    table = "\n".join(lines)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "bench_learning.md").write_text(table + "\n")
    print(table)
    return results


if __name__ == "__main__":
    main()
