"""Tie points with pycolmap: SIFT features, matching, and tracks as :class:`.adjust.Observations` of a block.

:func:`extract` and :func:`match` fill a COLMAP feature database on the CPU
(exhaustive matching up to :attr:`FeatureSettings.exhaustive_max` photos, spatial
beyond: each photo with its nearest neighbours by position, written as pose priors),
each pycolmap stage in a worker thread that :func:`cancellable` watches;
:func:`triangulate_known` turns them into tracks for a block whose poses are known.

A reconstruction's 3D points carry their tracks, (image id, 2D point index) pairs;
each pair is a measurement ``image.points2D[idx].xy`` in COLMAP pixels (centre of
the top-left pixel at (0.5, 0.5)), the core's convention, so pixels are taken as
they are. Observations are indexed by the *block's* image order (matched by name),
points 0..P-1 in the order of the reconstruction's sorted point ids.

Left out, and counted in :attr:`Tracks.dropped`: measurements in images the block
does not have or that have no pose in the reconstruction; points seen in fewer
than ``min_views`` of the remaining images; a point measured twice in the same
image (COLMAP allows it in a track) keeps the measurement nearest its straight
projection, since :class:`.adjust.Observations` takes one per (image, point).
"""
from __future__ import annotations

import contextlib
import os
import sys
import threading
from dataclasses import dataclass, field, replace
from typing import Callable, Iterator, TypeVar

import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from .adjust import Observations
from .block import Block
from .camera import Camera, project
from .errors import Cancelled, InputError, SettingsError
from .io_colmap import to_reconstruction
from .progress import CancelCheck, Progress, no_progress

T = TypeVar("T")


@dataclass(frozen=True)
class FeatureSettings:
    """SIFT and matching: ``matching`` "auto" (exhaustive up to ``exhaustive_max`` photos, spatial
    above), "exhaustive" or "spatial" (each photo with its ``neighbours`` nearest by position);
    ``max_features`` per photo; ``max_image_size``: photos are scaled down to this many pixels on
    their long side for SIFT (pycolmap's default, 3200: a 20 MP photo is matched at about 7 MP);
    ``threads`` (-1: all cores); ``seed``: pycolmap's random seed."""

    matching: str = "auto"
    exhaustive_max: int = 40
    neighbours: int = 20
    max_features: int = 8192
    max_image_size: int = 3200
    threads: int = -1
    seed: int = 1

    def __post_init__(self) -> None:
        if self.matching not in ("auto", "exhaustive", "spatial"):
            raise SettingsError(f"matching {self.matching!r} is not auto, exhaustive or spatial")
        if self.exhaustive_max < 2 or self.neighbours < 1 or self.max_features < 64:
            raise SettingsError("exhaustive_max >= 2, neighbours >= 1 and max_features >= 64 are needed")
        if self.max_image_size < 320:
            raise SettingsError(f"the feature image size {self.max_image_size} px is too small: 320 px or more")


@dataclass(frozen=True)
class Tracks:
    """Observations of tie points in a block and the points themselves (P, 3) in its local frame.

    ``point_ids``: the reconstruction's id of each point; ``dropped``: counts of what was
    left out (``unknown_images``, ``unposed_images``, ``short_tracks``, ``duplicates``).
    """

    observations: Observations
    points: NDArray[np.float64]
    point_ids: NDArray[np.int64]
    dropped: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points.shape[0])


