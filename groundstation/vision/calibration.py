"""Camera calibration from chessboard or ChArUco views, and the intrinsics file the pipeline reads.

**The intrinsics file** (JSON, UTF-8; :func:`write_intrinsics`, :func:`read_intrinsics`)::

    {
      "format": "groundstation.camera_intrinsics", "version": 1,
      "width_px": 960, "height_px": 720,
      "camera_matrix": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]],      # pixels
      "dist_coeffs": [k1, k2, p1, p2, k3],                         # OpenCV's model
      "rms_px": 0.21,                                              # calibration reprojection RMS
      "views": 24, "pattern": {...}, "created_utc": "...", "source": "..."
    }

OpenCV's own YAML (``cv2.FileStorage``: ``camera_matrix``, ``distortion_coefficients``, ``image_width``,
``image_height``), as written by OpenCV's calibration samples, is read as well (by suffix ``.yaml``/``.yml``/
``.xml``).

**Calibration** (:func:`calibrate`): ``cv2.calibrateCamera`` on the views where the pattern was found
(``k3`` fixed at 0 unless asked: with a few dozen views it mostly fits noise). A set is refused
(:class:`CalibrationRefusedError`, with the reason) when it has fewer than ``min_views`` usable views, when the
pattern's corners cover less than ``min_coverage`` of the image (the share of cells of a 6 x 6 grid with a
corner in them: intrinsics fitted on the middle of the image extrapolate badly to its edges, where the
distortion is), when the views are all nearly parallel to the image (``min_tilt_deg``: the focal length is
then poorly determined), or when the RMS reprojection error exceeds ``max_rms_px``.
"""

from __future__ import annotations

import datetime as dt
import json
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from groundstation.vision.camera_model import CameraIntrinsics
from groundstation.vision.markers import dictionary_info

FloatArray = NDArray[np.float64]
FORMAT = "groundstation.camera_intrinsics"
COVERAGE_GRID = 6


class IntrinsicsFileError(ValueError):
    """An intrinsics file that cannot be read; the message names the file and the key."""


class CalibrationRefusedError(ValueError):
    """A calibration set that is not good enough; ``reason`` is one of ``too_few_views``, ``poor_coverage``,
    ``no_tilt``, ``high_rms``, ``mixed_sizes``."""

    def __init__(self, reason: str, detail: str) -> None:
        super().__init__(f"calibration refused ({reason}): {detail}")
        self.reason = reason
        self.detail = detail


# --------------------------------------------------------------------------- the file

def intrinsics_to_dict(intr: CameraIntrinsics) -> dict[str, Any]:
    return {"format": FORMAT, "version": 1, "width_px": intr.width_px, "height_px": intr.height_px,
            "camera_matrix": intr.matrix.tolist(), "dist_coeffs": list(intr.dist), "rms_px": intr.rms_px,
            "source": intr.source, **{k: v for k, v in intr.extra.items() if k not in _KNOWN}}


_KNOWN = {"format", "version", "width_px", "height_px", "camera_matrix", "dist_coeffs", "rms_px", "source"}


def write_intrinsics(path: str | Path, intr: CameraIntrinsics) -> None:
    """Write ``intr`` as the JSON intrinsics file (module docstring)."""
    Path(path).write_text(json.dumps(intrinsics_to_dict(intr), indent=2) + "\n", encoding="utf-8")


def intrinsics_from_dict(d: Any, where: str) -> CameraIntrinsics:
    """A parsed JSON intrinsics document; IntrinsicsFileError naming ``where`` and the key."""
    if not isinstance(d, dict):
        raise IntrinsicsFileError(f"{where}: must be a JSON object")
    if d.get("format") != FORMAT:
        raise IntrinsicsFileError(f"{where}: format: must be {FORMAT!r}, got {d.get('format')!r}")
    if d.get("version") != 1:
        raise IntrinsicsFileError(f"{where}: version: only version 1 is known, got {d.get('version')!r}")
    K = d.get("camera_matrix")
    try:
        Km = np.array(K, dtype=float)
    except (TypeError, ValueError):
        Km = np.zeros(0)
    if Km.shape != (3, 3) or not np.all(np.isfinite(Km)):
        raise IntrinsicsFileError(f"{where}: camera_matrix: must be a 3x3 array of numbers, got {K!r}")
    dist = d.get("dist_coeffs", [0.0] * 5)
    if not isinstance(dist, list) or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in dist):
        raise IntrinsicsFileError(f"{where}: dist_coeffs: must be an array of numbers, got {dist!r}")
    rms = d.get("rms_px")
    if rms is not None and (isinstance(rms, bool) or not isinstance(rms, int | float)):
        raise IntrinsicsFileError(f"{where}: rms_px: must be a number or null, got {rms!r}")
    try:
        return CameraIntrinsics(float(Km[0, 0]), float(Km[1, 1]), float(Km[0, 2]), float(Km[1, 2]),
                                d.get("width_px"), d.get("height_px"), tuple(float(v) for v in dist),  # type: ignore[arg-type]
                                None if rms is None else float(rms), str(d.get("source", "")),
                                {k: v for k, v in d.items() if k not in _KNOWN})
    except ValueError as exc:
        raise IntrinsicsFileError(f"{where}: {exc}") from None


