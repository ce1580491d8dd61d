"""What an agent's camera sees in the SITL world: the target's marker faces, rendered with OpenCV.

Pure numpy and cv2 (no sockets, no threads). The camera is a pinhole
(:class:`groundstation.vision.camera_model.CameraIntrinsics`; by default the Tello's nominal 960x720,
82.6 deg diagonal field of view, f = 683.0 px) fixed to the vehicle, looking along its heading,
level unless ``camera_pitch_rad`` (positive: down). Each visible face of each target's marker body
(:mod:`groundstation.vision.markers`) is a textured square: white paper with the ArUco marker printed in
its middle, so the marker keeps a white quiet zone. A face is drawn by projecting its corners and
warping its texture onto that quad (``cv2.warpPerspective`` onto the quad's bounding box only, with a
mip level of the texture close to the quad's size, so far markers are not aliased). Faces turned away
from the camera are culled; what is left is drawn far to near (painter's order). A face with a corner
behind or too close to the camera (``NEAR_M``) is not drawn. Then the image effects, in this order:
exposure (gain, gamma), Gaussian and motion blur, Gaussian noise (seeded), 8-bit quantisation.

Frames: world (x east, y north, z up) [m]; the camera's (x right, y down, z forward); a SITL target
stands at its world xy position with its body's centre ``centre_height_m`` above the ground and its
target frame aligned with the world (the escaping target has no heading).

Use :class:`CameraView` for a callable ``frame(now_s) -> BGR uint8 (720, 960, 3)`` per agent, e.g. as
the Tello emulator's video frame source: ``CameraView.of_world(world, "a1", layout).frame``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
from numpy.typing import NDArray

from groundstation.vision.camera_model import CameraIntrinsics, tello_nominal
from groundstation.vision.markers import MarkerBody, MarkerFace, MarkerLayout, dictionary_info

FloatArray = NDArray[np.float64]
Image = NDArray[np.uint8]

NEAR_M = 0.03
"""A face with a corner nearer than this to the camera plane [m] is not drawn (no clipping is done)."""
PAPER_GREY = 240
"""The face's white (paper) grey level; the marker's black is ``INK_GREY``."""
INK_GREY = 20
TEXTURE_MAX_PX = 1024
"""The finest mip level of a face texture [px]."""
SUPERSAMPLE_BELOW_PX = 256
"""A quad whose projected side is shorter than this [px] is rendered supersampled (see :func:`draw_quad`)."""


@dataclass(frozen=True)
class ImageEffects:
    """Degradations applied to a rendered frame.

    gain: exposure multiplier (1: none); gamma: ``out = 255 (in / 255) ** gamma`` after the gain;
    blur_sigma_px: Gaussian blur sigma [px] (0: none); motion_blur_px: length of a linear motion blur [px]
    along ``motion_blur_angle_rad`` (0 rad: horizontal); noise_sigma: Gaussian noise, 1 sigma [grey levels].
    """

    gain: float = 1.0
    gamma: float = 1.0
    blur_sigma_px: float = 0.0
    motion_blur_px: float = 0.0
    motion_blur_angle_rad: float = 0.0
    noise_sigma: float = 0.0

    def __post_init__(self) -> None:
        for name in ("gain", "gamma"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"{name} must be positive, got {getattr(self, name)!r}")
        for name in ("blur_sigma_px", "motion_blur_px", "noise_sigma"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass
class TexturedQuad:
    """A planar textured square or rectangle in the world: ``corners_m`` 4x3 (world frame) map to the texture's
    top-left, top-right, bottom-right, bottom-left corners. ``mips``: the texture, finest first, each level half
    the previous one (grey uint8)."""

    corners_m: FloatArray
    mips: list[Image]

    @staticmethod
    def pyramid(texture: Image, min_px: int = 8) -> list[Image]:
        """Mip levels of a grey texture, finest first (INTER_AREA halving down to ``min_px``)."""
        levels = [texture]
        while min(levels[-1].shape[:2]) >= 2 * min_px:
            t = levels[-1]
            levels.append(cv2.resize(t, (t.shape[1] // 2, t.shape[0] // 2), interpolation=cv2.INTER_AREA))
        return levels


def camera_rotation(yaw_rad: float, pitch_down_rad: float = 0.0) -> FloatArray:
    """Columns: the camera's x (right), y (down), z (forward) in the world frame, for a vehicle heading ``yaw_rad``
    (counter-clockwise from +x) and a camera pitched down by ``pitch_down_rad``."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    cp, sp = math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    z = np.array([c * cp, s * cp, -sp])
    x = np.array([s, -c, 0.0])
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=1)


