#!/usr/bin/env python3
"""Speed and peak memory of the Rust engine against the PyTorch reference, on the same
random weights and the same input, with equal thread counts, in one command.

  .venv-ref/bin/python scripts/bench_engine.py [--config stereoflow-s] \
      [--sizes 512x256,960x540] [--threads 1,2] [--repeats 3] [--precision f32,bf16]

Per size it prints the time of each stage (encoders = padding, normalisation, ViT/DPT,
cnet, fnet; stage 1 = volume, hourglass, GRU, upsampling and StereoDiT_1/8 sampling;
stage 2 = the 1/4 GRU and StereoDiT_1/4 sampling), the total, the Rust/PyTorch ratio and
each side's peak resident memory (PyTorch: ru_maxrss of its own process; Rust:
/usr/bin/time -v). Each side runs in a fresh process per size; with --warmup N, N runs
before the timed ones are not counted (default 0: both sides timed cold, weights
already loaded). --precision runs the Rust side once per listed `--precision` (bf16:
AMX), each against the same PyTorch (f32) run. Needs the release binary (built here)
and torch.
"""
import argparse
import json
import os
import re
import struct
import subprocess
import sys
import zlib

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
OUT = os.path.join(ROOT, "bench-out", "engine")
sys.path.insert(0, ROOT)


def write_png(path, rgb):
    """Minimal 8-bit RGB PNG writer (no image library needed)."""
    h, w, _ = rgb.shape
    raw = b"".join(b"\x00" + rgb[y].tobytes() for y in range(h))
    chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d) & 0xFFFFFFFF)
    with open(path, "wb") as f:
        f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
                + chunk(b"IDAT", zlib.compress(raw, 6)) + chunk(b"IEND", b""))


def prepare(config, sizes):
    """Random weights (the fixtures' non-zero init) and one input pair per size."""
    import numpy as np
    from scripts.make_fixtures import make_model, inference_state, random_pair
    from scripts.reference.config import config_json
    from scripts.reference.sfio import save_safetensors
    os.makedirs(OUT, exist_ok=True)
    weights = os.path.join(OUT, f"{config}.random.safetensors")
    if not os.path.exists(weights):
        cfg, model = make_model(config, 7)
        save_safetensors(weights, inference_state(model), {"config": config_json(cfg), "seed": "7"})
    pairs = {}
    for (w, h) in sizes:
        l_path, r_path = os.path.join(OUT, f"left_{w}x{h}.png"), os.path.join(OUT, f"right_{w}x{h}.png")
        if not os.path.exists(l_path):
            l, r = random_pair(11, h, w)
            to_rgb = lambda t: t[0].permute(1, 2, 0).numpy().astype(np.uint8)
            write_png(l_path, to_rgb(l))
            write_png(r_path, to_rgb(r))
        pairs[(w, h)] = (l_path, r_path)
    return weights, pairs


TORCH_CHILD = r"""
import json, resource, sys, time
import torch
sys.path.insert(0, ROOT)
torch.set_num_threads(THREADS)
from scripts.reference.model import StereoFlow
from scripts.reference.sfio import load_safetensors, read_png
tensors, meta = load_safetensors(WEIGHTS)
cfg = json.loads(meta["config"])
model = StereoFlow(cfg).eval()
missing, unexpected = model.load_state_dict(tensors, strict=False)
assert not [k for k in missing if not k.endswith("num_batches_tracked") and "repa" not in k and "mask_token" not in k], missing
img = lambda p: torch.from_numpy(read_png(p)[..., :3].astype("float32")).permute(2, 0, 1)[None].contiguous()
l, r = img(LEFT), img(RIGHT)
marks = {}
class Clock:
    def __call__(self, name, t):
        if name in ("fnet.fmap_r", "dit1.out", "final"):
            marks[name] = time.perf_counter()
def run():
    marks.clear()
    t0 = time.perf_counter()
    with torch.no_grad():
        model(l, r, seed=0, tap=Clock())
    return {"encoders": marks["fnet.fmap_r"] - t0, "stage1": marks["dit1.out"] - marks["fnet.fmap_r"],
            "stage2": marks["final"] - marks["dit1.out"], "total": marks["final"] - t0}
for _ in range(WARMUP):
    run()
runs = [run() for _ in range(REPEATS)]
best = {k: sorted(x[k] for x in runs)[len(runs) // 2] for k in runs[0]}  # median
best["peak_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
print(json.dumps(best))
"""


