"""Range from one camera frame: ArUco detection -> face pose -> the range to the target's centre.

For each detected marker of a known face (:mod:`groundstation.vision.markers`):

1. **checks** before any pose: a marker id no body carries is rejected (``unknown_id``); a marker with a
   corner within ``edge_margin_px`` of the image border is rejected (``cut_by_edge``: part of it may be
   outside the frame, and its corners are not trustworthy); one smaller than ``min_side_px`` is rejected
   (``too_small``).
2. **corners** refined on the marker's edges (:mod:`groundstation.vision.edges`); a quad whose sides are not
   dark-inside, light-outside straight edges is rejected (``bad_edges``: a contour inside the black border,
   a pose a cell off). The same profiles measure the edge blur and contrast: blur above ``blur_reject_px``
   or contrast below ``min_contrast`` rejects it (``blurred``, ``low_contrast``); blur above
   ``blur_flag_px`` keeps it with the flag ``blurred`` and a larger sigma.
3. **pose**: ``cv2.solvePnPGeneric`` with ``SOLVEPNP_IPPE_SQUARE`` (both solutions of the planar
   ambiguity), each refined by ``solvePnPRefineLM`` (:func:`solve_square`); an RMS reprojection error of the
   better one above ``max_reprojection_px`` rejects it (``reprojection``); a viewing angle (face normal to
   the line of sight) above ``max_view_angle_rad`` rejects it (``grazing``). The face pose carries the
   target's centre into the camera frame; when the two solutions put the centre at different ranges, the
   better one is used and half the difference is added to the sigma.
4. **range**: the horizontal range (docs/protocol.md: ``range_m`` is the world-xy distance): the centre's
   camera-frame vector less its component along the camera's up axis (a level camera unless
   ``camera_pitch_rad``; the vehicle's own tilt is not known here and is neglected: a 5 deg tilt with the
   target 0.5 m above or below the camera errs by 4 cm). The slant range is kept as well.
5. **uncertainty** (1 sigma, metres): ``sigma = sqrt(floor^2 + (rel d)^2 + (k d^2 / (f L cos(theta)))^2)``,
   ``d`` the distance to the face, ``f`` the focal length [px], ``L`` the marker side, ``theta`` the viewing
   angle, ``k = corner_sigma_px`` (the corner noise), ``rel = relative_sigma`` (calibration and print scale),
   times ``blur_px / blur_flag_px`` when flagged blurred; plus half the range difference of the two pose
   solutions.
6. **faces fused** per target: the inverse-variance mean of the faces' ranges, after dropping a face
   whose range is more than ``consistency_sigma`` of their combined sigmas (and ``consistency_min_m``)
   from the median (``inconsistent``); with two faces that disagree, the one seen more squarely is kept
   and the range is flagged ``inconsistent_faces``.

No range is ever made up: a frame without a usable marker gives none. :class:`RangeGate` then rejects a
jump faster than the target and the camera can move (``jump``) until a few frames agree on the new value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from groundstation.vision.camera_model import CameraIntrinsics
from groundstation.vision.edges import refine_corners
from groundstation.vision.markers import MarkerLayout, dictionary_info, marker_corners_face

FloatArray = NDArray[np.float64]

REASONS = ("unknown_id", "cut_by_edge", "too_small", "blurred", "low_contrast", "bad_edges", "reprojection",
           "grazing", "inconsistent", "jump")
"""Why a detection or a range was rejected."""


@dataclass(frozen=True)
class RangingOptions:
    """Thresholds of the pipeline (see the module docstring); pixels, metres, radians."""

    edge_margin_px: float = 4.0
    min_side_px: float = 12.0
    blur_flag_px: float = 1.2
    blur_reject_px: float = 2.0
    min_contrast: float = 40.0
    max_reprojection_px: float = 1.5
    max_view_angle_rad: float = math.radians(75.0)
    corner_sigma_px: float = 0.15
    sigma_floor_m: float = 0.01
    relative_sigma: float = 0.003
    """The range error in proportion to the range (a focal length or a printed marker size off by 0.3 %)."""
    consistency_sigma: float = 4.0
    consistency_min_m: float = 0.05
    camera_pitch_rad: float = 0.0
    """The camera's pitch below the vehicle's horizontal [rad] (the Tello's is 0: it looks level)."""
    refine_edges: bool = True

    def __post_init__(self) -> None:
        for name in ("edge_margin_px", "min_side_px", "blur_flag_px", "blur_reject_px", "min_contrast",
                     "max_reprojection_px", "corner_sigma_px", "sigma_floor_m", "consistency_sigma",
                     "consistency_min_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a number >= 0, got {v!r}")
        if not (0 < self.max_view_angle_rad <= math.pi / 2):
            raise ValueError(f"max_view_angle_rad must be in (0, pi/2], got {self.max_view_angle_rad!r}")
        if self.blur_reject_px < self.blur_flag_px:
            raise ValueError("blur_reject_px must be >= blur_flag_px")


@dataclass(frozen=True)
class FaceRange:
    """One marker's contribution: range to its target's centre and how good it is."""

    marker_id: int
    target_id: str
    range_m: float
    """Horizontal range from the camera to the target's centre [m]."""
    slant_m: float
    """3-D distance from the camera to the target's centre [m]."""
    sigma_m: float
    face_distance_m: float
    view_angle_rad: float
    reprojection_px: float
    blur_px: float
    centre_cam_m: tuple[float, float, float]
    """The target's centre in the camera frame (x right, y down, z forward) [m]."""
    flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class TargetRange:
    """The range to one target from one frame: the fused faces."""

    target_id: str
    range_m: float
    slant_m: float
    sigma_m: float
    marker_ids: tuple[int, ...]
    view_angle_rad: float
    """The smallest viewing angle of the faces used [rad]."""
    flags: tuple[str, ...] = ()


@dataclass(frozen=True)
class Rejection:
    """A detection (or a target's range) that was not used, and why (one of :data:`REASONS`)."""

    marker_id: int | None
    reason: str
    detail: str = ""
    target_id: str | None = None


@dataclass(frozen=True)
class FrameResult:
    """What one frame gave. t_capture_s: the frame's capture time [s, the caller's clock]."""

    t_capture_s: float
    ranges: tuple[TargetRange, ...]
    faces: tuple[FaceRange, ...]
    rejections: tuple[Rejection, ...]
    detected: int
    """Markers the detector found (before any check)."""

    def range_to(self, target_id: str) -> TargetRange | None:
        return next((r for r in self.ranges if r.target_id == target_id), None)


MIN_MARKER_DISTANCE_RATE = 0.05
"""``DetectorParameters.minMarkerDistanceRate`` (OpenCV's default 0.125; see :func:`make_detector`)."""


def make_detector(dictionary: str) -> cv2.aruco.ArucoDetector:
    """An ArUco detector for an OpenCV predefined dictionary (corners are refined later, on the edges)."""
    dictionary_info(dictionary)  # a clear error for an unknown name
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # edges.refine_corners does better
    # OpenCV drops a candidate closer than 0.125 of its perimeter to another one, which on a cube face removes
    # the marker itself in favour of the face's outline one quiet zone (1.2 cells) outside it (then rejected
    # for its white border): the marker was lost in 1 view in 8 around 2 m. At 0.02 the contour just inside
    # the black border got through instead at 4 m (a pose one cell off; refine_corners refuses it: bad_edges);
    # 0.05 keeps every marker of the accuracy sweep (bench_vision) and no inner contour.
    params.minMarkerDistanceRate = MIN_MARKER_DISTANCE_RATE
    return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary)), params)


