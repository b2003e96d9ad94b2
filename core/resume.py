"""What a resumed run must share with the run in its folder: content and real paths, not spellings."""
from __future__ import annotations

import hashlib
import json
import os

import numpy as np
from dataclasses import asdict

from .atomic import read_json, write_json
from .block import Block
from .errors import SettingsError
from .outputs import real
from .raster import Raster
from .runfolder import RunFolder
from .settings import CorrectionSettings


def fingerprint(block: Block, settings: CorrectionSettings, provisional: Raster | None,
                positions: dict | None = None) -> dict:
    """What a resumed run must share with the run in the folder: content and real paths, not spellings
    (and the camera positions a re-orientation holds to, by content)."""
    keep = asdict(settings)
    # The surface by its content (older runs recorded none: the plane z = water_level, the default None).
    keep["water_surface"] = None if settings.water_surface is None else settings.water_surface.digest()
    for k in ("iterations", "tolerance", "threads", "stop_on_divergence"):
        keep.pop(k)
    keep["z_range"] = list(keep["z_range"]) if keep["z_range"] else None
    keep["cameras"] = real(block.source) if block.source else None
    keep["cameras_digest"] = block_digest(block)
    keep["photos"] = sorted(real(im.path) for im in block.images if im.path)
    keep["provisional_dsm"] = None if provisional is None else (
        real(provisional.source) if provisional.source else "sha256:" + provisional.digest())
    if positions:
        h = hashlib.sha256(json.dumps(sorted((n, np.asarray(xyz, np.float64).tolist(), float(s)) for n, (xyz, s)
                                             in positions.items()), allow_nan=True).encode())
        keep["positions"] = h.hexdigest()[:32]
    return keep


def block_digest(block: Block) -> str:
    """A digest of the block's cameras, names and poses (the content, whatever file it came from)."""
    h = hashlib.sha256()
    for cid, cam in sorted(block.cameras.items()):
        h.update(json.dumps([cid, cam.model, cam.width, cam.height, cam.params.tolist()]).encode())
    for im in block.images:
        h.update(json.dumps([im.name, im.camera_id, im.pose.rotation.tolist(), im.pose.centre.tolist()]).encode())
    h.update(json.dumps(block.origin.tolist()).encode())
    return h.hexdigest()[:32]


def same_run(old: dict, new: dict, defaults: dict) -> list[str]:
    """The settings that differ; paths recorded by older versions are compared as real paths."""
    def norm(key: str, value):
        if key in ("cameras", "provisional_dsm") and isinstance(value, str):
            return real(value)
        if key == "photos" and isinstance(value, list):
            return sorted(real(v) for v in value)
        return value
    diff = []
    for k in sorted(set(new) | set(old)):
        if k in ("cameras_digest", "match") and k not in old:
            continue                                   # older runs recorded no digest and no match settings
        if k == "match" and isinstance(old.get(k), dict) and isinstance(new.get(k), dict):
            # a matcher setting an older version did not have (mask_glint) is not held against its run
            if any(old[k][m] != v for m, v in new[k].items() if m in old[k]):
                diff.append(k)
            continue
        if norm(k, new.get(k)) != norm(k, old.get(k, defaults.get(k))):
            diff.append(k)
    return diff


def check_or_record(folder: RunFolder, fp: dict, settings: CorrectionSettings) -> None:
    """A rerun must have this run's settings; a new run records them."""
    run_path = folder.run_json
    if os.path.isfile(run_path):
        # A setting a run from an older version did not record had its default then.
        defaults = asdict(CorrectionSettings(settings.water_level, settings.ior))
        diff = same_run(read_json(run_path), fp, defaults)
        if diff:
            raise SettingsError(f"{folder.root} holds a run with other settings ({', '.join(diff)}): "
                                "use another --out, or delete it to start again")
    else:
        write_json(run_path, fp)
