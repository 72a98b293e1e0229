"""Small, explicitly specified operations that the Rust engine must reproduce exactly.

Every function here is written out (no grid_sample, no hidden library semantics) so that
a port can follow it line by line.
"""
import math

import torch
import torch.nn.functional as F


# ---------------------------------------------------------------------------
# Padding and cropping
# ---------------------------------------------------------------------------

def pad_amounts(h, w, multiple):
    """Replicate padding to a multiple: (top, bottom, left, right).

    The odd pixel goes to the bottom / right: top = pad_h // 2, bottom = pad_h - top.
    """
    ph = (-h) % multiple
    pw = (-w) % multiple
    top, left = ph // 2, pw // 2
    return top, ph - top, left, pw - left


def pad_image(x, multiple):
    h, w = x.shape[-2:]
    t, b, l, r = pad_amounts(h, w, multiple)
    if t == b == l == r == 0:
        return x, (t, b, l, r)
    return F.pad(x, [l, r, t, b], mode="replicate"), (t, b, l, r)


def crop(x, pads):
    t, b, l, r = pads
    h, w = x.shape[-2:]
    return x[..., t:h - b, l:w - r]


# ---------------------------------------------------------------------------
# 1D linear sampling (grid_sample, align_corners=True, zeros padding, x only)
# ---------------------------------------------------------------------------

def sample1d(v, x):
    """Sample v (M, C, L) at fractional positions x (M, K) along the last axis.

    x is in index units (0 .. L-1). Two taps: i0 = floor(x), i1 = i0 + 1, weights (1-a, a)
    with a = x - i0; a tap outside [0, L-1] reads zero. Returns (M, C, K).
    """
    M, C, L = v.shape
    x0 = torch.floor(x)
    a = (x - x0).unsqueeze(1)  # (M, 1, K)
    i0 = x0.long()
    i1 = i0 + 1
    m0 = ((i0 >= 0) & (i0 <= L - 1)).to(v.dtype).unsqueeze(1)
    m1 = ((i1 >= 0) & (i1 <= L - 1)).to(v.dtype).unsqueeze(1)
    i0c = i0.clamp(0, L - 1).unsqueeze(1).expand(M, C, -1)
    i1c = i1.clamp(0, L - 1).unsqueeze(1).expand(M, C, -1)
    v0 = torch.gather(v, 2, i0c) * m0
    v1 = torch.gather(v, 2, i1c) * m1
    return (1.0 - a) * v0 + a * v1


def warp_right_to_left(img_r, disp):
    """warped(b, c, y, x) = img_r(b, c, y, x - disp(b, 0, y, x)), 1D linear, zero outside."""
    B, C, H, W = img_r.shape
    xs = torch.arange(W, dtype=img_r.dtype, device=img_r.device).view(1, 1, W)
    pos = (xs - disp[:, 0]).reshape(B * H, W)
    v = img_r.permute(0, 2, 1, 3).reshape(B * H, C, W)
    out = sample1d(v, pos)  # (B*H, C, W)
    return out.view(B, H, C, W).permute(0, 2, 1, 3)


def warp_uncertainty(img_l, img_r, disp):
    """U = mean over RGB of |I_l - warp(I_r, d)| with images in [0, 1] (inputs are 0..255)."""
    il = img_l / 255.0
    ir = img_r / 255.0
    return (il - warp_right_to_left(ir, disp)).abs().mean(dim=1, keepdim=True)


def box_mean(x, k):
    """Mean over the k x k window centred on each pixel (k odd), over the pixels inside the
    image only (zero padding, divided by the in-bounds count). A summed-area table (cumsum)
    rather than avg_pool2d: the lk features call it in float64, which ONNX Runtime's
    AveragePool does not take and its CumSum does, so the graph exports as it runs."""
    r = k // 2
    H, W = x.shape[-2], x.shape[-1]
    s = F.pad(x, (r + 1, r, r + 1, r)).cumsum(-2).cumsum(-1)
    win = s[..., k:, k:] - s[..., :-k, k:] - s[..., k:, :-k] + s[..., :-k, :-k]

    def count(n):  # in-bounds window length at each position along a side of n
        i = torch.arange(n, device=x.device)
        return ((i + r).clamp(max=n - 1) - (i - r).clamp(min=0) + 1).to(x.dtype)
    return win / (count(H)[:, None] * count(W)[None, :])


def local_normalize(img, k, floor):
    """(I - mean_k) / sqrt(var_k + floor^2) per channel, k x k windows (box_mean): what is
    left does not change with a gain or bias between the two views. The floor inside the
    root keeps flat regions (var ~ 0, where E[I^2] - mean^2 is all rounding) well
    conditioned."""
    m = box_mean(img, k)
    var = (box_mean(img * img, k) - m * m).clamp_min(0.0)
    return (img - m) / (var + floor * floor).sqrt()


