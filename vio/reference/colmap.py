"""The pycolmap side of a reference: database with a feature cache, rig set-up, matching, mapping.

Written against pycolmap 4.2 (COLMAP with rigs and frames). The stereo pair is one rig whose
``sensor_from_rig`` (``T_C1C0`` from the calibration) is held fixed in every bundle adjustment
(``ba_refine_sensor_from_rig = False``), so the model comes out in metres. Intrinsics come from the
calibration (COLMAP ``OPENCV`` for radial-tangential, ``OPENCV_FISHEYE`` for equidistant, ``PINHOLE``)
and are held fixed too.

Cache: ``database.db`` keeps keypoints and descriptors; ``cache.json`` next to it records the extraction
key (extraction options + camera intrinsics + image root) and the images in the database. A later run
with the same key extracts only the images the database does not hold yet; another key rebuilds the
database. Matches are kept while the matching key (matcher and verification options) is unchanged;
pairs already matched are not matched again.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from vio.camera import CameraModel
from vio.errors import ConfigError
from vio.progress import Progress

log = logging.getLogger(__name__)

CACHE_VERSION = 1
#: images per pycolmap extraction call and pairs per matching call (the progress granularity)
EXTRACT_CHUNK = 16
MATCH_CHUNK = 64
#: initial-pair triangulation angle [deg] with a stereo rig (COLMAP's default: 16)
INIT_TRI_ANGLE_RIG_DEG = 4.0


@dataclass(frozen=True)
class ColmapOptions:
    """Extraction, matching and mapping settings (only those vio exposes)."""

    max_features: int = 1000
    num_threads: int = 2
    first_octave: int = 0             #: 0: native resolution (-1, COLMAP's default, doubles it: ~3x slower)
    peak_threshold: float = 0.0066666666666666671
    max_ratio: float = 0.8
    max_distance: float = 0.7
    min_num_inliers: int = 15
    ransac_max_error: float = 4.0
    refine_intrinsics: bool = False
    seed: int = 0
    extract_colors: bool = True
    # fewer and shorter intermediate adjustments than COLMAP's defaults (1.1, 5, 2): mapping the 93
    # keyframes of a 20 s render takes 44 instead of 79 CPU seconds, the final adjustment gives the same
    # ATE (1.42 vs 1.29 mm Sim(3))
    ba_global_frames_ratio: float = 1.4   #: global bundle adjustment when the model grew by this factor
    ba_global_max_refinements: int = 2    #: re-triangulate + filter + adjust rounds of a global adjustment
    ba_local_max_refinements: int = 1     #: ... of a local adjustment

    def extraction_dict(self) -> dict:
        return {"max_features": self.max_features, "first_octave": self.first_octave,
                "peak_threshold": self.peak_threshold}

    def matching_dict(self) -> dict:
        return {"max_ratio": self.max_ratio, "max_distance": self.max_distance,
                "min_num_inliers": self.min_num_inliers, "ransac_max_error": self.ransac_max_error}


def colmap_camera_params(cam: CameraModel) -> tuple[str, list[float]]:
    """COLMAP model name and parameter list for a vio camera."""
    fx, fy, cx, cy = (float(v) for v in cam.intrinsics)
    d = [float(v) for v in cam.distortion]
    if cam.distortion_name == "radtan":
        return "OPENCV", [fx, fy, cx, cy, *d]
    if cam.distortion_name == "equidistant":
        return "OPENCV_FISHEYE", [fx, fy, cx, cy, *d]
    if cam.distortion_name == "none":
        return "PINHOLE", [fx, fy, cx, cy]
    raise ConfigError(f"camera model {cam.model_name}/{cam.distortion_name} has no COLMAP equivalent")


def _key(d: dict) -> str:
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:16]


@dataclass
class ImageSet:
    """The images of a reference: ``root`` and per-frame names relative to it.

    ``names[cam_id][i]`` is frame i's image of camera ``cam_id``; ``prefixes[cam_id]`` the common folder
    prefix of that camera's names (what a COLMAP rig config matches on).
    """

    root: Path
    names: dict[int, list[str]]
    prefixes: dict[int, str]
    linked: bool = False

    @property
    def cam_ids(self) -> list[int]:
        return sorted(self.names)

    def all_names(self) -> list[str]:
        return [n for k in self.cam_ids for n in self.names[k]]


def image_set(paths: dict[int, list[str]], t_ns: Sequence[int], link_dir: Path) -> ImageSet:
    """Names for the images ``paths[cam_id][i]`` without copying them.

    When every camera's images sit in one folder each and share file names frame by frame (as in ASL
    folders), the names are taken relative to the common parent. Otherwise symbolic links
    ``link_dir/cam{k}/{t_ns}{ext}`` are made (never copies) so that COLMAP can group each frame's images.
    """
    cams = sorted(paths)
    real = {k: [os.path.realpath(p) for p in paths[k]] for k in cams}
    dirs = {k: {os.path.dirname(p) for p in real[k]} for k in cams}
    one_dir = all(len(dirs[k]) == 1 for k in cams) and len({next(iter(dirs[k])) for k in cams}) == len(cams)
    same_names = all(len({os.path.basename(real[k][i]) for k in cams}) == 1 for i in range(len(t_ns)))
    if one_dir and same_names:
        cam_dirs = [next(iter(dirs[k])) for k in cams]
        root = os.path.commonpath(cam_dirs)
        if root in cam_dirs:  # one camera (or nested folders): keep a non-empty prefix per camera
            root = os.path.dirname(root)
        names = {k: [os.path.relpath(p, root) for p in real[k]] for k in cams}
        prefixes = {k: os.path.relpath(next(iter(dirs[k])), root) + "/" for k in cams}
        return ImageSet(Path(root), names, prefixes)
    names = {}
    for k in cams:
        d = link_dir / f"cam{k}"
        d.mkdir(parents=True, exist_ok=True)
        names[k] = []
        for p, t in zip(real[k], t_ns):
            name = f"cam{k}/{int(t)}{os.path.splitext(p)[1]}"
            link = link_dir / name
            if link.is_symlink() and os.readlink(link) != p:
                link.unlink()
            if not link.exists():
                link.symlink_to(p)
            names[k].append(name)
    return ImageSet(link_dir, names, {k: f"cam{k}/" for k in cams}, linked=True)


@dataclass
class CacheState:
    """What :func:`prepare_database` found and did."""

    extraction: str = "fresh"          #: fresh | reused | partial
    extracted_images: int = 0
    reused_images: int = 0
    matching: str = "fresh"            #: fresh | reused (pairs kept from an earlier run)
    matched_pairs: int = 0
    reused_pairs: int = 0
    timings_s: dict[str, float] = field(default_factory=dict)


def _pycolmap():
    import pycolmap

    return pycolmap


@contextlib.contextmanager
def colmap_logging():
    """COLMAP's own (glog) messages follow this module's logger: INFO lines only at DEBUG level, warnings
    when INFO is enabled, errors otherwise. The previous level is restored afterwards."""
    pc = _pycolmap()
    old = pc.logging.minloglevel
    if log.isEnabledFor(logging.DEBUG):
        level = 0
    elif log.isEnabledFor(logging.INFO):
        level = 1
    else:
        level = 2
    pc.logging.minloglevel = level
    try:
        yield
    finally:
        pc.logging.minloglevel = old


def _camera(pc, cam: CameraModel):
    model, params = colmap_camera_params(cam)
    c = pc.Camera.create_from_model_name(0, model, params[0], int(cam.width), int(cam.height))
    c.params = np.asarray(params, dtype=float)
    return c


def prepare_database(out_dir: Path, images: ImageSet, cameras: dict[int, CameraModel], opts: ColmapOptions,
                     force: bool = False, *, progress: bool = True) -> tuple[Path, CacheState]:
    """Create or reuse ``out_dir/database.db`` holding features of every image in ``images``."""
    pc = _pycolmap()
    db_path = out_dir / "database.db"
    cache_path = out_dir / "cache.json"
    state = CacheState()
    ext_key = _key({"v": CACHE_VERSION, "root": str(images.root), "extraction": opts.extraction_dict(),
                    "cameras": {str(k): colmap_camera_params(cameras[k]) for k in images.cam_ids},
                    "pycolmap": pc.__version__})
    cache: dict = {}
    if not force and db_path.exists() and cache_path.exists():
        try:
            cache = json.loads(cache_path.read_text())
        except (OSError, json.JSONDecodeError):
            cache = {}
    if cache.get("extraction_key") != ext_key:
        if db_path.exists():
            log.info("feature cache %s does not match the options: rebuilding", db_path)
        for p in (db_path, cache_path):
            if p.exists():
                p.unlink()
        cache = {"extraction_key": ext_key, "camera_ids": {}, "images": []}
    have = set(cache.get("images", []))
    t0 = time.perf_counter()
    ext = pc.FeatureExtractionOptions()
    ext.num_threads = opts.num_threads
    ext.sift.max_num_features = opts.max_features
    ext.sift.first_octave = opts.first_octave
    ext.sift.peak_threshold = opts.peak_threshold
    for k in images.cam_ids:
        todo = [n for n in images.names[k] if n not in have]
        state.reused_images += len(images.names[k]) - len(todo)
        if not todo:
            continue
        model, params = colmap_camera_params(cameras[k])
        ro = pc.ImageReaderOptions()
        ro.camera_model = model
        ro.camera_params = ",".join(repr(p) for p in params)
        if str(k) in cache["camera_ids"]:
            ro.existing_camera_id = int(cache["camera_ids"][str(k)])
        log.info("extracting SIFT features of %d cam%d images (max %d features)", len(todo), k, opts.max_features)
        with Progress(len(todo), f"extracting cam{k}", unit="image", enabled=progress) as bar:
            for c0 in range(0, len(todo), EXTRACT_CHUNK):
                chunk = todo[c0:c0 + EXTRACT_CHUNK]
                pc.extract_features(db_path, images.root, image_names=chunk, camera_mode=pc.CameraMode.SINGLE,
                                    reader_options=ro, extraction_options=ext, device=pc.Device.cpu)
                if str(k) not in cache["camera_ids"]:
                    with pc.Database.open(db_path) as db:
                        img = db.read_image_with_name(chunk[0])
                        if img is None:
                            raise ConfigError(f"pycolmap did not import {images.root / chunk[0]}")
                        cache["camera_ids"][str(k)] = int(img.camera_id)
                    ro.existing_camera_id = int(cache["camera_ids"][str(k)])
                state.extracted_images += len(chunk)
                have.update(chunk)
                cache["images"] = sorted(have)
                cache_path.write_text(json.dumps(cache, indent=1))
                bar.update(len(chunk))
    state.timings_s["extraction"] = time.perf_counter() - t0
    if state.extracted_images == 0:
        state.extraction = "reused"
    elif state.reused_images:
        state.extraction = "partial"
    match_key = _key({"v": CACHE_VERSION, "matching": opts.matching_dict()})
    if cache.get("matching_key") not in (None, match_key):
        with pc.Database.open(db_path) as db:
            db.clear_matches()
            db.clear_two_view_geometries()
        log.info("matching options changed: cleared the stored matches")
    cache["matching_key"] = match_key
    cache_path.write_text(json.dumps(cache, indent=1))
    return db_path, state


def configure_rig(db_path: Path, images: ImageSet, cameras: dict[int, CameraModel],
                  T_IC: dict[int, NDArray[np.float64]], use_rig: bool) -> None:
    """Rigs and frames in the database: one stereo rig (first camera = reference sensor, the others at
    their calibrated ``sensor_from_rig``) or, with ``use_rig=False`` / one camera, a rig per camera."""
    from vio.reference.poses import stereo_from_extrinsics

    pc = _pycolmap()
    cams = images.cam_ids
    configs = []
    groups = [cams] if use_rig and len(cams) > 1 else [[k] for k in cams]
    for group in groups:
        rcs = []
        for k in group:
            rc = pc.RigConfigCamera()
            rc.image_prefix = images.prefixes[k]
            rc.ref_sensor = k == group[0]
            rc.camera = _camera(pc, cameras[k])
            if k != group[0]:
                T = stereo_from_extrinsics(T_IC[group[0]], T_IC[k])
                rc.cam_from_rig = pc.Rigid3d(pc.Rotation3d(T[:3, :3]), T[:3, 3])
            rcs.append(rc)
        cfg = pc.RigConfig()
        cfg.cameras = rcs
        configs.append(cfg)
    with pc.Database.open(db_path) as db:
        pc.apply_rig_config(configs, db)


def match_pairs(db_path: Path, out_dir: Path, pairs: list[tuple[str, str]], opts: ColmapOptions,
                state: CacheState, *, progress: bool = True) -> None:
    """Match (and geometrically verify) ``pairs`` of image names; pairs already in the database are kept."""
    pc = _pycolmap()
    t0 = time.perf_counter()
    with pc.Database.open(db_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        todo = [p for p in pairs if not db.exists_two_view_geometry(ids[p[0]], ids[p[1]])]
    state.reused_pairs = len(pairs) - len(todo)
    state.matched_pairs = len(todo)
    state.matching = "fresh" if not state.reused_pairs else ("reused" if not todo else "partial")
    if todo:
        pairs_path = out_dir / "pairs.txt"
        mo = pc.FeatureMatchingOptions()
        mo.num_threads = opts.num_threads
        mo.sift.max_ratio = opts.max_ratio
        mo.sift.max_distance = opts.max_distance
        po = pc.ImportedPairingOptions()
        po.match_list_path = str(pairs_path)
        vo = pc.TwoViewGeometryOptions()
        vo.min_num_inliers = opts.min_num_inliers
        vo.ransac.max_error = opts.ransac_max_error
        vo.ransac.random_seed = opts.seed
        log.info("matching %d image pairs (%d kept from an earlier run)", len(todo), state.reused_pairs)
        with Progress(len(todo), "matching", unit="pair", enabled=progress) as bar:
            for c0 in range(0, len(todo), MATCH_CHUNK):
                chunk = todo[c0:c0 + MATCH_CHUNK]
                pairs_path.write_text("".join(f"{a} {b}\n" for a, b in chunk))
                pc.match_image_pairs(db_path, matching_options=mo, pairing_options=po, verification_options=vo,
                                     device=pc.Device.cpu)
                bar.update(len(chunk))
    state.timings_s["matching"] = time.perf_counter() - t0


def run_mapping(db_path: Path, images: ImageSet, work_dir: Path, opts: ColmapOptions, stereo_rig: bool = False,
                *, progress: bool = True):
    """Incremental mapping over ``images`` then a final global bundle adjustment of every model.

    With a stereo rig the initial pair may be the two images of one frame, whose triangulation angle
    is small (0.11 m at 2 m: 3°): the initial angle threshold starts at ``INIT_TRI_ANGLE_RIG_DEG``
    instead of COLMAP's 16° (which COLMAP would otherwise relax step by step, at a cost of minutes).

    Returns ``{index: pycolmap.Reconstruction}``.
    """
    pc = _pycolmap()
    pc.set_random_seed(opts.seed)
    mo = pc.IncrementalPipelineOptions()
    mo.num_threads = opts.num_threads
    mo.random_seed = opts.seed
    mo.mapper.random_seed = opts.seed
    mo.triangulation.random_seed = opts.seed
    mo.image_names = images.all_names()
    mo.image_path = str(images.root)
    mo.extract_colors = opts.extract_colors
    refine = opts.refine_intrinsics
    mo.ba_refine_focal_length = refine
    mo.ba_refine_extra_params = refine
    mo.ba_refine_principal_point = False
    mo.ba_refine_sensor_from_rig = False
    mo.mapper.abs_pose_refine_focal_length = refine
    mo.mapper.abs_pose_refine_extra_params = refine
    mo.min_model_size = 3
    if stereo_rig:
        mo.mapper.init_min_tri_angle = INIT_TRI_ANGLE_RIG_DEG
    mo.ba_global_frames_ratio = opts.ba_global_frames_ratio
    mo.ba_global_points_ratio = opts.ba_global_frames_ratio
    mo.ba_global_max_refinements = opts.ba_global_max_refinements
    mo.ba_local_max_refinements = opts.ba_local_max_refinements
    work_dir.mkdir(parents=True, exist_ok=True)
    mgr = pc.ReconstructionManager()
    total = len({n.split("/")[-1] for n in mo.image_names})    # frames: the images of one frame share a name
    with pc.Database.open(db_path) as db, Progress(total, "mapping", unit="frame", enabled=progress) as bar:
        pipe = pc.IncrementalPipeline(mo, db, mgr)

        def registered() -> None:
            done = sum(mgr.get(i).num_reg_frames() for i in range(mgr.size()))
            bar.update(done - bar.n, status=f"{mgr.size()} model(s)")

        for cb in (pc.IncrementalPipelineCallback.INITIAL_IMAGE_PAIR_REG_CALLBACK,
                   pc.IncrementalPipelineCallback.NEXT_IMAGE_REG_CALLBACK):
            pipe.add_callback(cb, registered)
        pipe.run()
    recs = {i: mgr.get(i) for i in range(mgr.size())}
    for i, rec in recs.items():   # what COLMAP's mapper writes: one folder per model
        (work_dir / str(i)).mkdir(exist_ok=True)
        rec.write(work_dir / str(i))
    ba = pc.BundleAdjustmentOptions()
    ba.refine_focal_length = refine
    ba.refine_extra_params = refine
    ba.refine_principal_point = False
    ba.refine_sensor_from_rig = False
    ba.print_summary = False
    for rec in recs.values():
        if rec.num_reg_frames() >= 2:
            pc.bundle_adjustment(rec, ba)
    return dict(recs)


def consecutive_flow(db_path: Path, names: list[str]) -> tuple[float, int, dict[str, int]]:
    """Median pixel displacement of verified matches between consecutive images ``names``, the number
    of pairs it was computed from and the counts of two-view configurations (``PLANAR_OR_PANORAMIC`` ...)."""
    pc = _pycolmap()
    flows: list[float] = []
    configs: dict[str, int] = {}
    with pc.Database.open(db_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        for a, b in zip(names[:-1], names[1:]):
            ia, ib = ids.get(a), ids.get(b)
            if ia is None or ib is None or not db.exists_two_view_geometry(ia, ib):
                continue
            g = db.read_two_view_geometry(ia, ib)
            cfg = pc.TwoViewGeometryConfiguration(int(g.config)).name
            configs[cfg] = configs.get(cfg, 0) + 1
            m = np.asarray(g.inlier_matches)
            if m.size == 0:
                continue
            ka = db.read_keypoints(ia)[:, :2]
            kb = db.read_keypoints(ib)[:, :2]
            # read_two_view_geometry(ia, ib) returns the matches in the order asked for
            flows.append(float(np.median(np.linalg.norm(ka[m[:, 0]] - kb[m[:, 1]], axis=1))))
    return (float(np.median(flows)) if flows else float("nan")), len(flows), configs


def options_dict(opts: ColmapOptions) -> dict:
    return asdict(opts)
