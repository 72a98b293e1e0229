import torch

from scripts.reference.config import load_config
from scripts.reference.losses import (matching_loss, rollout_target, sample_t, tfm_loss, tfm_path,
                                      tfm_target, training_losses)
from scripts.reference.model import StereoFlow


def test_tfm_target_formula():
    g = torch.Generator().manual_seed(0)
    d0, d1, eps = (torch.randn(2, 1, 4, 5, generator=g) for _ in range(3))
    smin, smax = 0.05, 1.0
    u = tfm_target(d0, d1, eps, smin, smax)
    assert torch.allclose(u, (d1 - d0) + (smin - smax) * eps)
    # u is the time derivative of the path, at every t
    for t0 in (0.0, 0.3, 0.9):
        t = torch.full((2,), t0, requires_grad=True)
        h = 1e-3
        num = (tfm_path(d0, d1, eps, t + h, smin, smax) - tfm_path(d0, d1, eps, t - h, smin, smax)) / (2 * h)
        assert torch.allclose(num, u, atol=1e-3)
    assert torch.allclose(tfm_path(d0, d1, eps, torch.zeros(2), smin, smax), d0 + smax * eps)
    assert torch.allclose(tfm_path(d0, d1, eps, torch.ones(2), smin, smax), d1 + smin * eps)


def test_matching_loss_weights():
    gt = torch.zeros(1, 1, 2, 2)
    valid = torch.ones(1, 1, 2, 2)
    preds = [torch.full_like(gt, 1.0), torch.full_like(gt, 2.0), torch.full_like(gt, 3.0)]
    assert abs(matching_loss(preds, gt, valid, 0.9).item() - (0.81 * 1 + 0.9 * 2 + 3)) < 1e-5


def test_training_losses_backprop():
    torch.manual_seed(0)
    cfg = load_config("stereoflow-tiny-vit")
    m = StereoFlow(cfg).train()
    g = torch.Generator().manual_seed(0)
    l = torch.rand(1, 3, 40, 70, generator=g) * 255
    r = torch.rand(1, 3, 40, 70, generator=g) * 255
    gt = torch.rand(1, 1, 40, 70, generator=g) * 20
    valid = torch.ones(1, 1, 40, 70)
    out = training_losses(m, l, r, gt, valid, g, iters=[2, 2])
    assert set(out) >= {"match1", "match2", "tfm1", "tfm2", "repa1", "repa2", "total"}
    out["total"].backward()
    assert m.dit1.repa_projector[0].weight.grad is not None
    assert m.dit2.dec_head.weight.grad.abs().sum() > 0


def test_rollout_target_is_tfm_target_on_the_path():
    g = torch.Generator().manual_seed(1)
    d0, d1, eps = (torch.randn(3, 1, 4, 5, generator=g) for _ in range(3))
    t = torch.tensor([0.0, 0.5, 0.8])
    x = tfm_path(d0, d1, eps, t, 0.05, 1.0)
    assert torch.allclose(rollout_target(x, d1, eps, t, 0.05), tfm_target(d0, d1, eps, 0.05, 1.0),
                          atol=1e-5)
    # off the path it points from the state to the path's end
    x = x + 1.0
    assert torch.allclose(x + (1 - t.view(-1, 1, 1, 1)) * rollout_target(x, d1, eps, t, 0.05),
                          d1 + 0.05 * eps, atol=1e-5)


def test_tfm_loss_norms_and_time_grid():
    v = torch.tensor([[[[1.0, -3.0]]]])
    u = torch.zeros_like(v)
    valid = torch.tensor([[[[1.0, 1.0]]]])
    assert abs(tfm_loss(v, u, valid, "l2").item() - 5.0) < 1e-6
    assert abs(tfm_loss(v, u, valid, "l1").item() - 2.0) < 1e-6
    assert abs(tfm_loss(v, u, torch.tensor([[[[1.0, 0.0]]]]), "l1").item() - 1.0) < 1e-6
    g = torch.Generator().manual_seed(0)
    t = sample_t(1000, g, [0.0, 0.5])
    assert set(t.tolist()) == {0.0, 0.5}
    assert 400 < int((t == 0).sum()) < 600


def test_training_losses_rollout_backprop():
    torch.manual_seed(0)
    m = StereoFlow(load_config("stereoflow-tiny")).train()
    g = torch.Generator().manual_seed(0)
    l = torch.rand(2, 3, 40, 70, generator=g) * 255
    r = torch.rand(2, 3, 40, 70, generator=g) * 255
    gt = torch.rand(2, 1, 40, 70, generator=g) * 20
    valid = torch.ones(2, 1, 40, 70)
    out = training_losses(m, l, r, gt, valid, g, iters=[2, 2], tfm_norm="l1", t_grid=[0.0, 0.5],
                          rollout=True)
    out["total"].backward()
    assert torch.isfinite(out["total"])
    assert m.dit1.dec_head.weight.grad.abs().sum() > 0
