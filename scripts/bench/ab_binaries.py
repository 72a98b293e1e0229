#!/usr/bin/env python3
"""Two builds of the engine on the same pair, taking turns: which is faster, by how much,
and how far their disparities are apart.

  python3 scripts/bench/ab_binaries.py OLD_BIN NEW_BIN [--pairs 5] [--threads 2] \
      [--left L.png --right R.png] [-- EXTRA INFER ARGS]

Each pair of runs is `BIN --threads T infer L R -o DIR --timings EXTRA` with OLD first in
odd pairs and NEW first in even ones, so a drift in the machine's speed (this project's VMs
vary by 2x within an hour) reaches both alike. Prints per build the median wall time, CPU
time (user + system, from the child's rusage) and peak memory (the binary's own line), the
median of the per-pair NEW / OLD ratios, in how many pairs NEW was faster, and the largest
and mean |difference| between the two builds' first PFM outputs. Needs python3 only (stdlib);
the default pair is tests/data/motorcycle.
"""
import argparse
import os
import re
import resource
import statistics
import struct
import subprocess
import sys
import tempfile
import time

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))


def read_pfm(path):
    """A one-channel PFM's values (rows in file order: only compared with each other)."""
    with open(path, "rb") as f:
        if f.readline().strip() != b"Pf":
            raise SystemExit(f"{path}: not a one-channel PFM")
        w, h = map(int, f.readline().split())
        scale = float(f.readline())
        data = f.read(4 * w * h)
    if len(data) != 4 * w * h:
        raise SystemExit(f"{path}: truncated ({len(data)} of {4 * w * h} bytes)")
    return struct.unpack(("<" if scale < 0 else ">") + f"{w * h}f", data)


def run(binary, args, out_dir):
    """One run: (wall s, cpu s, peak MB from the binary's line)."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    start = time.perf_counter()
    p = subprocess.run([binary, *args[0], "-o", out_dir, *args[1]],
                       capture_output=True, text=True)
    wall = time.perf_counter() - start
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if p.returncode != 0:
        raise SystemExit(f"{binary} failed (exit {p.returncode}):\n{p.stderr[-2000:]}")
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    m = re.search(r"peak memory ([0-9.]+) MB", p.stdout + p.stderr)
    return wall, cpu, float(m.group(1)) if m else float("nan")


def first_pfm(folder):
    names = sorted(n for n in os.listdir(folder) if n.endswith(".pfm"))
    if not names:
        raise SystemExit(f"{folder}: no PFM written (is pfm among the formats?)")
    return os.path.join(folder, names[0])


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("old")
    ap.add_argument("new")
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--left", default=os.path.join(ROOT, "tests/data/motorcycle/im0.png"))
    ap.add_argument("--right", default=os.path.join(ROOT, "tests/data/motorcycle/im1.png"))
    argv = sys.argv[1:]
    cut = argv.index("--") if "--" in argv else len(argv)
    a = ap.parse_args(argv[:cut])
    extra = argv[cut + 1:]  # more `infer` arguments for both builds
    if a.pairs < 1:
        raise SystemExit("--pairs must be at least 1")
    args = (["--threads", str(a.threads), "infer", a.left, a.right], ["--timings", *extra])
    builds = {"old": a.old, "new": a.new}
    results = {"old": [], "new": []}
    with tempfile.TemporaryDirectory() as tmp:
        dirs = {k: os.path.join(tmp, k) for k in builds}
        for i in range(a.pairs):
            order = ["old", "new"] if i % 2 == 0 else ["new", "old"]
            for k in order:
                results[k].append(run(builds[k], args, dirs[k]))
            print(f"pair {i + 1}: old {results['old'][-1][0]:.2f} s, new {results['new'][-1][0]:.2f} s",
                  file=sys.stderr)
        old_v, new_v = (read_pfm(first_pfm(dirs[k])) for k in ("old", "new"))
    if len(old_v) != len(new_v):
        raise SystemExit("the two builds wrote disparities of different sizes")
    # Missing values (NaN) must be missing in both; one missing and one not is infinitely apart.
    diffs = [0.0 if x != x and y != y else abs(x - y) if x == x and y == y else float("inf")
             for x, y in zip(old_v, new_v)]
    med = lambda k, j: statistics.median(r[j] for r in results[k])
    ratios = [n[0] / o[0] for o, n in zip(results["old"], results["new"])]
    wins = sum(n[0] < o[0] for o, n in zip(results["old"], results["new"]))
    print(f"{a.pairs} alternating pairs, {a.threads} threads, {os.path.basename(a.left)}")
    print(f"{'build':<5} {'wall s':>8} {'cpu s':>8} {'peak MB':>9}")
    for k in ("old", "new"):
        print(f"{k:<5} {med(k, 0):8.2f} {med(k, 1):8.2f} {med(k, 2):9.1f}")
    print(f"new / old: wall {med('new', 0) / med('old', 0):.3f} (medians), "
          f"{statistics.median(ratios):.3f} (median of the pairs' ratios); "
          f"cpu {med('new', 1) / med('old', 1):.3f}; new faster in {wins} of {a.pairs} pairs")
    print(f"disparity |new - old|: max {max(diffs):.3g} px, mean {sum(diffs) / len(diffs):.3g} px")


if __name__ == "__main__":
    main()
