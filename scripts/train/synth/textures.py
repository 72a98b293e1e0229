"""Texture library for the synthetic scenes: photographs that ship inside packages
(scikit-image's data folder, Debian's OpenCV sample images, Debian's desktop wallpapers and
backgrounds) plus procedural textures.

The library is built once per process and cached. Its content is deterministic for a given
set of installed photographs; `library().source` says which photographs were found, and the
writer records it in every dataset's `synth.json`.
"""
import glob
import importlib.util
import os
import re

import numpy as np

# Photographs excluded on purpose: the Middlebury Motorcycle pair is a held-out real test;
# horse / lfw / no_time_for_that / multipage are silhouettes, faces arrays or animations.
_SKIMAGE_PHOTOS = [
    "astronaut.png", "brick.png", "camera.png", "cell.png", "chelsea.png", "chessboard_RGB.png",
    "clock_motion.png", "coffee.png", "coins.png", "color.png", "grass.png", "gravel.png",
    "hubble_deep_field.jpg", "ihc.png", "microaneurysms.png", "moon.png", "page.png",
    "retina.jpg", "rocket.jpg", "text.png",
]
_OPENCV_DIRS = ["/usr/share/opencv4/samples/data", "/usr/share/opencv/samples/data",
                "/usr/share/doc/opencv-doc/examples/data"]
_OPENCV_EXCLUDE = ("aloe", "tsukuba", "left", "right")  # stereo pairs: keep them out of training
# Debian's wallpaper packages (gnome-backgrounds, mate-backgrounds, plasma-workspace-wallpapers,
# ukui-wallpapers): photographs of landscapes, plants, objects, and some renders. A Plasma
# wallpaper is a folder of one picture at several sizes (contents/images/WxH.jpg, and
# images_dark/ variants): one file per wallpaper, the largest at most _WALLPAPER_MAX_WIDTH wide.
_WALLPAPER_DIRS = ["/usr/share/backgrounds", "/usr/share/wallpapers"]
_WALLPAPER_MAX_WIDTH = 2560
_IMAGE_EXT = (".jpg", ".jpeg", ".png", ".webp")
# Photographs are reduced to this longest side when loaded: the scenes sample them at 0.5..2.5
# texels per pixel over 320x256 crops, and 60 full-size wallpapers would hold gigabytes.
_MAX_SIDE = 768


def _skimage_data_dir():
    spec = importlib.util.find_spec("skimage")
    if spec is None or not spec.submodule_search_locations:
        return None
    d = os.path.join(list(spec.submodule_search_locations)[0], "data")
    return d if os.path.isdir(d) else None


def _load_image(path):
    """(H, W, 3) float32 0..255, longest side at most _MAX_SIDE, or None if no image library
    can read it."""
    try:
        from PIL import Image
        try:
            with Image.open(path) as im:
                im = im.convert("RGB")
                if max(im.size) > _MAX_SIDE:
                    f = _MAX_SIDE / max(im.size)
                    im = im.resize((max(1, round(im.size[0] * f)), max(1, round(im.size[1] * f))),
                                   Image.LANCZOS)
                return np.asarray(im, dtype=np.float32)
        except OSError:  # a format this pillow was built without (webp)
            return None
    except ImportError:
        pass
    try:
        import imageio.v2 as iio
        a = np.asarray(iio.imread(path), dtype=np.float32)
    except Exception:  # noqa: BLE001 - optional dependency
        return None
    if a.ndim == 2:
        a = np.repeat(a[:, :, None], 3, axis=2)
    return a[:, :, :3]


def _wallpaper_paths():
    """One picture per wallpaper under _WALLPAPER_DIRS, in a fixed order."""
    out = []
    for root in _WALLPAPER_DIRS:
        for d, dirs, files in sorted(os.walk(root)):
            dirs.sort()
            if os.path.basename(d) == "images_dark":
                continue
            pics = [f for f in sorted(files) if f.lower().endswith(_IMAGE_EXT)
                    and not f.startswith("screenshot.")]  # Plasma's preview of its picture
            if os.path.basename(d) == "images":  # Plasma: the same picture at several sizes
                sized = []
                for f in pics:
                    m = re.match(r"(\d+)x(\d+)\.", f)
                    if m and int(m.group(1)) <= _WALLPAPER_MAX_WIDTH:
                        sized.append((int(m.group(1)), f))
                pics = [max(sized)[1]] if sized else pics[:1]
            else:  # MATE: Elephants.jpg beside Elephants_3840x2160.jpg
                pics = [f for f in pics if not re.search(r"_\d+x\d+\.", f)]
            out += [os.path.join(d, f) for f in pics]
    return out


def _photo_name(path):
    """A photograph's name in `source`: the file name, or the wallpaper's folder for Plasma's
    contents/images/WxH.* files."""
    parts = path.split(os.sep)
    if len(parts) >= 4 and parts[-2] == "images" and parts[-3] == "contents":
        return parts[-4]
    return os.path.basename(path)


def photo_paths():
    out = []
    d = _skimage_data_dir()
    if d:
        out += [os.path.join(d, n) for n in _SKIMAGE_PHOTOS if os.path.exists(os.path.join(d, n))]
    for od in _OPENCV_DIRS:
        for p in sorted(glob.glob(os.path.join(od, "*.jpg")) + glob.glob(os.path.join(od, "*.png"))):
            if not any(x in os.path.basename(p).lower() for x in _OPENCV_EXCLUDE):
                out.append(p)
    return out + _wallpaper_paths()


