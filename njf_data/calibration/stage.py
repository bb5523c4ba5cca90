"""The calibration stages: ``detect-board`` (one unit per camera) and ``calibrate`` (one solve).

``detect-board`` reads the calibration session (``capture/calibration.mcap``) one camera at a
time and writes that camera's board features, with its capture intrinsics and the depth at
each feature, to ``board-detections/<camera>.json``, plus the grey frame in which it saw the
most features (``board-detections/<camera>.png``, for the report). Its key holds the board
spec, so another board redoes the detections.

``calibrate`` reads only those files, solves the rig (solve.py) and writes
``calibration/cameras.json`` and the report pictures. A solve that fails raises before its
unit returns, so nothing reaches ``calibration/``.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from njf_data.calibration.board import load_board_spec, make_board
from njf_data.calibration.detect import detect_board, make_detector
from njf_data.calibration.report import cameras_document, draw_reprojection, draw_rig
from njf_data.calibration.solve import CameraViews, calibrate_rig
from njf_data.capture.reader import EpisodeReader
from njf_data.capture.stage import CAPTURE  # registered first: registration order is pipeline order
from njf_data.dataset import CALIBRATION_DIR, Dataset
from njf_data.errors import NjfError, StageError
from njf_data.jsonio import read_json, write_json_atomic
from njf_data.progress import Progress
from njf_data.stages import RunResult, Stage, UnitContext, register, run_stage

DETECTIONS_DIR = "board-detections"
CAMERAS_FILE = f"{CALIBRATION_DIR}/cameras.json"
CAMERAS_SCHEMA = "cameras.schema.json"
DETECTIONS_SCHEMA = "board-detections.schema.json"
SOLVE_UNIT = "rig"
PIXEL_DECIMALS = 4  # 1e-4 px: far below the detector's precision, keeps the files small


def detections_file(camera_id: str) -> str:
    return f"{DETECTIONS_DIR}/{camera_id}.json"


def detections_image(camera_id: str) -> str:
    return f"{DETECTIONS_DIR}/{camera_id}.png"


def reprojection_image(camera_id: str) -> str:
    return f"{CALIBRATION_DIR}/reprojection-{camera_id}.png"


RIG_IMAGES = {"top": f"{CALIBRATION_DIR}/rig-top.png", "side": f"{CALIBRATION_DIR}/rig-side.png"}


def calibration_session(dataset: Dataset) -> str:
    sessions = dataset.manifest.episodes_of("calibration")
    if not sessions:
        raise StageError(f"{dataset.root} has no calibration session (capture/calibration.mcap); capture one "
                         "with board views (e.g. `njf capture sim ... --calibration-views 10`)")
    return sessions[0].file


# ------------------------------------------------------------------------------------- detect


def detect_units(dataset: Dataset, params: Mapping[str, Any]) -> list[str]:
    calibration_session(dataset)
    return dataset.manifest.camera_ids


def compute_detect_unit(ctx: UnitContext) -> dict:
    dataset = ctx.dataset()
    board = make_board(ctx.params["board"])
    detector = make_detector(board)
    camera_id = ctx.unit
    views, best = [], None
    with EpisodeReader(dataset.path(calibration_session(dataset))) as reader:
        camera = reader.info.cameras.get(camera_id)
        if camera is None:
            raise StageError(f"the calibration session has no camera {camera_id!r} (it has "
                             f"{', '.join(reader.info.camera_ids)}); capture it again with every camera")
        for observation in reader.observations(cameras=[camera_id]):
            frame = observation.frames[camera_id]
            grey = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY)
            found = detect_board(board, grey, detector)
            rows, cols = np.clip(np.rint(found.pixels[:, ::-1]).astype(int), 0, [camera.height - 1, camera.width - 1]).T
            depth = frame.depth_m[rows, cols].astype(float) if len(found.feature_ids) else np.zeros(0)
            views.append({"view": observation.index, "tags_found": found.tags_found,
                          "feature_ids": found.feature_ids.tolist(),
                          "pixels": np.round(found.pixels, PIXEL_DECIMALS).tolist(),
                          "depth_m": np.round(depth, 4).tolist()})
            if best is None or len(found.feature_ids) > best[0]:
                best = (len(found.feature_ids), observation.index, grey)
    document = {"camera": camera.to_json(), "board": board.spec, "views": views,
                "image_view": best[1] if best else None}
    write_json_atomic(ctx.output(detections_file(camera_id)), document, DETECTIONS_SCHEMA)
    if best is not None:
        cv2.imwrite(str(ctx.output(detections_image(camera_id))), best[2])
    seen = [v for v in views if v["feature_ids"]]
    return {"views": len(views), "views_with_board": len(seen), "features": sum(len(v["feature_ids"]) for v in seen)}


DETECT = register(Stage("detect-board", 1, (CAPTURE.name,), detect_units, compute_detect_unit,
                        "calibration board features per camera, refined to sub-pixel", "njf calibrate"))


# ------------------------------------------------------------------------------------- solve


def solve_units(dataset: Dataset, params: Mapping[str, Any]) -> list[str]:
    return [SOLVE_UNIT]


def load_camera_views(dataset: Dataset) -> tuple[dict, list[CameraViews], dict[str, int | None]]:
    """The board spec and every camera's detections, from ``board-detections/``."""
    cameras, image_views, board = [], {}, None
    for camera_id in dataset.manifest.camera_ids:
        document = read_json(dataset.path(detections_file(camera_id)), DETECTIONS_SCHEMA)
        board = document["board"]
        info = document["camera"]
        views = {v["view"]: (np.asarray(v["feature_ids"], int), np.asarray(v["pixels"], float).reshape(-1, 2),
                             np.asarray(v["depth_m"], float)) for v in document["views"] if v["feature_ids"]}
        if info.get("distortion_model", "plumb_bob") not in ("plumb_bob", "") and any(info["distortion"]):
            raise NjfError(f"camera {camera_id} uses distortion model {info['distortion_model']!r}; njf calibrate "
                           "handles plumb_bob (k1, k2, p1, p2, k3) only; convert its calibration to plumb_bob")
        cameras.append(CameraViews(camera_id, info["width"], info["height"], np.asarray(info["K"], float),
                                   np.asarray(info["distortion"], float), views))
        image_views[camera_id] = document["image_view"]
    return board, cameras, image_views


