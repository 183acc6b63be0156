"""The eigenpair disk cache under bad files and bad folders: verified on read, rebuilt, or skipped."""
import os
import re
import warnings

import numpy as np
import pytest
import torch

from torchflow import fields, meshes, operators
from torchflow.fields import CacheWarning, spectral

K = 3  # φ_0 and the l = 1 triple of the sphere: a whole eigenvalue cluster, so the vectors are unique
COUNT = K + 1


def fresh(dtype=torch.float64):
    """A new mesh object each time: nothing kept in memory, so only the disk cache can answer."""
    return meshes.icosphere(1, dtype=dtype)


def entry(cache, mesh, count=COUNT):
    return cache / f"lb-eigenpairs-{spectral.mesh_hash(mesh)}-{count}.npz"


def residual(mesh, values, vectors):
    """max_k ‖L φ_k − λ_k A_V φ_k‖ / ‖L φ_k‖ over the non-constant pairs, with the torch operators."""
    L = operators.cotan_laplacian(mesh).to(torch.float64)
    vectors, values = vectors.to(torch.float64), values.to(torch.float64)
    applied = (L @ vectors)[:, 1:]
    wanted = mesh.vertex_areas.to(torch.float64)[:, None] * vectors[:, 1:] * values[1:]
    return float(((applied - wanted).norm(dim=0) / applied.norm(dim=0)).max())


@pytest.fixture(scope="module")
def solved():
    """The eigenpairs without any disk cache: what a recovered run must give."""
    return fields.laplace_beltrami_eigenpairs(fresh(), K)


@pytest.fixture
def cache(tmp_path):
    folder = tmp_path / "cache"
    fields.laplace_beltrami_eigenpairs(fresh(), K, cache_dir=folder)
    assert [path.name for path in folder.iterdir()] == [entry(folder, fresh()).name]
    return folder


def cache_warnings(call):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = call()
    # A file object left open on a bad zip would show up here (not only at interpreter exit).
    assert not [record for record in caught if issubclass(record.category, ResourceWarning)]
    return result, [str(record.message) for record in caught if issubclass(record.category, CacheWarning)]


def no_solve(monkeypatch):
    monkeypatch.setattr(spectral, "_solve_eigenpairs", lambda *args: pytest.fail("solved instead of reading the cache"))


def assert_recovered(cache, solved, monkeypatch, *wrong):
    """One CacheWarning naming the file and the fault; the true eigenpairs; a good file in its place."""
    path = entry(cache, fresh())
    (values, vectors), messages = cache_warnings(
        lambda: fields.laplace_beltrami_eigenpairs(fresh(), K, cache_dir=cache))
    assert len(messages) == 1, messages
    assert str(path) in messages[0] and all(re.search(words, messages[0]) for words in wrong), messages[0]
    torch.testing.assert_close(values, solved[0], rtol=0, atol=0)
    torch.testing.assert_close(vectors, solved[1], rtol=0, atol=0)
    assert residual(fresh(), values, vectors) < 1e-12
    # Replaced: the next run reads the new file, silently and without solving.
    no_solve(monkeypatch)
    (again, _), messages = cache_warnings(lambda: fields.laplace_beltrami_eigenpairs(fresh(), K, cache_dir=cache))
    assert messages == [] and torch.equal(again, values)
    assert path.is_file()


def rewrite(path, **changes):
    """Save the file's arrays again with some replaced (None: left out), as a valid zip."""
    with np.load(path) as data:
        arrays = {name: data[name] for name in data.files}
    arrays.update(changes)
    np.savez(path, **{name: value for name, value in arrays.items() if value is not None})


def test_a_truncated_file_is_rebuilt(cache, solved, monkeypatch):
    path = entry(cache, fresh())
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    assert_recovered(cache, solved, monkeypatch, "cannot be read")


def test_an_empty_file_is_rebuilt(cache, solved, monkeypatch):
    entry(cache, fresh()).write_bytes(b"")
    assert_recovered(cache, solved, monkeypatch, "cannot be read")


def test_a_zip_without_the_vectors_is_rebuilt(cache, solved, monkeypatch):
    rewrite(entry(cache, fresh()), vectors=None)
    assert_recovered(cache, solved, monkeypatch, "no vectors array")


def test_the_old_layout_without_key_and_checksum_is_rebuilt(cache, solved, monkeypatch):
    np.savez(entry(cache, fresh()), values=solved[0].numpy(), vectors=solved[1].numpy())
    assert_recovered(cache, solved, monkeypatch, "no checksum or key array", "older layout")


def test_the_eigenpairs_of_another_mesh_under_this_name_are_rebuilt(cache, solved, monkeypatch):
    other = fresh().with_vertices(fresh().vertices * 1.5)
    fields.laplace_beltrami_eigenpairs(other, K, cache_dir=cache)
    entry(cache, other).replace(entry(cache, fresh()))
    assert_recovered(cache, solved, monkeypatch, "another mesh", spectral.mesh_hash(other))


