"""torchflow.data: meshes parsed once (in memory and on disk), prepared for the layer, batched as lists."""
import os
import warnings

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import torchflow as tf
from torchflow.data import MeshDataset, collate
from torchflow.fields.spectral import CacheWarning, laplace_beltrami_eigenpairs


@pytest.fixture
def files(tmp_path):
    """An icosphere (OBJ) and a torus (OFF) written to tmp_path."""
    paths = [tmp_path / "sphere.obj", tmp_path / "torus.off"]
    tf.meshes.icosphere(1).to_trimesh().export(paths[0])
    tf.meshes.torus(major_sections=10, minor_sections=6).to_trimesh().export(paths[1])
    return paths


def refuse_parsing(monkeypatch):
    def load(*args, **kwargs):
        raise AssertionError("TriMesh.load was called: the file was parsed")

    monkeypatch.setattr(tf.TriMesh, "load", load)


def assert_same_meshes(first, second):
    assert len(first) == len(second)
    for a, b in zip(first, second):
        assert torch.equal(a.vertices, b.vertices) and torch.equal(a.faces, b.faces)


def test_items_are_the_files_meshes_prepared_once(files):
    dataset = MeshDataset(files)
    assert len(dataset) == 2 and dataset[0] is dataset[0] is dataset[-2]
    for item, path in zip(dataset, files):
        expected = tf.TriMesh.load(path)
        assert torch.equal(item.vertices, expected.vertices) and torch.equal(item.faces, expected.faces)
        for key in ("hat_gradients", "face_areas", "face_normals", "face_centroids", "covariant_derivative"):
            assert item.cache.peek(key) is not None, key


