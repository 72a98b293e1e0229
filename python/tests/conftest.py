"""Shared fixtures: the repository, the command-line binary and small file writers."""
import os
import struct
import subprocess
import zlib
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
MOTO = REPO / "tests" / "data" / "motorcycle"


def cli_binary() -> Path:
    """The `stereoflow` binary of the same build: $STEREOFLOW, or the cargo target folder's."""
    env = os.environ.get("STEREOFLOW")
    target = Path(os.environ.get("CARGO_TARGET_DIR", REPO / "target"))
    path = Path(env) if env else target / "debug" / "stereoflow"
    if not path.exists():
        pytest.fail(f"{path}: no stereoflow binary (cargo build, or set STEREOFLOW)")
    return path


@pytest.fixture(scope="module")
def cli():
    binary = cli_binary()

    def run(*args, check=True):
        return subprocess.run([str(binary), *map(str, args)], check=check, capture_output=True, text=True)

    return run


def write_png_gray8(path: Path, rows):
    """An 8-bit gray PNG from a list of rows of ints (stdlib only)."""
    h, w = len(rows), len(rows[0])
    raw = b"".join(b"\0" + bytes(r) for r in rows)

    def chunk(tag, data):
        return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))

    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0))
        + chunk(b"IDAT", zlib.compress(raw))
        + chunk(b"IEND", b"")
    )
