"""The emulator's video (issue 7's hook for issue 13): on ``streamon`` a drone given a frame source sends H.264
(PyAV) in UDP datagrams to its client's video port; djitellopy's own reader (``get_frame_read``, PyAV inside)
receives and decodes it on loopback; ``streamoff`` stops it; ``port`` moves it (SDK 3.0)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from contract.factories_tello import process_ports

from groundstation.sitl.tello_emulator import VIDEO_SIZE, TelloEmulator, TelloEmulatorOptions, free_udp_port
from groundstation.sitl.world import SimVehicle

pytest.importorskip("av")
dj = pytest.importorskip("djitellopy.tello")

IP = "127.0.0.9"
H, W = VIDEO_SIZE
SQUARE = 160


def square_x(now_s: float) -> int:
    """The moving square's left edge [px]: across the frame and back every 4 s."""
    return int((W - SQUARE) * abs(((now_s / 4.0) % 1.0) * 2.0 - 1.0))


_GRAD = np.zeros((H, W, 3), np.uint8)
_GRAD[:, :, 0] = np.linspace(0, 200, W, dtype=np.uint8)[None, :]        # blue grows to the right
_GRAD[:, :, 1] = np.linspace(0, 200, H, dtype=np.uint8)[:, None]        # green grows downwards
_GRAD[:, :, 2] = 40


def frame_source(now_s: float) -> np.ndarray:
    img = _GRAD.copy()
    x = square_x(now_s)
    img[280:280 + SQUARE, x:x + SQUARE] = 255
    return img


def test_djitellopy_decodes_the_emulators_h264_video_on_loopback() -> None:
    local, state = process_ports()
    if not dj.threads_initialized:
        dj.Tello.CONTROL_UDP_PORT, dj.Tello.STATE_UDP_PORT = local, state
    port, vport = free_udp_port(IP), free_udp_port()
    emu = TelloEmulator({"cam": (IP, SimVehicle("cam", np.array([0.0, 0.0, 0.0])))},
                        TelloEmulatorOptions(command_port=port, state_port=state, video_port=vport, video_fps=30),
                        frame_sources={"cam": frame_source})
    emu.start()
    t = dj.Tello(IP, vs_udp=vport)
    t.address = (IP, port)
    t.VS_UDP_IP = "127.0.0.1"  # djitellopy's reader binds 0.0.0.0 by default: loopback only here
    reader = None
    try:
        t.send_control_command("command")
        t.streamon()  # "streamon" -> ok, then the drone streams to 127.0.0.1:vport
        reader = t.get_frame_read()  # av.open(udp://@127.0.0.1:vport): probes the stream
        deadline = time.monotonic() + 15.0
        frame = None
        while time.monotonic() < deadline:
            f = reader.frame
            if f is not None and f.shape == (H, W, 3):
                frame = f.copy()
                break
            time.sleep(0.05)
        assert frame is not None, "no decoded frame"
        got_at = time.monotonic()
        bgr = frame[:, :, ::-1].astype(int)  # djitellopy gives RGB (PIL)
        # the gradient survives H.264: away from the square's band, within a few levels
        rows = np.r_[0:260, 460:H]
        assert np.abs(bgr[rows] - _GRAD[rows].astype(int)).mean() < 6.0
        # the square: a bright block in its band, where the source put it within the last second or so
        band = bgr[300:420, :, :].min(axis=2).mean(axis=0)
        cols = np.flatnonzero(band > 230)
        assert SQUARE - 20 <= len(cols) <= SQUARE + 20, len(cols)
        xs = [square_x(got_at - dt) for dt in np.arange(0.0, 1.5, 0.01)]
        assert min(abs(int(cols[0]) - x) for x in xs) <= 12, (cols[0], xs[:5])
        d = emu.drones["cam"]
        sent = d.video_frames_sent
        assert sent > 5
        t.streamoff()
        time.sleep(0.3)
        after = d.video_frames_sent
        time.sleep(0.5)
        assert d.video_frames_sent == after  # streamoff stopped it
    finally:
        if reader is not None:
            reader.stop()
        dj.drones.pop(IP, None)
        t.address = (f"retired-{id(t)}", 0)
        emu.close()


def test_a_frame_source_must_name_a_drone_and_fps_is_a_tellos() -> None:
    with pytest.raises(ValueError, match="video_fps must be one of"):
        TelloEmulatorOptions(video_fps=24)
    with pytest.raises(ValueError, match="frame_sources for drones that do not exist"):
        TelloEmulator({}, frame_sources={"x": frame_source})
