"""Write the committed test fixtures under tests/fixtures/ (deterministic: running it twice gives
byte-identical files).

    python scripts/make_fixtures.py            # everything
    python scripts/make_fixtures.py --no-moto  # skip the Motorcycle end-to-end case

Files (see weights-spec/README.md, "Fixtures"):
  <cfg>.weights.safetensors   inference tensors of the manifest, metadata["config"] = config JSON
  <cfg>.case.safetensors      left, right, noise.*, every named intermediate
  motorcycle.tiny.case.safetensors   noise + stage outputs + final on the real 741x500 pair
  convert/tiny*.pth           PyTorch checkpoints for the Rust converter tests
"""
import argparse
import hashlib
import json
import os
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))

from scripts.reference.config import config_json, load_config  # noqa: E402
from scripts.reference.init import fixture_init_  # noqa: E402
from scripts.reference.manifest import tensor_role  # noqa: E402
from scripts.reference.model import StereoFlow, Taps  # noqa: E402
from scripts.reference.ops import pad_amounts  # noqa: E402
from scripts.reference.sfio import read_png, save_safetensors  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
OUT = os.path.join(ROOT, "tests", "fixtures")
# the repository's copy of ../shared/data/middlebury2014-motorcycle-quarter
MOTO = os.path.join(ROOT, "tests", "data", "motorcycle")
MOTO_NOISE_SEED = 2024

# name -> (weight seed, input seed, (H, W)); sizes are not multiples of 64 and pad unevenly
CASES = {
    "stereoflow-tiny": (0, 100, (59, 91)),
    "stereoflow-tiny-vit": (1, 101, (61, 77)),
    # tiny with dit.photometric = "lk" (the StereoDiT's LK photometric input and skip path)
    "stereoflow-tiny-lk": (2, 102, (57, 83)),
}
ITERS = [2, 2]
CASE_EXCLUDE = ("stage1.mask", "stage2.mask")
STEPS = 2


def make_model(name, seed):
    cfg = load_config(name)
    torch.manual_seed(seed)
    model = StereoFlow(cfg)
    fixture_init_(model, seed)
    return cfg, model.eval()


def inference_state(model):
    return {k: v for k, v in model.state_dict().items() if tensor_role(k) == "inference"}


def random_pair(seed, H, W):
    """Integer-valued images in 0..255: a random texture and a copy shifted right by 3 px
    (right(x) = left(x + 3)), plus a little independent noise."""
    g = torch.Generator().manual_seed(seed)
    base = torch.floor(torch.rand(1, 3, H, W + 3, generator=g) * 256).clamp(0, 255)
    left = base[..., :W].clone()
    right = base[..., 3:W + 3].clone()
    right = (right + torch.floor(torch.rand(1, 3, H, W, generator=g) * 9) - 4).clamp(0, 255)
    return left, right


def write_case(name):
    wseed, iseed, (H, W) = CASES[name]
    cfg, model = make_model(name, wseed)
    save_safetensors(os.path.join(OUT, name + ".weights.safetensors"), inference_state(model),
                     {"config": config_json(cfg), "format": "stereoflow-weights/1",
                      "seed": str(wseed)})
    left, right = random_pair(iseed, H, W)
    tap = Taps()
    with torch.no_grad():
        out = model(left, right, seed=iseed + 1, iters=ITERS, steps=STEPS, tap=tap)
    # the convex-upsampling masks are large and fully determined by the GRU state: the reference
    # taps them ("stage1.mask", "stage2.mask") but the committed cases leave them out.
    tensors = {k: v for k, v in tap.t.items() if k not in CASE_EXCLUDE}
    tensors["left"] = left
    tensors["right"] = right
    assert out.shape[-2:] == (H, W)
    pads = pad_amounts(H, W, cfg["pad_multiple"])
    meta = {"config": name, "iters": json.dumps(ITERS), "steps": str(STEPS),
            "height": str(H), "width": str(W), "pads_tblr": json.dumps(list(pads)),
            "times": json.dumps([k / STEPS for k in range(STEPS)]),
            "input_seed": str(iseed), "weight_seed": str(wseed), "noise_seed": str(iseed + 1)}
    save_safetensors(os.path.join(OUT, name + ".case.safetensors"), tensors, meta)
    return cfg, model


