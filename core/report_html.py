"""A single self-contained HTML accuracy report: tables, SVG plots, error maps as embedded PNG.

No plotting library: the plots are small hand-written SVG (scatter with a 1:1 line,
error against depth with its regression line, histograms) so the report can be made
inside Blender too. Images (error maps, cross sections) are embedded as base64 PNG.
"""
from __future__ import annotations

import base64
import html

import cv2
import numpy as np
from numpy.typing import NDArray

from .atomic import atomic_path, write_json
from .raster import Raster
from .viz import colour_map, symmetric_range

_PALETTE = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f"]
_W, _H, _L, _B = 520, 340, 60, 45


def _nice_ticks(lo: float, hi: float, n: int = 5) -> list[float]:
    span = max(hi - lo, 1e-9)
    raw = span / n
    mag = 10 ** np.floor(np.log10(raw))
    step = next(m * mag for m in (1, 2, 2.5, 5, 10) if m * mag >= raw)
    return [float(v) + 0.0 for v in np.round(np.arange(np.ceil(lo / step) * step, hi + 1e-9 * span, step), 10)]


class _Axes:
    def __init__(self, x_range, y_range, xlabel: str, ylabel: str, title: str) -> None:
        self.x0, self.x1 = x_range
        self.y0, self.y1 = y_range
        self.parts = [f'<text x="{_W / 2}" y="16" text-anchor="middle" font-weight="bold">{html.escape(title)}</text>']
        for t in _nice_ticks(self.x0, self.x1):
            u = self.u(t)
            self.parts.append(f'<line x1="{u:.1f}" y1="24" x2="{u:.1f}" y2="{_H - _B}" stroke="#eee"/>'
                              f'<text x="{u:.1f}" y="{_H - _B + 16}" text-anchor="middle">{t:g}</text>')
        for t in _nice_ticks(self.y0, self.y1):
            v = self.v(t)
            self.parts.append(f'<line x1="{_L}" y1="{v:.1f}" x2="{_W - 10}" y2="{v:.1f}" stroke="#eee"/>'
                              f'<text x="{_L - 6}" y="{v + 4:.1f}" text-anchor="end">{t:g}</text>')
        self.parts.append(f'<rect x="{_L}" y="24" width="{_W - 10 - _L}" height="{_H - _B - 24}" fill="none" stroke="#333"/>')
        self.parts.append(f'<text x="{(_W + _L) / 2}" y="{_H - 8}" text-anchor="middle">{html.escape(xlabel)}</text>')
        self.parts.append(f'<text transform="translate(14,{(_H - _B) / 2 + 12}) rotate(-90)" text-anchor="middle">'
                          f'{html.escape(ylabel)}</text>')
        self.legend: list[tuple[str, str]] = []

    def u(self, x):
        return _L + (np.asarray(x) - self.x0) / max(self.x1 - self.x0, 1e-12) * (_W - 10 - _L)

    def v(self, y):
        return _H - _B - (np.asarray(y) - self.y0) / max(self.y1 - self.y0, 1e-12) * (_H - _B - 24)

    def points(self, x, y, colour: str, label: str) -> None:
        us, vs = self.u(x), self.v(y)
        self.parts += [f'<circle cx="{a:.1f}" cy="{b:.1f}" r="2.5" fill="{colour}" fill-opacity="0.7"/>'
                       for a, b in zip(us, vs)]
        self.legend.append((label, colour))

    def line(self, x, y, colour: str, label: str | None = None, dash: str = "") -> None:
        pts = " ".join(f"{a:.1f},{b:.1f}" for a, b in zip(self.u(x), self.v(y)))
        self.parts.append(f'<polyline points="{pts}" fill="none" stroke="{colour}" stroke-width="1.6" '
                          f'stroke-dasharray="{dash}"/>')
        if label:
            self.legend.append((label, colour))

    def bars(self, edges, counts, colour: str, label: str) -> None:
        for a, b, c in zip(edges[:-1], edges[1:], counts):
            x0, x1, y = self.u(a), self.u(b), self.v(c)
            self.parts.append(f'<rect x="{x0:.1f}" y="{y:.1f}" width="{max(x1 - x0 - 0.5, 0.5):.1f}" '
                              f'height="{self.v(0) - y:.1f}" fill="{colour}" fill-opacity="0.55"/>')
        self.legend.append((label, colour))

    def svg(self) -> str:
        for k, (label, colour) in enumerate(self.legend):
            y = 34 + 16 * k
            self.parts.append(f'<rect x="{_W - 190}" y="{y - 9}" width="12" height="10" fill="{colour}"/>'
                              f'<text x="{_W - 172}" y="{y}">{html.escape(label)}</text>')
        return (f'<svg xmlns="http://www.w3.org/2000/svg" width="{_W}" height="{_H}" font-family="sans-serif" '
                f'font-size="11">' + "".join(self.parts) + "</svg>")


