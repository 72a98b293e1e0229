"""Type stubs of the compiled module (the functions are re-exported by `stereoflow`)."""
from os import PathLike
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union, overload

import numpy as np
import numpy.typing as npt

__version__: str

Path = Union[str, "PathLike[str]"]
Image = Union[Path, npt.NDArray[Any]]
Map = Union[Path, npt.NDArray[np.floating[Any]]]
Metrics = Dict[str, Optional[Dict[str, Optional[float]]]]

class Model:
    """The stereo model: the built-in stereoflow-cpu (weights=None) or a converted
    safetensors file. threads: the model's thread pool (default: every core)."""

    def __init__(
        self,
        weights: Optional[Path] = None,
        device: str = "cpu",
        threads: Optional[int] = None,
        precision: str = "f32",
        max_disp: Optional[int] = None,
        max_memory: Optional[int] = None,
    ) -> None: ...
    @property
    def config(self) -> str: ...
    def infer(
        self,
        left: Image,
        right: Image,
        *,
        iters: Optional[Tuple[int, int]] = None,
        steps: Optional[int] = None,
        seed: int = 0,
        scale: float = 1.0,
        samples: int = 1,
        confidence: bool = False,
    ) -> Union[npt.NDArray[np.float32], Tuple[npt.NDArray[np.float32], ...]]:
        """Disparity (H x W float32, pixels) of a rectified pair given as paths or arrays
        (H x W or H x W x 3/4; uint8, uint16 / 257, floats in 0..255). With samples > 1,
        (mean, std) over the sampler runs of seeds seed .. seed + samples - 1. With
        confidence=True the left-right confidence (H x W, 0..1, as `infer --confidence`)
        comes last: (disparity, confidence) or (mean, std, confidence)."""

class Evaluator:
    """Accumulates frames as `stereoflow eval` pools them. dataset: kitti2015, kitti2012,
    middlebury, eth3d, sceneflow, folder; protocol: official or a paper's (protocols());
    split: Middlebury's resolution F, H or Q."""

    def __init__(
        self,
        dataset: str = "kitti2015",
        protocol: str = "official",
        *,
        split: str = "F",
        thresholds: Optional[Sequence[float]] = None,
    ) -> None: ...
    def add(
        self,
        pred: Map,
        gt: Map,
        *,
        gt_noc: Optional[Map] = None,
        mask: Optional[npt.NDArray[Any]] = None,
        obj_map: Optional[npt.NDArray[Any]] = None,
        ndisp: Optional[float] = None,
        isint: bool = False,
        std: Optional[Map] = None,
        confidence: Optional[Map] = None,
        id: Optional[str] = None,
    ) -> Metrics:
        """Scores one frame (invalid ground truth: inf or nan) and returns its metrics per
        mask, as its entry of `eval --json`'s images."""
    def result(self) -> Dict[str, Any]:
        """The `eval --json` document of every frame added."""
    def __len__(self) -> int: ...

def metrics(
    pred: Map,
    gt: Map,
    *,
    dataset: str = "kitti2015",
    protocol: str = "official",
    split: str = "F",
    thresholds: Optional[Sequence[float]] = None,
    gt_noc: Optional[Map] = None,
    mask: Optional[npt.NDArray[Any]] = None,
    obj_map: Optional[npt.NDArray[Any]] = None,
    ndisp: Optional[float] = None,
    isint: bool = False,
    std: Optional[Map] = None,
    confidence: Optional[Map] = None,
) -> Metrics:
    """One frame's metrics per mask ({"all": {...}, "noc": {...}}) as `eval --json` reports it."""

def evaluate(
    dataset: str,
    root: Path,
    pred_dir: Path,
    *,
    protocol: str = "official",
    split: Optional[str] = None,
    subset: Optional[str] = None,
    render_pass: Optional[str] = None,
    thresholds: Optional[Sequence[float]] = None,
    skip_missing: bool = False,
) -> Dict[str, Any]:
    """`stereoflow eval` over a benchmark folder and stored predictions: its JSON document."""

def protocols() -> List[str]: ...
def read_disparity(path: Path) -> npt.NDArray[np.float32]:
    """PFM, EXR, KITTI PNG16 or NPY as H x W float32; invalid pixels +inf."""
def read_image(path: Path) -> npt.NDArray[np.float32]:
    """PNG or JPEG as the model takes it: H x W x 3 float32 in 0..255."""
def write_disparity(path: Path, array: npt.NDArray[Any]) -> None:
    """Writes H x W atomically; the format from the extension (.pfm, .exr, .png, .npy)."""
def depth_from_disparity(disparity: Map, calib: Path) -> npt.NDArray[np.float32]:
    """Depth in metres, z = fx * B / (d + doffs); +inf where d + doffs <= 0."""
def point_cloud(
    disparity: Map,
    image: Image,
    calib: Path,
    *,
    z_far: Optional[float] = None,
    flying_pixels: float = 1.0,
) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.uint8]]:
    """(points N x 3 in metres, OpenCV camera frame; colours N x 3) as `--format ply`."""
