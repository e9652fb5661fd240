"""Reference trajectories from the images alone: pycolmap structure from motion + open3d clouds.

``build_reference(seq, out_dir, ReferenceOptions(...))`` picks keyframes by image motion, runs SIFT
extraction, sequential + retrieval matching, incremental mapping and bundle adjustment of the keyframes
with the stereo pair as a rig of fixed calibrated baseline (so the model is metric), localises the other
frames against the keyframes' points, turns camera poses into body poses with the calibration and writes
``trajectory.txt``, ``points.ply``, ``report.json``, ``sparse/`` and the ``database.db`` cache.
See docs/reference.md.
"""

from vio.reference.build import ReferenceOptions, ReferenceResult, build_reference, select_frames
from vio.reference.colmap import ColmapOptions
from vio.reference.errors import (
    DegenerateMotionError,
    DisconnectedModelsError,
    ReferenceError,
    TooFewRegisteredError,
)
from vio.reference.keyframes import KeyframeOptions, select_keyframes
from vio.reference.localize import LocalizeOptions, localize_frames
from vio.reference.pairs import PairOptions, make_pairs
from vio.reference.poses import body_from_camera_pose, scale_from_baseline, stereo_from_extrinsics

__all__ = [
    "ColmapOptions", "DegenerateMotionError", "DisconnectedModelsError", "KeyframeOptions", "LocalizeOptions",
    "PairOptions", "ReferenceError", "ReferenceOptions", "ReferenceResult", "TooFewRegisteredError",
    "body_from_camera_pose", "build_reference", "localize_frames", "make_pairs", "scale_from_baseline",
    "select_frames", "select_keyframes", "stereo_from_extrinsics",
]
