"""Photo files: reading with clear errors, size checks against the camera, grey conversion."""
from __future__ import annotations

import os

import cv2
import numpy as np
from numpy.typing import NDArray

from .camera import Camera
from .errors import InputError

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


def read_photo(path: str, camera: Camera | None = None) -> NDArray:
    """The photo as stored (8- or 16-bit, grey or BGR[A]); checked against ``camera``'s size."""
    if not os.path.isfile(path):
        raise InputError(path, "photo does not exist")
    return decode_photo(np.fromfile(path, dtype=np.uint8), path, camera)


def decode_photo(data: bytes | NDArray[np.uint8], path: str, camera: Camera | None = None) -> NDArray:
    """Decode a photo's file contents (``path`` names it in errors); checked against ``camera``."""
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if image is None:
        raise InputError(path, "photo cannot be decoded (not an image, or truncated)")
    if camera is not None:
        h, w = image.shape[:2]
        if (w, h) != (camera.width, camera.height):
            raise InputError(path, f"photo is {w}x{h} but its camera is {camera.width}x{camera.height}: "
                             "wrong photos folder, or photos resized after calibration")
    return image


def photo_size(path: str) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None for other formats."""
    import struct

    try:
        with open(path, "rb") as fh:
            head = fh.read(26)
            if head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR":
                return struct.unpack(">II", head[16:24])
            if head[:2] != b"\xff\xd8":
                return None
            fh.seek(2)
            while True:
                marker = fh.read(2)
                if len(marker) < 2 or marker[0] != 0xFF:
                    return None
                if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
                    continue
                length = struct.unpack(">H", fh.read(2))[0]
                if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
                    h, w = struct.unpack(">HH", fh.read(5)[1:5])
                    return w, h
                fh.seek(length - 2, 1)
    except (OSError, struct.error):
        return None


def check_photo_size(path: str, camera: Camera) -> None:
    """Raise like :func:`read_photo` when the photo's size differs from its camera's (header only when possible)."""
    if not os.path.isfile(path):
        raise InputError(path, "photo does not exist")
    size = photo_size(path)
    if size is None:
        read_photo(path, camera)
        return
    w, h = size
    if (w, h) != (camera.width, camera.height):
        raise InputError(path, f"photo is {w}x{h} but its camera is {camera.width}x{camera.height}: "
                         "wrong photos folder, or photos resized after calibration")


def to_gray8(image: NDArray) -> NDArray[np.uint8]:
    """8-bit grey for matching (16-bit scaled, alpha dropped)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def read_gray(path: str, camera: Camera | None = None) -> NDArray[np.uint8]:
    return to_gray8(read_photo(path, camera))


def undistorted(camera: Camera, image: NDArray) -> tuple[Camera, NDArray]:
    """The photo resampled to the distortion-free pinhole with the same focal and principal point.

    For viewers that only know pinhole cameras (Blender's camera background images).
    """
    from .camera import to_opencv_pixels

    fx, fy = camera.focal
    cx, cy = camera.principal_point
    pinhole = Camera("PINHOLE", camera.width, camera.height, np.array([fx, fy, cx, cy]))
    if not camera.has_distortion:
        return pinhole, image
    u, v = np.meshgrid(np.arange(camera.width) + 0.5, np.arange(camera.height) + 0.5)
    xy = np.column_stack([(u.ravel() - cx) / fx, (v.ravel() - cy) / fy, np.ones(u.size)])
    src = to_opencv_pixels(camera.img_from_cam(xy)).astype(np.float32).reshape(camera.height, camera.width, 2)
    return pinhole, cv2.remap(image, src, None, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
