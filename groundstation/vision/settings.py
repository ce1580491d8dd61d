"""The ``[ranging]`` config table: marker bodies, camera intrinsics and pipeline options (docs/ranging.md).

Pure parsing of an already-read TOML table (no file is opened here: :func:`load_intrinsics` reads the
intrinsics file the table names). Every error is a :class:`~groundstation.vision.markers.MarkerConfigError`
naming the key (``ranging.max_view_angle_deg: ...``). Keys (all optional but ``bodies``)::

    [ranging]
    dictionary = "DICT_4X4_50"
    intrinsics = "nominal"            # or the path of a `groundstation calibrate` file
    video_fps = 15                    # the Tello's setfps choices: 5, 15, 30
    video_latency_s = 0.087           # capture -> frame decoded [s], subtracted from stamps (default 1/fps + 0.02)
    camera_pitch_rad = 0.0            # the camera's pitch below the vehicle's horizontal
    max_view_angle_deg = 75.0
    max_reprojection_px = 1.5
    edge_margin_px = 4.0
    blur_flag_px = 1.2
    blur_reject_px = 2.0
    gate_max_rate_mps = 3.0           # the fastest the range can change (target + camera speeds)
    [[ranging.bodies]]                # see groundstation.vision.markers
    ...
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from groundstation.vision.camera_model import CameraIntrinsics, tello_nominal
from groundstation.vision.markers import MarkerConfigError, MarkerLayout, layout_from_dict
from groundstation.vision.ranging import RangeGate, RangingOptions

VIDEO_FPS_CHOICES = (5, 15, 30)
DECODE_LATENCY_S = 0.02
"""Capture to decoded frame beyond one frame interval, in the emulator path (bench_vision, p50: 214 ms at 5 fps,
84 ms at 15, 62 ms at 30: the decoder hands a frame over when the next one's start arrives, so the lag is one
frame interval plus encoding, transport and decoding). A real Tello adds its own encoder and Wi-Fi: measure
yours (docs/ranging.md)."""


def default_video_latency_s(video_fps: int) -> float:
    """The capture-to-decode lag assumed when ``video_latency_s`` is not given [s]: ``1 / fps + 0.02``."""
    return 1.0 / video_fps + DECODE_LATENCY_S

_OPTION_KEYS = {
    "max_view_angle_deg": (1.0, 90.0), "max_reprojection_px": (0.05, 20.0), "edge_margin_px": (0.0, 100.0),
    "blur_flag_px": (0.1, 20.0), "blur_reject_px": (0.1, 50.0), "camera_pitch_rad": (-math.pi / 2, math.pi / 2),
    "gate_max_rate_mps": (0.01, 100.0), "video_latency_s": (0.0, 5.0),
}
_KEYS = frozenset({"intrinsics", "video_fps", *_OPTION_KEYS})


@dataclass(frozen=True)
class RangingSettings:
    """A validated ``[ranging]`` table. ``intrinsics``: ``"nominal"`` or a file path (relative to the config's
    folder when ``base_dir`` was given)."""

    layout: MarkerLayout
    intrinsics: str = "nominal"
    video_fps: int = 15
    video_latency_s: float = 1.0 / 15 + DECODE_LATENCY_S
    options: RangingOptions = field(default_factory=RangingOptions)
    gate_max_rate_mps: float = 3.0

    def gate(self) -> RangeGate:
        return RangeGate(max_rate_mps=self.gate_max_rate_mps)


def _number(d: dict[str, Any], key: str, where: str) -> float | None:
    if key not in d:
        return None
    v = d[key]
    lo, hi = _OPTION_KEYS[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not (lo <= v <= hi):
        raise MarkerConfigError(f"{where}.{key}: must be a number in [{lo:g}, {hi:g}], got {v!r}")
    return float(v)


def ranging_from_dict(d: Any, where: str = "ranging", base_dir: str | Path | None = None) -> RangingSettings:
    """Validate a ``[ranging]`` table (a dict from TOML); MarkerConfigError naming the key."""
    if not isinstance(d, dict):
        raise MarkerConfigError(f"{where}: must be a table, got {d!r}")
    layout = layout_from_dict(d, where, extra_keys=_KEYS)
    intr = d.get("intrinsics", "nominal")
    if not isinstance(intr, str) or not intr:
        raise MarkerConfigError(f"{where}.intrinsics: must be \"nominal\" or the path of an intrinsics file, "
                                f"got {intr!r}")
    if intr != "nominal" and base_dir is not None and not Path(intr).is_absolute():
        intr = str(Path(base_dir) / intr)
    fps = d.get("video_fps", 15)
    if isinstance(fps, bool) or fps not in VIDEO_FPS_CHOICES:
        raise MarkerConfigError(f"{where}.video_fps: must be one of the Tello's 5, 15, 30, got {fps!r}")
    vals = {k: _number(d, k, where) for k in _OPTION_KEYS}
    base = RangingOptions()
    flag = vals["blur_flag_px"] if vals["blur_flag_px"] is not None else base.blur_flag_px
    reject = vals["blur_reject_px"] if vals["blur_reject_px"] is not None else base.blur_reject_px
    if reject < flag:
        raise MarkerConfigError(f"{where}.blur_reject_px: must be >= blur_flag_px ({flag}), got {reject}")
    options = RangingOptions(
        edge_margin_px=vals["edge_margin_px"] if vals["edge_margin_px"] is not None else base.edge_margin_px,
        blur_flag_px=flag, blur_reject_px=reject,
        max_reprojection_px=(vals["max_reprojection_px"] if vals["max_reprojection_px"] is not None
                             else base.max_reprojection_px),
        max_view_angle_rad=(math.radians(vals["max_view_angle_deg"]) if vals["max_view_angle_deg"] is not None
                            else base.max_view_angle_rad),
        camera_pitch_rad=vals["camera_pitch_rad"] if vals["camera_pitch_rad"] is not None else 0.0)
    return RangingSettings(layout, intr, int(fps),
                           vals["video_latency_s"] if vals["video_latency_s"] is not None
                           else default_video_latency_s(int(fps)), options,
                           vals["gate_max_rate_mps"] if vals["gate_max_rate_mps"] is not None else 3.0)


def load_intrinsics(settings: RangingSettings) -> CameraIntrinsics:
    """The camera intrinsics the settings name: the Tello's nominal ones, or the file's (read here)."""
    if settings.intrinsics == "nominal":
        return tello_nominal()
    from groundstation.vision.calibration import read_intrinsics

    return read_intrinsics(settings.intrinsics)
