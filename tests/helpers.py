"""Test helpers: small generated meshes, random fields, the real meshes of ../shared when present,
and the repository's own scripts (benchmarks, examples) loaded as modules."""
import importlib.util
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

from torchflow import TriMesh

REPOSITORY = Path(__file__).resolve().parents[1]
SHARED_MESHES = REPOSITORY.parent / "shared" / "meshes"


def load_script(relative_path):
    """A script of this repository (e.g. ``"benchmarks/bench_expm.py"``) loaded as a module."""
    path = REPOSITORY / relative_path
    spec = importlib.util.spec_from_file_location(path.stem, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def shared_mesh_path(name):
    """Path of a mesh in ../shared/meshes, or skip the test with a reason when it is absent."""
    path = SHARED_MESHES / name
    if not path.is_file():
        pytest.skip(f"{path} not found: the shared test meshes are not next to this checkout")
    return path


def bumpy_sphere(subdivisions=2, *, seed=0, amplitude=0.15, dtype=torch.float64):
    """An icosphere with randomly displaced vertices: irregular, curved, closed."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions)
    rng = np.random.default_rng(seed)
    vertices = sphere.vertices * (1.0 + amplitude * rng.uniform(-1, 1, size=(len(sphere.vertices), 1)))
    return TriMesh(vertices, sphere.faces, dtype=dtype)


def random_tangent_field(mesh, *, seed=0):
    """A random (|F|, 3) field projected to the face planes."""
    generator = torch.Generator().manual_seed(seed)
    v = torch.randn(mesh.n_faces, 3, generator=generator, dtype=torch.float64).to(mesh.dtype)
    normals = mesh.face_normals
    return v - (v * normals).sum(1, keepdim=True) * normals


class MatrixFree:
    """A linear operator known only through ``.shape`` and ``matmul`` (for matrix-free tests)."""

    def __init__(self, matrix):
        self.matrix = matrix
        self.shape = matrix.shape

    def matmul(self, X):
        return self.matrix @ X


#: Devices a device-capable test runs on: the CPU, and CUDA (skipped where there is none).
DEVICES = ["cpu", pytest.param("cuda", marks=pytest.mark.skipif(not torch.cuda.is_available(), reason="CUDA is not available"))]
