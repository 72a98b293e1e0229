"""Training losses: matching (sequence) loss, Transition Flow Matching loss, REPA.

Nothing here is used at inference; it is kept so that the reference can train a model.
"""
import torch
import torch.nn.functional as F

from . import ops
from .stage1 import guidance_maps
from .update import apply_zqr


def matching_loss(preds, gt, valid, gamma=0.9, max_disp=700.0):
    """sum_i gamma^(N-1-i) * mean_valid |pred_i - gt| over the N iteration predictions
    (RAFT-Stereo sequence loss; pixels with gt >= max_disp are ignored)."""
    n = len(preds)
    mask = (valid > 0.5) & (gt < max_disp)
    loss = gt.new_zeros(())
    for i, p in enumerate(preds):
        w = gamma ** (n - 1 - i)
        loss = loss + w * (p - gt).abs()[mask].mean()
    return loss


def tfm_path(d0, d1, eps, t, sigma_min, sigma_max):
    """x_t = mu_t + sigma_t eps, mu_t = t d1 + (1-t) d0, sigma_t = t sigma_min + (1-t) sigma_max."""
    t = t.view(-1, 1, 1, 1)
    return t * d1 + (1 - t) * d0 + (t * sigma_min + (1 - t) * sigma_max) * eps


def tfm_target(d0, d1, eps, sigma_min, sigma_max):
    """u_t = d/dt x_t = (d1 - d0) + (sigma_min - sigma_max) eps (independent of t)."""
    return (d1 - d0) + (sigma_min - sigma_max) * eps


def tfm_loss(v, u, valid, norm="l2"):
    """Mean over valid pixels of |v - u|^2 ("l2", the flow-matching objective) or |v - u|
    ("l1": the conditional median instead of the mean; a training choice, see train.py)."""
    m = valid > 0.5
    r = (v - u)[m.expand_as(v)]
    return (r ** 2).mean() if norm == "l2" else r.abs().mean()


def sample_t(batch, generator, grid=None):
    """Training times: uniform on [0, 1), or drawn from a finite grid (e.g. the sampler's own
    times 0, 1/N, ...)."""
    if grid is None:
        return torch.rand(batch, generator=generator)
    g = torch.tensor(grid, dtype=torch.float32)
    return g[torch.randint(len(grid), (batch,), generator=generator)]


def repa_loss(proj, target):
    """proj (B, L, D) projected DiT tokens; target (B, D, gh, gw) DAv2 tokens (last
    intermediate layer). 1 - cosine, averaged over tokens."""
    tgt = target.flatten(2).transpose(1, 2)
    return (1 - F.cosine_similarity(proj, tgt.detach(), dim=-1)).mean()


def rollout_target(x, d1, eps, t, sigma_min):
    """(d1 + sigma_min eps - x_t) / (1 - t): the straight line from the state x_t to the end of
    the path. On the path (x_t = tfm_path) it equals tfm_target; off it (a sampler state) it is
    the velocity whose remaining Euler steps land on the ground truth."""
    t = t.view(-1, 1, 1, 1)
    return (d1 + sigma_min * eps - x) / (1 - t)


def _dit_inputs(model, lookup, scale, lp, rp, x):
    """The sampler's conditioning (StereoFlow.dit_inputs), C upsampled as the DiT reads it."""
    cost, unc = model.dit_inputs(lookup, scale, lp, rp, x)
    return ops.nearest_up(cost, scale), unc


def _dit_loss(model, dit, prior, gt, valid, lookup, scale, lp, rp, generator, repa_tokens,
              norm="l2", t_grid=None, rollout=False):
    """One TFM training sample for one stage: d0 = prior (detached), d1 = gt. With rollout
    (t on the sampler grid k/N), x_t is the sampler's own state after k Euler steps from
    x_0 = d0 + sigma_max eps (no grad) instead of the path's, and the target is
    rollout_target: the model learns to correct its own earlier steps."""
    cfg = model.cfg
    sm = cfg["sampler"]
    B = prior.shape[0]
    d0 = prior.detach()
    d1 = torch.where(valid > 0.5, gt, d0)
    eps = torch.randn(d0.shape, generator=generator)
    t = sample_t(B, generator, t_grid)
    if rollout:
        n = cfg["sampler"]["steps"]
        k = torch.round(t * n).long()
        xt = d0 + sm["sigma_max"] * eps
        with torch.no_grad():
            for j in range(int(k.max())):
                tj = torch.full((B,), j / n)
                v = dit(xt, tj, *_dit_inputs(model, lookup, scale, lp, rp, xt))
                xt = torch.where((k > j).view(-1, 1, 1, 1), xt + v / n, xt)
        u = rollout_target(xt, d1, eps, t, sm["sigma_min"])
    else:
        xt = tfm_path(d0, d1, eps, t, sm["sigma_min"], sm["sigma_max"])
        u = tfm_target(d0, d1, eps, sm["sigma_min"], sm["sigma_max"])
    v, repa = dit(xt, t, *_dit_inputs(model, lookup, scale, lp, rp, xt), want_repa=True)
    loss = tfm_loss(v, u, valid, norm)
    rl = None
    if repa is not None and repa_tokens is not None:
        rl = repa_loss(repa, repa_tokens[:B])
    return loss, rl


def _padded_targets(model, f, gt, valid):
    """gt and valid padded like the images; the padding itself is not valid."""
    pads = f["pads"]
    gt_p = ops.pad_image(gt, model.cfg["pad_multiple"])[0]
    valid_p = F.pad(valid, [pads[2], pads[3], pads[0], pads[1]])
    return gt_p, valid_p


