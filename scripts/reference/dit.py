"""StereoDiT: patch-16 geometric encoder (attention + 2D RoPE + AdaLN-Zero) and a pixel decoder
of per-patch MLPs generated from the encoder tokens (PixNerd-style neural field)."""
import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from .ops import photometric_channels


def timestep_features(t, dim, scale):
    """[cos(t*scale*f_k), sin(t*scale*f_k)], f_k = exp(-ln(10000) k / (dim/2)), k < dim/2."""
    half = dim // 2
    k = torch.arange(half, dtype=torch.float32, device=t.device)
    freqs = torch.exp(-math.log(10000.0) * k / half)
    args = (t.float() * scale)[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class TimestepEmbedder(nn.Module):
    def __init__(self, hidden, freq_dim, scale):
        super().__init__()
        self.freq_dim, self.scale = freq_dim, scale
        self.mlp = nn.Sequential(nn.Linear(freq_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, t):
        return self.mlp(timestep_features(t, self.freq_dim, self.scale))


def rope2d_tables(gh, gw, head_dim, theta, device):
    """cos/sin tables (L, head_dim/2) for 2D RoPE. Token l = row*gw + col. The first half of
    each head is rotated by the row index, the second by the column index; within a half,
    pair k = (2k, 2k+1) uses frequency theta^(-k / n), n = head_dim/4 pairs per axis."""
    n = head_dim // 4
    k = torch.arange(n, dtype=torch.float32, device=device)
    freqs = theta ** (-k / n)
    rows = torch.arange(gh, dtype=torch.float32, device=device).repeat_interleave(gw)
    cols = torch.arange(gw, dtype=torch.float32, device=device).repeat(gh)
    ang = torch.cat([rows[:, None] * freqs[None], cols[:, None] * freqs[None]], dim=1)  # (L, 2n)
    return torch.cos(ang), torch.sin(ang)


def apply_rope(x, cos, sin):
    """x (B, heads, L, hd); pairs (x[2j], x[2j+1]) -> (a cos - b sin, a sin + b cos)."""
    B, Hh, L, hd = x.shape
    xp = x.reshape(B, Hh, L, hd // 2, 2)
    a, b = xp[..., 0], xp[..., 1]
    out = torch.stack([a * cos - b * sin, a * sin + b * cos], dim=-1)
    return out.reshape(B, Hh, L, hd)


class Attention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim, bias=True)
        self.proj = nn.Linear(dim, dim, bias=True)

    def forward(self, x, cos, sin):
        B, L, C = x.shape
        hd = C // self.heads
        qkv = self.qkv(x).view(B, L, 3, self.heads, hd).permute(2, 0, 3, 1, 4)
        q, k, v = apply_rope(qkv[0], cos, sin), apply_rope(qkv[1], cos, sin), qkv[2]
        att = ((q * hd ** -0.5) @ k.transpose(-2, -1)).softmax(dim=-1)
        return self.proj((att @ v).transpose(1, 2).reshape(B, L, C))


class Mlp(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


def modulate(x, shift, scale):
    return x * (1 + scale.unsqueeze(1)) + shift.unsqueeze(1)


class DiTBlock(nn.Module):
    def __init__(self, dim, heads, mlp_ratio, eps):
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=eps)
        self.attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=eps)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, x, c, cos, sin):
        sh1, sc1, g1, sh2, sc2, g2 = self.adaLN_modulation(c).chunk(6, dim=-1)
        x = x + g1.unsqueeze(1) * self.attn(modulate(self.norm1(x), sh1, sc1), cos, sin)
        x = x + g2.unsqueeze(1) * self.mlp(modulate(self.norm2(x), sh2, sc2))
        return x


class RMSNorm(nn.Module):
    def __init__(self, dim, eps):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class NerfBlock(nn.Module):
    """x + silu(rms(x) @ W1) @ W2 with (W1 | W2) = param_generator(z), W1 (hx, r*hx) and
    W2 (r*hx, hx) each L2-normalised over their input axis (dim -2, eps 1e-12)."""

    def __init__(self, hidden, hx, ratio, eps):
        super().__init__()
        self.hx, self.r = hx, ratio
        self.param_generator = nn.Linear(hidden, 2 * hx * hx * ratio)
        self.norm = RMSNorm(hx, eps)

    def forward(self, x, z):
        n = self.hx * self.hx * self.r
        p = self.param_generator(z)
        w1 = F.normalize(p[:, :n].view(-1, self.hx, self.hx * self.r), dim=-2)
        w2 = F.normalize(p[:, n:].view(-1, self.hx * self.r, self.hx), dim=-2)
        y = torch.bmm(F.silu(torch.bmm(self.norm(x), w1)), w2)
        return x + y


def patch_pos_features(P, K, device):
    """(P*P, K*K): pixel (i, j) of a patch, u = (j+0.5)/P, v = (i+0.5)/P;
    feature fy*K + fx = cos(pi fx u) * cos(pi fy v)."""
    c = (torch.arange(P, dtype=torch.float32, device=device) + 0.5) / P
    f = torch.arange(K, dtype=torch.float32, device=device)
    cu = torch.cos(math.pi * c[:, None] * f[None])  # (P, K) [pos, freq]
    feat = cu[:, None, :, None] * cu[None, :, None, :]  # (i, j, fy, fx) = cos(v fy) cos(u fx)
    return feat.reshape(P * P, K * K)


