"""The committed fixtures agree with the reference, and regenerating them is byte-identical."""
import filecmp
import json
import os
import subprocess
import sys

import pytest
import torch

from scripts.reference.config import REPO_ROOT, load_config
from scripts.reference.manifest import manifest
from scripts.reference.model import StereoFlow, Taps
from scripts.reference.sfio import load_safetensors

FIX = os.path.join(REPO_ROOT, "tests", "fixtures")


@pytest.mark.parametrize("name", ["stereoflow-tiny", "stereoflow-tiny-vit"])
def test_committed_case_matches_reference(name):
    wpath = os.path.join(FIX, name + ".weights.safetensors")
    if not os.path.exists(wpath):
        pytest.skip("fixtures not generated")
    w, wm = load_safetensors(wpath)
    cfg = json.loads(wm["config"])
    assert cfg == load_config(name)
    inf = {e["name"]: e for e in manifest(cfg)["tensors"] if e["role"] == "inference"}
    assert set(w) == set(inf)
    for k, e in inf.items():
        assert list(w[k].shape) == e["shape"], k
    m = StereoFlow(cfg).eval()
    missing, unexpected = m.load_state_dict(w, strict=False)
    assert not unexpected and all(k.endswith("num_batches_tracked") or ".repa_projector." in k
                                  or k.endswith("mask_token") for k in missing)
    case, meta = load_safetensors(os.path.join(FIX, name + ".case.safetensors"))
    tap = Taps()
    with torch.no_grad():
        m(case["left"], case["right"], noise={"stage1": case["noise.stage1"],
                                              "stage2": case["noise.stage2"]},
          iters=json.loads(meta["iters"]), steps=int(meta["steps"]), tap=tap)
    for k, v in tap.t.items():
        if k.endswith(".mask"):
            assert k not in case
            continue
        assert k in case, k
        assert torch.allclose(v, case[k], atol=1e-4, rtol=1e-4), k


def test_regenerating_is_byte_identical(tmp_path):
    script = os.path.join(REPO_ROOT, "scripts", "fixtures", "make_fixtures.py")
    a, b = tmp_path / "a", tmp_path / "b"
    for out in (a, b):
        subprocess.run([sys.executable, script, "--no-moto", "--out", str(out)], check=True,
                       capture_output=True)
    files = sorted(p.relative_to(a) for p in a.rglob("*") if p.is_file())
    assert files
    for f in files:
        assert filecmp.cmp(a / f, b / f, shallow=False), f
