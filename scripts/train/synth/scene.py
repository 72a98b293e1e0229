"""Layered slanted-plane stereo scenes, rendered exactly in both views.

A scene is a background plane plus K objects. Object k has a support (ellipse or star
polygon) in LEFT-image coordinates, a disparity plane d(x, y) = a x + b y + c (left pixel
(x, y) of the surface is seen at (x - d, y) in the right view) and a texture attached to the
surface: the colour of a surface point is the texture sampled at its left-image coordinate.

Both views are rendered from the scene with a z-buffer (larger disparity = nearer):
- left view: at pixel (x, y) a layer is present if its support covers (x, y); depth d(x, y);
- right view: at pixel (x_r, y) the layer's surface point has left coordinate
  x_l = (x_r + b y + c) / (1 - a) (closed form for a plane, |a| < 1); the layer is present if
  its support covers (x_l, y); depth d(x_l, y); colour = texture at (x_l, y).
Ground truth: left disparity of the front-most layer; non-occlusion = the left surface point
lands inside the right image (0 <= x - d <= W - 1) and no other layer is in front of it there
(exact z-test at the continuous right position).

Everything is drawn from numpy Generator(PCG64(SeedSequence([seed, index]))): same seed and
index, same scene, bit for bit (given the same texture library).
"""
import numpy as np

from .textures import library, mip_pyramid

DEFAULTS = dict(
    height=192,
    width=256,
    max_disp=64.0,          # disparities lie in [min_disp, max_disp]
    min_disp=0.0,
    objects=(6, 20),        # number of foreground objects (inclusive range)
    max_slope=0.25,         # |a|, |b| of the object planes (px of disparity per px)
    bg_max_frac=0.35,       # background disparity within [min, min + frac * range]
    photometric=True,       # per-view gain / bias / gamma / noise / blur
    use_photos=True,
    p_procedural=0.25,
    p_lowtex=0.1,           # probability that a layer's texture contrast is reduced
    # --- options of the richer "v2" profile (off by default: "v1" scenes stay bit-identical)
    p_thin=0.0,             # an object is a thin pole / wire 0.6..3 px wide
    p_ring=0.0,             # an object is an elliptic ring (a wheel, a frame)
    p_repeat=0.0,           # a layer's texture is a small tile repeated (periodic, ambiguous)
    lowtex_contrast=(0.05, 0.3),  # contrast factor range of the low-texture layers
    photo_ranges=None,      # None: the v1 photometric ranges; else a dict (see PROFILES)
    vignette=0.0,           # max per-view brightness ramp (fraction), drawn for each view
    eraser=0.0,             # probability of 1..2 mean-colour patches in the right view only
    eraser_size=(20, 80),   # side range of an eraser patch, px (RAFT-Stereo uses 50..100)
)

# Named sets of options. "v1" is the generator as first published (the shipped tiny model's
# training and held-out data); "v2" adds what real pairs have and v1 lacked: more objects,
# thin structures, rings, periodic and near-textureless surfaces, stronger asymmetric
# photometric changes (gamma, gain, colour, bias, a brightness ramp, blur, noise) and
# RAFT-Stereo's eraser occlusions in the right view.
PROFILES = {
    "v1": {},
    "v2": dict(
        objects=(10, 32),
        p_thin=0.18,
        p_ring=0.07,
        p_repeat=0.15,
        p_lowtex=0.2,
        lowtex_contrast=(0.0, 0.15),
        photo_ranges=dict(gain=(0.7, 1.3), chan=0.08, bias=20.0, gamma=(0.7, 1.4),
                          noise=(0.0, 5.0), blur=(0.0, 1.5), p_blur=0.5),
        vignette=0.15,
        eraser=0.5,
    ),
}


def scene_rng(seed, index):
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), int(index)])))


# ----------------------------------------------------------------------------- scene sampling
def _fit_plane(rng, c0, cx, cy, xmin, xmax, ymin, ymax, max_slope, dmin, dmax):
    """Plane through (cx, cy, c0) with random slopes, shrunk so that d stays in [dmin, dmax]
    over the box."""
    a = rng.uniform(-max_slope, max_slope)
    b = rng.uniform(-max_slope, max_slope)
    corners = [(xmin, ymin), (xmin, ymax), (xmax, ymin), (xmax, ymax)]
    ds = [a * (x - cx) + b * (y - cy) for x, y in corners]
    lo, hi = min(ds), max(ds)
    f = 1.0
    if c0 + hi > dmax and hi > 0:
        f = min(f, (dmax - c0) / hi)
    if c0 + lo < dmin and lo < 0:
        f = min(f, (c0 - dmin) / (-lo))
    f = max(0.0, f) * 0.999
    a, b = a * f, b * f
    return float(a), float(b), float(c0 - a * cx - b * cy)