def read_intrinsics(path: str | Path) -> CameraIntrinsics:
    """Read an intrinsics file: our JSON, or OpenCV's YAML/XML (module docstring)."""
    p = Path(path)
    if not p.is_file():
        raise IntrinsicsFileError(f"intrinsics file {str(p)!r} does not exist")
    if p.suffix.lower() in (".yaml", ".yml", ".xml"):
        return _read_opencv(p)
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise IntrinsicsFileError(f"intrinsics file {str(p)!r} is not JSON: {exc}") from None
    return intrinsics_from_dict(d, f"intrinsics file {str(p)!r}")


def _read_opencv(p: Path) -> CameraIntrinsics:
    where = f"intrinsics file {str(p)!r}"
    try:
        fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise IntrinsicsFileError(f"{where}: OpenCV cannot parse it: {exc}") from None
    try:
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
    finally:
        fs.release()
    if K is None or K.shape != (3, 3):
        raise IntrinsicsFileError(f"{where}: camera_matrix: missing or not 3x3")
    if not (w > 0 and h > 0):
        raise IntrinsicsFileError(f"{where}: image_width / image_height: missing")
    d = () if dist is None else tuple(float(v) for v in dist.ravel())
    try:
        return CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(w), int(h),
                                d or (0.0,) * 5, None, f"OpenCV file {p.name}")
    except ValueError as exc:
        raise IntrinsicsFileError(f"{where}: {exc}") from None


# --------------------------------------------------------------------------- patterns and views

@dataclass(frozen=True)
class ChessboardPattern:
    """A chessboard of ``cols`` x ``rows`` *inner* corners, squares of ``square_m`` [m]."""

    cols: int = 9
    rows: int = 6
    square_m: float = 0.025

    def describe(self) -> dict[str, Any]:
        return {"type": "chessboard", "cols": self.cols, "rows": self.rows, "square_m": self.square_m}

    def object_points(self) -> NDArray[np.float32]:
        g = np.mgrid[0:self.cols, 0:self.rows].T.reshape(-1, 2)
        pts = np.zeros((self.cols * self.rows, 3), np.float32)
        pts[:, :2] = g * self.square_m
        return pts

    def find(self, gray: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
        """(object points Nx3, image points Nx2) of the board in a grey image, or None."""
        ok, corners = cv2.findChessboardCornersSB(gray, (self.cols, self.rows), cv2.CALIB_CB_ACCURACY)
        if not ok:
            ok, corners = cv2.findChessboardCorners(gray, (self.cols, self.rows),
                                                    cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
            if not ok:
                return None
            corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1),
                                       (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 0.001))
        return self.object_points(), corners.reshape(-1, 2).astype(np.float32)


@dataclass(frozen=True)
class CharucoPattern:
    """A ChArUco board: ``squares_x`` x ``squares_y`` squares of ``square_m``, markers of ``marker_m`` [m]."""

    squares_x: int = 7
    squares_y: int = 5
    square_m: float = 0.04
    marker_m: float = 0.03
    dictionary: str = "DICT_4X4_50"
    min_corners: int = 6

    def describe(self) -> dict[str, Any]:
        return {"type": "charuco", "squares_x": self.squares_x, "squares_y": self.squares_y,
                "square_m": self.square_m, "marker_m": self.marker_m, "dictionary": self.dictionary}

    def board(self) -> cv2.aruco.CharucoBoard:
        dictionary_info(self.dictionary)
        d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.squares_x, self.squares_y), self.square_m, self.marker_m, d)

    def find(self, gray: NDArray[np.uint8]) -> tuple[NDArray[np.float32], NDArray[np.float32]] | None:
        board = self.board()
        det = cv2.aruco.CharucoDetector(board)
        ch_corners, ch_ids, _, _ = det.detectBoard(gray)
        if ch_ids is None or len(ch_ids) < self.min_corners:
            return None
        obj, img = board.matchImagePoints(ch_corners, ch_ids)
        if obj is None or len(obj) < self.min_corners:
            return None
        return obj.reshape(-1, 3).astype(np.float32), img.reshape(-1, 2).astype(np.float32)


