"""The target's marker body: which ArUco markers it carries, where, and which target they stand for.

Pure (numpy only). Frames: the **target frame** has its origin at the body's centre, x along the
target's heading (world +x for the SITL target, which has none), y left, z up, metres. Each face
has a **face frame** (OpenCV's marker frame): origin at the marker's centre, x to the right and y up
as seen from outside, z the outward normal. A marker's corners, in the order ``cv2.aruco`` reports
them (top-left, top-right, bottom-right, bottom-left), are at ``(-L/2, L/2, 0)``, ``(L/2, L/2, 0)``,
``(L/2, -L/2, 0)``, ``(-L/2, -L/2, 0)`` in its face frame, ``L`` the marker's side: the outer edge of
its black border, not counting the white quiet zone around it.

Configuration (a TOML table, e.g. ``[ranging]``; :func:`layout_from_dict`)::

    [ranging]
    dictionary = "DICT_4X4_50"        # OpenCV's predefined dictionary
    [[ranging.bodies]]
    target = "target"                 # the [[targets]] id these markers stand for
    shape = "cube"                    # "cube" | "prism" | "faces"
    size_m = 0.28                     # cube: the edge [m]
    marker_length_m = 0.20            # the printed black square's side [m]
    marker_ids = [0, 1, 2, 3]         # side faces, counter-clockwise from the target's +x face
    top_marker_id = 4                 # optional: a marker on the top face
    centre_height_m = 1.0             # the body's centre above the ground [m] (the SITL camera's scene)

A ``prism`` has ``sides`` side faces (3..12) of width ``2 apothem tan(pi/sides)`` and height
``height_m``, ``apothem_m`` from the centre; ``faces`` lists each face explicitly:
``{marker_id = 7, position_m = [x, y, z], yaw_rad = 0.0, pitch_rad = 0.0, size_m = 0.3}`` (the outward
normal is the target's +x turned by yaw about z, then tilted up by pitch).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


class MarkerConfigError(ValueError):
    """A marker body or ranging table that cannot be used; the message names the key."""


DICTIONARY_SIZES: dict[str, tuple[int, int]] = {
    "DICT_ARUCO_ORIGINAL": (5, 1024),
    "DICT_APRILTAG_16h5": (4, 30),
    "DICT_APRILTAG_25h9": (5, 35),
    "DICT_APRILTAG_36h10": (6, 2320),
    "DICT_APRILTAG_36h11": (6, 587),
    "DICT_ARUCO_MIP_36h12": (6, 250),
}
"""Non-``DICT_NxN_M`` dictionaries: (bits per side, number of markers)."""


def dictionary_info(name: str) -> tuple[int, int]:
    """(bits per side, number of markers) of an OpenCV predefined dictionary name; MarkerConfigError if unknown."""
    m = re.fullmatch(r"DICT_([4-7])X\1_(50|100|250|1000)", name)
    if m:
        return int(m.group(1)), int(m.group(2))
    for k, v in DICTIONARY_SIZES.items():
        if k.lower() == name.lower():
            return v
    raise MarkerConfigError(f"unknown ArUco dictionary {name!r}: use DICT_4X4_50 ... DICT_7X7_1000, "
                            f"{', '.join(DICTIONARY_SIZES)}")


def marker_corners_face(marker_length_m: float) -> FloatArray:
    """The 4x3 corners of a marker in its face frame, in cv2.aruco's order (TL, TR, BR, BL) [m]."""
    h = marker_length_m / 2
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


@dataclass(frozen=True)
class MarkerFace:
    """One face: its marker id, its pose in the target frame, the face's and the marker's size.

    rotation: 3x3, columns the face frame's x, y, z (outward normal) in the target frame.
    position_m: the marker's centre in the target frame [m]. size_m: the face square's side [m]
    (what the SITL camera draws). marker_length_m: the black square's side [m].
    """

    marker_id: int
    rotation: FloatArray
    position_m: FloatArray
    size_m: float
    marker_length_m: float

    @property
    def normal(self) -> FloatArray:
        return self.rotation[:, 2]

    def centre_in_face_m(self) -> FloatArray:
        """The target's centre in this face's frame [m] (for a cube of edge a: (0, 0, -a/2))."""
        return self.rotation.T @ (-self.position_m)