def scatter_depths(series: dict[str, tuple[NDArray, NDArray]], title: str) -> str:
    """Estimated against true depth, one colour per series, with the 1:1 line."""
    allv = np.concatenate([np.r_[a, b] for a, b in series.values()]) if series else np.zeros(2)
    hi = float(np.nanmax(allv)) * 1.05 if allv.size else 1.0
    ax = _Axes((0, hi), (0, hi), "true depth (m)", "estimated depth (m)", title)
    ax.line([0, hi], [0, hi], "#000", "1:1", dash="4,3")
    for k, (name, (true, est)) in enumerate(series.items()):
        ax.points(true, est, _PALETTE[k % len(_PALETTE)], name)
    return ax.svg()


def error_vs_depth(series: dict[str, tuple[NDArray, NDArray, dict]], title: str) -> str:
    depth_max = max((float(np.max(d)) for d, _, _ in series.values() if len(d)), default=1.0)
    errs = np.concatenate([e for _, e, _ in series.values()]) if series else np.zeros(1)
    lo, hi = (float(np.min(errs)), float(np.max(errs))) if errs.size else (-1.0, 1.0)
    pad = 0.1 * max(hi - lo, 0.01)
    ax = _Axes((0, depth_max * 1.05), (lo - pad, hi + pad), "true depth (m)", "error (m, + = too shallow)", title)
    ax.line([0, depth_max * 1.05], [0, 0], "#000", dash="2,2")
    for k, (name, (d, e, reg)) in enumerate(series.items()):
        c = _PALETTE[k % len(_PALETTE)]
        ax.points(d, e, c, name)
        if reg.get("slope") is not None:
            xs = np.array([0.0, depth_max])
            ax.line(xs, reg["slope"] * xs + reg["intercept"], c, dash="6,3")
    return ax.svg()


def histogram(series: dict[str, NDArray], title: str, bins: int = 30) -> str:
    allv = np.concatenate(list(series.values())) if series else np.zeros(1)
    lo, hi = (float(np.percentile(allv, 0.5)), float(np.percentile(allv, 99.5))) if allv.size else (-1.0, 1.0)
    if hi <= lo:
        lo, hi = lo - 0.5, hi + 0.5
    edges = np.linspace(lo, hi, bins + 1)
    counts = {n: np.histogram(np.clip(v, lo, hi), edges)[0] for n, v in series.items()}
    top = max((int(c.max()) for c in counts.values()), default=1)
    ax = _Axes((lo, hi), (0, top * 1.1), "error (m)", "count", title)
    for k, (name, c) in enumerate(counts.items()):
        ax.bars(edges, c, _PALETTE[k % len(_PALETTE)], name)
    return ax.svg()


def png_data_uri(image: NDArray[np.uint8]) -> str:
    ok, buf = cv2.imencode(".png", image)
    return "data:image/png;base64," + base64.b64encode(buf.tobytes()).decode("ascii")


def error_map(dsm: Raster, reference: Raster, max_side: int = 900) -> tuple[str, float]:
    """The DSM − reference map as a diverging-colour PNG (data URI) and its colour range (± m)."""
    diff = dsm.data - reference.sample_at(dsm)
    lo, hi = symmetric_range(diff)
    rgba = colour_map(diff.ravel(), lo, hi, diverging=True).reshape(diff.shape + (4,))
    img = (rgba[..., 2::-1] * 255).astype(np.uint8)
    img[~np.isfinite(diff)] = 255
    scale = min(1.0, max_side / max(img.shape[:2]))
    if scale < 1:
        img = cv2.resize(img, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    return png_data_uri(img), hi


def table(rows: list[dict], columns: list[tuple[str, str, str]]) -> str:
    head = "".join(f"<th>{html.escape(title)}</th>" for _, title, _ in columns)
    body = []
    for r in rows:
        cells = []
        for key, _, fmt in columns:
            v = r.get(key)
            cells.append(f"<td>{'' if v is None else (format(v, fmt) if fmt and isinstance(v, (int, float)) else html.escape(str(v)))}</td>")
        body.append("<tr>" + "".join(cells) + "</tr>")
    return f"<table><tr>{head}</tr>{''.join(body)}</table>"


def write_report(path: str, title: str, sections: list[tuple[str, str]], data: dict) -> None:
    """Write the HTML (sections: heading, HTML body) and, beside it, the same numbers as JSON."""
    style = ("body{font-family:sans-serif;max-width:1100px;margin:24px auto;color:#222}"
             "table{border-collapse:collapse;margin:8px 0 18px}td,th{border:1px solid #ccc;padding:3px 8px;"
             "text-align:right}th{background:#f3f3f3}h2{border-bottom:1px solid #ddd;padding-bottom:4px}"
             ".plots{display:flex;flex-wrap:wrap;gap:12px}img{max-width:100%;border:1px solid #ddd}")
    body = "".join(f"<h2>{html.escape(h)}</h2>{content}" for h, content in sections)
    doc = (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title>"
           f"<style>{style}</style></head><body><h1>{html.escape(title)}</h1>{body}</body></html>")
    with atomic_path(path, ".html") as tmp, open(tmp, "w", encoding="utf-8") as fh:
        fh.write(doc)
    write_json(path.rsplit(".", 1)[0] + ".json", data, sort_keys=False)

