"""Write a synthetic stereo dataset in the Middlebury 2014 layout the Rust evaluator reads.

    python -m scripts.train.synth.write --out DIR --count N --seed S --size 256x192 [--max-disp 64]

DIR/trainingF/<scene>/{im0.png, im1.png, disp0GT.pfm, mask0nocc.png, calib.txt} and
DIR/synth.json (generator parameters and texture source). Scene i is generate(seed, i), so
datasets with the same seed share their first scenes whatever --count is.
"""
import argparse
import json
import math
import os
import time

import numpy as np

from .io import write_pfm, write_png
from .scene import DEFAULTS, options, render, sample_scene

SPLIT = "trainingF"


def scene_name(i):
    return "synth%05d" % i


def calib_text(W, H, ndisp, f=None, baseline=100.0):
    f = f or float(W)
    cam = "[%.3f 0 %.3f; 0 %.3f %.3f; 0 0 1]" % (f, (W - 1) / 2, f, (H - 1) / 2)
    return ("cam0=%s\ncam1=%s\ndoffs=0\nbaseline=%.3f\nwidth=%d\nheight=%d\nndisp=%d\n"
            "isint=0\nvmin=0\nvmax=%d\ndyavg=0\ndymax=0\n") % (cam, cam, baseline, W, H,
                                                              ndisp, ndisp)


def write_scene(scene_dir, r, ndisp):
    os.makedirs(scene_dir, exist_ok=True)
    H, W = r["disp"].shape
    write_png(os.path.join(scene_dir, "im0.png"), np.round(r["left"]).astype(np.uint8))
    write_png(os.path.join(scene_dir, "im1.png"), np.round(r["right"]).astype(np.uint8))
    disp = np.where(np.isfinite(r["disp"]), r["disp"], np.inf).astype(np.float32)
    write_pfm(os.path.join(scene_dir, "disp0GT.pfm"), disp)
    write_png(os.path.join(scene_dir, "mask0nocc.png"),
              np.where(r["nocc"], 255, 128).astype(np.uint8))
    with open(os.path.join(scene_dir, "calib.txt"), "w") as f:
        f.write(calib_text(W, H, ndisp))


def write_dataset(out, count, seed, width=256, height=192, start=0, quiet=False, **cfg):
    cfg = dict(cfg, width=width, height=height)
    ndisp = int(math.ceil(cfg.get("max_disp", DEFAULTS["max_disp"]))) + 1
    root = os.path.join(out, SPLIT)
    os.makedirs(root, exist_ok=True)
    t0 = time.time()
    source = None
    for i in range(start, start + count):
        sc = sample_scene(seed, i, **cfg)
        source = sc["texture_source"]
        write_scene(os.path.join(root, scene_name(i)), render(sc), ndisp)
        if not quiet and (i - start + 1) % 50 == 0:
            print("%d/%d scenes (%.1f s)" % (i - start + 1, count, time.time() - t0), flush=True)
    meta = dict(generator="scripts.train.synth", seed=seed, start=start, count=count,
                params={k: (list(v) if isinstance(v, tuple) else v)
                        for k, v in options(cfg).items()},
                texture_source=source, layout="middlebury:" + SPLIT)
    with open(os.path.join(out, "synth.json"), "w") as f:
        json.dump(meta, f, indent=1, sort_keys=True)
        f.write("\n")
    return root


def parse_size(s):
    w, h = s.lower().split("x")
    return int(w), int(h)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", required=True)
    ap.add_argument("--count", type=int, required=True)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--start", type=int, default=0, help="first scene index")
    ap.add_argument("--size", default="256x192", help="WIDTHxHEIGHT")
    ap.add_argument("--max-disp", type=float, default=None,
                    help="largest disparity (default 64 * width / 256)")
    ap.add_argument("--no-photometric", action="store_true")
    ap.add_argument("--procedural-only", action="store_true")
    ap.add_argument("--profile", default="v1", help="scene profile (scene.PROFILES: v1, v2)")
    a = ap.parse_args(argv)
    W, H = parse_size(a.size)
    md = a.max_disp if a.max_disp is not None else 64.0 * W / 256.0
    root = write_dataset(a.out, a.count, a.seed, width=W, height=H, start=a.start,
                         max_disp=md, photometric=not a.no_photometric,
                         use_photos=not a.procedural_only, profile=a.profile)
    print("wrote %d scenes to %s" % (a.count, root))


if __name__ == "__main__":
    main()