@dataclass(frozen=True)
class MarkerBody:
    """The markers one target carries. centre_height_m: its centre above the ground [m] (SITL scene)."""

    target_id: str
    faces: tuple[MarkerFace, ...]
    centre_height_m: float = 1.0
    shape: str = "cube"

    @property
    def radius_m(self) -> float:
        """The largest distance from the centre to a face's corner [m] (the body's bounding sphere)."""
        return max(float(np.linalg.norm(f.position_m)) + f.size_m / math.sqrt(2) for f in self.faces)


@dataclass(frozen=True)
class MarkerLayout:
    """Every body the cameras look for, in one dictionary; ``face_of`` maps a marker id to its body and face."""

    dictionary: str
    bodies: tuple[MarkerBody, ...]

    def face_of(self, marker_id: int) -> tuple[MarkerBody, MarkerFace] | None:
        for b in self.bodies:
            for f in b.faces:
                if f.marker_id == marker_id:
                    return b, f
        return None

    @property
    def marker_ids(self) -> frozenset[int]:
        return frozenset(f.marker_id for b in self.bodies for f in b.faces)


def _frame_from_normal(normal: FloatArray, up_hint: FloatArray) -> FloatArray:
    """Columns (x right, y up, z = normal) of a face frame whose y is ``up_hint`` made orthogonal to the normal."""
    z = normal / np.linalg.norm(normal)
    y = up_hint - np.dot(up_hint, z) * z
    y = y / np.linalg.norm(y)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=1)


def face_pose(yaw_rad: float, pitch_rad: float = 0.0) -> FloatArray:
    """The face rotation whose outward normal is the target's +x turned by ``yaw_rad`` about z and tilted up by
    ``pitch_rad``; its y (the marker's up) is as close to the target's +z as possible (its +x for a face
    looking straight up or down)."""
    n = np.array([math.cos(pitch_rad) * math.cos(yaw_rad), math.cos(pitch_rad) * math.sin(yaw_rad),
                  math.sin(pitch_rad)])
    up = np.array([0.0, 0.0, 1.0])
    if abs(n[2]) > 0.999:
        up = np.array([math.cos(yaw_rad), math.sin(yaw_rad), 0.0]) * (1.0 if n[2] > 0 else -1.0)
    return _frame_from_normal(n, up)


def min_face_size_m(marker_length_m: float, bits: int) -> float:
    """The smallest face that leaves one cell of white quiet zone around a marker of ``bits`` x ``bits`` data
    cells (plus its one-cell black border) [m]."""
    cell = marker_length_m / (bits + 2)
    return marker_length_m + 2 * cell


def cube_body(target_id: str, size_m: float, marker_length_m: float, marker_ids: tuple[int, ...],
              top_marker_id: int | None = None, centre_height_m: float = 1.0) -> MarkerBody:
    """A cube of edge ``size_m`` [m]: markers on its side faces (counter-clockwise from +x) and optionally on top."""
    if len(marker_ids) != 4:
        raise MarkerConfigError(f"marker_ids: a cube has 4 side faces, got {len(marker_ids)} ids")
    return prism_body(target_id, 4, size_m / 2, size_m, marker_length_m, marker_ids, top_marker_id,
                      centre_height_m, shape="cube")


def prism_body(target_id: str, sides: int, apothem_m: float, height_m: float, marker_length_m: float,
               marker_ids: tuple[int, ...], top_marker_id: int | None = None, centre_height_m: float = 1.0,
               shape: str = "prism") -> MarkerBody:
    """A regular prism: ``sides`` vertical faces at ``apothem_m`` from its axis, ``height_m`` tall."""
    width = 2 * apothem_m * math.tan(math.pi / sides)
    size = min(width, height_m)
    faces = [MarkerFace(mid, face_pose(2 * math.pi * i / sides),
                        apothem_m * np.array([math.cos(2 * math.pi * i / sides), math.sin(2 * math.pi * i / sides),
                                              0.0]), size, marker_length_m)
             for i, mid in enumerate(marker_ids)]
    if top_marker_id is not None:
        faces.append(MarkerFace(top_marker_id, face_pose(0.0, math.pi / 2), np.array([0.0, 0.0, height_m / 2]),
                                min(size, 2 * apothem_m), marker_length_m))
    return MarkerBody(target_id, tuple(faces), centre_height_m, shape)


