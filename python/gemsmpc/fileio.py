"""Shared file I/O: atomic writes, directory fsync, SHA-256 digests.

Every file the package writes (data sets, model files, study runs, manifests, summaries,
reports) goes through `atomic_write`: a temporary file in the same directory, fsync, rename
over the target, fsync of the directory. A file that exists is therefore complete; a job
killed at any moment leaves at most a temporary file, named `.<name>.<pid>.<random>.tmp`
(`TMP_SUFFIX`), which never matches the target's name.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

#: Suffix of every temporary file `atomic_write` creates.
TMP_SUFFIX = ".tmp"


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync_dir(directory: str | os.PathLike[str]) -> None:
    """fsync a directory (makes a rename in it durable); a no-op where directories cannot be
    opened or synced."""
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def atomic_write(path: str | os.PathLike[str], data: bytes | Callable[[IO[bytes]], Any]) -> None:
    """Write `data` (bytes, or a function that writes to a binary file object) to `path`
    atomically (see the module doc). The parent directory is created if needed.

    # Errors
    OSError from the filesystem; the temporary file is removed and `path` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.{os.getpid()}.", suffix=TMP_SUFFIX, dir=path.parent
    )
    try:
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give the usual mode
        with os.fdopen(fd, "wb") as fh:
            if isinstance(data, bytes | bytearray | memoryview):
                fh.write(data)
            else:
                data(fh)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """`atomic_write` of UTF-8 text."""
    atomic_write(path, text.encode())


def atomic_write_json(path: str | os.PathLike[str], obj: Any, sort_keys: bool = True) -> None:
    """`atomic_write` of `obj` as indented JSON with a final newline."""
    atomic_write(path, (json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n").encode())


def sha256_bytes(data: bytes) -> str:
    """Hex SHA-256 of `data`."""
    return hashlib.sha256(data).hexdigest()


def sha256_file(path: str | os.PathLike[str]) -> str:
    """Hex SHA-256 of a file's bytes (read in 1 MiB blocks)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def tree_sha256(root: str | os.PathLike[str], skip_suffixes: Iterable[str] = ()) -> str:
    """SHA-256 over the relative paths and contents of every file below `root`, in sorted
    order, leaving out files whose suffix (lower case) is in `skip_suffixes`.

    # Errors
    FileNotFoundError if `root` is not a directory; ValueError if no file is left.
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"directory {root} does not exist")
    skip = {s.lower() for s in skip_suffixes}
    files = sorted(p for p in root.rglob("*") if p.is_file() and p.suffix.lower() not in skip)
    if not files:
        raise ValueError(f"directory {root} holds no files to hash")
    h = hashlib.sha256()
    for p in files:
        h.update(p.relative_to(root).as_posix().encode())
        h.update(b"\0")
        h.update(bytes.fromhex(sha256_file(p)))
    return h.hexdigest()
