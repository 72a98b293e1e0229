#!/usr/bin/env python3
"""The Python package against its anchors, on this machine:

1. `stereoflow.metrics` on one 1242x375 KITTI frame (the RAFT-Stereo protocol: EPE, RMSE,
   >3 px, D1 and the invalid share over all and non-occluded pixels) against the same
   protocol written straightforwardly in numpy; the numbers are checked equal first.
2. `Model.infer` on the Motorcycle pair against the command line's own time for the same
   work (`infer --timings`: reading the pair and the three model stages), same threads.

Medians of --repeats runs, the two sides taking turns. Needs the package installed (a
release wheel: pip install ./python) and STEREOFLOW pointing at the release binary.

    STEREOFLOW=target/release/stereoflow python3 scripts/bench/bench_python.py --threads 2
"""
import argparse
import os
import platform
import re
import statistics
import subprocess
import time
from pathlib import Path

import numpy as np

import stereoflow

REPO = Path(__file__).resolve().parents[2]
MOTO = REPO / "tests" / "data" / "motorcycle"


def numpy_raft_kitti(pred, gt, gt_noc):
    """The RAFT-Stereo KITTI protocol in numpy: rates over every known pixel, invalid
    predictions counted in `invalid` and `totbad`."""
    out = {}
    for region, g in (("all", gt), ("noc", gt_noc)):
        known = np.isfinite(g)
        valid = known & np.isfinite(pred)
        e = np.abs(pred[valid].astype(np.float64) - g[valid])
        total = known.sum()
        bad = (e > 3.0).sum()
        invalid = (known & ~valid).sum()
        out[region] = {
            "epe": e.mean(),
            "rmse": np.sqrt((e * e).mean()),
            "bad_3.0": 100.0 * bad / total,
            "d1": 100.0 * bad / total,
            "invalid": 100.0 * invalid / total,
            "totbad_3.0": 100.0 * (bad + invalid) / total,
        }
    return out


def median_time(f, repeats):
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        f()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def bench_metrics(repeats):
    rng = np.random.default_rng(0)
    h, w = 375, 1242
    gt = (5 + 80 * rng.random((h, w))).astype(np.float32)
    gt[rng.random((h, w)) < 0.7] = np.inf  # KITTI's ground truth is sparse
    gt_noc = gt.copy()
    gt_noc[rng.random((h, w)) < 0.1] = np.inf
    pred = (np.where(np.isfinite(gt), gt, 30) + rng.normal(0, 2, (h, w))).astype(np.float32)
    pred[rng.random((h, w)) < 0.02] = np.inf
    ours = stereoflow.metrics(pred, gt, gt_noc=gt_noc, dataset="kitti2015", protocol="raft")
    ref = numpy_raft_kitti(pred, gt, gt_noc)
    for region, keys in ref.items():
        for k, v in keys.items():
            assert abs(ours[region][k] - v) <= 1e-6 * max(1.0, abs(v)), (region, k, ours[region][k], v)
    t_np, t_ours = [], []
    for _ in range(repeats):  # taking turns
        t_np.append(median_time(lambda: numpy_raft_kitti(pred, gt, gt_noc), 1))
        t_ours.append(median_time(lambda: stereoflow.metrics(
            pred, gt, gt_noc=gt_noc, dataset="kitti2015", protocol="raft"), 1))
    a, b = statistics.median(t_ours), statistics.median(t_np)
    print(f"metrics, 1242x375 KITTI frame, raft protocol: stereoflow {a * 1e3:.2f} ms, "
          f"numpy {b * 1e3:.2f} ms, ratio {a / b:.2f} (numbers equal to 1e-6)")


def bench_infer(threads, repeats):
    exe = os.environ.get("STEREOFLOW", str(REPO / "target" / "release" / "stereoflow"))
    model = stereoflow.Model(threads=threads)
    left, right = MOTO / "im0.png", MOTO / "im1.png"
    model.infer(left, right)  # warm: page cache, pool
    t_py, t_cli = [], []
    for _ in range(repeats):
        t = time.perf_counter()
        model.infer(left, right)
        t_py.append(time.perf_counter() - t)
        run = subprocess.run([exe, "--threads", str(threads), "infer", left, right, "-o", "/tmp/bench_python.pfm",
                              "--timings"], capture_output=True, text=True, check=True)
        total = 0.0
        for stage in ("read", "encoders", "stage 1", "stage 2"):
            total += float(re.search(rf"^\s+{stage}\s+([0-9.]+) s total", run.stderr, re.M).group(1))
        t_cli.append(total)
    a, b = statistics.median(t_py), statistics.median(t_cli)
    print(f"Model.infer, Motorcycle 741x500, {threads} threads: Python {a:.3f} s, CLI (read + model) {b:.3f} s, "
          f"overhead {100 * (a / b - 1):+.1f} %")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    print(f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, stereoflow {stereoflow.__version__}")
    bench_metrics(max(args.repeats, 9))
    bench_infer(args.threads, args.repeats)


if __name__ == "__main__":
    main()
