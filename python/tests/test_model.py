"""Model.infer against the command line on the shipped Motorcycle pair."""
import numpy as np
import pytest

import stereoflow
from conftest import MOTO


@pytest.fixture(scope="module")
def model():
    return stereoflow.Model()


def test_infer_equals_the_cli_bit_for_bit(model, cli, tmp_path):
    out = tmp_path / "cli.pfm"
    cli("--quiet", "infer", MOTO / "im0.png", MOTO / "im1.png", "-o", out)
    want = stereoflow.read_disparity(out)
    got = model.infer(MOTO / "im0.png", MOTO / "im1.png")
    assert got.dtype == np.float32 and got.shape == want.shape == (500, 741)
    assert np.array_equal(got, want)
    # The same pixels given as an array (as the reader decodes them) give the same map.
    left, right = stereoflow.read_image(MOTO / "im0.png"), stereoflow.read_image(MOTO / "im1.png")
    assert left.shape == (500, 741, 3) and left.dtype == np.float32
    assert np.array_equal(model.infer(left, right), want)
    assert np.array_equal(model.infer(left.astype(np.uint8), right.astype(np.uint8)), want)


def test_samples_scale_and_options_match_the_cli(model, cli, tmp_path):
    out = tmp_path / "s"
    cli("--quiet", "infer", MOTO / "im0.png", MOTO / "im1.png", "-o", out, "--format", "pfm",
        "--samples", "2", "--seed", "5", "--scale", "0.5", "--iters", "2,2", "--steps", "1")
    mean, std = model.infer(MOTO / "im0.png", MOTO / "im1.png", samples=2, seed=5, scale=0.5,
                            iters=(2, 2), steps=1)
    assert np.array_equal(mean, stereoflow.read_disparity(out / "im0.pfm"))
    assert np.array_equal(std, stereoflow.read_disparity(out / "im0.std.pfm"))
    assert (std >= 0).all()
    assert model.config == "stereoflow-cpu"


def test_confidence_matches_the_cli_and_scores(model, cli, tmp_path):
    out = tmp_path / "c"
    cli("--quiet", "infer", MOTO / "im0.png", MOTO / "im1.png", "-o", out, "--format", "pfm",
        "--confidence", "--scale", "0.5", "--iters", "2,2", "--steps", "1")
    disp, conf = model.infer(MOTO / "im0.png", MOTO / "im1.png", scale=0.5, iters=(2, 2),
                             steps=1, confidence=True)
    assert np.array_equal(disp, stereoflow.read_disparity(out / "im0.pfm"))
    assert np.array_equal(conf, stereoflow.read_disparity(out / "im0.conf.pfm"))
    assert ((conf >= 0) & (conf <= 1)).all()
    gt = stereoflow.read_disparity(MOTO / "disp0GT.pfm")
    m = stereoflow.metrics(disp, gt, dataset="folder", confidence=conf)["all"]
    assert m["conf_ause"] < m["conf_ause_random"] and m["conf_auroc"] > 0.5


def test_bad_input_raises_and_the_model_stays_usable(model):
    small = np.zeros((40, 48, 3), np.uint8)
    with pytest.raises(ValueError, match="does not match left"):
        model.infer(small, np.zeros((40, 40, 3), np.uint8))
    with pytest.raises(ValueError, match="H x W"):
        model.infer(np.zeros(10, np.uint8), np.zeros(10, np.uint8))
    with pytest.raises(ValueError, match="channels"):
        model.infer(np.zeros((40, 48, 2), np.uint8), np.zeros((40, 48, 2), np.uint8))
    with pytest.raises(ValueError, match="uint8, uint16, float32 or float64"):
        model.infer(small.astype(np.complex64), small.astype(np.complex64))
    with pytest.raises(ValueError, match="scale"):
        model.infer(small, small, scale=0.0)
    with pytest.raises(ValueError, match="32 pixels"):
        model.infer(small, small, scale=0.25)
    with pytest.raises(FileNotFoundError, match="nope.png: file not found"):
        model.infer("nope.png", "nope.png")
    with pytest.raises(ValueError, match="iters"):
        model.infer(small, small, iters=(0, 1))
    with pytest.raises(ValueError, match="samples"):
        model.infer(small, small, samples=0)
    assert model.infer(small, small, iters=(1, 1), steps=1).shape == (40, 48)
    with pytest.raises(ValueError, match="device"):
        stereoflow.Model(device="tpu")
    with pytest.raises((ValueError, OSError)):
        stereoflow.Model(weights=MOTO / "im0.png")
