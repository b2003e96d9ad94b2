"""Photo files: reading with clear errors, size checks (camera, pixel cap) before decoding, grey conversion."""
from __future__ import annotations

import os
import struct
from typing import Callable

import cv2
import numpy as np
from numpy.typing import NDArray

from .camera import Camera
from .errors import InputError
from .limits import DEFAULT_MAX_PIXELS, check_pixels

PHOTO_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")


_Read = Callable[[int, int], bytes]
"""``read(offset, n)``: up to ``n`` bytes of a file from ``offset`` (fewer at its end)."""

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGIC = {b"II*\x00": ("<", False), b"MM\x00*": (">", False), b"II+\x00": ("<", True), b"MM\x00+": (">", True)}
_TIFF_WIDTH, _TIFF_LENGTH = 256, 257
_TIFF_INTS = {3: "H", 4: "I", 16: "Q"}     # SHORT, LONG, LONG8
_MAX_TIFF_ENTRIES = 4096                  # tags are sorted: the size comes among the first few


def read_photo(path: str, camera: Camera | None = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> NDArray:
    """The photo as stored (8- or 16-bit, grey or BGR[A]); checked against ``camera``'s size and ``max_pixels``."""
    if not os.path.isfile(path):
        raise InputError(path, "photo does not exist")
    return decode_photo(np.fromfile(path, dtype=np.uint8), path, camera, max_pixels)


def decode_photo(data: bytes | NDArray[np.uint8], path: str, camera: Camera | None = None,
                 max_pixels: int = DEFAULT_MAX_PIXELS) -> NDArray:
    """Decode a photo's file contents (``path`` names it in errors); checked against ``camera`` and ``max_pixels``.

    The size in the header (PNG, JPEG, TIFF, BMP) is checked before decoding, so an
    image bomb is refused without its pixels ever being allocated; other formats are
    checked once decoded.
    """
    buf = np.frombuffer(data, dtype=np.uint8) if isinstance(data, bytes) else data
    size = header_size(buf)
    if size is not None:
        _check_size(path, size, camera, max_pixels)
    image = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
    if image is None:
        raise InputError(path, "photo cannot be decoded (not an image, or truncated)")
    h, w = image.shape[:2]
    _check_size(path, (w, h), camera, max_pixels)
    return image


def _check_size(path: str, size: tuple[int, int], camera: Camera | None, max_pixels: int) -> None:
    """Raise when a ``size`` = (width, height) photo does not fit its camera or exceeds ``max_pixels``."""
    w, h = size
    if camera is not None and (w, h) != (camera.width, camera.height):
        raise InputError(path, f"photo is {w}x{h} but its camera is {camera.width}x{camera.height}: "
                         "wrong photos folder, or photos resized after calibration")
    check_pixels(path, w, h, max_pixels, "photo")


def header_size(data: bytes | NDArray[np.uint8]) -> tuple[int, int] | None:
    """(width, height) from the header of a PNG, JPEG, TIFF (BigTIFF too) or BMP held in memory; None otherwise."""
    view = memoryview(data if isinstance(data, bytes) else np.ascontiguousarray(data, dtype=np.uint8)).cast("B")
    found = _parse_header(lambda offset, n: bytes(view[offset:offset + n]))
    return None if found is None else found[1:]


def image_size(path: str) -> tuple[int, int] | None:
    """(width, height) from the header of a PNG, JPEG, TIFF (BigTIFF too) or BMP file; None otherwise."""
    found = _file_header(path)
    return None if found is None else found[1:]


def photo_size(path: str) -> tuple[int, int] | None:
    """(width, height) from a PNG or JPEG header without decoding; None for other formats (see :func:`image_size`)."""
    found = _file_header(path)
    return found[1:] if found is not None and found[0] in ("png", "jpeg") else None


def _file_header(path: str) -> tuple[str, int, int] | None:
    def read(offset: int, n: int) -> bytes:
        fh.seek(offset)
        return fh.read(n)

    try:
        with open(path, "rb") as fh:
            return _parse_header(read)
    except OSError:
        return None


def _parse_header(read: _Read) -> tuple[str, int, int] | None:
    """(format, width, height) from the first bytes of an image; None when unknown, damaged or size 0."""
    try:
        head = read(0, 32)
        if head[:8] == _PNG_SIGNATURE and head[12:16] == b"IHDR":
            found = ("png", *struct.unpack(">II", head[16:24]))
        elif head[:2] == b"\xff\xd8":
            found = _jpeg_size(read)
        elif head[:4] in _TIFF_MAGIC:
            found = _tiff_size(read, head)
        elif head[:2] == b"BM":
            found = _bmp_size(head)
        else:
            return None
    except (struct.error, ValueError):
        return None
    return found if found is not None and found[1] > 0 and found[2] > 0 else None


def _jpeg_size(read: _Read) -> tuple[str, int, int] | None:
    """Size from the first start-of-frame marker, walking the segments from the SOI."""
    pos = 2
    while True:
        marker = read(pos, 2)
        if len(marker) < 2 or marker[0] != 0xFF:
            return None
        if marker[1] == 0xFF:                 # fill byte
            pos += 1
            continue
        pos += 2
        if marker[1] in (0xD8, 0x01) or 0xD0 <= marker[1] <= 0xD7:
            continue
        segment = read(pos, 7)
        length = struct.unpack(">H", segment[:2])[0]
        if 0xC0 <= marker[1] <= 0xCF and marker[1] not in (0xC4, 0xC8, 0xCC):
            h, w = struct.unpack(">HH", segment[3:7])
            return "jpeg", w, h
        if length < 2:
            return None
        pos += length


def _tiff_size(read: _Read, head: bytes) -> tuple[str, int, int] | None:
    """ImageWidth and ImageLength of the first IFD (classic TIFF or BigTIFF, either byte order)."""
    order, big = _TIFF_MAGIC[head[:4]]
    count_fmt, entry_size, value_size = ("Q", 20, 8) if big else ("H", 12, 4)
    ifd = struct.unpack(order + ("Q" if big else "I"), head[8:16] if big else head[4:8])[0]
    count_size = struct.calcsize(count_fmt)
    count = struct.unpack(order + count_fmt, read(ifd, count_size))[0]
    table = read(ifd + count_size, min(count, _MAX_TIFF_ENTRIES) * entry_size)
    size: dict[int, int] = {}
    for k in range(len(table) // entry_size):
        entry = table[k * entry_size:(k + 1) * entry_size]
        tag, kind = struct.unpack(order + "HH", entry[:4])
        if tag in (_TIFF_WIDTH, _TIFF_LENGTH) and kind in _TIFF_INTS:
            fmt = _TIFF_INTS[kind]
            value = entry[entry_size - value_size:][:struct.calcsize(fmt)]
            size[tag] = struct.unpack(order + fmt, value)[0]
        if len(size) == 2:
            return "tiff", size[_TIFF_WIDTH], size[_TIFF_LENGTH]
    return None


def _bmp_size(head: bytes) -> tuple[str, int, int]:
    """Size from the DIB header (BITMAPCOREHEADER or any later one; a negative height is top-down)."""
    if struct.unpack("<I", head[14:18])[0] == 12:
        w, h = struct.unpack("<HH", head[18:22])
    else:
        w, h = struct.unpack("<ii", head[18:26])
    return "bmp", w, abs(h)


def check_photo_size(path: str, camera: Camera, max_pixels: int = DEFAULT_MAX_PIXELS) -> None:
    """Raise like :func:`read_photo` when the photo's size differs from its camera's (header only when possible)."""
    if not os.path.isfile(path):
        raise InputError(path, "photo does not exist")
    size = image_size(path)
    if size is None:
        read_photo(path, camera, max_pixels)
        return
    _check_size(path, size, camera, max_pixels)


def to_gray8(image: NDArray) -> NDArray[np.uint8]:
    """8-bit grey for matching (16-bit scaled, alpha dropped)."""
    if image.ndim == 3:
        image = cv2.cvtColor(image[..., :3], cv2.COLOR_BGR2GRAY)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    elif image.dtype != np.uint8:
        image = cv2.normalize(image.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def read_gray(path: str, camera: Camera | None = None, max_pixels: int = DEFAULT_MAX_PIXELS) -> NDArray[np.uint8]:
    """:func:`read_photo` as 8-bit grey."""
    return to_gray8(read_photo(path, camera, max_pixels))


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