def face_texture(dictionary: str, marker_id: int, face_size_m: float, marker_length_m: float,
                 size_px: int = TEXTURE_MAX_PX) -> Image:
    """A face's texture, ``size_px`` square: paper of side ``face_size_m`` with the marker (side ``marker_length_m``)
    exactly in its middle (placed with sub-pixel accuracy, so the quiet zone is the same on every side)."""
    bits, _ = dictionary_info(dictionary)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = bits + 2
    per_cell = 64
    m = cv2.aruco.generateImageMarker(d, marker_id, cells * per_cell, borderBits=1)
    m = np.where(m > 127, PAPER_GREY, INK_GREY).astype(np.uint8)
    span = size_px * marker_length_m / face_size_m  # the marker's side in texture pixels
    s = span / (cells * per_cell)
    o = (size_px - span) / 2
    # marker pixel edges (-0.5 .. N-0.5) -> texture pixel edges (o - 0.5 .. o + span - 0.5)
    A = np.array([[s, 0.0, o - 0.5 + 0.5 * s], [0.0, s, o - 0.5 + 0.5 * s]], np.float64)
    return cv2.warpAffine(m, A, (size_px, size_px), flags=cv2.INTER_AREA, borderMode=cv2.BORDER_CONSTANT,
                          borderValue=PAPER_GREY)


def background(intr: CameraIntrinsics, pitch_down_rad: float = 0.0) -> Image:
    """A plain scene behind the target: a lighter wall above the horizon, a darker floor below, with gradients."""
    h, w = intr.height_px, intr.width_px
    v = np.arange(h, dtype=np.float32)[:, None]
    horizon = intr.cy_px - intr.fy_px * math.tan(pitch_down_rad)
    wall = 150 + 30 * np.clip((horizon - v) / max(h, 1), 0, 1)
    floor = 95 - 25 * np.clip((v - horizon) / max(h, 1), 0, 1)
    col = np.where(v < horizon, wall, floor)
    ramp = 1.0 + 0.05 * np.linspace(-1, 1, w, dtype=np.float32)[None, :]
    return np.clip(col * ramp, 0, 255).astype(np.uint8)


def _mip_for(mips: list[Image], side_px: float) -> Image:
    """The coarsest mip level still at least as fine as ``side_px`` (the quad's largest projected side)."""
    best = mips[0]
    for lvl in mips:
        if max(lvl.shape[:2]) >= side_px:
            best = lvl
        else:
            break
    return best


def draw_quad(img: Image, intr: CameraIntrinsics, R_wc: FloatArray, p_wc: FloatArray, quad: TexturedQuad) -> bool:
    """Draw one textured quad into ``img`` (grey, in place), seen from a camera at ``p_wc`` [m, world] with
    rotation ``R_wc`` (columns: the camera axes in the world). Returns False when it was not drawn (behind
    the camera, too near, off the image)."""
    cam = (quad.corners_m - p_wc) @ R_wc  # world -> camera: R^T (p - c), row-wise
    if np.any(cam[:, 2] < NEAR_M):
        return False
    uv, _ = intr.project(cam)
    h, w = img.shape[:2]
    x0, y0 = np.floor(uv.min(axis=0)).astype(int)
    x1, y1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w), min(y1, h)
    if x1 <= x0 or y1 <= y0:
        return False
    side = float(max(np.linalg.norm(uv[1] - uv[0]), np.linalg.norm(uv[2] - uv[1]),
                     np.linalg.norm(uv[3] - uv[2]), np.linalg.norm(uv[0] - uv[3])))
    # Supersample small quads: a bilinear warp that minifies its texture aliases, which moves edges by up to a
    # quarter pixel (a few cm of range at 6 m); rendered ss times finer and box-filtered, it stays under 0.05 px.
    ss = 1 if side >= SUPERSAMPLE_BELOW_PX else min(8, math.ceil(SUPERSAMPLE_BELOW_PX / max(side, 1.0)))
    tex = _mip_for(quad.mips, side * ss)
    th, tw = tex.shape[:2]
    src = np.array([[-0.5, -0.5], [tw - 0.5, -0.5], [tw - 0.5, th - 0.5], [-0.5, th - 0.5]], np.float32)
    dst = (ss * (uv - np.array([x0, y0]) + 0.5) - 0.5).astype(np.float32)
    H = cv2.getPerspectiveTransform(src, dst)
    w, h = x1 - x0, y1 - y0
    roi = np.ascontiguousarray(img[y0:y1, x0:x1])
    if ss > 1:
        roi = cv2.resize(roi, (w * ss, h * ss), interpolation=cv2.INTER_NEAREST)
    cv2.warpPerspective(tex, H, (w * ss, h * ss), dst=roi, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_TRANSPARENT)
    if ss > 1:
        roi = cv2.resize(roi, (w, h), interpolation=cv2.INTER_AREA)
    img[y0:y1, x0:x1] = roi
    return True


