"""A LAS reference cloud in another CRS than the DSM is reprojected (pyproj) before the comparison."""
from __future__ import annotations

import numpy as np
import pytest

laspy = pytest.importorskip("laspy")
pyproj = pytest.importorskip("pyproj")

from bathywarp.core.evaluation_report import evaluate_all  # noqa: E402
from bathywarp.core.io_geotiff import epsg_of, write_geotiff  # noqa: E402
from bathywarp.core.raster import Raster  # noqa: E402
from bathywarp.core.references import iter_cloud, las_crs  # noqa: E402


def _las(path, xyz, epsg):
    header = laspy.LasHeader(point_format=3, version="1.4")
    header.offsets = xyz.min(axis=0)
    header.scales = np.array([0.001, 0.001, 0.001])
    header.add_crs(pyproj.CRS.from_epsg(epsg))
    las = laspy.LasData(header)
    las.x, las.y, las.z = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    las.write(str(path))


def test_las_in_another_crs_is_reprojected_onto_the_dsm(tmp_path):
    x0, y0, n = 700_000.0, 4_800_000.0, 200                  # UTM 33N near the 34N edge
    gx, gy = np.meshgrid(x0 + np.arange(n) + 0.5, y0 - np.arange(n) - 0.5)
    plane = lambda x, y: -3.0 + 0.01 * (x - x0) + 0.02 * (y0 - y)  # noqa: E731
    write_geotiff(Raster(plane(gx, gy), x0, y0, 1.0, 1.0, crs="EPSG:32633"), str(tmp_path / "dsm.tif"))
    rng = np.random.default_rng(2)
    pts = np.column_stack([x0 + rng.uniform(10, 190, 500), y0 - rng.uniform(10, 190, 500)])
    e, nn = pyproj.Transformer.from_crs(32633, 32634, always_xy=True).transform(pts[:, 0], pts[:, 1])
    _las(tmp_path / "ref.las", np.column_stack([e, nn, plane(*pts.T)]), 32634)
    assert las_crs(str(tmp_path / "ref.las")) == "EPSG:32634"
    back = np.concatenate(list(iter_cloud(str(tmp_path / "ref.las"), crs="EPSG:32633")))
    assert np.allclose(back[:, :2], pts, atol=2e-3)                     # mm: the LAS scale
    res = evaluate_all([str(tmp_path / "dsm.tif")], None, None, None, str(tmp_path / "ref.las"), 0.0, None)
    cloud = next(iter(res["dsms"].values()))["cloud"]
    assert cloud["points"] == 500 and cloud["over_dsm"] == 500
    worst = max(cloud[k]["rmse"] for k in ("seabed", "land") if cloud[k].get("n"))
    assert worst < 3e-3
    as_is = list(iter_cloud(str(tmp_path / "ref.las")))                 # no frame asked: the file's numbers
    assert np.allclose(as_is[0][:, 0], e, atol=2e-3)


def test_compound_codes_tag_geotiffs_with_their_horizontal_part():
    assert epsg_of("EPSG:32633+3855") == 32633 and epsg_of("EPSG:32633") == 32633 and epsg_of("WKT") is None


def test_ascii_grid_reads_and_writes_its_prj(tmp_path):
    from bathywarp.core.io_asciigrid import read_ascii_grid, write_ascii_grid

    r = Raster(np.arange(12.0).reshape(3, 4), 500_000.0, 4_000_000.0, 2.0, 2.0, crs="EPSG:32633")
    write_ascii_grid(r, str(tmp_path / "g.asc"))
    assert "UTM_Zone_33N" in (tmp_path / "g.prj").read_text()          # ESRI WKT beside the grid
    assert read_ascii_grid(str(tmp_path / "g.asc")).crs == "EPSG:32633"
    (tmp_path / "g.prj").unlink()
    assert read_ascii_grid(str(tmp_path / "g.asc")).crs is None
    (tmp_path / "g.prj").write_text("not a crs")
    from bathywarp.core.errors import InputError

    with pytest.raises(InputError, match="g.prj"):
        read_ascii_grid(str(tmp_path / "g.asc"))


def test_compound_crs_writes_the_vertical_datum_geokey(tmp_path):
    """A DSM in EPSG:32633+3855 is tagged with both parts (ProjectedCSType 32633, VerticalCSType 3855, as GDAL
    writes them); read back, the CRS is the horizontal part and a note names the vertical datum."""
    import tifffile

    from bathywarp.core.io_geotiff import read_geotiff, write_geotiff

    write_geotiff(Raster(np.arange(12.0).reshape(3, 4), 500_000.0, 4_000_000.0, 2.0, 2.0, crs="EPSG:32633+3855"),
                  str(tmp_path / "d.tif"))
    with tifffile.TiffFile(str(tmp_path / "d.tif")) as tif:
        v = tif.pages[0].tags[34735].value
    keys = {v[i]: v[i + 3] for i in range(4, len(v), 4)}
    assert keys[3072] == 32633 and keys[4096] == 3855 and v[3] == len(keys)
    back = read_geotiff(str(tmp_path / "d.tif"))
    assert back.crs == "EPSG:32633" and any("EPSG:3855" in n for n in back.notes)
    write_geotiff(Raster(np.zeros((2, 2)), 0.0, 2.0, 1.0, 1.0, crs="EPSG:32633"), str(tmp_path / "h.tif"))
    assert not read_geotiff(str(tmp_path / "h.tif")).notes
