"""Local data-directory storage: temp file + fsync + rename for every write, flock for locks."""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import threading
import time
from collections.abc import Iterator
from pathlib import Path

from scarf_service.errors import InvalidInputError, StorageError
from scarf_service.storage.base import Staged, Storage

MAX_OPEN_LOCKS = 512  # lock files kept open by one LocalStorage
LEFTOVER_PREFIXES = (".tmp-", ".deleted-")  # names of interrupted writes and deletes (``sweep_leftovers``)


def _fsync_dir(path: str) -> None:
    dfd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(dfd)
    finally:
        os.close(dfd)


def _storage_error(e: OSError, what: str) -> StorageError:
    """A failed write as the StorageError the HTTP layer maps to 507."""
    if e.errno == errno.ENOSPC:
        return StorageError("storage is full (no space left on device)")
    return StorageError(f"cannot write {what}: {e.strerror}")


def _write_synced(path: str, data: bytes) -> str:
    """``data`` in a new temp file beside ``path``, fsynced; returns the temp file's path."""
    tmp = f"{os.path.dirname(path)}/.tmp-{os.path.basename(path)}-{os.urandom(6).hex()}"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
    try:
        view = memoryview(data)
        while view:
            view = view[os.write(fd, view):]
        os.fsync(fd)
    except BaseException:
        os.close(fd)
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise
    os.close(fd)
    return tmp