class NoiseBank:
    """Gaussian noise for a frame size, drawn once: a few frames' worth with a margin, rounded to grey levels, from
    which each frame takes a window at a random offset (drawing 0.7 M normal numbers per frame costs more than
    rendering the frame). Seeded through the generator it is given; one bank per noise sigma."""

    FRAMES = 4
    MARGIN = 64

    def __init__(self, shape: tuple[int, int], sigma: float, rng: np.random.Generator) -> None:
        h, w = shape
        self.shape = shape
        self.sigma = sigma
        self.rng = rng
        n01 = rng.standard_normal((self.FRAMES, h + self.MARGIN, w + self.MARGIN), dtype=np.float32)
        self.bank = np.rint(n01 * np.float32(sigma)).astype(np.int16)

    def draw(self) -> NDArray[np.int16]:
        h, w = self.shape
        k = int(self.rng.integers(self.FRAMES))
        dy, dx = (int(v) for v in self.rng.integers(self.MARGIN, size=2))
        return self.bank[k, dy:dy + h, dx:dx + w]


def apply_effects(grey: Image, effects: ImageEffects, rng: np.random.Generator, noise: NoiseBank | None = None
                  ) -> Image:
    """Exposure (gain then gamma, through a lookup table), Gaussian and motion blur, then Gaussian noise, on a grey
    frame; a new array. ``noise``: a bank to take the noise from (else it is drawn from ``rng``)."""
    out: Image = grey
    if effects.gain != 1.0 or effects.gamma != 1.0:
        levels = np.clip(np.arange(256, dtype=np.float64) * (effects.gain / 255.0), 0.0, 1.0) ** effects.gamma
        out = cv2.LUT(grey, np.clip(np.rint(levels * 255.0), 0, 255).astype(np.uint8))
    if effects.blur_sigma_px > 0:
        out = cv2.GaussianBlur(out, (0, 0), effects.blur_sigma_px)
    if effects.motion_blur_px >= 1.0:
        n = math.ceil(effects.motion_blur_px) | 1
        k = np.zeros((n, n), np.float32)
        c = n // 2
        dx, dy = math.cos(effects.motion_blur_angle_rad), math.sin(effects.motion_blur_angle_rad)
        cv2.line(k, (round(c - dx * c), round(c - dy * c)), (round(c + dx * c), round(c + dy * c)), 1.0, 1,
                 cv2.LINE_AA)
        out = cv2.filter2D(out, -1, k / k.sum())
    if effects.noise_sigma > 0:
        if noise is not None and noise.shape == out.shape[:2] and noise.sigma == effects.noise_sigma:
            n = noise.draw()
        else:
            n01 = rng.standard_normal(out.shape[:2], dtype=np.float32)
            n = np.rint(n01 * np.float32(effects.noise_sigma)).astype(np.int16)
        out = cv2.add(out, n, dtype=cv2.CV_8U)  # saturating
    return grey.copy() if out is grey else out


class FaceTextures:
    """Mip pyramids of marker faces, made once per (dictionary, id, face size, marker size)."""

    def __init__(self) -> None:
        self._cache: dict[tuple[str, int, float, float], list[Image]] = {}

    def mips(self, dictionary: str, face: MarkerFace) -> list[Image]:
        key = (dictionary, face.marker_id, face.size_m, face.marker_length_m)
        if key not in self._cache:
            self._cache[key] = TexturedQuad.pyramid(face_texture(dictionary, face.marker_id, face.size_m,
                                                                 face.marker_length_m))
        return self._cache[key]


