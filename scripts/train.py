"""Train StereoFlow (the PyTorch reference) on on-the-fly synthetic scenes (scripts/synth).

    python scripts/train.py --config stereoflow-tiny --out runs/NAME --threads 1 \
        --budget-minutes 110 [--resume] [--stage1-fraction 0.4] [--crop 256x192] [--batch 4] \
        [--lr 4e-4]
    python scripts/train.py --eval runs/NAME/ckpt.pt|weights.safetensors --data DIR [--limit N]

The paper's schedule, scaled down to a wall-clock budget:
- phase 1 ("matching"): the matching network (encoders, stage-1 volume + GRU, stage-2 GRU;
  no StereoDiT) with the matching loss (gamma-0.9 sequence loss over the GRU iterations of
  both stages; stage 2 starts from the detached stage-1 prior);
- phase 2 ("full"): every parameter with scripts.reference.losses.training_losses (matching
  losses of both stages + the TFM losses of StereoDiT_1/8 and StereoDiT_1/4).
Each phase: AdamW + OneCycleLR (linear anneal) whose length is estimated from the step time
measured over a few warm-up steps and the phase's share of the budget; a phase also ends when
its share of time is spent. EMA of the weights (and BN statistics) is what is checkpointed for
inference, evaluated and exported. Checkpoints (model, EMA, optimizer, scheduler, step, phase,
RNG states, elapsed time) every --ckpt-minutes to OUT/ckpt.pt; --resume continues from it.
Logs: OUT/log.jsonl. At the end: OUT/weights-f16.safetensors (EMA, manifest inference tensors
only, f16, config JSON in metadata "config").
"""
import argparse
import json
import math
import os
import sys
import time

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), ".."))
if REPO not in sys.path:
    sys.path.insert(0, REPO)

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from scripts.reference import ops  # noqa: E402
from scripts.reference.config import REPO_ROOT, config_json, load_config  # noqa: E402
from scripts.reference.losses import matching_losses, training_losses  # noqa: E402
from scripts.reference.model import StereoFlow, Taps  # noqa: E402
from scripts.reference.sfio import save_safetensors  # noqa: E402
from scripts.synth.dataset import SynthStream  # noqa: E402
from scripts.synth.textures import library  # noqa: E402

PHASES = ["matching", "full"]
WARMUP_STEPS = 4  # per phase; the first is not timed


# ----------------------------------------------------------------------------- model helpers
def training_init_(model):
    """PyTorch default init, except each StereoDiT's output head starts at zero (v = 0: the
    sampler starts as the identity on its prior, like DiT's zero-initialised final layer)."""
    with torch.no_grad():
        for dit in (model.dit1, model.dit2):
            dit.dec_head.weight.zero_()
            dit.dec_head.bias.zero_()
    return model


DIT = ("dit1.", "dit2.")


def phase_params(model, phase, full_train="all"):
    """Phase 1 trains the matching network; phase 2 everything, or (full_train="dit") only
    the StereoDiTs on a frozen matcher."""
    if phase == "matching":
        return [p for n, p in model.named_parameters() if not n.startswith(DIT)]
    if full_train == "dit":
        return [p for n, p in model.named_parameters() if n.startswith(DIT)]
    return [p for p in model.parameters()]


def set_phase_mode(model, phase, full_train):
    """Train mode, except a frozen matcher (phase 2 with full_train="dit"): its BatchNorms keep
    their running statistics and its parameters get no gradient."""
    model.train()
    frozen = phase == "full" and full_train == "dit"
    for name, module in model.named_children():
        if frozen and name not in ("dit1", "dit2"):
            module.eval()
    for n, p in model.named_parameters():
        p.requires_grad_(not (frozen and not n.startswith(DIT)))


class DisparityInputBoost:
    """Multiplies the optimizer's update of the weights that read the disparity d_t/s_d (each
    StereoDiT's patch embedding, and the d_t column of its pixel-decoder embedding) by `gain`.
    With s_d = 64 px a 1 px change of d_t is 0.016 input units; at the default init
    (|w| ~ 1/sqrt(fan_in)) and Adam steps of ~lr, those weights cannot grow in a few thousand
    steps to resolve the sampler's sigma_max = 1 px noise. Scaling their updates is Adam on a
    reparameterised input (w = gain * w'), so it leaves the model and the contract unchanged."""

    def __init__(self, model, gain):
        self.gain = float(gain)
        self.items = []
        for dit in (model.dit1, model.dit2):
            self.items.append((dit.x_embedder.proj.weight, (slice(None),)))
            self.items.append((dit.dec_embed.weight, (slice(None), 0)))
        self.old = None

    def before_step(self):
        if self.gain != 1.0:
            self.old = [p.detach()[i].clone() for p, i in self.items]

    @torch.no_grad()
    def after_step(self):
        if self.gain != 1.0:
            for (p, i), o in zip(self.items, self.old):
                p[i] = o + self.gain * (p[i] - o)


