"""Check points: ``id, x, y, z`` rows in CSV (header optional, delimiter sniffed)."""
from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path
from .errors import InputError


@dataclass(frozen=True)
class CheckPoints:
    ids: list[str]
    xyz: NDArray[np.float64]    # (N, 3) in the block's local frame

    def __len__(self) -> int:
        return len(self.ids)


def write_checkpoints(path: str | os.PathLike[str], rows: list[tuple[str, float, float, float]],
                      origin: NDArray[np.float64] | None = None) -> None:
    """Write ``id,x,y,z`` with a header; ``origin`` is added (back to the CRS)."""
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    with atomic_path(path, ".csv") as tmp, open(tmp, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(["id", "x", "y", "z"])
        for pid, x, y, z in rows:
            w.writerow([pid, f"{x + o[0]:.4f}", f"{y + o[1]:.4f}", f"{z + o[2]:.4f}"])


def read_checkpoints(path: str | os.PathLike[str], origin: NDArray[np.float64] | None = None) -> CheckPoints:
    """Read check points; ``origin`` is subtracted (into the block's local frame)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise InputError(path, "check point file does not exist")
    with open(path, encoding="utf-8-sig") as fh:
        text = fh.read()
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise InputError(path, "no check points")
    try:
        dialect = csv.Sniffer().sniff(lines[0] + "\n" + "\n".join(lines[1:5]), delimiters=",;\t ")
    except csv.Error:
        dialect = csv.excel
    rows = list(csv.reader(io.StringIO("\n".join(lines)), dialect))
    first = [c.strip() for c in rows[0] if c.strip()]
    has_header = len(first) >= 4 and not _is_number(first[1])
    ids, xyz, seen = [], [], set()
    start = 1 if has_header else 0
    for lineno, row in enumerate(rows[start:], start=start + 1):
        cells = [c.strip() for c in row if c.strip()]
        if len(cells) < 4:
            raise InputError(path, f"line {lineno}: expected id, x, y, z; got {len(cells)} value(s)")
        try:
            vals = [float(c) for c in cells[1:4]]
        except ValueError:
            raise InputError(path, f"line {lineno}: x, y, z must be numbers, got {cells[1:4]}") from None
        if cells[0] in seen:
            raise InputError(path, f"line {lineno}: duplicate check point id {cells[0]!r}")
        seen.add(cells[0])
        ids.append(cells[0])
        xyz.append(vals)
    o = np.zeros(3) if origin is None else np.asarray(origin, dtype=np.float64)
    return CheckPoints(ids, np.asarray(xyz, dtype=np.float64).reshape(-1, 3) - o)


def _is_number(s: str) -> bool:
    try:
        float(s)
        return True
    except ValueError:
        return False
