"""The mesh's one cache: derived attributes and named entries in one store, cleared together."""
import pytest
import torch

import torchflow as tf
from torchflow.mesh_cache import MeshCache


def test_derived_attributes_are_kept_in_the_cache_and_recomputed_after_clear():
    mesh = tf.meshes.icosphere(1)
    areas = mesh.face_areas
    assert "face_areas" in mesh.cache and mesh.face_areas is areas
    mesh.cache.clear()
    assert "face_areas" not in mesh.cache
    again = mesh.face_areas
    assert again is not areas and torch.equal(again, areas)


def test_validation_hands_its_edge_table_to_the_cache():
    sphere = tf.meshes.icosphere(1)
    mesh = tf.TriMesh(sphere.vertices, sphere.faces)
    assert "edge_topology" in mesh.cache
    unvalidated = tf.TriMesh(mesh.vertices, mesh.faces, validate=False)
    assert "edge_topology" not in unvalidated.cache
    assert torch.equal(unvalidated.edges, mesh.edges)


def test_operators_and_eigenpairs_are_named_entries():
    mesh = tf.meshes.icosphere(2)
    builder = tf.operators.CovariantDerivative.of(mesh)
    assert tf.operators.CovariantDerivative.of(mesh) is builder
    tf.fields.laplace_beltrami_eigenpairs(mesh, 3)
    assert {"covariant_derivative", "lb_eigenpairs"} <= set(mesh.cache.names())
    mesh.cache.clear("covariant_derivative")
    assert tf.operators.CovariantDerivative.of(mesh) is not builder
    assert "lb_eigenpairs" in mesh.cache


def test_a_misspelt_name_is_refused():
    cache = MeshCache()
    with pytest.raises(KeyError, match="not a mesh cache entry.*covariant_derivative"):
        cache.get("covariant_derivatives", lambda: 1)
    with pytest.raises(KeyError, match="face_area'"):
        cache.peek("face_area")
