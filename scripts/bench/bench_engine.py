#!/usr/bin/env python3
"""Speed and peak memory of the Rust engine against the PyTorch reference, on the same
random weights and the same input, with equal thread counts, in one command.

  .venv-ref/bin/python scripts/bench/bench_engine.py [--config stereoflow-s] \
      [--sizes 512x256,960x540] [--threads 1,2] [--repeats 3] [--precision f32,bf16]
      [--device cuda --binary target-cuda/release/stereoflow]

Per size it prints the time of each stage (encoders = padding, normalisation, ViT/DPT,
cnet, fnet; stage 1 = volume, hourglass, GRU, upsampling and StereoDiT_1/8 sampling;
stage 2 = the 1/4 GRU and StereoDiT_1/4 sampling), the total, the Rust/PyTorch ratio and
each side's peak resident memory (PyTorch: ru_maxrss of its own process; Rust:
/usr/bin/time -v), and per stage its FLOPs (torch's flop counter on one extra, untimed pass),
the Rust side's GFLOP/s and their share of this CPU's f32 FMA peak at the same thread count
(examples/fma_peak.rs, measured first). With --ort, ONNX Runtime's CPU provider on the
reference's ONNX export (same weights, pair and noise; exported once per size, cached in
bench-out/engine) takes its turn too, at the same thread count (intra-op threads, sequential
execution), whole passes only. The two sides take turns: PyTorch runs in one process per size
(weights loaded once) and times one pass whenever asked, then each listed Rust precision
runs once in a fresh process, and so on `--repeats` times, so a drift in the machine's
speed (this VM's varies by 10-30 % over minutes) reaches both sides alike. With
--warmup N, N passes of each side before the timed ones are not counted (default 0:
PyTorch's first pass is cold, its later ones run in the warm process; each Rust pass is
cold, weights already loaded). --precision runs the Rust side once per listed
`--precision` (bf16: AMX), each against the same PyTorch (f32) passes. Needs the release
binary (built here unless --binary names one) and torch. --device cuda runs both sides on
the first NVIDIA GPU (PyTorch with CUDA, the Rust binary of scripts/tools/build_cuda.sh), each
stage's time taken after the GPU has finished it; the FMA peak is then not measured (no
% peak), and PyTorch's peak is its process's resident memory plus its largest CUDA allocation.
"""
import argparse
import json
import os
import re
import struct
import subprocess
import sys
import zlib

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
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
    from scripts.fixtures.make_fixtures import make_model, inference_state, random_pair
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
DEV = torch.device(DEVICE)
sync = torch.cuda.synchronize if DEV.type == "cuda" else (lambda: None)
from scripts.reference.model import StereoFlow
from scripts.reference.sfio import load_safetensors, read_png
tensors, meta = load_safetensors(WEIGHTS)
cfg = json.loads(meta["config"])
model = StereoFlow(cfg).eval().to(DEV)
missing, unexpected = model.load_state_dict(tensors, strict=False)
assert not [k for k in missing if not k.endswith("num_batches_tracked") and "repa" not in k and "mask_token" not in k], missing
img = lambda p: torch.from_numpy(read_png(p)[..., :3].astype("float32")).permute(2, 0, 1)[None].contiguous()
l, r = img(LEFT).to(DEV), img(RIGHT).to(DEV)
marks = {}
class Clock:
    def __call__(self, name, t):
        if name in ("fnet.fmap_r", "dit1.out", "final"):
            sync()
            marks[name] = time.perf_counter()
def run():
    marks.clear()
    sync()
    t0 = time.perf_counter()
    with torch.no_grad():
        model(l, r, seed=0, tap=Clock())
    return {"encoders": marks["fnet.fmap_r"] - t0, "stage1": marks["dit1.out"] - marks["fnet.fmap_r"],
            "stage2": marks["final"] - marks["dit1.out"], "total": marks["final"] - t0}