def _texture_map(rng, pyr, cx, cy):
    """Affine map left-image (x, y) -> texture (u, v): rotation, anisotropic scale, offset.
    Returns (texture level, M, t); the mip level keeps the footprint <= ~1.2 texels/pixel."""
    th = rng.uniform(-np.pi, np.pi)
    s = np.exp(rng.uniform(np.log(0.5), np.log(2.5)))  # texture px per image px (<1 magnifies)
    asp = np.exp(rng.uniform(-0.25, 0.25))
    level = int(min(len(pyr) - 1, max(0, np.ceil(np.log2(s * np.exp(0.25)) - 0.3))))
    tex = pyr[level]
    s = s / 2 ** level
    c, si = np.cos(th), np.sin(th)
    M = np.array([[c * s * asp, -si * s * asp], [si * s / asp, c * s / asp]])
    h, w = tex.shape[:2]
    u0, v0 = rng.uniform(0, w), rng.uniform(0, h)
    t = np.array([u0, v0]) - M @ np.array([cx, cy])
    return tex, M, t


def options(cfg):
    """DEFAULTS, then the named profile's options (cfg["profile"], default "v1"), then cfg."""
    cfg = dict(cfg)
    prof = cfg.pop("profile", None) or "v1"
    if prof not in PROFILES:
        raise ValueError("unknown synth profile %r (known: %s)" % (prof, ", ".join(PROFILES)))
    o = dict(DEFAULTS)
    o.update(PROFILES[prof])
    o.update(cfg)
    o["profile"] = prof
    return o


