"""Camera calibration (groundstation.vision.calibration) on synthetic chessboard and ChArUco sets rendered with
the SITL camera's projection: the intrinsics used to render are recovered; bad sets are refused with a reason;
the intrinsics file round-trips; ``groundstation calibrate`` (its main) works on a folder of images."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundstation.app import calibrate as calibrate_cli
from groundstation.sitl.camera import ImageEffects, Renderer, board_views, chessboard_texture
from groundstation.vision.calibration import (
    CalibrationRefusedError,
    CharucoPattern,
    ChessboardPattern,
    IntrinsicsFileError,
    View,
    calibrate,
    find_views,
    read_intrinsics,
    write_intrinsics,
)
from groundstation.vision.camera_model import CameraIntrinsics

# a camera unlike the nominal Tello one, so that recovering it means something
TRUE = CameraIntrinsics(905.0, 903.0, 489.0, 352.0, 960, 720, source="test")
PATTERN = ChessboardPattern(9, 6, 0.04)
SQ = 0.04
BOARD_W, BOARD_H = 12 * SQ, 9 * SQ  # (9+1) + 2 margin squares by (6+1) + 2


@pytest.fixture(scope="module")
def chessboard_set() -> list[tuple[str, np.ndarray]]:
    r = Renderer(intrinsics=TRUE, effects=ImageEffects(noise_sigma=1.5), seed=5)
    return board_views(r, chessboard_texture(9, 6), BOARD_W, BOARD_H, 14, seed=11, distance_m=(0.7, 1.2))


@pytest.fixture(scope="module")
def views(chessboard_set: list[tuple[str, np.ndarray]]) -> list[View]:
    return find_views(chessboard_set, PATTERN)


def test_calibration_recovers_the_rendering_intrinsics(views: list[View]) -> None:
    assert len(views) >= 12
    res = calibrate(views, PATTERN)
    k = res.intrinsics
    assert k.fx_px == pytest.approx(TRUE.fx_px, rel=0.005)
    assert k.fy_px == pytest.approx(TRUE.fy_px, rel=0.005)
    assert k.cx_px == pytest.approx(TRUE.cx_px, abs=3.0)
    assert k.cy_px == pytest.approx(TRUE.cy_px, abs=3.0)
    assert max(abs(d) for d in k.dist) < 0.02
    assert res.rms_px < 0.3
    assert (k.width_px, k.height_px) == (960, 720)


def test_bad_sets_are_refused_with_a_reason(views: list[View]) -> None:
    with pytest.raises(CalibrationRefusedError, match="too_few_views") as e:
        calibrate(views[:5], PATTERN)
    assert e.value.reason == "too_few_views" and "found in 5 image(s)" in str(e.value)
    # every view in the middle of the image: poor coverage
    r = Renderer(intrinsics=TRUE, seed=1)
    central = board_views(r, chessboard_texture(9, 6), BOARD_W, BOARD_H, 8, seed=3, distance_m=(1.4, 1.6),
                          spread=0.05)
    cviews = find_views(central, PATTERN)
    with pytest.raises(CalibrationRefusedError) as e:
        calibrate(cviews, PATTERN, min_views=8)
    assert e.value.reason == "poor_coverage"
    # a view whose corners are mismatched (shuffled): high RMS, and the worst view is named
    bad = list(views)
    shuffled = bad[0].image_points[np.random.default_rng(0).permutation(len(bad[0].image_points))]
    bad[0] = type(bad[0])(bad[0].name, bad[0].object_points, shuffled, bad[0].size)
    with pytest.raises(CalibrationRefusedError) as e:
        calibrate(bad, PATTERN)
    assert e.value.reason == "high_rms" and bad[0].name in str(e.value)
    # all views facing the camera squarely
    flat = board_views(r, chessboard_texture(9, 6), BOARD_W, BOARD_H, 8, seed=4, tilt_deg=(0.0, 3.0))
    with pytest.raises(CalibrationRefusedError) as e:
        calibrate(find_views(flat, PATTERN), PATTERN, min_views=5, min_coverage=0.3)
    assert e.value.reason == "no_tilt"


def test_charuco_calibration() -> None:
    pat = CharucoPattern(7, 5, 0.04, 0.03, "DICT_4X4_50")
    board = pat.board()
    tex = board.generateImage((7 * 80 + 160, 5 * 80 + 160), marginSize=80, borderBits=1)
    tex = np.where(tex > 127, 240, 20).astype(np.uint8)
    r = Renderer(intrinsics=TRUE, effects=ImageEffects(noise_sigma=1.0), seed=2)
    imgs = board_views(r, tex, 9 * 0.04, 7 * 0.04, 12, seed=8, distance_m=(0.5, 0.9))
    views = find_views(imgs, pat)
    assert len(views) >= 10
    res = calibrate(views, pat)
    assert res.intrinsics.fx_px == pytest.approx(TRUE.fx_px, rel=0.01)
    assert res.intrinsics.cx_px == pytest.approx(TRUE.cx_px, abs=5.0)


def test_the_intrinsics_file_round_trips_and_bad_files_are_named(tmp_path: Path) -> None:
    k = CameraIntrinsics(900.5, 901.0, 480.2, 360.1, 960, 720, (0.1, -0.2, 0.001, 0.002, 0.0), 0.21, "cal",
                         {"views": 20})
    p = tmp_path / "cam.json"
    write_intrinsics(p, k)
    back = read_intrinsics(p)
    assert back == k and back.extra["views"] == 20
    d = json.loads(p.read_text())
    d["camera_matrix"] = [[1, 2], [3, 4]]
    p.write_text(json.dumps(d))
    with pytest.raises(IntrinsicsFileError, match=r"cam.json.*camera_matrix: must be a 3x3"):
        read_intrinsics(p)
    p.write_text("{")
    with pytest.raises(IntrinsicsFileError, match="is not JSON"):
        read_intrinsics(p)
    with pytest.raises(IntrinsicsFileError, match="does not exist"):
        read_intrinsics(tmp_path / "none.json")
    # OpenCV's own YAML
    y = tmp_path / "cam.yaml"
    fs = cv2.FileStorage(str(y), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 960)
    fs.write("image_height", 720)
    fs.write("camera_matrix", k.matrix)
    fs.write("distortion_coefficients", np.array(k.dist).reshape(1, 5))
    fs.release()
    ky = read_intrinsics(y)
    assert ky.matrix == pytest.approx(k.matrix) and ky.dist == pytest.approx(k.dist)


def test_the_calibrate_command_writes_the_file_and_refuses_a_bad_folder(
        tmp_path: Path, chessboard_set: list[tuple[str, np.ndarray]], capsys: pytest.CaptureFixture[str]) -> None:
    folder = tmp_path / "shots"
    folder.mkdir()
    for name, img in chessboard_set:
        cv2.imwrite(str(folder / f"{name}.png"), img)
    parser = argparse.ArgumentParser()
    sub = parser.add_subparsers(dest="command")
    calibrate_cli.add_parser(sub)
    out = tmp_path / "tello.json"
    args = parser.parse_args(["calibrate", "--images", str(folder), "--cols", "9", "--rows", "6",
                              "--square-m", "0.04", "--out", str(out)])
    assert calibrate_cli.main(args) == 0
    k = read_intrinsics(out)
    assert k.fx_px == pytest.approx(TRUE.fx_px, rel=0.01)
    err = capsys.readouterr().err
    assert "view000.png" in err and "found" in err
    # a folder with too few views: refused, exit 2, the reason on stderr, no file
    few = tmp_path / "few"
    few.mkdir()
    for name, img in chessboard_set[:4]:
        cv2.imwrite(str(few / f"{name}.png"), img)
    out2 = tmp_path / "none.json"
    args = parser.parse_args(["calibrate", "--images", str(few), "--cols", "9", "--rows", "6", "--out", str(out2)])
    assert calibrate_cli.main(args) == 2
    assert "too_few_views" in capsys.readouterr().err and not out2.exists()
    args = parser.parse_args(["calibrate", "--images", str(tmp_path / "nothing"), "--out", str(out2)])
    assert calibrate_cli.main(args) == 2
    assert "does not exist" in capsys.readouterr().err


def test_the_calibrate_command_on_a_live_source(tmp_path: Path, chessboard_set: list[tuple[str, np.ndarray]],
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """--source: any VideoCapture source (here a video file standing for a camera), one view per --every-s."""
    clip = tmp_path / "cam.avi"
    vw = cv2.VideoWriter(str(clip), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (960, 720))
    for _, img in chessboard_set:
        vw.write(img)
    vw.release()
    parser = argparse.ArgumentParser()
    calibrate_cli.add_parser(parser.add_subparsers(dest="command"))
    out = tmp_path / "live.json"
    args = parser.parse_args(["calibrate", "--source", str(clip), "--cols", "9", "--rows", "6", "--square-m", "0.04",
                              "--every-s", "0", "--views", "12", "--out", str(out)])
    assert calibrate_cli.main(args) == 0, capsys.readouterr().err
    assert read_intrinsics(out).fx_px == pytest.approx(TRUE.fx_px, rel=0.01)
    assert "frame00001: found (1 views)" in capsys.readouterr().err


def test_calibration_recovers_lens_distortion() -> None:
    """A barrel lens rendered through its distortion; ChArUco (found even when partly out of the picture, so the
    views reach the corners where the distortion is) recovers k1 and k2."""
    lens = CameraIntrinsics(700.0, 702.0, 476.0, 365.0, 960, 720, (-0.2, 0.06, 0.0, 0.0, 0.0))
    pat = CharucoPattern(7, 5, 0.04, 0.03, "DICT_4X4_50")
    tex = pat.board().generateImage((7 * 80 + 160, 5 * 80 + 160), marginSize=80, borderBits=1)
    tex = np.where(tex > 127, 240, 20).astype(np.uint8)
    r = Renderer(intrinsics=lens, effects=ImageEffects(noise_sigma=1.0), seed=9)
    imgs = board_views(r, tex, 9 * 0.04, 7 * 0.04, 16, seed=21, distance_m=(0.45, 0.7), spread=0.9)
    views = find_views(imgs, pat)
    res = calibrate(views, pat)
    k = res.intrinsics
    assert k.fx_px == pytest.approx(lens.fx_px, rel=0.01) and k.fy_px == pytest.approx(lens.fy_px, rel=0.01)
    assert k.dist[0] == pytest.approx(-0.2, abs=0.03) and k.dist[1] == pytest.approx(0.06, abs=0.05)
    assert res.rms_px < 0.5
