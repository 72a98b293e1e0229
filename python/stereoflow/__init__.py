"""StereoFlow stereo matching and the stereo benchmarks' official metrics.

The functions and classes are the ``stereoflow`` command line's own code (the Rust crate,
compiled): ``Model.infer`` gives the disparity ``stereoflow infer`` writes, ``metrics``
and ``Evaluator`` the numbers ``stereoflow eval --json`` reports, with the same keys and
protocol names. Arrays are numpy arrays; errors are ``ValueError`` (bad input) or
``OSError`` (files) with the command line's messages.
"""
from ._stereoflow import (
    Evaluator,
    Model,
    __version__,
    depth_from_disparity,
    evaluate,
    metrics,
    point_cloud,
    protocols,
    read_disparity,
    read_image,
    write_disparity,
)

__all__ = [
    "Evaluator",
    "Model",
    "__version__",
    "depth_from_disparity",
    "evaluate",
    "metrics",
    "point_cloud",
    "protocols",
    "read_disparity",
    "read_image",
    "write_disparity",
]
