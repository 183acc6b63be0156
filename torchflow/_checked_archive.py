"""Cache files that say whether they can be trusted: ``.npz`` archives with their key and a checksum.

A cache entry holds named arrays, the key it was written for (a mesh hash, a file's path and
time) and a sha256 over the key and every array's name, dtype, shape and bytes. Reading checks,
cheapest first: readable (never unpickling), every array present, the key, the checksum; a
fault comes back as a phrase for the caller's warning, never as an exception. Writing goes
through :func:`torchflow._files.atomic_open`, so an entry is complete or absent.
"""
import hashlib
import zipfile
import zlib

import numpy as np

from ._files import atomic_open

#: What reading a damaged .npz raises: truncated or foreign bytes, a member's CRC, a pickled array.
READ_ERRORS = (OSError, ValueError, EOFError, zipfile.BadZipFile, zlib.error)


def checksum(key, arrays):
    """sha256 hex digest of ``key`` and of each array's name, dtype, shape and bytes (by name)."""
    digest = hashlib.sha256(key.encode())
    for name in sorted(arrays):
        array = np.ascontiguousarray(arrays[name])
        digest.update(f"\0{name}{array.dtype.str}{array.shape}".encode())
        digest.update(array)
    return digest.hexdigest()


def write_checked(path, key, arrays):
    """Write ``arrays`` (name → array) with ``key`` and their checksum to ``path``, atomically.

    Raises OSError where the folder cannot take the file (nothing is left behind).
    """
    with atomic_open(path, "wb") as stream:
        np.savez(stream, **arrays, key=np.array(key), checksum=np.array(checksum(key, arrays)))


def read_checked(path, key, names, *, foreign="the arrays of another key"):
    """The arrays ``names`` of an entry written by :func:`write_checked` for ``key``, or a str saying what is wrong.

    ``foreign`` says what an entry of another key holds, for that phrase ("the eigenpairs of
    another mesh").
    """
    try:
        # Opened here, not by np.load: it leaves its own file open when the zip turns out bad.
        with open(path, "rb") as stream:
            data = np.load(stream, allow_pickle=False)
            if isinstance(data, np.ndarray):
                return "holds a single array, not an .npz archive"
            with data:
                missing = [name for name in (*names, "key", "checksum") if name not in data.files]
                if missing:
                    older = " (an older layout)" if set(names) <= set(data.files) else ""
                    return f"has no {' or '.join(sorted(missing))} array{older}"
                stored_key = data["key"]
                if stored_key.shape != () or stored_key.dtype.kind != "U" or str(stored_key) != key:
                    return f"holds {foreign} (key {str(stored_key)[:200]}, expected {key})"
                arrays = {name: data[name] for name in names}
                stored_checksum = str(data["checksum"])
    except READ_ERRORS as error:
        return f"cannot be read ({type(error).__name__}: {error})"
    if stored_checksum != checksum(key, arrays):
        return "fails its checksum (its arrays changed after it was written)"
    return arrays
