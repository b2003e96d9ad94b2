"""What the add-on draws, computed in the core: grid meshes, cross sections, colours."""
from __future__ import annotations

import numpy as np
import pytest

from bathywarp.core.errors import SettingsError
from bathywarp.core.meshgrid import auto_stride, raster_mesh
from bathywarp.core.profile import densify, plot_profile, sample_profile, write_profile_csv
from bathywarp.core.raster import Raster
from bathywarp.core.viz import colour_map, surface_colours


def test_grid_mesh_drops_nodata_and_faces_up():
    data = np.arange(12, dtype=float).reshape(3, 4)
    data[1, 1] = np.nan
    r = Raster(data, 10.0, 20.0, 0.5, 0.5)
    m = raster_mesh(r)
    assert len(m.vertices) == 11 and len(m.quads) == 2          # only the two quads not touching the hole
    assert np.allclose(m.vertices[0], [10.25, 19.75, 0.0])
    v = m.vertices[m.quads[:, :3]]
    normal = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 1])
    assert np.all(normal[:, 2] > 0)
    big = Raster(np.zeros((3000, 3000)), 0, 0, 1, 1)
    assert auto_stride(big, 2_000_000) == 3 and auto_stride(r) == 1


def test_profile_sampling_plot_and_csv(tmp_path):
    d, xy = densify([(0, 0), (3, 4), (3, 10)], 1.0)
    assert d[-1] == pytest.approx(11.0) and 5.0 in d and np.allclose(xy[d == 5.0], [[3, 4]])
    xs = np.arange(40) * 0.5 + 0.25
    ys = 20 - (np.arange(40) * 0.5 + 0.25)
    gx, gy = np.meshgrid(xs, ys)
    plane = Raster(0.3 * gx - 0.2 * gy + 1.0, 0.0, 20.0, 0.5, 0.5)
    p = sample_profile({"plane": plane}, [(1, 1), (15, 12)], 0.25, water_level=0.5)
    assert np.allclose(p.heights["plane"], 0.3 * p.xy[:, 0] - 0.2 * p.xy[:, 1] + 1.0, atol=1e-9)
    write_profile_csv(p, tmp_path / "p.csv")
    rows = (tmp_path / "p.csv").read_text().splitlines()
    assert rows[0] == "distance,x,y,plane,water_level" and len(rows) == len(p.distance) + 1
    plot_profile(p, str(tmp_path / "p.png"))
    assert (tmp_path / "p.png").stat().st_size > 5000
    with pytest.raises(SettingsError):
        densify([(0, 0)], 1.0)


def test_colours():
    rgba = colour_map([0.0, 1.0, np.nan], 0.0, 1.0)
    assert np.allclose(rgba[0, :3], [0.267, 0.005, 0.329]) and np.allclose(rgba[1, :3], [0.993, 0.906, 0.144])
    assert np.allclose(rgba[2, :3], 0.5)
    z = np.array([-2.0, -1.0, 1.0, 2.0])
    dep = surface_colours(z, "depth", 0.0)
    assert np.allclose(dep[2:, :3], 0.8)                                   # land is grey in depth mode
    ch = surface_colours(z, "change", 0.0, other=z)                         # no change: the middle of the map
    assert np.allclose(ch[:, :3], 0.969)