@dataclass(frozen=True)
class View:
    """The pattern found in one image."""

    name: str
    object_points: NDArray[np.float32]
    image_points: NDArray[np.float32]
    size: tuple[int, int]
    """(width, height) of the image [px]."""


def find_views(images: Iterable[tuple[str, NDArray[np.uint8]]], pattern: ChessboardPattern | CharucoPattern,
               progress: Callable[[str, bool, int], None] | None = None) -> list[View]:
    """The views among ``(name, BGR or grey image)`` where the pattern is found; ``progress(name, found, n)``
    after each image (n: views found so far)."""
    views: list[View] = []
    for name, img in images:
        gray = img if img.ndim == 2 else cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        found = pattern.find(gray)
        if found is not None:
            views.append(View(name, found[0], found[1], (gray.shape[1], gray.shape[0])))
        if progress is not None:
            progress(name, found is not None, len(views))
    return views


def coverage(views: list[View], size: tuple[int, int], grid: int = COVERAGE_GRID) -> float:
    """The share of a ``grid`` x ``grid`` division of the image with at least one pattern corner in it."""
    w, h = size
    cells = np.zeros((grid, grid), bool)
    for v in views:
        u = np.clip((v.image_points[:, 0] / w * grid).astype(int), 0, grid - 1)
        r = np.clip((v.image_points[:, 1] / h * grid).astype(int), 0, grid - 1)
        cells[r, u] = True
    return float(cells.mean())


@dataclass(frozen=True)
class CalibrationResult:
    """The intrinsics, the RMS [px], per-view RMS errors [px], coverage (0..1) and the largest board tilt [deg]."""

    intrinsics: CameraIntrinsics
    rms_px: float
    per_view_rms_px: tuple[float, ...]
    coverage: float
    max_tilt_deg: float
    views: int


def calibrate(views: list[View], pattern: ChessboardPattern | CharucoPattern, *, min_views: int = 10,
              min_coverage: float = 0.5, min_tilt_deg: float = 15.0, max_rms_px: float = 1.0,
              fix_k3: bool = True, source: str = "") -> CalibrationResult:
    """Calibrate from the views; raises :class:`CalibrationRefusedError` with the reason (module docstring)."""
    if len(views) < min_views:
        raise CalibrationRefusedError("too_few_views", f"the pattern was found in {len(views)} image(s); at least "
                                      f"{min_views} are needed, from different positions and angles")
    sizes = {v.size for v in views}
    if len(sizes) > 1:
        raise CalibrationRefusedError("mixed_sizes", f"images of different sizes: {sorted(sizes)}")
    size = views[0].size
    cov = coverage(views, size)
    if cov < min_coverage:
        raise CalibrationRefusedError("poor_coverage", f"the pattern covers {cov:.0%} of the image (a {COVERAGE_GRID}x"
                                 f"{COVERAGE_GRID} grid); at least {min_coverage:.0%} is needed: show it near the "
                                 "edges and corners too")
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    obj = [v.object_points for v in views]
    img = [v.image_points.reshape(-1, 1, 2) for v in views]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, None, None, flags=flags)
    per_view = []
    tilts = []
    for o, i, rv, tv in zip(obj, img, rvecs, tvecs, strict=True):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - i.reshape(-1, 2)) ** 2, axis=1)))))
        R, _ = cv2.Rodrigues(rv)
        tilts.append(math.degrees(math.acos(min(1.0, abs(float(R[2, 2]))))))
    max_tilt = max(tilts)
    if max_tilt < min_tilt_deg:
        raise CalibrationRefusedError("no_tilt", f"the board is never tilted more than {max_tilt:.0f} deg from "
                                      f"facing the camera; tilt it by {min_tilt_deg:.0f} deg or more in some views")
    if rms > max_rms_px:
        worst = sorted(zip(per_view, (v.name for v in views), strict=True), reverse=True)[:3]
        raise CalibrationRefusedError("high_rms", f"RMS reprojection error {rms:.2f} px > {max_rms_px} px; worst "
                                      "views: " + ", ".join(f"{n} ({e:.2f} px)" for e, n in worst))
    extra = {"views": len(views), "pattern": pattern.describe(), "coverage": round(cov, 3),
             "created_utc": dt.datetime.now(dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
    intr = CameraIntrinsics(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), size[0], size[1],
                            tuple(float(v) for v in dist.ravel()), float(rms),
                            source or f"calibrated from {len(views)} views", extra)
    return CalibrationResult(intr, float(rms), tuple(per_view), cov, max_tilt, len(views))
