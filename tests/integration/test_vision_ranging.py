"""Marker ranging on frames rendered by the SITL camera: accuracy at known distances and angles, and the
frames that must give no range or a flagged one (issue 13's tests). Real OpenCV detection and solvePnP."""

from __future__ import annotations

import math

import numpy as np
import pytest

from groundstation.sitl.camera import BodyPose, ImageEffects, Renderer
from groundstation.vision.camera_model import tello_nominal
from groundstation.vision.markers import MarkerLayout, cube_body, default_layout
from groundstation.vision.ranging import FrameResult, MarkerRanger, RangeGate, RangingOptions

LAYOUT = default_layout()
BODY = LAYOUT.bodies[0]
CENTRE = (0.0, 0.0, BODY.centre_height_m)
K = tello_nominal()


def view(distance_m: float, around_deg: float, bearing_deg: float = 0.0, dz_m: float = 0.0
         ) -> tuple[tuple[float, float, float], float, float]:
    """A camera ``distance_m`` (horizontal) from the target's centre, at ``around_deg`` around it (0: on its -x
    side), ``dz_m`` above it, turned so the target is ``bearing_deg`` left of the image centre. Returns the
    camera position, its yaw and the true horizontal range."""
    a = math.radians(around_deg)
    cam = (CENTRE[0] - distance_m * math.cos(a), CENTRE[1] - distance_m * math.sin(a), CENTRE[2] + dz_m)
    yaw = a - math.radians(bearing_deg)
    return cam, yaw, distance_m


def rng_of(res: FrameResult) -> float | None:
    r = res.range_to("target")
    return None if r is None else r.range_m


@pytest.fixture(scope="module")
def ranger() -> MarkerRanger:
    return MarkerRanger(LAYOUT, K)


# distances 0.5..6 m, all around the cube (0 deg: square on a face; 45: two faces at 45; 70/110: one at 20),
# the target off the image centre and the camera above or below it; mild noise and blur as a real camera has
CASES = [(d, a, b, dz) for d in (0.5, 1.0, 2.0, 3.5, 5.0, 6.0)
         for a, b, dz in ((0.0, 0.0, 0.0), (45.0, 12.0, 0.2), (70.0, -20.0, -0.3), (110.0, 25.0, 0.1))]


@pytest.mark.parametrize(("distance_m", "around_deg", "bearing_deg", "dz_m"), CASES)
def test_range_error_within_2_percent_plus_2_cm(ranger: MarkerRanger, distance_m: float, around_deg: float,
                                                bearing_deg: float, dz_m: float) -> None:
    if distance_m <= 1.0:  # near the target its markers fill the image: keep them in it
        bearing_deg *= 0.3 if distance_m < 1.0 else 0.6
        dz_m *= 0.0 if distance_m < 1.0 else 0.5
    cam, yaw, truth = view(distance_m, around_deg, bearing_deg, dz_m)
    r = Renderer(effects=ImageEffects(noise_sigma=2.0, blur_sigma_px=0.6), seed=int(distance_m * 100 + around_deg))
    res = ranger.process(r.render(cam, yaw, [BodyPose(BODY, CENTRE)]), 12.5)
    tr = res.range_to("target")
    assert tr is not None, res.rejections
    assert res.t_capture_s == 12.5
    assert abs(tr.range_m - truth) <= 0.02 * truth + 0.02, (tr, truth)
    assert abs(tr.slant_m - math.hypot(truth, dz_m)) <= 0.02 * truth + 0.02
    assert 0 < tr.sigma_m < 0.2
    assert "blurred" not in tr.flags


