"""Smoke tests of scripts/train/train.py on tiny crops: both phases run, checkpoints resume, the
f16 export holds exactly the manifest's inference tensors, and --eval reads it back."""
import json
import os

import pytest
import torch

from scripts.reference.config import REPO_ROOT, config_json, load_config
from scripts.train import train

TINY = ["--crop", "128x96", "--batch", "1", "--train-iters", "1,1", "--threads", "1",
        "--log-every", "1", "--final-eval", "1"]


def read_log(out):
    with open(os.path.join(out, "log.jsonl")) as f:
        return [json.loads(l) for l in f]


def test_phase_losses_and_zero_dit_head():
    cfg = load_config("stereoflow-tiny")
    torch.manual_seed(0)
    m = train.training_init_(train.StereoFlow(cfg))
    from scripts.train.synth.dataset import SynthStream
    l, r, d, v, _ = SynthStream(seed=0, width=128, height=96, batch=1, max_disp=32.0).batch_at(0)
    out = train.matching_losses(m, l, r, d, v, [1, 1])
    assert set(out) == {"match1", "match2", "total"}
    out["total"].backward()
    assert all(p.grad is None for n, p in m.named_parameters() if n.startswith("dit"))
    assert m.stage1.classifier.weight.grad is not None
    # a zero DiT head: the sampler leaves prior + sigma_max * eps unchanged
    x = torch.randn(1, 1, 64, 64)
    v = m.dit1(x, 0.0, torch.zeros(1, m.dit1.dec_embed.in_features - 2 - m.dit1.K ** 2, 64, 64),
               torch.zeros(1, 1, 64, 64))
    assert torch.count_nonzero(v) == 0


def test_train_resume_export_eval(tmp_path, capsys):
    out = str(tmp_path / "run")
    train.main(["--out", out, "--budget-minutes", "0.12", "--ckpt-minutes", "0.02"] + TINY)
    log = read_log(out)
    phases = {e["phase"] for e in log if "loss" in e}
    assert phases == {"matching", "full"}
    assert any(e.get("event") == "schedule" for e in log)
    assert os.path.exists(os.path.join(out, "ckpt.pt"))
    assert os.path.exists(os.path.join(out, "ckpt_matching.pt"))
    full = [e for e in log if e.get("phase") == "full" and "loss" in e]
    assert "tfm1" in full[-1]["loss"] and "tfm2" in full[-1]["loss"]
    # export: exactly the manifest's inference tensors, f16, config in metadata
    from safetensors import safe_open
    man = {e["name"]: e["shape"] for e in train.manifest_entries(load_config("stereoflow-tiny"))
           if e["role"] == "inference"}
    path = os.path.join(out, "weights-f16.safetensors")
    with safe_open(path, framework="pt") as f:
        assert set(f.keys()) == set(man)
        for k in f.keys():
            t = f.get_tensor(k)
            assert t.dtype == torch.float16 and list(t.shape) == man[k], k
        assert f.metadata()["config"] == config_json(load_config("stereoflow-tiny"))
    # resume from the mid-phase checkpoint of phase 1: continues with the same step losses
    ck = torch.load(os.path.join(out, "ckpt_matching.pt"), weights_only=False)
    step = ck["state"]["step"]
    out2 = str(tmp_path / "run2")
    os.makedirs(out2)
    torch.save(ck, os.path.join(out2, "ckpt.pt"))
    train.main(["--out", out2, "--budget-minutes", "0.12", "--resume",
                "--max-steps", str(step + 2)] + TINY)
    log2 = read_log(out2)
    assert log2[0]["event"] == "resume" and log2[0]["step"] == step
    a = {e["step"]: e["loss"] for e in log if "loss" in e}
    b = {e["step"]: e["loss"] for e in log2 if "loss" in e}
    assert b and min(b) == step + 1
    assert b[step + 1] == pytest.approx(a[step + 1], rel=1e-5)
    # eval reads both the checkpoint (EMA) and the f16 export
    capsys.readouterr()
    res = train.main(["--eval", path, "--data", "synth:5:1:128x96", "--eval-iters", "1,1"])
    assert set(res) == {"pairs", "stage1.prior", "dit1.out", "stage2.prior", "final"}
    assert res["pairs"] == 1 and res["final"]["noc"]["epe"] >= 0
    res2 = train.main(["--eval", os.path.join(out, "ckpt.pt"), "--data", "synth:5:1:128x96",
                       "--eval-iters", "1,1"])
    assert res2["final"]["all"]["epe"] == pytest.approx(res["final"]["all"]["epe"], rel=0.05)


