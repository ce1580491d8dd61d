"""Sub-pixel marker corners from the marker's four edges, and how sharp and contrasted those edges are.

A marker's outer corner is an L-corner (black square on white), for which ``cornerSubPix`` (made for
the saddle points of a chessboard) is biased inwards by a few tenths of a pixel, and that bias alone
costs several centimetres of range at 5 m. Here each edge of the detected quad is sampled across
(intensity profiles along its outward normal, bilinear), the 50 % crossing of each profile is an edge
point, a straight line is fitted to each edge's points (after undistorting them when the camera has
lens distortion, where straight edges stay straight), and the corners are the intersections of
adjacent lines. The same profiles give the edge's blur (``sigma = contrast / (sqrt(2 pi) max slope)``:
exact for a step blurred by a Gaussian; a sharp step rendered into pixels reads about 0.5 px) and its
contrast (grey levels).

Pixels: u right, v down, the top-left pixel's centre at (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

STEP_PX = 0.25
"""Sampling step along a profile [px]."""


@dataclass(frozen=True)
class EdgeFit:
    """The result of refining one marker's corners.

    corners_px: 4x2 refined corners (undistorted pixel coordinates when ``undistorted``), in the input order.
    blur_px: median edge blur sigma [px]. contrast: median white-minus-black across the edges [grey levels].
    line_rms_px: RMS distance of the edge points from their fitted lines [px]. ok: every edge had enough points.
    """

    corners_px: FloatArray
    blur_px: float
    contrast: float
    line_rms_px: float
    ok: bool
    undistorted: bool


def _profiles(gray: NDArray[np.float32], base: FloatArray, normal: FloatArray, half_px: float) -> tuple[
        FloatArray, NDArray[np.float32]]:
    """Intensity profiles: for each base point, samples at offsets ``-half..+half`` along ``normal`` (bilinear)."""
    offs = np.arange(-half_px, half_px + 1e-9, STEP_PX)
    pts = base[:, None, :] + offs[None, :, None] * normal[None, None, :]
    mx = pts[..., 0].astype(np.float32)
    my = pts[..., 1].astype(np.float32)
    prof = cv2.remap(gray, mx, my, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return offs, prof


def _crossings(offs: FloatArray, prof: NDArray[np.float32], min_contrast: float) -> tuple[
        FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per profile (dark inside at negative offsets, light outside): the offset of the 50 % crossing nearest
    the middle [px] (NaN if none), the contrast and the max slope [grey levels per px], and validity."""
    n = prof.shape[1]
    k = max(2, n // 6)
    lo = prof[:, :k].mean(axis=1)
    hi = prof[:, -k:].mean(axis=1)
    contrast = hi - lo
    mid = (lo + hi) / 2
    above = prof >= mid[:, None]
    change = np.diff(above.astype(np.int8), axis=1) == 1  # below -> above between i and i+1
    centre = n // 2
    idx = np.arange(n - 1)
    dist = np.where(change, np.abs(idx - centre + 0.5), np.inf)
    j = np.argmin(dist, axis=1)
    has = np.isfinite(dist[np.arange(len(j)), j]) & (contrast >= min_contrast)
    r = np.arange(len(j))
    a, b = prof[r, j], prof[r, np.minimum(j + 1, n - 1)]
    frac = np.where(b != a, (mid - a) / np.where(b != a, b - a, 1.0), 0.5)
    cross = offs[j] + np.clip(frac, 0, 1) * STEP_PX
    slope = np.max(np.diff(prof, axis=1), axis=1) / STEP_PX
    return np.where(has, cross, np.nan), contrast, slope, has


def _fit_line(pts: FloatArray) -> tuple[FloatArray, FloatArray, float]:
    """Total least squares line through Nx2 points: (a point, unit direction, RMS residual), one outlier pass."""
    for _ in range(2):
        c = pts.mean(axis=0)
        _, _, vt = np.linalg.svd(pts - c, full_matrices=False)
        d = vt[0]
        nrm = np.array([-d[1], d[0]])
        res = (pts - c) @ nrm
        rms = float(np.sqrt(np.mean(res * res)))
        keep = np.abs(res) <= max(3 * rms, 0.3)
        if keep.all() or keep.sum() < 3:
            break
        pts = pts[keep]
    return c, d, rms


def _intersect(p1: FloatArray, d1: FloatArray, p2: FloatArray, d2: FloatArray) -> FloatArray | None:
    A = np.array([[d1[0], -d2[0]], [d1[1], -d2[1]]])
    det = np.linalg.det(A)
    if abs(det) < 1e-6:
        return None
    s = np.linalg.solve(A, p2 - p1)
    return p1 + s[0] * d1


def refine_corners(gray: NDArray[np.uint8] | NDArray[np.float32], corners_px: FloatArray,
                   camera_matrix: FloatArray | None = None, dist: FloatArray | None = None,
                   bits: int = 4, min_contrast: float = 20.0) -> EdgeFit:
    """Refine a detected marker's 4x2 corners (any winding) on a grey image; see the module's docstring.

    ``camera_matrix`` and ``dist``: when ``dist`` has a non-zero coefficient, edge points are undistorted
    before the line fits and the returned corners are *undistorted* pixels (use them with no distortion).
    ``bits``: data cells per side (the border is one more cell on each side): the profiles reach into the
    black border and the white quiet zone by at most 0.7 of a cell."""
    g = gray if gray.dtype == np.float32 else gray.astype(np.float32)
    c = np.asarray(corners_px, dtype=np.float64).reshape(4, 2)
    centroid = c.mean(axis=0)
    side = float(np.mean([np.linalg.norm(c[(i + 1) % 4] - c[i]) for i in range(4)]))
    cell = side / (bits + 2)
    half = float(np.clip(0.7 * cell, 1.0, 4.0))
    undistort = dist is not None and camera_matrix is not None and bool(np.any(np.asarray(dist) != 0))
    lines: list[tuple[FloatArray, FloatArray] | None] = []
    blurs: list[float] = []
    contrasts: list[float] = []
    rmss: list[float] = []
    for i in range(4):
        a, b = c[i], c[(i + 1) % 4]
        e = b - a
        length = float(np.linalg.norm(e))
        if length < 4:
            lines.append(None)
            continue
        e = e / length
        nrm = np.array([-e[1], e[0]])
        if np.dot(nrm, (a + b) / 2 - centroid) < 0:
            nrm = -nrm  # outward
        m = int(np.clip(length / 1.5, 6, 48))
        ts = np.linspace(0.12, 0.88, m)
        base = a[None, :] + ts[:, None] * (b - a)[None, :]
        offs, prof = _profiles(g, base, nrm, half)
        cross, contrast, slope, has = _crossings(offs, prof, min_contrast)
        if has.sum() < 4:
            lines.append(None)
            continue
        pts = base[has] + cross[has, None] * nrm[None, :]
        good_slope = slope[has] > 0
        if good_slope.any():
            blurs.extend((contrast[has][good_slope] / (math.sqrt(2 * math.pi) * slope[has][good_slope])).tolist())
        contrasts.extend(contrast[has].tolist())
        if undistort:
            pts = cv2.undistortPoints(pts.reshape(-1, 1, 2), camera_matrix, dist, P=camera_matrix).reshape(-1, 2)
        p0, d0, rms = _fit_line(pts)
        rmss.append(rms)
        lines.append((p0, d0))
    blur = float(np.median(blurs)) if blurs else math.inf
    contrast_med = float(np.median(contrasts)) if contrasts else 0.0
    line_rms = float(np.sqrt(np.mean(np.square(rmss)))) if rmss else math.inf
    start = c
    if undistort:
        start = cv2.undistortPoints(c.reshape(-1, 1, 2), camera_matrix, dist, P=camera_matrix).reshape(4, 2)
    if any(ln is None for ln in lines):
        return EdgeFit(start, blur, contrast_med, line_rms, False, undistort)
    out = np.empty((4, 2))
    for i in range(4):
        prev, cur = lines[(i - 1) % 4], lines[i]
        assert prev is not None and cur is not None
        p = _intersect(prev[0], prev[1], cur[0], cur[1])
        if p is None or np.linalg.norm(p - start[i]) > max(2.0, 0.5 * cell):
            return EdgeFit(start, blur, contrast_med, line_rms, False, undistort)
        out[i] = p
    return EdgeFit(out, blur, contrast_med, line_rms, True, undistort)
