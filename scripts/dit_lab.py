#!/usr/bin/env python3
"""A quick bench for StereoDiT_1/4 training recipes on a frozen matcher.

Phase 2 of a run (`train.py --full-train dit`) spends most of each step in the frozen
matcher's forward pass. This script runs that pass once per batch, keeps what StereoDiT_1/4
reads (images, stage-2 prior, correlation pyramid, targets), and then trains only
StereoDiT_1/4 on the cached batches with a given recipe, so that recipes can be compared in
minutes instead of hours. Every --eval-every steps it prints and appends to --out the EPE and
bad-2 of the prior, of x0 = prior + sigma_max * eps (what v = 0 returns) and of the sampler's
output, for the live weights and their EMA, on held-out synthetic pairs and on Motorcycle
(validation only: never trained on). Noise is fixed per evaluation pair.

  .venv-ref/bin/python scripts/dit_lab.py training/stereoflow-cpu/ckpt.pt --cache runs/lab/cache.pt \
      --steps 400 --lr 3e-4 --out runs/lab/base.csv

The cache (--cache) is built on first use with the run's data settings (320x256, batch 4,
max disparity 96, profile v2, seed --train-seed, which is not a training seed of the run).
"""
import argparse
import copy
import csv
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..")))
from scripts.reference import ops  # noqa: E402
from scripts.reference.losses import (_dit_loss, _padded_targets, _stage1_matching,  # noqa: E402
                                      _stage2_matching)
from scripts.synth.dataset import SynthStream  # noqa: E402
from scripts.train import (EMA, DisparityInputBoost, _to_t, folder_samples,  # noqa: E402
                           load_for_eval, make_scheduler, synth_samples, tfm_t_grid)


@torch.no_grad()
def stage2_inputs(model, left, right, gt, valid, noise_seed):
    """What StereoDiT_1/4 reads for one batch, from the frozen matcher (stage 1's sampler
    included, with noise from noise_seed)."""
    cfg = model.cfg
    iters = cfg["iters"]
    f = model.features(left, right)
    gt_p, valid_p = _padded_targets(model, f, gt, valid)
    prior1, look1, _ = _stage1_matching(model, f, gt_p, valid_p, iters[0])
    eps = torch.randn(prior1.shape, generator=torch.Generator().manual_seed(noise_seed))
    x1 = model.run_sampler(model.dit1, prior1, look1, cfg["stage1"]["scale"], f["lp"], f["rp"],
                           eps, cfg["sampler"]["steps"], None, "")
    prior2, look2, _ = _stage2_matching(model, f, x1, gt_p, valid_p, iters[1])
    return dict(lp=f["lp"], rp=f["rp"], gt=gt_p, valid=valid_p, prior=prior2, look=look2,
                pads=f["pads"])


def build_cache(model, a):
    W, H = 320, 256
    data = SynthStream(seed=a.train_seed, width=W, height=H, batch=4, max_disp=96.0,
                       profile="v2")
    train = []
    t0 = time.time()
    for i in range(a.train_batches):
        left, right, gt, valid, _ = data.batch_at(i)
        train.append(stage2_inputs(model, left, right, gt, valid, 10_000 + i))
        if (i + 1) % 10 == 0:
            print("cached %d/%d training batches (%.0f s)" % (i + 1, a.train_batches,
                                                             time.time() - t0), flush=True)
    evals = {}
    seed, count = (int(v) for v in a.heldout.split(":"))
    evals["heldout"] = [_eval_item(model, l, r, gt, i)
                        for i, (_, l, r, gt, _) in enumerate(synth_samples(count, seed, W, H, 96.0,
                                                                           "v2"))]
    if a.motorcycle:
        evals["motorcycle"] = [_eval_item(model, l, r, gt, 0)
                               for _, l, r, gt, _ in folder_samples(a.motorcycle)]
    return dict(train=train, evals=evals)


def _eval_item(model, l, r, gt, i):
    valid = np.isfinite(gt)
    g = torch.from_numpy(np.where(valid, gt, 0).astype(np.float32))[None, None]
    v = torch.from_numpy(valid.astype(np.float32))[None, None]
    return stage2_inputs(model, _to_t(l), _to_t(r), g, v, 20_000 + i)


