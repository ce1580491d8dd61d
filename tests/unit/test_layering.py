"""The layering of ``pyproject.toml``'s import-linter contracts holds, and the check can fail.

``drivers/`` and ``sitl/`` install as ``groundstation.drivers`` and ``groundstation.sitl``
(setuptools ``package-dir``), which grimp cannot see: it walks the ``groundstation/`` folder.
So the check runs on a mirror: real folders named as the installed packages, each file a
symlink to the real one, so what is checked is the working tree itself.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
MAPPED = {"groundstation": ROOT / "groundstation", "groundstation/drivers": ROOT / "drivers",
          "groundstation/sitl": ROOT / "sitl"}


def mirror(dest: Path) -> Path:
    """A tree under ``dest`` laid out as the installed package ``groundstation``; returns its root."""
    for rel, src in MAPPED.items():
        for dirpath, dirnames, filenames in os.walk(src):
            dirnames[:] = [d for d in dirnames if d != "__pycache__"]
            out = dest / rel / Path(dirpath).relative_to(src)
            out.mkdir(parents=True, exist_ok=True)
            for f in filenames:
                if f.endswith(".py"):
                    (out / f).symlink_to(Path(dirpath) / f)
    return dest


def lint_imports(tree: Path) -> subprocess.CompletedProcess[str]:
    exe = shutil.which("lint-imports", path=str(Path(sys.executable).parent)) or "lint-imports"
    env = {**os.environ, "PYTHONPATH": str(tree)}
    return subprocess.run([exe, str(ROOT / "pyproject.toml"), "--no-cache"], cwd=tree, env=env,
                          capture_output=True, text=True, timeout=120)


def test_the_layering_contracts_hold(tmp_path: Path) -> None:
    res = lint_imports(mirror(tmp_path))
    assert res.returncode == 0, res.stdout + res.stderr
    assert "broken" in res.stdout and "0 broken" in res.stdout


@pytest.mark.parametrize(("module", "source", "contract"), [
    ("groundstation/core/_bad.py", "import zenoh\n", "Pure modules do no I/O"),
    ("groundstation/core/_bad.py", "import threading\n", "Pure modules do no I/O"),
    ("groundstation/wire/_bad.py", "from groundstation.bus import Bus\n", "Layers"),
    ("groundstation/core/_bad.py", "from groundstation.service.service import Service\n", "Layers"),
    ("groundstation/sitl/_bad.py", "from groundstation.drivers.base import DriverError\n", "Layers"),
])
def test_a_planted_violation_is_caught(tmp_path: Path, module: str, source: str, contract: str) -> None:
    tree = mirror(tmp_path)
    (tree / module).write_text(source)
    res = lint_imports(tree)
    assert res.returncode != 0, res.stdout
    assert contract in res.stdout and "BROKEN" in res.stdout, res.stdout
