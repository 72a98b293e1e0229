"""metrics() and Evaluator against `stereoflow eval --json` on small hand-built benchmark
layouts, for every dataset and every protocol the command line accepts for it."""
import json

import numpy as np
import pytest

import stereoflow
from conftest import write_png_gray8

W, H = 24, 10
RNG = np.random.default_rng(7)


def gt_map(frame):
    d = 5.0 + 40.0 * RNG.random((H, W), dtype=np.float32)
    d[RNG.random((H, W)) < 0.2] = np.inf  # unknown ground truth
    return d


def prediction(gt):
    base = np.where(np.isfinite(gt), gt, 20.0)
    p = base + (RNG.random(gt.shape, dtype=np.float32) - 0.5) * 12.0 * RNG.random(gt.shape, dtype=np.float32)
    p[RNG.random(gt.shape) < 0.05] = np.inf  # holes
    return np.maximum(p, 0.0).astype(np.float32)


def mask():
    return [[255 if RNG.random() > 0.25 else (128 if RNG.random() > 0.5 else 0) for _ in range(W)] for _ in range(H)]


def view(path):
    stereoflow.write_disparity(path, np.ones((H, W), np.float32))  # a 16-bit PNG of the size


def build(dataset, root, pred):
    """Writes the layout; returns the frames in listing order as Evaluator.add keywords."""
    frames = []
    if dataset in ("kitti2015", "kitti2012"):
        names = ("image_2", "image_3", "disp_occ_0", "disp_noc_0") if dataset == "kitti2015" else (
            "colored_0", "colored_1", "disp_occ", "disp_noc")
        for f in range(3):
            name = f"{f:06}_10.png"
            t = root / "training"
            for d in names:
                (t / d).mkdir(parents=True, exist_ok=True)
            view(t / names[0] / name)
            view(t / names[1] / name)
            gt = gt_map(f)
            stereoflow.write_disparity(t / names[2] / name, gt)
            noc = gt.copy()
            noc[:, ::5] = np.inf
            stereoflow.write_disparity(t / names[3] / name, noc)
            kw = {}
            if dataset == "kitti2015":
                obj = [[1 if (x + y + f) % 3 == 0 else 0 for x in range(W)] for y in range(H)]
                write_png_gray8(t / "obj_map" / name, obj)
                kw["obj_map"] = np.array(obj, np.uint8)
            p = prediction(gt)
            out = pred / "training" / names[0] / name.replace(".png", ".pfm")
            out.parent.mkdir(parents=True, exist_ok=True)
            stereoflow.write_disparity(out, p)
            # As eval reads them: the PNG16 round trip quantises the ground truth.
            kw.update(gt=stereoflow.read_disparity(t / names[2] / name),
                      gt_noc=stereoflow.read_disparity(t / names[3] / name), pred=p)
            frames.append(kw)
    elif dataset == "middlebury":
        for scene in ("Adirondack", "Motorcycle"):
            s = root / "trainingQ" / scene
            s.mkdir(parents=True)
            view(s / "im0.png")
            view(s / "im1.png")
            gt = gt_map(0)
            stereoflow.write_disparity(s / "disp0GT.pfm", gt)
            m = mask()
            write_png_gray8(s / "mask0nocc.png", m)
            (s / "calib.txt").write_text("cam0=[1 0 0; 0 1 0; 0 0 1]\ndoffs=0\nbaseline=100\nndisp=40\nisint=0\n")
            p = prediction(gt)
            out = pred / "trainingQ" / scene / "im0.pfm"
            out.parent.mkdir(parents=True)
            stereoflow.write_disparity(out, p)
            frames.append(dict(gt=gt, mask=np.array(m, np.uint8), pred=p, ndisp=40.0))
    elif dataset == "eth3d":
        for scene in ("delivery_area_1l", "electro_1l"):
            s = root / "two_view_training" / scene
            s.mkdir(parents=True)
            view(s / "im0.png")
            view(s / "im1.png")
            g = root / "two_view_training_gt" / scene
            g.mkdir(parents=True)
            gt = gt_map(0)
            stereoflow.write_disparity(g / "disp0GT.pfm", gt)
            m = mask()
            write_png_gray8(g / "mask0nocc.png", m)
            p = prediction(gt)
            out = pred / "two_view_training" / scene / "im0.pfm"
            out.parent.mkdir(parents=True)
            stereoflow.write_disparity(out, p)
            frames.append(dict(gt=gt, mask=np.array(m, np.uint8), pred=p))
    elif dataset == "sceneflow":
        for i in (6, 7):
            for side in ("left", "right"):
                d = root / "frames_finalpass" / "TEST" / "A" / "0000" / side
                d.mkdir(parents=True, exist_ok=True)
                view(d / f"{i:04}.png")
            g = root / "disparity" / "TEST" / "A" / "0000" / "left"
            g.mkdir(parents=True, exist_ok=True)
            gt = np.where(np.isfinite(gt_map(0)), gt_map(0), 300.0).astype(np.float32)
            stereoflow.write_disparity(g / f"{i:04}.pfm", gt)
            p = prediction(gt)
            out = pred / "frames_finalpass" / "TEST" / "A" / "0000" / "left" / f"{i:04}.pfm"
            out.parent.mkdir(parents=True, exist_ok=True)
            stereoflow.write_disparity(out, p)
            frames.append(dict(gt=gt, pred=p))
    return frames


