"""Text files read with errors that name them: :func:`read_text` raises :class:`vio.errors.InputError` (file
missing, a directory, not UTF-8, unreadable) instead of the OS's exceptions."""

from __future__ import annotations

from pathlib import Path

from vio.errors import InputError


def read_text(path: str | Path, what: str = "file") -> str:
    """The UTF-8 text of ``path``; ``what`` names it in the not-found message (``"IMU file not found"``)."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{what} not found", file=path) from None
    except IsADirectoryError:
        raise InputError("expected a file, found a directory", file=path) from None
    except UnicodeDecodeError as e:
        raise InputError(f"not a UTF-8 text file ({e.reason} at byte {e.start})", file=path) from None
    except OSError as e:
        raise InputError(f"cannot read file: {e.strerror}", file=path) from None


def load_numbers(text: str, **kwargs):
    """``np.loadtxt`` of ``text`` (a string, ``kwargs`` as for ``np.loadtxt``), a ``ValueError`` for text with
    characters beyond ASCII: numpy's number parser (2.x) can crash the process on them instead of raising."""
    import io

    import numpy as np

    if not text.isascii():
        bad = next(i for i, ch in enumerate(text) if not ch.isascii())
        line = text.count("\n", 0, bad) + 1
        raise ValueError(f"a character that is not ASCII on line {line} ({text[bad]!r})")
    return np.loadtxt(io.StringIO(text), **kwargs)
