"""One process at a time per output folder, and no stale temporaries.

:class:`FolderLock` holds an OS lock on ``FOLDER/.bathywarp.lock`` for the length of
a run (``fcntl.flock`` on POSIX, ``msvcrt.locking`` on Windows). The OS drops the
lock when the process dies, so a killed run never leaves a folder locked. While
the lock is held, :func:`clean_temporaries` removes what an interrupted write left
behind (the ``.tmp-*`` files of :mod:`.atomic`, the ``.colmap-*`` folders of the
COLMAP writer): nobody else can be writing them.
"""
from __future__ import annotations

import os
import shutil
from types import TracebackType

from .errors import InputError

LOCK_NAME = ".bathywarp.lock"
TEMP_PREFIXES = (".tmp-", ".colmap-")

try:  # POSIX
    import fcntl

    def _try_lock(fd: int) -> bool:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return True
        except OSError:
            return False

    def _unlock(fd: int) -> None:
        fcntl.flock(fd, fcntl.LOCK_UN)
except ImportError:  # pragma: no cover - Windows
    import msvcrt

    def _try_lock(fd: int) -> bool:
        try:
            msvcrt.locking(fd, msvcrt.LK_NBLCK, 1)
            return True
        except OSError:
            return False

    def _unlock(fd: int) -> None:
        os.lseek(fd, 0, os.SEEK_SET)
        msvcrt.locking(fd, msvcrt.LK_UNLCK, 1)


class FolderLock:
    """``with FolderLock(folder):`` refuses, naming the folder, while another process works there."""

    def __init__(self, folder: str | os.PathLike[str]) -> None:
        self.folder = os.fspath(folder)
        self.path = os.path.join(self.folder, LOCK_NAME)
        self._fd: int | None = None

    def __enter__(self) -> "FolderLock":
        os.makedirs(self.folder, exist_ok=True)
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o666)
        if not _try_lock(fd):
            try:
                holder = os.read(fd, 64).decode("ascii", "replace").strip()
            finally:
                os.close(fd)
            who = f" (process {holder})" if holder.isdigit() else ""
            raise InputError(self.folder, f"another Bathywarp run is working in this folder{who}: wait for it to "
                             "finish, or use another output folder")
        os.ftruncate(fd, 0)
        os.write(fd, str(os.getpid()).encode("ascii"))
        self._fd = fd
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None) -> None:
        if self._fd is not None:
            try:
                _unlock(self._fd)
            finally:
                os.close(self._fd)
                self._fd = None


def clean_temporaries(*folders: str) -> int:
    """Remove interrupted writes (``.tmp-*`` files, ``.colmap-*`` folders) in ``folders``; returns how many."""
    removed = 0
    for folder in folders:
        if not os.path.isdir(folder):
            continue
        for entry in os.scandir(folder):
            if not entry.name.startswith(TEMP_PREFIXES):
                continue
            if entry.is_dir(follow_symlinks=False):
                shutil.rmtree(entry.path, ignore_errors=True)
            else:
                try:
                    os.remove(entry.path)
                except FileNotFoundError:
                    pass
            removed += 1
    return removed
