"""Files written complete or not at all: a temporary name in the same folder, then a rename.

``os.replace`` within one folder is atomic on POSIX and Windows, so a reader sees the old
file or the finished new one, and a failure half-way (disk full, an exception in the
writer, Ctrl-C) leaves neither a truncated file nor the temporary one behind.
"""
import contextlib
import glob
import os
import secrets
from pathlib import Path


@contextlib.contextmanager
def atomic_path(path):
    """Yield a temporary path next to ``path`` (same suffix); rename it to ``path`` on success.

    The writer may open the temporary path itself (numpy, matplotlib). On any exception
    the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    # The suffix in lower case: writers that add their own suffix to a name lacking it (numpy's
    # ".npz", ".npy") check it case-sensitively, and would write elsewhere than here.
    # The name cut to 100 characters: any name the file system holds has a temporary it holds too.
    temporary = path.with_name(f".{path.name[:100]}.{secrets.token_hex(4)}.part{path.suffix.lower()}")
    # Created with the mode a plain open() gives (0o666 less the umask), unlike mkstemp's 0o600.
    os.close(os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
    strays = []
    try:
        yield Path(temporary)
        # A writer that appended a suffix of its own left the temporary empty: refuse to
        # rename an empty file over ``path``.
        strays = list(temporary.parent.glob(glob.escape(temporary.name) + "?*"))
        if strays:
            raise RuntimeError(f"the writer of {path} wrote to {strays[0].name} instead of the name it was given")
        os.replace(temporary, path)
    except BaseException:
        for leftover in [temporary, *strays]:
            with contextlib.suppress(FileNotFoundError):
                os.remove(leftover)
        raise


@contextlib.contextmanager
def atomic_open(path, mode="w", **kwargs):
    """``open`` for writing through :func:`atomic_path`: the file appears only when closed complete."""
    with atomic_path(path) as temporary, open(temporary, mode, **kwargs) as handle:
        yield handle
