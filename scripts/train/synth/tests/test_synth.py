"""Tests of the synthetic stereo generator: determinism, ground-truth consistency, occlusion
mask, writer layout and file formats."""
import os
import struct

import numpy as np
import pytest

from scripts.train.synth import io as sio
from scripts.train.synth.scene import generate, nonocc_mask, render, sample_scene, support_mask
from scripts.train.synth.write import SPLIT, main as write_main, scene_name

SMALL = dict(width=128, height=96, max_disp=32.0)


def warp_right_to_left(right, disp):
    """left_hat(x, y) = right(x - d, y), bilinear along x; (H, W, 3)."""
    H, W = disp.shape
    xs = np.arange(W)[None, :] - disp
    x0 = np.clip(np.floor(xs).astype(int), 0, W - 2)
    f = np.clip(xs - x0, 0, 1)[:, :, None]
    rows = np.arange(H)[:, None]
    return right[rows, x0] * (1 - f) + right[rows, x0 + 1] * f


@pytest.mark.parametrize("index", [0, 7])
def test_deterministic_by_seed(index):
    a = generate(5, index, **SMALL)
    b = generate(5, index, **SMALL)
    for k in ("left", "right", "disp", "nocc"):
        assert np.array_equal(a[k], b[k]), k
    c = generate(6, index, **SMALL)
    assert not np.array_equal(a["left"], c["left"])
    assert not np.array_equal(a["disp"], c["disp"])


def test_disparity_range_and_finite():
    for i in range(6):
        r = generate(11, i, width=160, height=120, max_disp=40.0, min_disp=2.0)
        d = r["disp"]
        assert np.isfinite(d).all()
        assert d.min() >= 2.0 - 1e-4 and d.max() <= 40.0 + 1e-4
        assert r["left"].shape == (120, 160, 3) and r["right"].shape == (120, 160, 3)
        assert r["left"].dtype == np.float32 and 0 <= r["left"].min() and r["left"].max() <= 255


@pytest.mark.parametrize("index", range(4))
def test_gt_warp_reproduces_left_on_nonoccluded(index):
    """Without photometric changes, the right image warped by the GT disparity equals the left
    image on non-occluded pixels (up to interpolation at texture detail and edges)."""
    r = generate(3, index, photometric=False, **SMALL)
    nocc = r["nocc"]
    assert nocc.mean() > 0.5
    err = np.abs(warp_right_to_left(r["right"], r["disp"]) - r["left"]).max(axis=2)
    e = err[nocc]
    assert np.median(e) < 2.0, np.median(e)
    assert np.mean(e < 8.0) > 0.95, np.mean(e < 8.0)
    # occluded pixels are (much) worse on average: the mask is not trivially all-true
    occ = ~nocc & (np.arange(SMALL["width"])[None, :] - r["disp"] >= 0)
    if occ.sum() > 50:
        assert err[occ].mean() > 2 * e.mean()


def test_gt_warp_with_photometric_change():
    """With per-view gain/bias/gamma/noise/blur the warp still matches after a per-image affine
    intensity fit."""
    r = generate(3, 1, **SMALL)
    nocc = r["nocc"]
    w = warp_right_to_left(r["right"], r["disp"])[nocc].ravel()
    l = r["left"][nocc].ravel()
    A = np.stack([w, np.ones_like(w)], 1)
    coef, *_ = np.linalg.lstsq(A, l, rcond=None)
    res = np.abs(A @ coef - l)
    assert np.median(res) < 8.0
    assert np.corrcoef(w, l)[0, 1] > 0.9


def test_occlusion_mask_sanity():
    sc = sample_scene(2, 0, **SMALL)
    r = render(sc)
    H, W = r["disp"].shape
    xr = np.arange(W)[None, :] - r["disp"]
    # pixels that land outside the right image are occluded
    assert not r["nocc"][xr < 0].any()
    # a pixel that is non-occluded sees the same layer in the right view: the right image's
    # front layer at round(x - d) is the left pixel's layer (away from layer boundaries)
    from scripts.train.synth.scene import _zbuffer
    _, idr, _ = _zbuffer(sc, 1)
    ys, xs = np.nonzero(r["nocc"])
    xi = np.rint(xr[ys, xs]).astype(int).clip(0, W - 1)
    same = idr[ys, xs * 0 + xi] == r["ids"][ys, xs]
    assert same.mean() > 0.97, same.mean()
    # occluded in-image pixels: some nearer layer covers the right position
    occ = ~r["nocc"] & (xr >= 0) & (xr <= W - 1)
    if occ.any():
        ys, xs = np.nonzero(occ)
        xi = np.rint(xr[ys, xs]).astype(int).clip(0, W - 1)
        other = idr[ys, xi] != r["ids"][ys, xs]
        assert other.mean() > 0.9, other.mean()
    # a scene with only the background plane has no occlusion inside the image
    bg = dict(sc, layers=sc["layers"][:1])
    rb = render(bg)
    inside = (np.arange(W)[None, :] - rb["disp"]) >= 0
    assert np.array_equal(rb["nocc"], inside)


