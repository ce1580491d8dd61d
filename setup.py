"""groundstation's optional dependencies (extras), computed when the project's metadata is built.

Everything else about the project is in pyproject.toml, which lists ``optional-dependencies`` as
``dynamic``: they are here because the ``tello`` extra needs an absolute path that only exists at
build time.

djitellopy 2.5.0 declares ``Requires-Dist: opencv-python`` (OpenCV's GUI build, needs libGL),
although it never imports cv2 (it decodes video with ``av``). ``opencv-python`` and
``opencv-python-headless`` both install into one ``cv2/`` folder, and the one installed last
wins. So the ``tello`` extra requires ``opencv-python`` as a direct reference to the in-repo
stand-in ``drivers/_packaging/opencv_python_shim`` (no files, depends on
``opencv-python-headless``): pip then satisfies djitellopy's requirement with the stand-in, and
only opencv-python-headless provides ``cv2``.

The direct reference is an absolute ``file://`` URL of this checkout, so a wheel built from it
(``pip wheel .``) is usable only on this machine with this checkout in place, and such a wheel
cannot be uploaded to PyPI (it refuses direct references). The editable install
(``pip install -e '.[hardware]'``) is the supported one.
"""

from __future__ import annotations

from pathlib import Path

from setuptools import setup

HERE = Path(__file__).resolve().parent
OPENCV_SHIM = HERE / "drivers" / "_packaging" / "opencv_python_shim"
if not (OPENCV_SHIM / "pyproject.toml").is_file():
    # E.g. a wheel built from an sdist, which does not carry the stand-in: without it the tello
    # extra would point at nothing. Build from a checkout instead.
    raise SystemExit(f"groundstation: {OPENCV_SHIM} is missing; install or build from a git checkout")

EXTRAS: dict[str, list[str]] = {
    # DJI Tello: djitellopy's video path decodes H.264 with av; the stand-in above turns its
    # opencv-python requirement into opencv-python-headless.
    "tello": ["djitellopy>=2.5,<2.6", "av>=12", f"opencv-python @ {OPENCV_SHIM.as_uri()}"],
    # ArduPilot (and any MAVLink autopilot) through pymavlink; pyserial for mavlink+serial:// (telemetry radios).
    "mavlink": ["pymavlink>=2.4,<3", "pyserial>=3.5,<4"],
    # PX4 through MAVSDK-Python 4.x: the in-process libmavsdk API (3.x talked gRPC to mavsdk_server).
    "px4": ["mavsdk>=4,<5"],
    # Camera frames (OpenCV without GUI: no libGL).
    "camera": ["opencv-python-headless>=4.8"],
}
EXTRAS["hardware"] = sorted({req for reqs in EXTRAS.values() for req in reqs})
# pytest-xdist: `make test` runs the suite on two workers (-n 2): most integration tests wait on real time
# (flights, timeouts, a PX4 booting), so two at once nearly halve the wall time on two cores.
EXTRAS["dev"] = ["pytest>=8", "pytest-timeout>=2.2", "pytest-xdist>=3.5", "ruff>=0.5", "import-linter>=2.1",
                 "hypothesis>=6,<7"]

setup(extras_require=EXTRAS)