def test_warm_start_dit_phase(tmp_path):
    """--init (matcher + DiTs of one run, EMA) then --init-dit (DiTs of another), phase 2 only
    on a frozen matcher with the L1 rollout objective: the matcher stays the --init run's."""
    src = str(tmp_path / "src")
    train.main(["--out", src, "--budget-minutes", "0.05", "--final-eval", "0"] + TINY[:-2])
    other = str(tmp_path / "other")
    train.main(["--out", other, "--budget-minutes", "0.05", "--seed", "7", "--final-eval", "0"]
               + TINY[:-2])
    out = str(tmp_path / "warm")
    train.main(["--out", out, "--init", os.path.join(src, "ckpt.pt"), "--init-dit",
                os.path.join(other, "ckpt.pt"), "--stage1-fraction", "0", "--full-train", "dit",
                "--tfm-norm", "l1", "--tfm-t", "rollout", "--budget-minutes", "0.05",
                "--max-steps", "2", "--final-eval", "0", "--sigma-max", "0.5"] + TINY[:-2])
    from safetensors import safe_open
    with safe_open(os.path.join(out, "weights-f16.safetensors"), framework="pt") as f:
        assert json.loads(f.metadata()["config"])["sampler"]["sigma_max"] == 0.5
    events = [e.get("event") for e in read_log(out)]
    assert "init" in events and "init_dit" in events
    assert {e["phase"] for e in read_log(out) if "loss" in e} == {"full"}
    a = torch.load(os.path.join(src, "ckpt.pt"), weights_only=False)["ema"]["state"]
    b = torch.load(os.path.join(other, "ckpt.pt"), weights_only=False)["ema"]["state"]
    w = torch.load(os.path.join(out, "ckpt.pt"), weights_only=False)["model"]
    k = "stage1.classifier.weight"
    assert torch.equal(w[k], a[k]) and not torch.equal(w[k], b[k])
    # DiT weights started from `other` and moved (trained), the matcher did not
    d = "dit1.dec_head.weight"
    assert not torch.equal(w[d], a[d])


def test_disparity_input_boost_scales_only_the_d_weights():
    torch.manual_seed(0)
    m = train.StereoFlow(load_config("stereoflow-tiny"))
    for p in m.parameters():
        p.grad = torch.ones_like(p)
    before = {k: v.clone() for k, v in m.state_dict().items()}
    opt = torch.optim.SGD(m.parameters(), lr=0.01)
    boost = train.DisparityInputBoost(m, 8.0)
    boost.before_step()
    opt.step()
    boost.after_step()
    after = m.state_dict()
    delta = lambda k: after[k] - before[k]  # noqa: E731
    assert torch.allclose(delta("dit1.x_embedder.proj.weight"), torch.full_like(
        before["dit1.x_embedder.proj.weight"], -0.08))
    d = delta("dit2.dec_embed.weight")
    assert torch.allclose(d[:, 0], torch.full_like(d[:, 0], -0.08))
    assert torch.allclose(d[:, 1:], torch.full_like(d[:, 1:], -0.01))
    assert torch.allclose(delta("dit1.dec_head.weight"), torch.full_like(
        before["dit1.dec_head.weight"], -0.01))


