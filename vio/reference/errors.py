"""Failures of a reference reconstruction, each carrying the numbers that explain it."""

from __future__ import annotations

from vio.errors import VioError


class ReferenceError(VioError):
    """Base class: a structure-from-motion reference could not be built as asked.

    ``report`` is the partial report (what was built) when there is one; it is also written to
    ``REF_DIR/report.json`` before the error is raised.
    """

    def __init__(self, message: str, *, report: dict | None = None) -> None:
        super().__init__(message)
        self.report = report


class TooFewRegisteredError(ReferenceError):
    """The chosen model holds too small a share of the frames."""

    def __init__(self, registered: int, given: int, min_ratio: float, *, report: dict | None = None,
                 hint: str = "") -> None:
        self.registered = registered
        self.given = given
        self.min_ratio = min_ratio
        pct = 100.0 * registered / given if given else 0.0
        msg = (f"too few frames registered: {registered} of {given} ({pct:.1f} %), "
               f"at least {100.0 * min_ratio:.0f} % needed")
        super().__init__(msg + (f"; {hint}" if hint else ""), report=report)


class DisconnectedModelsError(ReferenceError):
    """The images fell apart into several models, none of which covers enough of the frames."""

    def __init__(self, model_sizes: list[int], given: int, min_ratio: float, *,
                 report: dict | None = None) -> None:
        self.model_sizes = list(model_sizes)
        self.given = given
        self.min_ratio = min_ratio
        sizes = ", ".join(str(s) for s in model_sizes)
        super().__init__(
            f"the reconstruction split into {len(model_sizes)} disconnected models with {sizes} frames "
            f"(of {given}); the largest holds {100.0 * max(model_sizes) / given:.1f} %, at least "
            f"{100.0 * min_ratio:.0f} % needed (try more sequential overlap, a smaller --every, or more "
            f"features)", report=report)


class DegenerateMotionError(ReferenceError):
    """No model could be built because the camera (almost) does not translate."""

    def __init__(self, median_flow_px: float, num_pairs: int, reason: str, *,
                 report: dict | None = None) -> None:
        self.median_flow_px = median_flow_px
        self.num_pairs = num_pairs
        super().__init__(
            f"degenerate motion: {reason} (median feature displacement {median_flow_px:.2f} px between "
            f"consecutive frames over {num_pairs} pairs); a monocular reconstruction needs translation, "
            f"use both cameras of a stereo rig or a sequence that moves", report=report)
