"""Train StereoFlow (the PyTorch reference) on on-the-fly synthetic scenes (scripts/train/synth).

    python scripts/train/train.py --config stereoflow-tiny --out runs/NAME --threads 1 \
        --budget-minutes 110 [--resume] [--stage1-fraction 0.4] [--crop 256x192] [--batch 4] \
        [--lr 4e-4]
    python scripts/train/train.py --eval runs/NAME/ckpt.pt|weights.safetensors --data DIR [--limit N]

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

Long runs (stopped and resumed, possibly on fresh machines):
- --curve-every N appends a row to the learning curve OUT/curve.csv every N steps: losses (mean
  since the previous row), lr, EPE / bad-2 of every tap on a fixed held-out synthetic set
  (--curve-heldout SEED:COUNT, a seed the training stream never uses) and on the Motorcycle
  pair (--curve-motorcycle DIR; validation only, never trained on), step and wall minutes,
  peak RSS.
- every checkpoint also writes OUT/ckpt-small.pt (save_small_ckpt): model and EMA weights in
  f16, Adam's second moments in bf16 (its first moments are dropped: they refill within ~10
  steps), scheduler, step, RNG states -- small enough to commit. --resume-from FILE continues
  from such a file (or a full ckpt.pt); the curve rows after its step are dropped.
"""
import argparse
import csv
import json
import math
import os
import resource
import sys
import time

REPO = os.path.abspath(os.path.join(os.path.dirname(__file__), "..", ".."))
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
from scripts.train.synth.dataset import SynthStream  # noqa: E402
from scripts.train.synth.textures import library  # noqa: E402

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

# Parameters loaded from published checkpoints with --freeze-init: never trained.
FROZEN = set()


def phase_params(model, phase, full_train="all"):
    """Phase 1 trains the matching network; phase 2 everything, or (full_train="dit") only
    the StereoDiTs on a frozen matcher. Parameters in FROZEN are never trained."""
    if phase == "matching":
        ps = [(n, p) for n, p in model.named_parameters() if not n.startswith(DIT)]
    elif full_train == "dit":
        ps = [(n, p) for n, p in model.named_parameters() if n.startswith(DIT)]
    else:
        ps = list(model.named_parameters())
    return [p for n, p in ps if n not in FROZEN]


def set_phase_mode(model, phase, full_train):
    """Train mode, except a frozen matcher (phase 2 with full_train="dit") and modules whose
    every parameter is FROZEN: their BatchNorms keep their running statistics and their
    parameters get no gradient."""
    model.train()
    frozen = phase == "full" and full_train == "dit"
    for name, module in model.named_modules():
        own = [name + "." + n if name else n for n, _ in module.named_parameters()]
        if (frozen and name and not name.startswith(("dit1", "dit2"))) or (own and all(n in FROZEN for n in own)):
            module.eval()
    for n, p in model.named_parameters():
        p.requires_grad_(not ((frozen and not n.startswith(DIT)) or n in FROZEN))


# ----------------------------------------------------------------------------- published weights
def read_state_dict(path):
    """A checkpoint's tensors: safetensors, or a torch file holding a state_dict (bare or
    under "state_dict" / "model"), DataParallel's "module." prefixes stripped."""
    if path.endswith(".safetensors"):
        from safetensors.torch import load_file
        sd = load_file(path)
    else:
        ck = torch.load(path, map_location="cpu", weights_only=False)
        sd = ck.get("state_dict", ck.get("model", ck)) if isinstance(ck, dict) else ck
    out = {}
    for k, v in sd.items():
        while k.startswith("module."):
            k = k[len("module."):]
        if torch.is_tensor(v):
            out[k] = v
    return out


def read_mapping(path):
    """A weights-spec/mappings/*.toml rename table ('-' or None: none)."""
    if not path or path == "-":
        return dict(drop=[], exact={}, prefix={})
    import tomllib
    with open(path, "rb") as f:
        m = tomllib.load(f)
    return dict(drop=m.get("drop", []), exact=m.get("exact", {}), prefix=m.get("prefix", {}))