def repeat_texture(rng, size=128):
    """A periodic texture (size, size, 3) float32: a random tile of period 4..24 px repeated,
    optionally with a second, finer period (bricks, tiles, fences, text-like rows)."""
    p = int(rng.integers(4, 25))
    q = int(rng.integers(4, 25)) if rng.random() < 0.5 else p
    tile = rng.uniform(0, 1, size=(q, p))
    if rng.random() < 0.5:  # hard-edged (two colours) instead of smooth values
        tile = (tile > 0.5).astype(np.float64)
    reps = (size // q + 1, size // p + 1)
    g = np.tile(tile, reps)[:size, :size]
    g = (g - g.mean()) / (g.std() + 1e-6)
    base = rng.uniform(40, 215, size=3)
    contrast = rng.uniform(20, 70, size=3)
    tex = base[None, None, :] + g[:, :, None] * contrast[None, None, :]
    return np.clip(tex, 0, 255).astype(np.float32)


def sample_scene(seed, index=0, **cfg):
    """A scene description (plain dict of numpy arrays / floats). cfg: DEFAULTS keys and
    `profile` (a PROFILES name)."""
    o = options(cfg)
    rng = scene_rng(seed, index)
    H, W = int(o["height"]), int(o["width"])
    dmin, dmax = float(o["min_disp"]), float(o["max_disp"])
    lib = library(o["use_photos"])
    layers = []

    def texture(cx, cy):
        if o["p_repeat"] > 0 and rng.random() < o["p_repeat"]:
            pyr = mip_pyramid(repeat_texture(rng))
        else:
            pyr = lib.pick(rng, o["p_procedural"])
        tex, M, t = _texture_map(rng, pyr, cx, cy)
        gain = rng.uniform(0.6, 1.4, size=3) * rng.uniform(0.7, 1.3)
        bias = rng.uniform(-30, 30, size=3)
        lo, hi = o["lowtex_contrast"]
        contrast = rng.uniform(lo, hi) if rng.random() < o["p_lowtex"] else 1.0
        # shading attached to the surface: linear brightness ramp
        shade = rng.uniform(-0.4, 0.4, size=2) / max(H, W)
        mean = tex.mean(axis=(0, 1)) if contrast != 1.0 else None
        return dict(tex=tex, M=M, t=t, gain=gain, bias=bias, contrast=contrast, mean=mean,
                    shade=shade, center=(cx, cy))

    # background: covers everything; in the right view x_l spans [0, W - 1 + dmax]
    bg_hi = dmin + o["bg_max_frac"] * (dmax - dmin)
    c0 = rng.uniform(dmin, bg_hi)
    a, b, c = _fit_plane(rng, c0, W / 2, H / 2, 0, W - 1 + dmax, 0, H - 1, 0.08, dmin, bg_hi)
    layers.append(dict(kind="background", plane=(a, b, c), **texture(W / 2, H / 2)))

    n = int(rng.integers(o["objects"][0], o["objects"][1] + 1))
    R0 = min(H, W)
    for _ in range(n):
        cx = rng.uniform(-0.1 * W, 1.1 * W + 0.3 * dmax)
        cy = rng.uniform(-0.1 * H, 1.1 * H)
        r = R0 * np.exp(rng.uniform(np.log(0.06), np.log(0.5)))
        kind = rng.choice(["ellipse", "polygon", "bar"], p=[0.35, 0.5, 0.15])
        if o["p_thin"] > 0 or o["p_ring"] > 0:
            u = rng.random()
            if u < o["p_thin"]:
                kind = "thin"
            elif u < o["p_thin"] + o["p_ring"]:
                kind = "ring"
        if kind == "ring":  # elliptic annulus, inner/outer radius ratio 0.55..0.93
            rx, ry = r, r * np.exp(rng.uniform(-0.6, 0.6))
            th = rng.uniform(0, np.pi)
            sup = dict(type="ring", cx=cx, cy=cy, rx=rx, ry=ry, th=th,
                       inner=rng.uniform(0.55, 0.93))
            ext = max(rx, ry)
        elif kind == "thin":  # a pole / wire: a long rotated rectangle 0.6..3 px wide
            th = rng.uniform(0, np.pi)
            L = R0 * rng.uniform(0.15, 0.9)
            T = 0.5 * rng.uniform(0.6, 3.0)  # half width
            ang = th + np.array([np.arctan2(T, L), np.pi - np.arctan2(T, L),
                                 np.pi + np.arctan2(T, L), -np.arctan2(T, L)])
            rad = np.full(4, np.hypot(L, T))
            sup = dict(type="polygon", px=cx + rad * np.cos(ang), py=cy + rad * np.sin(ang))
            ext = float(rad.max())
        elif kind == "ellipse":
            rx, ry = r, r * np.exp(rng.uniform(-0.8, 0.8))
            th = rng.uniform(0, np.pi)
            sup = dict(type="ellipse", cx=cx, cy=cy, rx=rx, ry=ry, th=th)
            ext = max(rx, ry)
        else:
            if kind == "polygon":
                nv = int(rng.integers(3, 10))
                ang = np.sort(rng.uniform(0, 2 * np.pi, nv))
                rad = r * rng.uniform(0.45, 1.0, nv)
            else:  # thin bar: a rotated rectangle
                th = rng.uniform(0, np.pi)
                L, T = r * rng.uniform(1.0, 2.5), max(1.5, r * rng.uniform(0.03, 0.15))
                ang = th + np.array([np.arctan2(T, L), np.pi - np.arctan2(T, L),
                                     np.pi + np.arctan2(T, L), -np.arctan2(T, L)])
                rad = np.full(4, np.hypot(L, T))
            px = cx + rad * np.cos(ang)
            py = cy + rad * np.sin(ang)
            sup = dict(type="polygon", px=px, py=py)
            ext = float(rad.max())
        c0 = rng.uniform(dmin, dmax)
        a, b, c = _fit_plane(rng, c0, cx, cy, cx - ext, cx + ext, cy - ext, cy + ext,
                             o["max_slope"], dmin, dmax)
        layers.append(dict(kind=str(kind), plane=(a, b, c), support=sup, **texture(cx, cy)))

    photo = None
    if o["photometric"]:
        photo = []
        pr = o["photo_ranges"]
        for _ in range(2):
            if pr is None:  # v1
                photo.append(dict(
                    gain=rng.uniform(0.85, 1.15) * rng.uniform(0.96, 1.04, size=3),
                    bias=rng.uniform(-10, 10),
                    gamma=np.exp(rng.uniform(np.log(0.85), np.log(1.15))),
                    noise=rng.uniform(0.0, 3.0),
                    blur=rng.uniform(0.0, 0.8) if rng.random() < 0.5 else 0.0,
                    noise_seed=int(rng.integers(0, 2 ** 62)),
                ))
            else:  # each view drawn on its own: the two views differ (asymmetric)
                photo.append(dict(
                    gain=rng.uniform(*pr["gain"]) * rng.uniform(1 - pr["chan"], 1 + pr["chan"],
                                                                size=3),
                    bias=rng.uniform(-pr["bias"], pr["bias"]),
                    gamma=np.exp(rng.uniform(np.log(pr["gamma"][0]), np.log(pr["gamma"][1]))),
                    noise=rng.uniform(*pr["noise"]),
                    blur=rng.uniform(*pr["blur"]) if rng.random() < pr["p_blur"] else 0.0,
                    noise_seed=int(rng.integers(0, 2 ** 62)),
                ))
            if o["vignette"] > 0:  # brightness ramp across the view: 1 + gx * x' + gy * y'
                photo[-1]["ramp"] = rng.uniform(-o["vignette"], o["vignette"], size=2)
    erasers = []
    if o["eraser"] > 0 and rng.random() < o["eraser"]:
        for _ in range(int(rng.integers(1, 3))):
            w, h = rng.uniform(*o["eraser_size"], size=2)
            x0, y0 = rng.uniform(0, W - w), rng.uniform(0, H - h)
            erasers.append((int(x0), int(y0), int(x0 + w), int(y0 + h)))
    return dict(H=H, W=W, min_disp=dmin, max_disp=dmax, layers=layers, photo=photo,
                erasers=erasers, texture_source=lib.source, profile=o["profile"])


# ----------------------------------------------------------------------------- rendering
def support_mask(sup, x, y):
    """Boolean coverage of a support at points (x, y) (broadcastable arrays)."""
    if sup is None:
        return np.ones(np.broadcast(x, y).shape, dtype=bool)
    if sup["type"] in ("ellipse", "ring"):
        c, s = np.cos(sup["th"]), np.sin(sup["th"])
        dx, dy = x - sup["cx"], y - sup["cy"]
        u = (c * dx + s * dy) / sup["rx"]
        v = (-s * dx + c * dy) / sup["ry"]
        q = u * u + v * v
        if sup["type"] == "ring":
            return (q <= 1.0) & (q >= sup["inner"] ** 2)
        return q <= 1.0
    px, py = sup["px"], sup["py"]
    inside = np.zeros(np.broadcast(x, y).shape, dtype=bool)
    n = len(px)
    for i in range(n):  # even-odd rule
        x1, y1, x2, y2 = px[i], py[i], px[(i + 1) % n], py[(i + 1) % n]
        if y1 == y2:
            continue
        cond = (y1 > y) != (y2 > y)
        xi = x1 + (y - y1) * (x2 - x1) / (y2 - y1)
        inside ^= cond & (x < xi)
    return inside


def _left_x(plane, xv, y):
    """Left-image x of the layer's surface point seen at x = xv in the right view."""
    a, b, c = plane
    return (xv + b * y + c) / (1.0 - a)


def _sample_texture(L, x, y):
    """Colour (N, 3) of layer L's surface at left coordinates x, y (1-D arrays)."""
    tex = L["tex"]
    h, w = tex.shape[:2]
    M, t = L["M"], L["t"]
    u = M[0, 0] * x + M[0, 1] * y + t[0]
    v = M[1, 0] * x + M[1, 1] * y + t[1]
    # mirror-repeat
    u = np.mod(u, 2 * (w - 1))
    u = np.where(u > w - 1, 2 * (w - 1) - u, u)
    v = np.mod(v, 2 * (h - 1))
    v = np.where(v > h - 1, 2 * (h - 1) - v, v)
    u0 = np.minimum(np.floor(u).astype(np.int64), w - 2)
    v0 = np.minimum(np.floor(v).astype(np.int64), h - 2)
    fu = (u - u0)[:, None]
    fv = (v - v0)[:, None]
    col = (tex[v0, u0] * (1 - fu) * (1 - fv) + tex[v0, u0 + 1] * fu * (1 - fv)
           + tex[v0 + 1, u0] * (1 - fu) * fv + tex[v0 + 1, u0 + 1] * fu * fv)
    if L["contrast"] != 1.0:
        col = L["mean"] + (col - L["mean"]) * L["contrast"]
    cx, cy = L["center"]
    sh = 1.0 + L["shade"][0] * (x - cx) + L["shade"][1] * (y - cy)
    return col * L["gain"] * sh[:, None] + L["bias"]


def _zbuffer(scene, view):
    """(disparity, layer id, left-x) of the front-most layer at every pixel of a view."""
    H, W = scene["H"], scene["W"]
    xs = np.arange(W, dtype=np.float64)[None, :]
    ys = np.arange(H, dtype=np.float64)[:, None]
    zb = np.full((H, W), -np.inf)
    ids = np.zeros((H, W), dtype=np.int32)
    xl_buf = np.zeros((H, W))
    for k, L in enumerate(scene["layers"]):
        a, b, c = L["plane"]
        xl = np.broadcast_to(xs, (H, W)) if view == 0 else _left_x(L["plane"], xs, ys)
        d = a * xl + b * ys + c
        cov = support_mask(L.get("support"), xl, ys)
        upd = cov & (d > zb)
        zb = np.where(upd, d, zb)
        ids = np.where(upd, k, ids)
        xl_buf = np.where(upd, xl, xl_buf)
    return zb, ids, xl_buf


def _shade_view(scene, ids, xl_buf):
    H, W = scene["H"], scene["W"]
    img = np.zeros((H, W, 3))
    yy = np.broadcast_to(np.arange(H, dtype=np.float64)[:, None], (H, W))
    for k, L in enumerate(scene["layers"]):
        m = ids == k
        if m.any():
            img[m] = _sample_texture(L, xl_buf[m], yy[m])
    return img


def _blur(img, sigma):
    if sigma <= 0.05:
        return img
    r = 2
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    p = np.pad(img, ((r, r), (r, r), (0, 0)), mode="edge")
    h = sum(k[i] * p[:, i:i + img.shape[1]] for i in range(2 * r + 1))
    return sum(k[i] * h[i:i + img.shape[0]] for i in range(2 * r + 1))


def _photometric(img, p):
    img = np.clip(img, 0, 255) / 255.0
    img = img ** p["gamma"]
    img = img * p["gain"][None, None, :] * 255.0 + p["bias"]
    if "ramp" in p:  # x', y' in [-1, 1] across the view
        H, W = img.shape[:2]
        xs = np.linspace(-1, 1, W)[None, :]
        ys = np.linspace(-1, 1, H)[:, None]
        img = img * (1.0 + p["ramp"][0] * xs + p["ramp"][1] * ys)[:, :, None]
    img = _blur(img, p["blur"])
    if p["noise"] > 0:
        g = np.random.Generator(np.random.PCG64(p["noise_seed"]))
        img = img + g.standard_normal(img.shape) * p["noise"]
    return img


def nonocc_mask(scene, disp, ids):
    """True where the left surface point is visible in the right view and inside it."""
    H, W = scene["H"], scene["W"]
    xs = np.arange(W, dtype=np.float64)[None, :]
    ys = np.arange(H, dtype=np.float64)[:, None]
    xr = xs - disp
    vis = (xr >= 0) & (xr <= W - 1)
    tol = 1e-6
    for k, L in enumerate(scene["layers"]):
        a, b, c = L["plane"]
        xl = _left_x(L["plane"], xr, ys)
        d = a * xl + b * ys + c
        occ = (ids != k) & (d > disp + tol) & support_mask(L.get("support"), xl, ys)
        vis &= ~occ
    return vis


def render(scene):
    """Returns dict(left, right: (H, W, 3) float32 0..255 (not rounded), disp: (H, W) float32
    left disparity, nocc: (H, W) bool, ids: (H, W) int32 front layer per left pixel)."""
    zl, idl, xll = _zbuffer(scene, 0)
    _, idr, xlr = _zbuffer(scene, 1)
    left = _shade_view(scene, idl, xll)
    right = _shade_view(scene, idr, xlr)
    if scene["photo"] is not None:
        left = _photometric(left, scene["photo"][0])
        right = _photometric(right, scene["photo"][1])
    nocc = nonocc_mask(scene, zl, idl)
    erasers = scene.get("erasers") or []
    if erasers:
        # RAFT-Stereo's eraser: patches of the right view replaced by its mean colour. The
        # disparity stays the ground truth; a left pixel whose match lies in a patch is
        # occluded (not visible in the right view).
        mean = right.reshape(-1, 3).mean(axis=0)
        H, W = zl.shape
        xr = np.arange(W)[None, :] - zl
        yy = np.arange(H)[:, None]
        for x0, y0, x1, y1 in erasers:
            right[y0:y1, x0:x1] = mean
            nocc &= ~((xr >= x0 - 0.5) & (xr < x1 - 0.5) & (yy >= y0) & (yy < y1))
    return dict(left=np.clip(left, 0, 255).astype(np.float32),
                right=np.clip(right, 0, 255).astype(np.float32),
                disp=zl.astype(np.float32), nocc=nocc, ids=idl)


def generate(seed, index=0, **cfg):
    """sample_scene + render: one stereo pair with ground truth."""
    return render(sample_scene(seed, index, **cfg))