@torch.no_grad()
def evaluate(model, items, dit):
    """Pixel-pooled EPE and bad-2 over valid pixels of prior, x0 and the sampler's output."""
    sm = model.cfg["sampler"]
    sums = {k: np.zeros(3) for k in ("prior", "x0", "out")}
    for j, it in enumerate(items):
        eps = torch.randn(it["prior"].shape, generator=torch.Generator().manual_seed(30_000 + j))
        out = model.run_sampler(dit, it["prior"], it["look"], model.cfg["stage2"]["scale"],
                                it["lp"], it["rp"], eps, sm["steps"], None, "")
        m = it["valid"] > 0.5
        for k, d in (("prior", it["prior"]), ("x0", it["prior"] + sm["sigma_max"] * eps),
                     ("out", out)):
            e = (d - it["gt"]).abs()[m]
            sums[k] += np.array([float(e.sum()), float((e > 2).sum()), e.numel()])
    return {k: (s[0] / s[2], 100 * s[1] / s[2]) for k, s in sums.items()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("ckpt", help="a run checkpoint (its EMA weights): the frozen matcher")
    ap.add_argument("--cache", required=True, help="cached inputs (built if missing)")
    ap.add_argument("--train-batches", type=int, default=120)
    ap.add_argument("--train-seed", type=int, default=7)
    ap.add_argument("--heldout", default="2000001:12", help="SEED:COUNT, 320x256, profile v2")
    ap.add_argument("--motorcycle", default="tests/data/motorcycle")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--lr", type=float, default=3e-4, help="one-cycle peak learning rate")
    ap.add_argument("--pct-start", type=float, default=0.05)
    ap.add_argument("--div-factor", type=float, default=25.0)
    ap.add_argument("--final-div-factor", type=float, default=1e3)
    ap.add_argument("--wdecay", type=float, default=1e-5)
    ap.add_argument("--clip", type=float, default=1.0)
    ap.add_argument("--ema", type=float, default=0.99)
    ap.add_argument("--input-gain", type=float, default=1.0, help="DisparityInputBoost gain")
    ap.add_argument("--sigma-max", type=float, default=None, help="override the sampler's")
    ap.add_argument("--s-d", type=float, default=None,
                    help="override the StereoDiT's disparity scale s_d (input / s_d, output * s_d)")
    ap.add_argument("--tfm-t", choices=["grid", "rollout"], default="rollout")
    ap.add_argument("--tfm-norm", choices=["l1", "l2"], default="l1")
    ap.add_argument("--init-dit", help="a checkpoint whose StereoDiT_1/4 (EMA) to start from")
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="CSV of the evaluations")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    model = load_for_eval(a.ckpt)
    if os.path.exists(a.cache):
        cache = torch.load(a.cache, weights_only=False)
    else:
        cache = build_cache(model, a)
        os.makedirs(os.path.dirname(os.path.abspath(a.cache)), exist_ok=True)
        torch.save(cache, a.cache + ".tmp")
        os.replace(a.cache + ".tmp", a.cache)
    if a.sigma_max is not None:
        model.cfg["sampler"]["sigma_max"] = a.sigma_max
    if a.init_dit:
        ck = torch.load(a.init_dit, map_location="cpu", weights_only=False)
        sd = {k[len("dit2."):]: v.float() for k, v in ck["ema"]["state"].items()
              if k.startswith("dit2.")}
        model.dit2.load_state_dict(sd)
    dit = model.dit2
    if a.s_d is not None:
        model.cfg["s_d"] = dit.s_d = a.s_d
    model.eval()
    dit.train()
    params = list(dit.parameters())
    # train.py's optimizer and one-cycle schedule, over StereoDiT_1/4's parameters only
    opt = torch.optim.AdamW(params, lr=a.lr / a.div_factor, weight_decay=a.wdecay, eps=1e-8)
    sched = make_scheduler(opt, a, a.steps)
    ema = EMA(dit, a.ema)
    ema_dit = copy.deepcopy(dit).eval()
    boost = DisparityInputBoost(model, a.input_gain)
    gen = torch.Generator().manual_seed(a.seed)
    train = cache["train"]
    grid = tfm_t_grid(a, model.cfg)
    writer = None
    if a.out:
        os.makedirs(os.path.dirname(os.path.abspath(a.out)), exist_ok=True)
        fh = open(a.out, "w", newline="")
    losses = []
    t0 = time.time()
    for step in range(a.steps + 1):
        if step % a.eval_every == 0 or step == a.steps:
            ema_dit.load_state_dict(ema.state)
            row = {"step": step, "minutes": round((time.time() - t0) / 60, 2),
                   "loss": round(float(np.mean(losses)), 4) if losses else ""}
            dit.eval()
            for name, items in cache["evals"].items():
                for tag, net in (("live", dit), ("ema", ema_dit)):
                    r = evaluate(model, items, net)
                    for k, (epe, b2) in r.items():
                        if tag == "ema" and k != "out":
                            continue
                        key = "%s_%s" % (name, k if k != "out" else tag)
                        row[key + "_epe"] = round(epe, 4)
                        row[key + "_bad2"] = round(b2, 3)
            dit.train()
            losses = []
            print(" ".join("%s=%s" % kv for kv in row.items()), flush=True)
            if a.out:
                if writer is None:
                    writer = csv.DictWriter(fh, fieldnames=list(row))
                    writer.writeheader()
                writer.writerow(row)
                fh.flush()
        if step == a.steps:
            break
        it = train[step % len(train)]
        loss, _ = _dit_loss(model, dit, it["prior"], it["gt"], it["valid"], it["look"],
                            model.cfg["stage2"]["scale"], it["lp"], it["rp"], gen, None,
                            a.tfm_norm, grid, a.tfm_t == "rollout")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, a.clip)
        boost.before_step()
        opt.step()
        boost.after_step()
        sched.step()
        ema.update(dit)
        losses.append(float(loss.detach()))


if __name__ == "__main__":
    main()
