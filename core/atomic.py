"""Atomic file writes: write to a temporary file beside the target, then rename over it.

A reader never sees a half-written file, and an interrupted write leaves the old
file (or nothing) in place. The file gets the usual permissions (0666 & ~umask).
"""
from __future__ import annotations

import contextlib
import json
import os
import tempfile
from typing import Iterator


def umask() -> int:
    """The process's file mode creation mask (read without changing it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], suffix: str = "") -> Iterator[str]:
    """Yield a temporary path to write; on success it replaces ``path``."""
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    os.makedirs(folder, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=suffix, dir=folder)
    os.close(fd)
    try:
        yield tmp
        os.chmod(tmp, 0o666 & ~umask())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


def write_json(path: str | os.PathLike[str], data: object, indent: int | None = 1, sort_keys: bool = True) -> None:
    """Write ``data`` as JSON atomically (numpy scalars written as numbers)."""
    with atomic_path(path, ".json") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        json.dump(data, fh, indent=indent, sort_keys=sort_keys, default=float)


def read_json(path: str | os.PathLike[str]) -> dict:
    """Read a JSON file Bathywarp wrote; a damaged one is named, with the way out."""
    from .errors import InputError

    try:
        with open(path, encoding="utf-8") as fh:
            return json.load(fh)
    except (ValueError, UnicodeDecodeError) as exc:
        raise InputError(os.fspath(path), f"damaged file ({exc}): delete it to redo that step") from None
