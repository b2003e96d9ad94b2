#!/usr/bin/env python3
"""A river reach under a sloping water surface: the tilted fit from the shoreline, and what it buys.

Renders (or reuses, in --work) a river block with Cycles (`bathywarp simulate --river`: 640x480,
3 strips of 5 photos, true poses, water falling --water-slope along the flow, channel --max-depth
below it), then

(a) `water-level --shoreline shoreline.csv --model tilted --out fit.json --json`: the fitted plane
    against the true one (survey.json's water_surface): slope error, level error at the centre;
(a') the same with shoreline_clicked.csv (the line clicked, up to 2 GSD off) and heights from
    the provisional DSM (iteration 0 of (b)): `water-level --dsm ... --model tilted`;
(b) `correct --mode snell --iterations 3 --water-surface fit.json --reference truth_dsm.tif`;
(c) the same with the best horizontal plane, `--water-level L`: L = the fitted surface's mean level
    over the block's photos, and with --levels also other candidate levels (the smallest RMSE among
    them is named);
(d) the uncorrected DSM (iteration 0, matched from the wet photos);
and for reference the correction with the true plane (survey.json's water_surface).

Every DSM is scored the same way (core.accuracy.compare_surfaces against truth_dsm.tif, seabed =
true depth below the TRUE tilted surface more than 0.5 m): RMSE and mean error (DSM - truth,
positive = too shallow) in metres and in GSD, coverage. The corrections after (c) start from (b)'s
provisional DSM (--dsm), so they differ only by the water surface. Results go to WORK/river.json.

Usage: python bench/river.py [--work DIR] [--water-slope 0.005] [--samples 16] [--levels DZ ...]
"""
from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np

from bathywarp.cli import main as cli
from bathywarp.core.accuracy import compare_surfaces
from bathywarp.core.loaders import load_cameras, load_dsm
from bathywarp.core.runfolder import RunFolder

BLOCK = ["--height", "60", "--water-level", "0", "--format", "640x480", "--strips", "3", "--photos-per-strip", "5",
         "--seed", "11", "--max-depth", "3", "--land-height", "3"]


def simulate(work: str, slope: float, samples: int) -> str:
    out = os.path.join(work, f"river_s{slope:g}")
    t = time.perf_counter()
    if cli(["simulate", out, "--river", "--water-slope", str(slope), *BLOCK, "--samples", str(samples), "--json"]) != 0:
        raise SystemExit("simulate --river failed")
    print(f"block ready in {time.perf_counter() - t:.0f} s: {out}", flush=True)
    return out


def _score(dsm_path: str, truth, zw_cells, gsd: float) -> dict:
    dsm = load_dsm(dsm_path)
    zw = zw_cells(dsm)
    acc = compare_surfaces(dsm, truth, zw, gsd=gsd)["seabed"]
    return {"rmse_m": acc.get("rmse"), "me_m": acc.get("me"), "rmse_gsd": acc.get("rmse_gsd"),
            "me_gsd": acc.get("me_gsd"), "coverage": acc["coverage"]}


def _on_the_dsm(src: str, dsm, dst: str) -> tuple[int, int]:
    """Copy the clicked points whose DSM is known there and 2-5 cells inland (the banks face +-x) to ``dst``."""
    lines = open(src, encoding="utf-8").read().splitlines()
    keep = [lines[0]]
    for line in lines[1:]:
        _, x, y = line.split(",")
        x, y = float(x), float(y)
        xs = x + np.sign(x) * dsm.cell * np.array([0.0, 2.0, 3.0, 4.0, 5.0])
        if np.all(np.isfinite(dsm.sample(xs, np.full(5, y)))):
            keep.append(line)
    with open(dst, "w", encoding="utf-8") as fh:
        fh.write("\n".join(keep) + "\n")
    return len(keep) - 1, len(lines) - len(keep)


