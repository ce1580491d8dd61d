"""Benchmark: the camera ranging pipeline (issue 13): frames per second on one core, frame-to-range latency, and
the Tello video path end to end (emulator -> H.264 over UDP -> djitellopy's decoder -> ranging).

1. **pipeline**: ``MarkerRanger.process`` on 960x720 BGR frames rendered by the SITL camera (the default marker
   cube from 1 to 6 m, straight on and at 30 and 60 deg, mild noise; one frame in eight without a target), with
   OpenCV held to one thread (``cv2.setNumThreads(1)``): ms per frame (mean, p50, p95) and frames per second.
2. **worker latency**: frames submitted to a :class:`~groundstation.vision.worker.RangingWorker` at ``--rate``
   Hz; from submission (the capture stamp) to the result callback [ms], and the frames dropped.
3. **emulator path** (``--drones`` emulated Tellos, each streaming its SITL camera view at ``--fps``): per frame,
   the capture time is the frame source's call (its number painted in the corner, read back after decoding);
   **lag** is capture to the frame's arrival in :class:`~groundstation.vision.sources.TelloVideoSource`,
   **to range** is capture to the ranging result; frames sent / arrived / ranged per second; range error
   against the true distance. The lag is what ``TelloVideoSource(latency_s=...)`` compensates.

Everything stays on loopback (127.0.0.x). Run::

    .venv/bin/python -m groundstation.app.bench_vision
    .venv/bin/python -m groundstation.app.bench_vision --frames 100 --skip-emulator
    .venv/bin/python -m groundstation.app.bench_vision --drones 3 --fps 30 --seconds 8
"""

from __future__ import annotations

import argparse
import logging
import math
import statistics
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from groundstation.core.timealign import PoseHistory
from groundstation.sitl.camera import BodyPose, CameraView, ImageEffects, Renderer, read_frame_code, write_frame_code
from groundstation.vision.camera_model import tello_nominal
from groundstation.vision.markers import MarkerLayout, default_layout
from groundstation.vision.ranging import FrameResult, MarkerRanger
from groundstation.vision.settings import default_video_latency_s
from groundstation.vision.sources import TelloVideoSource
from groundstation.vision.worker import RangingWorker


def _pct(xs: list[float], q: float) -> float:
    if not xs:
        return math.nan
    s = sorted(xs)
    return s[min(len(s) - 1, max(0, round(q / 100 * (len(s) - 1))))]


def bench_frames(layout: MarkerLayout, seed: int = 0) -> list[np.ndarray]:
    """The pipeline benchmark's frames: the cube at 1..6 m, at 0 / 30 / 60 deg, noise 2, and some empty frames."""
    body = layout.bodies[0]
    r = Renderer(dictionary=layout.dictionary, effects=ImageEffects(noise_sigma=2.0, blur_sigma_px=0.5), seed=seed)
    out = []
    for d in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0):
        for a_deg in (0.0, 30.0, 60.0):
            a = math.radians(a_deg)
            out.append(r.render((-d * math.cos(a), -d * math.sin(a), 1.0), a, [BodyPose(body, (0.0, 0.0, 1.0))]))
            if len(out) % 8 == 7:
                out.append(r.render((-d, 0.0, 1.0), math.pi, [BodyPose(body, (0.0, 0.0, 1.0))]))  # looking away
    return out


def pipeline_speed(n_frames: int, threads: int = 1) -> dict[str, float]:
    """ms per frame of ``MarkerRanger.process`` over ``n_frames`` (cycling the bench frames)."""
    cv2.setNumThreads(threads)
    layout = default_layout()
    ranger = MarkerRanger(layout, tello_nominal())
    frames = bench_frames(layout)
    for f in frames[:3]:
        ranger.process(f, 0.0)  # warm-up
    times = []
    detect = []
    ranged = 0
    for i in range(n_frames):
        f = frames[i % len(frames)]
        t0 = time.perf_counter()
        res = ranger.process(f, 0.0)
        times.append(time.perf_counter() - t0)
        ranged += bool(res.ranges)
        g = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
        t0 = time.perf_counter()
        ranger.detector.detectMarkers(g)
        detect.append(time.perf_counter() - t0)
    mean = statistics.fmean(times)
    return {"frames": n_frames, "mean_ms": mean * 1e3, "p50_ms": _pct(times, 50) * 1e3,
            "p95_ms": _pct(times, 95) * 1e3, "fps": 1.0 / mean, "detect_ms": statistics.fmean(detect) * 1e3,
            "ranged_share": ranged / n_frames}


