"""The marker body config and the camera model (pure numpy: groundstation.vision.markers, .camera_model)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.vision.camera_model import CameraIntrinsics, focal_from_diagonal_fov, tello_nominal
from groundstation.vision.markers import (
    MarkerConfigError,
    body_from_dict,
    default_layout,
    dictionary_info,
    layout_from_dict,
    marker_corners_face,
)

CUBE = {"target": "target", "shape": "cube", "size_m": 0.28, "marker_length_m": 0.20,
        "marker_ids": [0, 1, 2, 3], "top_marker_id": 4, "centre_height_m": 1.0}


def test_the_tello_nominal_focal_length_comes_from_the_82_6_deg_diagonal() -> None:
    k = tello_nominal()
    assert (k.width_px, k.height_px) == (960, 720)
    assert k.fx_px == pytest.approx(600 / math.tan(math.radians(41.3)))
    assert k.fx_px == pytest.approx(683.0, abs=0.1)
    assert k.diagonal_fov_deg == pytest.approx(82.6)
    assert focal_from_diagonal_fov(960, 720, 90.0) == pytest.approx(600.0)


def test_projection_is_a_pinhole_and_points_behind_give_nan() -> None:
    k = CameraIntrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    uv, z = k.project(np.array([[0.0, 0.0, 2.0], [0.2, -0.1, 1.0], [0.0, 0.0, -1.0]]))
    assert uv[0] == pytest.approx([320.0, 240.0])
    assert uv[1] == pytest.approx([420.0, 190.0])
    assert np.isnan(uv[2]).all() and z[2] == -1.0
    with pytest.raises(ValueError, match="fx_px"):
        CameraIntrinsics(0.0, 500.0, 320.0, 240.0, 640, 480)


def test_a_cube_puts_every_face_half_an_edge_in_front_of_the_centre() -> None:
    body = body_from_dict(CUBE, "ranging.bodies[0]")
    assert [f.marker_id for f in body.faces] == [0, 1, 2, 3, 4]
    for f in body.faces:
        assert f.centre_in_face_m() == pytest.approx([0.0, 0.0, -0.14], abs=1e-12)
        R = f.rotation
        assert R.T @ R == pytest.approx(np.eye(3), abs=1e-12)
        assert np.linalg.det(R) == pytest.approx(1.0)
        assert f.position_m @ f.normal == pytest.approx(0.14)
    # side face 0 looks along +x, its marker's right is +y (seen from outside), its up +z
    f0 = body.faces[0]
    assert f0.normal == pytest.approx([1, 0, 0], abs=1e-12)
    assert f0.rotation[:, 0] == pytest.approx([0, 1, 0], abs=1e-12)
    assert f0.rotation[:, 1] == pytest.approx([0, 0, 1], abs=1e-12)
    assert body.faces[4].normal == pytest.approx([0, 0, 1], abs=1e-12)


def test_marker_corners_are_in_aruco_order() -> None:
    c = marker_corners_face(0.2)
    assert c.tolist() == [[-0.1, 0.1, 0.0], [0.1, 0.1, 0.0], [0.1, -0.1, 0.0], [-0.1, -0.1, 0.0]]


def test_a_prism_and_explicit_faces() -> None:
    prism = body_from_dict({"target": "t", "shape": "prism", "sides": 6, "apothem_m": 0.2, "height_m": 0.3,
                            "marker_length_m": 0.15, "marker_ids": [5, 6, 7, 8, 9, 10]}, "b")
    assert len(prism.faces) == 6
    assert prism.faces[1].normal == pytest.approx([0.5, math.sqrt(3) / 2, 0.0])
    faces = body_from_dict({"target": "t", "shape": "faces", "marker_length_m": 0.1,
                            "faces": [{"marker_id": 7, "position_m": [0.0, 0.0, 0.5], "pitch_rad": math.pi / 2,
                                       "size_m": 0.2}]}, "b")
    assert faces.faces[0].normal == pytest.approx([0, 0, 1], abs=1e-12)


@pytest.mark.parametrize(("change", "message"), [
    ({"marker_ids": [0, 1, 2]}, r"ranging.bodies\[0\].marker_ids: a cube has 4 side faces"),
    ({"marker_ids": [0, 1, 2, 60]}, r"ranging.bodies\[0\].marker_ids\[3\]: must be a marker id 0..49"),
    ({"marker_ids": [0, 1, 2, 2]}, r"marker id 2 is on more than one face"),
    ({"size_m": 0.21}, r"ranging.bodies\[0\].size_m: 0.21 m leaves no quiet zone"),
    ({"marker_length_m": -1}, r"ranging.bodies\[0\].marker_length_m: must be a number"),
    ({"target": "a b"}, r"ranging.bodies\[0\].target: must be a target id"),
    ({"colour": "red"}, r"ranging.bodies\[0\].colour: unknown key"),
    ({"shape": "sphere"}, r"ranging.bodies\[0\].shape: must be 'cube', 'prism' or 'faces'"),
    ({"sides": 6}, r"ranging.bodies\[0\].sides: not a key of shape 'cube'"),
    ({"top_marker_id": True}, r"ranging.bodies\[0\].top_marker_id: must be a marker id"),
])
def test_a_bad_body_is_refused_naming_the_key(change: dict[str, object], message: str) -> None:
    with pytest.raises(MarkerConfigError, match=message):
        layout_from_dict({"dictionary": "DICT_4X4_50", "bodies": [{**CUBE, **change}]})


def test_a_layout_maps_marker_ids_to_targets_and_refuses_shared_ids() -> None:
    other = {**CUBE, "target": "bravo", "marker_ids": [10, 11, 12, 13], "top_marker_id": None}
    del other["top_marker_id"]
    layout = layout_from_dict({"dictionary": "DICT_4X4_50", "bodies": [CUBE, other]})
    found = layout.face_of(12)
    assert found is not None and found[0].target_id == "bravo" and found[1].marker_id == 12
    assert layout.face_of(20) is None
    assert layout.marker_ids == frozenset({0, 1, 2, 3, 4, 10, 11, 12, 13})
    with pytest.raises(MarkerConfigError, match=r"ranging.bodies\[1\]: marker id 3 is also on target 'target'"):
        layout_from_dict({"bodies": [CUBE, {**other, "marker_ids": [3, 11, 12, 13]}]})
    with pytest.raises(MarkerConfigError, match=r"ranging.dictionary: unknown ArUco dictionary 'DICT_9X9_50'"):
        layout_from_dict({"dictionary": "DICT_9X9_50", "bodies": [CUBE]})
    with pytest.raises(MarkerConfigError, match=r"ranging.bodies: at least one"):
        layout_from_dict({})
    with pytest.raises(MarkerConfigError, match=r"ranging.rate_hz: unknown key"):
        layout_from_dict({"bodies": [CUBE], "rate_hz": 5})
    assert layout_from_dict({"bodies": [CUBE], "rate_hz": 5}, extra_keys=frozenset({"rate_hz"})).bodies


def test_dictionary_sizes() -> None:
    assert dictionary_info("DICT_4X4_50") == (4, 50)
    assert dictionary_info("DICT_6X6_1000") == (6, 1000)
    assert dictionary_info("DICT_APRILTAG_36h11") == (6, 587)
    assert default_layout().bodies[0].faces[0].marker_length_m == 0.20


def test_the_ranging_table_is_validated_naming_the_key() -> None:
    from groundstation.vision.settings import ranging_from_dict

    s = ranging_from_dict({"bodies": [CUBE], "video_fps": 30, "max_view_angle_deg": 60, "intrinsics": "cam.json",
                           "video_latency_s": 0.2}, base_dir="/etc/gs")
    assert s.video_fps == 30 and s.options.max_view_angle_rad == pytest.approx(math.radians(60))
    assert s.intrinsics == "/etc/gs/cam.json" and s.video_latency_s == 0.2
    assert ranging_from_dict({"bodies": [CUBE]}).intrinsics == "nominal"
    for bad, msg in (({"video_fps": 24}, r"ranging.video_fps: must be one of the Tello's 5, 15, 30"),
                     ({"max_view_angle_deg": 120}, r"ranging.max_view_angle_deg: must be a number in \[1, 90\]"),
                     ({"blur_flag_px": 3.0}, r"ranging.blur_reject_px: must be >= blur_flag_px"),
                     ({"intrinsics": 3}, r"ranging.intrinsics: must be"),
                     ({"fps": 15}, r"ranging.fps: unknown key")):
        with pytest.raises(MarkerConfigError, match=msg):
            ranging_from_dict({"bodies": [CUBE], **bad})


def test_the_default_video_latency_is_one_frame_plus_decoding() -> None:
    from groundstation.vision.settings import ranging_from_dict

    assert ranging_from_dict({"bodies": [CUBE], "video_fps": 5}).video_latency_s == pytest.approx(0.22)
    assert ranging_from_dict({"bodies": [CUBE], "video_fps": 30}).video_latency_s == pytest.approx(1 / 30 + 0.02)