def face_corners_world(face: MarkerFace, centre_m: FloatArray, yaw_rad: float = 0.0) -> FloatArray:
    """A face's 4x3 corners (TL, TR, BR, BL as seen from outside) in the world, the body's centre at ``centre_m``
    and its target frame turned by ``yaw_rad`` about z."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    R_wt = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    h = face.size_m / 2
    local = np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])
    in_target = local @ face.rotation.T + face.position_m
    return in_target @ R_wt.T + np.asarray(centre_m, dtype=float)


@dataclass(frozen=True)
class BodyPose:
    """Where one marker body is: its centre [m, world] and heading [rad]."""

    body: MarkerBody
    centre_m: tuple[float, float, float]
    yaw_rad: float = 0.0


DISTORTION_MARGIN_PX = 96
"""A camera with lens distortion is rendered as a pinhole this much larger on every side, then remapped."""


def distortion_maps(intr: CameraIntrinsics, margin_px: int) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """``cv2.remap`` maps from a pinhole render (the same fx, fy; the principal point moved by ``margin_px``) to
    the distorted image: for each distorted pixel, where its ray lands in the pinhole image."""
    h, w = intr.height_px, intr.width_px
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    pts = np.stack([u.ravel(), v.ravel()], axis=1).reshape(-1, 1, 2)
    und = cv2.undistortPoints(pts, intr.matrix, intr.dist_array, P=intr.matrix).reshape(h, w, 2)
    return (und[..., 0] + margin_px).astype(np.float32), (und[..., 1] + margin_px).astype(np.float32)


@dataclass
class Renderer:
    """Renders frames of marker bodies for one camera model. Not thread-safe (its texture cache and noise).

    A camera with distortion coefficients is rendered as the undistorted pinhole (with a margin) and remapped
    through the distortion (:func:`distortion_maps`), so straight edges come out curved as through the lens.
    """

    intrinsics: CameraIntrinsics = field(default_factory=tello_nominal)
    dictionary: str = "DICT_4X4_50"
    effects: ImageEffects = field(default_factory=ImageEffects)
    camera_pitch_rad: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        self._textures = FaceTextures()
        k = self.intrinsics
        self._maps: tuple[NDArray[np.float32], NDArray[np.float32]] | None = None
        self._pinhole = k
        if any(k.dist):
            m = DISTORTION_MARGIN_PX
            self._pinhole = CameraIntrinsics(k.fx_px, k.fy_px, k.cx_px + m, k.cy_px + m, k.width_px + 2 * m,
                                             k.height_px + 2 * m, source="pinhole canvas")
            self._maps = distortion_maps(k, m)
        self._bg = background(self._pinhole, self.camera_pitch_rad)
        self._rng = np.random.default_rng(self.seed)
        self._noise: NoiseBank | None = None

    def quads(self, p_wc: FloatArray, bodies: Sequence[BodyPose]) -> list[tuple[float, TexturedQuad]]:
        """The faces turned towards a camera at ``p_wc`` as (depth of their centre [m], quad), far first."""
        out = []
        for bp in bodies:
            for face in bp.body.faces:
                corners = face_corners_world(face, np.asarray(bp.centre_m, float), bp.yaw_rad)
                centre = corners.mean(axis=0)
                # (TR - TL) x (BL - TL) is the face's x cross -y = -z: its negative is the outward normal
                normal = -np.cross(corners[1] - corners[0], corners[3] - corners[0])
                if float(np.dot(normal, p_wc - centre)) <= 0.0:
                    continue  # back face
                out.append((float(np.linalg.norm(centre - p_wc)),
                            TexturedQuad(corners, self._textures.mips(self.dictionary, face))))
        out.sort(key=lambda t: -t[0])
        return out

    def render(self, camera_m: Sequence[float], yaw_rad: float, bodies: Sequence[BodyPose],
               extra: Sequence[TexturedQuad] = (), effects: ImageEffects | None = None) -> Image:
        """A BGR uint8 frame (height x width x 3) from a camera at ``camera_m`` [m, world] heading ``yaw_rad``."""
        p = np.asarray(camera_m, dtype=float)
        R = camera_rotation(yaw_rad, self.camera_pitch_rad)
        return self.render_pose(R, p, bodies, extra, effects)

    def render_pose(self, R_wc: FloatArray, p_wc: FloatArray, bodies: Sequence[BodyPose] = (),
                    extra: Sequence[TexturedQuad] = (), effects: ImageEffects | None = None) -> Image:
        """A BGR frame from a camera of any orientation (``R_wc`` columns: camera x, y, z in the world)."""
        img = self._bg.copy()
        for _, q in self.quads(p_wc, bodies):
            draw_quad(img, self._pinhole, R_wc, p_wc, q)
        for q in extra:
            draw_quad(img, self._pinhole, R_wc, p_wc, q)
        if self._maps is not None:
            img = cv2.remap(img, self._maps[0], self._maps[1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        fx = self.effects if effects is None else effects
        if fx.noise_sigma > 0 and (self._noise is None or self._noise.sigma != fx.noise_sigma):
            self._noise = NoiseBank(img.shape[:2], fx.noise_sigma, self._rng)
        grey = apply_effects(img, fx, self._rng, self._noise)
        return cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)


class CameraView:
    """One agent's camera: ``frame(now_s)`` renders what it sees now (BGR uint8, height x width x 3).

    ``camera_pose()`` gives the camera's position [m, world] and heading [rad]; ``scene()`` the bodies and
    their poses. ``now_s`` is accepted for the frame-source contract (the emulator passes its clock) and
    ignored: the pose callables read the state as it is when called.
    """

    def __init__(self, camera_pose: Callable[[], tuple[Sequence[float], float]],
                 scene: Callable[[], Sequence[BodyPose]], renderer: Renderer | None = None) -> None:
        self.camera_pose = camera_pose
        self.scene = scene
        self.renderer = renderer or Renderer()

    def frame(self, now_s: float = 0.0) -> Image:
        pos, yaw = self.camera_pose()
        return self.renderer.render(pos, yaw, self.scene())

    @classmethod
    def of_world(cls, world: object, agent_id: str, layout: MarkerLayout, renderer: Renderer | None = None,
                 camera_offset_m: float = 0.0) -> CameraView:
        """The camera of ``world.vehicles[agent_id]`` (a :class:`groundstation.sitl.world.SimWorld`) looking at the
        world's targets that have a body in ``layout`` (matched by target id)."""
        vehicles = world.vehicles  # type: ignore[attr-defined]
        targets = world.targets  # type: ignore[attr-defined]
        bodies = {b.target_id: b for b in layout.bodies}

        def pose() -> tuple[Sequence[float], float]:
            v = vehicles[agent_id]
            p = np.asarray(v.position_m, float)
            yaw = float(v.yaw_rad)
            return p + camera_offset_m * np.array([math.cos(yaw), math.sin(yaw), 0.0]), yaw

        def scene() -> list[BodyPose]:
            out = []
            for tid, t in targets.items():
                b = bodies.get(tid)
                if b is not None:
                    xy = np.asarray(t.position_m, float)
                    out.append(BodyPose(b, (float(xy[0]), float(xy[1]), b.centre_height_m)))
            return out

        r = renderer or Renderer(dictionary=layout.dictionary)
        return cls(pose, scene, r)

    @classmethod
    def of_vehicle(cls, vehicle: object, bodies: Sequence[BodyPose], renderer: Renderer | None = None) -> CameraView:
        """The camera of one vehicle (anything with ``position_m`` and ``yaw_rad``, e.g. an emulated Tello's
        :class:`groundstation.sitl.world.SimVehicle`) looking at fixed bodies."""
        fixed = list(bodies)

        def pose() -> tuple[Sequence[float], float]:
            return np.asarray(vehicle.position_m, float), float(vehicle.yaw_rad)  # type: ignore[attr-defined]

        return cls(pose, lambda: fixed, renderer)