def tracks_from_reconstruction(rec: pycolmap.Reconstruction, block: Block, sigma: float = 1.0, min_views: int = 2,
                               rec_origin: ArrayLike | None = None) -> Tracks:
    """The tie points of ``rec`` measured in ``block``'s images.

    ``rec_origin``: where the reconstruction's world origin lies in the block's CRS;
    by default the block's own origin (the reconstruction is in the block's local
    frame, as :func:`.io_colmap.write_colmap` writes it); 0 for a reconstruction in
    the CRS. Points come back in the local frame: xyz + rec_origin − block.origin.
    ``sigma``: the pixel sigma given to every measurement.
    """
    shift = np.zeros(3) if rec_origin is None else np.asarray(rec_origin, np.float64).reshape(3) - block.origin
    index = {name: i for i, name in enumerate(block.names)}
    image_of: dict[int, int] = {}
    unknown = unposed = 0
    for iid, im in rec.images.items():
        if im.name not in index:
            unknown += 1
        elif not im.has_pose:
            unposed += 1
        else:
            image_of[int(iid)] = index[im.name]
    xy_of = {iid: np.asarray([p.xy for p in rec.images[iid].points2D], np.float64).reshape(-1, 2)
             for iid in image_of}
    img, pt, xy, ids, xyz = [], [], [], [], []
    for pid in sorted(rec.points3D):
        p = rec.points3D[pid]
        els = [(image_of[e.image_id], xy_of[e.image_id][e.point2D_idx]) for e in p.track.elements
               if e.image_id in image_of]
        if not els:
            continue
        img.extend(e[0] for e in els)
        xy.extend(e[1] for e in els)
        pt.extend([len(ids)] * len(els))
        ids.append(int(pid))
        xyz.append(np.asarray(p.xyz, np.float64))
    img_a, pt_a = np.asarray(img, np.intp), np.asarray(pt, np.intp)
    xy_a = np.asarray(xy, np.float64).reshape(-1, 2)
    pts = np.asarray(xyz, np.float64).reshape(-1, 3) + shift
    keep, duplicates = _one_per_image(block, img_a, pt_a, xy_a, pts)
    img_a, pt_a, xy_a = img_a[keep], pt_a[keep], xy_a[keep]
    views = np.bincount(pt_a, minlength=pts.shape[0])
    good = views >= min_views
    remap = np.cumsum(good) - 1
    sel = good[pt_a]
    obs = Observations(img_a[sel], remap[pt_a[sel]], xy_a[sel], np.array([float(sigma)]), n_points=int(good.sum()))
    dropped = {"unknown_images": unknown, "unposed_images": unposed, "duplicates": duplicates,
               "short_tracks": int(rec.num_points3D() - good.sum())}
    return Tracks(obs, pts[good], np.asarray(ids, np.int64)[good], dropped)


def _one_per_image(block: Block, img: NDArray[np.intp], pt: NDArray[np.intp], xy: NDArray[np.float64],
                   pts: NDArray[np.float64]) -> tuple[NDArray[np.bool_], int]:
    """Which measurements to keep: of a point's measurements in one image, the one nearest its projection."""
    key = img.astype(np.int64) * (pts.shape[0] + 1) + pt
    uniq, counts = np.unique(key, return_counts=True)
    keep = np.ones(img.size, dtype=bool)
    twice = np.isin(key, uniq[counts > 1])
    if not twice.any():
        return keep, 0
    rows = np.flatnonzero(twice)
    err = np.full(rows.size, np.inf)
    for i in np.unique(img[rows]):
        sel = img[rows] == i
        im = block.images[int(i)]
        px = project(block.camera_of(im), im.pose, pts[pt[rows[sel]]])
        err[sel] = np.nan_to_num(np.linalg.norm(px - xy[rows[sel]], axis=1), nan=np.inf)
    order = rows[np.lexsort((err, key[rows]))]                  # by key, nearest first
    first = np.ones(order.size, dtype=bool)
    first[1:] = key[order][1:] != key[order][:-1]
    keep[order[~first]] = False
    return keep, int((~first).sum())


