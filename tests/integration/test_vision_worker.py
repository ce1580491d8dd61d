"""The ranging worker (groundstation.vision.worker) and the frame sources: newest frame only, capture times kept,
a bad frame does not stop it; a folder and a video file read as BGR with their times."""

from __future__ import annotations

import math
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from groundstation.sitl.camera import BodyPose, Renderer
from groundstation.vision.camera_model import tello_nominal
from groundstation.vision.markers import default_layout
from groundstation.vision.ranging import FrameResult, MarkerRanger, RangeGate
from groundstation.vision.sources import FrameSourceError, ImageFolderSource, VideoCaptureSource, open_source
from groundstation.vision.worker import RangingWorker, pipeline

LAYOUT = default_layout()
BODY = LAYOUT.bodies[0]
K = tello_nominal()


def frame_at(distance_m: float, r: Renderer | None = None) -> np.ndarray:
    return (r or Renderer()).render((-distance_m, 0.0, 1.0), 0.0, [BodyPose(BODY, (0.0, 0.0, 1.0))])


@pytest.fixture(scope="module")
def frames() -> list[tuple[float, np.ndarray]]:
    r = Renderer()
    return [(d, frame_at(d, r)) for d in np.linspace(1.0, 3.0, 12)]


def test_the_worker_drops_old_frames_and_keeps_capture_times(frames: list[tuple[float, np.ndarray]]) -> None:
    ranger = MarkerRanger(LAYOUT, K)
    results: list[FrameResult] = []
    gate_open = threading.Event()

    def slow(frame: np.ndarray, t: float) -> FrameResult:
        gate_open.wait(5.0)  # the first frame blocks until every frame has been submitted
        return ranger.process(frame, t)

    with RangingWorker(slow, results.append) as w:
        for i, (_, img) in enumerate(frames * 2):
            w.submit(img, 100.0 + i)
            if i == 0:
                time.sleep(0.05)  # let the worker take the first one
        gate_open.set()
        assert w.wait_idle(10.0)
    n = len(frames) * 2
    assert w.stats.submitted == n
    assert w.stats.processed == 2  # the first, then only the newest: the rest were dropped, never queued
    assert w.stats.dropped == n - 2
    assert [r.t_capture_s for r in results] == [100.0, 100.0 + n - 1]
    # each result is the range of its own frame
    dist = [d for d, _ in frames * 2]
    for r in results:
        tr = r.range_to("target")
        assert tr is not None
        assert tr.range_m == pytest.approx(dist[int(r.t_capture_s - 100.0)], abs=0.05)


def test_a_bad_frame_is_counted_and_the_worker_goes_on(frames: list[tuple[float, np.ndarray]]) -> None:
    ranger = MarkerRanger(LAYOUT, K)
    results: list[FrameResult] = []
    with RangingWorker(pipeline(ranger, RangeGate()), results.append) as w:
        w.submit(np.zeros((100, 100, 3), np.uint8), 1.0)  # not the calibrated size
        assert w.wait_idle(5.0)
        w.submit(frames[0][1], 2.0)
        assert w.wait_idle(5.0)
    assert w.stats.errors == 1 and w.stats.processed == 1
    assert [r.t_capture_s for r in results] == [2.0]


def test_feeding_from_a_folder_on_its_own_time_line(tmp_path: Path, frames: list[tuple[float, np.ndarray]]) -> None:
    for i, (_, img) in enumerate(frames):
        cv2.imwrite(str(tmp_path / f"f{i:02d}.png"), img)
    src = ImageFolderSource(tmp_path, fps=10.0)
    ranger = MarkerRanger(LAYOUT, K)
    results: list[FrameResult] = []
    w = RangingWorker(ranger.process, results.append).start()
    w.feed_from(src, stop_at_end=True)
    w.join(20.0)
    w.stop()
    assert src.ended
    assert 1 <= w.stats.processed <= len(frames)
    assert w.stats.processed + w.stats.dropped == len(frames)
    ts = [r.t_capture_s for r in results]
    assert ts == sorted(ts) and ts[-1] == pytest.approx((len(frames) - 1) / 10.0)
    for r in results:
        tr = r.range_to("target")
        assert tr is not None
        assert tr.range_m == pytest.approx(frames[round(r.t_capture_s * 10)][0], abs=0.05)


