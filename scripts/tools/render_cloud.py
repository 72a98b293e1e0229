#!/usr/bin/env python3
"""Renders a binary little-endian PLY point cloud written by `stereoflow infer
--format ply` as a picture: the points turned by --yaw/--pitch degrees about the
cloud's centre, projected orthographically, splatted with a z-buffer.

    .venv-ref/bin/python scripts/tools/render_cloud.py cloud.ply out.png [--yaw 35 --pitch -20]

Needs numpy and Pillow (scripts/train/requirements.txt installs both).
"""
import argparse
import numpy as np
from PIL import Image


def read_ply(path):
    with open(path, "rb") as f:
        data = f.read()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode("ascii").splitlines()
    assert header[1] == "format binary_little_endian 1.0", header[1]
    n = next(int(l.split()[2]) for l in header if l.startswith("element vertex"))
    dtype = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("r", "u1"), ("g", "u1"), ("b", "u1")])
    v = np.frombuffer(data, dtype=dtype, count=n, offset=end)
    return np.stack([v["x"], v["y"], v["z"]], 1).astype(np.float64), np.stack([v["r"], v["g"], v["b"]], 1)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("ply")
    ap.add_argument("out")
    ap.add_argument("--yaw", type=float, default=35.0)
    ap.add_argument("--pitch", type=float, default=-20.0)
    ap.add_argument("--width", type=int, default=900)
    ap.add_argument("--splat", type=int, default=2)
    a = ap.parse_args()
    xyz, rgb = read_ply(a.ply)
    c = np.median(xyz, 0)
    yaw, pitch = np.radians(a.yaw), np.radians(a.pitch)
    ry = np.array([[np.cos(yaw), 0, np.sin(yaw)], [0, 1, 0], [-np.sin(yaw), 0, np.cos(yaw)]])
    rx = np.array([[1, 0, 0], [0, np.cos(pitch), -np.sin(pitch)], [0, np.sin(pitch), np.cos(pitch)]])
    p = (xyz - c) @ (rx @ ry).T
    lo, hi = np.percentile(p[:, :2], 0.5, 0), np.percentile(p[:, :2], 99.5, 0)
    scale = (a.width - 20) / (hi[0] - lo[0])
    height = int((hi[1] - lo[1]) * scale) + 20
    u = ((p[:, 0] - lo[0]) * scale + 10).astype(int)
    v = ((p[:, 1] - lo[1]) * scale + 10).astype(int)
    img = np.full((height, a.width, 3), 255, np.uint8)
    zbuf = np.full((height, a.width), np.inf)
    order = np.argsort(-p[:, 2])  # far to near: nearer points overwrite
    for du in range(a.splat):
        for dv in range(a.splat):
            uu, vv = u[order] + du, v[order] + dv
            ok = (uu >= 0) & (uu < a.width) & (vv >= 0) & (vv < height)
            img[vv[ok], uu[ok]] = rgb[order][ok]
            zbuf[vv[ok], uu[ok]] = np.minimum(zbuf[vv[ok], uu[ok]], p[order][ok, 2])
    Image.fromarray(img).save(a.out, optimize=True)
    print(f"{a.out}: {len(xyz)} points, {a.width}x{height}")


if __name__ == "__main__":
    main()
