"""vio: visual-inertial odometry in Python.

Library code logs through ``logging.getLogger(__name__)``; handlers are set up by the CLI only.
"""

from __future__ import annotations

import logging

from vio.errors import ConfigError, EstimationError, InputError, VioError

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["__version__", "VioError", "InputError", "ConfigError", "EstimationError", "run"]


def run(sequence, config=None, out_dir=None, **kwargs):
    """Run vio on a sequence: see :func:`vio.pipeline.run` (imported lazily, so ``import vio`` stays light)."""
    from vio.pipeline import run as _run

    return _run(sequence, config, out_dir, **kwargs)