def bench_torch(weights, left, right, threads, repeats, warmup):
    code = (TORCH_CHILD.replace("ROOT", repr(ROOT)).replace("THREADS", str(threads)).replace("WARMUP", str(warmup))
            .replace("WEIGHTS", repr(weights)).replace("LEFT", repr(left)).replace("RIGHT", repr(right))
            .replace("REPEATS", str(repeats)))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def bench_rust(binary, weights, left, right, threads, repeats, warmup, precision="f32"):
    """`repeats` timed runs, each a fresh process running `warmup` + 1 pairs (a list file);
    the warm-up pairs' times are measured alone and subtracted. Medians per stage; peak RSS
    the largest of the runs' (/usr/bin/time -v)."""
    def run(pairs):
        lst = os.path.join(OUT, f"pairs_{pairs}.txt")
        with open(lst, "w") as f:
            for i in range(pairs):
                f.write(f"{left} {right} p{i}\n")
        c = ["/usr/bin/time", "-v", binary, "--threads", str(threads), "--quiet", "infer", "--list", lst,
             "-o", os.path.join(OUT, "rust-out"), "--format", "pfm", "--weights", weights, "--seed", "0", "--timings",
             "--precision", precision]
        p = subprocess.run(c, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(p.stderr)
        t = {k: float(v) for k, v in re.findall(r"^\s+(encoders|stage 1|stage 2|total)\s+([0-9.]+) s total", p.stderr, re.M)}
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1))
        return t, rss
    zero = {"encoders": 0.0, "stage 1": 0.0, "stage 2": 0.0}
    warm = run(warmup)[0] if warmup else zero
    runs, peak = [], 0
    for _ in range(repeats):
        both, rss = run(warmup + 1)
        peak = max(peak, rss)
        r = {"encoders": both["encoders"] - warm["encoders"], "stage1": both["stage 1"] - warm["stage 1"],
             "stage2": both["stage 2"] - warm["stage 2"]}
        r["total"] = r["encoders"] + r["stage1"] + r["stage2"]
        runs.append(r)
    res = {k: sorted(x[k] for x in runs)[len(runs) // 2] for k in runs[0]}  # median
    res["peak_mb"] = peak / 1024
    return res


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="stereoflow-s")
    ap.add_argument("--sizes", default="512x256,960x540")
    ap.add_argument("--threads", default="2", help="thread counts to compare, e.g. 1,2")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per side; medians are reported")
    ap.add_argument("--warmup", type=int, default=0)
    ap.add_argument("--precision", default="f32", help="Rust --precision values to run, e.g. f32,bf16")
    a = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
    subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "stereoflow"], cwd=ROOT, check=True)
    binary = os.path.join(ROOT, "target", "release", "stereoflow")
    weights, pairs = prepare(a.config, sizes)
    import platform
    cpu = next((l.split(":")[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    import torch
    print(f"{a.config}, random weights, iters and steps of the config; "
          f"{a.warmup} warm-up and {a.repeats} timed run(s) per side, medians; "
          f"{os.cpu_count()} cores ({cpu}); torch {torch.__version__}")
    print(f"{'threads':>7} {'size':>9} {'rust':>5} {'stage':>9} {'torch s':>9} {'rust s':>9} {'rust/torch':>10}", flush=True)
    results = {}
    for threads in [int(t) for t in str(a.threads).split(",")]:
        for size in sizes:
            l, r = pairs[size]
            t = bench_torch(weights, l, r, threads, a.repeats, a.warmup)
            results[f"{threads}t-{size[0]}x{size[1]}"] = {"torch": t}
            for precision in a.precision.split(","):
                rs = bench_rust(binary, weights, l, r, threads, a.repeats, a.warmup, precision)
                results[f"{threads}t-{size[0]}x{size[1]}"][f"rust-{precision}"] = rs
                for k in ("encoders", "stage1", "stage2", "total"):
                    print(f"{threads:>7} {size[0]}x{size[1]:<5} {precision:>5} {k:>9} {t[k]:9.2f} {rs[k]:9.2f} {rs[k] / t[k]:10.2f}")
                print(f"{threads:>7} {size[0]}x{size[1]:<5} {precision:>5} {'peak MB':>9} {t['peak_mb']:9.0f} {rs['peak_mb']:9.0f} "
                      f"{rs['peak_mb'] / t['peak_mb']:10.2f}", flush=True)
    with open(os.path.join(OUT, "results.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