def chessboard_texture(cols: int, rows: int, px_per_square: int = 64, margin_squares: int = 1) -> Image:
    """A chessboard of ``cols`` x ``rows`` *inner* corners ((cols+1) x (rows+1) squares, the top-left one black)
    on white paper with a margin of ``margin_squares`` squares, as a grey texture."""
    sq_x, sq_y = cols + 1, rows + 1
    h = (sq_y + 2 * margin_squares) * px_per_square
    w = (sq_x + 2 * margin_squares) * px_per_square
    tex = np.full((h, w), PAPER_GREY, np.uint8)
    for j in range(sq_y):
        for i in range(sq_x):
            if (i + j) % 2 == 0:
                y0 = (j + margin_squares) * px_per_square
                x0 = (i + margin_squares) * px_per_square
                tex[y0:y0 + px_per_square, x0:x0 + px_per_square] = INK_GREY
    return tex


def board_quad(texture: Image, width_m: float, height_m: float, rotation: FloatArray, origin_m: FloatArray
               ) -> TexturedQuad:
    """A flat board ``width_m`` x ``height_m`` [m] showing ``texture``: its top-left corner at ``origin_m`` and its
    x (right) and y (down the texture) axes the first two columns of ``rotation`` (world frame)."""
    R = np.asarray(rotation, float)
    o = np.asarray(origin_m, float)
    x, y = R[:, 0] * width_m, R[:, 1] * height_m
    corners = np.stack([o, o + x, o + x + y, o + y])
    return TexturedQuad(corners, TexturedQuad.pyramid(texture))


