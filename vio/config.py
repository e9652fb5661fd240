"""Typed configuration: YAML mapped onto frozen dataclasses, unknown keys rejected.

A configuration has four sections whose YAML keys equal the dataclass field names::

    pipeline:  {...}   # PipelineOptions (this module)
    frontend:  {...}   # frontend.config.TrackerConfig
    backend:   {...}   # backend.config.EstimatorConfig, with a nested section per component (msckf, init, zupt, ...)
    aiding:    {...}   # backend.config.AidingConfig (used when the sequence has mav0/gnss0 or mav0/uwb0)

Loading a configuration imports neither OpenCV nor the filters: only the options modules.

Presets (``euroc-mono``, ``euroc-stereo``, ``tumvi-stereo``, ``sim``) are YAML files in ``data/presets``
(the package ``vio.data``); a user file may start from one with ``preset: NAME`` and override fields.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import yaml

from vio.errors import ConfigError
from vio.options import as_plain_dict, merge_changes, options_from_dict


@dataclass(frozen=True)
class PipelineOptions:
    """Options of the pipeline itself (not of the front end or back end)."""

    #: Cameras to use: "mono" (cam0), "stereo" (cam0+cam1) or "auto" (stereo when the sequence has two).
    cameras: Literal["auto", "mono", "stereo"] = "auto"
    #: Skip this many seconds at the start of the sequence / stop after this many (0: all).
    start_s: float = 0.0
    duration_s: float = 0.0
    #: Write IMU-rate poses (trajectory_imu_rate.txt) propagated from the latest estimate.
    imu_rate_output: bool = True
    #: What to do when the filter diverges or tracking is lost for too long: stop, or reset and go on.
    on_failure: Literal["stop", "reset"] = "reset"
    #: Tracking counts as lost after this many seconds with fewer than ``min_tracks`` features.
    max_lost_s: float = 3.0
    min_tracks: int = 10
    #: Give up when the filter has not initialised after this many seconds (0: never give up).
    max_init_s: float = 30.0
    #: Write the tracks (tracks.csv) and per-feature filter status (feature_status.csv) of the run.
    save_tracks: bool = True
    #: rerun: send images every k frames (1: all).
    rerun_image_every: int = 2
    #: Show a progress bar on stderr.
    progress: bool = True
    #: Use the sequence's aiding data (mav0/gnss0 position fixes, mav0/uwb0 ranges) when it has any.
    use_aiding: bool = True
    #: A frame more than this many seconds after the last IMU sample is an IMU gap: an ``imu_gap`` event, and the
    #: filter is reset (it never propagates across the gap).
    max_imu_gap_s: float = 0.5
    #: Frames read and decoded ahead in a thread when the front end runs (0: decoded in the loop).
    prefetch: int = 4

    def validate(self) -> None:
        if not self.max_imu_gap_s > 0:
            raise ConfigError("pipeline.max_imu_gap_s must be positive")
        if self.prefetch < 0:
            raise ConfigError("pipeline.prefetch must not be negative")


def _load_sections() -> dict[str, type]:
    from backend.config import AidingConfig, EstimatorConfig
    from frontend.config import TrackerConfig

    return {"pipeline": PipelineOptions, "frontend": TrackerConfig, "backend": EstimatorConfig,
            "aiding": AidingConfig}


SECTIONS = ("pipeline", "frontend", "backend", "aiding")


@dataclass(frozen=True)
class VioConfig:
    pipeline: PipelineOptions = field(default_factory=PipelineOptions)
    frontend: Any = None
    backend: Any = None
    aiding: Any = None
    #: The preset this configuration started from (informational).
    preset: str = ""

    def __post_init__(self) -> None:
        secs = _load_sections()
        if self.frontend is None:
            object.__setattr__(self, "frontend", secs["frontend"]())
        if self.backend is None:
            object.__setattr__(self, "backend", secs["backend"]())
        if self.aiding is None:
            object.__setattr__(self, "aiding", secs["aiding"]())

    def to_dict(self) -> dict[str, Any]:
        return {"preset": self.preset, "pipeline": as_plain_dict(self.pipeline),
                "frontend": as_plain_dict(self.frontend), "backend": as_plain_dict(self.backend),
                "aiding": as_plain_dict(self.aiding)}

    def to_yaml(self) -> str:
        return yaml.safe_dump(self.to_dict(), sort_keys=False)

    def replace(self, **sections: dict[str, Any]) -> VioConfig:
        """A copy with fields of sections overridden, e.g. ``cfg.replace(pipeline={"cameras": "mono"})``."""
        d = self.to_dict()
        for name, over in sections.items():
            if name not in SECTIONS:
                raise ConfigError(f"unknown configuration section '{name}'")
            d[name] = merge_changes(d[name], over)
        return from_dict(d)


def from_dict(data: dict[str, Any], source: str = "config") -> VioConfig:
    if not isinstance(data, dict):
        raise ConfigError(f"{source}: expected a mapping at the top level, got {type(data).__name__}")
    data = dict(data)
    base: dict[str, Any] = {}
    preset = data.pop("preset", "") or ""
    if preset:
        base = _preset_dict(preset)
    unknown = sorted(set(data) - set(SECTIONS))
    if unknown:
        raise ConfigError(f"{source}: unknown section(s) {', '.join(unknown)}; "
                          f"known sections: {', '.join(SECTIONS)}, preset")
    secs = _load_sections()
    built = {}
    for name, cls in secs.items():
        section = data.get(name)
        if section is not None and not isinstance(section, dict):
            raise ConfigError(f"{source}: section '{name}' must be a mapping of keys to values, "
                              f"got {type(section).__name__} {section!r}")
        merged = merge_changes(base.get(name) or {}, section or {})
        built[name] = options_from_dict(cls, merged, f"{source}: {name}")
        if hasattr(built[name], "validate"):
            try:
                built[name].validate()
            except ConfigError as e:
                raise ConfigError(f"{source}: {e}") from None
    return VioConfig(pipeline=built["pipeline"], frontend=built["frontend"], backend=built["backend"],
                     aiding=built["aiding"], preset=preset)


PRESETS = ("euroc-mono", "euroc-stereo", "tumvi-stereo", "sim")


def _preset_text(name: str) -> str:
    if name not in PRESETS:
        raise ConfigError(f"unknown preset '{name}' (presets: {', '.join(PRESETS)})")
    return (resources.files("vio.data") / "presets" / f"{name}.yaml").read_text()


def _preset_dict(name: str) -> dict[str, Any]:
    d = yaml.safe_load(_preset_text(name)) or {}
    d.pop("preset", None)
    return d


def load_config(spec: str | Path | None = None) -> VioConfig:
    """A preset name, a YAML file path, or None (the defaults)."""
    if spec is None or spec == "":
        return from_dict({})
    s = str(spec)
    if s in PRESETS:
        return from_dict({"preset": s}, source=f"preset {s}")
    path = Path(s)
    if not path.is_file():
        raise ConfigError(f"'{s}' is neither a preset ({', '.join(PRESETS)}) nor a YAML file")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}, line {mark.line + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: malformed YAML ({getattr(e, 'problem', e)})") from None
    return from_dict(data, source=str(path))


__all__ = ["PipelineOptions", "VioConfig", "load_config", "from_dict", "PRESETS"]
