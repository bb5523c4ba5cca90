"""Intel RealSense cameras for a real rig, through pyrealsense2 (``pip install 'njf[realsense]'``).

:class:`RealSenseCameras` streams colour and depth aligned to colour from every connected
camera (or those named by serial number) and converts them to njf's conventions.
:class:`RealSenseDriver` is a :class:`~njf_data.capture.protocol.CaptureDriver` whose
cameras are RealSenses: subclass it and implement the robot's three methods
(``channels``, ``send_command``, ``wait_until_settled``); docs/real-rigs.md shows one.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

from njf_data.capture.protocol import CaptureDriver
from njf_data.capture.types import CameraInfo, metres_to_mm
from njf_data.capture.writer import RGBD
from njf_data.errors import NjfError

INSTALL_HINT = "pip install 'njf[realsense]'"


def import_pyrealsense2():
    try:
        import pyrealsense2
    except ImportError:
        raise NjfError(f"RealSense cameras need the pyrealsense2 package, which is not installed: {INSTALL_HINT}") \
            from None
    return pyrealsense2


class RealSenseCameras:
    """Aligned RGB-D from RealSense cameras, ids ``cam00``, ``cam01``, ... in serial-number order."""

    def __init__(self, serials: Sequence[str] | None = None, width: int = 640, height: int = 480, fps: int = 30,
                 warmup_frames: int = 30):
        rs = import_pyrealsense2()
        self._rs = rs
        context = rs.context()
        connected = sorted(d.get_info(rs.camera_info.serial_number) for d in context.query_devices())
        if not connected:
            raise NjfError("no RealSense camera is connected; connect one to a USB 3 port and check it with "
                           "`rs-enumerate-devices`")
        wanted = list(serials) if serials else connected
        absent = [s for s in wanted if s not in connected]
        if absent:
            raise NjfError(f"RealSense {absent[0]} is not connected (connected: {', '.join(connected)}); "
                           "fix the serials in --driver-options")
        self._streams = []
        try:
            for index, serial in enumerate(wanted):
                self._streams.append(self._start(f"cam{index:02d}", serial, width, height, fps))
            for _ in range(warmup_frames):  # auto-exposure settles over the first frames
                for stream in self._streams:
                    stream["pipeline"].wait_for_frames()
        except Exception:
            self.close()
            raise

    def _start(self, camera_id: str, serial: str, width: int, height: int, fps: int) -> dict:
        rs = self._rs
        config = rs.config()
        config.enable_device(serial)
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        config.enable_stream(rs.stream.depth, width, height, rs.format.z16, fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as e:
            raise NjfError(f"RealSense {serial} cannot stream {width}x{height} at {fps} fps ({e}); choose a mode "
                           "`rs-enumerate-devices` lists") from None
        depth_scale = profile.get_device().first_depth_sensor().get_depth_scale()
        intrinsics = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        K = np.array([[intrinsics.fx, 0, intrinsics.ppx], [0, intrinsics.fy, intrinsics.ppy], [0, 0, 1]])
        # librealsense's Brown-Conrady coefficients are k1, k2, p1, p2, k3, as plumb_bob; the ROS wrapper
        # copies ppx/ppy into CameraInfo unchanged, and so do we.
        info = CameraInfo(camera_id, width, height, K, np.asarray(intrinsics.coeffs[:5], dtype=np.float64))
        return {"serial": serial, "pipeline": pipeline, "align": rs.align(rs.stream.color),
                "depth_scale": depth_scale, "info": info}

    def infos(self) -> list[CameraInfo]:
        return [s["info"] for s in self._streams]

    def capture(self) -> dict[str, RGBD]:
        """One aligned frame per camera: RGB uint8 and depth in uint16 millimetres."""
        images = {}
        for stream in self._streams:
            frames = stream["align"].process(stream["pipeline"].wait_for_frames())
            rgb = np.asanyarray(frames.get_color_frame().get_data()).copy()
            depth = np.asanyarray(frames.get_depth_frame().get_data())
            if abs(stream["depth_scale"] - 0.001) > 1e-9:
                depth = metres_to_mm(depth.astype(np.float64) * stream["depth_scale"])
            images[stream["info"].camera_id] = (rgb, depth.astype(np.uint16))
        return images

    def close(self) -> None:
        for stream in self._streams:
            try:
                stream["pipeline"].stop()
            except RuntimeError:
                pass
        self._streams = []


class RealSenseDriver(CaptureDriver):
    """A rig whose cameras are RealSenses; subclasses add the robot (channels, send_command,
    wait_until_settled) and call ``super().__init__(serials=..., width=..., ...)``."""

    def __init__(self, serials: Sequence[str] | None = None, width: int = 640, height: int = 480, fps: int = 30):
        self.realsense = RealSenseCameras(serials, width, height, fps)
        self._captured_ns = 0

    def cameras(self) -> list[CameraInfo]:
        return self.realsense.infos()

    def capture(self) -> dict[str, RGBD]:
        images = self.realsense.capture()
        self._captured_ns = time.time_ns()
        return images

    def clock_ns(self) -> int:
        return self._captured_ns

    def close(self) -> None:
        self.realsense.close()
