"""Local data-directory storage: temp file + fsync + rename for every write, flock for locks."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import tempfile
import threading
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from scarf_service.errors import InvalidInputError, StorageError
from scarf_service.storage.base import Storage

_POOL: ThreadPoolExecutor | None = None
_POOL_GUARD = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    """Threads that overlap fsyncs (os.fsync releases the GIL; the filesystem commits them together)."""
    global _POOL
    with _POOL_GUARD:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=16, thread_name_prefix="scarf-fsync")
        return _POOL


def _fsync_dir(path: Path) -> None:
    dfd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def _storage_error(e: OSError, what: str) -> StorageError:
    """A failed write as the StorageError the HTTP layer maps to 507."""
    if e.errno == errno.ENOSPC:
        return StorageError("storage is full (no space left on device)")
    return StorageError(f"cannot write {what}: {e.strerror}")


class LocalStorage(Storage):
    """Keys map to files under ``root``. Safe for several processes on one filesystem."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._thread_locks: dict[str, threading.Lock] = {}
        self._guard = threading.Lock()

    def _path(self, key: str) -> Path:
        parts = [p for p in key.split("/") if p]
        if not parts or any(p in (".", "..") or "\\" in p or "\0" in p for p in parts):
            raise InvalidInputError(f"bad storage key {key!r}")
        return self.root.joinpath(*parts)

    def put_bytes(self, key: str, data: bytes) -> None:
        path = self._path(key)
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
            dfd = os.open(path.parent, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
        except OSError as e:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise _storage_error(e, key) from e

    def put_many(self, items: list[tuple[str, bytes]]) -> None:
        """Every temp file written and fsynced in parallel; then, folder by folder in the given order, the renames
        into place and one fsync of that folder (and of the parents of folders it created). A crash leaves
        complete files only, and a later folder's files never without an earlier folder's. Three fsync
        latencies for a keyframe (blobs + meta.json, state.json) instead of two per file."""
        paths = [self._path(k) for k, _ in items]
        new_dirs: set[Path] = set()
        for p in paths:
            d = p.parent
            while not d.exists() and d != self.root:
                new_dirs.add(d)
                d = d.parent
        tmps: list[str] = []
        try:
            for d in dict.fromkeys(p.parent for p in paths):
                d.mkdir(parents=True, exist_ok=True)

            def write(item: tuple[Path, bytes]) -> str:
                path, data = item
                fd, tmp = tempfile.mkstemp(prefix=".tmp-", dir=path.parent)
                tmps.append(tmp)
                with os.fdopen(fd, "wb") as f:
                    f.write(data)
                    f.flush()
                    os.fsync(f.fileno())
                return tmp

            written = list(_pool().map(write, zip(paths, [d for _, d in items], strict=True)))
            groups: list[list[int]] = []
            for i, p in enumerate(paths):
                if groups and paths[groups[-1][0]].parent == p.parent:
                    groups[-1].append(i)
                else:
                    groups.append([i])
            for g in groups:
                for i in g:
                    os.replace(written[i], paths[i])
                    tmps.remove(written[i])
                folder = paths[g[0]].parent
                dirs = {folder} | {d.parent for d in new_dirs if d == folder or d in folder.parents}
                list(_pool().map(_fsync_dir, dirs))
        except OSError as e:
            for tmp in tmps:
                with contextlib.suppress(OSError):
                    os.unlink(tmp)
            raise _storage_error(e, f"{items[0][0] if items else ''}…") from e

    def get_bytes(self, key: str) -> bytes:
        return self._path(key).read_bytes()

    def exists(self, key: str) -> bool:
        return self._path(key).exists()

    def list(self, prefix: str) -> list[str]:
        p = self._path(prefix)
        if not p.is_dir():
            return []
        return sorted(n for n in os.listdir(p) if not n.startswith("."))

    def delete_prefix(self, prefix: str) -> None:
        p = self._path(prefix)
        if p.is_dir():
            # rename first so that readers never see a half-deleted tree
            trash = p.with_name(f".deleted-{p.name}-{os.getpid()}-{threading.get_ident()}")
            os.replace(p, trash)
            shutil.rmtree(trash, ignore_errors=True)
        elif p.exists():
            p.unlink()

    def local_path(self, key: str) -> Path | None:
        return self._path(key)

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive lock: a thread lock (threads of this process) plus flock (other processes)."""
        with self._guard:
            tl = self._thread_locks.setdefault(key, threading.Lock())
        with tl:
            path = self.root / ".locks" / (key.replace("/", "__") + ".lock")
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a+b") as f:
                fcntl.flock(f.fileno(), fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(f.fileno(), fcntl.LOCK_UN)
