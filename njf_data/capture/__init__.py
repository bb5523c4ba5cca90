"""Capture files: one MCAP per episode with Foxglove schemas (see docs/format.md)."""

from njf_data.capture.reader import EpisodeReader, read_episode, verify_episode
from njf_data.capture.types import CameraFrame, CameraInfo, EpisodeInfo, Observation, metres_to_mm
from njf_data.capture.writer import EpisodeWriter

__all__ = ["CameraFrame", "CameraInfo", "EpisodeInfo", "EpisodeReader", "EpisodeWriter", "Observation",
           "metres_to_mm", "read_episode", "verify_episode"]
