"""The dataset directory: its paths, its manifest and its format version.

One dataset directory is the spine of njf. Every stage reads earlier stages' files from
it and adds its own::

    <dataset>/
      njf-dataset.json            the manifest (MANIFEST_NAME), schemas/dataset.schema.json
      capture/episode-NNNN.mcap   raw recordings, one per episode, plus calibration.mcap
      groundtruth/                sim only; read by evaluation, never by training defaults
      calibration/cameras.json    intrinsics, distortion, world_from_camera, errors
      flow/  tracks/  masks/      per camera and step, see docs/format.md
      shards/                     {train,test}-NNNNNN.tar and index.json
      .njf/stages/<stage>.json    one record per stage (njf_data.stages)
      .njf/tmp/                   staging area of units in flight; never read

The format is versioned with semver (:data:`FORMAT_VERSION`). A reader opens any dataset
of the same major version (a newer minor only adds keys, which readers ignore) and
refuses any other major version with a message that says what to do.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field, replace
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Literal

from njf_data import __version__
from njf_data.errors import DatasetError, FormatVersionError
from njf_data.jsonio import read_json, validate, write_json_atomic

FORMAT_VERSION = "1.0.0"
MANIFEST_NAME = "njf-dataset.json"
MANIFEST_SCHEMA = "dataset.schema.json"

CAPTURE_DIR = "capture"
GROUNDTRUTH_DIR = "groundtruth"
CALIBRATION_DIR = "calibration"
FLOW_DIR = "flow"
TRACKS_DIR = "tracks"
MASKS_DIR = "masks"
SHARDS_DIR = "shards"
STAGES_DIR = ".njf/stages"
STAGING_DIR = ".njf/tmp"

Phase = Literal["robot", "calibration"]

_SEMVER = re.compile(r"^(\d+)\.(\d+)\.(\d+)$")


def parse_version(text: str) -> tuple[int, int, int]:
    """``"1.2.3"`` -> ``(1, 2, 3)``; raises ValueError on anything else."""
    match = _SEMVER.match(text)
    if not match:
        raise ValueError(f"{text!r} is not a MAJOR.MINOR.PATCH version")
    return tuple(int(part) for part in match.groups())  # type: ignore[return-value]


def check_format_version(found: Any, source: Path | str) -> None:
    """Accept any version with our major number; otherwise say what was found and what to do."""
    supported = f"{parse_version(FORMAT_VERSION)[0]}.x"
    try:
        major = parse_version(str(found))[0]
    except ValueError:
        raise FormatVersionError(
            f"{source}: format_version {found!r} is not a MAJOR.MINOR.PATCH version; "
            f"this njf ({__version__}) reads dataset format {supported}"
        ) from None
    ours = parse_version(FORMAT_VERSION)[0]
    if major > ours:
        raise FormatVersionError(
            f"{source}: dataset format {found} is newer than this njf ({__version__}) supports "
            f"(format {supported}); upgrade njf with `pip install -U njf` to read it"
        )
    if major < ours:
        raise FormatVersionError(
            f"{source}: dataset format {found} is older than this njf ({__version__}) supports "
            f"(format {supported}); open it with the njf release named in its provenance, "
            "or capture it again with this one"
        )


@dataclass(frozen=True)
class CommandChannel:
    """One actuator command line: its name, unit and the safe range the capture sampled."""

    name: str
    unit: str
    safe_min: float
    safe_max: float

    def to_json(self) -> dict:
        return {"name": self.name, "unit": self.unit, "safe_min": self.safe_min, "safe_max": self.safe_max}

    @classmethod
    def from_json(cls, d: dict) -> CommandChannel:
        return cls(d["name"], d["unit"], float(d["safe_min"]), float(d["safe_max"]))


@dataclass(frozen=True)
class RobotSpec:
    """The robot: its name, whether it is simulated, and its command channels."""

    name: str
    source: Literal["sim", "real"]
    commands: tuple[CommandChannel, ...]

    @property
    def command_names(self) -> list[str]:
        return [c.name for c in self.commands]

    def to_json(self) -> dict:
        return {"name": self.name, "source": self.source, "commands": [c.to_json() for c in self.commands]}

    @classmethod
    def from_json(cls, d: dict) -> RobotSpec:
        return cls(d["name"], d["source"], tuple(CommandChannel.from_json(c) for c in d["commands"]))


@dataclass(frozen=True)
class CameraSpec:
    """A camera of the rig, by id and stored image size; intrinsics live in the capture."""

    id: str
    width: int
    height: int

    def to_json(self) -> dict:
        return {"id": self.id, "width": self.width, "height": self.height}

    @classmethod
    def from_json(cls, d: dict) -> CameraSpec:
        return cls(d["id"], int(d["width"]), int(d["height"]))


@dataclass(frozen=True)
class EpisodeSpec:
    """One recording: robot episodes have steps+1 observations; a calibration session has views."""

    id: str
    file: str
    phase: Phase
    observations: int

    @property
    def steps(self) -> int:
        """Commands executed between observations (T for an episode of T+1 observations)."""
        return self.observations - 1

    def to_json(self) -> dict:
        return {"id": self.id, "file": self.file, "phase": self.phase, "observations": self.observations}

    @classmethod
    def from_json(cls, d: dict) -> EpisodeSpec:
        return cls(d["id"], d["file"], d["phase"], int(d["observations"]))


def episode_file(index: int) -> str:
    """Dataset-relative path of robot episode ``index``."""
    return f"{CAPTURE_DIR}/episode-{index:04d}.mcap"


CALIBRATION_FILE = f"{CAPTURE_DIR}/calibration.mcap"


@dataclass(frozen=True)
class Manifest:
    """The typed content of ``njf-dataset.json``."""

    name: str
    robot: RobotSpec
    cameras: tuple[CameraSpec, ...]
    episodes: tuple[EpisodeSpec, ...]
    board: dict | None = None
    world_frame: str = "board"
    provenance: dict = field(default_factory=dict)
    created_at: str = field(default_factory=lambda: datetime.now(timezone.utc).isoformat(timespec="seconds"))
    format_version: str = FORMAT_VERSION

    def episodes_of(self, phase: Phase) -> list[EpisodeSpec]:
        return [e for e in self.episodes if e.phase == phase]

    def camera(self, camera_id: str) -> CameraSpec:
        for cam in self.cameras:
            if cam.id == camera_id:
                return cam
        raise DatasetError(f"camera {camera_id!r} is not in the manifest (cameras: {', '.join(self.camera_ids)})")

    @property
    def camera_ids(self) -> list[str]:
        return [c.id for c in self.cameras]

    def to_json(self) -> dict:
        return {
            "format_version": self.format_version,
            "name": self.name,
            "created_at": self.created_at,
            "robot": self.robot.to_json(),
            "cameras": [c.to_json() for c in self.cameras],
            "episodes": [e.to_json() for e in self.episodes],
            "board": self.board,
            "world_frame": self.world_frame,
            "provenance": self.provenance,
        }

    @classmethod
    def from_json(cls, d: dict) -> Manifest:
        return cls(
            name=d["name"],
            robot=RobotSpec.from_json(d["robot"]),
            cameras=tuple(CameraSpec.from_json(c) for c in d["cameras"]),
            episodes=tuple(EpisodeSpec.from_json(e) for e in d["episodes"]),
            board=d.get("board"),
            world_frame=d.get("world_frame", "board"),
            provenance=d.get("provenance", {}),
            created_at=d["created_at"],
            format_version=d["format_version"],
        )


def _check_consistent(manifest: Manifest, source: Path | str) -> None:
    """What the schema cannot say: unique ids, ordered ranges, one file per episode."""
    for what, ids in (
        ("camera", [c.id for c in manifest.cameras]),
        ("episode", [e.id for e in manifest.episodes]),
        ("episode file", [e.file for e in manifest.episodes]),
        ("command", manifest.robot.command_names),
    ):
        dupes = sorted({i for i in ids if ids.count(i) > 1})
        if dupes:
            raise DatasetError(f"{source}: {what} {dupes[0]!r} appears more than once; ids must be unique")
    for c in manifest.robot.commands:
        if not c.safe_min < c.safe_max:
            raise DatasetError(
                f"{source}: command {c.name!r} has safe_min {c.safe_min} >= safe_max {c.safe_max}; "
                "give a range with min < max"
            )


class Dataset:
    """An njf dataset directory. Use :meth:`create` or :meth:`open`, not the constructor."""

    def __init__(self, root: Path, manifest: Manifest):
        self.root = Path(root)
        self.manifest = manifest

    @property
    def manifest_path(self) -> Path:
        return self.root / MANIFEST_NAME

    def path(self, relative: str) -> Path:
        """Absolute path of a dataset-relative path (always written with '/')."""
        return self.root / relative

    @classmethod
    def create(cls, root: Path | str, manifest: Manifest) -> Dataset:
        """Make a new dataset directory with ``manifest``; refuses to overwrite anything."""
        root = Path(root)
        if (root / MANIFEST_NAME).exists():
            raise DatasetError(f"{root} is already an njf dataset; open it, or choose a new path")
        if root.exists() and any(root.iterdir()):
            raise DatasetError(f"{root} exists and is not empty; choose a new path for the dataset")
        _check_consistent(manifest, root / MANIFEST_NAME)
        # Validate before creating anything so a bad manifest leaves no directory behind.
        validate(manifest.to_json(), MANIFEST_SCHEMA, root / MANIFEST_NAME)
        root.mkdir(parents=True, exist_ok=True)
        write_json_atomic(root / MANIFEST_NAME, manifest.to_json(), MANIFEST_SCHEMA)
        return cls(root, manifest)

    @classmethod
    def open(cls, root: Path | str) -> Dataset:
        """Open an existing dataset: version check first (its message is the useful one), then schema."""
        root = Path(root)
        manifest_path = root / MANIFEST_NAME
        if not root.is_dir():
            raise DatasetError(f"{root} is not a directory; give the path of an njf dataset")
        if not manifest_path.is_file():
            raise DatasetError(
                f"{root} has no {MANIFEST_NAME}; it is not an njf dataset (create one with `njf capture`)"
            )
        raw = read_json(manifest_path)
        if not isinstance(raw, dict) or "format_version" not in raw:
            raise DatasetError(f"{manifest_path} has no format_version; it is not an njf manifest")
        check_format_version(raw["format_version"], manifest_path)
        validate(raw, MANIFEST_SCHEMA, manifest_path)
        manifest = Manifest.from_json(raw)
        _check_consistent(manifest, manifest_path)
        return cls(root, manifest)

    def update_manifest(self, manifest: Manifest) -> None:
        """Replace the manifest atomically (validated first)."""
        _check_consistent(manifest, self.manifest_path)
        write_json_atomic(self.manifest_path, manifest.to_json(), MANIFEST_SCHEMA)
        self.manifest = manifest

    def with_manifest(self, **changes: Any) -> Manifest:
        """A copy of the manifest with ``changes`` applied (not yet written)."""
        return replace(self.manifest, **changes)

    def summary(self) -> dict:
        """What `njf info` shows."""
        m = self.manifest
        robot_eps = m.episodes_of("robot")
        return {
            "path": str(self.root),
            "name": m.name,
            "format_version": m.format_version,
            "created_at": m.created_at,
            "robot": m.robot.name,
            "robot_source": m.robot.source,
            "commands": [c.to_json() for c in m.robot.commands],
            "cameras": [c.to_json() for c in m.cameras],
            "episodes": len(robot_eps),
            "steps": sum(e.steps for e in robot_eps),
            "calibration_views": sum(e.observations for e in m.episodes_of("calibration")),
            "board": m.board,
            "world_frame": m.world_frame,
            "provenance": m.provenance,
        }
