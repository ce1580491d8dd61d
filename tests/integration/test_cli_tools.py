"""The tools' subcommands are wired into ``groundstation``: ``tello setup`` and ``calibrate`` run from the CLI.

Their behaviour is tested where they live (test_tello_setup.py against the emulator, test_calibration.py on
rendered sets); here the installed command routes to them and their refusals reach the user with exit code 2.
Nothing is sent anywhere: both refusals happen before any I/O.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path


def _gs(*argv: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "groundstation", *argv], capture_output=True, text=True,
                          timeout=60, check=False)


def test_help_lists_the_tools() -> None:
    out = _gs("--help").stdout
    assert "tello setup" in out and "calibrate" in out


def test_tello_setup_refuses_with_nothing_to_do() -> None:
    r = _gs("tello", "setup", "--ip", "127.0.0.1")
    assert r.returncode == 2 and "nothing to do" in r.stderr, r


def test_tello_without_a_subcommand_says_which() -> None:
    r = _gs("tello")
    assert r.returncode == 2 and "setup" in r.stderr, r


def test_calibrate_refuses_an_empty_folder(tmp_path: Path) -> None:
    r = _gs("calibrate", "--images", str(tmp_path), "--out", str(tmp_path / "cam.json"))
    assert r.returncode == 2 and "no images" in r.stderr and not (tmp_path / "cam.json").exists(), r


def test_calibrate_without_opencv_says_which_extra(monkeypatch, capsys) -> None:  # type: ignore[no-untyped-def]
    """The core install (README's dry-run command) has no OpenCV: a clear message, exit 2, no traceback."""
    import argparse

    from groundstation.app import calibrate

    for name in [m for m in sys.modules if m == "cv2" or m.startswith("groundstation.vision")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.setitem(sys.modules, "cv2", None)  # import cv2 now raises ModuleNotFoundError
    p = argparse.ArgumentParser()
    calibrate.add_parser(p.add_subparsers(dest="command"))
    assert calibrate.main(p.parse_args(["calibrate", "--images", ".", "--out", "x.json"])) == 2
    assert "pip install -e '.[camera]'" in capsys.readouterr().err
