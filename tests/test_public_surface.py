"""The public surface: what ``import torchflow`` gives, modules that are not shadowed, one convention."""
import importlib
import pkgutil
import subprocess
import sys
import types

import pytest
import torch

import torchflow as tf

PACKAGES = ["torchflow", "torchflow.expm", "torchflow.fields", "torchflow.nn", "torchflow.operators", "torchflow.viz"]


def test_import_gives_nn_and_a_lazy_viz():
    code = (
        "import sys, torchflow\n"
        "heavy = [name for name in ('matplotlib', 'pyvista', 'vtk') if name in sys.modules]\n"
        "assert not heavy, heavy\n"
        "assert torchflow.nn.Flow and torchflow.nn.functional.flow and torchflow.nn.MLPField\n"
        "assert callable(torchflow.viz.render) and callable(torchflow.viz.plot_series)\n"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stderr


@pytest.mark.parametrize("package", PACKAGES)
def test_every_exported_name_resolves(package):
    module = importlib.import_module(package)
    missing = [name for name in module.__all__ if not hasattr(module, name)]
    assert not missing


@pytest.mark.parametrize("package", PACKAGES)
def test_no_submodule_is_shadowed_by_a_name_of_its_package(package):
    module = importlib.import_module(package)
    shadowed = []
    for info in pkgutil.iter_modules(module.__path__):
        if info.name == "__main__":
            continue
        importlib.import_module(f"{package}.{info.name}")
        if not isinstance(getattr(module, info.name), types.ModuleType):
            shadowed.append(info.name)
    assert not shadowed, f"{package}: these names are not their modules: {shadowed}"


def test_methods_declare_whether_they_record_their_steps():
    methods = tf.expm.METHODS
    assert {name: method.records_steps for name, method in methods.items()} == {
        "krylov": True, "taylor": False, "ode": False, "dense": False,
    }
    assert all(method.name == name for name, method in methods.items())


@pytest.mark.parametrize(
    "build",
    [
        lambda mesh, value: tf.nn.FaceField(mesh, init=value.expand(mesh.n_faces, 3)),
        lambda mesh, value: tf.nn.PotentialField(mesh, f=value.expand(mesh.n_vertices)),
        lambda mesh, value: tf.nn.SpectralField(mesh, 3, alpha=value.expand(3)),
    ],
    ids=["FaceField", "PotentialField", "SpectralField"],
)
def test_field_modules_refuse_initial_values_of_another_dtype(build):
    mesh = tf.meshes.icosphere(1)
    with pytest.raises(TypeError, match="has dtype torch.float32 but the mesh is torch.float64"):
        build(mesh, torch.ones(1, dtype=torch.float32))
    build(mesh, torch.ones(1, dtype=torch.float64))
