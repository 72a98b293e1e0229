"""The whole StereoFlow graph. See weights-spec/README.md for the tensor names and taps."""
import torch
import torch.nn as nn
import torch.nn.functional as F

from . import ops
from .dit import StereoDiT
from .encoders import BasicEncoder, MultiBasicEncoder
from .frontend import DefomEncoder
from .stage1 import Stage1Volume, guidance_maps
from .update import MultiUpdateBlock, apply_zqr, make_zqr_convs


class Taps:
    """Collects named intermediate tensors (detached clones)."""

    def __init__(self):
        self.t = {}

    def __call__(self, name, x):
        assert name not in self.t, name
        self.t[name] = x.detach().clone().contiguous()


class StereoFlow(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        self.cfg = cfg
        mean = torch.tensor(cfg["norm_mean"]).view(1, 3, 1, 1) * 255.0
        std = torch.tensor(cfg["norm_std"]).view(1, 3, 1, 1) * 255.0
        self.register_buffer("mean", mean)
        self.register_buffer("std", std)
        dm = cfg["depth_model"]
        if dm is not None:
            self.defomencoder = DefomEncoder(dm)
        self.cnet = MultiBasicEncoder(cfg)
        self.fnet = BasicEncoder(cfg)
        hid, ctx = cfg["hidden_dims"], cfg["context_dims"]
        s1, s2 = cfg["stage1"], cfg["stage2"]
        # stage 2 (DEFOM names, top level)
        self.context_zqr_convs = make_zqr_convs(ctx, hid)
        cp2 = s2["corr_levels"] * (2 * s2["corr_radius"] + 1)
        self.update_block = MultiUpdateBlock(s2["gru_levels"], hid, cp2, s2, cfg["motion_encoder"])
        # stage 1
        self.stage1 = Stage1Volume(cfg)
        o = self.stage1_level_offset()
        n1 = s1["gru_levels"]
        self.stage1.context_zqr_convs = make_zqr_convs(ctx[o:o + n1], hid[o:o + n1])
        cp1 = s1["corr_levels"] * (2 * s1["corr_radius"] + 1) * (s1["volume_dim"] + 1)
        self.stage1.update_block = MultiUpdateBlock(n1, hid[o:o + n1], cp1, s1,
                                                    cfg["motion_encoder"])
        self.dit1 = StereoDiT(cfg, 0, cp1)
        self.dit2 = StereoDiT(cfg, 1, cp2)

    def stage1_level_offset(self):
        # cnet levels are 1/4, 1/8, 1/16; stage 1 starts at its own scale.
        return {4: 0, 8: 1, 16: 2}[self.cfg["stage1"]["scale"]]

    # ------------------------------------------------------------------
    def sample_noise(self, shape, generator=None, seed=None):
        """stage-1 noise then stage-2 noise.

        With `seed` (inference; the engine's --seed): numpy's legacy
        RandomState(seed).standard_normal(shape) as float32 for stage 1, then the
        same stream continued for stage 2 -- the Rust engine reproduces this bit
        for bit. Otherwise (training) torch.randn(shape, generator=generator)."""
        if seed is not None:
            import numpy as np
            rs = np.random.RandomState(seed)
            n1 = rs.standard_normal(shape).astype(np.float32)
            n2 = rs.standard_normal(shape).astype(np.float32)
            return {"stage1": torch.from_numpy(n1), "stage2": torch.from_numpy(n2)}
        return {"stage1": torch.randn(shape, generator=generator),
                "stage2": torch.randn(shape, generator=generator)}

    def dit_inputs(self, lookup, scale, img_l, img_r, x):
        """StereoDiT conditioning at the disparity x: C = lookup(avgpool_s(x)/s) at the stage
        resolution (not yet upsampled) and U = |I_l - warp(I_r, x)| (with dit.photometric
        "lk", followed by ops.lk_features' step and confidence)."""
        cost = lookup(F.avg_pool2d(x, scale, scale) / scale)
        return cost, ops.photometric_features(self.cfg, img_l, img_r, x)

    def run_sampler(self, dit, prior, lookup, scale, img_l, img_r, eps, steps, tap, prefix):
        """Transition Flow Matching Euler sampler.
        x = prior + sigma_max * eps; for k in 0..N-1: t = k/N,
        C = nearest_up(lookup(avgpool_s(x)/s), s), U = ops.photometric_features at x (the
        paper's |I_l - warp(I_r, x)|, or with "lk" also the LK step and confidence),
        x += v(x,t,C,U)/N."""
        sm = self.cfg["sampler"]
        x = prior + sm["sigma_max"] * eps
        if tap:
            tap(prefix + "x0", x)
        for k in range(steps):
            t = k / steps
            cost, unc = self.dit_inputs(lookup, scale, img_l, img_r, x)
            v = dit(x, t, ops.nearest_up(cost, scale), unc, tap=tap,
                    prefix=prefix + "step%d." % k)
            x = x + v / steps
            if tap:
                tap(prefix + "step%d.cost" % k, cost)
                tap(prefix + "step%d.unc" % k, unc)
                tap(prefix + "step%d.v" % k, v)
                tap(prefix + "step%d.x" % k, x)
        if tap:
            tap(prefix + "out", x)
        return x

    def run_gru(self, block, net, zqr, lookup, disp, iters, scale, clip, tap, prefix,
                all_masks=False):
        preds = []
        mask = None
        for it in range(iters):
            corr = lookup(disp)
            last = it == iters - 1
            net, delta, mask = block(net, zqr, corr, disp, want_mask=last or all_masks)
            if clip is not None:
                delta = delta.clamp(-clip, clip)
            disp = disp + delta
            if tap:
                tap(prefix + "iter%d.disp" % it, disp)
                tap(prefix + "iter%d.net" % it, net[0])
            if all_masks:
                preds.append(ops.convex_upsample(disp, mask, scale))
        if tap:
            tap(prefix + "mask", mask)
        prior = ops.convex_upsample(disp, mask, scale)
        if tap:
            tap(prefix + "prior", prior)
        return disp, prior, preds

    # ------------------------------------------------------------------
    def features(self, left, right, tap=None):
        cfg = self.cfg
        if left.shape[1] == 1:
            left = left.repeat(1, 3, 1, 1)
        if right.shape[1] == 1:
            right = right.repeat(1, 3, 1, 1)
        H, W = left.shape[-2:]
        lp, pads = ops.pad_image(left, cfg["pad_multiple"])
        rp, _ = ops.pad_image(right, cfg["pad_multiple"])
        if tap:
            tap("pad.left", lp)
            tap("pad.right", rp)
        nl = (lp - self.mean) / self.std
        nr = (rp - self.mean) / self.std
        dfeats = None
        if cfg["depth_model"] is not None:
            dfeats = self.defomencoder(nl, nr, tap=tap)
        net, inp, cfeats = self.cnet(nl, dfeats, tap=tap)
        fl, fr = self.fnet(nl, nr, dfeats["path1"] if dfeats is not None else None, tap=tap)
        return dict(lp=lp, rp=rp, pads=pads, dfeats=dfeats, net=net, inp=inp, cfeats=cfeats,
                    fl=fl, fr=fr, size=(H, W))

    def forward(self, left, right, noise=None, generator=None, iters=None, steps=None,
                tap=None, seed=None):
        """left/right: (B, 3 or 1, H, W) in 0..255. noise: {"stage1", "stage2"} at padded
        full resolution (B,1,Hp,Wp), or drawn from `seed` (numpy, reproducible in Rust) or
        `generator` (torch). Returns the cropped disparity."""
        cfg = self.cfg
        iters = iters or cfg["iters"]
        steps = steps or cfg["sampler"]["steps"]
        s1, s2 = cfg["stage1"], cfg["stage2"]
        f = self.features(left, right, tap=tap)
        lp, rp = f["lp"], f["rp"]
        B, _, Hp, Wp = lp.shape
        if noise is None:
            noise = self.sample_noise((B, 1, Hp, Wp), generator, seed)
        noise = {k: v.to(lp.device) for k, v in noise.items()}  # drawn on the CPU
        if tap:
            tap("noise.stage1", noise["stage1"])
            tap("noise.stage2", noise["stage2"])
        # ---- stage 1
        guide = guidance_maps(cfg, f["dfeats"], f["cfeats"])
        ml, mr, gev, init = self.stage1(f["fl"], f["fr"], guide, tap=tap)
        o = self.stage1_level_offset()
        n1 = s1["gru_levels"]
        zqr1 = apply_zqr(self.stage1.context_zqr_convs, f["inp"][o:o + n1])
        look1 = ops.GeoLookup(gev, ml, mr, s1["corr_radius"], s1["corr_levels"])
        clip1 = (2 ** (s1["corr_levels"] - 1)) * s1["corr_radius"] if s1["clip_update"] else None
        _, prior1, _ = self.run_gru(self.stage1.update_block, f["net"][o:o + n1], zqr1, look1,
                                    init, iters[0], s1["scale"], clip1, tap, "stage1.")
        x1 = self.run_sampler(self.dit1, prior1, look1, s1["scale"], lp, rp, noise["stage1"],
                              steps, tap, "dit1.")
        # ---- stage 2
        sc2 = s2["scale"]
        d2 = F.avg_pool2d(x1, sc2, sc2) / sc2
        if tap:
            tap("stage2.init_disp", d2)
        n2 = s2["gru_levels"]
        zqr2 = apply_zqr(self.context_zqr_convs, f["inp"][:n2])
        look2 = ops.CorrLookup(f["fl"], f["fr"], s2["corr_radius"], s2["corr_levels"])
        clip2 = (2 ** (s2["corr_levels"] - 1)) * s2["corr_radius"] if s2["clip_update"] else None
        _, prior2, _ = self.run_gru(self.update_block, f["net"][:n2], zqr2, look2, d2, iters[1],
                                    sc2, clip2, tap, "stage2.")
        x2 = self.run_sampler(self.dit2, prior2, look2, sc2, lp, rp, noise["stage2"], steps,
                              tap, "dit2.")
        out = ops.crop(x2, f["pads"])
        if tap:
            tap("final", out)
        return out


def build_model(cfg):
    return StereoFlow(cfg)