def map_name(m, name):
    """The mapping's new name for `name` (None: dropped), as stereoflow convert applies it:
    drop globs ('*' = any run), then an exact rename, else the longest matching prefix."""
    import re
    # '*' is the only special character, as in stereoflow's matcher (src/weights/convert.rs).
    if any(re.fullmatch(".*".join(map(re.escape, p.split("*"))), name, re.S) for p in m["drop"]):
        return None
    if name in m["exact"]:
        return m["exact"][name]
    best = max((p for p in m["prefix"] if name.startswith(p)), key=len, default=None)
    return name if best is None else m["prefix"][best] + name[len(best):]


def init_from_published(model, inits):
    """Loads (checkpoint, mapping) pairs in order into `model`; a later one fills only what
    earlier ones lack. A tensor of the wrong shape is an error; names the model lacks are
    counted. Returns the names loaded."""
    sd = model.state_dict()
    loaded = {}
    for path, mapping in inits:
        m = read_mapping(mapping)
        n_drop = n_unexpected = n_shadow = 0
        for k, v in read_state_dict(path).items():
            n = map_name(m, k)
            if n is None:
                n_drop += 1
            elif n in loaded:
                n_shadow += 1
            elif n not in sd:
                n_unexpected += 1
            elif tuple(sd[n].shape) != tuple(v.shape):
                raise SystemExit("--init %s: %s has shape %s, the model's is %s"
                                 % (path, n, tuple(v.shape), tuple(sd[n].shape)))
            else:
                loaded[n] = v.to(sd[n].dtype)
        print("--init %s (map %s): %d tensors loaded so far, %d dropped by the map, %d not in the "
              "model, %d already loaded" % (path, mapping or "-", len(loaded), n_drop, n_unexpected,
                                            n_shadow))
    sd.update(loaded)
    model.load_state_dict(sd)
    missing = [k for k in sd if k not in loaded]
    print("initialised %d of %d tensors; the rest (%d, e.g. %s) start fresh"
          % (len(loaded), len(sd), len(missing), ", ".join(missing[:3])))
    return set(loaded)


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
    decay_t = min(decay, (1 + m) / (10 + m)) for a tensor's m-th update since the start or
    since restart() named it."""

    def __init__(self, model, decay):
        self.decay = decay
        self.n = 0
        self.since = {}  # tensor name -> n at its restart
        self.state = {k: v.detach().clone() for k, v in model.state_dict().items()}

    def restart(self, prefixes):
        """Average the tensors under these prefixes afresh from the next update on (modules
        that start training late would otherwise carry their untrained values for ~1/(1-decay)
        steps)."""
        for k in self.state:
            if k.startswith(prefixes):
                self.since[k] = self.n

    @torch.no_grad()
    def update(self, model):
        self.n += 1
        for k, v in model.state_dict().items():
            e = self.state[k]
            if v.dtype.is_floating_point:  # parameters and BN running statistics
                m = self.n - self.since.get(k, 0)
                d = min(self.decay, (1 + m) / (10 + m))
                e.mul_(d).add_(v.detach(), alpha=1 - d)
            else:
                e.copy_(v)

    def state_dict(self):
        return {"decay": self.decay, "n": self.n, "since": self.since, "state": self.state}

    def load_state_dict(self, s):
        self.decay, self.n = s["decay"], s["n"]
        self.since = dict(s.get("since", {}))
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


SMALL_FORMAT = "stereoflow-train-small-1"


def _half(sd):
    return {k: (v.detach().to(torch.float16) if v.dtype.is_floating_point else v.detach().clone())
            for k, v in sd.items()}


def small_ckpt(full):
    """The resumable essentials of a full checkpoint dict (see checkpoint() in train), small
    enough to commit: weights f16, EMA f16, Adam exp_avg_sq bf16 (exp_avg dropped)."""
    o = full["optimizer"]
    state = {}
    for i, s in o["state"].items():
        state[i] = {k: (v.to(torch.bfloat16) if k == "exp_avg_sq" else v)
                    for k, v in s.items() if k != "exp_avg"}
    return dict(format=SMALL_FORMAT, model=_half(full["model"]),
                ema=dict(full["ema"], state=_half(full["ema"]["state"])),
                optimizer=dict(state=state, param_groups=o["param_groups"]),
                scheduler=full["scheduler"], state=full["state"], args=full["args"],
                config=full["config"], rng=full["rng"])


def expand_small_ckpt(ck, model):
    """A small checkpoint as a full one: f32 weights, exp_avg = 0, exp_avg_sq f32."""
    if ck.get("format") != SMALL_FORMAT:
        return ck
    ref = model.state_dict()
    f32 = lambda sd: {k: (v.to(ref[k].dtype) if v.dtype.is_floating_point else v)  # noqa: E731
                      for k, v in sd.items()}
    state = {}
    for i, s in ck["optimizer"]["state"].items():
        s = dict(s)
        s["exp_avg_sq"] = s["exp_avg_sq"].float()
        s["exp_avg"] = torch.zeros_like(s["exp_avg_sq"])
        state[i] = s
    return dict(ck, model=f32(ck["model"]), ema=dict(ck["ema"], state=f32(ck["ema"]["state"])),
                optimizer=dict(ck["optimizer"], state=state))


# ----------------------------------------------------------------------------- learning curve
CURVE_LOSSES = ["total", "match1", "match2", "tfm1", "tfm2"]
CURVE_TAPS = [("s1prior", "stage1.prior"), ("dit1", "dit1.out"), ("s2prior", "stage2.prior"),
              ("final", "final")]
CURVE_SETS = ["heldout", "moto"]
CURVE_COLUMNS = (["step", "phase", "train_min", "wall_min", "utc", "lr"]
                 + ["loss_" + k for k in CURVE_LOSSES]
                 + ["%s_%s_%s" % (s, t, m) for s in CURVE_SETS for t, _ in CURVE_TAPS
                    for m in ("epe", "bad2")]
                 + ["eval_s", "peak_rss_gb"])


def peak_rss_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e6  # kB on Linux


class Curve:
    """OUT/curve.csv: one row per --curve-every steps (CURVE_COLUMNS)."""

    def __init__(self, path, a, W, H, max_disp):
        self.path = path
        self.iters = parse_iters(a.eval_iters)
        seed, count = (int(x) for x in a.curve_heldout.split(":"))
        if seed == a.seed:
            raise SystemExit("--curve-heldout seed %d is the training seed" % seed)
        self.heldout = list(synth_samples(count, seed, W, H, max_disp, a.data_profile))
        self.moto = None
        if a.curve_motorcycle and os.path.exists(os.path.join(a.curve_motorcycle, "im0.png")):
            self.moto = list(folder_samples(a.curve_motorcycle))

    def truncate_after(self, step):
        """Drop rows past `step` (a resume from an older checkpoint)."""
        if not os.path.exists(self.path):
            return
        with open(self.path) as f:
            rows = list(csv.DictReader(f))
        keep = [r for r in rows if int(r["step"]) <= step]
        if len(keep) != len(rows):
            self._write(keep)

    def _write(self, rows):
        tmp = self.path + ".tmp"
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, CURVE_COLUMNS)
            w.writeheader()
            for r in rows:
                w.writerow({k: r.get(k, "") for k in CURVE_COLUMNS})
        os.replace(tmp, self.path)

    def row(self, model, st, phase, lr, losses):
        t0 = time.time()
        r = dict(step=st["step"], phase=phase, train_min=round(st["elapsed"] / 60, 3),
                 wall_min=round(st["wall"] / 60, 3),
                 utc=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), lr="%.3e" % lr)
        for k in CURVE_LOSSES:
            r["loss_" + k] = round(losses[k], 5) if k in losses else ""
        for name, samples in (("heldout", self.heldout), ("moto", self.moto)):
            if not samples:
                continue
            res = evaluate_model(model, samples, self.iters)
            for t, k in CURVE_TAPS:
                r["%s_%s_epe" % (name, t)] = round(res[k]["all"]["epe"], 4)
                r["%s_%s_bad2" % (name, t)] = round(res[k]["all"]["bad2"], 3)
        r["eval_s"] = round(time.time() - t0, 1)
        r["peak_rss_gb"] = round(peak_rss_gb(), 3)
        new = not os.path.exists(self.path)
        with open(self.path, "a", newline="") as f:
            w = csv.DictWriter(f, CURVE_COLUMNS)
            if new:
                w.writeheader()
            w.writerow({k: r.get(k, "") for k in CURVE_COLUMNS})
        return r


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
    ckpt_path = os.path.join(a.out, "ckpt.pt")
    resume_path = a.resume_from or (ckpt_path if a.resume else None)
    loaded = None
    if resume_path and os.path.exists(resume_path):
        loaded = torch.load(resume_path, map_location="cpu", weights_only=False)
        if loaded.get("config", cfg) != cfg:
            # A run keeps the config it started with: weights-spec's copy may differ (e.g.
            # stereoflow-cpu's StereoDiTs read dit.photometric "lk"; they are trained by
            # scripts/train/dit_lab.py on the run's matcher).
            print("resuming with %s's own config (weights-spec/configs/%s.json differs)"
                  % (resume_path, a.config), flush=True)
            cfg = loaded["config"]
    if a.sigma_max is not None:  # an experiment: the exported metadata carries the change
        cfg["sampler"]["sigma_max"] = a.sigma_max
    iters = parse_iters(a.train_iters) or cfg["iters"]
    max_disp = a.max_disp if a.max_disp is not None else 64.0 * W / 256.0
    data = SynthStream(seed=a.seed, width=W, height=H, batch=a.batch, max_disp=max_disp,
                       profile=a.data_profile)
    budget = a.budget_minutes * 60.0
    phase_budget = {"matching": budget * a.stage1_fraction}  # "full": whatever is left

    torch.manual_seed(a.seed)
    model = training_init_(StereoFlow(cfg))
    ema = EMA(model, a.ema)
    gen = torch.Generator().manual_seed(a.seed + 1)
    st = dict(step=0, phase="matching", phase_step=0, elapsed=0.0, phase_elapsed=0.0,
              total_steps=None, warm_times=[], wall=0.0)
    opt = make_optimizer(model, st["phase"], a)
    sched = None
    if loaded is not None:
        ck = expand_small_ckpt(loaded, model)
        model.load_state_dict(ck["model"])
        ema.load_state_dict(ck["ema"])
        st = ck["state"]
        st.setdefault("wall", st["elapsed"])
        FROZEN.clear()
        FROZEN.update(st.get("frozen", []))  # the optimizer was made without them
        opt = make_optimizer(model, st["phase"], a)
        opt.load_state_dict(ck["optimizer"])
        if ck["scheduler"] is not None and st["total_steps"] is not None:
            sched = make_scheduler(opt, a, st["total_steps"])
            sched.load_state_dict(ck["scheduler"])
        gen.set_state(ck["rng"]["loss_gen"])
        torch.set_rng_state(ck["rng"]["torch"])
        log(event="resume", step=st["step"], phase=st["phase"], elapsed=st["elapsed"],
            path=resume_path, small=ck.get("format") == SMALL_FORMAT)
        print("resumed at step %d (%s, %.1f min)" % (st["step"], st["phase"], st["elapsed"] / 60))
    elif a.resume_from:
        raise SystemExit("--resume-from %s: no such file" % a.resume_from)
    elif a.resume and not a.init:
        print("no checkpoint at %s: starting fresh" % ckpt_path)
    inits = a.init or []
    if a.map and len(a.map) not in (1, len(inits)):
        raise SystemExit("%d --map for %d --init: one for all, or one per --init ('-' = none)"
                         % (len(a.map), len(inits)))
    maps = (a.map * len(inits) if len(a.map or []) == 1 else a.map) or [None] * len(inits)
    run_ckpt = None
    if len(inits) == 1 and not a.map and not inits[0].endswith(".safetensors"):
        ck = torch.load(inits[0], map_location="cpu", weights_only=False)
        run_ckpt = ck if isinstance(ck, dict) and "ema" in ck and "state" in ck else None
    if run_ckpt is not None and a.freeze_init:
        raise SystemExit("--freeze-init applies to published weights (--init with --map), not to "
                         "another run's checkpoint")
    if run_ckpt is not None and st["step"] == 0:
        # warm start: the EMA weights of another run, with a fresh optimizer and schedule
        model.load_state_dict(run_ckpt["ema"]["state"])
        ema = EMA(model, a.ema)
        log(event="init", path=inits[0], from_step=run_ckpt["state"]["step"])
        print("initialised from %s (step %d, EMA weights)" % (inits[0], run_ckpt["state"]["step"]))
    elif inits and st["step"] == 0:
        # published weights (DEFOM-Stereo, Depth-Anything-V2, ...) through weights-spec/mappings
        loaded = init_from_published(model, list(zip(inits, maps)))
        ema = EMA(model, a.ema)
        st["frozen"] = sorted(loaded) if a.freeze_init else []
        FROZEN.clear()
        FROZEN.update(st["frozen"])
        opt = make_optimizer(model, st["phase"], a)  # fresh, without the frozen tensors
        log(event="init_published", paths=inits, maps=maps, loaded=len(loaded),
            frozen=len(st["frozen"]))
        if FROZEN:
            print("%d initialised tensors frozen (--freeze-init): training the rest" % len(FROZEN))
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

    curve = None
    if a.curve_every > 0:
        curve = Curve(os.path.join(a.out, "curve.csv"), a, W, H, max_disp)
        curve.truncate_after(st["step"])
        eval_model = StereoFlow(cfg)
    curve_win = []
    wall0 = [time.time(), st["wall"]]

    def checkpoint(path=ckpt_path):
        st["wall"] = wall0[1] + time.time() - wall0[0]
        full = dict(model=model.state_dict(), ema=ema.state_dict(), optimizer=opt.state_dict(),
                    scheduler=sched.state_dict() if sched is not None else None,
                    state=st, args=vars(a), config=cfg,
                    rng=dict(loss_gen=gen.get_state(), torch=torch.get_rng_state()))
        save_ckpt(path, full)
        if path == ckpt_path:
            save_ckpt(os.path.join(a.out, "ckpt-small.pt"), small_ckpt(full))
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
            if a.full_train == "dit":
                # the StereoDiTs learn on the matcher that is exported (the EMA's, not the last
                # live weights), and their own average starts from their first trained step
                sd = model.state_dict()
                sd.update({k: v for k, v in ema.state.items() if not k.startswith(DIT)})
                model.load_state_dict(sd)
                ema.restart(DIT)
            opt = make_optimizer(model, st["phase"], a)
            sched = None
            continue
        if a.max_steps and st["step"] >= a.max_steps:
            break
        t0 = time.time()
        c0 = time.process_time()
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
        dt = time.time() - t0 if a.budget_clock == "wall" else time.process_time() - c0
        st["step"] += 1
        st["phase_step"] += 1
        st["elapsed"] += dt
        st["phase_elapsed"] += dt
        win.append({k: float(v.detach()) for k, v in losses.items()})
        curve_win.append(win[-1])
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
        if curve is not None and st["step"] % a.curve_every == 0:
            st["wall"] = wall0[1] + time.time() - wall0[0]
            eval_model.load_state_dict(ema.state)
            keys = set().union(*curve_win)
            mean = {k: float(np.mean([w[k] for w in curve_win if k in w])) for k in keys}
            r = curve.row(eval_model.eval(), st, phase, lr_used, mean)
            curve_win = []
            log(event="curve", **{k: v for k, v in r.items()})
            print("curve step %d: held-out final EPE %s bad-2 %s | Motorcycle final EPE %s "
                  "bad-2 %s (eval %.0f s)" % (st["step"], r.get("heldout_final_epe"),
                                              r.get("heldout_final_bad2"), r.get("moto_final_epe"),
                                              r.get("moto_final_bad2"), r["eval_s"]), flush=True)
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
                                      "train_data": "scripts.train.synth seed %d %dx%d "
                                      "max_disp %g profile %s"
                                      % (a.seed, W, H, max_disp, a.data_profile)})
    log(event="export", path=path, step=st["step"])
    print("exported", path)
    if a.final_eval > 0:
        held = synth_samples(a.final_eval, a.eval_seed, W, H, max_disp, a.data_profile)
        res = evaluate_model(ema_model.eval(), held, parse_iters(a.eval_iters))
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
    from scripts.train.synth.io import read_pfm, read_png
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


def synth_samples(count, seed, W, H, max_disp, profile=None):
    from scripts.train.synth.scene import generate
    for i in range(count):
        g = generate(seed, i, width=W, height=H, max_disp=max_disp, profile=profile)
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
        # synth:SEED:COUNT[:WxH[:PROFILE]] -- generate in memory
        parts = a.data.split(":")
        W, H = parse_size(parts[3]) if len(parts) > 3 else parse_size(a.crop)
        md = a.max_disp if a.max_disp is not None else 64.0 * W / 256.0
        samples = synth_samples(int(parts[2]), int(parts[1]), W, H, md,
                                parts[4] if len(parts) > 4 else a.data_profile)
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
                    help="training budget (summed over resumes; see --budget-clock)")
    ap.add_argument("--budget-clock", choices=["wall", "cpu"], default="wall",
                    help="what the budget and the step times count: wall-clock time, or the "
                         "process's CPU time (a run that shares its core with other work)")
    ap.add_argument("--resume", action="store_true")
    ap.add_argument("--resume-from", metavar="CKPT",
                    help="resume from this checkpoint (full or ckpt-small.pt format) instead "
                         "of OUT/ckpt.pt")
    ap.add_argument("--data-profile", default="v1",
                    help="synthetic scene profile (scripts.train.synth.scene.PROFILES: v1, v2)")
    ap.add_argument("--curve-every", type=int, default=0,
                    help="append a learning-curve row to OUT/curve.csv every N steps (0: off)")
    ap.add_argument("--curve-heldout", default="2000001:12",
                    help="SEED:COUNT of the curve's held-out synthetic pairs (training crop, "
                         "--max-disp, --data-profile; never the training seed)")
    ap.add_argument("--curve-motorcycle", default=os.path.join(REPO, "tests", "data",
                                                               "motorcycle"),
                    help="a folder with im0.png, im1.png, disp0GT.pfm evaluated on the curve "
                         "(validation only); empty: none")
    ap.add_argument("--init-dit", metavar="CKPT",
                    help="after --init: the StereoDiT weights of this checkpoint (EMA)")
    ap.add_argument("--init", metavar="CKPT", action="append",
                    help="warm start from another run's checkpoint (its EMA weights; new schedule), "
                         "or from published weights (.pth/.safetensors, e.g. DEFOM-Stereo or "
                         "Depth-Anything-V2) through --map; repeat to combine, earlier first")
    ap.add_argument("--map", metavar="TOML", action="append",
                    help="rename table of each --init in order (weights-spec/mappings/*.toml; "
                         "'-' = none), or one for all")
    ap.add_argument("--freeze-init", action="store_true",
                    help="never train the tensors --init loaded from published weights (their "
                         "BatchNorms keep their statistics): train only the new modules")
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
