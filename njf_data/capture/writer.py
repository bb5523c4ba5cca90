"""Write one episode (or calibration session) to an MCAP file with Foxglove schemas.

Frames stream to disk as they are written, so memory stays flat however long the
episode. The file is written as ``<name>.partial`` and renamed on a clean close; an
exception inside the ``with`` block removes it, so a failed capture leaves nothing behind.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from types import TracebackType
from typing import Mapping, Sequence

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.Event_pb2 import Event
from foxglove_schemas_protobuf.JointState_pb2 import JointState
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set

from njf_data import __version__
from njf_data.capture import topics
from njf_data.capture.types import CameraInfo
from njf_data.dataset import FORMAT_VERSION

RGBD = tuple[np.ndarray, np.ndarray]  # (rgb (H,W,3) uint8, depth_mm (H,W) uint16)


def _timestamp(ns: int) -> Timestamp:
    return Timestamp(seconds=ns // 1_000_000_000, nanos=ns % 1_000_000_000)


def calibration_message(camera: CameraInfo, timestamp_ns: int) -> CameraCalibration:
    K = camera.K.astype(np.float64)
    P = np.hstack([K, np.zeros((3, 1))])
    return CameraCalibration(timestamp=_timestamp(timestamp_ns), frame_id=camera.camera_id, width=camera.width,
                             height=camera.height, distortion_model=camera.distortion_model,
                             D=camera.distortion.tolist(), K=K.ravel().tolist(), R=np.eye(3).ravel().tolist(),
                             P=P.ravel().tolist())


class EpisodeWriter:
    """Streams observations of one episode into ``path``.

    Use as a context manager; call :meth:`write_observation` once per observation, in
    order. ``png_compression`` trades size for speed (0-9, OpenCV's scale).
    """

    def __init__(self, path: Path | str, *, episode_id: str, phase: str, command_names: Sequence[str],
                 cameras: Sequence[CameraInfo], png_compression: int = 1, chunk_size: int = 4 << 20):
        if not cameras:
            raise ValueError("an episode needs at least one camera")
        if len({c.camera_id for c in cameras}) != len(cameras):
            raise ValueError("camera ids must be unique")
        self.path = Path(path)
        self.partial_path = self.path.with_name(self.path.name + ".partial")
        self.command_names = list(command_names)
        self.cameras = {c.camera_id: c for c in cameras}
        self.png_params = [cv2.IMWRITE_PNG_COMPRESSION, int(png_compression)]
        self.observations = 0
        self.last_timestamp_ns: int | None = None
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = open(self.partial_path, "wb")
        self._mcap = McapWriter(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._mcap.start(profile="", library=f"njf {__version__}")
        self._channels: dict[str, int] = {}
        self._schema_ids: dict[str, int] = {}
        self._register(topics.EVENTS_TOPIC, Event)
        self._register(topics.COMMAND_TOPIC, JointStates)
        for camera_id in self.cameras:
            self._register(topics.color_topic(camera_id), CompressedImage)
            self._register(topics.depth_topic(camera_id), RawImage)
            self._register(topics.calibration_topic(camera_id), CameraCalibration)
        self.episode_id, self.phase = episode_id, phase
        self._mcap.add_metadata(topics.EPISODE_METADATA, {
            "episode_id": episode_id, "phase": phase, "format_version": FORMAT_VERSION,
            "command_names": json.dumps(self.command_names),
            "cameras": json.dumps([c.to_json() for c in cameras]),
        })

    def _register(self, topic: str, message_class: type) -> None:
        name = message_class.DESCRIPTOR.full_name
        if name not in self._schema_ids:
            self._schema_ids[name] = self._mcap.register_schema(
                name=name, encoding="protobuf", data=build_file_descriptor_set(message_class).SerializeToString())
        self._channels[topic] = self._mcap.register_channel(
            topic=topic, message_encoding=MessageEncoding.Protobuf, schema_id=self._schema_ids[name])

    def _write(self, topic: str, message: object, timestamp_ns: int, sequence: int) -> None:
        self._mcap.add_message(channel_id=self._channels[topic], log_time=timestamp_ns, publish_time=timestamp_ns,
                               sequence=sequence, data=message.SerializeToString())

    def _event(self, kind: str, timestamp_ns: int, sequence: int, **extra: object) -> None:
        fields = {"kind": kind, "phase": self.phase, "episode_id": self.episode_id, **extra}
        event = Event(start_time=_timestamp(timestamp_ns), end_time=_timestamp(timestamp_ns),
                      metadata=[KeyValuePair(key=k, value=str(v)) for k, v in fields.items()])
        self._write(topics.EVENTS_TOPIC, event, timestamp_ns, sequence)

    def write_observation(self, timestamp_ns: int, command: Sequence[float], images: Mapping[str, RGBD]) -> int:
        """Write one settled observation: the command it settled at and every camera's RGB-D.

        Returns the observation's index. Timestamps must increase.
        """
        command = np.asarray(command, dtype=np.float64)
        if command.shape != (len(self.command_names),):
            raise ValueError(f"command has shape {command.shape}, expected ({len(self.command_names)},)")
        if set(images) != set(self.cameras):
            raise ValueError(f"images are for cameras {sorted(images)}, expected {sorted(self.cameras)}")
        if self.last_timestamp_ns is not None and timestamp_ns <= self.last_timestamp_ns:
            raise ValueError(f"timestamp {timestamp_ns} does not increase (last was {self.last_timestamp_ns})")
        index = self.observations
        if index == 0:
            self._event("episode_start", timestamp_ns, 0)
        self._event("settled", timestamp_ns, index, step=index)
        joints = [JointState(name=n, position=float(v)) for n, v in zip(self.command_names, command)]
        self._write(topics.COMMAND_TOPIC, JointStates(timestamp=_timestamp(timestamp_ns), joints=joints),
                    timestamp_ns, index)
        for camera_id, camera in self.cameras.items():
            rgb, depth_mm = images[camera_id]
            self._write_camera(camera, np.asarray(rgb), np.asarray(depth_mm), timestamp_ns, index)
        self.observations += 1
        self.last_timestamp_ns = timestamp_ns
        return index

    def _write_camera(self, camera: CameraInfo, rgb: np.ndarray, depth_mm: np.ndarray, timestamp_ns: int,
                      index: int) -> None:
        size = (camera.height, camera.width)
        if rgb.dtype != np.uint8 or rgb.shape != size + (3,):
            raise ValueError(f"camera {camera.camera_id}: rgb is {rgb.dtype} {rgb.shape}, expected uint8 {size + (3,)}")
        if depth_mm.dtype != np.uint16 or depth_mm.shape != size:
            raise ValueError(f"camera {camera.camera_id}: depth is {depth_mm.dtype} {depth_mm.shape}, "
                             f"expected uint16 millimetres {size} (convert metres with metres_to_mm)")
        ok, png = cv2.imencode(".png", np.ascontiguousarray(rgb[..., ::-1]), self.png_params)
        if not ok:
            raise RuntimeError(f"OpenCV could not encode camera {camera.camera_id}'s image as PNG")
        stamp = _timestamp(timestamp_ns)
        self._write(topics.color_topic(camera.camera_id),
                    CompressedImage(timestamp=stamp, frame_id=camera.camera_id, format=topics.COLOR_FORMAT,
                                    data=png.tobytes()), timestamp_ns, index)
        self._write(topics.depth_topic(camera.camera_id),
                    RawImage(timestamp=stamp, frame_id=camera.camera_id, width=camera.width, height=camera.height,
                             encoding=topics.DEPTH_ENCODING, step=camera.width * 2,
                             data=depth_mm.astype("<u2").tobytes()), timestamp_ns, index)
        self._write(topics.calibration_topic(camera.camera_id), calibration_message(camera, timestamp_ns),
                    timestamp_ns, index)

    def close(self) -> None:
        """Finish the file and move it into place."""
        if self._file.closed:
            return
        if self.observations == 0:
            self.abort()
            raise ValueError(f"{self.path}: an episode needs at least one observation")
        self._event("episode_end", self.last_timestamp_ns, self.observations - 1, observations=self.observations)
        self._mcap.add_metadata(topics.EPISODE_END_METADATA, {"observations": str(self.observations)})
        self._mcap.finish()
        self._file.close()
        os.replace(self.partial_path, self.path)

    def abort(self) -> None:
        """Drop the partial file."""
        if not self._file.closed:
            self._file.close()
        self.partial_path.unlink(missing_ok=True)

    def __enter__(self) -> EpisodeWriter:
        return self

    def __exit__(self, exc_type: type | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()
