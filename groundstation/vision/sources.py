"""Frame sources for the ranging pipeline: a folder of images, any OpenCV ``VideoCapture``, Tello video.

Every source gives ``(frame, t_capture_s)`` from :meth:`FrameSource.read`: ``frame`` a BGR uint8 array
(height x width x 3), ``t_capture_s`` when the picture was taken [s], on the clock the source was given
(the host clock of the driver that publishes the ranges, so a range's ``t`` is on the same clock as the
agent's odometry: docs/protocol.md), less the source's known ``latency_s`` (the time from exposure to the
frame reaching us; for Tello video measured in the emulator path, docs/ranging.md). ``read`` returns
None at the end of a finite source; it blocks until the next frame of a live one (``timeout_s`` at most,
then None with ``ended`` False; a ``VideoCapture`` blocks in OpenCV's own grab, with the backend's timeout).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from numpy.typing import NDArray

Image = NDArray[np.uint8]
Clock = Callable[[], float]

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm", ".ppm", ".webp")


class FrameSourceError(RuntimeError):
    """A source that cannot be opened or read; the message names it."""


class FrameSource(Protocol):
    """What the worker reads frames from."""

    name: str
    ended: bool

    def read(self, timeout_s: float = 1.0) -> tuple[Image, float] | None: ...

    def close(self) -> None: ...


def _bgr(img: NDArray[Any], what: str) -> Image:
    """A BGR uint8 image from a grey, BGR or BGRA one."""
    if img.dtype != np.uint8:
        if img.dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)
        else:
            raise FrameSourceError(f"{what}: unsupported pixel type {img.dtype}")
    if img.ndim == 2:
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    if img.ndim == 3 and img.shape[2] == 4:
        return cv2.cvtColor(img, cv2.COLOR_BGRA2BGR)
    if img.ndim == 3 and img.shape[2] == 3:
        return img
    raise FrameSourceError(f"{what}: unsupported image shape {img.shape}")


class ImageFolderSource:
    """The images of a folder (by name order; :data:`IMAGE_SUFFIXES`). A file that cannot be decoded raises
    FrameSourceError naming it. ``t_capture_s``: ``clock()`` when read, or ``index / fps`` when ``fps`` is given
    (a recorded sequence replayed on its own time line)."""

    def __init__(self, folder: str | Path, clock: Clock = time.monotonic, fps: float | None = None,
                 loop: bool = False) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise FrameSourceError(f"image folder {str(self.folder)!r} does not exist or is not a folder")
        self.files = sorted(p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        if not self.files:
            raise FrameSourceError(f"image folder {str(self.folder)!r} has no images ({', '.join(IMAGE_SUFFIXES)})")
        self.name = f"folder {self.folder}"
        self.clock = clock
        self.fps = fps
        self.loop = loop
        self.index = 0
        self.ended = False
        self.current: Path | None = None

    def __iter__(self) -> Iterator[tuple[Image, float]]:
        while (item := self.read()) is not None:
            yield item

    def read(self, timeout_s: float = 1.0) -> tuple[Image, float] | None:
        if self.index >= len(self.files):
            if not self.loop:
                self.ended = True
                return None
            self.index = 0
        p = self.files[self.index]
        n = self.index
        self.index += 1
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FrameSourceError(f"{p}: not an image OpenCV can read")
        self.current = p
        t = n / self.fps if self.fps else self.clock()
        return _bgr(img, str(p)), t

    def close(self) -> None:
        self.ended = True


class VideoCaptureSource:
    """Any ``cv2.VideoCapture`` source: a camera index (``0``), a file, or a URL (``udp://@0.0.0.0:11111``,
    ``rtsp://...``). ``t_capture_s``: ``clock()`` right after the grab, less ``latency_s``; for a file, its own
    time line (``CAP_PROP_POS_MSEC``) when ``file_time`` is set."""

    def __init__(self, source: int | str, clock: Clock = time.monotonic, latency_s: float = 0.0,
                 file_time: bool = False) -> None:
        self.name = f"VideoCapture {source!r}"
        self.cap = cv2.VideoCapture(source)
        if not self.cap.isOpened():
            raise FrameSourceError(f"{self.name}: cannot open it (no such device, file or stream)")
        self.clock = clock
        self.latency_s = latency_s
        self.file_time = file_time
        self.ended = False

    def read(self, timeout_s: float = 1.0) -> tuple[Image, float] | None:
        if self.ended:
            return None
        if not self.cap.grab():
            self.ended = True
            return None
        t = self.cap.get(cv2.CAP_PROP_POS_MSEC) / 1000.0 if self.file_time else self.clock() - self.latency_s
        ok, img = self.cap.retrieve()
        if not ok or img is None:
            self.ended = True
            return None
        return _bgr(img, self.name), t

    def close(self) -> None:
        self.ended = True
        self.cap.release()


class TelloVideoSource:
    """A Tello's video through djitellopy: ``tello.get_frame_read()`` decodes the H.264 stream with PyAV in its
    own thread and keeps only the newest frame, as **RGB** (``frame.to_image()``); this source converts it to
    BGR, which OpenCV expects. djitellopy keeps no capture time, so a frame is stamped when this source first
    sees it (it looks every ``poll_s``), less ``latency_s``, the stream's lag from exposure to decode.

    ``frame_read``: djitellopy's ``BackgroundFrameRead`` (anything with a ``frame`` attribute that is replaced
    by a new array for each decoded frame). Call ``tello.streamon()`` before ``get_frame_read()``.
    """

    def __init__(self, frame_read: Any, clock: Clock = time.monotonic, latency_s: float = 0.0,
                 poll_s: float = 0.002, name: str = "tello") -> None:
        self.frame_read = frame_read
        self.clock = clock
        self.latency_s = latency_s
        self.poll_s = poll_s
        self.name = f"Tello video {name}"
        self.ended = False
        self._last: object | None = None
        self._placeholder = frame_read.frame  # djitellopy's initial 300x400 zeros: not a frame from the drone

    def read(self, timeout_s: float = 1.0) -> tuple[Image, float] | None:
        deadline = self.clock() + timeout_s
        while not self.ended:
            f = self.frame_read.frame
            if f is not None and f is not self._last and f is not self._placeholder:
                self._last = f
                t = self.clock() - self.latency_s
                return cv2.cvtColor(np.asarray(f, dtype=np.uint8), cv2.COLOR_RGB2BGR), t
            if self.clock() >= deadline:
                return None
            time.sleep(self.poll_s)
        return None

    def close(self) -> None:
        self.ended = True


def open_source(spec: str, clock: Clock = time.monotonic, latency_s: float = 0.0) -> FrameSource:
    """A source from a command-line spec: a folder of images, a camera index (``0``), or a file / URL."""
    p = Path(spec)
    if p.is_dir():
        return ImageFolderSource(p, clock)
    if spec.isdigit():
        return VideoCaptureSource(int(spec), clock, latency_s)
    return VideoCaptureSource(spec, clock, latency_s)
