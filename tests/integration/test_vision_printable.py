"""Printable sheets (groundstation.vision.printable): each face's marker has its id and its exact printed size."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from groundstation.vision.calibration import ChessboardPattern
from groundstation.vision.markers import default_layout
from groundstation.vision.printable import main, px
from groundstation.vision.ranging import make_detector


def test_sheets_have_the_right_markers_at_the_right_size(tmp_path: Path) -> None:
    assert main(["--out", str(tmp_path), "--dpi", "100"]) == 0
    layout = default_layout()
    det = make_detector(layout.dictionary)
    for face in layout.bodies[0].faces:
        img = cv2.imread(str(tmp_path / f"face-target-{face.marker_id}.png"), cv2.IMREAD_GRAYSCALE)
        corners, ids, _ = det.detectMarkers(img)
        assert [int(i) for i in np.asarray(ids).ravel()] == [face.marker_id]
        c = corners[0].reshape(4, 2)
        side = float(np.linalg.norm(c[1] - c[0]))
        assert abs(side - px(face.marker_length_m, 100)) <= 6  # cells rounded to whole pixels at 100 dpi
    board = cv2.imread(str(tmp_path / "chessboard-9x6-25mm.png"), cv2.IMREAD_GRAYSCALE)
    assert ChessboardPattern(9, 6, 0.025).find(board) is not None
