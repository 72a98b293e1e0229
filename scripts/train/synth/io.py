"""Minimal PNG / PFM writers and readers (numpy + zlib only), Middlebury conventions."""
import struct
import zlib

import numpy as np


def write_png(path, img):
    """8-bit PNG, (H, W) gray or (H, W, 3) RGB uint8; filter 0, deterministic bytes."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    if img.ndim == 2:
        h, w = img.shape
        ctype, ch = 0, 1
    else:
        h, w, ch = img.shape
        assert ch == 3
        ctype = 2
    raw = np.zeros((h, w * ch + 1), dtype=np.uint8)
    raw[:, 1:] = img.reshape(h, w * ch)

    def chunk(typ, body):
        return (struct.pack(">I", len(body)) + typ + body
                + struct.pack(">I", zlib.crc32(typ + body) & 0xFFFFFFFF))

    data = b"\x89PNG\r\n\x1a\n"
    data += chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, ctype, 0, 0, 0))
    data += chunk(b"IDAT", zlib.compress(raw.tobytes(), 6))
    data += chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(data)


def read_png(path):
    """(H, W) or (H, W, C) uint8 via PIL if present, else the reference's pure reader."""
    try:
        from PIL import Image
        with Image.open(path) as im:
            return np.asarray(im)
    except ImportError:
        from scripts.reference.sfio import read_png as rp
        a = rp(path)
        return a[:, :, 0] if a.shape[2] == 1 else a


def write_pfm(path, disp):
    """Single-channel little-endian PFM (scale -1), rows bottom to top."""
    disp = np.asarray(disp, dtype="<f4")
    h, w = disp.shape
    with open(path, "wb") as f:
        f.write(b"Pf\n%d %d\n-1\n" % (w, h))
        f.write(np.ascontiguousarray(disp[::-1]).tobytes())


def read_pfm(path):
    with open(path, "rb") as f:
        data = f.read()
    parts = data.split(b"\n", 3)
    assert parts[0] == b"Pf", parts[0]
    w, h = map(int, parts[1].split())
    scale = float(parts[2])
    dt = "<f4" if scale < 0 else ">f4"
    a = np.frombuffer(parts[3], dtype=dt, count=w * h).reshape(h, w)
    return a[::-1].astype(np.float32)
