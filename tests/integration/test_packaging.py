"""What `make test` installed into this venv (the dev and hardware extras) is what the drivers need.

OpenCV: djitellopy 2.5.0 requires ``opencv-python`` (the GUI build, which loads libGL) and
opencv-python-headless installs into the same ``cv2/`` folder. The ``tello`` extra satisfies that
requirement with the in-repo stand-in ``drivers/_packaging/opencv_python_shim`` (see setup.py),
so exactly one distribution owns ``cv2/``: opencv-python-headless. The core imports no vehicle
library at all.
"""

from __future__ import annotations

import importlib.metadata as md
import json
import subprocess
import sys
from pathlib import Path

from packaging.requirements import Requirement

ROOT = Path(__file__).resolve().parents[2]
SHIM = ROOT / "drivers" / "_packaging" / "opencv_python_shim"
VEHICLE_LIBS = ("cv2", "djitellopy", "mavsdk", "pymavlink")


def _python(code: str) -> subprocess.CompletedProcess[str]:
    """``code`` in a fresh interpreter of this venv, with no display to fall back on."""
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin", "PYTHONDONTWRITEBYTECODE": "1"})


def _dists() -> dict[str, md.Distribution]:
    """Installed distributions by normalized name (the first on sys.path wins, as for imports)."""
    out: dict[str, md.Distribution] = {}
    for d in md.distributions():
        name = (d.metadata["Name"] or "").lower().replace("_", "-")
        out.setdefault(name, d)
    return out


def _owns_cv2(d: md.Distribution) -> bool:
    return any(f.parts and f.parts[0] == "cv2" for f in (d.files or ()))


def test_exactly_one_distribution_owns_cv2_and_it_is_headless() -> None:
    owners = sorted(name for name, d in _dists().items() if _owns_cv2(d))
    assert owners == ["opencv-python-headless"], owners


def test_opencv_python_is_the_empty_in_repo_stand_in() -> None:
    d = _dists().get("opencv-python")
    assert d is not None, "the tello extra installs opencv-python (the stand-in); is the hardware extra installed?"
    assert d.version == "0.0.0+headless.shim", d.version
    assert not [f for f in (d.files or ()) if ".dist-info" not in str(f)], "the stand-in must install no files"
    assert [Requirement(r).name for r in d.requires or ()] == ["opencv-python-headless"]


def test_the_tello_extra_points_at_this_checkouts_stand_in() -> None:
    reqs = [Requirement(r) for r in md.requires("groundstation") or ()]
    shim = [r for r in reqs if r.name == "opencv-python"]
    assert shim and {r.url for r in shim} == {SHIM.resolve().as_uri()}, (shim, "moved checkout? reinstall")
    for extra in ("tello", "hardware"):
        assert any(r.marker is not None and r.marker.evaluate({"extra": extra}) for r in shim), extra
    assert (SHIM / "pyproject.toml").is_file() and not (SHIM.parent / "__init__.py").exists()


def test_import_cv2_works_headless_without_libgl() -> None:
    p = _python("import cv2, json\n"
                "maps = open('/proc/self/maps').read()\n"
                "print(json.dumps({'version': cv2.__version__, 'file': cv2.__file__,\n"
                "                  'gl': sorted({l.split()[-1] for l in maps.splitlines() if 'libGL' in l})}))")
    assert p.returncode == 0, p.stderr
    info = json.loads(p.stdout)
    assert info["gl"] == [], f"cv2 loaded {info['gl']}"
    site = Path(str(_dists()["opencv-python-headless"].locate_file(""))).resolve()
    assert Path(info["file"]).resolve() == site / "cv2" / "__init__.py", (info["file"], site)


def test_driver_libraries_import() -> None:
    p = _python("import djitellopy, pymavlink, mavsdk\n"
                "from pymavlink import mavutil\n"
                "from mavsdk import System\n"
                "print('ok')")
    assert p.returncode == 0 and p.stdout.strip() == "ok", p.stderr
    assert md.version("mavsdk").split(".")[0] == "4", md.version("mavsdk")
    assert md.version("djitellopy").startswith("2.5."), md.version("djitellopy")


def test_the_core_pulls_in_no_vehicle_library() -> None:
    p = _python("import sys, json\n"
                "import groundstation.core, groundstation.wire, groundstation.config\n"
                f"print(json.dumps(sorted(m for m in sys.modules if m.split('.')[0] in {VEHICLE_LIBS!r})))")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout) == []