def test_folder_source_converts_to_bgr_and_names_a_bad_file(tmp_path: Path) -> None:
    grey = np.full((20, 30), 77, np.uint8)
    cv2.imwrite(str(tmp_path / "a.png"), grey)
    bgra = np.zeros((20, 30, 4), np.uint8)
    bgra[..., 0] = 200
    cv2.imwrite(str(tmp_path / "b.png"), bgra)
    (tmp_path / "c.png").write_bytes(b"not a png")
    clock = iter([5.0, 6.0, 7.0])
    src = ImageFolderSource(tmp_path, clock=lambda: next(clock))
    img, t = src.read()  # type: ignore[misc]
    assert img.shape == (20, 30, 3) and (img == 77).all() and t == 5.0
    img, t = src.read()  # type: ignore[misc]
    assert img.shape == (20, 30, 3) and (img[..., 0] == 200).all() and t == 6.0
    with pytest.raises(FrameSourceError, match=r"c.png: not an image"):
        src.read()
    assert src.read() is None and src.ended
    with pytest.raises(FrameSourceError, match="does not exist"):
        ImageFolderSource(tmp_path / "missing")
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FrameSourceError, match="has no images"):
        open_source(str(empty))


def test_a_video_file_through_videocapture(tmp_path: Path, frames: list[tuple[float, np.ndarray]]) -> None:
    path = tmp_path / "clip.avi"
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (960, 720))
    assert vw.isOpened()
    for _, img in frames[:5]:
        vw.write(img)
    vw.release()
    src = VideoCaptureSource(str(path), file_time=True)
    ranger = MarkerRanger(LAYOUT, K)
    got = []
    while (item := src.read()) is not None:
        img, t = item
        assert img.shape == (720, 960, 3)
        tr = ranger.process(img, t).range_to("target")
        assert tr is not None
        got.append((t, tr.range_m))
    src.close()
    assert len(got) == 5
    assert [t for t, _ in got] == pytest.approx([0.0, 0.1, 0.2, 0.3, 0.4], abs=1e-6)
    for (_, r), (d, _) in zip(got, frames[:5], strict=True):
        assert r == pytest.approx(d, abs=0.05)
    with pytest.raises(FrameSourceError, match="cannot open it"):
        VideoCaptureSource(str(tmp_path / "none.avi"))


def test_a_camera_view_of_the_sitl_world_is_a_frame_source() -> None:
    from groundstation.core.target import TargetParams
    from groundstation.sitl.camera import CameraView
    from groundstation.sitl.world import SimVehicle, SimWorld

    veh = SimVehicle("a1", np.array([-2.0, -2.0, 1.0]), yaw_rad=math.pi / 4)
    world = SimWorld(0.1, {"a1": veh}, {"target": TargetParams()}, seed=1)
    view = CameraView.of_world(world, "a1", LAYOUT)
    img = view.frame(0.0)
    assert img.shape == (720, 960, 3) and img.dtype == np.uint8
    tpos = world.targets["target"].position_m
    truth = float(np.hypot(*(veh.position_m[:2] - tpos)))
    tr = MarkerRanger(LAYOUT, K).process(img, 0.0).range_to("target")
    assert tr is not None and abs(tr.range_m - truth) <= 0.02 * truth + 0.02


def test_start_ranging_delivers_each_range_with_its_capture_time(tmp_path: Path,
                                                                 frames: list[tuple[float, np.ndarray]]) -> None:
    from groundstation.vision.worker import start_ranging

    for i, (_, img) in enumerate(frames[:4]):
        cv2.imwrite(str(tmp_path / f"f{i}.png"), img)
    got: list[tuple[float, float]] = []
    done = threading.Event()

    def on_range(t: float, r: object) -> None:
        got.append((t, r.range_m))  # type: ignore[attr-defined]
        if len(got) >= 1 and t == pytest.approx(0.3):
            done.set()

    class Paced(ImageFolderSource):
        def read(self, timeout_s: float = 1.0) -> tuple[np.ndarray, float] | None:
            time.sleep(0.05)  # a live source's pace
            return super().read(timeout_s)

    w = start_ranging(Paced(tmp_path, fps=10.0), MarkerRanger(LAYOUT, K), on_range, RangeGate())
    assert done.wait(10.0)
    w.stop()
    ts = [t for t, _ in got]
    assert ts == sorted(ts) and ts[-1] == pytest.approx(0.3) and len(ts) >= 2  # (a loaded machine may drop one)
    for t, rng in got:
        assert rng == pytest.approx(frames[round(t * 10)][0], abs=0.05), t