class EMA:
    """Exponential moving average of the state dict (float tensors averaged, others copied).
    decay_t = min(decay, (1 + n) / (10 + n)) for the n-th update."""

    def __init__(self, model, decay):
        self.decay = decay
        self.n = 0
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    @torch.no_grad()
    def update(self, model):
        self.n += 1
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for k, v in model.state_dict().items():
            e = self.state[k]
            if v.dtype.is_floating_point:  # parameters and BN running statistics
                e.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                e.copy_(v)

    def state_dict(self):
        return {"decay": self.decay, "n": self.n, "state": self.state}

    def load_state_dict(self, s):
        self.decay, self.n = s["decay"], s["n"]
        self.state = {k: v.clone() for k, v in s["state"].items()}


def manifest_entries(cfg):
    with open(os.path.join(REPO_ROOT, "weights-spec", "manifests", cfg["name"] + ".json")) as f:
        return json.load(f)["tensors"]


def export_f16(state, cfg, path, extra_meta=None):
    """Inference tensors of the manifest, f16, config JSON in metadata 'config'."""
    tensors = {}
    for e in manifest_entries(cfg):
        if e["role"] != "inference":
            continue
        t = state[e["name"]]
        assert list(t.shape) == e["shape"], (e["name"], t.shape, e["shape"])
        tensors[e["name"]] = t.detach().to(torch.float16)
    meta = {"config": config_json(cfg)}
    meta.update(extra_meta or {})
    tmp = path + ".tmp"
    save_safetensors(tmp, tensors, meta)
    os.replace(tmp, path)
    return tensors


# ----------------------------------------------------------------------------- trainer
class Logger:
    def __init__(self, path):
        self.f = open(path, "a")

    def __call__(self, **kw):
        kw.setdefault("time", round(time.time(), 3))
        self.f.write(json.dumps(kw, sort_keys=True) + "\n")
        self.f.flush()


def tfm_t_grid(a, cfg):
    """None (t uniform on [0, 1)) or the sampler's own times k/N."""
    if a.tfm_t == "uniform":
        return None
    n = cfg["sampler"]["steps"]
    return [k / n for k in range(n)]


def parse_iters(s):
    return [int(x) for x in s.split(",")] if s else None


def parse_size(s):
    w, h = s.lower().split("x")
    return int(w), int(h)


def make_optimizer(model, phase, a):
    return torch.optim.AdamW(phase_params(model, phase, a.full_train), lr=a.lr / a.div_factor,
                             weight_decay=a.wdecay, eps=1e-8)


def make_scheduler(opt, a, total_steps):
    T = max(4, total_steps)
    pct = min(0.5, max(a.pct_start, 1.5 / T))  # torch needs >= 1 step in each part of the cycle
    return torch.optim.lr_scheduler.OneCycleLR(
        opt, max_lr=a.lr, total_steps=T, pct_start=pct,
        anneal_strategy="linear", cycle_momentum=False, div_factor=a.div_factor,
        final_div_factor=a.final_div_factor)


def save_ckpt(path, st):
    tmp = path + ".tmp"
    torch.save(st, tmp)
    os.replace(tmp, path)


