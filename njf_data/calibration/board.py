"""The calibration board: its spec, its OpenCV object, and the 3D points of its features.

A board spec is the manifest's ``board`` object (docs/format.md) or a JSON file of the same
shape given with ``njf calibrate --board FILE``. Two kinds:

- ``aruco_grid``: an OpenCV ``GridBoard`` of tags (AprilTag 36h11 by default). Its features
  are the four outer corners of every tag; feature id = 4 * (tag index) + corner (0..3, in
  OpenCV's clockwise order from the tag's top-left).
- ``charuco``: an OpenCV ``CharucoBoard``; its features are the inner chessboard corners,
  feature id = OpenCV's charuco corner id.

Object points are in OpenCV's board object frame (origin at the outer top-left corner of the
grid, +x along the first row, +y down the columns, +z into the board). The world frame is
this frame at the board's first pose turned by ``world_from_board_first_pose`` (by default
diag(1, -1, -1, 1), so the world's z points up out of the printed face).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import jsonschema
import numpy as np

from njf_data.errors import NjfError
from njf_data.jsonio import load_schema

DEFAULT_WORLD_FROM_BOARD_FIRST_POSE = np.diag([1.0, -1.0, -1.0, 1.0])
CORNERS_PER_TAG = 4


class BoardSpecError(NjfError):
    """The board spec is missing, malformed or does not describe a board OpenCV can make."""


def board_spec_problems(spec: object) -> list[str]:
    """Every way ``spec`` fails the manifest schema's board definition."""
    dataset_schema = load_schema("dataset.schema.json")
    schema = dict(dataset_schema["$defs"]["board"], **{"$defs": dataset_schema["$defs"]})
    validator = jsonschema.Draft202012Validator(schema)
    return [f"{e.json_path}: {e.message}" for e in validator.iter_errors(spec)]


def load_board_spec(manifest_board: dict | None, board_file: Path | None) -> dict:
    """The board spec to calibrate with: ``board_file`` if given, else the manifest's."""
    if board_file is not None:
        try:
            spec = json.loads(Path(board_file).read_text())
        except (OSError, json.JSONDecodeError) as e:
            raise BoardSpecError(f"cannot read board file {board_file} ({e}); give a JSON board spec "
                                 "as described in docs/calibration.md") from None
        source = str(board_file)
    elif manifest_board is not None:
        spec, source = manifest_board, "the manifest's board"
    else:
        raise BoardSpecError("the dataset's manifest has no board spec; pass --board FILE "
                             "(see docs/calibration.md for its fields)")
    problems = board_spec_problems(spec)
    if problems:
        raise BoardSpecError(f"{source} is not a valid board spec: {problems[0]}; see docs/calibration.md")
    if spec["kind"] == "charuco" and "square_size_m" not in spec:
        raise BoardSpecError(f"{source}: a charuco board needs square_size_m; add it to the board spec")
    if not hasattr(cv2.aruco, spec["dictionary"]):
        raise BoardSpecError(f"{source}: OpenCV has no aruco dictionary {spec['dictionary']!r}; "
                             "use one of its DICT_* names, e.g. DICT_APRILTAG_36h11")
    return spec


def world_from_board_first_pose(spec: dict) -> np.ndarray:
    """The fixed 4x4 from the board's object frame at its first pose to the world frame."""
    value = spec.get("world_from_board_first_pose")
    return DEFAULT_WORLD_FROM_BOARD_FIRST_POSE.copy() if value is None else np.asarray(value, float)


@dataclass(frozen=True)
class Board:
    """An OpenCV board built from a spec, with the 3D point of every feature id."""

    spec: dict
    cv_board: cv2.aruco.Board
    object_points: np.ndarray  # (F, 3) metres, board object frame, indexed by feature id

    @property
    def kind(self) -> str:
        return self.spec["kind"]

    @property
    def dictionary(self) -> cv2.aruco.Dictionary:
        return self.cv_board.getDictionary()

    @property
    def first_tag_id(self) -> int:
        return int(self.spec.get("first_tag_id", 0))

    @property
    def tag_count(self) -> int:
        return len(self.cv_board.getIds())

    def feature_ids_of_tags(self, tag_ids: np.ndarray) -> np.ndarray:
        """(T,) tag ids -> (T, 4) feature ids of their corners (aruco_grid boards)."""
        index = np.asarray(tag_ids, int).reshape(-1, 1) - self.first_tag_id
        return index * CORNERS_PER_TAG + np.arange(CORNERS_PER_TAG)

    def with_scale(self, tag_size_m: float, spacing_m: float | None = None) -> Board:
        """The same board with other tag size (and spacing): for checking a spec against the data."""
        spec = dict(self.spec, tag_size_m=tag_size_m)
        if spacing_m is not None:
            spec["spacing_m"] = spacing_m
        if self.kind == "aruco_grid":  # the same detector; only the geometry changes
            return Board(spec, self.cv_board, grid_object_points(spec))
        return make_board(spec)


def grid_object_points(spec: dict) -> np.ndarray:
    """(4 * rows * cols, 3) corners of a grid board's tags, row by row, each clockwise from top-left.

    The same points as OpenCV's ``GridBoard.getObjPoints()``, in float64 rather than float32.
    """
    size, pitch = spec["tag_size_m"], spec["tag_size_m"] + spec.get("spacing_m", 0.0)
    square = np.array([[0, 0, 0], [size, 0, 0], [size, size, 0], [0, size, 0]], dtype=np.float64)
    origins = np.array([[col * pitch, row * pitch, 0] for row in range(spec["rows"]) for col in range(spec["cols"])])
    return (origins[:, None, :] + square[None]).reshape(-1, 3)


def make_board(spec: dict) -> Board:
    """Build the OpenCV board of a (validated) spec."""
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, spec["dictionary"]))
    rows, cols, first = spec["rows"], spec["cols"], int(spec.get("first_tag_id", 0))
    if spec["kind"] == "aruco_grid":
        ids = np.arange(first, first + rows * cols, dtype=np.int32)
        if first + rows * cols > dictionary.bytesList.shape[0]:
            raise BoardSpecError(f"a {cols}x{rows} grid from tag {first} needs more tags than "
                                 f"{spec['dictionary']} has; fix rows, cols or first_tag_id")
        board = cv2.aruco.GridBoard((cols, rows), spec["tag_size_m"], spec.get("spacing_m", 0.0), dictionary, ids)
        points = grid_object_points(spec)
    else:
        tags = (rows * cols) // 2
        ids = np.arange(first, first + tags, dtype=np.int32)
        board = cv2.aruco.CharucoBoard((cols, rows), spec["square_size_m"], spec["tag_size_m"], dictionary, ids)
        board.setLegacyPattern(bool(spec.get("legacy_pattern", False)))
        points = np.asarray(board.getChessboardCorners(), dtype=np.float64).reshape(-1, 3)
    return Board(spec, board, points)
