"""The theory tool reproduces 000's numbers; every verb has a manual; errors exit 2 with one line."""
import json
import subprocess
import sys

import numpy as np
import pytest

from bathywarp.cli import build_parser
from bathywarp.core.theory import theory_map

PAPER = ["theory", "--focal-mm", "4.3", "--pixel-um", "1.55", "--format", "4000x3000", "--height", "100",
         "--overlap", "80", "--apparent-depth", "15", "--ior", "1.34"]


def test_theory_reproduces_skarlatos_2018(run_cli, tmp_path):
    code, out, _ = run_cli(*PAPER, "--json", "--png", str(tmp_path / "map.png"))
    assert code == 0
    res = json.loads(out.strip().splitlines()[-1])
    assert res["center"] == pytest.approx(-5.15, abs=0.02)   # 000 §2.1.5: 5.15 m at the centre
    assert res["min"] == pytest.approx(-8.23, abs=0.01)      # and 8.23 m at the corners
    assert res["max"] == pytest.approx(res["center"], abs=1e-9)
    png = (tmp_path / "map.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 20000


def test_theory_map_shape_and_symmetry():
    tm = theory_map(4.3, 1.55, 4000, 3000, 100, 0.8, 15, 1.34)
    d = tm.difference
    assert np.allclose(d, d[::-1, :]) and np.allclose(d, d[:, ::-1])
    assert tm.base == pytest.approx(0.2 * 3000 * 1.55e-6 * 100 / 4.3e-3)
    # Zero apparent depth: nothing to correct.
    assert np.allclose(theory_map(4.3, 1.55, 4000, 3000, 100, 0.8, 0.0, 1.34).difference, 0.0, atol=1e-9)
    # n = 1: no refraction.
    assert np.allclose(theory_map(4.3, 1.55, 4000, 3000, 100, 0.8, 15.0, 1.0).difference, 0.0, atol=1e-9)


def test_index_verb(run_cli):
    code, out, _ = run_cli("index", "--salinity", "35", "--temperature", "20", "--wavelength", "550")
    assert code == 0 and out.strip() == "1.3408"
    code, out, _ = run_cli("index", "--salinity", "0", "--temperature", "20", "--json")
    assert json.loads(out.splitlines()[-1])["ior"] == pytest.approx(1.3343, abs=5e-5)


def test_theory_with_salinity_and_errors(run_cli):
    args = [a for a in PAPER if a not in ("--ior", "1.34")]
    code, out, _ = run_cli(*args, "--salinity", "35", "--temperature", "20", "--json")
    assert code == 0 and json.loads(out.splitlines()[-1])["min"] < -8.0
    code, _, err = run_cli(*args)
    assert code == 2 and "refractive index is needed" in err and len(err.strip().splitlines()) == 1
    code, _, err = run_cli(*args, "--ior", "1.9")
    assert code == 2 and "outside" in err
    code, _, err = run_cli(*[a if a != "4000x3000" else "4000by3000" for a in PAPER])
    assert code == 2 and "WIDTHxHEIGHT" in err


def test_every_verb_has_a_manual():
    parser = build_parser()
    verbs = parser._subparsers._group_actions[0].choices
    assert {"theory", "index"} <= set(verbs)
    for name, sub in verbs.items():
        text = sub.format_help()
        assert len(sub.description or "") > 150, name
        assert "example" in text, name


def test_python_dash_m_entry_point():
    r = subprocess.run([sys.executable, "-m", "bathywarp", "--help"], capture_output=True, text=True, check=True)
    assert "verbs" in r.stdout and "theory" in r.stdout and "index" in r.stdout
    r = subprocess.run([sys.executable, "-m", "bathywarp", "theory", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--apparent-depth" in r.stdout
    r = subprocess.run([sys.executable, "-m", "bathywarp", "index", "--salinity", "99", "--temperature", "20"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and r.stderr.count("\n") == 1 and "salinity" in r.stderr


def test_water_presets(run_cli):
    code, out, _ = run_cli("index", "--preset", "sea-water")
    assert code == 0 and out.strip() == "1.3408"
    code, out, _ = run_cli("index", "--list-presets", "--json")
    table = json.loads(out.splitlines()[-1])
    assert table["fresh-water"] == pytest.approx(1.3343, abs=5e-5) and len(table) >= 5
    code, _, err = run_cli("index", "--preset", "mars")
    assert code == 2 and "unknown water preset" in err
