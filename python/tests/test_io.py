"""Readers and writers round-trip; depth and point clouds follow the CLI's camera."""
import numpy as np
import pytest

import stereoflow
from conftest import MOTO


@pytest.mark.parametrize("ext", ["pfm", "exr", "npy", "png"])
def test_disparity_round_trip(tmp_path, ext):
    d = (np.arange(30, dtype=np.float32).reshape(5, 6) * 1.25 + 0.5)
    d[0, 0] = np.inf
    p = tmp_path / f"d.{ext}"
    stereoflow.write_disparity(p, d)
    back = stereoflow.read_disparity(p)
    assert back.shape == (5, 6) and back.dtype == np.float32
    if ext == "png":  # KITTI uint16: 1/256 px steps, 0 = invalid
        assert np.isinf(back[0, 0])
        assert np.abs(back[1:] - d[1:]).max() <= 1 / 256
    else:
        assert np.array_equal(back, d)


def test_depth_and_point_cloud_use_the_calibration(tmp_path):
    calib = tmp_path / "k.txt"
    calib.write_text("500 0 2.5 0 500 2 0 0 1\n0.1 4\n")
    d = np.full((5, 6), 46.0, np.float32)
    z = stereoflow.depth_from_disparity(d, calib)
    assert np.allclose(z, 500 * 0.1 / 50.0)
    img = np.full((5, 6, 3), 200, np.uint8)
    xyz, rgb = stereoflow.point_cloud(d, img, calib)
    assert xyz.shape == (30, 3) and rgb.shape == (30, 3) and (rgb == 200).all()
    assert np.allclose(xyz[:, 2], 1.0)
    # Motorcycle's own calib.txt (Middlebury, with doffs).
    gt = stereoflow.read_disparity(MOTO / "disp0GT.pfm")
    z = stereoflow.depth_from_disparity(gt, MOTO / "calib.txt")
    assert 1.0 < np.nanmedian(z[np.isfinite(z)]) < 10.0


def test_reader_errors():
    with pytest.raises(FileNotFoundError):
        stereoflow.read_disparity("missing.pfm")
    with pytest.raises(ValueError, match="unknown disparity format"):
        stereoflow.write_disparity("x.txt", np.zeros((2, 2), np.float32))
    with pytest.raises(ValueError, match="H x W"):
        stereoflow.write_disparity("x.pfm", np.zeros(4, np.float32))