def marker_sigma_m(face_distance_m: float, view_angle_rad: float, focal_px: float, marker_length_m: float,
                   options: RangingOptions) -> float:
    """The 1-sigma range error of one marker [m] (module docstring, point 5), before blur inflation."""
    c = max(math.cos(view_angle_rad), 0.05)
    k = options.corner_sigma_px * face_distance_m ** 2 / (focal_px * marker_length_m * c)
    return math.sqrt(options.sigma_floor_m ** 2 + (options.relative_sigma * face_distance_m) ** 2 + k * k)


def up_in_camera(camera_pitch_rad: float) -> FloatArray:
    """The world's up in the camera frame of a level vehicle whose camera is pitched down by ``camera_pitch_rad``."""
    return np.array([0.0, -math.cos(camera_pitch_rad), -math.sin(camera_pitch_rad)])


class MarkerRanger:
    """Frames in, :class:`FrameResult` out, for one camera and one marker layout. Stateless between frames
    (the jump gate is :class:`RangeGate`); not thread-safe (one per worker)."""

    def __init__(self, layout: MarkerLayout, intrinsics: CameraIntrinsics, options: RangingOptions | None = None
                 ) -> None:
        self.layout = layout
        self.intrinsics = intrinsics
        self.options = options or RangingOptions()
        self.detector = make_detector(layout.dictionary)
        self.bits, _ = dictionary_info(layout.dictionary)
        self._K = intrinsics.matrix
        self._dist = intrinsics.dist_array
        self._up = up_in_camera(self.options.camera_pitch_rad)

    def process(self, frame: NDArray[np.uint8], t_capture_s: float) -> FrameResult:
        """Detect and range one frame (BGR or grey uint8, the calibrated size)."""
        gray = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
        h, w = gray.shape[:2]
        if (w, h) != (self.intrinsics.width_px, self.intrinsics.height_px):
            raise ValueError(f"frame is {w}x{h} but the intrinsics are for "
                             f"{self.intrinsics.width_px}x{self.intrinsics.height_px}")
        corners, ids, _ = self.detector.detectMarkers(gray)
        faces: list[FaceRange] = []
        rejections: list[Rejection] = []
        id_list = [] if ids is None else [int(v) for v in np.asarray(ids).ravel()]
        n = len(id_list)
        g32 = gray.astype(np.float32) if n else None
        for i in range(n):
            r = self._face(g32, corners[i].reshape(4, 2).astype(np.float64), id_list[i], w, h)
            if isinstance(r, Rejection):
                rejections.append(r)
            else:
                faces.append(r)
        ranges, dropped = fuse_faces(faces, self.options)
        return FrameResult(t_capture_s, tuple(ranges), tuple(faces), tuple(rejections + dropped), n)

    def _face(self, gray: NDArray[np.float32] | None, c: FloatArray, marker_id: int, w: int, h: int
              ) -> FaceRange | Rejection:
        o = self.options
        found = self.layout.face_of(marker_id)
        if found is None:
            return Rejection(marker_id, "unknown_id", "no body in the layout carries it")
        body, face = found
        m = o.edge_margin_px
        if np.any(c[:, 0] < m) or np.any(c[:, 1] < m) or np.any(c[:, 0] > w - 1 - m) or np.any(c[:, 1] > h - 1 - m):
            return Rejection(marker_id, "cut_by_edge", f"a corner within {m} px of the image border", body.target_id)
        side = float(min(np.linalg.norm(c[(k + 1) % 4] - c[k]) for k in range(4)))
        if side < o.min_side_px:
            return Rejection(marker_id, "too_small", f"{side:.1f} px side", body.target_id)
        flags: list[str] = []
        K, dist = self._K, self._dist
        blur = 0.0
        if o.refine_edges and gray is not None:
            fit = refine_corners(gray, c, K, dist, self.bits, min_contrast=o.min_contrast / 2)
            blur = fit.blur_px
            if fit.contrast < o.min_contrast:
                return Rejection(marker_id, "low_contrast", f"{fit.contrast:.0f} grey levels", body.target_id)
            if blur > o.blur_reject_px:
                return Rejection(marker_id, "blurred", f"edge blur {blur:.2f} px", body.target_id)
            if blur > o.blur_flag_px:
                flags.append("blurred")
            if not fit.ok:
                # the quad's edges are not the marker's (dark inside, light outside, straight): a contour
                # inside the black border or across a neighbour, whose pose would be wrong by a cell or more
                return Rejection(marker_id, "bad_edges", "the quad's sides are not the marker's outer edges",
                                 body.target_id)
            c = fit.corners_px
            if fit.undistorted:
                dist = np.zeros(5)
        obj = marker_corners_face(face.marker_length_m)
        sols = solve_square(obj, c, K, dist)
        if not sols:
            return Rejection(marker_id, "reprojection", "no pose", body.target_id)
        if sols[0][2] > o.max_reprojection_px:
            return Rejection(marker_id, "reprojection", f"{sols[0][2]:.2f} px RMS", body.target_id)
        centre_f = face.centre_in_face_m()
        centres = [(R @ centre_f + t, R, t) for R, t, _ in sols]
        cen, R, t = centres[0]
        d_face = float(np.linalg.norm(t))
        cos_view = float(-np.dot(R[:, 2], t) / d_face)
        view = math.acos(max(-1.0, min(1.0, cos_view)))
        if view > o.max_view_angle_rad:
            return Rejection(marker_id, "grazing", f"viewing angle {math.degrees(view):.0f} deg", body.target_id)
        up = self._up
        horiz = cen - np.dot(cen, up) * up
        range_m = float(np.linalg.norm(horiz))
        slant = float(np.linalg.norm(cen))
        sigma = marker_sigma_m(d_face, view, self.intrinsics.fx_px, face.marker_length_m, o)
        if len(centres) > 1:
            c2 = centres[1][0]
            other = float(np.linalg.norm(c2 - np.dot(c2, up) * up))
            sigma = math.hypot(sigma, 0.5 * abs(other - range_m))
        if "blurred" in flags:
            sigma *= blur / o.blur_flag_px
        return FaceRange(marker_id, body.target_id, range_m, slant, sigma, d_face, view, sols[0][2], blur,
                         (float(cen[0]), float(cen[1]), float(cen[2])), tuple(flags))