def write_convert(model):
    d = os.path.join(OUT, "convert")
    os.makedirs(d, exist_ok=True)
    sd = {k: v.clone() for k, v in sorted(model.state_dict().items())}
    full = {"module." + k: v for k, v in sd.items()}
    torch.save({"model": full}, os.path.join(d, "tiny.pth"))
    missing = dict(full)
    del missing["module.fnet.conv2.weight"]
    torch.save({"model": missing}, os.path.join(d, "tiny_missing.pth"))
    bad = dict(full)
    w = bad["module.stage1.classifier.weight"]
    bad["module.stage1.classifier.weight"] = torch.zeros(w.shape[0], w.shape[1], 3, 3, 2)
    torch.save({"model": bad}, os.path.join(d, "tiny_badshape.pth"))
    torch.save(sd, os.path.join(d, "tiny_bare.pth"))


def write_moto(model, cfg):
    import numpy as np
    l = read_png(os.path.join(MOTO, "im0.png"))
    r = read_png(os.path.join(MOTO, "im1.png"))
    left = torch.from_numpy(l.astype(np.float32)).permute(2, 0, 1)[None, :3].contiguous()
    right = torch.from_numpy(r.astype(np.float32)).permute(2, 0, 1)[None, :3].contiguous()
    H, W = left.shape[-2:]
    tap = Taps()
    iters = cfg["iters"]
    steps = cfg["sampler"]["steps"]
    with torch.no_grad():
        out = model(left, right, seed=MOTO_NOISE_SEED, iters=iters, steps=steps, tap=tap)
    assert out.shape[-2:] == (H, W)
    # The noise is not stored: the engine draws it from the seed (numpy's RandomState).
    keep = ["stage1.init_disp", "stage1.iter%d.disp" % (iters[0] - 1),
            "stage2.init_disp", "stage2.iter%d.disp" % (iters[1] - 1), "final"]
    tensors = {k: tap.t[k] for k in keep}
    img_hash = hashlib.sha256(l.tobytes() + r.tobytes()).hexdigest()
    meta = {"config": cfg["name"], "weights": "stereoflow-tiny.weights.safetensors",
            "iters": json.dumps(iters), "steps": str(steps), "height": str(H), "width": str(W),
            "pads_tblr": json.dumps(list(pad_amounts(H, W, cfg["pad_multiple"]))),
            "images": "tests/data/motorcycle/im0.png, im1.png",
            "images_sha256_rgb": img_hash, "noise_seed": str(MOTO_NOISE_SEED),
            "noise": "numpy RandomState(noise_seed).standard_normal((1,1,Hp,Wp)) as float32: "
                     "stage 1, then the same stream for stage 2"}
    save_safetensors(os.path.join(OUT, "motorcycle.tiny.case.safetensors"), tensors, meta)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-moto", action="store_true")
    ap.add_argument("--out", default=None, help="output folder (default tests/fixtures)")
    a = ap.parse_args()
    global OUT
    if a.out:
        OUT = os.path.abspath(a.out)
    torch.set_num_threads(1)
    torch.use_deterministic_algorithms(True)
    os.makedirs(OUT, exist_ok=True)
    cfg_t, tiny = write_case("stereoflow-tiny")
    write_case("stereoflow-tiny-vit")
    write_case("stereoflow-tiny-lk")
    write_convert(tiny)
    if not a.no_moto:
        write_moto(tiny, cfg_t)
    for root, _, files in sorted(os.walk(OUT)):
        for f in sorted(files):
            p = os.path.join(root, f)
            if f.endswith((".safetensors", ".pth")):
                print("%8d  %s" % (os.path.getsize(p), os.path.relpath(p, ROOT)))


if __name__ == "__main__":
    main()