def board_views(renderer: Renderer, texture: Image, width_m: float, height_m: float, count: int, seed: int = 0,
                distance_m: tuple[float, float] = (0.6, 1.1), tilt_deg: tuple[float, float] = (10.0, 40.0),
                spread: float = 0.7) -> list[tuple[str, Image]]:
    """``count`` frames of a flat board (a calibration set): the board's centre at a random point of the middle
    ``spread`` of the image, ``distance_m`` away along the optical axis, tilted by ``tilt_deg`` about a random
    axis. The camera is the renderer's, at the world origin looking along +z (world = camera frame)."""
    rng = np.random.default_rng(seed)
    K = renderer.intrinsics
    out = []
    lo, hi = (1 - spread) / 2, (1 + spread) / 2
    for k in range(count):
        z = rng.uniform(*distance_m)
        u, v = rng.uniform(lo, hi) * K.width_px, rng.uniform(lo, hi) * K.height_px
        c = np.array([(u - K.cx_px) / K.fx_px * z, (v - K.cy_px) / K.fy_px * z, z])
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        R, _ = cv2.Rodrigues(axis * math.radians(rng.uniform(*tilt_deg)))
        origin = c - R[:, 0] * width_m / 2 - R[:, 1] * height_m / 2
        quad = board_quad(texture, width_m, height_m, R, origin)
        out.append((f"view{k:03d}", renderer.render_pose(np.eye(3), np.zeros(3), (), [quad])))
    return out


CODE_BITS = 20
CODE_CELL_PX = 16
"""A frame's sequence code: :data:`CODE_BITS` black/white cells of :data:`CODE_CELL_PX` in the top-left corner
(benchmarks and tests read it back after H.264 to pair each decoded frame with its capture time)."""


def write_frame_code(img: Image, n: int) -> Image:
    """Paint frame number ``n`` (mod 2**CODE_BITS) as a row of cells in the top-left corner of a BGR frame, in
    place, between a white and a black reference cell; returns ``img``."""
    c = CODE_CELL_PX
    img[0:c, 0:c] = 255
    img[0:c, c:2 * c] = 0
    for b in range(CODE_BITS):
        x = (b + 2) * c
        img[0:c, x:x + c] = 255 if (n >> b) & 1 else 0
    return img


def read_frame_code(img: Image) -> int | None:
    """The frame number :func:`write_frame_code` painted, or None when the reference cells are not there."""
    c = CODE_CELL_PX
    g = img if img.ndim == 2 else img.mean(axis=2)
    m = slice(c // 4, 3 * c // 4)
    white, black = float(g[m, m].mean()), float(g[m, c + c // 4:c + 3 * c // 4].mean())
    if white - black < 100:
        return None
    mid = (white + black) / 2
    n = 0
    for b in range(CODE_BITS):
        x = (b + 2) * c
        if float(g[m, x + c // 4:x + 3 * c // 4].mean()) > mid:
            n |= 1 << b
    return n
