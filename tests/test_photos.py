"""Photo files: sizes from the headers, camera checks, pinhole undistortion, JPEG metadata carried over."""
from __future__ import annotations

import numpy as np
import pytest

from bathywarp.core.camera import Camera
from bathywarp.core.errors import InputError
from bathywarp.core.jpeg_meta import metadata_segments, with_metadata
from bathywarp.core.photos import read_photo, undistorted


def test_jpeg_metadata_is_carried_byte_for_byte():
    exif = b"\xff\xe1\x00\x10Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08"
    icc = b"\xff\xe2\x00\x06ICC\x00"
    original = b"\xff\xd8" + exif + icc + b"\xff\xdb\x00\x04\x00\x00" + b"\xff\xda\x00\x02data\xff\xd9"
    assert metadata_segments(original) == [exif, icc]
    encoded = b"\xff\xd8\xff\xe0\x00\x04JF\xff\xdb\x00\x04\x00\x00\xff\xda\x00\x02x\xff\xd9"
    out = with_metadata(encoded, [exif, icc])
    assert out.startswith(b"\xff\xd8\xff\xe0\x00\x04JF" + exif + icc) and out.endswith(encoded[8:])
    assert metadata_segments(b"not a jpeg") == []


def test_photo_size_is_checked_and_pinhole_undistortion_is_identity(tmp_path):
    import cv2

    img = (np.random.default_rng(0).random((40, 60, 3)) * 255).astype(np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    with pytest.raises(InputError, match="60x40 but its camera is 64x48"):
        read_photo(str(tmp_path / "a.png"), Camera("PINHOLE", 64, 48, [50, 50, 32, 24]))
    pin, same = undistorted(Camera("PINHOLE", 60, 40, [50, 50, 30, 20]), img)
    assert same is img and pin.model == "PINHOLE"
    cam = Camera("OPENCV", 60, 40, [50, 50, 30, 20, -0.2, 0, 0, 0])
    yy, xx = np.mgrid[0:40, 0:60].astype(float)
    img = np.clip(128 + 60 * np.sin(xx / 5.0) + 50 * np.cos(yy / 4.0), 0, 255).astype(np.uint8)
    pin, und = undistorted(cam, img)
    assert und.shape == img.shape and np.allclose(pin.params, [50, 50, 30, 20])
    # A pixel of the undistorted image shows what the distorted photo shows at the distorted position.
    xy = np.array([[55.5, 36.5]])
    src = cam.img_from_cam(np.column_stack([(xy - [30, 20]) / 50, [[1.0]]]))[0]
    expect = cv2.getRectSubPix(img.astype(np.float32), (1, 1), tuple(float(v) for v in src - 0.5))[0, 0]
    assert abs(float(und[36, 55]) - expect) < 2.0 and abs(src[0] - 55.5) > 1.0     # it did move


def test_photo_sizes_are_read_from_headers(tmp_path):
    import cv2

    from bathywarp.core.photos import check_photo_size, photo_size

    img = np.zeros((37, 53, 3), np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    exif = b"\xff\xe1\x00\x10Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08"
    (tmp_path / "a.jpg").write_bytes(buf.tobytes()[:2] + exif + buf.tobytes()[2:])
    cv2.imwrite(str(tmp_path / "b.png"), img[..., 0].astype(np.uint16))
    cv2.imwrite(str(tmp_path / "c.tif"), img)
    assert photo_size(str(tmp_path / "a.jpg")) == (53, 37) and photo_size(str(tmp_path / "b.png")) == (53, 37)
    assert photo_size(str(tmp_path / "c.tif")) is None
    with pytest.raises(InputError, match="53x37 but its camera is 50x40"):
        check_photo_size(str(tmp_path / "c.tif"), Camera("PINHOLE", 50, 40, [40, 40, 25, 20]))
    with pytest.raises(InputError, match="a.jpg.*53x37"):
        check_photo_size(str(tmp_path / "a.jpg"), Camera("PINHOLE", 50, 40, [40, 40, 25, 20]))
    check_photo_size(str(tmp_path / "b.png"), Camera("PINHOLE", 53, 37, [40, 40, 26.5, 18.5]))