class StereoDiT(nn.Module):
    def __init__(self, cfg, stage, cost_channels):
        super().__init__()
        d = cfg["dit"]
        self.P = d["patch_size"]
        self.h = d["hidden"]
        self.heads = d["num_heads"]
        self.theta = d["rope_theta"]
        self.K = d["dec_pos_freqs"]
        self.s_d = cfg["s_d"]
        hx = d["dec_hidden"]
        self.x_embedder = nn.Module()
        self.x_embedder.proj = nn.Conv2d(1, self.h, self.P, stride=self.P)
        self.t_embedder = TimestepEmbedder(self.h, d["t_freq_dim"], d["t_scale"])
        self.blocks = nn.ModuleList([DiTBlock(self.h, self.heads, d["mlp_ratio"], d["ln_eps"])
                                     for _ in range(d["enc_depth"][stage])])
        self.final_norm = nn.LayerNorm(self.h, elementwise_affine=False, eps=d["ln_eps"])
        self.final_adaLN = nn.Sequential(nn.SiLU(), nn.Linear(self.h, 2 * self.h))
        self.dec_embed = nn.Linear(1 + cost_channels + photometric_channels(cfg) + self.K * self.K,
                                   hx)
        self.dec_blocks = nn.ModuleList([NerfBlock(self.h, hx, d["dec_ratio"], d["rms_eps"])
                                         for _ in range(d["dec_depth"][stage])])
        self.dec_norm = RMSNorm(hx, d["rms_eps"])
        self.dec_head = nn.Linear(hx, 1)
        # With the "lk" photometric input, a linear path from all of U (warp error, LK step,
        # confidence) straight to the velocity: the LK step is a velocity already, which the
        # normalised pixel decoder learns slowly.
        self.Cu = photometric_channels(cfg)
        self.dec_skip = None
        if self.Cu > 1:
            self.dec_skip = nn.Linear(self.Cu, 1, bias=False)
            nn.init.zeros_(self.dec_skip.weight)
        rp = cfg.get("repa")
        self.repa_block = None
        if rp and rp.get("enabled") and cfg["depth_model"] is not None:
            self.repa_block = rp["blocks"][stage]
            pd = rp["proj_dim"]
            self.repa_projector = nn.Sequential(
                nn.Linear(self.h, pd), nn.SiLU(), nn.Linear(pd, pd), nn.SiLU(),
                nn.Linear(pd, cfg["depth_model"]["embed_dim"]))

    def forward(self, x, t, cost, unc, tap=None, prefix="", want_repa=False):
        """x (B,1,H,W) disparity at full (padded) resolution, t float or (B,), cost (B,Cc,H,W),
        unc (B,Cu,H,W) (ops.photometric_features). Returns the velocity (B,1,H,W) (and the REPA projection if asked)."""
        B, _, H, W = x.shape
        P = self.P
        gh, gw = H // P, W // P
        L = gh * gw
        xs = x / self.s_d
        tok = self.x_embedder.proj(xs).flatten(2).transpose(1, 2)  # (B, L, h)
        if not torch.is_tensor(t):
            t = torch.full((B,), float(t), dtype=x.dtype, device=x.device)
        c = self.t_embedder(t)
        cos, sin = rope2d_tables(gh, gw, self.h // self.heads, self.theta, x.device)
        repa = None
        for i, blk in enumerate(self.blocks):
            tok = blk(tok, c, cos, sin)
            if want_repa and self.repa_block is not None and i + 1 == self.repa_block:
                repa = self.repa_projector(tok)
        sh, sc = self.final_adaLN(c).chunk(2, dim=-1)
        z = modulate(self.final_norm(tok), sh, sc)  # (B, L, h)
        if tap:
            tap(prefix + "z", z)
        # pixel features, grouped per patch: (B*L, P*P, F)
        pos = patch_pos_features(P, self.K, x.device)
        feats = torch.cat([xs, cost, unc], dim=1)  # (B, F0, H, W)
        F0 = feats.shape[1]
        feats = feats.view(B, F0, gh, P, gw, P).permute(0, 2, 4, 3, 5, 1).reshape(B * L, P * P, F0)
        feats = torch.cat([feats, pos.unsqueeze(0).expand(B * L, -1, -1)], dim=-1)
        y = self.dec_embed(feats)
        zf = z.reshape(B * L, self.h)
        for blk in self.dec_blocks:
            y = blk(y, zf)
        v = self.dec_head(self.dec_norm(y))  # (B*L, P*P, 1)
        if self.dec_skip is not None:
            c0 = F0 - self.Cu
            v = v + self.dec_skip(feats[..., c0:c0 + self.Cu])
        v = v * self.s_d
        v = v.view(B, gh, gw, P, P).permute(0, 1, 3, 2, 4).reshape(B, 1, H, W)
        if want_repa:
            return v, repa
        return v
