import torch
import torch.nn.functional as F

from scripts.reference import ops


def test_sample1d_matches_grid_sample():
    g = torch.Generator().manual_seed(0)
    M, C, L, K = 7, 3, 11, 13
    v = torch.randn(M, C, L, generator=g)
    x = torch.rand(M, K, generator=g) * (L + 6) - 3  # includes out-of-range taps
    x[0, :4] = torch.tensor([0.0, L - 1.0, -1.0, float(L)])
    ours = ops.sample1d(v, x)
    grid = torch.stack([2 * x / (L - 1) - 1, torch.zeros_like(x)], dim=-1).view(M, 1, K, 2)
    ref = F.grid_sample(v.view(M, C, 1, L), grid, mode="bilinear", padding_mode="zeros",
                        align_corners=True).view(M, C, K)
    assert torch.allclose(ours, ref, atol=1e-5)


def test_pad_amounts_and_crop():
    assert ops.pad_amounts(500, 741, 64) == (6, 6, 13, 14)
    assert ops.pad_amounts(59, 91, 64) == (2, 3, 18, 19)
    assert ops.pad_amounts(128, 64, 64) == (0, 0, 0, 0)
    for h, w in [(59, 91), (64, 64), (65, 127), (1, 1)]:
        x = torch.randn(1, 3, h, w)
        p, pads = ops.pad_image(x, 64)
        assert p.shape[-2] % 64 == 0 and p.shape[-1] % 64 == 0
        assert torch.equal(ops.crop(p, pads), x)
        # replicate padding
        t, b, l, r = pads
        if t:
            assert torch.equal(p[..., 0, l:l + w], x[..., 0, :])
        if r:
            assert torch.equal(p[..., t:t + h, -1], x[..., :, -1])


def test_convex_upsample_constant():
    d = torch.full((1, 1, 4, 5), 2.5)
    mask = torch.randn(1, 9 * 64, 4, 5)
    up = ops.convex_upsample(d, mask, 8)
    assert up.shape == (1, 1, 32, 40)
    # interior pixels (all 9 neighbours inside) are exactly 8 * 2.5
    assert torch.allclose(up[..., 8:24, 8:32], torch.full((1, 1, 16, 24), 20.0), atol=1e-5)


def test_volumes_definition():
    g = torch.Generator().manual_seed(1)
    fl = torch.randn(1, 8, 3, 10, generator=g)
    fr = torch.randn(1, 8, 3, 10, generator=g)
    v = ops.groupwise_volume(fl, fr, 6, 4)
    for d in range(6):
        for x in range(10):
            exp = (fl[..., x] * fr[..., x - d]).view(1, 4, 2, 3).mean(2) if x >= d else torch.zeros(1, 4, 3)
            assert torch.allclose(v[:, :, d, :, x], torch.as_tensor(exp).expand(1, 4, 3), atol=1e-6)
    c = ops.concat_volume(fl, fr, 6)
    assert torch.equal(c[:, 8:, 3, :, 5], fr[..., 2]) and torch.all(c[:, :, 3, :, :3] == 0)


def test_corr_lookup_integer_disparity():
    g = torch.Generator().manual_seed(2)
    fl = torch.randn(1, 4, 2, 12, generator=g)
    fr = torch.randn(1, 4, 2, 12, generator=g)
    look = ops.CorrLookup(fl, fr, 1, 1)
    d = torch.full((1, 1, 2, 12), 2.0)
    out = look(d)  # taps k=-1,0,1 at x - 2 + k
    x, y = 7, 1
    for i, k in enumerate((-1, 0, 1)):
        exp = (fl[0, :, y, x] * fr[0, :, y, x - 2 + k]).sum() / 2.0
        assert torch.allclose(out[0, i, y, x], exp, atol=1e-5)


def test_warp():
    img = torch.arange(10.0).view(1, 1, 1, 10).repeat(1, 3, 2, 1)
    d = torch.full((1, 1, 2, 10), 1.5)
    w = ops.warp_right_to_left(img, d)
    assert torch.allclose(w[0, 0, 0, 3], torch.tensor(1.5))
    assert w[0, 0, 0, 0] == 0  # x - d = -1.5: both taps outside


def _smooth_pair(shift, gain=1.0, bias=0.0):
    """A smooth random texture (1, 3, 40, 64) in 0..255 and the right view right(x) =
    left(x + shift) (true disparity `shift`), with a gain and bias on the right view."""
    g = torch.Generator().manual_seed(3)
    base = F.avg_pool2d(torch.rand(1, 3, 40, 80, generator=g), 5, 1, 2)
    base = (base - base.min()) / (base.max() - base.min()) * 200 + 20
    xs = torch.arange(64, dtype=torch.float32)
    left = base[..., 8:72]
    right = ops.sample1d(base.permute(0, 2, 1, 3).reshape(40, 3, 80),
                         (xs + 8 + shift).expand(40, 64)).view(1, 40, 3, 64).permute(0, 2, 1, 3)
    return left, right * gain + bias


def test_lk_step_points_at_the_true_disparity():
    """Starting 0.3 px off either way, the LK step moves the disparity back towards the truth
    (to within 0.15 px of it) in the interior, with or without a gain and bias between the views (what the local
    normalisation is for); the confidence is in (0, 1)."""
    for gain, bias in ((1.0, 0.0), (0.7, 25.0)):
        left, right = _smooth_pair(3.0, gain, bias)
        for off in (0.3, -0.3):
            d = torch.full((1, 1, 40, 64), 3.0 + off)
            f = ops.lk_features(left, right, d)
            assert f.shape == (1, 3, 40, 64)
            step = float(f[0, 1, 8:-8, 12:-12].median())
            # a first-order step: towards the truth, within half of the offset of it
            assert abs(off + step) < 0.5 * abs(off), (gain, off, step)
            conf = f[0, 2]
            assert float(conf.min()) >= 0.0 and float(conf.max()) < 1.0
    # U, its first channel, is warp_uncertainty itself
    assert torch.equal(f[:, :1], ops.warp_uncertainty(left, right, d))


def test_box_mean_counts_only_pixels_inside():
    x = torch.arange(12, dtype=torch.float32).view(1, 1, 3, 4)
    m = ops.box_mean(x, 3)
    assert m[0, 0, 0, 0] == (0 + 1 + 4 + 5) / 4
    assert m[0, 0, 1, 1] == sum(range(0, 3)) / 9 + sum(range(4, 7)) / 9 + sum(range(8, 11)) / 9
