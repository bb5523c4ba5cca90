"""The topic layout of an episode MCAP (docs/format.md, "Capture files").

Per camera three sibling topics share one ``frame_id`` (the camera id). Every message of
observation ``t`` on a data topic has MCAP ``sequence == t`` and ``log_time`` equal to
the observation's timestamp, so a reader groups observations without guessing.
"""

from __future__ import annotations

EVENTS_TOPIC = "/capture/events"
COMMAND_TOPIC = "/robot/command"

COLOR_SCHEMA = "foxglove.CompressedImage"
DEPTH_SCHEMA = "foxglove.RawImage"
CALIBRATION_SCHEMA = "foxglove.CameraCalibration"
COMMAND_SCHEMA = "foxglove.JointStates"
EVENT_SCHEMA = "foxglove.Event"

# MCAP metadata records: written at the start and at a clean close of an episode file.
EPISODE_METADATA = "njf.episode"
EPISODE_END_METADATA = "njf.episode.end"

DEPTH_ENCODING = "16UC1"  # uint16 millimetres, little-endian, 0 = invalid
COLOR_FORMAT = "png"


def color_topic(camera_id: str) -> str:
    return f"/camera/{camera_id}/color"


def depth_topic(camera_id: str) -> str:
    return f"/camera/{camera_id}/depth"


def calibration_topic(camera_id: str) -> str:
    return f"/camera/{camera_id}/calibration"


def camera_topics(camera_id: str) -> tuple[str, str, str]:
    return color_topic(camera_id), depth_topic(camera_id), calibration_topic(camera_id)


def data_topics(camera_ids: list[str]) -> list[str]:
    """Topics with exactly one message per observation."""
    topics = [COMMAND_TOPIC]
    for camera_id in camera_ids:
        topics.extend(camera_topics(camera_id))
    return topics