def cli_args(dataset):
    return {"middlebury": ["--split", "Q"], "sceneflow": ["--subset", "full"]}.get(dataset, [])


@pytest.mark.parametrize("dataset", ["kitti2015", "kitti2012", "middlebury", "eth3d", "sceneflow"])
def test_metrics_and_evaluator_equal_eval_json_for_every_protocol(dataset, cli, tmp_path):
    root, pred = tmp_path / "data", tmp_path / "pred"
    frames = build(dataset, root, pred)
    split = "Q" if dataset == "middlebury" else "F"
    compared = 0
    for protocol in stereoflow.protocols():
        out = tmp_path / f"{protocol}.json"
        run = cli("--quiet", "eval", "--dataset", dataset, "--root", root, "--pred-dir", pred,
                  "--protocol", protocol, *cli_args(dataset), "--json", out, check=False)
        if run.returncode != 0:
            # The protocol does not apply to this dataset: the library refuses it too.
            with pytest.raises(ValueError):
                stereoflow.Evaluator(dataset, protocol, split=split)
            continue
        want = json.loads(out.read_text())
        ev = stereoflow.Evaluator(dataset, protocol, split=split)
        for i, kw in enumerate(frames):
            entry = ev.add(**kw, id=want["images"][i]["id"])
            expected = {k: v for k, v in want["images"][i].items() if k != "id"}
            assert entry == expected, f"{dataset}/{protocol} frame {i}"
            one = stereoflow.metrics(dataset=dataset, protocol=protocol, split=split, **kw)
            assert one == expected, f"{dataset}/{protocol} metrics() frame {i}"
        got = ev.result()
        for key in ("summary", "images", "count", "protocol", "without_ground_truth"):
            assert got[key] == want[key], f"{dataset}/{protocol}: {key}"
        assert len(ev) == len(frames)
        compared += 1
    assert compared >= 1


def test_evaluate_is_the_cli_eval(cli, tmp_path):
    root, pred = tmp_path / "data", tmp_path / "pred"
    build("kitti2015", root, pred)
    out = tmp_path / "r.json"
    cli("--quiet", "eval", "--dataset", "kitti2015", "--root", root, "--pred-dir", pred, "--json", out)
    assert stereoflow.evaluate("kitti2015", root, pred) == json.loads(out.read_text())


def test_bad_metric_input_raises():
    gt = np.ones((4, 5), np.float32)
    with pytest.raises(ValueError, match="does not match"):
        stereoflow.metrics(np.ones((4, 6), np.float32), gt)
    with pytest.raises(ValueError, match="unknown protocol"):
        stereoflow.metrics(gt, gt, protocol="nope")
    with pytest.raises(ValueError, match="unknown dataset"):
        stereoflow.metrics(gt, gt, dataset="nope")
    with pytest.raises(ValueError, match="mask"):
        stereoflow.metrics(gt, gt, dataset="eth3d", mask=np.ones((3, 3), np.uint8))
    with pytest.raises(ValueError, match="ndisp"):
        stereoflow.metrics(gt, gt, dataset="middlebury")
    with pytest.raises(ValueError, match="no frame"):
        stereoflow.Evaluator().result()