def correct(block: str, out: str, water: list[str], iterations: int, dsm: str | None = None) -> tuple[str, float]:
    t = time.perf_counter()
    argv = ["correct", "--images", os.path.join(block, "photos"), "--cameras", os.path.join(block, "colmap"),
            *water, "--ior", "1.34", "--mode", "snell", "--iterations", str(iterations), "--tolerance", "0",
            "--reference", os.path.join(block, "truth_dsm.tif"), "--out", out, "--json"]
    if dsm:
        argv += ["--dsm", dsm]
    if cli(argv) != 0:
        raise SystemExit(f"correct {' '.join(water)} failed")
    run = RunFolder(out)
    k = max(int(d[5:]) for d in os.listdir(out) if d.startswith("iter_") and os.path.isfile(run.dsm(int(d[5:]))))
    return run.dsm(k), round(time.perf_counter() - t, 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default="bench_out/river", help="folder for the block and runs (reused)")
    ap.add_argument("--water-slope", type=float, default=0.005)
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples per pixel")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--levels", type=float, nargs="*", default=[], metavar="DZ",
                    help="more horizontal levels to try, as offsets (m) from the fitted mean level")
    args = ap.parse_args()
    block = simulate(args.work, args.water_slope, args.samples)
    meta = json.load(open(os.path.join(block, "survey.json")))
    a, b, c = meta["water_surface"]["plane"]
    truth = load_dsm(os.path.join(block, "truth_dsm.tif"))
    cams = load_cameras(os.path.join(block, "colmap"), os.path.join(block, "photos"))
    gsd = cams.mean_gsd(meta["water_level"])

    def true_zw(dsm):
        gx, gy = np.meshgrid(dsm.x_centres(), dsm.y_centres())
        return a * gx + b * gy + c

    # (a) the tilted fit from the RTK shoreline
    fit_path = os.path.join(args.work, "fit.json")
    if cli(["water-level", "--shoreline", os.path.join(block, "shoreline.csv"), "--model", "tilted",
            "--out", fit_path, "--json"]) != 0:
        raise SystemExit("water-level failed")
    fit = json.load(open(fit_path))
    fa, fb, fc = fit["plane"]
    slope_true, slope_fit = float(np.hypot(a, b)), float(np.hypot(fa, fb))
    xy = np.array([im.pose.centre[:2] for im in cams.images])
    mean_level = float(np.mean(fa * xy[:, 0] + fb * xy[:, 1] + fc))
    res = {"block": block, "gsd": gsd, "true_plane": [a, b, c], "fit_plane": [fa, fb, fc],
           "slope_true": slope_true, "slope_fit": slope_fit, "slope_error": slope_fit - slope_true,
           "gradient_error": float(np.hypot(fa - a, fb - b)), "centre_level_error": fc - c,
           "fit_rmse": fit.get("rmse_m"), "mean_level": mean_level, "rows": []}
    print(f"(a) slope: true {slope_true:.6f}, fitted {slope_fit:.6f}, error {slope_fit - slope_true:+.2e} "
          f"(gradient {res['gradient_error']:.2e}); level at the centre {fc - c:+.4f} m off; "
          f"mean level over the photos {mean_level:+.4f}", flush=True)
    runs = os.path.join(args.work, "runs")
    dsm, secs = correct(block, os.path.join(runs, "tilted"), ["--water-surface", fit_path], args.iterations)
    provisional = RunFolder(os.path.join(runs, "tilted")).dsm(0)
    res["rows"].append({"method": "uncorrected", **_score(provisional, truth, true_zw, gsd)})
    # (a') the same line clicked in the photos (up to 2 GSD off), heights from the provisional DSM's land
    clicked_path = os.path.join(args.work, "fit_clicked.json")
    kept, dropped = _on_the_dsm(os.path.join(block, "shoreline_clicked.csv"), load_dsm(provisional),
                                os.path.join(args.work, "shoreline_clicked_on_dsm.csv"))
    res["clicked_points"], res["clicked_dropped"] = kept, dropped
    if cli(["water-level", "--shoreline", os.path.join(args.work, "shoreline_clicked_on_dsm.csv"), "--dsm", provisional,
            "--model", "tilted", "--out", clicked_path, "--json"]) != 0:
        raise SystemExit("water-level (clicked) failed")
    ca, cb, cc = json.load(open(clicked_path))["plane"]
    res["clicked"] = {"fit_plane": [ca, cb, cc], "slope_error": float(np.hypot(ca, cb)) - slope_true,
                      "gradient_error": float(np.hypot(ca - a, cb - b)), "centre_level_error": cc - c}
    print(f"(a') clicked shoreline ({kept} points on the DSM, {dropped} at the reach's ends off it): slope error {res['clicked']['slope_error']:+.2e} "
          f"(gradient {res['clicked']['gradient_error']:.2e}), level at the centre {cc - c:+.4f} m off", flush=True)
    res["rows"].append({"method": f"snell, tilted fit ({args.iterations} it.)", "seconds": secs,
                        **_score(dsm, truth, true_zw, gsd)})
    print(res["rows"][-2], res["rows"][-1], sep="\n", flush=True)
    true_path = os.path.join(args.work, "true_surface.json")      # the recorded truth, for reference
    with open(true_path, "w", encoding="utf-8") as fh:
        json.dump(meta["water_surface"], fh)
    dsm, secs = correct(block, os.path.join(runs, "tilted_true"), ["--water-surface", true_path], args.iterations,
                        dsm=provisional)
    res["rows"].append({"method": f"snell, true plane ({args.iterations} it.)", "seconds": secs,
                        **_score(dsm, truth, true_zw, gsd)})
    for dz in [0.0, *args.levels]:
        lv = mean_level + dz
        out = os.path.join(runs, f"level_{lv:+.3f}")
        dsm, secs = correct(block, out, ["--water-level", f"{lv:.4f}"], args.iterations, dsm=provisional)
        res["rows"].append({"method": f"snell, level {lv:+.3f}" + (" (mean)" if dz == 0 else ""), "level": lv,
                            "seconds": secs, **_score(dsm, truth, true_zw, gsd)})
        print(res["rows"][-1], flush=True)
        with open(os.path.join(args.work, "river.json"), "w", encoding="utf-8") as fh:
            json.dump(res, fh, indent=1)
    levels = [r for r in res["rows"] if "level" in r]
    res["best_level"] = min(levels, key=lambda r: r["rmse_m"])["level"]
    with open(os.path.join(args.work, "river.json"), "w", encoding="utf-8") as fh:
        json.dump(res, fh, indent=1)
    print(f"\nriver, slope {slope_true:g}: GSD {gsd:.4f} m; seabed deeper than 0.5 m under the true surface")
    print(f"{'method':34s} {'RMSE m':>8} {'ME m':>8} {'RMSE GSD':>9} {'ME GSD':>7} {'cover':>6}")
    for r in res["rows"]:
        print(f"{r['method']:34s} {r['rmse_m']:8.3f} {r['me_m']:+8.3f} {r['rmse_gsd']:9.2f} {r['me_gsd']:+7.2f} "
              f"{100 * r['coverage']:5.1f}%")
    cl = res["clicked"]
    print(f"slope {slope_true:g}: RTK fit {slope_fit:.6f} (error {res['slope_error']:+.1e}), clicked on the DSM "
          f"error {cl['slope_error']:+.1e}; level at the centre {res['centre_level_error']:+.4f} / "
          f"{cl['centre_level_error']:+.4f} m")
    if len(levels) > 1:
        print(f"best horizontal level among {len(levels)}: {res['best_level']:+.3f}")


if __name__ == "__main__":
    main()