def train(a):
    torch.set_num_threads(a.threads)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:
        pass
    os.makedirs(a.out, exist_ok=True)
    log = Logger(os.path.join(a.out, "log.jsonl"))
    W, H = parse_size(a.crop)
    cfg = load_config(a.config)
    if a.sigma_max is not None:  # an experiment: the exported metadata carries the change
        cfg["sampler"]["sigma_max"] = a.sigma_max
    iters = parse_iters(a.train_iters) or cfg["iters"]
    max_disp = a.max_disp if a.max_disp is not None else 64.0 * W / 256.0
    data = SynthStream(seed=a.seed, width=W, height=H, batch=a.batch, max_disp=max_disp)
    ckpt_path = os.path.join(a.out, "ckpt.pt")
    budget = a.budget_minutes * 60.0
    phase_budget = {"matching": budget * a.stage1_fraction}  # "full": whatever is left

    torch.manual_seed(a.seed)
    model = training_init_(StereoFlow(cfg))
    ema = EMA(model, a.ema)
    gen = torch.Generator().manual_seed(a.seed + 1)
    st = dict(step=0, phase="matching", phase_step=0, elapsed=0.0, phase_elapsed=0.0,
              total_steps=None, warm_times=[])
    opt = make_optimizer(model, st["phase"], a)
    sched = None
    if a.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        st = ck["state"]
        opt = make_optimizer(model, st["phase"], a)
        opt.load_state_dict(ck["optimizer"])
        if ck["scheduler"] is not None and st["total_steps"] is not None:
            sched = make_scheduler(opt, a, st["total_steps"])
            sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["rng"]["loss_gen"])
        torch.set_rng_state(ck["rng"]["torch"])
        log(event="resume", step=st["step"], phase=st["phase"], elapsed=st["elapsed"])
        print("resumed at step %d (%s, %.1f min)" % (st["step"], st["phase"], st["elapsed"] / 60))
    elif a.resume and not a.init:
        print("no checkpoint at %s: starting fresh" % ckpt_path)
    if a.init and st["step"] == 0:
        # warm start: the EMA weights of another run, with a fresh optimizer and schedule
        ck = torch.load(a.init, map_location="cpu", weights_only=False)
        model.load_state_dict(ck["ema"]["state"])
        ema = EMA(model, a.ema)
        log(event="init", path=a.init, from_step=ck["state"]["step"])
        print("initialised from %s (step %d, EMA weights)" % (a.init, ck["state"]["step"]))
    if a.init_dit and st["step"] == 0:
        # the StereoDiTs of yet another run (e.g. pretrained on an earlier matcher)
        ck = torch.load(a.init_dit, map_location="cpu", weights_only=False)
        sd = model.state_dict()
        sd.update({k: v for k, v in ck["ema"]["state"].items() if k.startswith(DIT)})
        model.load_state_dict(sd)
        ema = EMA(model, a.ema)
        log(event="init_dit", path=a.init_dit, from_step=ck["state"]["step"])
        print("StereoDiTs from %s (step %d, EMA weights)" % (a.init_dit, ck["state"]["step"]))
    if st["step"] == 0:
        log(event="start", args=vars(a), config=cfg["name"], iters=iters, max_disp=max_disp,
            texture_source=library().source)

    def checkpoint(path=ckpt_path):
        save_ckpt(path, dict(model=model.state_dict(), ema=ema.state_dict(),
                             optimizer=opt.state_dict(),
                             scheduler=sched.state_dict() if sched is not None else None,
                             state=st, args=vars(a), config=cfg,
                             rng=dict(loss_gen=gen.get_state(), torch=torch.get_rng_state())))
        log(event="checkpoint", step=st["step"], phase=st["phase"], path=path)

    stop = []
    import signal

    def on_signal(signum, frame):  # checkpoint at the next step boundary, then exit
        stop.append(signum)

    old = {sg: signal.signal(sg, on_signal) for sg in (signal.SIGTERM, signal.SIGINT)}
    boost = DisparityInputBoost(model, a.dit_input_gain)
    last_ckpt = time.time()
    win = []
    while st["phase"] in PHASES:
        phase = st["phase"]
        set_phase_mode(model, phase, a.full_train)
        if phase == "matching":
            pb = phase_budget[phase]
        else:  # the last phase gets whatever phase 1 left of the budget
            pb = budget - (st["elapsed"] - st["phase_elapsed"])
        if st["phase_elapsed"] >= pb or (st["total_steps"] is not None and sched is not None
                                         and st["phase_step"] >= st["total_steps"] + WARMUP_STEPS):
            # ---- phase end
            log(event="phase_end", phase=phase, step=st["step"], phase_steps=st["phase_step"],
                phase_elapsed=st["phase_elapsed"])
            checkpoint(os.path.join(a.out, "ckpt_%s.pt" % phase))
            nxt = PHASES.index(phase) + 1
            st.update(phase=PHASES[nxt] if nxt < len(PHASES) else "done", phase_step=0,
                      phase_elapsed=0.0, total_steps=None, warm_times=[])
            if st["phase"] == "done":
                sched = None
                break
            opt = make_optimizer(model, st["phase"], a)
            sched = None
            continue
        if a.max_steps and st["step"] >= a.max_steps:
            break
        t0 = time.time()
        left, right, gt, valid, _ = data.batch_at(st["step"])
        tg = time.time()
        if phase == "matching":
            losses = matching_losses(model, left, right, gt, valid, iters)
        else:
            losses = training_losses(model, left, right, gt, valid, gen, iters, a.tfm_norm,
                                     tfm_t_grid(a, cfg), a.tfm_t == "rollout")
        opt.zero_grad(set_to_none=True)
        losses["total"].backward()
        gn = torch.nn.utils.clip_grad_norm_(phase_params(model, phase, a.full_train), a.clip)
        lr_used = opt.param_groups[0]["lr"]
        boost.before_step()
        opt.step()
        boost.after_step()
        if sched is not None and sched.last_epoch < st["total_steps"] - 1:
            sched.step()
        ema.update(model)
        dt = time.time() - t0
        st["step"] += 1
        st["phase_step"] += 1
        st["elapsed"] += dt
        st["phase_elapsed"] += dt
        win.append({k: float(v.detach()) for k, v in losses.items()})
        # ---- warm-up: measure the step time, then size the one-cycle schedule
        if sched is None:
            if st["phase_step"] > 1:
                st["warm_times"].append(dt)
            if st["phase_step"] >= WARMUP_STEPS:
                sp = float(np.median(st["warm_times"]))
                remaining = pb - st["phase_elapsed"]
                st["total_steps"] = max(4, int(a.time_margin * remaining / sp))
                sched = make_scheduler(opt, a, st["total_steps"])
                log(event="schedule", phase=phase, s_per_step=sp, total_steps=st["total_steps"],
                    remaining_s=remaining, data_s=tg - t0)
                print("[%s] %.2f s/step (data %.2f s) -> one-cycle over %d steps"
                      % (phase, sp, tg - t0, st["total_steps"]), flush=True)
        if st["step"] % a.log_every == 0 or st["phase_step"] == 1:
            mean = {k: round(float(np.mean([w[k] for w in win])), 5) for k in win[0]}
            lr = lr_used
            log(step=st["step"], phase=phase, lr=lr, loss=mean, grad_norm=float(gn),
                s_per_step=round(dt, 3), data_s=round(tg - t0, 3),
                elapsed=round(st["elapsed"], 1))
            print("step %5d %-8s lr %.2e loss %s (%.2f s/step, %.1f min)"
                  % (st["step"], phase, lr, " ".join("%s=%.3f" % kv for kv in mean.items()),
                     dt, st["elapsed"] / 60), flush=True)
            win = []
        if stop:
            checkpoint()
            print("signal %d: checkpointed at step %d; continue with --resume"
                  % (stop[0], st["step"]), flush=True)
            log(event="interrupted", step=st["step"], signal=stop[0])
            for sg, h in old.items():
                signal.signal(sg, h)
            return st
        if time.time() - last_ckpt >= a.ckpt_minutes * 60:
            checkpoint()
            last_ckpt = time.time()
    for sg, h in old.items():
        signal.signal(sg, h)
    checkpoint()
    ema_model = StereoFlow(cfg)
    ema_model.load_state_dict(ema.state)
    path = os.path.join(a.out, "weights-f16.safetensors")
    export_f16(ema.state, cfg, path, {"train_steps": str(st["step"]),
                                      "train_data": "scripts.synth seed %d %dx%d max_disp %g"
                                      % (a.seed, W, H, max_disp)})
    log(event="export", path=path, step=st["step"])
    print("exported", path)
    if a.final_eval > 0:
        res = evaluate_model(ema_model.eval(), synth_samples(a.final_eval, a.eval_seed, W, H,
                                                             max_disp), parse_iters(a.eval_iters))
        log(event="final_eval", pairs=a.final_eval, seed=a.eval_seed, metrics=res)
        print_metrics(res)
    return st