# The "lk" photometric features (dit.photometric = "lk"): window, std floor, regulariser,
# step clamp in pixels.
LK_WINDOW = 7
LK_FLOOR = 0.02
LK_EPS = 1e-2
LK_CLAMP = 2.0


def lk_features(img_l, img_r, disp):
    """(B, 3, H, W): U (warp_uncertainty), then one Lucas-Kanade step along x on locally
    normalised images and its confidence. With n = local_normalize(I / 255, 7, 0.02),
    r = n_l - warp(n_r, d) and g = warp(n_r, d - 1/2) - warp(n_r, d + 1/2) (the right image's
    x-derivative where d reads it): a = box_mean_7(sum_c r g), b = box_mean_7(sum_c g g),
    step = clamp(-a / (b + 0.01), -2, 2) (the least-squares disparity change that makes the
    warped right image match the left one), conf = b / (b + 1). Step and confidence are
    computed in float64 and rounded once: in float32, E[I^2] - mean^2 in flat regions made
    the step uncertain by ~1e-4 px."""
    il, ir, d = img_l.double() / 255.0, img_r.double() / 255.0, disp.double()
    nl = local_normalize(il, LK_WINDOW, LK_FLOOR)
    nr = local_normalize(ir, LK_WINDOW, LK_FLOOR)
    r = nl - warp_right_to_left(nr, d)
    g = warp_right_to_left(nr, d - 0.5) - warp_right_to_left(nr, d + 0.5)
    a = box_mean((r * g).sum(dim=1, keepdim=True), LK_WINDOW)
    b = box_mean((g * g).sum(dim=1, keepdim=True), LK_WINDOW)
    step = (-a / (b + LK_EPS)).clamp(-LK_CLAMP, LK_CLAMP)
    lk = torch.cat([step, b / (b + 1.0)], dim=1).to(disp.dtype)
    return torch.cat([warp_uncertainty(img_l, img_r, disp), lk], dim=1)


def photometric_channels(cfg):
    """Channels of the StereoDiT's photometric input U for a config."""
    return {"abs": 1, "lk": 3}[cfg["dit"].get("photometric", "abs")]


def photometric_features(cfg, img_l, img_r, disp):
    """The StereoDiT's photometric input: U alone ("abs", the paper's) or lk_features."""
    if cfg["dit"].get("photometric", "abs") == "lk":
        return lk_features(img_l, img_r, disp)
    return warp_uncertainty(img_l, img_r, disp)


# ---------------------------------------------------------------------------
# Cost volumes
# ---------------------------------------------------------------------------

def groupwise_volume(fl, fr, maxdisp, groups):
    """(B, G, D, H, W): mean over each group's channels of fl(x) * fr(x - d), zero where x < d."""
    B, C, H, W = fl.shape
    cpg = C // groups
    vol = fl.new_zeros(B, groups, maxdisp, H, W)
    for d in range(maxdisp):
        if d >= W:
            break
        if d == 0:
            prod = fl * fr
            vol[:, :, 0] = prod.view(B, groups, cpg, H, W).mean(dim=2)
        else:
            prod = fl[..., d:] * fr[..., :-d]
            vol[:, :, d, :, d:] = prod.view(B, groups, cpg, H, W - d).mean(dim=2)
    return vol


def concat_volume(pl, pr, maxdisp):
    """(B, 2C, D, H, W): [pl(x); pr(x - d)], zero where x < d (both halves)."""
    B, C, H, W = pl.shape
    vol = pl.new_zeros(B, 2 * C, maxdisp, H, W)
    for d in range(maxdisp):
        if d >= W:
            break
        if d == 0:
            vol[:, :C, 0] = pl
            vol[:, C:, 0] = pr
        else:
            vol[:, :C, d, :, d:] = pl[..., d:]
            vol[:, C:, d, :, d:] = pr[..., :-d]
    return vol


def allpairs_corr(fl, fr):
    """(B, H, W, W'): sum_c fl(c, y, x) * fr(c, y, x') / sqrt(C)."""
    B, C, H, W = fl.shape
    corr = torch.einsum("bchx,bchy->bhxy", fl, fr)
    return corr / math.sqrt(C)


def pool_last(v):
    """1D average pooling, kernel 2 stride 2, along the last axis (floor)."""
    shp = v.shape
    L = shp[-1] // 2
    return v[..., : 2 * L].reshape(*shp[:-1], L, 2).mean(-1)


# ---------------------------------------------------------------------------
# Lookups
# ---------------------------------------------------------------------------

