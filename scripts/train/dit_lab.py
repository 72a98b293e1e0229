#!/usr/bin/env python3
"""Trains one StereoDiT (--stage 1: StereoDiT_1/8, 2: StereoDiT_1/4) on a frozen matcher.

Phase 2 of a run (`train.py --full-train dit`) spends most of each step in the frozen
matcher's forward pass. This script runs that pass once per batch, keeps what the stage's
StereoDiT reads (images, the stage's prior, its lookup, targets), and then trains only that
StereoDiT on the cached batches, ten times faster per step: a bench for recipes, and the
way the shipped StereoDiTs are trained (scripts/train/train_dits.sh). Every
--eval-every steps it prints and appends to --out the EPE and bad-2 of the prior, of
x0 = prior + sigma_max * eps (what v = 0 returns) and of the sampler's output, for the live
weights and their EMA, on held-out synthetic pairs and on Motorcycle (validation only: never
trained on). Noise is fixed per evaluation pair. --save writes the input checkpoint with this
StereoDiT's EMA weights (and the config's photometric input) in place: the next stage's
input, and what scripts/train/export_weights.py exports. The input is a run checkpoint (.pt),
an earlier --save, or exported weights (.safetensors: the shipped file carries the matcher
of the run's phase-1 end in f16); --fresh starts the trained StereoDiT untrained instead of
from the input's.

  .venv-ref/bin/python scripts/train/dit_lab.py weights/stereoflow-cpu.safetensors --stage 1 \
      --fresh --cache runs/lab/cache1.pt --photometric lk --steps 600 --save runs/lab/dit1.pt
  .venv-ref/bin/python scripts/train/dit_lab.py runs/lab/dit1.pt --stage 2 --fresh \
      --cache runs/lab/cache2-dit1.pt --steps 600 --save runs/lab/dits.pt

The cache (--cache) is built on first use with the run's data settings (320x256, batch 4,
max disparity 96, profile v2, seed --train-seed, which is not a training seed of the run);
a stage-2 cache holds stage 1's sampler output, so it belongs to one StereoDiT_1/8. A cache
keeps a fingerprint of what it was built from and is refused for other weights, config or
data arguments.
"""
import argparse
import copy
import csv
import hashlib
import json
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.abspath(os.path.join(os.path.dirname(__file__), "..", "..")))
from scripts.reference import ops  # noqa: E402
from scripts.reference.losses import (_dit_loss, _padded_targets, _stage1_matching,  # noqa: E402
                                      _stage2_matching)
from scripts.reference.model import StereoFlow  # noqa: E402
from scripts.train.synth.dataset import SynthStream  # noqa: E402
from scripts.train.train import (EMA, DisparityInputBoost, _to_t, folder_samples,  # noqa: E402
                                 load_for_eval, make_scheduler, synth_samples, tfm_t_grid,
                                 training_init_)


@torch.no_grad()
def stage_inputs(model, stage, left, right, gt, valid, noise_seed):
    """What the StereoDiT of `stage` reads for one batch, from the frozen matcher (for stage 2,
    stage 1's sampler included, with noise from noise_seed)."""
    cfg = model.cfg
    iters = cfg["iters"]
    f = model.features(left, right)
    gt_p, valid_p = _padded_targets(model, f, gt, valid)
    prior, look, _ = _stage1_matching(model, f, gt_p, valid_p, iters[0])
    if stage == 2:
        eps = torch.randn(prior.shape, generator=torch.Generator().manual_seed(noise_seed))
        x1 = model.run_sampler(model.dit1, prior, look, cfg["stage1"]["scale"], f["lp"],
                               f["rp"], eps, cfg["sampler"]["steps"], None, "")
        prior, look, _ = _stage2_matching(model, f, x1, gt_p, valid_p, iters[1])
    return dict(lp=f["lp"], rp=f["rp"], gt=gt_p, valid=valid_p, prior=prior, look=look,
                pads=f["pads"])


def cache_key(model, a):
    """What a cache holds depends on: the stage, the data arguments, the config and the
    weights of the pass it caches (the matcher; for stage 2 StereoDiT_1/8 as well)."""
    h = hashlib.sha1(json.dumps([a.stage, a.train_batches, a.train_seed, a.heldout, a.motorcycle,
                                 model.cfg], sort_keys=True).encode())
    for k, v in sorted(model.state_dict().items()):
        if k.startswith("dit2.") or (a.stage == 1 and k.startswith("dit1.")):
            continue
        h.update(k.encode())
        h.update(v.detach().float().contiguous().numpy().tobytes())
    return h.hexdigest()