def compute_solve_unit(ctx: UnitContext) -> dict:
    dataset = ctx.dataset()
    board_spec, cameras, image_views = load_camera_views(dataset)
    board = make_board(board_spec)
    result = calibrate_rig(board, cameras, refine_intrinsics=ctx.params["refine_intrinsics"],
                           allow_missing=ctx.params["allow_missing"])
    document = cameras_document(result, board_spec, ctx.params["refine_intrinsics"])
    write_json_atomic(ctx.output(CAMERAS_FILE), document, CAMERAS_SCHEMA)
    for camera in result.cameras:
        image_path = dataset.path(detections_image(camera.camera_id))
        if image_path.is_file():
            picture = draw_reprojection(cv2.imread(str(image_path), cv2.IMREAD_GRAYSCALE), camera, board, result,
                                        image_views[camera.camera_id])
            cv2.imwrite(str(ctx.output(reprojection_image(camera.camera_id))), picture)
    for view, path in RIG_IMAGES.items():
        cv2.imwrite(str(ctx.output(path)), draw_rig(result, board, view))
    return dict(document["summary"])


SOLVE = register(Stage("calibrate", 1, ("detect-board",), solve_units, compute_solve_unit,
                       "camera poses (and optionally intrinsics) by bundle adjustment", "njf calibrate"))

STAGES = (DETECT, SOLVE)


def run_calibration(dataset: Dataset, *, board_file: Path | None = None, refine_intrinsics: bool = False,
                    allow_missing: bool = False, force: bool = False, workers: int = 1,
                    progress: Progress | None = None) -> tuple[RunResult, RunResult, dict]:
    """Run both stages; returns their results and the content of calibration/cameras.json."""
    board_spec = load_board_spec(dataset.manifest.board, board_file)
    make_board(board_spec)  # an unusable spec fails here, before any unit runs
    detected = run_stage(dataset, DETECT, {"board": board_spec}, force=force, workers=workers, progress=progress)
    solved = run_stage(dataset, SOLVE, {"refine_intrinsics": refine_intrinsics, "allow_missing": allow_missing},
                       force=force, workers=1, progress=progress)
    return detected, solved, read_json(dataset.path(CAMERAS_FILE), CAMERAS_SCHEMA)
