"""``vio config show PRESET|FILE`` and ``vio config list``."""

from __future__ import annotations

import argparse

COMMAND = "config"
HELP = "show configuration presets and files (all fields, with defaults)"


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True)
    s = sub.add_parser("show", help="print a preset or file with every field filled in")
    s.add_argument("name", nargs="?", default=None, help="preset name or YAML file (default: the defaults)")
    sub.add_parser("list", help="list the presets")
    c = sub.add_parser("check", help="validate a YAML file (unknown keys and bad values are errors)")
    c.add_argument("file")


def run(args: argparse.Namespace) -> int:
    from vio.config import PRESETS, load_config

    if args.action == "list":
        for p in PRESETS:
            print(p)
        return 0
    name = args.name if args.action == "show" else args.file
    cfg = load_config(name)
    if args.action == "check":
        print(f"{name}: ok")
    else:
        print(cfg.to_yaml(), end="")
    return 0