def build_cache(model, a):
    W, H = 320, 256
    data = SynthStream(seed=a.train_seed, width=W, height=H, batch=4, max_disp=96.0,
                       profile="v2")
    train = []
    t0 = time.time()
    for i in range(a.train_batches):
        left, right, gt, valid, _ = data.batch_at(i)
        train.append(stage_inputs(model, a.stage, left, right, gt, valid, 10_000 + i))
        if (i + 1) % 10 == 0:
            print("cached %d/%d training batches (%.0f s)" % (i + 1, a.train_batches,
                                                             time.time() - t0), flush=True)
    evals = {}
    seed, count = (int(v) for v in a.heldout.split(":"))
    evals["heldout"] = [_eval_item(model, a.stage, l, r, gt, i)
                        for i, (_, l, r, gt, _) in enumerate(synth_samples(count, seed, W, H, 96.0,
                                                                           "v2"))]
    if a.motorcycle:
        evals["motorcycle"] = [_eval_item(model, a.stage, l, r, gt, 0)
                               for _, l, r, gt, _ in folder_samples(a.motorcycle)]
    return dict(stage=a.stage, train=train, evals=evals)


def _eval_item(model, stage, l, r, gt, i):
    valid = np.isfinite(gt)
    g = torch.from_numpy(np.where(valid, gt, 0).astype(np.float32))[None, None]
    v = torch.from_numpy(valid.astype(np.float32))[None, None]
    return stage_inputs(model, stage, _to_t(l), _to_t(r), g, v, 20_000 + i)


@torch.no_grad()
def evaluate(model, scale, items, dit):
    """Pixel-pooled EPE and bad-2 over valid pixels of prior, x0 and the sampler's output."""
    sm = model.cfg["sampler"]
    sums = {k: np.zeros(3) for k in ("prior", "x0", "out")}
    for j, it in enumerate(items):
        eps = torch.randn(it["prior"].shape, generator=torch.Generator().manual_seed(30_000 + j))
        out = model.run_sampler(dit, it["prior"], it["look"], scale,
                                it["lp"], it["rp"], eps, sm["steps"], None, "")
        for k, d in (("prior", it["prior"]), ("x0", it["prior"] + sm["sigma_max"] * eps),
                     ("out", out)):
            sums[k] += error_sums(d, it)
    return {k: (s[0] / s[2], 100 * s[1] / s[2]) for k, s in sums.items()}


def error_sums(disp, item):
    """(sum of |error|, count of errors > 2 px, count) over the item's valid pixels."""
    e = (disp - item["gt"]).abs()[item["valid"] > 0.5]
    return np.array([float(e.sum()), float((e > 2).sum()), e.numel()])


