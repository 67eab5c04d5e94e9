"""Git LFS pointer files: what a clone holds where the data should be until `git lfs pull`.

A pointer is a ~130-byte text file ("version https://git-lfs.github.com/spec/v1", an oid,
a size). Readers treat one as an absent file (counted as missing, skippable with
`skip_missing`) and say so, instead of calling it corrupt HDF5 or an undecodable video.
"""

from __future__ import annotations

import os

_PREFIX = b"version https://git-lfs.github.com/spec/"
_MAX_POINTER_BYTES = 1024  # pointers are ~130 bytes; a data file is never this small
HINT = "a Git LFS pointer, not the data (run `git lfs pull` where the dataset was cloned)"


def is_pointer(path: str | os.PathLike[str]) -> bool:
    """Whether `path` is a small file holding a Git LFS pointer."""
    try:
        if os.path.getsize(path) > _MAX_POINTER_BYTES:
            return False
        with open(path, "rb") as f:
            return f.read(len(_PREFIX)) == _PREFIX
    except OSError:
        return False


def has_data(path: str | os.PathLike[str]) -> bool:
    """A file that exists and is not an LFS pointer."""
    return os.path.isfile(path) and not is_pointer(path)
