"""Errors a user can act on.

Every reader raises :class:`InputError` naming the file and the problem; the CLI
prints it as one line and exits non-zero, the add-on shows it with ``self.report``.
"""
from __future__ import annotations

import os


class BathywarpError(Exception):
    """Base class: a problem with the user's input or settings, not a bug."""


class InputError(BathywarpError):
    """A file (or folder) that cannot be used, and why."""

    def __init__(self, path: str | os.PathLike[str] | None, problem: str) -> None:
        self.path = None if path is None else os.fspath(path)
        self.problem = problem
        super().__init__(problem if self.path is None else f"{self.path}: {problem}")


class SettingsError(BathywarpError):
    """A parameter outside its valid range (water level, refractive index, ...)."""


class Cancelled(BathywarpError):
    """The user asked to stop; finished work is kept."""


def file_of(exc: BaseException) -> str | None:
    """The file an exception is about, when it says so (OSError's filename, InputError's path)."""
    if isinstance(exc, InputError):
        return exc.path
    if isinstance(exc, OSError):
        name = exc.filename if exc.filename is not None else exc.filename2
        return None if name is None else os.fsdecode(name)
    return None


def is_user_fault(exc: BaseException) -> bool:
    """True for faults of the input, the disk or the environment (exit status 2), False for bugs.

    Our own errors, every OSError (disk full, file too large, permission denied, a
    vanished file), OpenCV's errors (a photo it cannot handle) and text that is not
    UTF-8 are the user's to act on; anything else is a bug in Bathywarp.
    """
    if isinstance(exc, (BathywarpError, OSError, UnicodeError, MemoryError)):
        return True
    return type(exc).__module__.startswith("cv2") and type(exc).__name__ == "error"


def describe(exc: BaseException) -> str:
    """One line for a user fault: the file (when known) and the cause."""
    if isinstance(exc, BathywarpError):
        return str(exc)
    if isinstance(exc, OSError):
        cause = exc.strerror or str(exc) or type(exc).__name__
        name = file_of(exc)
        return f"{name}: {cause}" if name else cause
    if isinstance(exc, UnicodeDecodeError):
        return f"text is not UTF-8 ({exc.reason} at byte {exc.start})"
    if isinstance(exc, MemoryError):
        return "out of memory: the input is too large for this machine (see --max-pixels / --max-cells)"
    text = " ".join(str(exc).split())
    if type(exc).__name__ == "error":                  # cv2.error: keep the reason, not OpenCV's source line
        text = text.split(") ", 1)[-1] if ") " in text else text
        return f"OpenCV: {text}"
    return text or type(exc).__name__


def fault_line(exc: BaseException) -> str:
    """The one line a user sees for any exception, in the CLI and in the add-on alike."""
    if is_user_fault(exc):
        return describe(exc)
    return (f"internal error ({type(exc).__name__}: {describe(exc)}); this is a bug in Bathywarp, "
            "please report it")