class LocalStorage(Storage):
    """Keys map to files under ``root``. Safe for several processes on one filesystem.

    Plain string paths and a few system calls per write (this is the upload path: a 640x480 keyframe costs
    three files, three file fsyncs and three folder fsyncs)."""

    def __init__(self, root: str | Path) -> None:
        self.root = Path(root).resolve()
        self.root.mkdir(parents=True, exist_ok=True)
        self._root = str(self.root)
        self._lock_dir = f"{self._root}/.locks"
        os.makedirs(self._lock_dir, exist_ok=True)
        self._locks: dict[str, tuple[threading.Lock, int]] = {}  # key -> (thread lock, open lock-file fd)
        self._guard = threading.Lock()

    def _path(self, key: str) -> str:
        parts = [p for p in key.split("/") if p]
        if not parts or any(p in (".", "..") or "\\" in p or "\0" in p for p in parts):
            raise InvalidInputError(f"bad storage key {key!r}")
        return self._root + "/" + "/".join(parts)

    def put_bytes(self, key: str, data: bytes) -> None:
        self.put_many([(key, data)])

    def put_many(self, items: list[tuple[str, bytes]]) -> None:
        """Every value written to a temp file and fsynced; then, folder by folder in the given order, the
        renames into place and one fsync of that folder (and of the parents of folders it created). A crash
        leaves complete files only, and a later folder's files never without an earlier folder's."""
        paths = [self._path(k) for k, _ in items]
        tmps: list[str] = []
        try:
            created: list[str] = []  # folders this call made, parents first
            for d in dict.fromkeys(os.path.dirname(p) for p in paths):
                created += self._make_dirs(d)
            for p, (_, data) in zip(paths, items, strict=True):
                tmps.append(_write_synced(p, data))
            i = 0
            while i < len(paths):
                folder = os.path.dirname(paths[i])
                while i < len(paths) and os.path.dirname(paths[i]) == folder:
                    os.replace(tmps[i], paths[i])
                    tmps[i] = ""
                    i += 1
                _fsync_dir(folder)
                for c in [c for c in created if c == folder or folder.startswith(c + "/")]:
                    _fsync_dir(os.path.dirname(c))  # the new folder's own entry, up to the first that existed
                    created.remove(c)
        except OSError as e:
            for tmp in tmps:
                if tmp:
                    with contextlib.suppress(OSError):
                        os.unlink(tmp)
            raise _storage_error(e, f"{items[0][0] if items else ''}…") from e

    def _make_dirs(self, d: str) -> list[str]:
        """``d`` and its missing parents (up to the root) created; returns those it created, parents first (their
        entries are not yet durable: the caller fsyncs their parents)."""
        missing = []
        while not os.path.isdir(d) and d != self._root:
            missing.append(d)
            d = os.path.dirname(d)
        for m in reversed(missing):
            with contextlib.suppress(FileExistsError):
                os.mkdir(m)
        return missing[::-1]

    def _ensure_dir(self, d: str) -> None:
        """``d`` and its missing parents created, each new entry made durable (fsync of its parent)."""
        for m in self._make_dirs(d):
            _fsync_dir(os.path.dirname(m))

    def stage(self, key: str, files: dict[str, bytes]) -> Staged:
        """The files in a private folder ``.tmp-stage-*`` beside ``key`` (each file and the folder fsynced; swept
        by ``sweep_leftovers`` when a crash leaves it), so that ``commit_staged`` is one rename per folder."""
        final = self._path(key)
        parent = os.path.dirname(final)
        try:
            self._ensure_dir(parent)
            path = f"{parent}/.tmp-stage-{os.path.basename(final)}-{os.urandom(6).hex()}"
            os.mkdir(path)
            try:
                for name, data in files.items():
                    fd = os.open(f"{path}/{name}", os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, 0o644)
                    try:
                        view = memoryview(data)
                        while view:
                            view = view[os.write(fd, view):]
                        os.fsync(fd)
                    finally:
                        os.close(fd)
                _fsync_dir(path)
            except BaseException:
                shutil.rmtree(path, ignore_errors=True)
                raise
        except OSError as e:
            raise _storage_error(e, key) from e
        return Staged(key, {}, path)

    def commit_staged(self, staged: list[Staged]) -> None:
        """One rename per staged folder (what was at its key before is moved aside and removed), then one fsync
        per parent folder: committing N keyframes of one map costs N renames and one fsync."""
        parents: dict[str, None] = {}
        try:
            for st in staged:
                if st.path is None:
                    super().commit_staged([st])
                    continue
                final = self._path(st.key)
                if os.path.lexists(final):  # leftovers of an interrupted upload (never counted): replaced
                    trash = f"{os.path.dirname(final)}/.deleted-{os.path.basename(final)}-{os.urandom(6).hex()}"
                    os.replace(final, trash)
                    shutil.rmtree(trash, ignore_errors=True)
                os.replace(st.path, final)
                st.path = None
                parents[os.path.dirname(final)] = None
            for d in parents:
                _fsync_dir(d)
        except OSError as e:
            raise _storage_error(e, staged[0].key if staged else "") from e

    def discard_staged(self, staged: Staged) -> None:
        if staged.path is not None:
            shutil.rmtree(staged.path, ignore_errors=True)
            staged.path = None
        staged.files.clear()

    def get_bytes(self, key: str) -> bytes:
        with open(self._path(key), "rb") as f:
            return f.read()

    def exists(self, key: str) -> bool:
        return os.path.exists(self._path(key))

    def list(self, prefix: str) -> list[str]:
        p = self._path(prefix)
        try:
            return sorted(n for n in os.listdir(p) if not n.startswith("."))
        except (FileNotFoundError, NotADirectoryError):
            return []

    def delete_prefix(self, prefix: str) -> None:
        p = self._path(prefix)
        if os.path.isdir(p):
            # rename first so that readers never see a half-deleted tree
            trash = f"{os.path.dirname(p)}/.deleted-{os.path.basename(p)}-{os.getpid()}-{threading.get_ident()}"
            os.replace(p, trash)
            shutil.rmtree(trash, ignore_errors=True)
        elif os.path.exists(p):
            os.unlink(p)

    def sweep_leftovers(self, max_age_s: float) -> int:
        """``.tmp-*`` files (a write killed before its rename) and ``.deleted-*`` trees (a delete killed during
        its removal) anywhere under the root, older than ``max_age_s``; the lock files stay."""
        now = time.time()
        removed = 0
        for dirpath, dirnames, filenames in os.walk(self._root):
            if dirpath == self._lock_dir:
                dirnames[:] = []
                continue
            for name in [d for d in dirnames if d.startswith(LEFTOVER_PREFIXES)]:
                path = os.path.join(dirpath, name)
                dirnames.remove(name)
                with contextlib.suppress(OSError):
                    if now - os.lstat(path).st_mtime > max_age_s:
                        shutil.rmtree(path, ignore_errors=True)
                        removed += 1
            for name in filenames:
                if name.startswith(LEFTOVER_PREFIXES):
                    path = os.path.join(dirpath, name)
                    with contextlib.suppress(OSError):
                        if now - os.lstat(path).st_mtime > max_age_s:
                            os.unlink(path)
                            removed += 1
        return removed

    def free_bytes(self) -> int:
        st = os.statvfs(self._root)
        return int(st.f_bavail * st.f_frsize)

    def local_path(self, key: str) -> Path | None:
        return Path(self._path(key))

    @contextlib.contextmanager
    def lock(self, key: str) -> Iterator[None]:
        """Exclusive lock: a thread lock (threads of this process) plus flock (other processes). The lock file
        stays open for the next time; at most ``MAX_OPEN_LOCKS`` of them, idle ones are closed beyond that."""
        while True:
            entry = self._locks.get(key) or self._open_lock(key)
            tl, fd = entry
            with tl:
                if self._locks.get(key) is not entry:
                    continue  # closed while this thread waited for it: open it again
                fcntl.flock(fd, fcntl.LOCK_EX)
                try:
                    yield
                finally:
                    fcntl.flock(fd, fcntl.LOCK_UN)
                return

    def _open_lock(self, key: str) -> tuple[threading.Lock, int]:
        with self._guard:
            entry = self._locks.get(key)
            if entry is not None:
                return entry
            if len(self._locks) >= MAX_OPEN_LOCKS:
                for k, (tl, fd) in list(self._locks.items()):
                    if tl.acquire(blocking=False):  # not held: close it
                        del self._locks[k]
                        os.close(fd)
                        tl.release()
            path = f"{self._lock_dir}/{key.replace('/', '__')}.lock"
            entry = (threading.Lock(), os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644))
            self._locks[key] = entry
            return entry
