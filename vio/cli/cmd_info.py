"""``vio info SEQ``: what a sequence holds (sensors, rates, durations, gaps, calibration)."""

from __future__ import annotations

import argparse
from typing import Any

COMMAND = "info"
HELP = "show what a sequence (ASL folder or ROS 1/2 bag) holds: sensors, rates, durations, gaps, calibration"
DESCRIPTION = HELP + (". The header and end of every image file are checked (truncated files, sizes that differ "
                      "from the calibration); with --check every image is also decoded. Frames that would be "
                      "skipped are counted (the skip policy of docs/io.md).")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("sequence", metavar="SEQ",
                        help="ASL folder (with mav0/), .bag, .db3, .mcap or ROS 2 bag folder")
    parser.add_argument("--cameras", type=int, nargs="+", default=None, metavar="K",
                        help="camera ids to use (default: all found)")
    parser.add_argument("--calib", default=None, help="calibration: Kalibr camchain.yaml or an ASL folder")
    parser.add_argument("--imu-calib", default=None, help="Kalibr imu.yaml to go with --calib")
    parser.add_argument("--image-topic", action="append", default=None, metavar="K=TOPIC",
                        help="bag image topic of camera K (repeatable)")
    parser.add_argument("--imu-topic", default=None, help="bag IMU topic")
    parser.add_argument("--missing-images", choices=("error", "skip"), default="error",
                        help="listed images that do not exist: error (default) or skip the frame")
    parser.add_argument("--check", action="store_true", help="decode every image and report corrupt frames")
    parser.add_argument("--json", action="store_true", help="print the info as JSON")


def _fmt_gaps(gaps: list[tuple[int, float]]) -> str:
    if not gaps:
        return "none"
    worst = max(gaps, key=lambda g: g[1])
    return f"{len(gaps)}, longest {worst[1]:.3f} s after t={worst[0]} ns"


def format_info(info: dict[str, Any]) -> str:
    cams = info["cameras"]
    names = "+".join(cams)
    kind = "stereo" if info["stereo"] else "mono"
    rate = info["frame_rate_hz"]
    lines = [f"sequence: {info['path']} ({info['format']})",
             f"frames: {info['frames']} {kind} ({names})"
             + (f" at {rate:.4g} Hz" if rate else "") + f" over {info['frames_duration_s']:.2f} s"
             + (f" [{info['frames_t0_ns']} .. {info['frames_t1_ns']} ns]" if info["frames"] else "")]
    for name, c in cams.items():
        extra = f", topic {c['topic']}" if "topic" in c else ""
        lines.append(f"  {name}: {c.get('listed', '?')} images, {c['unmatched']} without partner{extra}")
    if info["frame_gaps"]:
        lines.append(f"  frame gaps > 5x period: {_fmt_gaps(info['frame_gaps'])}")
    imu = info["imu"]
    r = imu["rate_hz"]
    lines.append(f"IMU: {imu['samples']} samples" + (f" at {r:.4g} Hz" if r else "")
                 + f" over {imu['duration_s']:.1f} s" + (f", topic {imu['topic']}" if "topic" in imu else "")
                 + f"; gaps > 5x period: {_fmt_gaps(imu['gaps'])}")
    gt = info["groundtruth"]
    if gt:
        lines.append(f"ground truth: {gt['poses']} poses at {gt['rate_hz']:.4g} Hz over {gt['duration_s']:.1f} s, "
                     f"path {gt['path_length_m']:.2f} m" + (", with velocity and biases" if gt["velocities"] else ""))
    else:
        lines.append("ground truth: none")
    lines.append("calibration:")
    lines.extend("  " + ln for ln in str(info["calibration"]).splitlines())
    sk = info["skipped"]
    if sk["count"]:
        first = sk["frames"][0]
        lines.append(f"skipped frames: {sk['count']} (first t={first['t_ns']} ns cam{first['cam_id']} "
                     f"{first['path']}: {first['reason']})")
    else:
        lines.append("skipped frames: none" + ("" if info.get("checked") else
                                               " (file headers checked; --check decodes every image)"))
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    from vio.errors import InputError
    from vio.io.sequence import open_sequence

    opts: dict[str, Any] = {"missing_images": args.missing_images}
    if args.calib:
        opts["calib"] = args.calib
    if args.imu_calib:
        opts["imu_calib"] = args.imu_calib
    is_bag = not _is_asl(args.sequence)
    if is_bag:
        opts["require_calib"] = False
        if args.imu_topic:
            opts["imu_topic"] = args.imu_topic
        if args.image_topic:
            topics = {}
            for item in args.image_topic:
                k, sep, topic = item.partition("=")
                if not sep or not k.strip().isdigit():
                    raise InputError(f"expected K=TOPIC, found '{item}'", field="--image-topic")
                topics[int(k)] = topic
            opts["image_topics"] = topics
    seq = open_sequence(args.sequence, args.cameras, **opts)
    if args.check:
        from vio.progress import Progress

        with Progress(seq.num_frames, "decoding", "frame") as bar:
            for _ in seq.frames(decode=True):
                bar.update(1)
    elif hasattr(seq, "scan_images"):
        seq.scan_images()
    info = seq.info()
    info["checked"] = bool(args.check)
    if args.json:
        from vio.io.jsonio import json_default

        print(json.dumps(info, indent=2, default=json_default))
    else:
        print(format_info(info))
    return 0


def _is_asl(path: str) -> bool:
    from pathlib import Path

    p = Path(path)
    return p.is_dir() and ((p / "mav0").is_dir() or p.name == "mav0" or (p / "imu0").is_dir())
