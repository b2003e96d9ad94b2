"""Size caps checked before any decode, so that a bad or hostile file cannot exhaust memory.

A photo is refused when its header declares more than ``max_pixels`` pixels (or a size
other than its camera's); a raster or a point grid when it would have more than
``max_cells`` cells. Both defaults are 250 million: a 250-megapixel 8-bit RGB photo
decodes to 750 MB, a 250-million-cell DSM to 2 GB as float64 (plus its file's own type
while it is converted). The CLI exposes them as ``--max-pixels`` and ``--max-cells``.
"""
from __future__ import annotations

import os

from .errors import InputError, SettingsError

DEFAULT_MAX_PIXELS = 250_000_000
"""Most pixels a photo may have (``--max-pixels``): 250 megapixels."""

DEFAULT_MAX_CELLS = 250_000_000
"""Most cells a raster or a rasterised point cloud may have (``--max-cells``)."""


def check_limit(name: str, limit: int) -> int:
    """``limit`` as an int, or :class:`SettingsError` when it is not a positive whole number."""
    try:
        whole = not isinstance(limit, bool) and int(limit) == limit and limit >= 1
    except (TypeError, ValueError):
        whole = False
    if not whole:
        raise SettingsError(f"{name} must be a positive whole number, got {limit!r}")
    return int(limit)


def _over(path: str | os.PathLike[str] | None, what: str, size: str, count: int, unit: str,
          limit: int, flag: str, advice: str) -> None:
    problem = f"{what} is {size} ({count:,} {unit}), over the limit of {limit:,} {unit} ({flag})"
    raise InputError(path, problem + (f"; {advice}" if advice else ""))


def check_pixels(path: str | os.PathLike[str] | None, width: int, height: int,
                 limit: int = DEFAULT_MAX_PIXELS, what: str = "photo") -> None:
    """Raise :class:`InputError` naming ``path`` when a ``width`` x ``height`` image exceeds ``limit`` pixels."""
    limit = check_limit("--max-pixels", limit)
    count = int(width) * int(height)
    if count > limit:
        _over(path, what, f"{width}x{height}", count, "pixels", limit, "--max-pixels", "")


def check_cells(path: str | os.PathLike[str] | None, cols: int, rows: int,
                limit: int = DEFAULT_MAX_CELLS, what: str = "raster", bands: int = 1, advice: str = "") -> None:
    """Raise :class:`InputError` naming ``path`` when ``cols`` x ``rows`` (x ``bands``) cells exceed ``limit``.

    ``advice`` is appended to the message (what the user can do about it).
    """
    limit = check_limit("--max-cells", limit)
    count = int(cols) * int(rows) * int(bands)
    if count > limit:
        size = f"{cols}x{rows}" + (f" with {bands} bands" if bands > 1 else "")
        _over(path, what, size, count, "cells", limit, "--max-cells", advice)
