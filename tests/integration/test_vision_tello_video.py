"""End to end on loopback (issue 13 part 5): emulated Tellos stream their SITL camera view (sitl/camera.py) as
H.264 over UDP (the emulator's frame-source hook), djitellopy's own reader decodes it (PyAV), TelloVideoSource
turns its RGB into BGR, and each drone's RangingWorker ranges the target cube; the stamps, less the default video
latency, fall on the frames' capture times. Two drones at once, each on its
own address and video port, each seeing the cube at its own distance."""

from __future__ import annotations

import pytest

pytest.importorskip("av")
pytest.importorskip("djitellopy")

from groundstation.app.bench_vision import emulator_path


@pytest.mark.slow
def test_two_emulated_tellos_video_is_decoded_and_ranged() -> None:
    r = emulator_path(drones=2, fps=15, seconds=3.0, first_ip=60, distances_m=(2.0, 3.5), warmup_s=1.0)
    for d in r["per_drone"]:
        assert d["sent"] > 20, d
        assert d["ranged"] >= 10, d  # frames after the warm-up with a range
        # H.264 at 2 Mbit/s costs little: each drone's own distance within 2 % + 2 cm
        assert d["err_max_m"] <= 0.02 * d["distance_m"] + 0.02, d
        # the lag is real and bounded: capture -> arrival in TelloVideoSource
        assert 0.0 < d["lag_p50_ms"] < 1000.0, d
        assert d["range_p50_ms"] >= d["lag_p50_ms"], d
        # the default compensation (one frame interval + 20 ms) puts the stamps on the capture times
        assert abs(d["stamp_err_p50_ms"]) < 30.0, d