def test_curve_csv_and_small_checkpoint_resume(tmp_path):
    """--curve-every writes curve.csv rows (losses, held-out and Motorcycle metrics); every
    checkpoint also writes a small one (f16 weights, bf16 second moments) that --resume-from
    continues from on a fresh folder, dropping curve rows past its step."""
    import csv
    out = str(tmp_path / "run")
    args = TINY[:-2] + ["--final-eval", "0", "--eval-iters", "1,1", "--curve-every", "2",
                        "--curve-heldout", "2000001:1", "--data-profile", "v2",
                        "--stage1-fraction", "1.0", "--budget-minutes", "5",
                        "--budget-clock", "cpu"]
    train.main(["--out", out, "--max-steps", "4", "--ckpt-minutes", "100"] + args)
    with open(os.path.join(out, "curve.csv")) as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [2, 4]
    assert list(rows[0]) == train.CURVE_COLUMNS
    for r in rows:
        assert float(r["loss_total"]) > 0 and r["loss_tfm1"] == ""  # phase 1: no TFM loss
        assert float(r["heldout_final_epe"]) > 0 and float(r["moto_final_epe"]) > 0
        assert 0 <= float(r["moto_s2prior_bad2"]) <= 100 and float(r["peak_rss_gb"]) > 0
    small = os.path.join(out, "ckpt-small.pt")
    full = os.path.join(out, "ckpt.pt")
    assert os.path.getsize(small) < 0.6 * os.path.getsize(full)
    ck = torch.load(small, weights_only=False)
    assert ck["format"] == train.SMALL_FORMAT and ck["state"]["step"] == 4
    assert all(v.dtype == torch.float16 for v in ck["ema"]["state"].values()
               if v.dtype.is_floating_point)
    assert all("exp_avg" not in s and s["exp_avg_sq"].dtype == torch.bfloat16
               for s in ck["optimizer"]["state"].values())
    # a fresh folder holding only the curve, with a row past the checkpoint (lost work)
    out2 = str(tmp_path / "fresh")
    os.makedirs(out2)
    with open(os.path.join(out, "curve.csv")) as f, \
            open(os.path.join(out2, "curve.csv"), "w") as g:
        text = f.read()
        g.write(text + text.splitlines()[-1].replace("4,", "6,", 1) + "\n")
    train.main(["--out", out2, "--resume-from", small, "--max-steps", "6",
                "--ckpt-minutes", "100"] + args)
    log = read_log(out2)
    assert log[0]["event"] == "resume" and log[0]["step"] == 4 and log[0]["small"]
    with open(os.path.join(out2, "curve.csv")) as f:
        steps = [int(r["step"]) for r in csv.DictReader(f)]
    assert steps == [2, 4, 6]
    # the resumed run's loss at step 5 is close to the uninterrupted one's (f16 weights,
    # zeroed first moments)
    ref = str(tmp_path / "ref")
    train.main(["--out", ref, "--max-steps", "6", "--ckpt-minutes", "100"] + args)
    a = {e["step"]: e["loss"]["total"] for e in read_log(ref) if "loss" in e}
    b = {e["step"]: e["loss"]["total"] for e in log if "loss" in e}
    assert b[5] == pytest.approx(a[5], rel=0.02)


def test_init_from_published_layouts_and_freeze(tmp_path):
    """A DEFOM-layout checkpoint (the matcher under DEFOM's names, plus a module StereoFlow
    drops, nested under "state_dict" with DataParallel prefixes) warm-starts the matcher
    through weights-spec/mappings/defom.toml; with --freeze-init those tensors stay exactly
    as loaded while the new modules (stage1, dit1, dit2) train."""
    cfg = load_config("stereoflow-tiny")
    torch.manual_seed(3)
    donor = train.StereoFlow(cfg)
    new = ("stage1.", "dit1.", "dit2.")
    sd = {"module." + k: v for k, v in donor.state_dict().items() if not k.startswith(new)}
    sd["module.scale_update_block.gru.convz.weight"] = torch.zeros(3)
    ckpt = str(tmp_path / "defom.pth")
    torch.save({"state_dict": sd}, ckpt)
    out = str(tmp_path / "run")
    mapping = os.path.join(REPO_ROOT, "weights-spec", "mappings", "defom.toml")
    train.main(["--out", out, "--init", ckpt, "--map", mapping, "--freeze-init", "--max-steps", "3",
                "--final-eval", "0"] + TINY[:-2])
    ck = torch.load(os.path.join(out, "ckpt.pt"), map_location="cpu", weights_only=False)
    got = ck["model"]
    shared = [k for k in donor.state_dict() if not k.startswith(new)
              and donor.state_dict()[k].dtype.is_floating_point]
    assert shared and all(torch.equal(got[k], donor.state_dict()[k]) for k in shared)
    assert len(ck["state"]["frozen"]) > 0
    moved = [k for k in got if k.startswith("stage1.") and got[k].dtype.is_floating_point
             and not torch.equal(got[k], donor.state_dict()[k])]
    assert moved, "the new modules trained"
    assert any(e.get("event") == "init_published" for e in read_log(out))
