"""The water-level target on the Cycles coast block: clicks within 2 GSD of the true waterline, heights
from the provisional DSM matched from the wet photos (true poses). Usage: python bench/coast_level.py BLOCK DSM SEED (BLOCK: a simulate folder, e.g. bench/accuracy.py's coast60_quick;
DSM: its provisional DSM, e.g. BLOCK/bench_poses/correct_true/iter_00/dsm.tif)"""
import json
import os
import tempfile
import subprocess
import sys

import numpy as np

from bathywarp.core.loaders import load_dsm

block, dsm_path, seed = sys.argv[1], sys.argv[2], int(sys.argv[3])
truth = load_dsm(f"{block}/truth_dsm.tif")
meta = json.load(open(f"{block}/survey.json"))
gsd, zw = meta["gsd"], meta["water_level"]
dsm = load_dsm(dsm_path)
xs, ys = truth.x_centres(), truth.y_centres()
pts = []
for r in range(truth.shape[0]):
    z = truth.data[r]
    ok = np.isfinite(z)
    for c in np.flatnonzero(ok[:-1] & ok[1:] & ((z[:-1] - zw) * (z[1:] - zw) < 0)):
        t = (zw - z[c]) / (z[c + 1] - z[c])
        pts.append((xs[c] + t * (xs[c + 1] - xs[c]), ys[r]))
pts = np.array(pts)
pts = pts[np.isfinite(dsm.sample(pts[:, 0], pts[:, 1]))]
rng = np.random.default_rng(seed)
sel = pts[rng.choice(len(pts), 40, replace=False)]
ang, rad = rng.uniform(0, 2 * np.pi, 40), rng.uniform(0, 2 * gsd, 40)
clicks = sel + np.column_stack([rad * np.cos(ang), rad * np.sin(ang)])
with open(os.path.join(tempfile.gettempdir(), f"clicks_{seed}.csv"), "w") as fh:
    fh.write("id,x,y\n" + "".join(f"c{k},{x:.4f},{y:.4f}\n" for k, (x, y) in enumerate(clicks)))
out = subprocess.run([sys.executable, "-m", "bathywarp", "water-level", "--shoreline", os.path.join(tempfile.gettempdir(), f"clicks_{seed}.csv"),
                      "--dsm", dsm_path, "--json"], capture_output=True, text=True, check=True)
res = json.loads(out.stdout.strip().splitlines()[-1])
print(f"seed {seed}: level error {1000 * (res['level'] - zw):+.1f} mm (sigma {1000 * res['level_sigma_m']:.1f} mm), "
      f"{res['inlier_count']} of 40 inliers")
