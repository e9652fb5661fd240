"""vio: visual-inertial odometry in Python.

Library code logs through ``logging.getLogger(__name__)``; handlers are set up by the CLI only.
"""

from __future__ import annotations

import logging

from vio.errors import ConfigError, EstimationError, InputError, VioError

__version__ = "0.1.0"

logging.getLogger(__name__).addHandler(logging.NullHandler())

__all__ = ["__version__", "VioError", "InputError", "ConfigError", "EstimationError"]
