"""Cameras (intrinsics + distortion as pycolmap models) and vectorised projection.

Pixel coordinates are COLMAP's: the centre of the top-left pixel is (0.5, 0.5).
Use :func:`to_opencv_pixels` / :func:`from_opencv_pixels` at the cv2 boundary.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np
import pycolmap
from numpy.typing import ArrayLike, NDArray

from .errors import SettingsError

#: COLMAP models whose parameter lists start with (f | fx, fy), cx, cy.
_FOCAL_PARAMS = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 1, "RADIAL": 1, "OPENCV": 2,
                 "FULL_OPENCV": 2, "OPENCV_FISHEYE": 2, "SIMPLE_RADIAL_FISHEYE": 1, "RADIAL_FISHEYE": 1,
                 "THIN_PRISM_FISHEYE": 2, "RAD_TAN_THIN_PRISM_FISHEYE": 2, "FOV": 2}


def to_opencv_pixels(xy: ArrayLike) -> NDArray[np.float64]:
    """COLMAP pixel coordinates → OpenCV's (centre of the top-left pixel at (0, 0))."""
    return np.asarray(xy, dtype=np.float64) - 0.5


def from_opencv_pixels(xy: ArrayLike) -> NDArray[np.float64]:
    """OpenCV pixel coordinates → COLMAP's."""
    return np.asarray(xy, dtype=np.float64) + 0.5


@dataclass(frozen=True)
class Camera:
    """Intrinsics of one physical camera: a COLMAP model name, image size, parameters."""

    model: str
    width: int
    height: int
    params: NDArray[np.float64] = field(repr=False)

    def __post_init__(self) -> None:
        params = np.asarray(self.params, dtype=np.float64).ravel()
        object.__setattr__(self, "params", params)
        if self.model not in _FOCAL_PARAMS:
            raise SettingsError(f"camera model {self.model!r} is not supported")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise SettingsError(f"camera size {self.width}x{self.height} is not positive")
        if not np.all(np.isfinite(params)):
            raise SettingsError(f"camera parameters contain NaN or inf: {params.tolist()}")
        # Validate the parameter count by building the pycolmap camera once.
        _ = self.colmap
        fx, fy = self.focal
        if not (fx > 0 and fy > 0):
            raise SettingsError(f"camera focal length ({fx:g}, {fy:g}) px is not positive")

    @cached_property
    def colmap(self) -> pycolmap.Camera:
        """The equivalent pycolmap camera (built once)."""
        cam = pycolmap.Camera(model=self.model, width=int(self.width), height=int(self.height),
                              params=self.params.tolist())
        if not cam.verify_params():
            raise SettingsError(f"camera model {self.model} needs {len(cam.params)} parameters, "
                                f"got {self.params.size}")
        return cam

    @property
    def focal(self) -> tuple[float, float]:
        """(fx, fy) in pixels."""
        k = _FOCAL_PARAMS[self.model]
        return (float(self.params[0]), float(self.params[0] if k == 1 else self.params[1]))

    @property
    def principal_point(self) -> tuple[float, float]:
        """(cx, cy) in COLMAP pixel coordinates."""
        k = _FOCAL_PARAMS[self.model]
        return float(self.params[k]), float(self.params[k + 1])

    @property
    def has_distortion(self) -> bool:
        k = _FOCAL_PARAMS[self.model]
        return bool(np.any(self.params[k + 2:] != 0.0))

    def cam_from_img(self, pixels: ArrayLike) -> NDArray[np.float64]:
        """Undistorted normalised coordinates (N, 2) of pixels (N, 2); NaN where it fails."""
        px = np.ascontiguousarray(np.asarray(pixels, dtype=np.float64).reshape(-1, 2))
        out = np.asarray(self.colmap.cam_from_img(px), dtype=np.float64).reshape(-1, 2)
        bad = ~np.all(np.isfinite(px), axis=1)
        if bad.any():
            out[bad] = np.nan
        return out

    def img_from_cam(self, points_cam: ArrayLike) -> NDArray[np.float64]:
        """Pixels (N, 2) of camera-frame points (N, 3); NaN for points behind the camera."""
        p = np.ascontiguousarray(np.asarray(points_cam, dtype=np.float64).reshape(-1, 3))
        out = np.asarray(self.colmap.img_from_cam(p, check_cheirality=False), dtype=np.float64).reshape(-1, 2)
        out[~(p[:, 2] > 0.0)] = np.nan
        return out

    def with_size(self, width: int, height: int) -> "Camera":
        """The same camera rescaled to another image size (for working at reduced resolution)."""
        cam = pycolmap.Camera(model=self.model, width=int(self.width), height=int(self.height),
                              params=self.params.tolist())
        cam.rescale(int(width), int(height))
        return Camera(self.model, int(width), int(height), np.asarray(cam.params))

    def gsd(self, distance: float) -> float:
        """Ground sample distance (metres per pixel) at ``distance`` along the axis."""
        return float(distance) / float(np.sqrt(self.focal[0] * self.focal[1]))


