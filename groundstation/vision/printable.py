"""Printable marker faces and calibration boards, as PNG files at a stated resolution (docs/ranging.md).

``python -m groundstation.vision.printable --out DIR`` writes, for the default layout (or ``--config FILE``'s
``[ranging]`` table): one ``face-<target>-<id>.png`` per face, the face square exactly ``size_m`` wide with its
marker (``marker_length_m``) centred on white, a thin grey cut line around the face and the id and sizes
printed *outside* the face (never in the quiet zone); and ``chessboard-9x6-25mm.png``, a calibration board.
Pixel sizes are exact at ``--dpi`` (default 300): print at 100 % ("actual size", no fit-to-page), then
measure the printed black square with a ruler and put what you measure in ``marker_length_m``.
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

import cv2
import numpy as np
from numpy.typing import NDArray

from groundstation.vision.markers import MarkerFace, MarkerLayout, default_layout, dictionary_info
from groundstation.vision.settings import ranging_from_dict

Image = NDArray[np.uint8]
MM_PER_INCH = 25.4


def px(m: float, dpi: int) -> int:
    return round(m * 1000.0 / MM_PER_INCH * dpi)


def face_sheet(dictionary: str, face: MarkerFace, target_id: str, dpi: int = 300) -> Image:
    """A grey image: the face square (``face.size_m``) with its marker centred, a cut line, a label below."""
    bits, _ = dictionary_info(dictionary)
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
    cells = bits + 2
    cell_px = max(1, round(px(face.marker_length_m, dpi) / cells))
    marker = cv2.aruco.generateImageMarker(d, face.marker_id, cell_px * cells, borderBits=1)
    side = px(face.size_m, dpi)
    margin = px(0.012, dpi)
    label_h = px(0.012, dpi)
    img = np.full((side + 2 * margin + label_h, side + 2 * margin), 255, np.uint8)
    o = margin + (side - marker.shape[0]) // 2
    img[o:o + marker.shape[0], margin + (side - marker.shape[1]) // 2:][:, :marker.shape[1]] = marker
    cv2.rectangle(img, (margin - 1, margin - 1), (margin + side, margin + side), 170, 1)
    text = (f"{target_id} id {face.marker_id} {dictionary}  face {face.size_m * 1000:.0f} mm  "
            f"marker {marker.shape[0] / dpi * MM_PER_INCH:.1f} mm (measure it)")
    scale = label_h / 60.0
    cv2.putText(img, text, (margin, side + 2 * margin + label_h // 2), cv2.FONT_HERSHEY_SIMPLEX, scale, 90,
                max(1, round(scale * 2)), cv2.LINE_AA)
    return img


def chessboard_sheet(cols: int = 9, rows: int = 6, square_m: float = 0.025, dpi: int = 300) -> Image:
    """A chessboard of ``cols`` x ``rows`` inner corners, squares of ``square_m``, with a one-square white margin."""
    sq = px(square_m, dpi)
    img = np.full(((rows + 3) * sq, (cols + 3) * sq), 255, np.uint8)
    for j in range(rows + 1):
        for i in range(cols + 1):
            if (i + j) % 2 == 0:
                img[(j + 1) * sq:(j + 2) * sq, (i + 1) * sq:(i + 2) * sq] = 0
    return img


def write_sheets(layout: MarkerLayout, out: Path, dpi: int = 300) -> list[Path]:
    """Write every face of ``layout`` and a 9x6 / 25 mm chessboard into ``out``; returns the files written."""
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for body in layout.bodies:
        for face in body.faces:
            p = out / f"face-{body.target_id}-{face.marker_id}.png"
            cv2.imwrite(str(p), face_sheet(layout.dictionary, face, body.target_id, dpi))
            written.append(p)
    p = out / "chessboard-9x6-25mm.png"
    cv2.imwrite(str(p), chessboard_sheet(dpi=dpi))
    written.append(p)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, help="the folder to write the PNG files into")
    p.add_argument("--config", help="a config whose [ranging] table describes the bodies (default: the 0.28 m cube)")
    p.add_argument("--dpi", type=int, default=300, help="the printer's resolution [dots per inch] (default 300)")
    a = p.parse_args(argv)
    layout = default_layout()
    if a.config:
        try:
            data = tomllib.loads(Path(a.config).read_text(encoding="utf-8"))
            layout = ranging_from_dict(data.get("ranging", {})).layout
        except (OSError, tomllib.TOMLDecodeError, ValueError) as exc:
            print(f"printable: {a.config}: {exc}", file=sys.stderr)
            return 2
    for f in write_sheets(layout, Path(a.out), a.dpi):
        print(f)
    print(f"print at 100 % scale ({a.dpi} dpi), then measure each black square", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