def test_two_faces_are_fused_and_sigma_grows_with_distance_and_angle(ranger: MarkerRanger) -> None:
    r = Renderer()
    res = ranger.process(r.render(*view(2.0, 45.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0)
    tr = res.range_to("target")
    assert tr is not None and sorted(tr.marker_ids) == [2, 3]
    face = {f.marker_id: f for f in res.faces}
    assert set(face) == {2, 3}
    sig = []
    for d in (1.0, 3.0, 6.0):
        tr = ranger.process(r.render(*view(d, 0.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0).range_to("target")
        assert tr is not None
        sig.append(tr.sigma_m)
    assert sig[0] < sig[1] < sig[2]
    oblique = ranger.process(r.render(*view(3.0, 55.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0).faces
    squarer, steeper = sorted(oblique, key=lambda f: f.view_angle_rad)
    assert math.degrees(steeper.view_angle_rad) == pytest.approx(55.0, abs=3.0)
    assert steeper.sigma_m > squarer.sigma_m > sig[1]


def test_no_marker_gives_no_range(ranger: MarkerRanger) -> None:
    r = Renderer()
    cam, yaw, _ = view(2.0, 0.0)
    res = ranger.process(r.render(cam, yaw + math.pi, [BodyPose(BODY, CENTRE)]), 0.0)  # looking away
    assert res.ranges == () and res.detected == 0
    res = ranger.process(r.render(cam, yaw, []), 0.0)  # nothing there
    assert res.ranges == () and res.detected == 0


def test_a_wrong_id_gives_no_range(ranger: MarkerRanger) -> None:
    stranger = cube_body("target", 0.28, 0.20, (20, 21, 22, 23), 24)
    r = Renderer()
    res = ranger.process(r.render(*view(2.0, 45.0)[:2], [BodyPose(stranger, CENTRE)]), 0.0)
    assert res.detected == 2
    assert res.ranges == ()
    assert sorted((x.marker_id, x.reason) for x in res.rejections) == [(22, "unknown_id"), (23, "unknown_id")]


def test_a_marker_cut_by_the_frame_edge_gives_no_range(ranger: MarkerRanger) -> None:
    r = Renderer()
    cam, yaw, _ = view(1.5, 0.0)
    # turn until the marker straddles the right edge, in small steps; every frame: no range or a range from a
    # marker wholly inside the image, never one from a cut marker
    cut_seen = 0
    for deg in np.arange(28.0, 40.0, 0.5):
        res = ranger.process(r.render(cam, yaw + math.radians(deg), [BodyPose(BODY, CENTRE)]), 0.0)
        for f in res.faces:
            assert f.marker_id == 2
        if res.ranges:
            # the marker used is inside the image by the margin: its range is right
            assert abs(res.ranges[0].range_m - 1.5) < 0.05
        else:
            cut_seen += 1
        assert all(x.reason in ("cut_by_edge",) for x in res.rejections), res.rejections
    assert cut_seen >= 5
    # one that the detector still finds against the edge is rejected by name
    rej = [x for deg in np.arange(28.0, 40.0, 0.25)
           for x in ranger.process(r.render(cam, yaw + math.radians(deg), [BodyPose(BODY, CENTRE)]), 0.0).rejections]
    strict = MarkerRanger(LAYOUT, K, RangingOptions(edge_margin_px=40.0))
    res = strict.process(r.render(cam, yaw + math.radians(30.0), [BodyPose(BODY, CENTRE)]), 0.0)
    assert res.ranges == () and [x.reason for x in res.rejections] == ["cut_by_edge"]
    assert all(x.reason == "cut_by_edge" for x in rej)


@pytest.mark.parametrize("blur_px", [2.0, 3.0, 6.0])
def test_a_blurred_frame_gives_no_range_or_a_flagged_one(ranger: MarkerRanger, blur_px: float) -> None:
    r = Renderer(effects=ImageEffects(blur_sigma_px=blur_px, noise_sigma=1.0))
    sharp = ranger.process(Renderer().render(*view(2.0, 0.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0).range_to("target")
    assert sharp is not None and sharp.flags == ()
    flagged = 0
    for d in (1.0, 2.0, 4.0):
        res = ranger.process(r.render(*view(d, 0.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0)
        tr = res.range_to("target")
        if tr is not None:
            assert "blurred" in tr.flags, (d, tr)
            assert tr.sigma_m > sharp.sigma_m
            assert abs(tr.range_m - d) <= 0.02 * d + 0.04  # still a fair range, with a larger sigma
            flagged += 1
        else:
            assert res.detected == 0 or {x.reason for x in res.rejections} == {"blurred"}, res.rejections
    if blur_px <= 2.0:
        assert flagged >= 2  # a moderate blur is flagged, not thrown away
    else:
        assert flagged == 0  # a heavy one gives nothing


def test_exposure_changes_keep_the_range(ranger: MarkerRanger) -> None:
    for gain, gamma in ((0.45, 1.0), (1.3, 1.0), (1.0, 2.0)):
        r = Renderer(effects=ImageEffects(gain=gain, gamma=gamma, noise_sigma=2.0))
        tr = ranger.process(r.render(*view(3.0, 20.0)[:2], [BodyPose(BODY, CENTRE)]), 0.0).range_to("target")
        assert tr is not None and abs(tr.range_m - 3.0) <= 0.08


def test_two_targets_each_get_their_range(ranger: MarkerRanger) -> None:
    bravo = cube_body("bravo", 0.28, 0.20, (10, 11, 12, 13))
    layout = MarkerLayout("DICT_4X4_50", (BODY, bravo))
    rg = MarkerRanger(layout, K)
    cam, yaw, _ = view(3.0, 0.0)
    res = rg.process(Renderer().render(cam, yaw, [BodyPose(BODY, CENTRE), BodyPose(bravo, (1.0, 1.5, 1.0))]), 0.0)
    a, b = res.range_to("target"), res.range_to("bravo")
    assert a is not None and b is not None
    assert a.range_m == pytest.approx(3.0, abs=0.08)
    assert b.range_m == pytest.approx(math.hypot(4.0, 1.5), abs=0.1)


def test_the_gate_rejects_a_jump_until_it_persists() -> None:
    g = RangeGate(max_rate_mps=2.0, k_sigma=3.0, margin_m=0.05, reacquire=3)
    assert g.check("t", 0.0, 2.0, 0.02)
    assert g.check("t", 0.1, 2.1, 0.02)  # 1 m/s: fine
    assert not g.check("t", 0.2, 3.5, 0.02)  # 14 m/s: a jump
    assert g.check("t", 0.3, 2.15, 0.02)  # back to the track
    assert not g.check("t", 0.4, 4.0, 0.02)
    assert not g.check("t", 0.5, 4.0, 0.02)
    assert g.check("t", 0.6, 4.0, 0.02)  # three agreeing frames: the new value is the track
    assert g.check("t", 5.0, 1.0, 0.02)  # after a long gap nothing is known: accepted


def test_lens_distortion_is_rendered_and_ranged_through() -> None:
    """A barrel lens (rendered through its distortion): ranged within the bound with its distortion known, and
    visibly wrong off-centre when the distortion is ignored."""
    from groundstation.vision.camera_model import CameraIntrinsics

    lens = CameraIntrinsics(700.0, 700.0, 480.0, 360.0, 960, 720, (-0.3, 0.1, 0.0, 0.0, 0.0))
    r = Renderer(intrinsics=lens, effects=ImageEffects(noise_sigma=2.0))
    knows = MarkerRanger(LAYOUT, lens)
    ignores = MarkerRanger(LAYOUT, CameraIntrinsics(700.0, 700.0, 480.0, 360.0, 960, 720))
    worst_ignored = 0.0
    for d, bearing in ((1.5, 0.0), (1.5, 20.0), (3.0, 25.0), (5.0, 20.0)):
        cam, yaw, truth = view(d, 0.0, bearing)
        img = r.render(cam, yaw, [BodyPose(BODY, CENTRE)])
        tr = knows.process(img, 0.0).range_to("target")
        assert tr is not None and abs(tr.range_m - truth) <= 0.02 * truth + 0.02, (d, bearing, tr)
        naive = ignores.process(img, 0.0).range_to("target")
        if naive is not None:
            worst_ignored = max(worst_ignored, abs(naive.range_m - truth) / (0.02 * truth + 0.02))
    assert worst_ignored > 1.0  # the distortion matters: ignoring it breaks the bound off-centre
