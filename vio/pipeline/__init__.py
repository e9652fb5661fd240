"""The end-to-end pipeline: sequence -> front end -> back end -> run directory.

Two forms with the same power:

* :func:`run` processes a whole sequence (a path or an opened :class:`vio.io.sequence.Sequence`) and writes a
  run directory incrementally (``vio.io.run_writer``; an interrupted run keeps what it did);
* :class:`Pipeline` is the streaming form: feed IMU samples, camera frames and aiding measurements one by one,
  get a :class:`FrameResult` (tracks, :class:`vio.types.Estimate`, events) per frame.

Aiding: when the sequence folder holds ``mav0/gnss0`` and/or ``mav0/uwb0`` (``vio.io.aiding``) and
``pipeline.use_aiding`` is on, the back end is a ``backend.aiding.AidedEstimator`` and the fixes and ranges are
fed in arrival order, each once the stream time passes its arrival time. The estimator aligns itself to the
aiding frame and reports it as a :class:`vio.types.FrameChange` event; :func:`run` then moves the poses already
written (``RunWriter.apply_frame_change``) and kept, so the whole trajectory is in the aiding frame
(docs/aiding.md, "From the command line").
"""

from __future__ import annotations

from .runner import RunResult, imu_lead_ns, input_fingerprint, package_versions, run, select_calibration
from .stream import FrameResult, Pipeline

__all__ = ["FrameResult", "Pipeline", "RunResult", "imu_lead_ns", "input_fingerprint", "package_versions", "run",
           "select_calibration"]
