import math
import os

import pytest
import torch
import torch.nn.functional as F

from scripts.reference import ops
from scripts.reference.config import REPO_ROOT, list_configs, load_config
from scripts.reference.manifest import MANIFEST_DIR, manifest_text
from scripts.reference.model import StereoFlow, Taps
from scripts.reference.stage1 import guidance_maps
from scripts.reference.update import apply_zqr

SIZES = [(59, 91), (130, 200)]


def expected_shapes(cfg, H, W, iters, steps):
    Hp, Wp = H + (-H) % 64, W + (-W) % 64
    s1, s2, d = cfg["stage1"], cfg["stage2"], cfg["dit"]
    hid = cfg["hidden_dims"]
    D = cfg["max_disp"] // 8
    cp1 = s1["corr_levels"] * (2 * s1["corr_radius"] + 1) * (s1["volume_dim"] + 1)
    cp2 = s2["corr_levels"] * (2 * s2["corr_radius"] + 1)
    L = (Hp // 16) * (Wp // 16)
    e = {"pad.left": (1, 3, Hp, Wp), "pad.right": (1, 3, Hp, Wp), "final": (1, 1, H, W),
         "noise.stage1": (1, 1, Hp, Wp), "noise.stage2": (1, 1, Hp, Wp)}
    dm = cfg["depth_model"]
    if dm:
        gh, gw = Hp // 16, Wp // 16
        e["vit.input"] = (2, 3, 14 * gh, 14 * gw)
        e["vit.tokens"] = (2, gh * gw + 1, dm["embed_dim"])
        for i in dm["intermediate_layers"]:
            e["vit.block%d" % i] = (2, dm["embed_dim"], gh, gw)
        f = dm["dpt_features"]
        for k, s in (("l1", 4), ("l2", 8), ("l3", 16), ("l4", 32)):
            e["dpt." + k] = (1, f, Hp // s, Wp // s)
        e["dpt.path1"] = (2, f, Hp // 4, Wp // 4)
    enc = cfg["encoder"]
    for i, s in enumerate((4, 8, 16)):
        e["cnet.net%d" % s] = (1, hid[i], Hp // s, Wp // s)
        e["cnet.inp%d" % s] = (1, cfg["context_dims"][i], Hp // s, Wp // s)
        e["cnet.feat%d" % s] = (1, enc["layer_dims"][2] if s == 4 else enc["level_dim"],
                                Hp // s, Wp // s)
    e["fnet.fmap_l"] = e["fnet.fmap_r"] = (1, enc["fnet_dim"], Hp // 4, Wp // 4)
    h8, w8, h4, w4 = Hp // 8, Wp // 8, Hp // 4, Wp // 4
    e["stage1.match_l"] = e["stage1.match_r"] = (1, s1["match_dim"], h8, w8)
    e["stage1.volume"] = (1, s1["groups"] + 2 * s1["concat_dim"], D, h8, w8)
    e["stage1.gev"] = (1, s1["volume_dim"], D, h8, w8)
    e["stage1.init_disp"] = (1, 1, h8, w8)
    e["stage1.mask"] = (1, 9 * 64, h8, w8)
    e["stage2.mask"] = (1, 9 * 16, h4, w4)
    e["stage2.init_disp"] = (1, 1, h4, w4)
    for it in range(iters[0]):
        e["stage1.iter%d.disp" % it] = (1, 1, h8, w8)
        e["stage1.iter%d.net" % it] = (1, hid[1], h8, w8)
    for it in range(iters[1]):
        e["stage2.iter%d.disp" % it] = (1, 1, h4, w4)
        e["stage2.iter%d.net" % it] = (1, hid[0], h4, w4)
    for st, hw, cp in (("1", (h8, w8), cp1), ("2", (h4, w4), cp2)):
        e["stage%s.prior" % st] = (1, 1, Hp, Wp)
        p = "dit%s." % st
        e[p + "x0"] = e[p + "out"] = (1, 1, Hp, Wp)
        for k in range(steps):
            e[p + "step%d.z" % k] = (1, L, d["hidden"])
            e[p + "step%d.cost" % k] = (1, cp) + hw
            e[p + "step%d.unc" % k] = (1, ops.photometric_channels(cfg), Hp, Wp)
            for n in ("v", "x"):
                e[p + "step%d.%s" % (k, n)] = (1, 1, Hp, Wp)
    return e


@pytest.mark.parametrize("name", list_configs())
@pytest.mark.parametrize("size", SIZES)
def test_shapes_every_boundary(name, size):
    cfg = load_config(name)
    H, W = size
    iters, steps = [2, 1], 2
    small = name.startswith("stereoflow-tiny")
    dev = "cpu" if small else "meta"  # big configs: shape propagation only
    with torch.device(dev):
        m = StereoFlow(cfg).eval()
        l = torch.rand(1, 3, H, W) * 255
        r = torch.rand(1, 3, H, W) * 255
        Hp, Wp = H + (-H) % 64, W + (-W) % 64
        noise = {"stage1": torch.randn(1, 1, Hp, Wp), "stage2": torch.randn(1, 1, Hp, Wp)}
    tap = Taps()
    with torch.no_grad():
        out = m(l, r, noise=noise, iters=iters, steps=steps, tap=tap)
    exp = expected_shapes(cfg, H, W, iters, steps)
    got = {k: tuple(v.shape) for k, v in tap.t.items()}
    assert set(got) == set(exp), (set(got) ^ set(exp))
    for k in exp:
        assert got[k] == exp[k], (k, got[k], exp[k])
    assert tuple(out.shape) == (1, 1, H, W)
    if small:
        assert torch.isfinite(out).all()


def _tiny():
    from scripts.reference.init import fixture_init_
    cfg = load_config("stereoflow-tiny")
    m = StereoFlow(cfg)
    fixture_init_(m, 0)
    return cfg, m.eval()


@pytest.mark.parametrize("N", [1, 2, 3])
def test_sampler_equals_hand_written_euler(N):
    cfg, m = _tiny()
    g = torch.Generator().manual_seed(5)
    H, W = 59, 91
    l = torch.rand(1, 3, H, W, generator=g) * 255
    r = torch.rand(1, 3, H, W, generator=g) * 255
    noise = m.sample_noise((1, 1, 64, 128), g)
    tap = Taps()
    with torch.no_grad():
        m(l, r, noise=noise, iters=[2, 2], steps=N, tap=tap)
        t = tap.t
        # rebuild the stage-1 lookup and run N Euler updates by hand
        f = m.features(l, r)
        guide = guidance_maps(cfg, f["dfeats"], f["cfeats"])
        ml, mr, gev, _ = m.stage1(f["fl"], f["fr"], guide)
        look = ops.GeoLookup(gev, ml, mr, 4, 2)
        x = t["stage1.prior"] + cfg["sampler"]["sigma_max"] * noise["stage1"]
        for k in range(N):
            pooled = F.avg_pool2d(x, 8, 8) / 8
            c = ops.nearest_up(look(pooled), 8)
            u = ops.warp_uncertainty(f["lp"], f["rp"], x)
            v = m.dit1(x, k / N, c, u)
            x = x + (1.0 / N) * v
    assert torch.allclose(x, t["dit1.out"], atol=1e-5)
    assert torch.allclose(t["dit1.step%d.x" % (N - 1)], t["dit1.out"])
    # the stage-2 sampler starts from its prior and the stage-2 noise
    assert torch.allclose(t["dit2.x0"], t["stage2.prior"] + noise["stage2"], atol=1e-6)


def test_noise_from_generator_is_seeded():
    cfg, m = _tiny()
    l = torch.rand(1, 3, 40, 50) * 255
    with torch.no_grad():
        a = m(l, l, generator=torch.Generator().manual_seed(3), iters=[1, 1], steps=1)
        b = m(l, l, generator=torch.Generator().manual_seed(3), iters=[1, 1], steps=1)
        c = m(l, l, generator=torch.Generator().manual_seed(4), iters=[1, 1], steps=1)
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_grayscale_input():
    cfg, m = _tiny()
    l = torch.rand(1, 1, 40, 50) * 255
    with torch.no_grad():
        a = m(l, l, generator=torch.Generator().manual_seed(3), iters=[1, 1], steps=1)
        b = m(l.repeat(1, 3, 1, 1), l.repeat(1, 3, 1, 1),
              generator=torch.Generator().manual_seed(3), iters=[1, 1], steps=1)
    assert torch.equal(a, b)


def test_manifests_up_to_date():
    for name in list_configs():
        path = os.path.join(MANIFEST_DIR, name + ".json")
        assert os.path.exists(path), path
        assert open(path).read() == manifest_text(load_config(name)), name


def test_noise_from_seed_is_numpy_randomstate():
    """--seed noise: RandomState(seed).standard_normal, stage 1 then stage 2 (the Rust
    engine reproduces this stream bit for bit)."""
    import numpy as np
    cfg, m = _tiny()
    shape = (1, 1, 64, 128)
    n = m.sample_noise(shape, seed=11)
    rs = np.random.RandomState(11)
    assert np.array_equal(n["stage1"].numpy(), rs.standard_normal(shape).astype(np.float32))
    assert np.array_equal(n["stage2"].numpy(), rs.standard_normal(shape).astype(np.float32))
