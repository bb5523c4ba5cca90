"""The topic mapping of `njf capture import`: which topics are which camera and command.

A mapping is a JSON, TOML or YAML file checked against ``schemas/import-mapping.schema.json``
(docs/real-rigs.md shows one). It is plain data here; :mod:`njf_data.capture.importer`
applies it to a recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from njf_data.dataset import CommandChannel
from njf_data.errors import NjfError, SchemaError
from njf_data.jsonio import validate
from njf_data.settings_file import read_settings_document

MAPPING_SCHEMA = "import-mapping.schema.json"
DEFAULT_TOLERANCE_S = 0.05
DEFAULT_DEPTH_SCALE_M = 0.001
DEFAULT_MIN_CHANGE = 1e-9


@dataclass(frozen=True)
class CameraTopics:
    """One camera: its id in the dataset and the topics of its streams."""

    camera_id: str
    color: str
    depth: str
    camera_info: str | None
    K: np.ndarray | None  # (3, 3) when the recording has no camera_info topic
    depth_scale_m: float

    def streams(self) -> dict[str, str]:
        """Stream name -> topic, for the streams read from the recording."""
        streams = {"color": self.color, "depth": self.depth}
        if self.camera_info is not None:
            streams["camera_info"] = self.camera_info
        return streams


@dataclass(frozen=True)
class Mapping:
    robot_name: str
    robot_source: Literal["real", "sim"]
    cameras: tuple[CameraTopics, ...]
    command_topic: str
    command_field: str
    channels: tuple[CommandChannel, ...]
    settled_topic: str | None
    settle_time_s: float | None
    min_change: float
    tolerance_s: float
    clock: Literal["header", "log_time"]
    document: dict  # the file's content, kept for the stage parameters

    @property
    def tolerance_ns(self) -> int:
        return int(round(self.tolerance_s * 1e9))

    def topics(self) -> list[str]:
        """Every topic the mapping reads."""
        found = [self.command_topic] + ([self.settled_topic] if self.settled_topic else [])
        for camera in self.cameras:
            found += list(camera.streams().values())
        return found


def read_mapping_document(path: Path | str) -> dict:
    """The mapping file's content: TOML for a ``.toml`` file, YAML for ``.yaml``/``.yml``, JSON otherwise."""
    return read_settings_document(path, "mapping file", SchemaError)


def parse_mapping(document: dict[str, Any], source: Path | str) -> Mapping:
    """Validate ``document`` against the schema and the rules it cannot state."""
    validate(document, MAPPING_SCHEMA, source)
    cameras = []
    for c in document["cameras"]:
        if "camera_info" not in c and "K" not in c:
            raise SchemaError(f"{source}: camera {c['id']} has neither camera_info nor K; name its CameraInfo "
                              "topic or give K")
        K = np.asarray(c["K"], dtype=np.float64).reshape(3, 3) if "K" in c else None
        cameras.append(CameraTopics(c["id"], c["color"], c["depth"], c.get("camera_info"), K,
                                    float(c.get("depth_scale_m", DEFAULT_DEPTH_SCALE_M))))
    ids = [c.camera_id for c in cameras]
    if len(set(ids)) != len(ids):
        raise SchemaError(f"{source}: camera ids must be unique, got {ids}")
    commands = document["commands"]
    channels = tuple(CommandChannel(ch["name"], ch["unit"], float(ch["safe_min"]), float(ch["safe_max"]))
                     for ch in commands["channels"])
    for channel in channels:
        if not channel.safe_min < channel.safe_max:
            raise SchemaError(f"{source}: command {channel.name!r} has safe_min >= safe_max; give min < max")
    steps = document["steps"]
    robot = document.get("robot", {})
    return Mapping(
        robot_name=robot.get("name", "imported"), robot_source=robot.get("source", "real"),
        cameras=tuple(cameras), command_topic=commands["topic"], command_field=commands.get("field", "position"),
        channels=channels, settled_topic=steps.get("settled_topic"), settle_time_s=steps.get("settle_time_s"),
        min_change=float(steps.get("min_change", DEFAULT_MIN_CHANGE)),
        tolerance_s=float(document.get("tolerance_s", DEFAULT_TOLERANCE_S)),
        clock=document.get("clock", "header"), document=document)


def load_mapping(path: Path | str) -> Mapping:
    return parse_mapping(read_mapping_document(path), path)