@contextlib.contextmanager
def pycolmap_quiet() -> Iterator[None]:
    """pycolmap's log at errors only, while the block runs (its errors come back as exceptions)."""
    old = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = 2
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def cancellable(call: Callable[[], T], cancelled: CancelCheck | None, what: str,
                poll: Callable[[], None] | None = None) -> T:
    """``call()`` (a pycolmap stage) in a worker thread, while this thread checks ``cancelled()`` and runs
    ``poll()`` every 0.2 s, so that callbacks stay on the thread that gave them.

    A stage is not stopped half-way: pycolmap 4.2.1's cancellation token, set while it
    matched or mapped, aborted the process soon after (std::terminate) in 6 of 8 tries. Cancelling raises :class:`~.errors.Cancelled` once the stage is over; a
    first Ctrl-C waits for it too (and says so), a second one leaves at once.
    """
    box: dict = {}
    done = threading.Event()     # not Thread.is_alive: an interrupted join() marks the thread stopped

    def work() -> None:
        try:
            box["value"] = call()
        except BaseException as exc:  # handed to the caller's thread
            box["error"] = exc
        finally:
            done.set()

    threading.Thread(target=work, name=f"pycolmap {what}", daemon=True).start()
    stop = interrupted = False
    while not done.is_set():
        try:
            done.wait(0.2)
        except KeyboardInterrupt:
            if interrupted:
                raise
            interrupted = True
            print(f"stopping after the {what} (pycolmap cannot be stopped half-way); interrupt again to leave "
                  "at once", file=sys.stderr)
            continue
        if poll is not None:
            poll()
        stop = stop or (cancelled is not None and cancelled())
    if interrupted:
        raise KeyboardInterrupt
    if "error" in box:
        raise box["error"]
    if stop:
        raise Cancelled(f"cancelled during the {what}")
    return box.get("value")


def extract(database: str, folder: str, names: list[str], camera: Camera | None, settings: FeatureSettings,
            cancelled: CancelCheck | None = None, camera_id: int | None = None, model: str = "SIMPLE_RADIAL") -> None:
    """SIFT features of ``names`` into ``database``, all on one camera: ``camera`` (its model and parameters),
    the database's ``camera_id``, or a new camera of ``model`` to self-calibrate."""
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = model if camera is None else camera.model
    if camera is not None:
        reader.camera_params = ",".join(repr(float(v)) for v in camera.params)
    if camera_id is not None:
        reader.existing_camera_id = camera_id
    options = pycolmap.FeatureExtractionOptions()
    options.num_threads = settings.threads
    options.sift.max_num_features = settings.max_features
    options.max_image_size = settings.max_image_size
    cancellable(lambda: pycolmap.extract_features(
        database, folder, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
        extraction_options=options, device=pycolmap.Device.cpu), cancelled, "feature extraction")


def match(database: str, positions: dict[str, NDArray[np.float64]], settings: FeatureSettings,
          cancelled: CancelCheck | None = None) -> str:
    """Match the database's photos: exhaustively, or each with its ``settings.neighbours`` nearest by
    ``positions`` (written as pose priors); returns which."""
    options = pycolmap.FeatureMatchingOptions()
    options.num_threads = settings.threads
    db = pycolmap.Database.open(database)
    try:
        images = db.read_all_images()
        spatial = settings.matching == "spatial" or (settings.matching == "auto"
                                                     and len(images) > settings.exhaustive_max)
        for im in images if spatial else []:
            if im.name in positions:
                db.write_pose_prior(pycolmap.PosePrior(
                    position=np.asarray(positions[im.name], np.float64).reshape(3, 1), corr_data_id=im.data_id,
                    coordinate_system=pycolmap.PosePriorCoordinateSystem.CARTESIAN))
    finally:
        db.close()
    if not spatial:
        cancellable(lambda: pycolmap.match_exhaustive(database, matching_options=options, device=pycolmap.Device.cpu),
                    cancelled, "matching")
        return "exhaustive"
    pairing = pycolmap.SpatialPairingOptions(max_num_neighbors=settings.neighbours, max_distance=1e12,
                                             ignore_z=True, num_threads=settings.threads)
    cancellable(lambda: pycolmap.match_spatial(database, matching_options=options, pairing_options=pairing,
                                               device=pycolmap.Device.cpu), cancelled, "matching")
    return "spatial"


