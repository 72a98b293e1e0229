#!/usr/bin/env python3
"""Exports the EMA weights of a training checkpoint (runs/NAME/ckpt.pt, or any ckpt_*.pt)
as the f16 safetensors file the engine loads (inference tensors of the manifest, config
JSON in the metadata), e.g. the shipped default model:

  .venv-ref/bin/python scripts/train/export_weights.py runs/tiny-v4/ckpt.pt weights/stereoflow-tiny.safetensors
"""
import os
import sys

import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))
from scripts.train.train import export_f16  # noqa: E402


def main():
    if len(sys.argv) != 3:
        raise SystemExit(__doc__)
    src, dst = sys.argv[1:]
    ck = torch.load(src, map_location="cpu", weights_only=False)
    st = ck.get("state", {})
    meta = {"source": os.path.basename(src), "step": str(st.get("step", "")), "phase": str(st.get("phase", ""))}
    export_f16(ck["ema"]["state"], ck["config"], dst, meta)
    print(f"wrote {dst} (step {meta['step']}, phase {meta['phase']})")


if __name__ == "__main__":
    main()