def widen_photometric(model, photometric):
    """Switch the config to `photometric` and give both StereoDiTs the matching U columns in
    dec_embed (shared ones keep their weights, added ones start at zero) and dec_skip (zero):
    widening abs -> lk leaves the outputs unchanged until training moves them (narrowing
    drops the step and confidence columns and the skip)."""
    cfg = model.cfg
    old = ops.photometric_channels(cfg)
    cfg["dit"]["photometric"] = photometric
    new = ops.photometric_channels(cfg)
    if new == old:
        return
    for dit in (model.dit1, model.dit2):
        lin = dit.dec_embed
        k2 = dit.K * dit.K
        u0 = lin.in_features - k2 - old  # first U column
        w = torch.zeros(lin.out_features, u0 + new + k2)
        keep = min(old, new)
        w[:, :u0 + keep] = lin.weight.data[:, :u0 + keep]
        w[:, u0 + new:] = lin.weight.data[:, u0 + old:]
        dit.dec_embed = torch.nn.Linear(w.shape[1], lin.out_features)
        dit.dec_embed.weight.data.copy_(w)
        dit.dec_embed.bias.data.copy_(lin.bias.data)
        dit.Cu = new
        dit.dec_skip = None
        if new > 1:
            dit.dec_skip = torch.nn.Linear(new, 1, bias=False)
            torch.nn.init.zeros_(dit.dec_skip.weight)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("ckpt", help="a run checkpoint (its EMA weights: the frozen matcher and the "
                                 "other StereoDiT), an earlier --save, or exported weights "
                                 "(.safetensors, e.g. weights/stereoflow-cpu.safetensors)")
    ap.add_argument("--stage", type=int, choices=[1, 2], default=2,
                    help="train StereoDiT_1/8 (1) or StereoDiT_1/4 (2)")
    ap.add_argument("--cache", required=True, help="cached inputs (built if missing)")
    ap.add_argument("--train-batches", type=int, default=120)
    ap.add_argument("--train-seed", type=int, default=7)
    ap.add_argument("--heldout", default="2000001:12", help="SEED:COUNT, 320x256, profile v2")
    ap.add_argument("--motorcycle", default="tests/data/motorcycle")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--use-batches", type=int, default=None,
                    help="train on the first N cached batches only (N = 1: can it fit one batch?)")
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
    ap.add_argument("--photometric", choices=["abs", "lk"], default=None,
                    help="override dit.photometric (the StereoDiT's U input; the new columns of "
                         "dec_embed start at zero)")
    ap.add_argument("--tfm-t", choices=["grid", "rollout"], default="rollout")
    ap.add_argument("--tfm-norm", choices=["l1", "l2"], default="l1")
    ap.add_argument("--init-dit", help="a checkpoint whose StereoDiT of --stage (EMA) to start from")
    ap.add_argument("--fresh", action="store_true",
                    help="start the StereoDiT of --stage untrained (PyTorch's default init, zero "
                         "output head: what a run's phase 1 leaves), not from the input's weights")
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", help="CSV of the evaluations")
    ap.add_argument("--save", help="write the checkpoint with this StereoDiT's EMA weights here")
    ap.add_argument("--lk-oracle", action="store_true",
                    help="print the EPE / bad-2 of prior + ops.lk_features' step on the "
                         "evaluation pairs (no StereoDiT, no training) and stop")
    a = ap.parse_args()
    if a.use_batches is not None and a.use_batches < 1:
        raise SystemExit("--use-batches: at least 1")
    if a.fresh and a.init_dit:
        raise SystemExit("--fresh and --init-dit: one start for the StereoDiT, not both")
    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    model = load_for_eval(a.ckpt)
    name = "dit%d" % a.stage
    if a.init_dit:
        ck = torch.load(a.init_dit, map_location="cpu", weights_only=False)
        sd = {k[len(name) + 1:]: v.float() for k, v in ck["ema"]["state"].items()
              if k.startswith(name + ".")}
        getattr(model, name).load_state_dict(sd)
    # config overrides first: the cache (stage 2: stage 1's sampler) is built with them
    if a.sigma_max is not None:
        model.cfg["sampler"]["sigma_max"] = a.sigma_max
    if a.photometric is not None:
        widen_photometric(model, a.photometric)
    if a.fresh:
        # built after the overrides, so its shapes follow the config it is trained under
        torch.manual_seed(a.seed)
        setattr(model, name, getattr(training_init_(StereoFlow(model.cfg)), name))
    dit = getattr(model, name)
    if a.s_d is not None:
        model.cfg["s_d"] = model.dit1.s_d = model.dit2.s_d = a.s_d
    scale = model.cfg["stage%d" % a.stage]["scale"]
    key = cache_key(model, a)
    if os.path.exists(a.cache):
        cache = torch.load(a.cache, weights_only=False)
        if cache.get("key") != key:
            raise SystemExit("%s was built from other weights, config or data arguments than "
                             "these (stage %d); delete it to rebuild" % (a.cache, a.stage))
    else:
        cache = build_cache(model, a)
        cache["key"] = key
        os.makedirs(os.path.dirname(os.path.abspath(a.cache)), exist_ok=True)
        torch.save(cache, a.cache + ".tmp")
        os.replace(a.cache + ".tmp", a.cache)
    model.eval()
    dit.train()
    params = list(dit.parameters())
    if a.lk_oracle:
        for name, items in cache["evals"].items():
            sums = {k: np.zeros(3) for k in ("prior", "prior+lk_step")}
            for it in items:
                step = ops.lk_features(it["lp"], it["rp"], it["prior"])[:, 1:2]
                for k, d in (("prior", it["prior"]), ("prior+lk_step", it["prior"] + step)):
                    sums[k] += error_sums(d, it)
            print(name, " ".join("%s %.4f px / %.2f %%" % (k, v[0] / v[2], 100 * v[1] / v[2])
                                 for k, v in sums.items()))
        return
    # train.py's optimizer and one-cycle schedule, over this StereoDiT's parameters only
    opt = torch.optim.AdamW(params, lr=a.lr / a.div_factor, weight_decay=a.wdecay, eps=1e-8)
    sched = make_scheduler(opt, a, a.steps)
    ema = EMA(dit, a.ema)
    ema_dit = copy.deepcopy(dit).eval()
    boost = DisparityInputBoost(model, a.input_gain)
    gen = torch.Generator().manual_seed(a.seed)
    train = cache["train"][:a.use_batches]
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
                    r = evaluate(model, scale, items, net)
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
                            scale, it["lp"], it["rp"], gen, None,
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
        if (step + 1) % 25 == 0:
            print("step %d loss(last 25) %.4f" % (step + 1, np.mean(losses[-25:])), flush=True)
    if a.save:
        save_checkpoint(a, model, dit, ema)


def save_checkpoint(a, model, dit, ema):
    """The input's config and EMA weights with this StereoDiT's EMA in place, in the layout
    load_for_eval and export_weights.py read. Of the input only its "state" (step, phase) and
    "lab" (earlier dit_lab.py arguments) entries are carried over; exported weights
    (.safetensors) have neither."""
    src = {}
    if not a.ckpt.endswith(".safetensors"):
        src = torch.load(a.ckpt, map_location="cpu", weights_only=False)
    dit.load_state_dict(ema.state)
    st = dict(src.get("state", {}))
    done = "dit-lab stage %d (%d steps)" % (a.stage, a.steps)
    st["phase"] = "%s + %s" % (st["phase"], done) if st.get("phase") else done
    labs = list(src.get("lab", [])) + [{k: v for k, v in vars(a).items()}]
    out = {"format": "dit-lab", "config": model.cfg, "ema": {"state": model.state_dict()},
           "state": st, "lab": labs}
    os.makedirs(os.path.dirname(os.path.abspath(a.save)), exist_ok=True)
    torch.save(out, a.save + ".tmp")
    os.replace(a.save + ".tmp", a.save)
    print("wrote %s" % a.save, flush=True)


if __name__ == "__main__":
    main()
