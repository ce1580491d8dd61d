"""The SITL camera (sitl/camera.py): markers drawn where the pinhole model projects them, back faces culled,
nearer bodies hiding farther ones, the image effects, and the frame-source contract (BGR 720x960x3)."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from groundstation.sitl.camera import BodyPose, CameraView, ImageEffects, Renderer, camera_rotation
from groundstation.sitl.world import SimVehicle
from groundstation.vision.camera_model import tello_nominal
from groundstation.vision.edges import refine_corners
from groundstation.vision.markers import cube_body, default_layout, marker_corners_face

LAYOUT = default_layout()
BODY = LAYOUT.bodies[0]
CENTRE = np.array([0.0, 0.0, 1.0])
K = tello_nominal()
DET = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_50),
                              cv2.aruco.DetectorParameters())


def truth_corners(marker_id: int, cam: np.ndarray, yaw: float) -> np.ndarray:
    face = next(f for f in BODY.faces if f.marker_id == marker_id)
    world = marker_corners_face(face.marker_length_m) @ face.rotation.T + face.position_m + CENTRE
    uv, _ = K.project((world - cam) @ camera_rotation(yaw))
    return uv


@pytest.mark.parametrize(("distance_m", "around_deg"), [(0.8, 0.0), (2.0, 30.0), (4.0, 50.0), (6.0, 10.0)])
def test_markers_are_drawn_where_the_pinhole_projects_them(distance_m: float, around_deg: float) -> None:
    a = math.radians(around_deg)
    cam = CENTRE - distance_m * np.array([math.cos(a), math.sin(a), 0.0])
    img = Renderer().render(cam, a, [BodyPose(BODY, tuple(CENTRE))])
    assert img.shape == (720, 960, 3) and img.dtype == np.uint8
    gray = img[..., 0]
    corners, ids, _ = DET.detectMarkers(gray)
    ids = [int(i) for i in np.asarray(ids).ravel()]
    assert 2 in ids
    for c, i in zip(corners, ids, strict=True):
        fit = refine_corners(gray, c.reshape(4, 2).astype(float))
        err = np.abs(fit.corners_px - truth_corners(i, cam, a)).max()
        face_angle = math.degrees(math.acos(abs(math.cos(a if i == 2 else math.pi / 2 - a))))
        assert err < (0.2 if face_angle < 45 else 0.8), (i, err)


def test_back_faces_are_culled_and_the_top_shows_from_above() -> None:
    r = Renderer()
    assert [q.corners_m.mean(axis=0)[0] for _, q in r.quads(np.array([-3.0, 0.0, 1.0]), [BodyPose(BODY, (0, 0, 1))])
            ] == pytest.approx([-0.14])
    above = r.quads(np.array([-2.0, -2.0, 3.0]), [BodyPose(BODY, (0, 0, 1))])
    normals = sorted(tuple(np.round(q.corners_m.mean(axis=0) - CENTRE, 2)) for _, q in above)
    assert normals == [(-0.14, 0.0, 0.0), (0.0, -0.14, 0.0), (0.0, 0.0, 0.14)]
    # a level camera 2 m above the cube would see it below its field of view: pitch it down
    r2 = Renderer(camera_pitch_rad=math.radians(30))
    img = r2.render((-2.0, -2.0, 3.0), math.pi / 4, [BodyPose(BODY, (0, 0, 1))])
    _, ids, _ = DET.detectMarkers(img[..., 0])
    assert sorted(int(i) for i in np.asarray(ids).ravel()) == [2, 3, 4]


def test_a_nearer_body_hides_a_farther_one() -> None:
    other = cube_body("bravo", 0.28, 0.20, (10, 11, 12, 13))
    r = Renderer()
    cam = (-3.0, 0.0, 1.0)
    both = r.render(cam, 0.0, [BodyPose(other, (0.0, 0.0, 1.0)), BodyPose(BODY, (-1.5, 0.0, 1.0))])
    _, ids, _ = DET.detectMarkers(both[..., 0])
    assert [int(i) for i in np.asarray(ids).ravel()] == [2]  # bravo's face 12 is behind the near cube
    alone = r.render(cam, 0.0, [BodyPose(other, (0.0, 0.0, 1.0))])
    _, ids, _ = DET.detectMarkers(alone[..., 0])
    assert [int(i) for i in np.asarray(ids).ravel()] == [12]


def test_nothing_is_drawn_behind_the_camera() -> None:
    r = Renderer()
    img = r.render((1.0, 0.0, 1.0), 0.0, [BodyPose(BODY, (0.0, 0.0, 1.0))])  # the cube is behind
    assert (img == r.render((1.0, 0.0, 1.0), 0.0, [])).all()


def test_effects_are_seeded_and_do_what_they_say() -> None:
    scene = [BodyPose(BODY, (0.0, 0.0, 1.0))]
    cam = (-1.5, 0.0, 1.0)
    clean = Renderer().render(cam, 0.0, scene)[..., 0].astype(float)
    noisy = ImageEffects(noise_sigma=5.0)
    a = Renderer(effects=noisy, seed=3).render(cam, 0.0, scene)[..., 0].astype(float)
    b = Renderer(effects=noisy, seed=3).render(cam, 0.0, scene)[..., 0].astype(float)
    c = Renderer(effects=noisy, seed=4).render(cam, 0.0, scene)[..., 0].astype(float)
    assert (a == b).all() and not (a == c).all()
    assert np.std(a - clean) == pytest.approx(5.0, rel=0.1)
    dark = Renderer(effects=ImageEffects(gain=0.5)).render(cam, 0.0, scene)[..., 0].astype(float)
    assert dark.mean() == pytest.approx(clean.mean() * 0.5, rel=0.02)
    blurred = Renderer(effects=ImageEffects(blur_sigma_px=3.0)).render(cam, 0.0, scene)[..., 0].astype(float)
    assert np.abs(np.diff(blurred, axis=1)).max() < 0.5 * np.abs(np.diff(clean, axis=1)).max()
    moved = Renderer(effects=ImageEffects(motion_blur_px=9.0)).render(cam, 0.0, scene)[..., 0].astype(float)
    assert np.abs(np.diff(moved, axis=1)).max() < 0.5 * np.abs(np.diff(clean, axis=1)).max()
    assert np.abs(np.diff(moved, axis=0)).max() > 0.8 * np.abs(np.diff(clean, axis=0)).max()  # horizontal only
    with pytest.raises(ValueError, match="gain"):
        ImageEffects(gain=0.0)


def test_a_vehicle_camera_follows_its_vehicle() -> None:
    veh = SimVehicle("a1", np.array([-2.0, 0.0, 1.0]), yaw_rad=0.0)
    view = CameraView.of_vehicle(veh, [BodyPose(BODY, (0.0, 0.0, 1.0))])
    first = view.frame(0.0)
    _, ids, _ = DET.detectMarkers(first[..., 0])
    assert [int(i) for i in np.asarray(ids).ravel()] == [2]
    veh.yaw_rad = math.pi  # turned away
    _, ids, _ = DET.detectMarkers(view.frame(1.0)[..., 0])
    assert ids is None or len(ids) == 0
