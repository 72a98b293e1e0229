#!/usr/bin/env python3
"""Disparity of the Rust engine against the PyTorch reference on the benchmark's inputs.

    .venv-ref/bin/python scripts/reference/parity_engine.py [--config stereoflow-s] [--sizes 512x256] [--precision f32]

The same random weights and pairs as scripts/bench/bench_engine.py (made there on first use, in
bench-out/engine/), the same noise (seed 0) on both sides; prints the largest and the mean
absolute difference in pixels. The committed parity tests cover the small fixture configs;
this covers the full-size model's kernels (Winograd, AMX, the alternate correlation) at
sizes the fixtures cannot hold.
"""

import argparse
import json
import os
import subprocess
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))
from scripts.bench.bench_engine import OUT, ROOT, prepare  # noqa: E402
from scripts.reference.model import StereoFlow  # noqa: E402
from scripts.reference.sfio import load_safetensors, read_png  # noqa: E402


def read_pfm(path):
    with open(path, "rb") as f:
        f.readline()
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        d = np.frombuffer(f.read(), "<f4" if scale < 0 else ">f4").reshape(h, w)
    return d[::-1]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="stereoflow-s")
    ap.add_argument("--sizes", default="512x256")
    ap.add_argument("--precision", default="f32", help="Rust --precision values to compare, e.g. f32,bf16")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
    weights, pairs = prepare(a.config, sizes)
    subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "stereoflow"], cwd=ROOT, check=True)
    binary = os.path.join(ROOT, "target", "release", "stereoflow")
    torch.set_num_threads(a.threads)
    tensors, meta = load_safetensors(weights)
    model = StereoFlow(json.loads(meta["config"])).eval()
    model.load_state_dict(tensors, strict=False)
    img = lambda p: torch.from_numpy(read_png(p)[..., :3].astype("float32")).permute(2, 0, 1)[None].contiguous()
    for size in sizes:
        left, right = pairs[size]
        with torch.no_grad():
            want = model(img(left), img(right), seed=0)[0, 0].numpy()
        for precision in a.precision.split(","):
            out = os.path.join(OUT, f"parity-{precision}")
            subprocess.run([binary, "--threads", str(a.threads), "--quiet", "infer", left, right, "-o", out, "--format", "pfm",
                            "--weights", weights, "--seed", "0", "--precision", precision], check=True)
            got = read_pfm(os.path.join(out, os.path.splitext(os.path.basename(left))[0] + ".pfm"))
            diff = np.abs(got - want)
            print(f"{a.config} {size[0]}x{size[1]} {precision}: max |Rust - PyTorch| {diff.max():.2e} px, mean {diff.mean():.2e} px")


if __name__ == "__main__":
    main()