class GeoLookup:
    """Stage-1 lookup: GEV pyramid + all-pairs correlation pyramid, both 1D-pooled.

    For each level i (0..levels-1) and tap k in -r..r (ascending):
      GEV:  sample the GEV level i along D at  d / 2^i + k       -> C_gev * (2r+1) channels
      corr: sample the corr level i along x' at (x - d) / 2^i + k  -> (2r+1) channels
    Output channel order: for each level: [GEV (channel-major, tap-minor), corr taps].
    """

    def __init__(self, gev, fl, fr, radius, levels):
        B, C, D, H, W = gev.shape
        self.B, self.H, self.W, self.C = B, H, W, C
        self.radius, self.levels = radius, levels
        g = gev.permute(0, 3, 4, 1, 2).reshape(B * H * W, C, D)
        corr = allpairs_corr(fl, fr).reshape(B * H * W, 1, W)
        self.gev_pyr, self.corr_pyr = [g], [corr]
        for _ in range(levels - 1):
            g = pool_last(g)
            corr = pool_last(corr)
            self.gev_pyr.append(g)
            self.corr_pyr.append(corr)

    @property
    def channels(self):
        return self.levels * (2 * self.radius + 1) * (self.C + 1)

    def __call__(self, disp):
        B, H, W = self.B, self.H, self.W
        r = self.radius
        dx = torch.arange(-r, r + 1, dtype=disp.dtype, device=disp.device).view(1, -1)
        d = disp.reshape(B * H * W, 1)
        xs = torch.arange(W, dtype=disp.dtype, device=disp.device).view(1, 1, W).expand(B, H, W)
        xs = xs.reshape(B * H * W, 1)
        out = []
        for i in range(self.levels):
            s = 2 ** i
            g = sample1d(self.gev_pyr[i], d / s + dx)  # (M, C, 2r+1)
            c = sample1d(self.corr_pyr[i], (xs - d) / s + dx)  # (M, 1, 2r+1)
            out.append(g.reshape(B * H * W, -1))
            out.append(c.reshape(B * H * W, -1))
        out = torch.cat(out, dim=1)
        return out.view(B, H, W, -1).permute(0, 3, 1, 2).contiguous()


class CorrLookup:
    """Stage-2 lookup: all-pairs correlation pyramid (1D pooled along x'), radius r.

    Level i, tap k: sample at (x - d) / 2^i + k. Channel order: level-major, tap-minor.
    """

    def __init__(self, fl, fr, radius, levels):
        B, C, H, W = fl.shape
        self.B, self.H, self.W = B, H, W
        self.radius, self.levels = radius, levels
        corr = allpairs_corr(fl, fr).reshape(B * H * W, 1, W)
        self.pyr = [corr]
        for _ in range(levels - 1):
            corr = pool_last(corr)
            self.pyr.append(corr)

    @property
    def channels(self):
        return self.levels * (2 * self.radius + 1)

    def __call__(self, disp):
        B, H, W = self.B, self.H, self.W
        r = self.radius
        dx = torch.arange(-r, r + 1, dtype=disp.dtype, device=disp.device).view(1, -1)
        d = disp.reshape(B * H * W, 1)
        xs = torch.arange(W, dtype=disp.dtype, device=disp.device).view(1, 1, W).expand(B, H, W)
        xs = xs.reshape(B * H * W, 1)
        out = []
        for i in range(self.levels):
            s = 2 ** i
            out.append(sample1d(self.pyr[i], (xs - d) / s + dx).reshape(B * H * W, -1))
        out = torch.cat(out, dim=1)
        return out.view(B, H, W, -1).permute(0, 3, 1, 2).contiguous()


# ---------------------------------------------------------------------------
# Upsampling / resizing
# ---------------------------------------------------------------------------

def convex_upsample(disp, mask, factor):
    """RAFT convex upsampling. disp (B,1,H,W) at 1/factor, mask (B, 9*f*f, H, W).

    mask channel index = k * f*f + i * f + j (k = 3x3 tap ky*3+kx, (i, j) sub-pixel row/col);
    softmax over k; neighbours of factor*disp via 3x3 unfold with zero padding.
    """
    B, _, H, W = disp.shape
    f = factor
    m = mask.view(B, 1, 9, f, f, H, W).softmax(dim=2)
    up = F.unfold(f * disp, [3, 3], padding=1).view(B, 1, 9, 1, 1, H, W)
    up = (m * up).sum(dim=2)  # (B, 1, f, f, H, W)
    up = up.permute(0, 1, 4, 2, 5, 3)
    return up.reshape(B, 1, f * H, f * W)


def resize_bilinear(x, size):
    """Bilinear, align_corners=True (identity when the size is unchanged)."""
    if tuple(x.shape[-2:]) == tuple(size):
        return x
    return F.interpolate(x, size=size, mode="bilinear", align_corners=True)


def pool2x(x):
    """avg_pool2d kernel 3 stride 2 padding 1 (count_include_pad=True), as in RAFT-Stereo."""
    return F.avg_pool2d(x, 3, stride=2, padding=1)


def nearest_up(x, factor):
    return x.repeat_interleave(factor, dim=-2).repeat_interleave(factor, dim=-1)
