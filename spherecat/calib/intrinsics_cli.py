"""``spherecat intrinsics DIR``: the camera's intrinsics from direct views of the board.

The views
    DIR with a ``truth.json`` (a rendered set): its ``direct_views``, with the truth's
    board and image size. Otherwise every image of DIR (png, jpg, tif, bmp, ...; 8 or
    16 bit, grey or colour), in name order, each view's id its file stem (two files
    with one stem are an error); ``--board`` is then required and the image size is
    the first readable image's.
Detection
    :func:`spherecat.calib.detect.detect_direct`: findChessboardCornersSB without the
    mirror's flip, every corner re-refined by spherecat's saddle fit with the window
    rules of :mod:`spherecat.calib.detect`, the order resolved without truth (the
    printed face looks at the camera; colour; the board's y axis down the image).
    The 180-degree turn of an 8x6 board does not matter here: each view has its own
    pose, and a board turned about its normal is the same rigid board.
Calibration
    :func:`spherecat.calib.intrinsics.calibrate_intrinsics` (cv2.calibrateCameraExtended
    with OpenCV's flags: ``--fix-k3``, ``--zero-tangent``, ``--rational``,
    ``--fix-principal-point``) and the full covariance of the estimated intrinsics.
Output
    ``camera.json`` (default DIR/camera.json, :func:`spherecat.io.camerafile.write_camera`):
    width, height, K, dist, rms_px, n_views, per-view rms (``views``), std and
    covariance over ``names``, ``source`` and the ``options``. Exit status 0 when it is
    written, 1 when too few boards were found to calibrate (nothing written), 2 for
    bad input or an unwritable output.
"""

from __future__ import annotations

import sys
from dataclasses import asdict
from pathlib import Path

from spherecat.calib.detect import IMAGE_SUFFIXES, _read_image, detect_direct, view_list
from spherecat.calib.intrinsics import IntrinsicsOptions, IntrinsicsResult, calibrate_intrinsics
from spherecat.cli import board_spec, command
from spherecat.io.camerafile import write_camera
from spherecat.io.outputs import output_file
from spherecat.scene.board import Board

CAMERA_FILE = "camera.json"


def direct_views(directory: Path, board: Board | None):
    """(board, size or None, [(id, image name)], source) of DIR's direct views.

    With truth.json: its direct views, board and image size (``board``, when given,
    must be the truth's). Without: every image file in name order, ``board`` required.
    ValueError naming DIR or the file for what cannot be used.
    """
    from spherecat.render.truth import TRUTH_FILE, load_truth

    truth_path = directory / TRUTH_FILE
    if truth_path.is_file():
        truth = load_truth(truth_path)
        if board is not None and board != truth.board:
            raise ValueError(f"--board: {board.spec} is not the board of {truth_path} ({truth.board.spec})")
        views = [(v.id, v.image) for v in truth.direct_views]
        if not views:
            raise ValueError(f"{truth_path}: direct_views: none; the scene needs a [direct] table with count > 0")
        return truth.board, truth.camera.size, views, str(truth_path)
    if board is None:
        raise ValueError(f"{directory}: no truth.json; give the board (--board COLSxROWSxSQUARE, e.g. 8x6x12)")
    views = view_list(directory)
    if not views:
        raise ValueError(f"{directory}: no image files ({', '.join(IMAGE_SUFFIXES)})")
    return board, None, views, str(directory)


