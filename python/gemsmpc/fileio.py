"""Shared file I/O: atomic writes, exclusive creation, directory locks, SHA-256 digests.

Every file the package writes (data sets, model files, study runs, manifests, summaries,
reports) goes through `atomic_write`: a temporary file in the same directory, fsync, rename
over the target, fsync of the directory. A file that exists is therefore complete; a job
killed at any moment leaves at most a temporary file, named `.<name>.<pid>.<random>.tmp`
(`TMP_SUFFIX`), which never matches the target's name. `atomic_create` is the same write
but refuses to replace an existing file (a hard link of the temporary file: exclusive).

`DirectoryLock` makes a directory belong to one process at a time: an exclusive
`fcntl.flock` on a lock file in it (`LOCK_NAME`), which holds the holder's pid, host and
start time. The operating system releases the lock when the holder dies (kill -9
included), so a lock is never stale; a second process gets `DirectoryLockedError` naming
the holder. The lock file is removed on release. (Without `fcntl`, i.e. not on a POSIX
system, only the threads of one process are excluded.)
"""

from __future__ import annotations

import datetime as _dt
import errno
import hashlib
import json
import math
import os
import socket
import tempfile
import threading
import warnings
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import IO, Any

try:
    import fcntl
except ImportError:  # pragma: no cover - not POSIX
    fcntl = None  # type: ignore[assignment]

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


def atomic_create(path: str | os.PathLike[str], data: bytes) -> None:
    """Create `path` with `data` atomically and exclusively: like `atomic_write`, but the
    complete temporary file is hard-linked to `path`, which fails if `path` exists.

    # Errors
    FileExistsError if `path` exists (it is left untouched); OSError from the filesystem.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.{os.getpid()}.", suffix=TMP_SUFFIX, dir=path.parent
    )
    try:
        os.chmod(tmp, 0o666 & ~_umask())
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise FileExistsError(errno.EEXIST, "file exists", str(path)) from None
        except OSError as exc:
            if exc.errno not in (errno.EPERM, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS):
                raise
            # a filesystem without hard links: claim the name exclusively, then fill it
            os.close(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666))
            os.replace(tmp, path)
    finally:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
    fsync_dir(path.parent)


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """`atomic_write` of UTF-8 text."""
    atomic_write(path, text.encode())


def atomic_write_json(path: str | os.PathLike[str], obj: Any, sort_keys: bool = True) -> None:
    """`atomic_write` of `obj` as indented JSON with a final newline."""
    atomic_write(path, (json.dumps(obj, indent=2, sort_keys=sort_keys) + "\n").encode())


def jsonable(obj: Any) -> Any:
    """`obj` with numpy arrays and scalars as Python lists and numbers (their `tolist()`),
    dict keys as str and non-finite floats as None (JSON has no NaN): what
    `json.dumps(..., allow_nan=False)` of a result file takes."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [jsonable(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy array or scalar, without importing numpy here
        return jsonable(obj.tolist())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    return obj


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


# -- directory locks ------------------------------------------------------------------------

#: Name of the lock file `DirectoryLock` keeps in its directory while it holds the lock.
LOCK_NAME = ".gemsmpc.lock"


class DirectoryLockedError(RuntimeError):
    """Another process (or another thread of this one) holds the directory's lock.

    `pid` and `host` name the holder as its lock file records them (None if unreadable).
    """

    def __init__(self, message: str, pid: int | None, host: str | None) -> None:
        super().__init__(message)
        self.pid = pid
        self.host = host


# Locks this process holds: resolved directory -> [lock, owning thread id, depth].
_HELD: dict[str, list[Any]] = {}
_HELD_GUARD = threading.Lock()


def _holder(text: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        key, _, value = line.partition(" ")
        if key and value:
            out[key] = value.strip()
    return out


class DirectoryLock:
    """An exclusive, crash-safe lock on `directory` (see the module doc).

    Use as a context manager or with `acquire()`/`release()`. Re-entrant in the thread that
    holds it (nested `with` blocks on the same directory are fine); refused to every other
    process and thread. `what` names the directory in the error ("study directory").
    """

    def __init__(self, directory: str | os.PathLike[str], what: str = "directory") -> None:
        self.directory = Path(directory)
        self.path = self.directory / LOCK_NAME
        self.what = what
        self._fd: int | None = None

    def _key(self) -> str:
        return str(self.directory.resolve())

    def acquire(self) -> DirectoryLock:
        """Take the lock (never waits). The directory must exist.

        # Errors
        DirectoryLockedError naming the holder's pid and host; OSError from the filesystem.
        """
        key = self._key()
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is not None:
                if held[1] == threading.get_ident():
                    held[2] += 1
                    return self
                raise DirectoryLockedError(
                    f"{self.what} {self.directory} is in use by another thread of this "
                    f"process (pid {os.getpid()}); one {self.what} belongs to one run at a time",
                    os.getpid(),
                    socket.gethostname(),
                )
            self._fd = self._lock_file()
            _HELD[key] = [self, threading.get_ident(), 1]
        return self

    def _lock_file(self) -> int:
        while True:
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                if fcntl is not None:
                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError as exc:
                if exc.errno in (errno.ENOLCK, errno.ENOTSUP, errno.EOPNOTSUPP, errno.ENOSYS):
                    warnings.warn(
                        f"cannot lock {self.what} {self.directory} ({exc.strerror}: the "
                        "filesystem has no locks); another process using it at the same time "
                        "is not detected",
                        RuntimeWarning,
                        stacklevel=4,
                    )
                elif exc.errno not in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
                    os.close(fd)
                    raise
                else:
                    try:
                        os.lseek(fd, 0, os.SEEK_SET)
                        info = _holder(os.read(fd, 4096).decode("utf-8", "replace"))
                    finally:
                        os.close(fd)
                    raise self._locked(info) from None
            # The holder before us may have removed the file after we opened it: then our
            # lock is on a dead inode, and we start over on the file that is there now.
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(self.path))
            except FileNotFoundError:
                same = False
            if not same:
                os.close(fd)
                continue
            since = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
            text = f"pid {os.getpid()}\nhost {socket.gethostname()}\nsince {since}\n"
            os.ftruncate(fd, 0)
            os.lseek(fd, 0, os.SEEK_SET)
            os.write(fd, text.encode())
            return fd

    def _locked(self, info: dict[str, str]) -> DirectoryLockedError:
        pid_text, host = info.get("pid"), info.get("host")
        pid = int(pid_text) if pid_text and pid_text.isdigit() else None
        who = f"pid {pid}" if pid is not None else "pid unknown: it is just starting"
        if host:
            who += f" on host {host}"
        if info.get("since"):
            who += f", since {info['since']}"
        return DirectoryLockedError(
            f"{self.what} {self.directory} is in use by another process ({who}); "
            f"one {self.what} belongs to one process at a time: wait for it to finish "
            "or choose another --out",
            pid,
            host,
        )

    def release(self) -> None:
        """Release the lock (the outermost `release` of the holding thread removes the file)."""
        key = self._key()
        with _HELD_GUARD:
            held = _HELD.get(key)
            if held is None or held[1] != threading.get_ident():
                return
            held[2] -= 1
            if held[2] > 0:
                return
            del _HELD[key]
            lock: DirectoryLock = held[0]
            fd, lock._fd = lock._fd, None
            if fd is None:
                return
            try:
                os.unlink(lock.path)  # while still holding: no one can be left on it
            except OSError:
                pass
            finally:
                os.close(fd)

    def __enter__(self) -> DirectoryLock:
        return self.acquire()

    def __exit__(self, *exc: object) -> None:
        self.release()