def solve_square(obj: FloatArray, corners: FloatArray, K: FloatArray, dist: FloatArray
                 ) -> list[tuple[FloatArray, FloatArray, float]]:
    """The poses of a square marker (face frame -> camera): ``(R, t, RMS reprojection error [px])``, best first.

    ``SOLVEPNP_IPPE_SQUARE`` gives both solutions of the planar ambiguity in closed form (from the homography,
    not the least-squares optimum); each is then refined with Levenberg-Marquardt (``solvePnPRefineLM``), which
    lowers the reprojection error several times on clean corners. A solution that is not finite (IPPE degenerates
    for a marker exactly centred on a principal axis, for instance) is replaced by ``SOLVEPNP_SQPNP``'s."""
    img = corners.reshape(4, 1, 2).astype(np.float64)
    out: list[tuple[FloatArray, FloatArray, float]] = []
    n, rvecs, tvecs, _ = cv2.solvePnPGeneric(obj, img, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    cands = [(np.asarray(rvecs[k], float).reshape(3, 1), np.asarray(tvecs[k], float).reshape(3, 1))
             for k in range(n) if np.all(np.isfinite(rvecs[k])) and np.all(np.isfinite(tvecs[k]))]
    if not cands:
        ok, rv, tv = cv2.solvePnP(obj, img, K, dist, flags=cv2.SOLVEPNP_SQPNP)
        if ok and np.all(np.isfinite(rv)) and np.all(np.isfinite(tv)):
            cands = [(rv.reshape(3, 1), tv.reshape(3, 1))]
    for rv, tv in cands:
        rv, tv = cv2.solvePnPRefineLM(obj, img, K, dist, rv.copy(), tv.copy())
        if not (np.all(np.isfinite(rv)) and np.all(np.isfinite(tv))) or float(tv[2, 0]) <= 0:
            continue
        proj, _ = cv2.projectPoints(obj, rv, tv, K, dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(4, 2) - corners.reshape(4, 2)) ** 2, axis=1))))
        R, _ = cv2.Rodrigues(rv)
        out.append((R, tv.ravel(), err))
    out.sort(key=lambda s: s[2])
    return out


