"""Progress reporting and cancellation shared by the CLI, the add-on and scripts.

Long functions take ``progress(done, total, message)`` and ``cancelled() -> bool``;
they call ``progress`` after each unit of work (a photo, a pair) and check
``cancelled`` between units, raising :class:`~.errors.Cancelled`. Finished units
are on disk by then, so a rerun resumes.
"""
from __future__ import annotations

import sys
import time
from typing import Callable, TextIO

from .errors import Cancelled

Progress = Callable[[int, int, str], None]
CancelCheck = Callable[[], bool]


def no_progress(done: int, total: int, message: str) -> None:
    """The default callback: report nothing."""


def never() -> bool:
    return False


def check_cancel(cancelled: CancelCheck | None, what: str) -> None:
    if cancelled is not None and cancelled():
        raise Cancelled(f"cancelled during {what}; finished work is kept and a rerun resumes")


class ProgressBar:
    """A one-line text progress bar on a terminal (plain lines when not a terminal)."""

    def __init__(self, label: str, stream: TextIO | None = None, width: int = 28) -> None:
        self.label, self.stream, self.width = label, stream or sys.stderr, width
        self.start = time.monotonic()
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()

    def __call__(self, done: int, total: int, message: str) -> None:
        frac = done / total if total else 1.0
        elapsed = time.monotonic() - self.start
        eta = elapsed / frac - elapsed if frac > 0 else float("nan")
        bar = "#" * int(round(frac * self.width))
        line = (f"{self.label} [{bar:<{self.width}}] {done}/{total} {message}"
                f"  {elapsed:5.0f} s" + (f", {eta:4.0f} s left" if done < total and frac > 0 else ""))
        if self.tty:
            self.stream.write("\r" + line[:118].ljust(118) + ("\n" if done >= total else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
