"""Where outputs may go: never onto an input, never inside an input folder.

Paths are compared as real paths (symlinks, ``..``, trailing slashes and the
working directory resolved), so no spelling of a path gets past the check.
"""
from __future__ import annotations

import os
from typing import Iterable, Mapping

from .errors import InputError


def real(path: str | os.PathLike[str]) -> str:
    """The canonical spelling of a path (it need not exist)."""
    return os.path.normcase(os.path.realpath(os.fspath(path)))


def is_within(path: str, folder: str) -> bool:
    """True when ``path`` is ``folder`` or lies inside it (both real paths)."""
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def check_output(out: str | os.PathLike[str] | None, inputs: Mapping[str, str | os.PathLike[str] | None],
                 flag: str = "--out") -> None:
    """Refuse an output that is an input, lies inside an input folder, or holds an input folder's files.

    ``inputs`` maps a flag (``--images``) to the path the user gave. An output folder
    that *contains* an input is allowed (a project folder holding photos and runs).
    """
    if out is None:
        return
    o = real(out)
    for name, path in inputs.items():
        if path is None:
            continue
        p = real(path)
        if o == p:
            raise InputError(os.fspath(out), f"{flag} is the same as {name}: outputs would overwrite the input")
        if os.path.isdir(p) and is_within(o, p):
            raise InputError(os.fspath(out), f"{flag} lies inside {name} ({os.fspath(path)}): outputs must go "
                             "outside the input folders")


def check_not_inputs(outputs: Iterable[str], inputs: Iterable[str], what: str) -> None:
    """Refuse when any output file would replace one of the input files (real paths)."""
    protected = {real(p) for p in inputs}
    for out in outputs:
        if real(out) in protected:
            raise InputError(out, f"{what} would overwrite an input file")