def test_a_second_dataset_over_the_cache_reads_without_parsing(files, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    first = list(MeshDataset(files, cache_dir=cache))
    assert len(list(cache.glob("mesh-*.npz"))) == 2
    refuse_parsing(monkeypatch)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        second = list(MeshDataset(files, cache_dir=cache))
    assert_same_meshes(first, second)
    assert second[0].cache.peek("covariant_derivative") is not None


def test_an_edited_file_is_read_again(files, tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    MeshDataset(files, cache_dir=cache)[0]
    tf.meshes.icosphere(2).to_trimesh().export(files[0])
    stat = files[0].stat()
    os.utime(files[0], ns=(stat.st_atime_ns, stat.st_mtime_ns + 10**9))
    edited = MeshDataset(files, cache_dir=cache)[0]
    assert edited.n_vertices == tf.meshes.icosphere(2).n_vertices
    assert len(list(cache.glob("mesh-*.npz"))) == 1  # the old entry is gone
    refuse_parsing(monkeypatch)
    assert torch.equal(MeshDataset(files, cache_dir=cache)[0].vertices, edited.vertices)


@pytest.mark.parametrize("damage", ["truncate", "checksum", "key"])
def test_a_bad_cache_entry_is_rebuilt_with_one_warning(files, tmp_path, damage):
    cache = tmp_path / "cache"
    good = MeshDataset(files, cache_dir=cache)[0]
    (entry,) = cache.glob("mesh-*.npz")
    if damage == "truncate":
        entry.write_bytes(entry.read_bytes()[:200])
    else:
        with np.load(entry) as data:
            arrays = dict(data)
        if damage == "checksum":
            arrays["vertices"] = arrays["vertices"] + 1.0
        else:
            arrays["key"] = np.array("/elsewhere/sphere.obj|1|2")
        with open(entry, "wb") as stream:
            np.savez(stream, **arrays)
    with pytest.warns(CacheWarning) as record:
        rebuilt = MeshDataset(files, cache_dir=cache)[0]
    assert len(record) == 1 and str(entry) in str(record[0].message)
    assert torch.equal(rebuilt.vertices, good.vertices)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert torch.equal(MeshDataset(files, cache_dir=cache)[0].vertices, good.vertices)


def test_an_unwritable_cache_folder_degrades_with_one_warning(files, tmp_path):
    not_a_folder = tmp_path / "cache"
    not_a_folder.write_text("a file")
    dataset = MeshDataset(files, cache_dir=not_a_folder, eigenpairs=2)
    with pytest.warns(CacheWarning, match="it is a file") as record:
        meshes = list(dataset)
    assert len(record) == 1
    assert_same_meshes(meshes, [tf.TriMesh.load(path) for path in files])
    assert not_a_folder.read_text() == "a file"


def test_a_dataloader_with_workers_yields_the_same_meshes(files, tmp_path, monkeypatch):
    # Each file twice, one item a batch: both workers write the same cache entries.
    sources = [files[0], files[0], tf.meshes.grid(3, 3), files[1], files[1],
               (tf.meshes.icosphere(0).vertices, tf.meshes.icosphere(0).faces)]
    dataset = MeshDataset(sources, cache_dir=tmp_path / "cache")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        loader = DataLoader(dataset, batch_size=1, num_workers=2, collate_fn=collate)
        loaded = [mesh for batch in loader for mesh in batch]
    assert not dataset._items  # built in the workers only
    assert_same_meshes(loaded, list(dataset))
    assert len(list((tmp_path / "cache").glob("mesh-*.npz"))) == 2
    assert not list((tmp_path / "cache").glob(".*"))  # no temporary left behind
    refuse_parsing(monkeypatch)
    assert_same_meshes(list(MeshDataset(files, cache_dir=tmp_path / "cache")), [loaded[0], loaded[3]])


def test_float32_items_from_the_cache_are_the_files_numbers_rounded(files, tmp_path):
    single = MeshDataset(files, cache_dir=tmp_path / "cache", dtype=torch.float32)
    double = MeshDataset(files, cache_dir=tmp_path / "cache")
    for a, b in zip(single, double):
        assert a.dtype == torch.float32 and torch.equal(a.vertices, b.vertices.to(torch.float32))


def test_collate_keeps_meshes_of_different_sizes_as_lists():
    meshes = [tf.meshes.icosphere(1), tf.meshes.grid(3, 3)]
    assert collate(meshes) == meshes
    features = [torch.ones(mesh.n_vertices, 1) for mesh in meshes]
    same_shape = [torch.zeros(2), torch.zeros(2)]
    stacked = collate(list(zip(meshes, features, same_shape)))
    assert isinstance(stacked, tuple) and len(stacked) == 3
    assert stacked[0] == meshes and stacked[1] == features and stacked[2] == same_shape
    as_dicts = collate([{"mesh": m, "h": h} for m, h in zip(meshes, features)])
    assert as_dicts == {"mesh": meshes, "h": features}
    with pytest.raises(ValueError, match="one length"):
        collate([(meshes[0], features[0]), (meshes[1],)])


def test_requested_eigenpairs_are_on_the_items(files, tmp_path):
    dataset = MeshDataset(files, eigenpairs=3, cache_dir=tmp_path / "cache")
    for item, path in zip(dataset, files):
        values, vectors = item.cache.peek("lb_eigenpairs")
        expected_values, expected_vectors = laplace_beltrami_eigenpairs(tf.TriMesh.load(path), 3)
        torch.testing.assert_close(values, expected_values)
        torch.testing.assert_close(vectors, expected_vectors)
    assert len(list((tmp_path / "cache").glob("lb-eigenpairs-*.npz"))) == 2


def test_bad_input_is_refused_by_name(tmp_path):
    missing = tmp_path / "nowhere.obj"
    with pytest.raises(FileNotFoundError, match="nowhere.obj"):
        MeshDataset([missing])
    with pytest.raises(TypeError, match=r"sources\[0\].*int"):
        MeshDataset([3])
    with pytest.raises(ValueError, match="eigenpairs"):
        MeshDataset([tf.meshes.icosphere(0)], eigenpairs=-1)
    with pytest.raises(IndexError):
        MeshDataset([tf.meshes.icosphere(0)])[1]


def test_a_dataset_pickles_without_its_built_meshes_and_builds_them_again(files, tmp_path):
    import pickle

    dataset = MeshDataset(files, cache_dir=tmp_path / "cache")
    built = list(dataset)
    copy = pickle.loads(pickle.dumps(dataset))
    assert not copy._items
    assert_same_meshes(list(copy), built)
