"""Read an episode MCAP back as typed observations, checking everything it reads.

The reader never silently returns fewer frames than the file claims: a truncated file,
a corrupt chunk, a missing topic, a missing message, or an image whose size disagrees
with its camera's calibration raises :class:`CaptureFileError` naming the file, the topic
and what was expected. For a damaged file it says how many complete observations could
still be recovered, in the spirit of ``mcap recover``.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from pathlib import Path

import cv2
import numpy as np
from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.JointStates_pb2 import JointStates
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import InvalidMagic
from mcap.reader import NonSeekingReader, SeekingReader

from njf_data.capture import topics
from njf_data.capture.types import CameraFrame, CameraInfo, EpisodeInfo, Observation
from njf_data.dataset import check_format_version
from njf_data.errors import CaptureFileError, NjfError

_RECAPTURE = "recapture it (rerunning the capture command re-records episodes whose files changed)"


def _decode(message_class: type, data: bytes, path: Path, topic: str, index: int):
    try:
        return message_class.FromString(data)
    except DecodeError as e:
        raise CaptureFileError(f"{path}: message {index} on {topic} is not a valid {message_class.DESCRIPTOR.full_name}"
                               f" ({e}); {_RECAPTURE}") from None


def _camera_from_calibration(msg: CameraCalibration) -> CameraInfo:
    return CameraInfo(msg.frame_id, msg.width, msg.height, np.asarray(msg.K, dtype=np.float64).reshape(3, 3),
                      np.asarray(msg.D, dtype=np.float64), msg.distortion_model)


def count_recoverable(path: Path) -> int:
    """Complete observations readable from the start of a damaged file, by a linear scan."""
    per_topic: dict[str, int] = {}
    try:
        with open(path, "rb") as f:
            for _, channel, message in NonSeekingReader(f, validate_crcs=True).iter_messages(log_time_order=False):
                if channel.topic != topics.EVENTS_TOPIC:
                    per_topic[channel.topic] = max(per_topic.get(channel.topic, 0), message.sequence + 1)
    except Exception:  # noqa: BLE001 - scanning stops at the first damaged record, by design
        pass
    return min(per_topic.values()) if per_topic else 0


class EpisodeReader:
    """An open episode file. :attr:`info` comes from its metadata; iterate for observations."""

    def __init__(self, path: Path | str):
        self.path = Path(path)
        if not self.path.is_file():
            raise CaptureFileError(f"{self.path} does not exist; check the path or recapture the episode")
        self._file = open(self.path, "rb")
        try:
            self._reader = SeekingReader(self._file, validate_crcs=True)
        except (InvalidMagic, Exception) as e:  # noqa: BLE001 - anything here means "not an MCAP file"
            self._file.close()
            raise CaptureFileError(f"{self.path} is not an MCAP file ({e}); {_RECAPTURE}") from None
        try:
            summary = self._reader.get_summary()
            metadata = {m.name: m.metadata for m in self._reader.iter_metadata()}
        except Exception as e:  # noqa: BLE001 - a damaged footer or summary shows up as any of several errors
            self._file.close()
            raise CaptureFileError(
                f"{self.path} is truncated or damaged (no valid MCAP footer/summary: {e}); "
                f"{count_recoverable(self.path)} complete observations are recoverable; {_RECAPTURE}") from None
        if summary is None:
            self._file.close()
            raise CaptureFileError(f"{self.path} has no MCAP summary section; it was not written by njf; {_RECAPTURE}")
        self.info = self._read_info(metadata)
        self._check_topics(summary)

    def _read_info(self, metadata: dict) -> EpisodeInfo:
        if topics.EPISODE_METADATA not in metadata:
            raise CaptureFileError(f"{self.path} has no {topics.EPISODE_METADATA!r} metadata record; "
                                   "it is not an njf episode file (import other recordings with `njf capture import`)")
        if topics.EPISODE_END_METADATA not in metadata:
            raise CaptureFileError(f"{self.path} was not closed cleanly (no {topics.EPISODE_END_METADATA!r} record); "
                                   f"{_RECAPTURE}")
        head = metadata[topics.EPISODE_METADATA]
        try:
            check_format_version(head["format_version"], self.path)
            cameras = {c["camera_id"]: CameraInfo.from_json(c) for c in json.loads(head["cameras"])}
            info = EpisodeInfo(str(self.path), head["episode_id"], head["phase"], json.loads(head["command_names"]),
                               cameras, int(metadata[topics.EPISODE_END_METADATA]["observations"]),
                               head["format_version"])
        except NjfError:
            raise
        except (KeyError, ValueError, TypeError) as e:
            raise CaptureFileError(f"{self.path}: metadata record {topics.EPISODE_METADATA!r} is malformed ({e}); "
                                   f"{_RECAPTURE}") from None
        return info

    def _check_topics(self, summary) -> None:
        """Every data topic must exist and hold exactly one message per observation."""
        by_topic = {c.topic: c for c in summary.channels.values()}
        counts = summary.statistics.channel_message_counts if summary.statistics else {}
        for topic in topics.data_topics(self.info.camera_ids):
            channel = by_topic.get(topic)
            if channel is None:
                raise CaptureFileError(f"{self.path}: topic {topic} is missing (expected for every camera the file "
                                       f"declares: {', '.join(self.info.camera_ids)}); {_RECAPTURE}")
            found = counts.get(channel.id, 0)
            if found != self.info.observations:
                raise CaptureFileError(f"{self.path}: topic {topic} has {found} messages, expected "
                                       f"{self.info.observations} (one per observation); {_RECAPTURE}")

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> EpisodeReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _messages(self, wanted: list[str]):
        try:
            yield from self._reader.iter_messages(topics=wanted, log_time_order=True)
        except NjfError:
            raise
        except Exception as e:  # noqa: BLE001 - CRC, decompression and record errors all mean corruption
            raise CaptureFileError(f"{self.path} is corrupt ({type(e).__name__}: {e}); "
                                   f"{count_recoverable(self.path)} complete observations are recoverable; "
                                   f"{_RECAPTURE}") from None

    def observations(self, cameras: Sequence[str] | None = None) -> Iterator[Observation]:
        """Yield every observation in order, decoding only ``cameras`` (default: all)."""
        camera_ids = list(cameras) if cameras is not None else self.info.camera_ids
        unknown = [c for c in camera_ids if c not in self.info.cameras]
        if unknown:
            raise CaptureFileError(f"{self.path} has no camera {unknown[0]!r} (it has {', '.join(self.info.camera_ids)})")
        wanted = topics.data_topics(camera_ids)
        pending: dict[str, object] = {}
        current = 0
        for _, channel, message in self._messages(wanted):
            if message.sequence != current:
                if message.sequence != current + 1 or len(pending) != len(wanted):
                    self._missing(current, wanted, pending, channel.topic, message.sequence)
                yield self._assemble(current, pending, camera_ids)
                pending, current = {}, current + 1
            if channel.topic in pending:
                raise CaptureFileError(f"{self.path}: {channel.topic} has two messages for observation {current}; "
                                       f"{_RECAPTURE}")
            pending[channel.topic] = message
        if len(pending) != len(wanted) or current + 1 != self.info.observations:
            self._missing(current, wanted, pending, None, None)
        yield self._assemble(current, pending, camera_ids)

    def _missing(self, index: int, wanted: list[str], pending: dict, topic: str | None, sequence: int | None) -> None:
        lacking = [t for t in wanted if t not in pending]
        if lacking:
            raise CaptureFileError(f"{self.path}: observation {index} has no message on {lacking[0]}; {_RECAPTURE}")
        if sequence is not None:
            raise CaptureFileError(f"{self.path}: {topic} jumps from observation {index} to {sequence}; {_RECAPTURE}")
        raise CaptureFileError(f"{self.path}: found {index + 1} observations, its metadata says "
                               f"{self.info.observations}; {_RECAPTURE}")

    def _assemble(self, index: int, messages: dict, camera_ids: list[str]) -> Observation:
        command_msg = _decode(JointStates, messages[topics.COMMAND_TOPIC].data, self.path, topics.COMMAND_TOPIC, index)
        names = [j.name for j in command_msg.joints]
        if names != self.info.command_names:
            raise CaptureFileError(f"{self.path}: {topics.COMMAND_TOPIC} observation {index} names {names}, "
                                   f"expected {self.info.command_names}; {_RECAPTURE}")
        command = np.array([j.position for j in command_msg.joints], dtype=np.float64)
        timestamp = messages[topics.COMMAND_TOPIC].log_time
        frames = {c: self._frame(c, index, messages) for c in camera_ids}
        return Observation(index, timestamp, command, frames)

    def _frame(self, camera_id: str, index: int, messages: dict) -> CameraFrame:
        color_t, depth_t, calib_t = topics.camera_topics(camera_id)
        calibration = _camera_from_calibration(
            _decode(CameraCalibration, messages[calib_t].data, self.path, calib_t, index))
        expected = f"{calibration.width}x{calibration.height} as {calib_t} says"
        color = _decode(CompressedImage, messages[color_t].data, self.path, color_t, index)
        bgr = cv2.imdecode(np.frombuffer(color.data, np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:
            raise CaptureFileError(f"{self.path}: {color_t} observation {index} is not a decodable "
                                   f"{color.format or 'image'}; {_RECAPTURE}")
        if bgr.shape[:2] != (calibration.height, calibration.width):
            raise CaptureFileError(f"{self.path}: {color_t} observation {index} is {bgr.shape[1]}x{bgr.shape[0]}, "
                                   f"expected {expected}")
        depth = _decode(RawImage, messages[depth_t].data, self.path, depth_t, index)
        if (depth.width, depth.height) != (calibration.width, calibration.height):
            raise CaptureFileError(f"{self.path}: {depth_t} observation {index} is {depth.width}x{depth.height}, "
                                   f"expected {expected}")
        if depth.encoding != topics.DEPTH_ENCODING or len(depth.data) != depth.width * depth.height * 2:
            raise CaptureFileError(f"{self.path}: {depth_t} observation {index} is {depth.encoding} with "
                                   f"{len(depth.data)} bytes, expected {topics.DEPTH_ENCODING} with "
                                   f"{depth.width * depth.height * 2}")
        depth_mm = np.frombuffer(depth.data, dtype="<u2").reshape(depth.height, depth.width).astype(np.uint16)
        return CameraFrame(camera_id, messages[color_t].log_time, np.ascontiguousarray(bgr[..., ::-1]), depth_mm,
                           calibration)


def read_episode(path: Path | str, cameras: Sequence[str] | None = None) -> tuple[EpisodeInfo, list[Observation]]:
    """Read a whole (small) episode into memory. For long episodes iterate an :class:`EpisodeReader`."""
    with EpisodeReader(path) as reader:
        return reader.info, list(reader.observations(cameras))


def verify_episode(path: Path | str) -> EpisodeInfo:
    """Decode every message of an episode without keeping it; raise on the first problem."""
    with EpisodeReader(path) as reader:
        for _ in reader.observations():
            pass
        return reader.info
