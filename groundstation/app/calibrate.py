"""``groundstation calibrate``: camera intrinsics from chessboard or ChArUco views (docs/ranging.md).

``--images DIR`` calibrates from a folder of pictures; ``--source N|URL`` from a live camera or stream
(``0``, ``udp://@0.0.0.0:11111`` for a Tello's video after ``streamon``), keeping a view at most every
``--every-s`` until ``--views`` are collected. Progress goes to stderr; the intrinsics file
(:mod:`groundstation.vision.calibration`'s JSON) to ``--out``. A set that is not good enough is refused
with its reason (exit status 2, no file written). OpenCV is imported only when the command runs (it is
the ``camera`` extra).
"""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``calibrate`` sub-command to an ``add_subparsers()`` object; returns its parser."""
    p = subparsers.add_parser(
        "calibrate", help="camera intrinsics from chessboard or ChArUco pictures (for --ranging vision)",
        description="Calibrate a camera from pictures of a chessboard or ChArUco board, and write the intrinsics "
                    "file the vision ranging reads. A set with too few views, poor coverage of the image, no "
                    "tilted views or a high reprojection error is refused with the reason (exit status 2).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--images", metavar="DIR", help="a folder of pictures (png, jpg, ...) of the pattern")
    src.add_argument("--source", metavar="N|URL",
                     help="a live OpenCV VideoCapture source: a camera index or a stream URL")
    p.add_argument("--out", metavar="FILE", required=True, help="the intrinsics file to write (JSON)")
    p.add_argument("--pattern", choices=("chessboard", "charuco"), default="chessboard",
                   help="the calibration target (default: chessboard)")
    p.add_argument("--cols", type=int, default=9, help="chessboard: inner corners across (default 9)")
    p.add_argument("--rows", type=int, default=6, help="chessboard: inner corners down (default 6)")
    p.add_argument("--square-m", type=float, default=0.025, help="the side of one square [m] (default 0.025)")
    p.add_argument("--squares-x", type=int, default=7, help="charuco: squares across (default 7)")
    p.add_argument("--squares-y", type=int, default=5, help="charuco: squares down (default 5)")
    p.add_argument("--marker-m", type=float, default=0.019, help="charuco: the markers' side [m] (default 0.019)")
    p.add_argument("--dictionary", default="DICT_4X4_50", help="charuco: the ArUco dictionary (default DICT_4X4_50)")
    p.add_argument("--views", type=int, default=20, help="--source: views to collect (default 20)")
    p.add_argument("--every-s", type=float, default=0.7, help="--source: at most one view per this many seconds")
    p.add_argument("--timeout-s", type=float, default=180.0, help="--source: give up after this long (default 180)")
    p.add_argument("--min-views", type=int, default=10, help="refuse fewer usable views (default 10)")
    p.add_argument("--min-coverage", type=float, default=0.5,
                   help="refuse when the corners cover less of a 6x6 grid of the image (default 0.5)")
    p.add_argument("--max-rms-px", type=float, default=1.0, help="refuse a higher RMS reprojection error (default 1)")
    p.add_argument("--free-k3", action="store_true", help="fit k3 too (default: fixed at 0)")
    return p


def _say(text: str) -> None:
    print(text, file=sys.stderr, flush=True)


def main(args: argparse.Namespace) -> int:
    """Run ``groundstation calibrate``; 0 when the file is written, 2 when the input is refused."""
    try:
        from groundstation.vision.calibration import (
            CalibrationRefusedError,
            CharucoPattern,
            ChessboardPattern,
            calibrate,
            find_views,
            write_intrinsics,
        )
        from groundstation.vision.markers import MarkerConfigError
        from groundstation.vision.sources import FrameSourceError, ImageFolderSource, open_source
    except ModuleNotFoundError as exc:  # the core install has no OpenCV
        _say(f"groundstation calibrate: needs OpenCV ({exc.name} is not installed): pip install -e '.[camera]'")
        return 2

    try:
        if args.pattern == "chessboard":
            if args.cols < 2 or args.rows < 2 or not args.square_m > 0:
                raise ValueError("--cols and --rows must be >= 2 and --square-m > 0")
            pattern: ChessboardPattern | CharucoPattern = ChessboardPattern(args.cols, args.rows, args.square_m)
        else:
            if not (0 < args.marker_m < args.square_m):
                raise ValueError("--marker-m must be > 0 and smaller than --square-m")
            pattern = CharucoPattern(args.squares_x, args.squares_y, args.square_m, args.marker_m, args.dictionary)
            pattern.board()
    except (ValueError, MarkerConfigError) as exc:
        _say(f"groundstation calibrate: {exc}")
        return 2

    def progress(name: str, found: bool, n: int) -> None:
        _say(f"  {name}: {'found' if found else 'no pattern'} ({n} views)")

    try:
        if args.images is not None:
            folder = ImageFolderSource(args.images)
            _say(f"groundstation calibrate: {len(folder.files)} images in {args.images}, looking for a "
                 f"{pattern.describe()['type']} ...")

            def images() -> Any:
                for img, _ in folder:
                    assert folder.current is not None
                    yield folder.current.name, img

            views = find_views(images(), pattern, progress)
        else:
            views = _live_views(open_source(args.source), pattern, args, progress)
    except FrameSourceError as exc:
        _say(f"groundstation calibrate: {exc}")
        return 2
    try:
        res = calibrate(views, pattern, min_views=args.min_views, min_coverage=args.min_coverage,
                        max_rms_px=args.max_rms_px, fix_k3=not args.free_k3,
                        source=f"groundstation calibrate from {args.images or args.source}")
    except CalibrationRefusedError as exc:
        _say(f"groundstation calibrate: {exc}")
        return 2
    try:
        write_intrinsics(args.out, res.intrinsics)
    except OSError as exc:
        _say(f"groundstation calibrate: cannot write {args.out}: {exc.strerror or exc}")
        return 2
    k = res.intrinsics
    print(f"wrote {args.out}: {k.width_px}x{k.height_px}, fx {k.fx_px:.1f} fy {k.fy_px:.1f} cx {k.cx_px:.1f} "
          f"cy {k.cy_px:.1f} px, dist {', '.join(f'{d:.4f}' for d in k.dist)}; RMS {res.rms_px:.3f} px over "
          f"{res.views} views, coverage {res.coverage:.0%}, max tilt {res.max_tilt_deg:.0f} deg")
    return 0


def _live_views(source: Any, pattern: Any, args: argparse.Namespace, progress: Any) -> list[Any]:
    """Views from a live source: one every ``--every-s`` at most where the pattern is found."""
    import cv2

    from groundstation.vision.calibration import View

    views: list[View] = []
    last_kept = -1e9
    end = time.monotonic() + args.timeout_s
    n = 0
    _say(f"groundstation calibrate: reading {source.name}; show the pattern at different places and angles "
         f"({args.views} views)")
    try:
        while len(views) < args.views and time.monotonic() < end:
            item = source.read(timeout_s=1.0)
            if item is None:
                if source.ended:
                    break
                continue
            img, t = item
            n += 1
            if t - last_kept < args.every_s:
                continue
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
            found = pattern.find(gray)
            if found is None:
                continue
            last_kept = t
            views.append(View(f"frame{n:05d}", found[0], found[1], (gray.shape[1], gray.shape[0])))
            progress(f"frame{n:05d}", True, len(views))
    finally:
        source.close()
    return views


if __name__ == "__main__":  # python -m groundstation.app.calibrate ...
    _p = argparse.ArgumentParser(prog="groundstation")
    add_parser(_p.add_subparsers(dest="command", required=True))
    sys.exit(main(_p.parse_args()))