def accuracy(seed: int = 0, noise_sigma: float = 2.0, blur_sigma_px: float = 0.6) -> list[dict[str, float]]:
    """Range error of the default cube by distance, from views all around it (every 15 deg), the target up to 20 deg
    off the image centre and the camera up to 0.3 m above or below it, with noise and blur: per distance the
    share of views with a range, the mean and max |error| [m], the RMS of error / reported sigma."""
    layout = default_layout()
    body = layout.bodies[0]
    ranger = MarkerRanger(layout, tello_nominal())
    r = Renderer(dictionary=layout.dictionary, effects=ImageEffects(noise_sigma=noise_sigma,
                                                                   blur_sigma_px=blur_sigma_px), seed=seed)
    rng = np.random.default_rng(seed)
    rows = []
    for d in (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 6.0):
        errs, z, n = [], [], 0
        for around in range(0, 360, 15):
            a = math.radians(around + float(rng.uniform(-5, 5)))
            scale = min(1.0, (d - 0.3) / 1.2)  # near the cube it fills the view: keep it in
            bearing = math.radians(float(rng.uniform(-20, 20)) * scale)
            dz = float(rng.uniform(-0.3, 0.3)) * scale
            cam = (-d * math.cos(a), -d * math.sin(a), body.centre_height_m + dz)
            img = r.render(cam, a - bearing, [BodyPose(body, (0.0, 0.0, body.centre_height_m))])
            tr = ranger.process(img, 0.0).range_to(body.target_id)
            n += 1
            if tr is not None:
                errs.append(tr.range_m - d)
                z.append((tr.range_m - d) / tr.sigma_m)
        rows.append({"distance_m": d, "views": n, "ranged_share": len(errs) / n,
                     "mean_abs_err_m": statistics.fmean(abs(e) for e in errs) if errs else math.nan,
                     "max_abs_err_m": max((abs(e) for e in errs), default=math.nan),
                     "budget_m": 0.02 * d + 0.02,
                     "z_rms": math.sqrt(statistics.fmean(x * x for x in z)) if z else math.nan})
    return rows


def worker_latency(rate_hz: float, seconds: float) -> dict[str, float]:
    """Submission-to-result latency of the worker fed at ``rate_hz`` for ``seconds``."""
    layout = default_layout()
    ranger = MarkerRanger(layout, tello_nominal())
    frames = bench_frames(layout)
    lat: list[float] = []

    def done(res: FrameResult) -> None:
        lat.append(time.monotonic() - res.t_capture_s)

    w = RangingWorker(ranger.process, done).start()
    n = int(rate_hz * seconds)
    t_next = time.monotonic()
    for i in range(n):
        t_next += 1.0 / rate_hz
        w.submit(frames[i % len(frames)], time.monotonic())
        time.sleep(max(0.0, t_next - time.monotonic()))
    w.wait_idle(5.0)
    w.stop()
    return {"submitted": w.stats.submitted, "processed": w.stats.processed, "dropped": w.stats.dropped,
            "p50_ms": _pct(lat, 50) * 1e3, "p95_ms": _pct(lat, 95) * 1e3, "max_ms": max(lat, default=math.nan) * 1e3}


@dataclass
class _Drone:
    name: str
    ip: str
    distance_m: float
    vport: int
    captured: dict[int, float] = field(default_factory=dict)
    results: list[tuple[int | None, float, float, FrameResult]] = field(default_factory=list)
    """(frame number, the source's stamp (arrival less the compensation), result time, result)."""
    lock: threading.Lock = field(default_factory=threading.Lock)