@dataclass(frozen=True)
class Pose:
    """World-from-camera pose: X_world = rotation · x_cam + centre."""

    rotation: NDArray[np.float64]
    centre: NDArray[np.float64]

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64).reshape(3, 3)
        c = np.asarray(self.centre, dtype=np.float64).reshape(3)
        if not (np.all(np.isfinite(r)) and np.all(np.isfinite(c))):
            raise SettingsError("pose contains NaN or inf")
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) <= 0:
            raise SettingsError("pose rotation is not a proper rotation matrix")
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "centre", c)

    @classmethod
    def from_cam_from_world(cls, r_cw: ArrayLike, t_cw: ArrayLike) -> "Pose":
        """From COLMAP's x_cam = R·X + t."""
        r_cw = np.asarray(r_cw, dtype=np.float64).reshape(3, 3)
        t_cw = np.asarray(t_cw, dtype=np.float64).reshape(3)
        return cls(r_cw.T, -r_cw.T @ t_cw)

    @property
    def cam_from_world(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(R, t) with x_cam = R·X + t."""
        r = self.rotation.T
        return r, -r @ self.centre

    @property
    def matrix(self) -> NDArray[np.float64]:
        """4×4 world-from-camera matrix."""
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = self.rotation, self.centre
        return m


def project(camera: Camera, pose: Pose, points: ArrayLike) -> NDArray[np.float64]:
    """Pixels (N, 2) of world points (N, 3); NaN behind the camera."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    cam_pts = (p - pose.centre) @ pose.rotation
    return camera.img_from_cam(cam_pts)


def backproject(camera: Camera, pose: Pose, pixels: ArrayLike) -> NDArray[np.float64]:
    """Unit ray directions (N, 3) in world of pixels (N, 2); the rays start at ``pose.centre``."""
    xy = camera.cam_from_img(pixels)
    rays = np.concatenate([xy, np.ones((xy.shape[0], 1))], axis=1)
    rays /= np.linalg.norm(rays, axis=1, keepdims=True)
    return rays @ pose.rotation.T


def in_image(camera: Camera, pixels: ArrayLike, margin: float = 0.0) -> NDArray[np.bool_]:
    """Which pixels fall inside the image (COLMAP coordinates, [0, W] × [0, H])."""
    px = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
    with np.errstate(invalid="ignore"):
        return ((px[:, 0] >= margin) & (px[:, 0] <= camera.width - margin)
                & (px[:, 1] >= margin) & (px[:, 1] <= camera.height - margin))


def ground_points(camera: Camera, pose: Pose, z: float, step: int = 16) -> NDArray[np.float64]:
    """Where a grid of the photo's pixels meets the plane Z = z (straight rays)."""
    xs = np.linspace(0, camera.width, max(2, camera.width // step))
    ys = np.linspace(0, camera.height, max(2, camera.height // step))
    gx, gy = np.meshgrid(xs, ys)
    d = backproject(camera, pose, np.column_stack([gx.ravel(), gy.ravel()]))
    t = (z - pose.centre[2]) / d[:, 2]
    return pose.centre + t[:, None] * d