def test_occlusion_geometry_single_object():
    """A fronto-parallel square at disparity 20 on a background at 5: the background strip of
    width 15 left of the square is occluded, nothing else (except the left image border)."""
    sc = sample_scene(0, 0, width=100, height=40, max_disp=30.0, photometric=False)
    bg = dict(sc["layers"][0], plane=(0.0, 0.0, 5.0))
    sq = dict(sc["layers"][1], plane=(0.0, 0.0, 20.0),
              support=dict(type="polygon", px=np.array([40.0, 60.0, 60.0, 40.0]),
                           py=np.array([-1.0, -1.0, 41.0, 41.0])))
    sc = dict(sc, layers=[bg, sq])
    r = render(sc)
    row = r["nocc"][20]
    x = np.arange(100)
    expect = (x >= 5) & ~((x >= 25) & (x < 40))
    # boundary pixel x=40-15=25 lands exactly on the edge; allow one pixel of slack there
    diff = np.nonzero(row != expect)[0]
    assert all(abs(d - 25) <= 1 or abs(d - 40) <= 1 for d in diff), diff
    assert np.allclose(r["disp"][20, 40:60], 20.0) and np.allclose(r["disp"][20, :40], 5.0)
    # the right view shows the square at x - 20
    assert np.array_equal(r["nocc"], nonocc_mask(sc, r["disp"], r["ids"]))


def test_support_shapes():
    x, y = np.meshgrid(np.arange(50.0), np.arange(50.0))
    e = support_mask(dict(type="ellipse", cx=25, cy=25, rx=10, ry=5, th=0.0), x, y)
    assert e[25, 25] and e[25, 34] and not e[25, 36] and not e[31, 25]
    p = support_mask(dict(type="polygon", px=np.array([10.0, 40, 40, 10]),
                          py=np.array([10.0, 10, 20, 20])), x, y)
    assert p.sum() == 30 * 10


def test_writer_layout_and_formats(tmp_path):
    out = tmp_path / "ds"
    write_main(["--out", str(out), "--count", "3", "--seed", "9", "--size", "96x64",
                "--max-disp", "24"])
    root = out / SPLIT
    scenes = sorted(os.listdir(root))
    assert scenes == [scene_name(i) for i in range(3)]
    assert (out / "synth.json").exists()
    for i, s in enumerate(scenes):
        d = root / s
        assert sorted(os.listdir(d)) == ["calib.txt", "disp0GT.pfm", "im0.png", "im1.png",
                                         "mask0nocc.png"]
        ref = generate(9, i, width=96, height=64, max_disp=24.0)
        l = sio.read_png(str(d / "im0.png"))
        rr = sio.read_png(str(d / "im1.png"))
        assert l.shape == (64, 96, 3) and l.dtype == np.uint8
        assert np.array_equal(l, np.round(ref["left"]).astype(np.uint8))
        assert np.array_equal(rr, np.round(ref["right"]).astype(np.uint8))
        # PFM: header, little-endian (scale -1), rows bottom to top
        raw = (d / "disp0GT.pfm").read_bytes()
        assert raw.startswith(b"Pf\n96 64\n-1\n")
        body = raw[len(b"Pf\n96 64\n-1\n"):]
        assert len(body) == 96 * 64 * 4
        first = struct.unpack("<f", body[:4])[0]  # first stored value = bottom-left pixel
        assert first == pytest.approx(float(ref["disp"][63, 0]))
        assert np.array_equal(sio.read_pfm(str(d / "disp0GT.pfm")), ref["disp"])
        m = sio.read_png(str(d / "mask0nocc.png"))
        assert m.shape == (64, 96) and set(np.unique(m)) <= {128, 255}
        assert np.array_equal(m == 255, ref["nocc"])
        calib = dict(line.split("=", 1) for line in (d / "calib.txt").read_text().splitlines())
        assert calib["ndisp"] == "25" and calib["width"] == "96" and calib["height"] == "64"


def test_png_roundtrip_gray_and_rgb(tmp_path):
    rng = np.random.default_rng(0)
    for shape in ((7, 5), (6, 9, 3)):
        a = rng.integers(0, 256, size=shape).astype(np.uint8)
        p = str(tmp_path / ("x%d.png" % len(shape)))
        sio.write_png(p, a)
        assert np.array_equal(sio.read_png(p), a)
        from scripts.reference.sfio import read_png as ref_read
        b = ref_read(p)
        assert np.array_equal(b.reshape(a.shape), a)


def test_stream_batches_deterministic_and_resumable():
    from scripts.train.synth.dataset import SynthStream
    s = SynthStream(seed=4, batch=2, **SMALL)
    l1, r1, d1, v1, n1 = s.batch_at(3)
    assert l1.shape == (2, 3, 96, 128) and d1.shape == (2, 1, 96, 128)
    assert v1.min() == 1.0
    l2 = SynthStream(seed=4, batch=1, **SMALL).batch_at(7)[0]  # sample 3*2+1
    assert np.array_equal(l1[1:].numpy(), l2.numpy())