def fuse_faces(faces: list[FaceRange], options: RangingOptions) -> tuple[list[TargetRange], list[Rejection]]:
    """Per target, the inverse-variance mean of its consistent faces' ranges (module docstring, point 6)."""
    by_target: dict[str, list[FaceRange]] = {}
    for f in faces:
        by_target.setdefault(f.target_id, []).append(f)
    out: list[TargetRange] = []
    dropped: list[Rejection] = []
    for tid, fs in by_target.items():
        flags: set[str] = set()
        if len(fs) >= 2:
            med = float(np.median([f.range_m for f in fs]))
            if len(fs) == 2:
                a, b = fs
                tol = max(options.consistency_sigma * math.hypot(a.sigma_m, b.sigma_m), options.consistency_min_m)
                if abs(a.range_m - b.range_m) > tol:
                    keep, drop = (a, b) if a.view_angle_rad <= b.view_angle_rad else (b, a)
                    dropped.append(Rejection(drop.marker_id, "inconsistent",
                                             f"{drop.range_m:.3f} m against {keep.range_m:.3f} m", tid))
                    fs = [keep]
                    flags.add("inconsistent_faces")
            else:
                kept = []
                for f in fs:
                    tol = max(options.consistency_sigma * f.sigma_m, options.consistency_min_m)
                    if abs(f.range_m - med) > tol:
                        dropped.append(Rejection(f.marker_id, "inconsistent",
                                                 f"{f.range_m:.3f} m against the median {med:.3f} m", tid))
                    else:
                        kept.append(f)
                fs = kept or fs
        w = np.array([1.0 / f.sigma_m ** 2 for f in fs])
        rng = float(np.sum(w * [f.range_m for f in fs]) / w.sum())
        slant = float(np.sum(w * [f.slant_m for f in fs]) / w.sum())
        sigma = max(float(1.0 / math.sqrt(w.sum())), options.sigma_floor_m)
        for f in fs:
            flags.update(f.flags)
        out.append(TargetRange(tid, rng, slant, sigma, tuple(f.marker_id for f in fs),
                               min(f.view_angle_rad for f in fs), tuple(sorted(flags))))
    return out, dropped


