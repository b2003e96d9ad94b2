#!/usr/bin/env python3
"""Photo warp speed: one JPEG (20 MP by default, --format for others) against a floor measured in the same run.

The photo is 5472 x 3648 (a DJI Phantom 4 Pro frame: 8.8 mm lens, 13.2 mm sensor, mild
OPENCV distortion), textured noise at several scales, JPEG quality 92, taken from 100 m
over water 0 m above a seabed sloping from 2 m to 12 m deep, so every pixel moves.
The floor is what any warp must do: decode the JPEG, cv2.remap it bicubically with
identity maps of the full frame, encode it at the same quality. The warp is
bathywarp's warp_photo (grid rays on the DSM, refraction, grid inversion, dense map,
bicubic remap, JPEG with the Exif carried over). Best of --repeat runs for each; the
ratio warp / floor is printed.

``--format WxH`` takes the same camera (field of view, distortion) and flight at another size, e.g.
1155x770 (0.9 MP): the warp should cost about the same per pixel at 1 MP as at 20 MP.
``--threads`` (default 1): the warp's ray-casting threads and OpenCV's.

Usage: python bench/warp_speed.py [--mode snell|paper] [--step PX] [--repeat R] [--format WxH] [--threads T]
"""
from __future__ import annotations

import argparse
import os
import tempfile
import time

import cv2
import numpy as np

from bathywarp.core.block import Block, BlockImage
from bathywarp.core.camera import Camera, Pose
from bathywarp.core.photowarp import WarpSettings, warp_photo
from bathywarp.core.raster import Raster
from bathywarp.core.raycast import RaycastGrid
from bathywarp.core.surface import WaterSurface
from bathywarp.core.threads import budget

W, H = 5472, 3648


def make_photo(path: str) -> None:
    rng = np.random.default_rng(5)
    img = np.zeros((H, W, 3), np.float32)
    for scale, amp in ((1, 40), (4, 50), (32, 60)):
        small = rng.normal(0, 1, (H // scale + 1, W // scale + 1, 3)).astype(np.float32)
        img += amp * cv2.resize(small, (W, H), interpolation=cv2.INTER_CUBIC)[:H, :W]
    img = np.clip(img + 128, 0, 255).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 92])
    exif = b"\xff\xe1\x00\x18Exif\x00\x00MM\x00\x2a\x00\x00\x00\x08\x00\x00\x00\x00\x00\x00\x00\x00"
    data = buf.tobytes()
    with open(path, "wb") as fh:
        fh.write(data[:2] + exif + data[2:])


def floor_once(path: str, out: str) -> float:
    t = time.perf_counter()
    img = cv2.imdecode(np.fromfile(path, np.uint8), cv2.IMREAD_UNCHANGED)
    mx, my = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    res = cv2.remap(img, mx, my, cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT)
    ok, buf = cv2.imencode(".jpg", res, [cv2.IMWRITE_JPEG_QUALITY, 92])
    with open(out, "wb") as fh:
        fh.write(buf.tobytes())
    return time.perf_counter() - t


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mode", choices=("snell", "paper"), default="snell")
    ap.add_argument("--step", type=float, default=16.0)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--format", default="5472x3648", help="photo size WxH (default the 20 MP frame)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    global W, H
    W, H = (int(v) for v in args.format.lower().split("x"))
    cv2.setNumThreads(args.threads)
    f = 8.8 / 13.2 * W
    cam = Camera("OPENCV", W, H, np.array([f, f, W / 2 + 3.2, H / 2 - 2.1, -0.02, 0.005, 1e-4, -2e-4]))
    pose = Pose(np.diag([1.0, -1.0, -1.0]), np.array([0.0, 0.0, 100.0]))
    cell = 0.05
    n = 4400     # 220 m square: covers the photo's whole footprint
    xs = (np.arange(n) + 0.5) * cell - n * cell / 2
    X, Y = np.meshgrid(xs, xs[::-1])
    dsm = Raster(-7.0 - 0.05 * X + 0.4 * np.sin(X / 5.0) * np.cos(Y / 7.0), xs[0] - cell / 2, -xs[0] + cell / 2,
                 cell, cell)
    grid = RaycastGrid(dsm)
    with tempfile.TemporaryDirectory() as tmp:
        src = os.path.join(tmp, "DJI_0001.JPG")
        make_photo(src)
        block = Block({1: cam}, [BlockImage("DJI_0001.JPG", 1, pose, src)])
        floor = min(floor_once(src, os.path.join(tmp, "floor.jpg")) for _ in range(args.repeat))
        times, stats = [], None
        for _ in range(args.repeat):
            t = time.perf_counter()
            with budget(args.threads):
                stats = warp_photo(block, block.images[0], grid, WaterSurface.horizontal(0.0), 1.34,
                                   os.path.join(tmp, "out.jpg"), WarpSettings(args.mode, args.step, 92))
            times.append(time.perf_counter() - t)
    warp = min(times)
    print(f"photo {W}x{H} JPEG, mode {args.mode}, step {args.step:g} px: "
          f"{stats['submerged']}/{stats['grid']} grid nodes moved, max shift {stats['max_shift_px']:.1f} px")
    print(f"floor (decode + identity bicubic remap + encode): {floor:.3f} s")
    print(f"warp_photo:                                       {warp:.3f} s")
    print(f"ratio warp / floor: {warp / floor:.2f}   ({warp / (W * H / 1e6):.3f} s/MP warp, "
          f"{floor / (W * H / 1e6):.3f} s/MP floor, {args.threads} thread(s))")


if __name__ == "__main__":
    main()