def emulator_path(drones: int = 2, fps: int = 15, seconds: float = 5.0, first_ip: int = 40,
                  distances_m: tuple[float, ...] = (2.0, 3.0, 4.0, 2.5, 3.5, 1.5), warmup_s: float = 1.5,
                  latency_s: float | None = None, speed_mps: float = 0.0) -> dict[str, Any]:
    """Emulated Tellos stream their SITL camera views (H.264, UDP, loopback) to djitellopy's decoders, and each
    drone's frames are ranged by its own worker. Returns the figures (see the module docstring) per drone and
    pooled; lags and errors leave out the first ``warmup_s`` after a drone's first decoded frame (djitellopy's
    ``av.open`` probes about a second of stream before it decodes, and then delivers the backlog at once:
    ``startup_s`` is capture of the first frame sent to the arrival of the first decoded one). Drone ``i``
    answers on 127.0.0.``first_ip + i`` and sees the default cube ``distances_m[i]`` ahead. The sources stamp
    frames with ``latency_s`` subtracted (default: the config's default for ``fps``, 1/fps + 0.02 s);
    ``stamp_err`` is the stamp minus the true capture time (what the compensation leaves).

    ``speed_mps``: from the end of the warm-up each drone backs away from the cube at this speed; its odometry
    (the true position every 50 ms) goes into a :class:`~groundstation.core.timealign.PoseHistory`, as in the
    service, and each range is scored against the distance at its stamp (``paired_err``: what the estimator
    sees) and at its arrival (``arrival_err``: a range stamped when it arrived)."""
    import djitellopy.tello as dj

    dj.Tello.LOGGER.setLevel(logging.WARNING)
    from groundstation.sitl.tello_emulator import TelloEmulator, TelloEmulatorOptions, free_udp_port
    from groundstation.sitl.world import SimVehicle

    layout = default_layout()
    body = layout.bodies[0]
    K = tello_nominal()
    comp = default_video_latency_s(fps) if latency_s is None else latency_s
    if not dj.threads_initialized:
        dj.Tello.CONTROL_UDP_PORT, dj.Tello.STATE_UDP_PORT = free_udp_port(), free_udp_port()
    state_port = dj.Tello.STATE_UDP_PORT
    port = free_udp_port()
    ds = [_Drone(f"cam{i}", f"127.0.0.{first_ip + i}", distances_m[i % len(distances_m)], free_udp_port())
          for i in range(drones)]
    vehicles = {d.name: SimVehicle(d.name, np.array([-d.distance_m, 0.0, body.centre_height_m]), yaw_rad=0.0)
                for d in ds}

    t_move = [math.inf]

    def dist_at(d: _Drone, t_s: float) -> float:
        return d.distance_m + speed_mps * max(0.0, t_s - t_move[0])

    def source_of(d: _Drone) -> Any:
        view = CameraView.of_vehicle(vehicles[d.name], [BodyPose(body, (0.0, 0.0, body.centre_height_m))],
                                     Renderer(dictionary=layout.dictionary))
        counter = [0]

        def src(now_s: float) -> np.ndarray:
            n = counter[0]
            counter[0] += 1
            if speed_mps:
                vehicles[d.name].position_m = np.array([-dist_at(d, now_s), 0.0, body.centre_height_m])
            img = write_frame_code(view.frame(now_s), n)
            with d.lock:
                d.captured[n] = now_s
            return img

        return src

    # one emulator per drone, each with its own video port (all drones of one emulator stream to the same client
    # port until the SDK 3.0 `port` command moves them)
    emus = [TelloEmulator({d.name: (d.ip, vehicles[d.name])},
                          TelloEmulatorOptions(command_port=port, state_port=state_port, video_port=d.vport,
                                               video_fps=fps),
                          frame_sources={d.name: source_of(d)}) for d in ds]
    tellos: list[Any] = []
    readers: list[Any] = []
    workers: list[RangingWorker] = []
    try:
        for e in emus:
            e.start()
        for d in ds:
            t = dj.Tello(d.ip, vs_udp=d.vport)
            t.address = (d.ip, port)
            t.VS_UDP_IP = "127.0.0.1"  # loopback only
            tellos.append(t)
            t.send_control_command("command")
            t.streamon()
        # each reader's av.open probes its stream for a second or more: open them all at once
        with ThreadPoolExecutor(len(tellos)) as ex:
            readers.extend(ex.map(lambda t: t.get_frame_read(), tellos))
        for d, reader in zip(ds, readers, strict=True):
            ranger = MarkerRanger(layout, K)

            def proc(frame: np.ndarray, t_s: float, d: _Drone = d, ranger: MarkerRanger = ranger) -> FrameResult:
                n = read_frame_code(frame)
                res = ranger.process(frame, t_s)
                with d.lock:
                    d.results.append((n, t_s, time.monotonic(), res))
                return res

            w = RangingWorker(proc, lambda _r: None, name=f"ranging-{d.name}").start()
            w.feed_from(TelloVideoSource(reader, latency_s=comp, name=d.name))
            workers.append(w)
        t_move[0] = time.monotonic() + warmup_s
        time.sleep(seconds)
    finally:
        for w in workers:
            w.stop()
        for t in tellos:
            try:
                t.streamoff()  # while the emulator still answers (djitellopy's __del__ would send it later)
            except Exception:  # noqa: BLE001 - a drone that does not answer any more: nothing to stop
                t.stream_on = False
        for r in readers:
            r.stop()
        for t in tellos:
            dj.drones.pop(t.address[0], None)
            t.address = (f"retired-{id(t)}", 0)
        for e in emus:
            e.close()
    per: list[dict[str, Any]] = []
    pooled_lag, pooled_rng, pooled_err, pooled_stamp = [], [], [], []
    for d, w, e in zip(ds, workers, emus, strict=True):
        lag, to_rng, err, stamp_err, paired, arrival = [], [], [], [], [], []
        hist = PoseHistory(maxlen=100_000)
        t0 = min(d.captured.values(), default=0.0)
        for t in np.arange(t0, time.monotonic() + 0.5, 0.05):  # odometry at 20 Hz
            hist.add(float(t), -dist_at(d, float(t)), 0.0)
        first = min((t_s + comp for _, t_s, _, _ in d.results), default=math.inf)
        startup = first - min(d.captured.values(), default=math.nan)
        for n, t_s, t_done, res in d.results:
            t_seen = t_s + comp
            if n is None or n not in d.captured or t_seen < first + warmup_s:
                continue  # djitellopy's av.open probes the stream first: the first frames come late, at once
            cap = d.captured[n]
            lag.append(t_seen - cap)
            stamp_err.append(t_s - cap)
            to_rng.append(t_done - cap)
            tr = res.range_to(body.target_id)
            if tr is not None:
                err.append(tr.range_m - dist_at(d, cap))
                for t_pair, out in ((t_s, paired), (t_seen, arrival)):
                    at = hist.at(t_pair)
                    if at is not None:
                        out.append(abs(tr.range_m - math.hypot(*at)))
        sent = e.drones[d.name].video_frames_sent
        per.append({"drone": d.name, "distance_m": d.distance_m, "sent": sent, "startup_s": startup,
                    "arrived": w.stats.processed + w.stats.dropped, "ranged": len(err),
                    "dropped": w.stats.dropped, "lag_p50_ms": _pct(lag, 50) * 1e3, "lag_p95_ms": _pct(lag, 95) * 1e3,
                    "range_p50_ms": _pct(to_rng, 50) * 1e3, "range_p95_ms": _pct(to_rng, 95) * 1e3,
                    "stamp_err_p50_ms": _pct(stamp_err, 50) * 1e3,
                    "stamp_err_p95_abs_ms": _pct([abs(x) for x in stamp_err], 95) * 1e3,
                    "err_max_m": max((abs(x) for x in err), default=math.nan),
                    "err_mean_m": statistics.fmean(err) if err else math.nan,
                    "paired_err_p50_m": _pct(paired, 50), "arrival_err_p50_m": _pct(arrival, 50)})
        pooled_lag += lag
        pooled_rng += to_rng
        pooled_err += err
        pooled_stamp += stamp_err
    return {"drones": drones, "fps": fps, "seconds": seconds, "per_drone": per,
            "lag_p50_ms": _pct(pooled_lag, 50) * 1e3, "lag_p95_ms": _pct(pooled_lag, 95) * 1e3,
            "range_p50_ms": _pct(pooled_rng, 50) * 1e3, "range_p95_ms": _pct(pooled_rng, 95) * 1e3,
            "latency_s": comp, "stamp_err_p50_ms": _pct(pooled_stamp, 50) * 1e3,
            "stamp_err_p95_abs_ms": _pct([abs(x) for x in pooled_stamp], 95) * 1e3,
            "err_max_m": max((abs(x) for x in pooled_err), default=math.nan)}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=400, help="frames for the pipeline speed (default 400)")
    p.add_argument("--threads", type=int, default=1, help="OpenCV threads (default 1: one core)")
    p.add_argument("--rate", type=float, default=30.0, help="worker latency: submission rate [Hz] (default 30)")
    p.add_argument("--drones", type=int, default=2, help="emulator path: emulated Tellos (default 2)")
    p.add_argument("--fps", type=int, default=15, choices=(5, 15, 30), help="emulator path: video fps (default 15)")
    p.add_argument("--seconds", type=float, default=6.0, help="emulator path / worker: duration [s] (default 6)")
    p.add_argument("--skip-emulator", action="store_true", help="leave out the emulator path")
    p.add_argument("--speed", type=float, default=0.6,
                   help="emulator path: the drones back away from the cube at this speed [m/s] (default 0.6)")
    p.add_argument("--skip-accuracy", action="store_true", help="leave out the accuracy table")
    a = p.parse_args(argv)
    s = pipeline_speed(a.frames, a.threads)
    print(f"pipeline, 960x720, {a.threads} OpenCV thread(s), {s['frames']} frames ({s['ranged_share']:.0%} with a "
          f"range): {s['mean_ms']:.2f} ms/frame mean, p50 {s['p50_ms']:.2f}, p95 {s['p95_ms']:.2f} ms; "
          f"{s['fps']:.0f} frames/s (detection alone {s['detect_ms']:.2f} ms)")
    if not a.skip_accuracy:
        print("accuracy (default cube, 0.20 m DICT_4X4_50 markers, nominal Tello camera, noise 2, blur 0.6 px; "
              "24 views all around per distance):")
        print(f"  {'dist m':>6} {'ranged':>6} {'mean |err|':>10} {'max |err|':>9} {'2%+2cm':>7} {'err/sigma rms':>13}")
        for row in accuracy():
            print(f"  {row['distance_m']:6.1f} {row['ranged_share']:6.0%} {row['mean_abs_err_m']:9.4f}m "
                  f"{row['max_abs_err_m']:8.4f}m {row['budget_m']:6.3f}m {row['z_rms']:13.2f}")
    wl = worker_latency(a.rate, min(a.seconds, 4.0))
    print(f"worker at {a.rate:.0f} Hz: submitted {wl['submitted']}, processed {wl['processed']}, dropped "
          f"{wl['dropped']}; submission -> range p50 {wl['p50_ms']:.1f} ms, p95 {wl['p95_ms']:.1f} ms, "
          f"max {wl['max_ms']:.1f} ms")
    if not a.skip_emulator:
        e = emulator_path(a.drones, a.fps, a.seconds, speed_mps=a.speed)
        print(f"emulator path: {a.drones} Tello(s) at {a.fps} fps for {a.seconds:.0f} s (H.264 over UDP, "
              "djitellopy decode, ranging)")
        print(f"  {'drone':6} {'dist m':>6} {'start s':>7} {'sent':>5} {'arrived':>7} {'ranged':>6} {'lag p50':>8} "
              f"{'p95':>6} {'range p50':>9} {'p95':>6} {'|err| max':>9}")
        for r in e["per_drone"]:
            print(f"  {r['drone']:6} {r['distance_m']:6.2f} {r['startup_s']:7.2f} {r['sent']:5d} {r['arrived']:7d} "
                  f"{r['ranged']:6d} "
                  f"{r['lag_p50_ms']:6.0f}ms {r['lag_p95_ms']:4.0f}ms {r['range_p50_ms']:7.0f}ms "
                  f"{r['range_p95_ms']:4.0f}ms {r['err_max_m']:8.3f}m")
        print("  (lags after the first 1.5 s of each stream; start s: first capture to first decoded frame)")
        print(f"  pooled: capture -> arrival p50 {e['lag_p50_ms']:.0f} ms, p95 {e['lag_p95_ms']:.0f} ms; capture -> "
              f"range p50 {e['range_p50_ms']:.0f} ms, p95 {e['range_p95_ms']:.0f} ms; |range error| max "
              f"{e['err_max_m']:.3f} m")
        print(f"  stamps less {e['latency_s'] * 1e3:.0f} ms (1/fps + 20 ms): stamp - capture p50 "
              f"{e['stamp_err_p50_ms']:+.0f} ms, |.| p95 {e['stamp_err_p95_abs_ms']:.0f} ms")
        for r in e["per_drone"]:
            print(f"  {r['drone']} backing away at {a.speed} m/s: |range - distance at the stamp| p50 "
                  f"{r['paired_err_p50_m'] * 100:.1f} cm (odometry interpolated, as the service pairs it); at the "
                  f"arrival {r['arrival_err_p50_m'] * 100:.1f} cm")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
