"""``vio reference``: a reference trajectory and point cloud from a sequence's images (pycolmap SfM)."""

from __future__ import annotations

import argparse

COMMAND = "reference"
HELP = "build a reference trajectory + sparse cloud from the images with pycolmap (metric with a stereo rig)"
DESCRIPTION = """Structure from motion on SEQ's images: keyframes by image motion (KLT), SIFT features,
sequential + retrieval (bag of words) matching, incremental mapping and bundle adjustment of the
keyframes with the stereo pair as a rig of calibrated baseline (metric scale), then every other frame
localised against the keyframes' points (KLT tracks + rig PnP). REF_DIR gets trajectory.txt (TUM, body
poses), points.ply, report.json, sparse/ and database.db (a cache: a second run with other options
does not extract features again). Examples:
  vio reference V1_01_easy --out ref/ --every 4
  vio reference sim/ --out ref/ --cameras cam0 --max-frames 200"""


def _cameras(text: str) -> list[int]:
    out = []
    for tok in text.split(","):
        tok = tok.strip().lower()
        if tok.startswith("cam"):
            tok = tok[3:]
        try:
            out.append(int(tok))
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected cam0, cam1 or cam0,cam1, got '{text}'") from None
    if not out or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"expected distinct cameras such as cam0,cam1, got '{text}'")
    return sorted(out)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.formatter_class = argparse.RawDescriptionHelpFormatter
    p.add_argument("sequence", metavar="SEQ", help="ASL folder or bag")
    p.add_argument("--out", required=True, metavar="REF_DIR", help="output directory")
    p.add_argument("--every", type=int, default=1, metavar="K", help="use every K-th frame (default 1)")
    p.add_argument("--cameras", type=_cameras, default=None, metavar="CAMS",
                   help="cam0 or cam0,cam1 (default: every camera of the sequence)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="at most N frames (after --every)")
    p.add_argument("--force", action="store_true", help="ignore the feature/match cache in REF_DIR")
    p.add_argument("--max-features", type=int, default=1000, metavar="N", help="SIFT features per image (1000)")
    p.add_argument("--keyframe-flow", type=float, default=30.0, metavar="PX",
                   help="new keyframe after this median image motion (default 30; 0: every frame is a keyframe)")
    p.add_argument("--keyframe-gap", type=int, default=10, metavar="N",
                   help="at most N frames between keyframes (default 10)")
    p.add_argument("--overlap", type=int, default=5, metavar="N",
                   help="match each keyframe with the next N keyframes (default 5)")
    p.add_argument("--retrieval", type=int, default=3, metavar="N",
                   help="loop-closing pairs: each keyframe with its N most similar keyframes (0: none; default 3)")
    p.add_argument("--loop-keyframes", type=int, default=0, metavar="N",
                   help="also all pairs among N evenly spaced keyframes (default 0: none)")
    p.add_argument("--no-rig", action="store_true",
                   help="cameras registered independently, metric scale from the stereo baseline (Sim(3))")
    p.add_argument("--no-gravity", action="store_true", help="keep COLMAP's world frame (no z-up from the IMU)")
    p.add_argument("--threads", type=int, default=2, metavar="N", help="threads for pycolmap (default 2)")
    p.add_argument("--min-registered", type=float, default=0.5, metavar="RATIO",
                   help="fail when fewer frames register (default 0.5)")
    p.add_argument("--voxel", type=float, default=None, metavar="M",
                   help="voxel size of points.ply (default 0.5%% of the extent; 0: no down-sampling)")


def run(args: argparse.Namespace) -> int:
    from vio.reference import ColmapOptions, KeyframeOptions, PairOptions, ReferenceOptions, build_reference

    opts = ReferenceOptions(
        every=args.every, cameras=args.cameras, max_frames=args.max_frames, use_rig=not args.no_rig,
        keyframes=KeyframeOptions(flow_px=args.keyframe_flow, max_gap=args.keyframe_gap),
        pairs=PairOptions(overlap=args.overlap, retrieval=args.retrieval, loop_keyframes=args.loop_keyframes),
        colmap=ColmapOptions(max_features=args.max_features, num_threads=args.threads),
        min_registered_ratio=args.min_registered, voxel_size=args.voxel, gravity_align=not args.no_gravity,
        force=args.force)
    res = build_reference(args.sequence, args.out, opts)
    r = res.report
    t = r["time_s"]
    kf = r["keyframes"]
    print(f"registered {r['frames_registered']}/{r['frames_given']} frames "
          f"({r['images_registered']}/{r['images_given']} images): {kf['registered']}/{kf['count']} keyframes "
          f"mapped ({r['models_found']} model(s)), {r['localized']['frames']} frames localised")
    print(f"reprojection error {r['mean_reprojection_error_px']:.3f} px, mean track length "
          f"{r['mean_track_length']:.2f}, {r['points']} points ({r['cloud']['points_final']} in points.ply)")
    print(f"metric scale: {'yes' if r['metric_scale'] else 'no'} ({r['scale_source']}); "
          f"gravity aligned: {'yes' if r['gravity']['aligned'] else 'no'}")
    if r["motion"]["degenerate"]:
        print(f"warning: degenerate motion (translation {r['motion']['translation_extent']:.4f} "
              f"{r['motion']['units']} vs depth {r['motion']['median_depth']:.3f})")
    print(f"time {t['total']:.1f} s ({t['per_image']:.2f} s/image, CPU {t['cpu_per_image']:.2f} s/image; "
          f"keyframes {t.get('keyframes', 0):.1f}, extraction {t.get('extraction', 0):.1f}, "
          f"matching {t.get('matching', 0):.1f}, mapping {t.get('mapping', 0):.1f}, "
          f"localisation {t.get('localization', 0):.1f}); "
          f"cache: extraction {r['cache']['extraction']}, matching {r['cache']['matching']}")
    print(f"wrote {res.out_dir}/trajectory.txt, points.ply, report.json, sparse/")
    return 0