def count():
    # FLOPs per stage as torch's counter counts them (matmuls, convolutions, attention; two
    # per multiply-add), read off its running total at the same taps.
    from torch.utils.flop_counter import FlopCounterMode
    fc = FlopCounterMode(display=False)
    at = {}
    class Count:
        def __call__(self, name, t):
            if name in ("fnet.fmap_r", "dit1.out", "final"):
                at[name] = fc.get_total_flops()
    with torch.no_grad(), fc:
        model(l, r, seed=0, tap=Count())
    return {"encoders": at["fnet.fmap_r"], "stage1": at["dit1.out"] - at["fnet.fmap_r"],
            "stage2": at["final"] - at["dit1.out"], "total": at["final"]}
commands = {"run": run, "flops": count}
"""

# The loop of a side's process: WARMUP passes, then one command per line on stdin ("run":
# a timed pass, "flops": one counted pass, untimed), each answered by a JSON line; "peak"
# ends it with the process's peak memory.
SERVE = r"""
for _ in range(WARMUP):
    run()
for line in sys.stdin:
    if line.strip() == "peak":
        gpu = torch.cuda.max_memory_allocated() if "torch" in globals() and torch.cuda.is_initialized() else 0
        print(json.dumps({"peak_mb": (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss + gpu / 1024) / 1024}), flush=True)
        break
    print(json.dumps(commands[line.strip()]()), flush=True)
"""


ORT_CHILD = r"""
import json, resource, sys, time
import numpy as np
import onnxruntime as ort
so = ort.SessionOptions()
so.intra_op_num_threads = THREADS
so.inter_op_num_threads = 1
so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
graph = ort.InferenceSession(ONNX, so, providers=["CPUExecutionProvider"])
data = np.load(NPZ)
feed = {k: data[k] for k in ("left", "right", "noise1", "noise2")}
def run():
    t0 = time.perf_counter()
    out = graph.run(None, feed)[0]
    return {"total": time.perf_counter() - t0, "max_abs_diff_px": float(np.abs(out - data["reference"]).max())}
commands = {"run": run}
"""


class TorchSide:
    """The PyTorch reference in a process of its own, timing one pass per `run()`."""

    def __init__(self, weights, left, right, threads, warmup, device="cpu"):
        code = ((TORCH_CHILD + SERVE).replace("ROOT", repr(ROOT)).replace("THREADS", str(threads)).replace("WARMUP", str(warmup))
                .replace("DEVICE", repr(device))
                .replace("WEIGHTS", repr(weights)).replace("LEFT", repr(left)).replace("RIGHT", repr(right)))
        self.p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)

    def ask(self, line):
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()
        out = self.p.stdout.readline()
        if not out:
            raise SystemExit(f"the PyTorch side exited ({self.p.wait()})")
        return json.loads(out)

    def run(self):
        return self.ask("run")

    def flops(self):
        return self.ask("flops")

    def close(self):
        """The process's peak resident memory in MB; ends it."""
        peak = self.ask("peak")["peak_mb"]
        self.p.stdin.close()
        self.p.wait()
        return peak


class OrtSide(TorchSide):
    """ONNX Runtime's CPU provider on the reference's export, in a process of its own: whole
    passes only (its graph has no stage taps), the output checked against the reference's."""

    def __init__(self, onnx_path, threads, warmup):
        code = ((ORT_CHILD + SERVE).replace("THREADS", str(threads)).replace("WARMUP", str(warmup))
                .replace("ONNX", repr(onnx_path)).replace("NPZ", repr(os.path.splitext(onnx_path)[0] + ".npz")))
        self.p = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True)


