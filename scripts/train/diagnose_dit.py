#!/usr/bin/env python3
"""Where does each StereoDiT gain or lose against its prior? On held-out synthetic pairs it
prints, per stage, the error of: the prior; x0 = prior + sigma_max * eps (what the sampler
returns if the DiT predicts v = 0: the noise it has to remove just to break even); the state
after each Euler step; the output. EPE, bad-1 and the median in px, RMS error, all pixels
with ground truth, pixel-pooled.

  .venv-ref/bin/python scripts/train/diagnose_dit.py runs/NAME/ckpt.pt|weights.safetensors \
      [--seed 1000004] [--count 50] [--size 256x192] [--threads 1]
"""
import argparse
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))
from scripts.train.train import load_for_eval, parse_size, synth_samples, tap_errors  # noqa: E402


def tap_rows(steps):
    rows = []
    for stage, prior in (("dit1", "stage1.prior"), ("dit2", "stage2.prior")):
        rows.append((stage, "prior", prior))
        rows.append((stage, "prior + sigma_max*eps (v = 0)", stage + ".x0"))
        for k in range(steps - 1):
            rows.append((stage, "after Euler step %d" % (k + 1), "%s.step%d.x" % (stage, k)))
        rows.append((stage, "output", stage + ".out"))
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("--seed", type=int, default=1000004, help="synthetic set (not a training seed)")
    ap.add_argument("--count", type=int, default=50)
    ap.add_argument("--size", default="256x192")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model = load_for_eval(a.weights)
    rows = tap_rows(model.cfg["sampler"]["steps"])
    W, H = parse_size(a.size)
    keys = [k for _, _, k in rows]
    errs = {k: [] for k in keys}
    samples = synth_samples(a.count, a.seed, W, H, 64.0 * W / 256.0)
    for e, valid, _ in tap_errors(model, samples, keys):
        for k in keys:
            errs[k].append(e[k][valid])
    print("%s: %d synthetic pairs (seed %d, %dx%d)" % (a.weights, a.count, a.seed, W, H))
    print("%-6s %-30s %7s %7s %7s %7s" % ("stage", "state", "EPE", "bad-1", "median", "RMS"))
    for stage, name, k in rows:
        e = np.concatenate(errs[k])
        ae = np.abs(e)
        print("%-6s %-30s %7.3f %7.2f %7.3f %7.2f" % (stage, name, ae.mean(), 100 * (ae > 1).mean(),
                                                     np.median(ae), np.sqrt((e ** 2).mean())))


if __name__ == "__main__":
    main()
