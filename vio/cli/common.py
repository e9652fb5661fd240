"""What the command modules share: argument types that reject NaN/inf and out-of-range numbers (argparse
turns the ``ArgumentTypeError`` into ``usage: ... error: argument --x: ...`` and exit 2), output-path checks,
and the rules for the network servers vio starts (loopback unless an address is given).

Kept light (standard library only): every command imports it while ``vio --help`` builds the parser.
"""

from __future__ import annotations

import argparse
import ipaddress
import logging
import math
from collections.abc import Callable
from pathlib import Path

log = logging.getLogger("vio.cli")

#: The address every server vio starts binds unless told otherwise.
LOOPBACK = "127.0.0.1"


def _number(text: str, kind: type) -> float:
    try:
        v = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got '{text}'") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got '{text}'")
    return v


def number(low: float | None = None, high: float | None = None, *, low_open: bool = False,
           integer: bool = False) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in ``[low, high]`` (``(low, high]`` with ``low_open``)."""
    kind = int if integer else float

    def parse(text: str) -> float:
        v = _number(text, kind)
        if low is not None and (v <= low if low_open else v < low):
            raise argparse.ArgumentTypeError(f"expected a number {'>' if low_open else '>='} {low:g}, got '{text}'")
        if high is not None and v > high:
            raise argparse.ArgumentTypeError(f"expected a number <= {high:g}, got '{text}'")
        return v

    parse.__name__ = "integer" if integer else "number"  # argparse names the type in some messages
    return parse


finite = number()
positive = number(0.0, low_open=True)
non_negative = number(0.0)
probability = number(0.0, 1.0)
positive_int = number(1, integer=True)
non_negative_int = number(0, integer=True)
port = number(0, 65535, integer=True)


def check_output_dir(path: str | Path, option: str = "--out") -> Path:
    """``path`` may be written as a directory: it does not exist or is one (no traceback later when a file
    stands in the way). Whether an existing directory may be replaced is the writer's rule (``--force``)."""
    from vio.errors import InputError

    p = Path(path)
    if p.exists() and not p.is_dir():
        raise InputError(f"{option} must name a directory (new, or an earlier output with --force), but this "
                         "is a file", file=p)
    return _check_parents(p, option)


def check_output_file(path: str | Path, option: str) -> Path:
    """``path`` may be written as a file: not a directory, and no file where a parent directory must be."""
    from vio.errors import InputError

    p = Path(path)
    if p.is_dir():
        raise InputError(f"{option} must name a file, but this is a directory", file=p)
    return _check_parents(p, option)


def _check_parents(p: Path, option: str) -> Path:
    """``p`` itself when its nearest existing parent is a directory (one can be made under it)."""
    from vio.errors import InputError

    for parent in p.parents:
        if parent.exists():
            if not parent.is_dir():
                raise InputError(f"{option}: '{parent}' is a file, so no directory can be made under it", file=p)
            break
    return p


def bind_address(text: str) -> str:
    """An argparse ``type`` for ``--*-host``: an IP address (``0.0.0.0`` / ``::`` for every interface) or
    ``localhost``."""
    t = text.strip()
    if t == "localhost":
        return LOOPBACK
    try:
        return str(ipaddress.ip_address(t.strip("[]")))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an IP address to listen on (e.g. {LOOPBACK}, 0.0.0.0), "
                                         f"got '{text}'") from None


def is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return host == "localhost"


def warn_if_exposed(host: str, what: str) -> None:
    """The warning line for a server bound to a non-loopback address (printed by the CLI, logged here)."""
    if is_loopback(host):
        return
    scope = "every network this machine is on" if ipaddress.ip_address(host).is_unspecified else \
        f"the network of {host}"
    log.warning("%s listens on %s: anyone on %s can connect, without authentication", what, host, scope)


def add_serve_options(p: argparse.ArgumentParser, flag: str, host_aliases: tuple[str, ...] = ()) -> None:
    """``--rerun-host``, ``--rerun-grpc-port`` and ``--rerun-web-port`` for a command whose ``flag`` serves the
    recording (checked by :func:`check_serve_options`)."""
    p.add_argument("--rerun-host", *host_aliases, dest="rerun_host", type=bind_address, default=None, metavar="ADDR",
                   help=f"with {flag}: listen on ADDR instead of 127.0.0.1 (0.0.0.0: every interface); anyone on "
                        "that network can then watch the images and the trajectory")
    p.add_argument("--rerun-grpc-port", type=port, default=None, metavar="PORT",
                   help=f"with {flag}: gRPC data port (default 9876, or a free one if taken; 0: a free one)")
    p.add_argument("--rerun-web-port", type=port, default=None, metavar="PORT",
                   help=f"with {flag}: web viewer port (default 9090, or a free one if taken; 0: a free one)")


def check_serve_options(args: argparse.Namespace, serve: bool, flag: str) -> str:
    """The address to serve on; an error for serving options given without ``flag``."""
    from vio.errors import ConfigError

    given = [f"--rerun-{n}" for n in ("host", "grpc-port", "web-port") if getattr(args, f"rerun_{n.replace('-', '_')}")
             is not None]
    if given and not serve:
        raise ConfigError(f"{', '.join(given)} only apply with {flag}")
    host = args.rerun_host or LOOPBACK
    if serve:
        warn_if_exposed(host, f"{flag}: the rerun data server and web viewer (camera images, trajectory, map)")
    return host


def print_serving(logger, what: str, tail: str = "") -> None:
    """Where to watch a served recording (stderr: stdout may be a pipe for the results)."""
    import sys

    from vio.viz.rerun_log import rerun_command

    print(f"{what}: web viewer {logger.viewer_url} (native viewer: {rerun_command()} --connect {logger.grpc_url})"
          f"{tail}", file=sys.stderr, flush=True)


def serve_until_interrupted(logger, what: str) -> None:
    """Keep a served recording up after the run (``what``: what is done) until Ctrl-C."""
    import time

    logger.flush()
    print_serving(logger, f"{what}; still serving", " — Ctrl-C to stop")
    try:
        while True:
            time.sleep(1)
    except KeyboardInterrupt:
        pass
