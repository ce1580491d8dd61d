"""A pinhole camera with lens distortion: the intrinsics the ranging pipeline and the SITL camera share.

Pure numpy. Camera frame (OpenCV's): x right, y down, z forward along the optical axis, metres.
Pixel coordinates: u right, v down, the centre of the top-left pixel at (0, 0). Distortion: OpenCV's
``(k1, k2, p1, p2, k3)`` model.

The Tello's nominal camera (:func:`tello_nominal`): 960x720 and DJI's stated field of view of 82.6 deg,
taken as the *diagonal* field of view (DJI does not say which; the diagonal reading is the usual one), so
the focal length is ``f = (diagonal / 2) / tan(82.6 deg / 2) = 600 / tan(41.3 deg) = 683.0 px``, with no
distortion and the principal point at the centre. Calibrations of real Tellos published by users give
larger focal lengths (about 900 px at 960x720) and some barrel distortion: calibrate each drone
(``groundstation calibrate``); the nominal model is what the SITL camera renders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

TELLO_WIDTH_PX = 960
TELLO_HEIGHT_PX = 720
TELLO_DIAGONAL_FOV_DEG = 82.6
"""DJI's specification of the Tello's camera field of view, read as diagonal."""


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of one camera at one resolution.

    fx_px, fy_px: focal lengths [px]; cx_px, cy_px: principal point [px]; width_px, height_px: image size
    the intrinsics hold for; dist: OpenCV distortion coefficients ``(k1, k2, p1, p2, k3)`` (all 0: none).
    rms_px: the calibration's RMS reprojection error [px] (None: not from a calibration).
    """

    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    width_px: int
    height_px: int
    dist: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rms_px: float | None = None
    source: str = ""
    """Where these came from (a calibration's summary, or ``nominal``)."""
    extra: dict[str, object] = field(default_factory=dict, compare=False, hash=False)
    """Calibration metadata kept in the file (views, pattern, date); not used by the math."""

    def __post_init__(self) -> None:
        for name in ("fx_px", "fy_px"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number of pixels, got {v!r}")
        for name in ("cx_px", "cy_px"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"{name} must be a finite number of pixels, got {v!r}")
        for name in ("width_px", "height_px"):
            v = getattr(self, name)
            if not (isinstance(v, int) and 0 < v <= 100_000):
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if len(self.dist) not in (4, 5, 8, 12, 14) or not all(math.isfinite(d) for d in self.dist):
            raise ValueError(f"dist must hold 4, 5, 8, 12 or 14 finite coefficients, got {self.dist!r}")

    @property
    def matrix(self) -> FloatArray:
        """The 3x3 camera matrix K."""
        return np.array([[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]])

    @property
    def dist_array(self) -> FloatArray:
        return np.asarray(self.dist, dtype=np.float64)

    @property
    def diagonal_fov_deg(self) -> float:
        """The diagonal field of view of the undistorted pinhole model [deg]."""
        hw, hh = self.width_px / 2 / self.fx_px, self.height_px / 2 / self.fy_px
        return math.degrees(2 * math.atan(math.hypot(hw, hh)))

    def project(self, points_cam_m: FloatArray) -> tuple[FloatArray, FloatArray]:
        """Project Nx3 camera-frame points [m] to Nx2 pixels, with distortion; also the Nx1 depths z [m].
        Points at or behind the camera (z <= 0) give NaN pixels."""
        p = np.asarray(points_cam_m, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            x, y = p[:, 0] / z, p[:, 1] / z
        if any(self.dist[5:]):
            raise ValueError("project() applies the 5-coefficient model (k1, k2, p1, p2, k3) only; "
                             "use cv2.projectPoints")
        k1, k2, p1, p2, k3 = (*self.dist, 0.0)[:5]
        d = (k1, k2, p1, p2, k3)
        if any(d):
            r2 = x * x + y * y
            radial = 1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 * r2 * r2
            xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
            yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        else:
            xd, yd = x, y
        uv = np.stack([self.fx_px * xd + self.cx_px, self.fy_px * yd + self.cy_px], axis=1)
        uv[z <= 0] = np.nan
        return uv, z

    def scaled(self, width_px: int, height_px: int) -> CameraIntrinsics:
        """The same camera at another resolution of the same aspect (a resized stream)."""
        sx, sy = width_px / self.width_px, height_px / self.height_px
        return CameraIntrinsics(self.fx_px * sx, self.fy_px * sy, (self.cx_px + 0.5) * sx - 0.5,
                                (self.cy_px + 0.5) * sy - 0.5, width_px, height_px, self.dist, self.rms_px,
                                f"{self.source} scaled to {width_px}x{height_px}", dict(self.extra))


def focal_from_diagonal_fov(width_px: int, height_px: int, fov_deg: float) -> float:
    """The focal length [px] of a square-pixel pinhole camera with this diagonal field of view [deg]."""
    if not (0.0 < fov_deg < 180.0):
        raise ValueError(f"fov_deg must be in (0, 180), got {fov_deg!r}")
    return math.hypot(width_px, height_px) / 2 / math.tan(math.radians(fov_deg) / 2)


def tello_nominal(width_px: int = TELLO_WIDTH_PX, height_px: int = TELLO_HEIGHT_PX) -> CameraIntrinsics:
    """The Tello camera from DJI's specification (82.6 deg diagonal), no distortion, centred."""
    f = focal_from_diagonal_fov(width_px, height_px, TELLO_DIAGONAL_FOV_DEG)
    return CameraIntrinsics(f, f, (width_px - 1) / 2, (height_px - 1) / 2, width_px, height_px,
                            source=f"nominal: Tello {TELLO_DIAGONAL_FOV_DEG} deg diagonal FOV")
