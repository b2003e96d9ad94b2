"""Refraction-aware bundle adjustment of a block's poses and tie points.

SfM run over wet photos with straight rays lets the seabed tie points pull the poses:
the adjustment absorbs refraction into them. This adjustment projects every seabed
tie point through its refraction point on the water plane (:mod:`.twomedia`) and every
land point straight, so the poses come out as if the photos were dry.

Unknowns: each image's rotation (a rotation vector ω, R = Exp(ω)·R₀, relative to its
initial world-from-camera rotation R₀) and centre, every tie point's XYZ and,
optionally, the intrinsics of each camera (focal length, principal point, the first
two radial terms k1, k2; fixed by default: a pre-calibrated camera keeps them, since
refraction biases self-calibration, Skarlatos & Agrafiotis 2018, §2.3). The water level and index are known.

Residuals: reprojection errors over their pixel sigma, and camera positions (GNSS)
over their sigma as a prior (the datum). Each tie point is seabed (below the water:
two-media projection) or land (straight) by its current height; the classes are
decided again after every least-squares run as the points move (an outer loop of a
few runs, stopped when no point changes side).

Solver: :func:`scipy.optimize.least_squares`, trust-region reflective with the
sparse LSMR trust-region solver, ``x_scale="jac"`` and tight tolerances. The
Jacobian is analytic and sparse (an observation depends on its image's 6 pose
unknowns, its point's 3 and its camera's intrinsics): the two-media derivatives
come from the implicit-function theorem on Snell's equation, the rotation's from
the left Jacobian of SO(3), the lens model's from central differences through
pycolmap. scipy's finite differences over the same sparsity pattern
(``jacobian="2-point"``) give the same solution at a few times the cost. Nothing
dense is ever built: memory is linear in the observations.

Why scipy and not Ceres: pyceres is not on the project's dependency list and has
no wheels for every Python that Blender ships, while scipy (already a dependency,
1.17.1) is on all of them; TRF with LSMR and a tight LSMR tolerance reaches the
same minimum, far below the noise (bench/adjust_synthetic.py), on blocks of
thousands of points and hundreds of images.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import least_squares

from .adjust_problem import ALL_INTRINSICS, LOSSES, AdjustSettings, _Problem
from .block import Block
from .camera import Camera, Pose
from .errors import InputError, SettingsError
from .observations import (DEFAULT_POSITION_SIGMA, Observations, observation_rays, pose_errors, position_priors,
                           read_positions, rotation_error_deg, simulate_observations, triangulate_tracks)
from .refraction import check_ior
from .twomedia import check_cameras_above

__all__ = ["ALL_INTRINSICS", "DEFAULT_POSITION_SIGMA", "LOSSES", "AdjustResult", "AdjustSettings", "Observations",
           "adjust", "observation_rays", "pose_errors", "position_priors", "read_positions", "rotation_error_deg",
           "simulate_observations", "triangulate_tracks"]


@dataclass(frozen=True)
class AdjustResult:
    """The adjusted block and how the adjustment went.

    ``points`` (P, 3): NaN for tie points left out (``used`` False); ``seabed`` (P,):
    each point's final class; ``image_rms`` (M,): reprojection RMS in pixels of each
    image's observations (NaN without any); ``free`` (M,): images whose pose moved.
    ``cost_before`` / ``cost_after``: ½·Σρ(r²) of the normalised residuals at the start
    and at the end. ``summary``: the same in JSON-ready form with counts and timings.
    """

    block: Block
    points: NDArray[np.float64]
    used: NDArray[np.bool_]
    seabed: NDArray[np.bool_]
    image_rms: NDArray[np.float64]
    free: NDArray[np.bool_]
    outer_iterations: int
    nfev: int
    cost_before: float
    cost_after: float
    summary: dict

    @property
    def poses(self) -> list[Pose]:
        return [im.pose for im in self.block.images]

    @property
    def cameras(self) -> dict[int, Camera]:
        return self.block.cameras


def adjust(block: Block, observations: Observations, water_level: float | None = None,
           n_water: float | None = None, *, points: ArrayLike | None = None, positions: ArrayLike | None = None,
           position_sigma: ArrayLike = DEFAULT_POSITION_SIGMA, settings: AdjustSettings = AdjustSettings(),
           progress: Callable[[str], None] | None = None) -> AdjustResult:
    """Bundle-adjust ``block`` on tie-point ``observations``, refracting at the water.

    ``water_level`` (z of the horizontal water plane, block units) and ``n_water``
    are needed when ``settings.refraction`` is on; with it off they only name each
    point's class in the result. ``points`` (P, 3): initial tie points (default: the
    refracted multi-ray intersection of each track from the initial poses).
    ``positions`` (M, 3): camera positions in the block's local frame (NaN rows: none)
    with ``position_sigma`` (scalar, (M,) or (M, 3), metres): the datum. Without
    positions the datum is free and only the trust region holds the block in place.
    """
    t_start = time.perf_counter()
    say = progress or (lambda _msg: None)
    n_img = len(block.images)
    if observations.image.size and observations.image.max() >= n_img:
        raise InputError(None, f"observations refer to image {int(observations.image.max())}, "
                         f"the block has {n_img}")
    if settings.refraction:
        if water_level is None or n_water is None:
            raise SettingsError("refraction-aware adjustment needs the water level and the refractive index")
        n_water = check_ior(n_water)
        check_cameras_above(block.centres, water_level)
    z_w = None if water_level is None else float(water_level)
    if points is None:
        pts0, _ = triangulate_tracks(block, observations, z_w if settings.refraction else None,
                                     n_water if settings.refraction else None)
    else:
        pts0 = np.array(points, dtype=np.float64).reshape(-1, 3)
        if pts0.shape[0] != observations.n_points:
            raise InputError(None, f"{pts0.shape[0]} initial points for {observations.n_points} tie points")
    pos = np.full((n_img, 3), np.nan) if positions is None else np.array(positions, np.float64).reshape(n_img, 3)
    used = (np.bincount(observations.point, minlength=pts0.shape[0]) >= settings.min_views) \
        & np.all(np.isfinite(pts0), axis=1)
    free = np.bincount(observations.image[used[observations.point]], minlength=n_img) >= settings.min_points
    if not free.any() or not used.any():
        raise InputError(None, "nothing to adjust: no image measures enough tie points seen twice")
    prob = _Problem(block, observations, free, used, pos, _position_sigmas(position_sigma, n_img), z_w, n_water,
                    settings)
    x0 = prob.x0(pts0[used])
    prob.seabed_obs = prob.classify(pts0[used])[prob.pt]
    cost_before = prob.cost(x0)
    say(f"adjusting {free.sum()} images, {used.sum()} points ({prob.classify(pts0[used]).sum()} seabed), "
        f"{prob.img.size} observations; cost {cost_before:.6g}")
    x, seabed, run = _solve(prob, x0, say)
    run.update(cost_before=cost_before, time_s=time.perf_counter() - t_start)
    return _result(prob, x, seabed, used, run, pts0.shape[0])


def _position_sigmas(position_sigma: ArrayLike, n_img: int) -> NDArray[np.float64]:
    """Position sigmas as (M, 3) from a scalar, one per image (M,) or per axis (M, 3)."""
    sig = np.asarray(position_sigma, dtype=np.float64)
    try:
        sig = np.broadcast_to(sig[:, None] if sig.ndim == 1 else sig, (n_img, 3))
    except ValueError:
        raise SettingsError(f"position sigmas: shape {sig.shape} is not (), (M,) or (M, 3) "
                            f"for {n_img} images") from None
    if not np.all(sig > 0):
        raise SettingsError("position sigmas must be positive")
    return sig


def _solve(prob: _Problem, x: NDArray[np.float64],
           say: Callable[[str], None]) -> tuple[NDArray[np.float64], NDArray[np.bool_], dict]:
    """Least-squares runs until no point changes side (or ``outer_iterations`` runs).

    A point that has changed side twice (it sits on the water line, within its noise)
    keeps the class it has then, so the runs cannot cycle. Returns the solution, the
    classes it was solved with and the run's statistics.
    """
    settings = prob.settings
    seabed_pt = prob.classify(x[prob.point_col0:prob.point_col0 + 3 * prob.n_pt].reshape(-1, 3))
    prob.seabed_obs = seabed_pt[prob.pt]
    flips = np.zeros(prob.n_pt, dtype=np.int64)
    analytic = settings.jacobian == "analytic"
    sparsity = None if analytic else prob.sparsity()
    run = {"nfev": 0, "njev": 0, "outer_iterations": 0, "changed_side_last": 0, "water_line_points": 0}
    for outer in range(1, settings.outer_iterations + 1):
        tr_options: dict = {"atol": settings.lsmr_tol, "btol": settings.lsmr_tol}
        if settings.lsmr_maxiter is not None:
            tr_options["maxiter"] = settings.lsmr_maxiter
        sol = least_squares(prob.residuals, x, jac=prob.jacobian if analytic else settings.jacobian,
                            jac_sparsity=sparsity, method="trf", x_scale="jac", loss=settings.loss,
                            f_scale=settings.f_scale, ftol=settings.ftol, xtol=settings.xtol, gtol=settings.gtol,
                            tr_solver="lsmr", tr_options=tr_options, max_nfev=settings.max_nfev)
        x = sol.x
        new = prob.classify(x[prob.point_col0:prob.point_col0 + 3 * prob.n_pt].reshape(-1, 3))
        new[flips >= 2] = seabed_pt[flips >= 2]
        moved = new != seabed_pt
        flips += moved
        changed = int(moved.sum())
        run.update(nfev=run["nfev"] + sol.nfev, njev=run["njev"] + sol.njev, outer_iterations=outer,
                   changed_side_last=changed, status=int(sol.status), message=str(sol.message),
                   cost_after=float(sol.cost), water_line_points=int(np.sum(flips >= 2)))
        say(f"run {outer}: cost {sol.cost:.6g}, {sol.nfev} evaluations, {changed} point(s) changed side")
        if not settings.refraction or changed == 0:
            break
        seabed_pt = new
        prob.seabed_obs = seabed_pt[prob.pt]
        run["cost_after"] = prob.cost(x)
    return x, seabed_pt, run


def _result(prob: _Problem, x: NDArray[np.float64], seabed_used: NDArray[np.bool_], used: NDArray[np.bool_],
            run: dict, n_pts: int) -> AdjustResult:
    block, settings = prob.block, prob.settings
    n_img = len(block.images)
    free = np.zeros(n_img, dtype=bool)
    free[prob.free_idx] = True
    rot, cen, pts, cams = prob.unpack(x)
    sq = np.sum(prob.reprojection(x) ** 2, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        image_rms = np.sqrt(np.bincount(prob.img, weights=sq, minlength=n_img)
                            / np.bincount(prob.img, minlength=n_img))
    images = [replace(im, pose=Pose(rot[i], cen[i])) if free[i] else im for i, im in enumerate(block.images)]
    out_block = Block(cams, images, origin=block.origin, crs=block.crs, source=block.source, notes=list(block.notes))
    all_pts = np.full((n_pts, 3), np.nan)
    all_pts[used] = pts
    seabed = np.zeros(n_pts, dtype=bool)
    seabed[used] = seabed_used if settings.refraction else prob.classify(pts)
    summary = {
        "refraction": settings.refraction, "water_level": prob.z_w, "ior": prob.n,
        "images": n_img, "images_adjusted": int(free.sum()), "points": int(used.sum()),
        "points_left_out": int(n_pts - used.sum()), "seabed_points": int(seabed[used].sum()),
        "land_points": int((~seabed[used]).sum()), "observations": int(prob.img.size),
        "position_priors": int(prob.prior_img.size), "intrinsics": list(settings.intrinsics),
        "loss": settings.loss, "jacobian": settings.jacobian, **run,
        "rms_px": float(np.sqrt(np.mean(sq))) if sq.size else float("nan"),
        "unknowns": prob.n_x, "residuals": int(2 * prob.img.size + 3 * prob.prior_img.size),
    }
    return AdjustResult(out_block, all_pts, used, seabed, image_rms, free, run["outer_iterations"], run["nfev"],
                        run["cost_before"], run["cost_after"], summary)