def calibrate_folder(directory, board: Board | None = None, options: IntrinsicsOptions | None = None,
                     progress: bool = True) -> tuple[IntrinsicsResult | None, list[dict], str]:
    """Detect every direct view of ``directory`` and calibrate the camera.

    Returns (result, views, source): the calibration (None when fewer than 3 boards
    were found), one record per view ({id, image, found, reason, n_found, and rms_px
    once calibrated}) and where the views came from.
    """
    from tqdm import tqdm

    directory = Path(directory)
    if not directory.is_dir():
        raise ValueError(f"{directory}: not a folder")
    board, size, views, source = direct_views(directory, board)
    records, observations = [], {}
    for view_id, name in tqdm(views, desc="intrinsics", unit="view", disable=not progress, file=sys.stderr):
        image, reason = _read_image(directory / name)
        if image is not None and size is None:
            size = (image.shape[1], image.shape[0])
        det = detect_direct(image, board, size) if image is not None else None
        found = det is not None and det.found
        records.append({"id": view_id, "image": name, "found": found, "n_found": det.n_found if found else 0,
                        "reason": reason if det is None else det.reason})
        if found:
            observations[view_id] = det.corners_px
    if sum(r["found"] for r in records) < 3:
        return None, records, source
    result = calibrate_intrinsics(board, observations, size, options)
    for r in records:
        if r["id"] in result.view_rms_px:
            r["rms_px"] = result.view_rms_px[r["id"]]
    return result, records, source


def add_arguments(parser) -> None:
    """Arguments of ``spherecat intrinsics``."""
    parser.add_argument("dir", metavar="DIR", help="a rendered set with direct views (truth.json), or a folder "
                        "of direct views of the board (images only)")
    parser.add_argument("--board", type=board_spec, metavar="COLSxROWSxSQUARE[+BORDER]", default=None,
                        help="the board: inner corners, square side (mm), border (squares); e.g. 8x6x12 "
                        "(required without truth.json)")
    parser.add_argument("--out", metavar="FILE", default=None, help=f"output file (default: DIR/{CAMERA_FILE})")
    for flag, what in (("fix-k3", "CALIB_FIX_K3: k3 = 0"), ("zero-tangent", "CALIB_ZERO_TANGENT_DIST: p1 = p2 = 0"),
                       ("rational", "CALIB_RATIONAL_MODEL: also k4, k5, k6 (8-term dist)"),
                       ("fix-principal-point", "CALIB_FIX_PRINCIPAL_POINT: cx, cy at the image centre")):
        parser.add_argument(f"--{flag}", action="store_true", help=f"OpenCV's {what}")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


@command("intrinsics")
def run(args) -> int:
    """``spherecat intrinsics DIR``: write camera.json (see the module docstring)."""
    directory = Path(args.dir)
    images = [p for p in directory.iterdir() if p.suffix.lower() in (*IMAGE_SUFFIXES, ".exr")] \
        if directory.is_dir() else []
    out = output_file(directory / CAMERA_FILE if args.out is None else args.out,
                      inputs=[directory / "truth.json", *images])
    options = IntrinsicsOptions(fix_k3=args.fix_k3, zero_tangent=args.zero_tangent, rational=args.rational,
                                fix_principal_point=args.fix_principal_point)
    result, records, source = calibrate_folder(directory, args.board, options, progress=not args.quiet)
    for r in records:
        if not r["found"]:
            print(f"  {r['id']}: not found: {r['reason']}")
    found = sum(r["found"] for r in records)
    if result is None:
        print(f"spherecat intrinsics: {found}/{len(records)} boards found; at least 3 are needed", file=sys.stderr)
        return 1
    write_camera(out, result.camera, covariance=result.covariance, names=result.names,
                 source=f"spherecat intrinsics {source}", rms_px=result.rms_px, n_views=len(result.view_rms_px),
                 views=records, options=asdict(options))
    K, std = result.camera.K, dict(zip(result.names, result.std))
    print(f"intrinsics: {found}/{len(records)} boards found, rms {result.rms_px:.4f} px; "
          f"fx {K[0, 0]:.3f} +- {std['fx']:.3f}, fy {K[1, 1]:.3f} +- {std['fy']:.3f}, "
          f"cx {K[0, 2]:.3f}, cy {K[1, 2]:.3f} px; dist {', '.join(f'{d:.4g}' for d in result.camera.dist)}")
    print(f"  wrote {out}")
    return 0