# ----------------------------------------------------------------------------- evaluation
TAPS = [("stage1 prior", "stage1.prior"), ("stage1 + DiT_1/8", "dit1.out"),
        ("stage2 prior", "stage2.prior"), ("full model", "final")]


def load_for_eval(path):
    if path.endswith(".safetensors"):
        from safetensors import safe_open
        with safe_open(path, framework="pt") as f:
            cfg = json.loads(f.metadata()["config"])
            sd = {k: f.get_tensor(k).float() for k in f.keys()}
        model = StereoFlow(cfg)
        missing, unexpected = model.load_state_dict(sd, strict=False)
        bad = [m for m in missing if not (m.endswith("num_batches_tracked")
                                          or ".repa_projector." in m)]
        assert not bad and not unexpected, (bad, unexpected)
    else:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        cfg = ck["config"]
        model = StereoFlow(cfg)
        model.load_state_dict(ck["ema"]["state"])
    return model.eval()


def folder_samples(root, limit=None):
    """Every folder under root holding im0.png + im1.png + disp0GT.pfm (Middlebury layout)."""
    from scripts.synth.io import read_pfm, read_png
    dirs = []
    for d, _, files in os.walk(root):
        if "im0.png" in files and "im1.png" in files and "disp0GT.pfm" in files:
            dirs.append(d)
    for d in sorted(dirs)[:limit]:
        l = read_png(os.path.join(d, "im0.png"))
        r = read_png(os.path.join(d, "im1.png"))
        gt = read_pfm(os.path.join(d, "disp0GT.pfm"))
        mp = os.path.join(d, "mask0nocc.png")
        nocc = (read_png(mp) == 255) if os.path.exists(mp) else None
        yield os.path.relpath(d, root), l, r, gt, nocc