def test_procedural_only():
    r = generate(1, 0, use_photos=False, **SMALL)
    assert r["left"].std() > 5


# ----------------------------------------------------------------------------- profile v2
V2 = dict(SMALL, profile="v2")


def test_v1_is_the_default_profile():
    a = generate(3, 2, **SMALL)
    b = generate(3, 2, profile="v1", **SMALL)
    for k in ("left", "right", "disp", "nocc"):
        assert np.array_equal(a[k], b[k]), k
    with pytest.raises(ValueError):
        sample_scene(3, 0, profile="nope", **SMALL)


def test_v2_deterministic_and_richer():
    a = generate(5, 3, **V2)
    b = generate(5, 3, **V2)
    for k in ("left", "right", "disp", "nocc"):
        assert np.array_equal(a[k], b[k]), k
    kinds = {}
    n1 = n2 = 0
    for i in range(40):
        s1 = sample_scene(8, i, **SMALL)
        s2 = sample_scene(8, i, **V2)
        n1 += len(s1["layers"])
        n2 += len(s2["layers"])
        for L in s2["layers"]:
            kinds[L["kind"]] = kinds.get(L["kind"], 0) + 1
    assert n2 > 1.3 * n1  # more objects per scene
    assert kinds.get("thin", 0) > 0 and kinds.get("ring", 0) > 0, kinds


def test_ring_support():
    x, y = np.meshgrid(np.arange(60.0), np.arange(60.0))
    m = support_mask(dict(type="ring", cx=30, cy=30, rx=20, ry=20, th=0.0, inner=0.5), x, y)
    assert not m[30, 30] and not m[30, 39] and m[30, 45] and m[30, 11] and not m[30, 51]


def test_thin_objects_are_thin():
    """A thin object covers a long, 0.6..3 px wide strip: at most ~3 px across its axis."""
    for i in range(40):
        sc = sample_scene(21, i, **V2)
        thin = [L for L in sc["layers"] if L["kind"] == "thin"]
        if thin:
            break
    sup = thin[0]["support"]
    px, py = sup["px"], sup["py"]
    sides = np.hypot(np.diff(np.r_[px, px[0]]), np.diff(np.r_[py, py[0]]))
    assert sides.min() <= 3.0 + 1e-6 and sides.max() > 10 * sides.min()


def test_v2_gt_warp_still_consistent():
    """The v2 photometric changes are per view (asymmetric) but the geometry is exact: after a
    per-image affine intensity fit, the GT warp matches on non-occluded pixels."""
    for i in range(3):
        r = generate(4, i, **V2)
        nocc = r["nocc"]
        w = warp_right_to_left(r["right"], r["disp"])[nocc].ravel()
        l = r["left"][nocc].ravel()
        A = np.stack([w, np.ones_like(w)], 1)
        coef, *_ = np.linalg.lstsq(A, l, rcond=None)
        assert np.corrcoef(w, l)[0, 1] > 0.75


def test_eraser_right_view_only():
    """Eraser patches change only the right view: flat mean-colour rectangles; the left view,
    the disparity and the non-occluded pixels outside the patches' matches are untouched."""
    for i in range(30):
        sc = sample_scene(6, i, **V2)
        if sc["erasers"]:
            break
    assert sc["erasers"]
    r = render(sc)
    r0 = render(dict(sc, erasers=[]))
    assert np.array_equal(r["left"], r0["left"]) and np.array_equal(r["disp"], r0["disp"])
    x0, y0, x1, y1 = sc["erasers"][0]
    patch = r["right"][y0:y1, x0:x1]
    assert (patch == patch[0, 0]).all()
    assert not np.array_equal(r["right"], r0["right"])
    # the erased matches are occluded, nothing else changed
    assert (r["nocc"] <= r0["nocc"]).all()
    xr = np.arange(r["disp"].shape[1])[None, :] - r["disp"]
    lost = r0["nocc"] & ~r["nocc"]
    if lost.any():
        ys, xs = np.nonzero(lost)
        assert all(any(a - 0.5 <= xr[y, x] < b - 0.5 and c <= y < d for a, c, b, d in
                       sc["erasers"]) for y, x in zip(ys, xs))


def test_heldout_seed_differs_from_training_stream():
    from scripts.train.synth.dataset import SynthStream
    train = SynthStream(seed=0, batch=2, **V2).batch_at(0)[0]
    held = generate(2000001, 0, **V2)["left"]
    assert not np.array_equal(train[0].numpy().transpose(1, 2, 0), np.round(held))


def test_writer_profile(tmp_path):
    import json
    out = tmp_path / "v2"
    write_main(["--out", str(out), "--count", "1", "--seed", "9", "--size", "96x64",
                "--profile", "v2"])
    meta = json.loads((out / "synth.json").read_text())
    assert meta["params"]["profile"] == "v2" and meta["params"]["eraser"] > 0
    ref = generate(9, 0, width=96, height=64, max_disp=24.0, profile="v2")
    l = sio.read_png(str(out / SPLIT / scene_name(0) / "im1.png"))
    assert np.array_equal(l, np.round(ref["right"]).astype(np.uint8))