def _upsample(a, H, W):
    """Bilinear resize of a 2-D array to (H, W) (align corners)."""
    h, w = a.shape
    ys = np.linspace(0, h - 1, H)
    xs = np.linspace(0, w - 1, W)
    y0 = np.floor(ys).astype(int).clip(0, h - 2)
    x0 = np.floor(xs).astype(int).clip(0, w - 2)
    fy = (ys - y0)[:, None]
    fx = (xs - x0)[None, :]
    a00 = a[y0][:, x0]
    a01 = a[y0][:, x0 + 1]
    a10 = a[y0 + 1][:, x0]
    a11 = a[y0 + 1][:, x0 + 1]
    return (a00 * (1 - fy) * (1 - fx) + a01 * (1 - fy) * fx + a10 * fy * (1 - fx)
            + a11 * fy * fx)


def procedural_texture(rng, size=256):
    """A colour texture (size, size, 3) float32 0..255: fractal noise, stripes, checks or
    blobs, drawn from `rng`."""
    kind = rng.integers(0, 4)
    S = size
    if kind == 0:  # fractal value noise
        g = np.zeros((S, S))
        amp = 1.0
        for octave in range(2, 8):
            n = 2 ** octave
            g += amp * _upsample(rng.standard_normal((n + 1, n + 1)), S, S)
            amp *= rng.uniform(0.45, 0.75)
    elif kind == 1:  # sum of oriented sinusoids
        y, x = np.mgrid[0:S, 0:S].astype(np.float64)
        g = np.zeros((S, S))
        for _ in range(rng.integers(1, 4)):
            th = rng.uniform(0, np.pi)
            f = rng.uniform(0.02, 0.25)
            g += np.sin(2 * np.pi * f * (np.cos(th) * x + np.sin(th) * y) + rng.uniform(0, 6.3))
        g += 0.3 * _upsample(rng.standard_normal((33, 33)), S, S)
    elif kind == 2:  # checks / bricks with noise
        y, x = np.mgrid[0:S, 0:S]
        c = int(rng.integers(4, 32))
        g = (((x // c) + (y // max(2, c // int(rng.integers(1, 3))))) % 2).astype(np.float64)
        g += 0.25 * _upsample(rng.standard_normal((S // 2 + 1, S // 2 + 1)), S, S)
    else:  # blobs
        g = _upsample(rng.standard_normal((9, 9)), S, S)
        g = np.tanh(3 * g) + 0.2 * _upsample(rng.standard_normal((65, 65)), S, S)
    g = (g - g.mean()) / (g.std() + 1e-6)
    base = rng.uniform(40, 215, size=3)
    contrast = rng.uniform(20, 60, size=3) * rng.choice([-1.0, 1.0], size=3, p=[0.2, 0.8])
    tex = base[None, None, :] + g[:, :, None] * contrast[None, None, :]
    return np.clip(tex, 0, 255).astype(np.float32)


def _blur2d(a, sigma=0.6):
    r = 2
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma) ** 2)
    k /= k.sum()
    p = np.pad(a, ((r, r), (r, r), (0, 0)), mode="reflect")
    h = sum(k[i] * p[:, i:i + a.shape[1]] for i in range(2 * r + 1))
    return sum(k[i] * h[i:i + a.shape[0]] for i in range(2 * r + 1)).astype(np.float32)


def mip_pyramid(img, min_size=32):
    """[level 0 (slightly pre-filtered), level 1 (2x2 box of level 0), ...]: sampling a level
    at <= ~1.2 texels per pixel keeps both views free of aliasing."""
    levels = [_blur2d(img)]
    while min(levels[-1].shape[:2]) >= 2 * min_size:
        a = levels[-1]
        h, w = a.shape[0] // 2 * 2, a.shape[1] // 2 * 2
        a = a[:h, :w]
        levels.append(((a[0::2, 0::2] + a[1::2, 0::2] + a[0::2, 1::2] + a[1::2, 1::2]) / 4)
                      .astype(np.float32))
    return levels


class TextureLibrary:
    def __init__(self, use_photos=True, n_procedural=24, seed=12345):
        self.photos = []
        self.names = []
        if use_photos:
            for p in photo_paths():
                a = _load_image(p)
                if a is not None and min(a.shape[:2]) >= 64:
                    self.photos.append(mip_pyramid(a))
                    self.names.append(_photo_name(p))
        rng = np.random.Generator(np.random.PCG64(seed))
        self.procedural = [mip_pyramid(procedural_texture(rng)) for _ in range(n_procedural)]
        self.source = ("photos:" + ",".join(self.names)) if self.names else "procedural-only"

    def pick(self, rng, p_procedural=0.25):
        """A texture's mip pyramid: list of (h, w, 3) float32 arrays (shared; do not modify)."""
        if not self.photos or rng.random() < p_procedural:
            return self.procedural[rng.integers(0, len(self.procedural))]
        return self.photos[rng.integers(0, len(self.photos))]


_CACHE = {}


def library(use_photos=True):
    key = bool(use_photos)
    if key not in _CACHE:
        _CACHE[key] = TextureLibrary(use_photos=key)
    return _CACHE[key]
