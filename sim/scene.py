"""The simulated survey (bpy-free): terrain of analytic shape, a lawnmower flight, check points.

This is the *description* of a ground-truth block; ``sim/cycles.py`` renders it
with Cycles through real refraction. Everything is seeded: the same settings give
the same block.

Terrain: a beach sloping from land above the water to several metres deep,
smoothstep-shaped across x (shore parallel to y), with Gaussian mounds and
hollows and a gentle ripple, all in the block's local frame (water at ``water_level``).
Flight: strips along y (the photos' short side along track, as in Skarlatos & Agrafiotis (2018), Fig. 4),
alternating direction, nadir cameras with small random attitude noise; optionally one cross strip
along +x through the block's centre (``FlightPlan.cross_strip``). ``make_terrain``'s ``shore_x`` moves
the shore line so that strips can lie wholly over water.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..core.block import Block, BlockImage, footprint_extent
from ..core.camera import Camera, Pose, in_image, project
from ..core.errors import SettingsError
from ..core.raster import Raster
from ..core.refraction import check_ior


@dataclass(frozen=True)
class FlightPlan:
    """Lawnmower flight: heights are above the water; lens and sensor in mm."""

    height: float = 60.0
    overlap: float = 0.8
    sidelap: float = 0.6
    strips: int = 3
    photos_per_strip: int = 6
    focal_mm: float = 8.8
    sensor_mm: float = 13.2
    width: int = 1000
    height_px: int = 750
    water_level: float = 0.0
    attitude_sigma_deg: float = 1.0
    seed: int = 1
    distortion: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)  # k1, k2, p1, p2 (OpenCV)
    cross_strip: bool = False   # one more strip flown along +x, across the others, through the centre

    def __post_init__(self) -> None:
        for name in ("overlap", "sidelap"):
            v = getattr(self, name)
            if v > 1.0:
                object.__setattr__(self, name, v / 100.0)
        if not (0.0 < self.overlap < 1.0 and 0.0 <= self.sidelap < 1.0):
            raise SettingsError(f"overlap {self.overlap} and sidelap {self.sidelap} must be fractions below 1")
        if self.height <= 0 or self.focal_mm <= 0 or self.sensor_mm <= 0:
            raise SettingsError("flying height, focal length and sensor width must be positive")
        if self.strips < 1 or self.photos_per_strip < 2:
            raise SettingsError("need at least one strip of two photos")
        if self.width < 16 or self.height_px < 16:
            raise SettingsError(f"image format {self.width}x{self.height_px} is too small")

    @property
    def focal_px(self) -> float:
        return self.focal_mm / self.sensor_mm * self.width

    @property
    def gsd(self) -> float:
        """Ground sample distance at the water surface (m/px)."""
        return self.height / self.focal_px

    def camera(self) -> Camera:
        f = self.focal_px
        k1, k2, p1, p2 = self.distortion
        params = [f, f, self.width / 2.0, self.height_px / 2.0]
        if any(self.distortion):
            return Camera("OPENCV", self.width, self.height_px, np.array(params + [k1, k2, p1, p2]))
        return Camera("PINHOLE", self.width, self.height_px, np.array(params))

    def base(self) -> float:
        """Distance between exposures along a strip (m)."""
        return (1.0 - self.overlap) * self.height_px * self.gsd

    def spacing(self) -> float:
        """Distance between strips (m)."""
        return (1.0 - self.sidelap) * self.width * self.gsd

    def cross_photos(self) -> int:
        """Photos on the cross strip (0 without one): exposures ``base()`` apart spanning all strips."""
        if not self.cross_strip:
            return 0
        return max(2, int(np.ceil((self.strips - 1) * self.spacing() / self.base() - 1e-9)) + 1)


#: FlightPlan fields added after blocks were rendered, with the values those blocks were made with.
PLAN_FIELDS_SINCE: dict[str, object] = {"cross_strip": False}


def _rotation(heading_deg: float, roll: float, pitch: float, yaw: float) -> NDArray[np.float64]:
    """World-from-camera rotation of a nadir camera flying along ``heading`` (deg from +y towards +x)."""
    h = np.radians(heading_deg)
    d = np.array([np.sin(h), np.cos(h), 0.0])          # flight direction
    y_cam = -d                                           # image up = forward
    z_cam = np.array([0.0, 0.0, -1.0])
    x_cam = np.cross(y_cam, z_cam)
    r = np.column_stack([x_cam, y_cam, z_cam])
    # Small attitude noise as rotations about the camera axes.
    rx, ry, rz = (np.radians(a) for a in (roll, pitch, yaw))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    noise = (np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
             @ np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]))
    return r @ noise


def flight_block(plan: FlightPlan) -> Block:
    """The block's cameras and poses, centred on (0, 0); names IMG_0001.png, ... in flight order.

    The cross strip (``plan.cross_strip``) comes last: ``plan.cross_photos()`` photos along +x at y = 0,
    centred on x = 0, heading 90 degrees.
    """
    rng = np.random.default_rng(plan.seed)
    base, spacing = plan.base(), plan.spacing()
    z = plan.water_level + plan.height
    images = []
    k = 0
    for s in range(plan.strips):
        x = (s - (plan.strips - 1) / 2.0) * spacing
        order = range(plan.photos_per_strip) if s % 2 == 0 else range(plan.photos_per_strip - 1, -1, -1)
        heading = 0.0 if s % 2 == 0 else 180.0
        for p in order:
            k += 1
            y = (p - (plan.photos_per_strip - 1) / 2.0) * base
            noise = rng.normal(0.0, plan.attitude_sigma_deg, 3) if plan.attitude_sigma_deg > 0 else np.zeros(3)
            jitter = rng.normal(0.0, 0.02 * base, 3) if plan.attitude_sigma_deg > 0 else np.zeros(3)
            pose = Pose(_rotation(heading, *noise), np.array([x, y, z]) + jitter * np.array([1, 1, 0.5]))
            images.append(BlockImage(f"IMG_{k:04d}.png", 1, pose))
    n_cross = plan.cross_photos()
    for p in range(n_cross):
        k += 1
        x = (p - (n_cross - 1) / 2.0) * base
        noise = rng.normal(0.0, plan.attitude_sigma_deg, 3) if plan.attitude_sigma_deg > 0 else np.zeros(3)
        jitter = rng.normal(0.0, 0.02 * base, 3) if plan.attitude_sigma_deg > 0 else np.zeros(3)
        pose = Pose(_rotation(90.0, *noise), np.array([x, 0.0, z]) + jitter * np.array([1, 1, 0.5]))
        images.append(BlockImage(f"IMG_{k:04d}.png", 1, pose))
    return Block({1: plan.camera()}, images, source="simulated")


@dataclass(frozen=True)
class Terrain:
    """Analytic beach: z(x, y) in the block frame. Shore line near x = ``shore_x``."""

    water_level: float
    land_height: float          # highest land above the water (m)
    max_depth: float            # deepest seabed below the water (m)
    x_land: float               # x where the slope starts (land side)
    x_deep: float               # x where it reaches max_depth
    bumps: tuple[tuple[float, float, float, float], ...] = field(default_factory=tuple)  # (x, y, amp, sigma)
    ripple: tuple[float, float, float] = (0.1, 12.0, 0.3)   # amplitude m, wavelength m, direction rad

    def height(self, x: ArrayLike, y: ArrayLike) -> NDArray[np.float64]:
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        s = np.clip((x - self.x_land) / (self.x_deep - self.x_land), 0.0, 1.0)
        smooth = s * s * (3.0 - 2.0 * s)
        z = self.water_level + self.land_height - (self.land_height + self.max_depth) * smooth
        for bx, by, amp, sig in self.bumps:
            z = z + amp * np.exp(-((x - bx) ** 2 + (y - by) ** 2) / (2.0 * sig * sig))
        a, wl, th = self.ripple
        if a:
            z = z + a * np.sin(2.0 * np.pi * (x * np.cos(th) + y * np.sin(th)) / wl)
        return z

    def raster(self, extent: tuple[float, float, float, float], cell: float) -> Raster:
        """The terrain sampled at cell centres over (xmin, xmax, ymin, ymax), snapped to ``cell``."""
        xmin, xmax, ymin, ymax = extent
        xmin, ymax = np.floor(xmin / cell) * cell, np.ceil(ymax / cell) * cell
        cols = int(np.ceil((xmax - xmin) / cell))
        rows = int(np.ceil((ymax - ymin) / cell))
        r = Raster.empty(xmin, ymax, cols, rows, cell)
        gx, gy = np.meshgrid(r.x_centres(), r.y_centres())
        return r.with_data(self.height(gx, gy))


def make_terrain(plan: FlightPlan, block: Block, land_height: float = 3.0, max_depth: float = 6.0,
                 shore_x: float | None = None) -> Terrain:
    """A beach across the surveyed area: land on the -x side, deepening towards +x, with bumps.

    The slope runs from 15 % to 90 % of the footprints' x extent. With ``shore_x`` the same slope is
    moved along x so that its smooth profile (bumps and ripple aside) meets the water at x = ``shore_x``
    (block frame): land for x < shore_x, water beyond. A shore_x far to -x puts whole strips over water.
    """
    if max_depth <= 0 or land_height <= 0:
        raise SettingsError("land height and maximum depth must be positive")
    if shore_x is not None and not np.isfinite(shore_x):
        raise SettingsError(f"shore x {shore_x} must be a finite number")
    rng = np.random.default_rng(plan.seed + 1000)
    xmin, xmax, ymin, ymax = footprint_extent(block, plan.water_level - max_depth / 2, margin=0.0)
    wx, wy = xmax - xmin, ymax - ymin
    x_land, x_deep = xmin + 0.15 * wx, xmax - 0.1 * wx
    if shore_x is not None:
        # smoothstep(s0) = land / (land + depth): the shore's fraction of the way down the slope
        s0 = 0.5 - np.sin(np.arcsin(1.0 - 2.0 * land_height / (land_height + max_depth)) / 3.0)
        x_land, x_deep = shore_x - s0 * (x_deep - x_land), shore_x + (1.0 - s0) * (x_deep - x_land)
    bumps = []
    for _ in range(12):
        bx, by = rng.uniform(xmin, xmax), rng.uniform(ymin, ymax)
        sig = rng.uniform(0.03, 0.08) * min(wx, wy)
        amp = rng.uniform(0.3, 1.0) * (max_depth / 6.0) * rng.choice([-1.0, 1.0])
        bumps.append((float(bx), float(by), float(amp), float(sig)))
    ripple = (0.05 * max_depth / 6.0, 0.12 * min(wx, wy), float(rng.uniform(0, np.pi)))
    return Terrain(plan.water_level, land_height, max_depth, float(x_land), float(x_deep), tuple(bumps), ripple)


def check_points(terrain: Terrain, block: Block, count: int, seed: int, min_views: int = 3,
                 margin: float = 0.05) -> list[tuple[str, float, float, float]]:
    """Random points on the terrain seen (straight rays, inside a border margin) by ``min_views`` photos.

    Named ``sea_NNN`` below the water and ``land_NNN`` above; about half of each when both exist.
    """
    rng = np.random.default_rng(seed + 2000)
    ext = footprint_extent(block, terrain.water_level, margin=0.0)
    cand = rng.uniform([ext[0], ext[2]], [ext[1], ext[3]], size=(count * 40, 2))
    z = terrain.height(cand[:, 0], cand[:, 1])
    pts = np.column_stack([cand, z])
    views = np.zeros(len(pts), dtype=int)
    for im in block.images:
        cam = block.camera_of(im)
        px = project(cam, im.pose, pts)
        views += in_image(cam, px, margin=margin * min(cam.width, cam.height))
    pts = pts[views >= min_views]
    wet = pts[pts[:, 2] < terrain.water_level]
    dry = pts[pts[:, 2] >= terrain.water_level]
    n_dry = min(len(dry), count // 3)
    n_wet = min(len(wet), count - n_dry)
    out = [(f"sea_{i + 1:03d}", *map(float, p)) for i, p in enumerate(wet[:n_wet])]
    out += [(f"land_{i + 1:03d}", *map(float, p)) for i, p in enumerate(dry[:n_dry])]
    return out


@dataclass(frozen=True)
class Waves:
    """A wavy water surface: three sinusoids in different directions around a dominant wavelength.

    Height above the mean level ``sum_k a_k sin(2 pi (x cos th_k + y sin th_k) / L_k + phi_k)`` with
    amplitudes 0.5, 0.3, 0.2 of ``amplitude`` (so never more than ``amplitude`` off the mean level),
    wavelengths 1, 0.71 and 1.37 of ``wavelength``, directions ``th_0`` (seeded), ``th_0 + 0.6`` and
    ``th_0 - 1.1`` rad. Every photo has its own phases (seeded): photos taken seconds apart see
    another sea. ``sun_elevation`` / ``sun_azimuth`` (degrees; azimuth from +y towards +x, the
    direction the sun stands in) place a sun lamp that the water reflects: glints. ``sun_elevation``
    0 renders no sun. An amplitude of 0 is the calm plane of the old renders (no sun, same scene).
    """

    amplitude: float = 0.0
    wavelength: float = 5.0
    seed: int = 1
    sun_elevation: float = 70.0
    sun_azimuth: float = 135.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.amplitude) and self.amplitude >= 0):
            raise SettingsError(f"wave amplitude {self.amplitude} must be a number of metres, 0 or more")
        if not (np.isfinite(self.wavelength) and self.wavelength > 0):
            raise SettingsError(f"wave length {self.wavelength} must be a positive number of metres")
        if self.amplitude > 0 and 2.0 * np.pi * self.amplitude > 0.5 * self.wavelength:
            raise SettingsError(f"waves of amplitude {self.amplitude} m and length {self.wavelength} m would break "
                                "(steepness above 0.5): give a longer wavelength")
        if not (0.0 <= self.sun_elevation <= 90.0 and np.isfinite(self.sun_azimuth)):
            raise SettingsError(f"sun elevation {self.sun_elevation} must be 0 to 90 degrees (0: no sun)")

    @property
    def active(self) -> bool:
        return self.amplitude > 0

    def components(self) -> list[tuple[float, float, float]]:
        """(amplitude m, wavelength m, direction rad) of each sinusoid."""
        th0 = float(np.random.default_rng(self.seed + 4000).uniform(0.0, np.pi))
        return [(0.5 * self.amplitude, self.wavelength, th0),
                (0.3 * self.amplitude, 0.71 * self.wavelength, th0 + 0.6),
                (0.2 * self.amplitude, 1.37 * self.wavelength, th0 - 1.1)]

    def phases(self, photos: int) -> NDArray[np.float64]:
        """(photos, 3) phases in radians, one set per photo in flight order (seeded)."""
        return np.random.default_rng(self.seed + 4001).uniform(0.0, 2.0 * np.pi, (photos, 3))

    def height(self, x: ArrayLike, y: ArrayLike, phases: ArrayLike) -> NDArray[np.float64]:
        """Displacement of the water (m, about the mean level) at (x, y) for one photo's ``phases``."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        z = np.zeros(np.broadcast(x, y).shape)
        for (a, wl, th), ph in zip(self.components(), np.asarray(phases, dtype=np.float64)):
            z = z + a * np.sin(2.0 * np.pi * (x * np.cos(th) + y * np.sin(th)) / wl + ph)
        return z

    def sun_direction(self) -> NDArray[np.float64] | None:
        """Unit vector from the ground towards the sun, or None without a sun."""
        if self.sun_elevation <= 0:
            return None
        e, a = np.radians(self.sun_elevation), np.radians(self.sun_azimuth)
        return np.array([np.cos(e) * np.sin(a), np.cos(e) * np.cos(a), np.sin(e)])

    def describe(self, names: list[str]) -> dict:
        ph = self.phases(len(names))
        return {**asdict(self), "components": [list(c) for c in self.components()],
                "phases": {n: [float(v) for v in p] for n, p in zip(names, ph)}}


@dataclass(frozen=True)
class Survey:
    """Everything the renderer needs and everything the benchmarks compare with."""

    plan: FlightPlan
    terrain: Terrain
    block: Block
    ior: float
    extent: tuple[float, float, float, float]   # terrain mesh / truth raster extent
    waves: Waves = Waves()                      # amplitude 0: the calm water plane

    def describe(self) -> dict:
        out = {"plan": asdict(self.plan), "terrain": asdict(self.terrain), "ior": self.ior,
               "extent": list(self.extent), "gsd": self.plan.gsd, "water_level": self.plan.water_level}
        if self.waves.active:      # calm water: survey.json exactly as before waves existed
            out["waves"] = self.waves.describe([im.name for im in self.block.images])
        return out


def make_survey(plan: FlightPlan, ior: float, land_height: float = 3.0, max_depth: float = 6.0,
                shore_x: float | None = None, waves: Waves | None = None) -> Survey:
    n = check_ior(ior)
    block = flight_block(plan)
    terrain = make_terrain(plan, block, land_height, max_depth, shore_x)
    extent = footprint_extent(block, plan.water_level - max_depth - land_height, margin=0.15)
    return Survey(plan, terrain, block, n, extent, waves if waves is not None else Waves(seed=plan.seed))