def synth_samples(count, seed, W, H, max_disp):
    from scripts.synth.scene import generate
    for i in range(count):
        g = generate(seed, i, width=W, height=H, max_disp=max_disp)
        yield "synth%05d" % i, np.round(g["left"]), np.round(g["right"]), g["disp"], g["nocc"]


def _to_t(img):
    img = np.asarray(img, dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    return torch.from_numpy(np.ascontiguousarray(img[:, :, :3].transpose(2, 0, 1)))[None]


@torch.no_grad()
def tap_errors(model, samples, keys, iters=None, noise_seed=0):
    """Per sample: ({tap key: signed error d - gt (H, W), cropped}, valid, nocc)."""
    for _, l, r, gt, nocc in samples:
        H, W = gt.shape
        tap = Taps()
        model(_to_t(l), _to_t(r), generator=torch.Generator().manual_seed(noise_seed),
              iters=iters, tap=tap)
        pads = ops.pad_amounts(H, W, model.cfg["pad_multiple"])
        valid = np.isfinite(gt)
        errs = {}
        for k in keys:
            d = tap.t[k]
            if d.shape[-2:] != (H, W):
                d = ops.crop(d, pads)
            errs[k] = d[0, 0].numpy() - np.where(valid, gt, 0)
        yield errs, valid, nocc


def evaluate_model(model, samples, iters=None, noise_seed=0):
    acc = {k: {m: [] for m in ("all", "noc")} for _, k in TAPS}
    n = 0
    for errs, valid, nocc in tap_errors(model, samples, [k for _, k in TAPS], iters, noise_seed):
        for _, k in TAPS:
            err = np.abs(errs[k])
            for m, mask in (("all", valid), ("noc", valid & nocc if nocc is not None else None)):
                if mask is None or not mask.any():
                    continue
                e = err[mask]
                acc[k][m].append(np.array([e.mean(), (e > 1).mean(), (e > 2).mean(),
                                           (e > 3).mean(), e.size]))
        n += 1
    res = {"pairs": n}
    for name, k in TAPS:
        res[k] = {}
        for m, rows in acc[k].items():
            if rows:
                a = np.array(rows)
                w = a[:, 4] / a[:, 4].sum()  # pixel-pooled
                res[k][m] = dict(epe=float((a[:, 0] * w).sum()),
                                 bad1=float(100 * (a[:, 1] * w).sum()),
                                 bad2=float(100 * (a[:, 2] * w).sum()),
                                 bad3=float(100 * (a[:, 3] * w).sum()))
    return res


def print_metrics(res):
    print("pairs: %d (pixel-pooled; bad-N in %%)" % res["pairs"])
    print("%-18s %-4s %8s %8s %8s %8s" % ("output", "mask", "EPE", "bad-1", "bad-2", "bad-3"))
    for name, k in TAPS:
        for m, v in res[k].items():
            print("%-18s %-4s %8.3f %8.2f %8.2f %8.2f" % (name, m, v["epe"], v["bad1"],
                                                         v["bad2"], v["bad3"]))


def run_eval(a):
    torch.set_num_threads(a.threads)
    model = load_for_eval(a.eval)
    if a.data.startswith("synth:"):
        # synth:SEED:COUNT[:WxH] -- generate in memory
        parts = a.data.split(":")
        W, H = parse_size(parts[3]) if len(parts) > 3 else parse_size(a.crop)
        samples = synth_samples(int(parts[2]), int(parts[1]), W, H, 64.0 * W / 256.0)
    else:
        samples = folder_samples(a.data, a.limit)
    res = evaluate_model(model, samples, parse_iters(a.eval_iters))
    print_metrics(res)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(res, f, indent=1, sort_keys=True)
    return res


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--config", default="stereoflow-tiny")
    ap.add_argument("--out", help="run folder (runs/NAME)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--budget-minutes", type=float, default=110.0,
                    help="training wall-clock budget (summed over resumes)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--init-dit", metavar="CKPT",
                    help="after --init: the StereoDiT weights of this checkpoint (EMA)")
    ap.add_argument("--init", metavar="CKPT",
                    help="warm start from another run's checkpoint (its EMA weights); new schedule")
    ap.add_argument("--full-train", choices=["all", "dit"], default="all",
                    help="phase 2 trains every parameter, or only the StereoDiTs on a frozen matcher")
    ap.add_argument("--stage1-fraction", type=float, default=0.4,
                    help="share of the budget for phase 1 (matching network)")
    ap.add_argument("--crop", default="256x192", help="WIDTHxHEIGHT of the training scenes")
    ap.add_argument("--batch", type=int, default=4)
    ap.add_argument("--lr", type=float, default=4e-4, help="one-cycle peak learning rate")
    ap.add_argument("--wdecay", type=float, default=1e-5)
    ap.add_argument("--pct-start", type=float, default=0.05)
    ap.add_argument("--div-factor", type=float, default=25.0)
    ap.add_argument("--final-div-factor", type=float, default=1e3)
    ap.add_argument("--clip", type=float, default=1.0, help="gradient-norm clip")
    ap.add_argument("--ema", type=float, default=0.999)
    ap.add_argument("--max-disp", type=float, default=None,
                    help="largest synthetic disparity (default 64 * width / 256)")
    ap.add_argument("--train-iters", default=None, help="GRU iterations per stage, e.g. 8,8")
    ap.add_argument("--tfm-norm", choices=["l2", "l1"], default="l2",
                    help="TFM velocity error: squared (flow matching) or absolute (median)")
    ap.add_argument("--tfm-t", choices=["uniform", "grid", "rollout"], default="uniform",
                    help="TFM training times: uniform on [0,1), the sampler's grid k/N, or the "
                         "grid with x_t the sampler's own state (losses._dit_loss)")
    ap.add_argument("--dit-input-gain", type=float, default=1.0,
                    help="update gain of the StereoDiT weights reading d_t (DisparityInputBoost)")
    ap.add_argument("--sigma-max", type=float, default=None,
                    help="override the config's sampler.sigma_max (experiments)")
    ap.add_argument("--seed", type=int, default=0, help="training data / init seed")
    ap.add_argument("--ckpt-minutes", type=float, default=5.0)
    ap.add_argument("--log-every", type=int, default=10)
    ap.add_argument("--time-margin", type=float, default=0.92,
                    help="fraction of a phase's remaining time the one-cycle is sized to")
    ap.add_argument("--max-steps", type=int, default=0, help="stop after this many steps (0: off)")
    ap.add_argument("--final-eval", type=int, default=20,
                    help="held-out synthetic pairs evaluated at the end (0: none)")
    ap.add_argument("--eval-seed", type=int, default=1000003)
    ap.add_argument("--eval", metavar="CHECKPOINT", help="evaluate a ckpt.pt (EMA) or safetensors")
    ap.add_argument("--data", help="eval data: a folder (Middlebury layout) or synth:SEED:COUNT[:WxH]")
    ap.add_argument("--eval-iters", default=None, help="GRU iterations at eval, e.g. 8,8")
    ap.add_argument("--limit", type=int, default=None)
    ap.add_argument("--json", default=None, help="write eval metrics as JSON")
    a = ap.parse_args(argv)
    if a.eval:
        if not a.data:
            ap.error("--eval needs --data")
        return run_eval(a)
    if not a.out:
        ap.error("--out is required for training")
    return train(a)


if __name__ == "__main__":
    main()
