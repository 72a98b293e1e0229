#!/usr/bin/env python3
"""Per-operation table: the engine's own kernels, candle's ops and PyTorch on the same
shapes (stereoflow-s at 960x540), with equal threads, medians of 5 runs.

  .venv-ref/bin/python scripts/bench/bench_ops.py [--threads 1,2]

Runs `examples/bench_ops.rs` (built here, --json) and then each op in torch.
Pause other jobs first: absolute times on a shared machine are noisy.
"""
import argparse
import json
import os
import re
import subprocess
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def median_ms(f, reps=5):
    f()
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        f()
        ts.append((time.perf_counter() - t) * 1e3)
    return sorted(ts)[len(ts) // 2]


def torch_ms(op, threads):
    import torch
    torch.set_num_threads(threads)
    name = op["op"]
    with torch.no_grad():
        m = re.match(r"conv (\d+)x(\d+)(?: s(\d+))? (\d+)->(\d+) @(\d+)x(\d+)", name)
        if m:
            kh, kw, s, cin, cout, h, w = (int(v) if v else 1 for v in m.groups())
            p = kh // 2
            x, wt = torch.randn(1, cin, h, w), torch.randn(cout, cin, kh, kw)
            return median_ms(lambda: torch.nn.functional.conv2d(x, wt, padding=p, stride=s))
        m = re.match(r"conv_transpose (\d+)x\d+ s(\d+)(?: p(\d+))? (\d+)->(\d+) @(\d+)x(\d+)(?:x\((\d+)\))?", name)
        if m:
            k, s, p, cin, cout, h, w, d = m.groups()
            k, s, p, cin, cout, h, w = int(k), int(s), int(p or 0), int(cin), int(cout), int(h), int(w)
            if d:  # the hourglass shape as the engine folds it: depth into rows
                h, w = h * 6, w * 4
            x, wt = torch.randn(1, cin, h, w), torch.randn(cin, cout, k, k)
            return median_ms(lambda: torch.nn.functional.conv_transpose2d(x, wt, padding=p, stride=s))
        if name.startswith("sample1d"):
            mm, l, kk = 144 * 240, 240, 9
            v = torch.randn(mm, 1, 1, l)
            g = torch.zeros(mm, 1, kk, 2)
            g[..., 0] = torch.rand(mm, 1, kk) * 2 - 1
            return median_ms(lambda: torch.nn.functional.grid_sample(v, g, align_corners=True))
    return float("nan")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", default="1,2")
    a = ap.parse_args()
    subprocess.run(["cargo", "build", "--release", "--quiet", "--example", "bench_ops"], cwd=ROOT, check=True)
    exe = os.path.join(ROOT, "target", "release", "examples", "bench_ops")
    for threads in [int(t) for t in a.threads.split(",")]:
        r = json.loads(subprocess.run([exe, "--threads", str(threads), "--json"], capture_output=True, text=True, check=True).stdout)
        peak = r["matmul_2048_gflops"]
        print(f"\n{threads} thread(s); measured f32 matmul peak (2048^3, gemm): {peak:.0f} GFLOP/s")
        print("GFLOP/s count a direct convolution's multiply-adds (Winograd, on the 3x3 stride-1 rows, does 16/36 of them);")
        print("per-tap ms: the same convolution with Winograd switched off (kernels::set_winograd).")
        print(f"| op | candle ms | ours ms | per-tap ms | torch ms | ours GFLOP/s (% of peak) | ours / torch | bf16 (AMX) ms | bf16 GFLOP/s | bf16 / torch |")
        print(f"|---|---|---|---|---|---|---|---|---|---|")
        for op in r["ops"]:
            t = torch_ms(op, threads)
            rate = f"{op['gflop'] / (op['ours_ms'] / 1e3):.0f} ({100 * op['gflop'] / (op['ours_ms'] / 1e3) / peak:.0f}%)" if op["gflop"] else "-"
            b = op.get("bf16_ms")
            bf16 = f"{b:.2f} | {op['gflop'] / (b / 1e3):.0f} | {b / t:.2f}" if b else "- | - | -"
            pt = op.get("per_tap_ms")
            pt = f"{pt:.2f}" if pt else "-"
            print(f"| {op['op']} | {op['candle_ms']:.2f} | {op['ours_ms']:.2f} | {pt} | {t:.2f} | {rate} | {op['ours_ms'] / t:.2f} | {bf16} |")


if __name__ == "__main__":
    main()