def onnx_export(config, weights, size, left, right):
    """The reference exported for `size` with the bench's pair and seed 0 (cached)."""
    path = os.path.join(OUT, f"{config}_{size[0]}x{size[1]}.onnx")
    if not os.path.exists(path):
        p = subprocess.run([sys.executable, "-m", "scripts.reference.export_onnx", weights, path, "--size",
                            f"{size[0]}x{size[1]}", "--left", left, "--right", right, "--seed", "0"],
                           cwd=ROOT, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(f"ONNX export failed:\n{p.stderr[-3000:]}")
        print(f"exported {path}: {p.stdout.strip().splitlines()[-1]}", flush=True)
    return path


def median(runs):
    return {k: sorted(x[k] for x in runs)[len(runs) // 2] for k in runs[0]}


class RustSide:
    """The Rust binary, a fresh process per timed pass (a list file of `warmup` + 1 pairs:
    the warm-up pairs' times, measured alone once, are subtracted)."""

    def __init__(self, binary, weights, left, right, threads, warmup, precision, device="cpu"):
        self.binary, self.weights, self.left, self.right, self.device = binary, weights, left, right, device
        self.threads, self.warmup, self.precision = threads, warmup, precision
        self.warm = self.times(warmup)[0] if warmup else {"encoders": 0.0, "stage 1": 0.0, "stage 2": 0.0}
        self.peak_kb = 0

    def times(self, pairs):
        lst = os.path.join(OUT, f"pairs_{pairs}.txt")
        with open(lst, "w") as f:
            for i in range(pairs):
                f.write(f"{self.left} {self.right} p{i}\n")
        c = ["/usr/bin/time", "-v", self.binary, "--threads", str(self.threads), "--quiet", "infer", "--list", lst,
             "-o", os.path.join(OUT, "rust-out"), "--format", "pfm", "--weights", self.weights, "--seed", "0", "--timings",
             "--precision", self.precision, "--device", self.device]
        p = subprocess.run(c, capture_output=True, text=True)
        if p.returncode != 0:
            raise SystemExit(p.stderr)
        t = {k: float(v) for k, v in re.findall(r"^\s+(encoders|stage 1|stage 2|total)\s+([0-9.]+) s total", p.stderr, re.M)}
        rss = int(re.search(r"Maximum resident set size \(kbytes\): (\d+)", p.stderr).group(1))
        return t, rss

    def run(self):
        both, rss = self.times(self.warmup + 1)
        self.peak_kb = max(self.peak_kb, rss)
        w = self.warm
        r = {"encoders": both["encoders"] - w["encoders"], "stage1": both["stage 1"] - w["stage 1"],
             "stage2": both["stage 2"] - w["stage 2"]}
        r["total"] = r["encoders"] + r["stage1"] + r["stage2"]
        return r


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="stereoflow-s")
    ap.add_argument("--sizes", default="512x256,960x540")
    ap.add_argument("--threads", default="2", help="thread counts to compare, e.g. 1,2")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per side; medians are reported")
    ap.add_argument("--warmup", type=int, default=0)
    ap.add_argument("--precision", default="f32", help="Rust --precision values to run, e.g. f32,bf16")
    ap.add_argument("--ort", action="store_true",
                    help="also time ONNX Runtime (CPU provider) on the reference's ONNX export "
                         "(scripts/reference/export_onnx.py; needs onnx, onnxscript, onnxruntime)")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu",
                    help="where both sides run (cuda: PyTorch with CUDA and a binary built with the cuda feature)")
    ap.add_argument("--binary", help="the stereoflow binary to time (default: cargo builds target/release/stereoflow)")
    a = ap.parse_args()
    sizes = [tuple(int(v) for v in s.split("x")) for s in a.sizes.split(",")]
    target = os.environ.get("CARGO_TARGET_DIR", os.path.join(ROOT, "target"))
    peak_bin = os.path.join(target, "release", "examples", "fma_peak")
    if a.binary:
        binary = os.path.abspath(a.binary)
    else:
        subprocess.run(["cargo", "build", "--release", "--quiet", "--bin", "stereoflow", "--example", "fma_peak"],
                       cwd=ROOT, check=True)
        binary = os.path.join(target, "release", "stereoflow")

    def fma_peak(threads):
        """GFLOP/s of this CPU's f32 FMA at `threads` threads (examples/fma_peak.rs); NaN on
        a GPU run, or when --binary skipped building the microbenchmark."""
        if a.device == "cuda" or not os.path.exists(peak_bin):
            return float("nan"), "not measured"
        out = subprocess.run([peak_bin, str(threads), "2"], capture_output=True, text=True, check=True).stdout
        return float(re.search(r"([0-9.]+) GFLOP/s", out).group(1)), out.strip()
    weights, pairs = prepare(a.config, sizes)
    import platform
    cpu = next((l.split(":")[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    import torch
    if a.device == "cuda":
        if not torch.cuda.is_available():
            raise SystemExit("bench_engine.py --device cuda: PyTorch sees no CUDA GPU here")
        cpu = f"{torch.cuda.get_device_name(0)}, host {cpu}"
    print(f"{a.config} on {a.device}, random weights, iters and steps of the config; "
          f"{a.warmup} warm-up and {a.repeats} timed run(s) per side, taking turns, medians; "
          f"{os.cpu_count()} cores ({cpu}); torch {torch.__version__}")
    print("GFLOP: matmuls, convolutions and attention as torch's flop counter counts them (2 per "
          "multiply-add; Winograd convolutions at the direct convolution's count, element-wise ops "
          "and lookups not counted); % peak: Rust's GFLOP/s against examples/fma_peak at the same "
          "threads")
    print(f"{'threads':>7} {'size':>9} {'rust':>5} {'stage':>9} {'torch s':>9} {'rust s':>9} {'rust/torch':>10}"
          f" {'GFLOP':>8} {'rust GF/s':>9} {'% peak':>6}", flush=True)
    results = {}
    for threads in [int(t) for t in str(a.threads).split(",")]:
        peak, peak_line = fma_peak(threads)
        print(f"{threads:>7} fma peak {peak:.1f} GFLOP/s ({peak_line})", flush=True)
        for size in sizes:
            l, r = pairs[size]
            precisions = a.precision.split(",")
            torch_side = TorchSide(weights, l, r, threads, a.warmup, a.device)
            rust_sides = {p: RustSide(binary, weights, l, r, threads, a.warmup, p, a.device) for p in precisions}
            torch_runs, rust_runs = [], {p: [] for p in precisions}
            flops = torch_side.flops()
            ort_side = OrtSide(onnx_export(a.config, weights, size, l, r), threads, a.warmup) if a.ort else None
            ort_runs = []
            for _ in range(a.repeats):  # taking turns
                torch_runs.append(torch_side.run())
                if ort_side:
                    ort_runs.append(ort_side.run())
                for p in precisions:
                    rust_runs[p].append(rust_sides[p].run())
            t = median(torch_runs)
            t["peak_mb"] = torch_side.close()
            results[f"{threads}t-{size[0]}x{size[1]}"] = {"torch": t, "torch_runs": torch_runs, "flops": flops,
                                                         "fma_peak_gflops": peak}
            if ort_side:
                o = median(ort_runs)
                o["peak_mb"] = ort_side.close()
                results[f"{threads}t-{size[0]}x{size[1]}"]["ort"] = o
                results[f"{threads}t-{size[0]}x{size[1]}"]["ort_runs"] = ort_runs
            for precision in precisions:
                rs = median(rust_runs[precision])
                rs["peak_mb"] = rust_sides[precision].peak_kb / 1024
                results[f"{threads}t-{size[0]}x{size[1]}"][f"rust-{precision}"] = rs
                results[f"{threads}t-{size[0]}x{size[1]}"][f"rust-{precision}_runs"] = rust_runs[precision]
                for k in ("encoders", "stage1", "stage2", "total"):
                    rate = flops[k] / 1e9 / rs[k]
                    print(f"{threads:>7} {size[0]}x{size[1]:<5} {precision:>5} {k:>9} {t[k]:9.2f} {rs[k]:9.2f} {rs[k] / t[k]:10.2f}"
                          f" {flops[k] / 1e9:8.1f} {rate:9.1f} {100 * rate / peak:6.1f}")
                print(f"{threads:>7} {size[0]}x{size[1]:<5} {precision:>5} {'peak MB':>9} {t['peak_mb']:9.0f} {rs['peak_mb']:9.0f} "
                      f"{rs['peak_mb'] / t['peak_mb']:10.2f}", flush=True)
                if ort_side:
                    print(f"{threads:>7} {size[0]}x{size[1]:<5} {precision:>5} {'ORT':>9} {o['total']:9.2f} {rs['total']:9.2f}"
                          f" {rs['total'] / o['total']:10.2f}  (rust/ORT, whole pass; ORT peak {o['peak_mb']:.0f} MB,"
                          f" ORT - reference max |diff| {o['max_abs_diff_px']:.2g} px)", flush=True)
    with open(os.path.join(OUT, "results.json"), "w") as f:
        json.dump(results, f, indent=1)


if __name__ == "__main__":
    main()
