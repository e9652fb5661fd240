"""The ``vio`` command line. One thin module per command (``vio/cli/cmd_<name>.py``).

Each command module defines ``COMMAND`` (its name), ``HELP`` (one line), ``add_arguments(parser)``
and ``run(args) -> int``, and imports heavy modules inside ``run`` only, so ``vio --help`` is fast.
Commands are discovered from the package, so adding one never touches this file.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import pkgutil
import sys

# Small matrices everywhere: one BLAS thread is fastest (set before numpy is first imported).
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from vio import __version__
from vio.errors import VioError

log = logging.getLogger("vio")


def _command_modules():
    import vio.cli as pkg

    mods = []
    for info in pkgutil.iter_modules(pkg.__path__):
        if info.name.startswith("cmd_"):
            mods.append(importlib.import_module(f"vio.cli.{info.name}"))
    return sorted(mods, key=lambda m: m.COMMAND)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vio", description="Visual-inertial odometry: simulate, run, evaluate, build references, play back.")
    parser.add_argument("--version", action="version", version=f"vio {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for mod in _command_modules():
        p = sub.add_parser(mod.COMMAND, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(levelname)s %(name)s: %(message)s")
    if not getattr(args, "command", None):
        parser.print_help()
        return 0
    try:
        return int(args._run(args) or 0)
    except VioError as e:
        print(f"vio {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vio {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # e.g. `vio info SEQ | head`: the reader left, nothing to report
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # the file system said no (no space, permission, read-only, not a directory)
        print(f"vio {args.command}: error: {os_error_text(e, getattr(args, 'out', None))}", file=sys.stderr)
        return 2


def os_error_text(e: OSError, out: object = None) -> str:
    """``PATH: No space left on device``: the path and the system's reason, without a traceback. A write
    error carries no path: then the command's output (``out``) is named."""
    where = ": ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    reason = e.strerror or str(e)
    if where:
        return f"{where}: {reason}"
    return f"{out}: {reason} (writing the output)" if out else reason


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