@dataclass
class RangeGate:
    """Rejects a range that jumps further than possible since the last accepted one (per target).

    Allowed change: ``max_rate_mps * dt + k_sigma * hypot(sigma, last sigma) + margin_m``; ``max_rate_mps`` is
    the fastest the range can change (the target's plus the camera's speed). ``reacquire`` consecutive
    rejected ranges that agree with each other (within the same allowance) replace the reference; a gap
    longer than ``forget_after_s`` forgets it. Times on the caller's clock [s]; pure, no I/O.
    """

    max_rate_mps: float = 3.0
    k_sigma: float = 4.0
    margin_m: float = 0.05
    reacquire: int = 3
    forget_after_s: float = 2.0
    _last: dict[str, tuple[float, float, float]] = field(default_factory=dict)
    _pending: dict[str, list[tuple[float, float, float]]] = field(default_factory=dict)

    def _allowed(self, dt_s: float, s1: float, s2: float) -> float:
        return self.max_rate_mps * abs(dt_s) + self.k_sigma * math.hypot(s1, s2) + self.margin_m

    def check(self, target_id: str, t_s: float, range_m: float, sigma_m: float) -> bool:
        """True if ``range_m`` [m] at ``t_s`` is accepted (it then becomes the reference)."""
        last = self._last.get(target_id)
        if last is None or t_s - last[0] > self.forget_after_s or t_s < last[0] - self.forget_after_s:
            self._last[target_id] = (t_s, range_m, sigma_m)
            self._pending.pop(target_id, None)
            return True
        t0, r0, s0 = last
        if abs(range_m - r0) <= self._allowed(t_s - t0, sigma_m, s0):
            self._last[target_id] = (t_s, range_m, sigma_m)
            self._pending.pop(target_id, None)
            return True
        pend = self._pending.setdefault(target_id, [])
        if pend and abs(range_m - pend[-1][1]) > self._allowed(t_s - pend[-1][0], sigma_m, pend[-1][2]):
            pend.clear()
        pend.append((t_s, range_m, sigma_m))
        if len(pend) >= self.reacquire:
            self._last[target_id] = (t_s, range_m, sigma_m)
            pend.clear()
            return True
        return False

    def filter(self, result: FrameResult) -> FrameResult:
        """The frame's result with the ranges that fail the gate moved to its rejections (``jump``)."""
        kept, rej = [], list(result.rejections)
        for r in result.ranges:
            if self.check(r.target_id, result.t_capture_s, r.range_m, r.sigma_m):
                kept.append(r)
            else:
                rej.append(Rejection(None, "jump", f"{r.range_m:.3f} m", r.target_id))
        return FrameResult(result.t_capture_s, tuple(kept), result.faces, tuple(rej), result.detected)
