"""Exports the PyTorch reference to ONNX for one input size, the sampler's noise as inputs,
and checks ONNX Runtime's output against the reference's on the same input.

  .venv-ref/bin/python -m scripts.reference.export_onnx WEIGHTS.safetensors OUT.onnx \
      --size 741x500 [--left L.png --right R.png] [--seed 0]

Inputs of the graph: left, right (1, 3, H, W) float32 in 0..255; noise1, noise2 (1, 1, Hp,
Wp), the stage-1 and stage-2 sampler noise at the padded size (`StereoFlow.sample_noise`;
the engine's --seed draws the same). Output: disparity (1, 1, H, W). The graph is exported
for the given size only (the padding and the cost volumes' shapes are fixed in it).
Exporter: torch.onnx's dynamo exporter, opset 18. Where the reference had an op ONNX
Runtime cannot run, the reference itself was changed to one both run alike (box_mean in
float64: a summed-area table instead of AveragePool). Writes OUT.onnx and OUT.npz (the
inputs used and the reference's output) and prints the largest |ORT - reference|.
Needs torch, onnx, onnxscript, onnxruntime.
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import torch

ROOT = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
sys.path.insert(0, ROOT)
from scripts.reference import ops  # noqa: E402
from scripts.reference.model import StereoFlow  # noqa: E402
from scripts.reference.sfio import load_safetensors, read_png  # noqa: E402


class WithNoise(torch.nn.Module):
    """The reference with its sampler noise as graph inputs."""

    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, left, right, noise1, noise2):
        return self.model(left, right, noise={"stage1": noise1, "stage2": noise2})


def load(weights):
    tensors, meta = load_safetensors(weights)
    model = StereoFlow(json.loads(meta["config"])).eval()
    model.load_state_dict({k: v.float() for k, v in tensors.items()}, strict=False)
    return model


def inputs(model, size, left, right, seed):
    w, h = size
    if left:
        img = lambda p: torch.from_numpy(read_png(p)[..., :3].astype("float32")).permute(2, 0, 1)[None].contiguous()
        l, r = img(left), img(right)
        if l.shape[-2:] != (h, w):
            raise SystemExit(f"{left}: {l.shape[-1]}x{l.shape[-2]}, not --size {w}x{h}")
    else:
        g = torch.Generator().manual_seed(seed)
        l = torch.rand(1, 3, h, w, generator=g) * 255
        r = torch.rand(1, 3, h, w, generator=g) * 255
    hp, wp = ops.pad_image(l, model.cfg["pad_multiple"])[0].shape[-2:]
    noise = model.sample_noise((1, 1, hp, wp), seed=seed)
    return l, r, noise["stage1"], noise["stage2"]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("weights")
    ap.add_argument("out")
    ap.add_argument("--size", required=True, help="WIDTHxHEIGHT")
    ap.add_argument("--left")
    ap.add_argument("--right")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    size = tuple(int(v) for v in a.size.split("x"))
    model = load(a.weights)
    wrapped = WithNoise(model).eval()
    args = inputs(model, size, a.left, a.right, a.seed)
    with torch.no_grad():
        ref = wrapped(*args)
    t = time.time()
    tmp = a.out + ".tmp"
    # One file (weights inside, never near ONNX's 2 GB limit here), renamed into place whole.
    torch.onnx.export(wrapped, args, tmp, dynamo=True, opset_version=18, external_data=False,
                      input_names=["left", "right", "noise1", "noise2"], output_names=["disparity"])
    os.replace(tmp, a.out)
    export_s = time.time() - t
    import onnxruntime as ort
    graph = ort.InferenceSession(a.out, providers=["CPUExecutionProvider"])
    feed = dict(zip(["left", "right", "noise1", "noise2"], (x.numpy() for x in args)))
    out = graph.run(None, feed)[0]
    np.savez(os.path.splitext(a.out)[0] + ".npz", reference=ref.numpy(), **feed)
    diff = float(np.abs(out - ref.numpy()).max())
    print(json.dumps({"onnx": a.out, "export_s": round(export_s, 1), "max_abs_diff_px": diff,
                      "mean_abs_diff_px": float(np.abs(out - ref.numpy()).mean())}))


if __name__ == "__main__":
    main()