def _stage1_matching(model, f, gt_p, valid_p, iters):
    """Stage-1 GRU from the GEV's soft-argmin; its sequence loss over the initial
    disparity and every iteration. Returns (prior1, lookup1, loss)."""
    cfg = model.cfg
    s1, lc = cfg["stage1"], cfg["loss"]
    guide = guidance_maps(cfg, f["dfeats"], f["cfeats"])
    ml, mr, gev, init = model.stage1(f["fl"], f["fr"], guide)
    o = model.stage1_level_offset()
    n1 = s1["gru_levels"]
    zqr1 = apply_zqr(model.stage1.context_zqr_convs, f["inp"][o:o + n1])
    look1 = ops.GeoLookup(gev, ml, mr, s1["corr_radius"], s1["corr_levels"])
    clip1 = (2 ** (s1["corr_levels"] - 1)) * s1["corr_radius"] if s1["clip_update"] else None
    _, prior1, preds1 = model.run_gru(model.stage1.update_block, f["net"][o:o + n1], zqr1, look1,
                                      init, iters, s1["scale"], clip1, None, "",
                                      all_masks=True)
    init_up = F.interpolate(init * s1["scale"], scale_factor=s1["scale"], mode="nearest")
    loss = matching_loss([init_up] + preds1, gt_p, valid_p, lc["gamma"], lc["max_disp_valid"])
    return prior1, look1, loss


def _stage2_matching(model, f, start, gt_p, valid_p, iters):
    """Stage-2 GRU from `start` (full resolution, no grad through it); its sequence loss.
    Returns (prior2, lookup2, loss)."""
    cfg = model.cfg
    s2, lc = cfg["stage2"], cfg["loss"]
    sc2 = s2["scale"]
    d2 = F.avg_pool2d(start, sc2, sc2) / sc2
    n2 = s2["gru_levels"]
    zqr2 = apply_zqr(model.context_zqr_convs, f["inp"][:n2])
    look2 = ops.CorrLookup(f["fl"], f["fr"], s2["corr_radius"], s2["corr_levels"])
    clip2 = (2 ** (s2["corr_levels"] - 1)) * s2["corr_radius"] if s2["clip_update"] else None
    _, prior2, preds2 = model.run_gru(model.update_block, f["net"][:n2], zqr2, look2, d2,
                                      iters, sc2, clip2, None, "", all_masks=True)
    loss = matching_loss(preds2, gt_p, valid_p, lc["gamma"], lc["max_disp_valid"])
    return prior2, look2, loss


def matching_losses(model, left, right, gt, valid, iters=None):
    """The matching network alone (no StereoDiT): stage-1 sequence loss, stage 2 started
    from the detached stage-1 prior, stage-2 sequence loss (phase 1 of the trainer)."""
    iters = iters or model.cfg["iters"]
    f = model.features(left, right)
    gt_p, valid_p = _padded_targets(model, f, gt, valid)
    prior1, _, match1 = _stage1_matching(model, f, gt_p, valid_p, iters[0])
    _, _, match2 = _stage2_matching(model, f, prior1.detach(), gt_p, valid_p, iters[1])
    return {"match1": match1, "match2": match2, "total": match1 + match2}


def training_losses(model, left, right, gt, valid, generator, iters=None, tfm_norm="l2",
                    t_grid=None, rollout=False):
    """gt, valid: (B,1,H,W) at the input size (cropped). Returns a dict of losses and 'total'.
    Stage priors come from the GRUs (all iterations upsampled for the matching loss); each
    StereoDiT is trained with TFM at a random t (uniform, or from t_grid) from its own stage's
    prior, with the squared ("l2") or absolute ("l1") velocity error (rollout: see _dit_loss)."""
    cfg = model.cfg
    iters = iters or cfg["iters"]
    s1, s2 = cfg["stage1"], cfg["stage2"]
    lc = cfg["loss"]
    f = model.features(left, right)
    lp, rp = f["lp"], f["rp"]
    gt_p, valid_p = _padded_targets(model, f, gt, valid)
    prior1, look1, match1 = _stage1_matching(model, f, gt_p, valid_p, iters[0])
    out = {"match1": match1}
    repa_tokens = f["dfeats"]["vit_tokens_last"] if f["dfeats"] is not None else None
    out["tfm1"], r1 = _dit_loss(model, model.dit1, prior1, gt_p, valid_p, look1, s1["scale"],
                                lp, rp, generator, repa_tokens, tfm_norm, t_grid, rollout)
    # stage 2 starts from the stage-1 prior refined by one DiT sampling pass (no grad)
    with torch.no_grad():
        eps = torch.randn(prior1.shape, generator=generator)
        x1 = model.run_sampler(model.dit1, prior1.detach(), look1, s1["scale"], lp, rp, eps,
                               cfg["sampler"]["steps"], None, "")
    prior2, look2, out["match2"] = _stage2_matching(model, f, x1, gt_p, valid_p, iters[1])
    out["tfm2"], r2 = _dit_loss(model, model.dit2, prior2, gt_p, valid_p, look2, s2["scale"],
                                lp, rp, generator, repa_tokens, tfm_norm, t_grid, rollout)
    total = out["match1"] + out["match2"] + lc["tfm_weight"] * (out["tfm1"] + out["tfm2"])
    w = cfg["repa"]["weight"]
    for k, r in (("repa1", r1), ("repa2", r2)):
        if r is not None:
            out[k] = r
            total = total + w * r
    out["total"] = total
    return out