# --------------------------------------------------------------------------- parsing the config table

def _num(d: dict[str, Any], key: str, where: str, *, lo: float, hi: float, default: float | None = None) -> float:
    if key not in d:
        if default is None:
            raise MarkerConfigError(f"{where}.{key}: missing required key")
        return default
    v = d[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not (lo <= v <= hi):
        raise MarkerConfigError(f"{where}.{key}: must be a number in [{lo}, {hi}], got {v!r}")
    return float(v)


def _marker_id(v: Any, where: str, count: int) -> int:
    if isinstance(v, bool) or not isinstance(v, int) or not (0 <= v < count):
        raise MarkerConfigError(f"{where}: must be a marker id 0..{count - 1} of the dictionary, got {v!r}")
    return v


_BODY_KEYS = {"target", "shape", "size_m", "marker_length_m", "marker_ids", "top_marker_id", "centre_height_m",
              "sides", "apothem_m", "height_m", "faces"}
_FACE_KEYS = {"marker_id", "position_m", "yaw_rad", "pitch_rad", "size_m"}


def _check_keys(d: Any, allowed: set[str], where: str) -> dict[str, Any]:
    if not isinstance(d, dict):
        raise MarkerConfigError(f"{where}: must be a table, got {d!r}")
    for k in d:
        if k not in allowed:
            raise MarkerConfigError(f"{where}.{k}: unknown key; known keys: {', '.join(sorted(allowed))}")
    return d


def body_from_dict(d: Any, where: str, dictionary: str = "DICT_4X4_50") -> MarkerBody:
    """One ``[[ranging.bodies]]`` table as a :class:`MarkerBody`; MarkerConfigError naming the key under ``where``."""
    d = _check_keys(d, _BODY_KEYS, where)
    bits, count = dictionary_info(dictionary)
    target = d.get("target")
    if not isinstance(target, str) or not re.fullmatch(r"[A-Za-z0-9_-]{1,64}", target):
        raise MarkerConfigError(f"{where}.target: must be a target id ([A-Za-z0-9_-]{{1,64}}), got {target!r}")
    shape = d.get("shape", "cube")
    if shape not in ("cube", "prism", "faces"):
        raise MarkerConfigError(f"{where}.shape: must be 'cube', 'prism' or 'faces', got {shape!r}")
    length = _num(d, "marker_length_m", where, lo=0.01, hi=5.0)
    height = _num(d, "centre_height_m", where, lo=-100.0, hi=1000.0, default=1.0)
    top = d.get("top_marker_id")
    top_id = None if top is None else _marker_id(top, f"{where}.top_marker_id", count)
    need = min_face_size_m(length, bits)
    if shape in ("cube", "prism"):
        ids = d.get("marker_ids")
        if not isinstance(ids, list) or not ids:
            raise MarkerConfigError(f"{where}.marker_ids: must be a non-empty array of marker ids, got {ids!r}")
        mids = tuple(_marker_id(v, f"{where}.marker_ids[{i}]", count) for i, v in enumerate(ids))
        for k in ("faces",) + (("sides", "apothem_m", "height_m") if shape == "cube" else ("size_m",)):
            if k in d:
                raise MarkerConfigError(f"{where}.{k}: not a key of shape {shape!r}")
        if shape == "cube":
            size = _num(d, "size_m", where, lo=0.02, hi=10.0)
            if len(mids) != 4:
                raise MarkerConfigError(f"{where}.marker_ids: a cube has 4 side faces, got {len(mids)} ids")
            if size < need:
                raise MarkerConfigError(f"{where}.size_m: {size} m leaves no quiet zone around a {length} m marker "
                                        f"(at least {need:.3f} m: one white cell on every side)")
            body = cube_body(target, size, length, mids, top_id, height)
        else:
            sides = d.get("sides")
            if isinstance(sides, bool) or not isinstance(sides, int) or not (3 <= sides <= 12):
                raise MarkerConfigError(f"{where}.sides: must be an integer 3..12, got {sides!r}")
            if len(mids) > sides:
                raise MarkerConfigError(f"{where}.marker_ids: {len(mids)} ids for {sides} sides")
            apothem = _num(d, "apothem_m", where, lo=0.01, hi=10.0)
            h = _num(d, "height_m", where, lo=0.02, hi=10.0)
            body = prism_body(target, sides, apothem, h, length, mids, top_id, height)
            if body.faces[0].size_m < need:
                raise MarkerConfigError(f"{where}: faces of {body.faces[0].size_m:.3f} m leave no quiet zone around "
                                        f"a {length} m marker (at least {need:.3f} m)")
    else:
        for k in ("marker_ids", "size_m", "sides", "apothem_m", "height_m", "top_marker_id"):
            if k in d:
                raise MarkerConfigError(f"{where}.{k}: not a key of shape 'faces' (give each face's own)")
        raw = d.get("faces")
        if not isinstance(raw, list) or not raw:
            raise MarkerConfigError(f"{where}.faces: must be a non-empty array of tables, got {raw!r}")
        faces = []
        for i, fd in enumerate(raw):
            fw = f"{where}.faces[{i}]"
            fd = _check_keys(fd, _FACE_KEYS, fw)
            mid = _marker_id(fd.get("marker_id"), f"{fw}.marker_id", count)
            pos = fd.get("position_m")
            if (not isinstance(pos, list) or len(pos) != 3
                    or not all(isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
                               for v in pos)):
                raise MarkerConfigError(f"{fw}.position_m: must be [x, y, z] in metres, got {pos!r}")
            yaw = _num(fd, "yaw_rad", fw, lo=-2 * math.pi, hi=2 * math.pi, default=0.0)
            pitch = _num(fd, "pitch_rad", fw, lo=-math.pi / 2, hi=math.pi / 2, default=0.0)
            size = _num(fd, "size_m", fw, lo=0.02, hi=10.0)
            if size < need:
                raise MarkerConfigError(f"{fw}.size_m: {size} m leaves no quiet zone around a {length} m marker "
                                        f"(at least {need:.3f} m)")
            faces.append(MarkerFace(mid, face_pose(yaw, pitch), np.array(pos, dtype=float), size, length))
        body = MarkerBody(target, tuple(faces), height, "faces")
    ids = [f.marker_id for f in body.faces]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise MarkerConfigError(f"{where}: marker id {dup[0]} is on more than one face")
    return body


_LAYOUT_KEYS = {"dictionary", "bodies"}


def layout_from_dict(d: Any, where: str = "ranging", extra_keys: frozenset[str] = frozenset()) -> MarkerLayout:
    """The ``[ranging]`` table's marker part (``dictionary``, ``bodies``) as a :class:`MarkerLayout`.

    ``extra_keys``: other keys the caller handles itself (the pipeline's options), passed over here. Raises
    MarkerConfigError naming the key (``ranging.bodies[1].marker_ids[2]: ...``)."""
    d = _check_keys(d, _LAYOUT_KEYS | set(extra_keys), where)
    dictionary = d.get("dictionary", "DICT_4X4_50")
    if not isinstance(dictionary, str):
        raise MarkerConfigError(f"{where}.dictionary: must be a dictionary name, got {dictionary!r}")
    try:
        dictionary_info(dictionary)
    except MarkerConfigError as exc:
        raise MarkerConfigError(f"{where}.dictionary: {exc}") from None
    raw = d.get("bodies")
    if not isinstance(raw, list) or not raw:
        raise MarkerConfigError(f"{where}.bodies: at least one [[{where}.bodies]] table is needed")
    bodies = tuple(body_from_dict(b, f"{where}.bodies[{i}]", dictionary) for i, b in enumerate(raw))
    seen: dict[int, str] = {}
    for i, b in enumerate(bodies):
        for f in b.faces:
            if f.marker_id in seen:
                raise MarkerConfigError(f"{where}.bodies[{i}]: marker id {f.marker_id} is also on {seen[f.marker_id]}")
            seen[f.marker_id] = f"target {b.target_id!r}"
    return MarkerLayout(dictionary, bodies)


def default_layout(target_id: str = "target") -> MarkerLayout:
    """The layout docs/ranging.md describes: a 0.28 m cube with 0.20 m DICT_4X4_50 markers 0-3 on its sides and
    4 on top, centre 1.0 m above the ground."""
    return MarkerLayout("DICT_4X4_50", (cube_body(target_id, 0.28, 0.20, (0, 1, 2, 3), 4, 1.0),))
