"""The capture protocol, and the driver interface a rig implements to be captured.

The paper's protocol ("Dataset Collection"): draw u_0 uniformly in the safe range, let
the robot settle, capture every camera; then repeatedly draw δu_t uniformly within a
per-channel bound, command u_{t+1} = clip(u_t + δu_t), settle, capture. Before the robot
episodes, a calibration session records the board in several poses.

A rig is anything that implements :class:`CaptureDriver`: the bundled sim is one, a real
robot with RealSense cameras is another. The protocol code here is the same for both.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from pathlib import Path
from typing import Callable, Mapping, Protocol

import numpy as np

from njf_data.capture.types import CameraInfo
from njf_data.capture.writer import RGBD, EpisodeWriter
from njf_data.dataset import CommandChannel


class EpisodeObserver(Protocol):
    """Sees every observation a driver captures; the sim uses one to record ground truth."""

    def observed(self, index: int, command: np.ndarray) -> None:
        """Called right after observation ``index`` was captured, the robot still at rest."""

    def finish(self) -> Mapping:
        """Write what is still pending; return a small summary for the stage record."""


class CaptureDriver(ABC):
    """A robot and its cameras, as the capture protocol uses them.

    Implement the abstract methods (a few dozen lines for a typical rig); the protocol
    calls them in this order: :meth:`send_command`, :meth:`wait_until_settled`,
    :meth:`capture`, and repeats. Commands are raw (the robot's own units).
    """

    robot_name: str = "robot"
    source: str = "real"
    board: dict | None = None  # the calibration board spec (docs/format.md), if the rig has one

    @abstractmethod
    def channels(self) -> list[CommandChannel]:
        """The command channels with their safe ranges, in command-vector order."""

    @abstractmethod
    def cameras(self) -> list[CameraInfo]:
        """Every camera's id, size and intrinsics (as the camera reports them)."""

    @abstractmethod
    def send_command(self, command: np.ndarray) -> None:
        """Send the raw command vector (n,) to the robot; return at once."""

    @abstractmethod
    def wait_until_settled(self) -> None:
        """Block until the robot is at rest (or a time limit passed)."""

    @abstractmethod
    def capture(self) -> dict[str, RGBD]:
        """One RGB-D frame from every camera: id -> (rgb (H,W,3) uint8, depth (H,W) uint16 mm)."""

    @abstractmethod
    def clock_ns(self) -> int:
        """Timestamp for the observation just captured, in ns."""

    def reset(self, seed: int) -> None:
        """Prepare a new episode; a simulated rig reseeds and resets itself so units are reproducible."""

    def present_calibration_view(self, index: int, total: int) -> None:
        """Put the calibration board in its ``index``-th pose (a real rig asks a person to)."""
        raise NotImplementedError(f"{type(self).__name__} cannot record a calibration session")

    def observer(self, episode_id: str, phase: str, output: Callable[[str], Path]) -> EpisodeObserver | None:
        """An observer for the episode about to be recorded, or None (real rigs).

        It writes its files through ``output(dataset_relative_path)``, which gives a path in
        the unit's staging folder, so they are committed with the episode.
        """
        return None

    def close(self) -> None:
        """Release the robot and cameras."""


def sample_initial_command(rng: np.random.Generator, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    """u_0 ~ U(safe range), per channel."""
    return rng.uniform(low, high)


def sample_next_command(rng: np.random.Generator, command: np.ndarray, low: np.ndarray, high: np.ndarray,
                        delta_fraction: float, channels_per_step: int | None = None) -> np.ndarray:
    """u_{t+1} = clip(u_t + δu), δu ~ U(-b, b) per channel with b = delta_fraction x the channel's range.

    ``channels_per_step`` k < n: only k channels, drawn at random each step, move; the rest hold.
    A robot whose proximal joints swamp the image motion of its distal ones then shows each
    distal joint's motion on its own in some steps. None (or k >= n) moves every channel and
    draws exactly the same numbers as before the option existed.
    """
    bound = delta_fraction * (high - low)
    delta = rng.uniform(-bound, bound)
    if channels_per_step is not None and channels_per_step < len(command):
        held = rng.choice(len(command), len(command) - channels_per_step, replace=False)
        delta[held] = 0.0
    return np.clip(command + delta, low, high)


def _observe(driver: CaptureDriver, writer: EpisodeWriter, observer: EpisodeObserver | None,
             command: np.ndarray) -> None:
    images = driver.capture()
    index = writer.write_observation(driver.clock_ns(), command, images)
    if observer is not None:
        observer.observed(index, command)


def record_robot_episode(driver: CaptureDriver, writer: EpisodeWriter, rng: np.random.Generator, steps: int,
                         delta_fraction: float, observer: EpisodeObserver | None = None,
                         channels_per_step: int | None = None) -> np.ndarray:
    """Run one episode of ``steps`` random command changes (steps + 1 observations).

    Returns the (steps + 1, n) raw commands the robot settled at.
    """
    low = np.array([c.safe_min for c in driver.channels()])
    high = np.array([c.safe_max for c in driver.channels()])
    command = sample_initial_command(rng, low, high)
    commands = []
    for step in range(steps + 1):
        if step > 0:
            command = sample_next_command(rng, command, low, high, delta_fraction, channels_per_step)
        driver.send_command(command)
        driver.wait_until_settled()
        _observe(driver, writer, observer, command)
        commands.append(command)
    return np.array(commands)


def record_calibration_session(driver: CaptureDriver, writer: EpisodeWriter, views: int,
                               observer: EpisodeObserver | None = None) -> None:
    """Record ``views`` observations of the calibration board, the robot resting mid-range."""
    low = np.array([c.safe_min for c in driver.channels()])
    high = np.array([c.safe_max for c in driver.channels()])
    rest = (low + high) / 2
    driver.send_command(rest)
    driver.wait_until_settled()
    for view in range(views):
        driver.present_calibration_view(view, views)
        _observe(driver, writer, observer, rest)
