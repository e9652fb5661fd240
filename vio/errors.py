"""The project's exceptions: one base class and a few subclasses.

Library code raises these; only the CLI turns them into messages and exit codes.
"""

from __future__ import annotations


class VioError(Exception):
    """Base class of every error vio raises on purpose."""


class InputError(VioError):
    """Bad input: a file, line or field that does not hold what was expected.

    The message names the place (``file``, ``line``, ``field``) and the expectation.
    """

    def __init__(self, message: str, *, file: object | None = None, line: int | None = None,
                 field: str | None = None) -> None:
        where = []
        if file is not None:
            where.append(str(file))
        if line is not None:
            where.append(f"line {line}")
        if field is not None:
            where.append(f"field '{field}'")
        self.file = None if file is None else str(file)
        self.line = line
        self.field = field
        self.reason = message
        super().__init__(f"{': '.join([', '.join(where)] if where else [])}{': ' if where else ''}{message}")


class ConfigError(VioError):
    """A configuration that cannot be used (unknown key, wrong type, bad value)."""


class EstimationError(VioError):
    """An estimator failed: could not initialise, diverged, lost tracking."""

    def __init__(self, message: str, *, t_ns: int | None = None) -> None:
        self.t_ns = t_ns
        when = f"at t={t_ns * 1e-9:.3f} s: " if t_ns is not None else ""
        super().__init__(f"{when}{message}")


class OutOfRangeError(VioError):
    """A query time lies outside the samples (of a trajectory, a spline) and extrapolation was not asked for."""


class AlignmentError(VioError):
    """The points do not determine the asked-for alignment (too few or degenerate)."""


class AssociationError(VioError):
    """No (or too few) poses could be associated."""


class OutputError(VioError):
    """An output could not be written (no space left, permission, read-only file system): names the path and
    the system's reason; what was written before stays valid."""

    def __init__(self, message: str, *, path: object | None = None) -> None:
        self.path = None if path is None else str(path)
        self.reason = message
        super().__init__(f"{path}: {message}" if path is not None else message)
