"""A real rig for `njf capture record`: hobby servos on a serial line, RealSense cameras.

    njf capture record runs/arm --driver servo_rig:ServoRig \
        --driver-options '{"port": "/dev/ttyUSB0", "serials": ["123", "456"]}' --calibration-views 0

(run it from this folder, or put it on PYTHONPATH). The servo protocol here is a made-up
line protocol, "P <channel> <radians>"; replace the three robot methods with your robot's.
"""

from __future__ import annotations

import time

import numpy as np

from njf_data.capture.realsense import RealSenseDriver
from njf_data.dataset import CommandChannel


class ServoRig(RealSenseDriver):
    robot_name = "servo-arm"

    def __init__(self, port: str = "/dev/ttyUSB0", serials: list[str] | None = None, settle_s: float = 0.8,
                 width: int = 640, height: int = 480):
        super().__init__(serials=serials, width=width, height=height)  # opens the cameras first
        import serial  # pyserial; only this example needs it

        self.link = serial.Serial(port, 115200, timeout=1.0)
        self.settle_s = settle_s

    def channels(self) -> list[CommandChannel]:
        # The ranges the protocol draws random commands from: keep them inside the robot's safe limits.
        return [CommandChannel("shoulder", "rad", -1.2, 1.2), CommandChannel("elbow", "rad", 0.0, 2.0)]

    def send_command(self, command: np.ndarray) -> None:
        for channel, radians in enumerate(command):
            self.link.write(f"P {channel} {radians:.4f}\n".encode())

    def wait_until_settled(self) -> None:
        time.sleep(self.settle_s)  # or poll the servos' position feedback until it stops changing

    def close(self) -> None:
        if hasattr(self, "link"):
            self.link.close()
        super().close()