@pytest.mark.parametrize("where", ["array", "file"])
def test_flipped_bytes_are_rebuilt(cache, solved, monkeypatch, where):
    path = entry(cache, fresh())
    if where == "array":
        # A valid zip whose arrays changed after the checksum was taken.
        with np.load(path) as data:
            vectors = data["vectors"].copy()
        vectors.reshape(-1).view(np.uint8)[100] ^= 0xFF
        rewrite(path, vectors=vectors)
        assert_recovered(cache, solved, monkeypatch, "checksum")
    else:
        # The zip's own CRC of the member catches it when the array is read.
        raw = bytearray(path.read_bytes())
        raw[len(raw) // 2] ^= 0xFF
        path.write_bytes(bytes(raw))
        assert_recovered(cache, solved, monkeypatch, "cannot be read")


def test_another_meshs_vertex_count_is_rebuilt(cache, solved, monkeypatch):
    bigger = fields.laplace_beltrami_eigenpairs(meshes.icosphere(2), K)
    spectral._write_cached(cache, spectral.mesh_hash(fresh()), *(array.numpy() for array in bigger))
    assert_recovered(cache, solved, monkeypatch, "shape")


def test_pickled_arrays_are_not_loaded(cache, solved, monkeypatch):
    rewrite(entry(cache, fresh()), vectors=np.array([{"not": "eigenvectors"}], dtype=object))
    assert_recovered(cache, solved, monkeypatch, "cannot be read", "allow_pickle")


@pytest.mark.parametrize("wrong", ["random", "jittered mesh", "zero vector", "scaled vectors"])
def test_eigenpairs_with_a_valid_checksum_that_do_not_solve_the_problem_are_rebuilt(cache, solved, monkeypatch, wrong):
    mesh = fresh()
    if wrong == "random":
        generator = np.random.default_rng(3)
        values = np.sort(generator.uniform(0.0, 10.0, COUNT))
        vectors = generator.standard_normal((mesh.n_vertices, COUNT))
    elif wrong == "jittered mesh":
        # Another mesh's eigenpairs, stored under this mesh's key (the key itself cannot tell).
        jitter = torch.from_numpy(np.random.default_rng(4).uniform(-1e-3, 1e-3, (mesh.n_vertices, 3)))
        values, vectors = (array.numpy() for array in fields.laplace_beltrami_eigenpairs(
            mesh.with_vertices(mesh.vertices + jitter), K))
        assert residual(mesh, torch.from_numpy(values), torch.from_numpy(vectors)) > 1e-4
    elif wrong == "zero vector":
        values, vectors = solved[0].numpy(), solved[1].numpy().copy()
        vectors[:, 2] = 0.0
    else:
        # Eigenvectors, but not A_V-orthonormal: only the normalization tells.
        values, vectors = solved[0].numpy(), 2.0 * solved[1].numpy()
    spectral._write_cached(cache, spectral.mesh_hash(mesh), values, vectors)
    fault = "not A_V-normalized" if wrong == "scaled vectors" else "residual"
    assert_recovered(cache, solved, monkeypatch, "not hold the eigenpairs of this mesh", fault)


def test_a_bad_entry_beside_a_good_larger_one_gives_way_to_it(cache, solved, monkeypatch):
    bad = entry(cache, fresh())
    bad.write_bytes(b"")
    fields.laplace_beltrami_eigenpairs(fresh(), K + 2, cache_dir=cache)
    no_solve(monkeypatch)
    (values, vectors), messages = cache_warnings(
        lambda: fields.laplace_beltrami_eigenpairs(fresh(), K, cache_dir=cache))
    assert len(messages) == 1 and str(bad) in messages[0], messages
    assert f"read {entry(cache, fresh(), COUNT + 2).name} instead" in messages[0]
    torch.testing.assert_close(values, solved[0], rtol=0, atol=1e-12)
    assert residual(fresh(), values, vectors) < 1e-12
    assert [path.name for path in cache.iterdir()] == [entry(cache, fresh(), COUNT + 2).name]


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_a_good_entry_is_reused_with_its_key_and_checksum(tmp_path, monkeypatch, dtype):
    cache = tmp_path / "cache"
    (values, vectors), messages = cache_warnings(
        lambda: fields.laplace_beltrami_eigenpairs(fresh(dtype), K, cache_dir=cache))
    assert messages == []
    with np.load(entry(cache, fresh(dtype)), allow_pickle=False) as data:
        assert {"values", "vectors", "key", "checksum"} <= set(data.files)
        assert str(data["key"]) == spectral.mesh_hash(fresh(dtype))
    no_solve(monkeypatch)
    (again, again_vectors), messages = cache_warnings(
        lambda: fields.laplace_beltrami_eigenpairs(fresh(dtype), K, cache_dir=cache))
    assert messages == []
    assert again.dtype == dtype and torch.equal(again, values) and torch.equal(again_vectors, vectors)
    assert residual(fresh(dtype), again, again_vectors) < (1e-12 if dtype == torch.float64 else 1e-5)


def test_a_read_only_folder_gives_the_result_and_one_warning(tmp_path, solved):
    folder = tmp_path / "cache"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        if os.access(folder, os.W_OK):
            pytest.skip("running as root: chmod does not make the folder read-only")
        (values, _), messages = cache_warnings(lambda: fields.laplace_beltrami_eigenpairs(fresh(), K, cache_dir=folder))
        assert len(messages) == 1 and str(folder) in messages[0] and "without" in messages[0], messages
        torch.testing.assert_close(values, solved[0], rtol=0, atol=0)
        assert list(folder.iterdir()) == []
    finally:
        folder.chmod(0o700)


@pytest.mark.parametrize("below", [False, True], ids=["the path", "a folder above"])
def test_a_cache_path_that_is_a_file_gives_the_result_and_one_warning(tmp_path, solved, below):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    folder = blocker / "cache" if below else blocker
    field, messages = cache_warnings(lambda: fields.random_lb_field(fresh(), k=K, cache_dir=folder))
    assert len(messages) == 1 and str(folder) in messages[0] and "without" in messages[0], messages
    torch.testing.assert_close(field, fields.random_lb_field(fresh(), k=K), rtol=0, atol=0)
    assert blocker.read_text() == "x" and [path.name for path in tmp_path.iterdir()] == ["file"]
