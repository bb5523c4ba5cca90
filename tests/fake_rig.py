"""A deterministic fake rig: two 'cameras' watching a textured square the commands move.

It shows what a driver has to implement, and lets the capture protocol be tested
without the sim.
"""

from __future__ import annotations

import numpy as np

from njf_data.capture import CameraInfo
from njf_data.capture.protocol import CaptureDriver
from njf_data.dataset import CommandChannel


class FakeRig(CaptureDriver):
    robot_name = "fake-square"
    source = "sim"

    def __init__(self, width: int = 32, height: int = 24, cameras: int = 2):
        self.width, self.height, self.n_cameras = width, height, cameras
        self.command = np.zeros(2)
        self.clock = 0
        self.sent: list[np.ndarray] = []

    def channels(self) -> list[CommandChannel]:
        return [CommandChannel("x", "m", -1.0, 1.0), CommandChannel("y", "m", -1.0, 1.0)]

    def cameras(self) -> list[CameraInfo]:
        K = np.array([[20.0, 0, (self.width - 1) / 2], [0, 20.0, (self.height - 1) / 2], [0, 0, 1]])
        return [CameraInfo(f"cam{i:02d}", self.width, self.height, K, np.zeros(5)) for i in range(self.n_cameras)]

    def reset(self, seed: int) -> None:
        self.texture = np.random.default_rng(seed).integers(0, 256, (8, 8, 3), dtype=np.uint8)
        self.clock = 1_700_000_000_000_000_000 + seed % 1000 * 1_000_000_000

    def send_command(self, command: np.ndarray) -> None:
        self.command = np.asarray(command, dtype=float)
        self.sent.append(self.command)

    def wait_until_settled(self) -> None:
        self.clock += 250_000_000

    def capture(self) -> dict:
        images = {}
        for i, camera in enumerate(self.cameras()):
            rgb = np.full((self.height, self.width, 3), 40 * i, np.uint8)
            x = int((self.command[0] + 1) / 2 * (self.width - 8))
            y = int((self.command[1] + 1) / 2 * (self.height - 8))
            rgb[y:y + 8, x:x + 8] = self.texture
            depth = np.full((self.height, self.width), 1500, np.uint16)
            depth[y:y + 8, x:x + 8] = 900
            images[camera.camera_id] = (rgb, depth)
        return images

    def clock_ns(self) -> int:
        return self.clock