def colmap_block(block: Block, photos: str) -> Block:
    """The block as a COLMAP database holds it: each image named by its photo's path relative to
    ``photos`` ('/'-separated; a Metashape label may lack the extension or the sub-folder), cameras
    numbered from 1 in the order of their ids (a database has no camera 0)."""
    if any(im.path is None for im in block.images):
        raise InputError(block.source, "the block's photos are not known (load it with the photos folder)")
    ids = {cid: k for k, cid in enumerate(sorted(block.cameras), start=1)}
    images = [replace(im, name=os.path.relpath(im.path, photos).replace(os.sep, "/"), camera_id=ids[im.camera_id])
              for im in block.images]
    return Block({ids[c]: cam for c, cam in block.cameras.items()}, images, block.origin.copy(), block.crs,
                 block.source, list(block.notes))


def triangulate_known(block: Block, photos: str, work: str, settings: FeatureSettings = FeatureSettings(),
                      sigma: float = 1.0, progress: Progress | None = None, cancelled: CancelCheck | None = None,
                      max_error_px: float = 8.0) -> tuple[pycolmap.Reconstruction, Tracks, Block]:
    """Tie points for a block with poses and no tracks: SIFT, matching (spatial by the camera centres
    beyond ``settings.exhaustive_max`` photos), triangulation with poses and cameras held.

    ``max_error_px``: the straight reprojection error a measurement may have; wider than
    SfM's usual 4 px, since straight rays do not fit seabed points seen through water
    by poses that are right. ``sigma``: the tracks' pixel sigma. Returns the reconstruction (block's local frame; images
    named as :func:`colmap_block` has them), its tracks, and that block.
    """
    say = progress or no_progress
    root = os.fspath(photos)
    named = colmap_block(block, root)
    database = os.path.join(work, "database.db")
    db = pycolmap.Database.open(database)
    try:
        for cid, cam in named.cameras.items():
            db.write_camera(pycolmap.Camera(model=cam.model, width=cam.width, height=cam.height,
                                            params=cam.params.tolist(), camera_id=cid), use_camera_id=True)
    finally:
        db.close()
    with pycolmap_quiet():
        say(0, 3, f"SIFT features of {len(block.images)} photos")
        for cid in sorted(named.cameras):
            names = [im.name for im in named.images if im.camera_id == cid]
            extract(database, root, names, None, settings, cancelled, camera_id=cid)
        say(1, 3, "matching")
        match(database, {im.name: im.pose.centre for im in named.images}, settings, cancelled)
        say(2, 3, "triangulation with the poses held")
        db = pycolmap.Database.open(database)
        try:
            ids = {im.name: int(im.image_id) for im in db.read_all_images()}
        finally:
            db.close()
        # The reconstruction's image (and frame) ids must be the database's: images in id order, ids 1..M.
        if sorted(ids.values()) != list(range(1, len(named.images) + 1)):
            raise InputError(work, "the feature database does not hold the block's photos once each")
        rec = to_reconstruction(named.with_images(sorted(named.images, key=lambda im: ids[im.name])))
        opts = pycolmap.IncrementalPipelineOptions()
        opts.num_threads, opts.random_seed, opts.extract_colors = settings.threads, settings.seed, False
        tri = opts.triangulation
        tri.merge_max_reproj_error = tri.complete_max_reproj_error = max_error_px
        opts.mapper.filter_max_reproj_error = max_error_px
        rec = cancellable(lambda: pycolmap.triangulate_points(
            rec, database, root, os.path.join(work, "triangulated"), clear_points=True, options=opts,
            refine_intrinsics=False), cancelled, "triangulation")
    say(3, 3, f"{rec.num_points3D()} tie points")
    return rec, tracks_from_reconstruction(rec, named, sigma=sigma), named
