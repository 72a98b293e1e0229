#!/usr/bin/env python3
"""Writes the text, safetensors and .pth seeds of fuzz/seeds/ (stdlib only).

Image and disparity seeds come from the Rust helper (`make_seeds`, the tool's
own writers); see scripts/tools/fuzz.sh seeds. Every seed stays small (< 100 KB):
cut-down copies of the shipped weights, the weights-spec configs and rename
tables, and hand-built PyTorch zip checkpoints in torch.save's layout.
"""
import collections, io, json, os, pickle, shutil, struct, sys, types, zipfile

ROOT = os.path.abspath(sys.argv[1] if len(sys.argv) > 1 else ".")
SEEDS = os.path.join(ROOT, "fuzz", "seeds")


def out(target, name, data):
    d = os.path.join(SEEDS, target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


# ---- safetensors: cut-down copies of the shipped tiny model -------------------
def st_file(header, data):
    h = json.dumps(header, separators=(",", ":")).encode()
    h += b" " * (-len(h) % 8)
    return struct.pack("<Q", len(h)) + h + data


src = open(os.path.join(ROOT, "weights", "stereoflow-tiny.safetensors"), "rb").read()
n = struct.unpack("<Q", src[:8])[0]
header = json.loads(src[8 : 8 + n])
meta = header.pop("__metadata__")
body = src[8 + n :]
names = list(header)
# (a) the metadata (config) and the first few small tensors with their real data
sub, data = {"__metadata__": meta}, b""
for k in [k for k in names if "bias" in k][:4] + [names[0]]:
    e = header[k]
    b0, b1 = e["data_offsets"]
    sub[k] = dict(dtype=e["dtype"], shape=e["shape"], data_offsets=[len(data), len(data) + b1 - b0])
    data += body[b0:b1]
out("safetensors", "tiny-subset.safetensors", st_file(sub, data))
# (b) the same without metadata (a plain safetensors file, not converted by the tool)
del sub["__metadata__"]
out("safetensors", "plain.safetensors", st_file(sub, data))
# (c) the full tensor table and config of the shipped model, every tensor pointing at
#     one 4-byte slot: passes the header and manifest checks, fails on loading the data
full = {"__metadata__": meta}
for k in names:
    full[k] = dict(header[k], data_offsets=[0, 4])
out("safetensors", "tiny-table.safetensors", st_file(full, b"\0" * 4))
# (d) f16 and i64 tensors
out("safetensors", "dtypes.safetensors", st_file(
    {"a": dict(dtype="F16", shape=[2, 2], data_offsets=[0, 8]),
     "b": dict(dtype="I64", shape=[1], data_offsets=[8, 16]),
     "c": dict(dtype="BF16", shape=[0], data_offsets=[16, 16])},
    struct.pack("<4e", 1, 2, 3, 4) + struct.pack("<q", 7)))

# ---- .pth: torch.save's zip layout, pickled with stand-in torch globals ---------
torch = types.ModuleType("torch")
tutils = types.ModuleType("torch._utils")
sys.modules.update({"torch": torch, "torch._utils": tutils})


def _rebuild_tensor_v2(*a):
    raise RuntimeError("stand-in")


_rebuild_tensor_v2.__module__ = "torch._utils"
tutils._rebuild_tensor_v2 = _rebuild_tensor_v2
torch._utils = tutils
for cls in ["FloatStorage", "HalfStorage", "LongStorage", "BFloat16Storage"]:
    c = type(cls, (), {"__module__": "torch"})
    setattr(torch, cls, c)


class Storage:
    def __init__(self, kind, key, numel, data):
        self.kind, self.key, self.numel, self.data = kind, key, numel, data


class Tensor:
    def __init__(self, storage, offset, shape, stride):
        self.args = (storage, offset, tuple(shape), tuple(stride), False, collections.OrderedDict())

    def __reduce__(self):
        return (_rebuild_tensor_v2, self.args)


class P(pickle.Pickler):
    def persistent_id(self, obj):
        if isinstance(obj, Storage):
            return ("storage", getattr(torch, obj.kind), obj.key, "cpu", obj.numel)
        return None


def pth(archive, obj, storages, compress=zipfile.ZIP_STORED):
    buf = io.BytesIO()
    P(buf, protocol=2).dump(obj)
    z = io.BytesIO()
    with zipfile.ZipFile(z, "w", compress) as zf:
        zf.writestr(f"{archive}/data.pkl", buf.getvalue())
        zf.writestr(f"{archive}/byteorder", "little")
        for s in storages:
            zf.writestr(f"{archive}/data/{s.key}", s.data)
        zf.writestr(f"{archive}/version", "3\n")
    return z.getvalue()


def f32(*v):
    return struct.pack(f"<{len(v)}f", *v)


s0 = Storage("FloatStorage", "0", 6, f32(1, 2, 3, 4, 5, 6))
s1 = Storage("FloatStorage", "1", 2, f32(0.5, -0.5))
sd = collections.OrderedDict([
    ("module.cnet.conv1.weight", Tensor(s0, 0, [2, 3], [3, 1])),
    ("module.cnet.conv1.bias", Tensor(s1, 0, [2], [1])),
    ("module.fnet.conv1.weight_t", Tensor(s0, 0, [3, 2], [1, 3])),  # transposed view
])
out("pth", "model.pth", pth("tiny", {"model": sd}, [s0, s1]))
out("pth", "state_dict.pth", pth("ckpt", {"state_dict": sd, "epoch": 3, "optimizer": None}, [s0, s1], zipfile.ZIP_DEFLATED))
h0 = Storage("HalfStorage", "0", 4, struct.pack("<4e", 1, 2, 3, 4))
l0 = Storage("LongStorage", "1", 1, struct.pack("<q", 42))
bare = collections.OrderedDict([("w", Tensor(h0, 1, [3], [1])), ("n", Tensor(l0, 0, [], []))])
out("pth", "bare-f16.pth", pth("archive", bare, [h0, l0]))

# ---- calib.txt: the Middlebury 2014 layout (Motorcycle at full and quarter size) ----
out("calib", "motorcycle-full.txt",
    "cam0=[3979.911 0 1244.772; 0 3979.911 1019.507; 0 0 1]\n"
    "cam1=[3979.911 0 1369.115; 0 3979.911 1019.507; 0 0 1]\n"
    "doffs=124.343\nbaseline=193.001\nwidth=2964\nheight=1988\nndisp=270\nisint=0\n"
    "vmin=23\nvmax=229\ndyavg=0\ndymax=0\n")
out("calib", "motorcycle-quarter.txt",
    "# quarter size (tests/data/motorcycle/README.md)\r\n"
    "cam0=[994.978 0 311.193; 0 994.978 254.877; 0 0 1]\r\n"
    "cam1=[994.978 0 342.279; 0 994.978 254.877; 0 0 1]\r\n"
    "doffs = 31.086\r\nbaseline = 193.001\r\nwidth = 741\r\nheight = 500\r\nndisp = 68\r\n")

# ---- list files (infer --list) -----------------------------------------------
out("list", "pairs.txt", "# left right [id]\nim0.png im1.png\nscene/a/left.png scene/a/right.png a\n\n"
    "  ../other/l.jpg\t../other/r.jpg  other-1  \n")
out("list", "one.txt", "left.png right.png\n")

# ---- config JSON and rename tables: the shipped ones ---------------------------
os.makedirs(os.path.join(SEEDS, "config"), exist_ok=True)
for f in sorted(os.listdir(os.path.join(ROOT, "weights-spec", "configs"))):
    shutil.copy(os.path.join(ROOT, "weights-spec", "configs", f), os.path.join(SEEDS, "config", f))
os.makedirs(os.path.join(SEEDS, "mapping"), exist_ok=True)
for f in sorted(os.listdir(os.path.join(ROOT, "weights-spec", "mappings"))):
    shutil.copy(os.path.join(ROOT, "weights-spec", "mappings", f), os.path.join(SEEDS, "mapping", f))
out("mapping", "all-keys.toml", 'drop = ["*", "a*b*c", ""]\n[exact]\n"x.y" = "z"\n[prefix]\n"module." = ""\n"m" = "n."\n')
# ---- eval --merge parts: the tool's own parts of a 3-pair folder dataset -----------
def merge_part_seeds():
    """Runs target/debug/stereoflow (or $STEREOFLOW) on a 3-pair folder dataset with PFM
    ground truth and writes shard 0/2 and 1/2 of its eval as seeds."""
    import subprocess, tempfile, zlib

    exe = os.environ.get("STEREOFLOW", os.path.join(ROOT, "target", "debug", "stereoflow"))
    if not os.path.exists(exe):
        print("no", exe, "(cargo build): merge_part seeds left as they are")
        return

    def png_gray(path, w, h):
        rows = b"".join(b"\0" + bytes((x * 40 + y * 20) % 256 for x in range(w)) for y in range(h))
        chunk = lambda t, d: struct.pack(">I", len(d)) + t + d + struct.pack(">I", zlib.crc32(t + d))
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
        with open(path, "wb") as f:
            f.write(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(rows)) + chunk(b"IEND", b""))

    def pfm(path, w, h, values):
        with open(path, "wb") as f:
            f.write(b"Pf\n%d %d\n-1.0\n" % (w, h) + struct.pack("<%df" % (w * h), *values))

    with tempfile.TemporaryDirectory() as d:
        w, h = 6, 4
        for name in ("l", "r", "gt", "pred"):
            os.makedirs(os.path.join(d, name))
        for i in range(3):
            png_gray(os.path.join(d, "l", f"s{i}.png"), w, h)
            png_gray(os.path.join(d, "r", f"s{i}.png"), w, h)
            gt = [10.0 + x + i if (x + y) % 5 else float("inf") for y in range(h) for x in range(w)]
            pfm(os.path.join(d, "gt", f"s{i}.pfm"), w, h, gt)
            pred = [v + ((x * 7 + y * 3 + i) % 5) * 0.8 - 1.0 for (x, y), v in
                    zip(((x, y) for y in range(h) for x in range(w)), gt)]
            pfm(os.path.join(d, "pred", f"s{i}.pfm"), w, h, [v if v == v else 0.0 for v in pred])
        for k in range(2):
            part = os.path.join(d, f"part{k}.json")
            subprocess.run([exe, "--quiet", "eval", "--dataset", "folder", "--root", os.path.join(d, "l"),
                            "--left", os.path.join(d, "l", "*.png"), "--right", os.path.join(d, "r", "*.png"),
                            "--gt", os.path.join(d, "gt", "*.pfm"), "--pred-dir", os.path.join(d, "pred"),
                            "--shard", f"{k}/2", "--json", part], check=True)
            with open(part, "rb") as f:
                out("merge_part", f"folder-part{k}of2.json", f.read())


merge_part_seeds()
print("python seeds written under", SEEDS)
