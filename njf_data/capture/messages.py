"""Decode the messages of other tools' recordings into njf's arrays.

Two families are understood, each with the field names of its own schema: ROS 2
(``sensor_msgs/msg/Image``, ``CompressedImage``, ``CameraInfo``, ``JointState``,
``std_msgs/msg/Float64MultiArray``, CDR-encoded, decoded by mcap-ros2-support) and
Foxglove (``foxglove.RawImage``, ``CompressedImage``, ``CameraCalibration``,
``JointStates``, ``Event``, protobuf). Conversions to njf's conventions (RGB uint8,
uint16 millimetres, plumb_bob K) happen here, at the edge.
"""

from __future__ import annotations

from typing import Any, Callable

import cv2
import numpy as np
from mcap.reader import McapReader, make_reader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from njf_data.capture.types import MM_PER_M, CameraInfo, metres_to_mm
from njf_data.dataset import CommandChannel
from njf_data.errors import NjfError

RAW_IMAGE = {"sensor_msgs/Image", "foxglove.RawImage"}
COMPRESSED_IMAGE = {"sensor_msgs/CompressedImage", "foxglove.CompressedImage"}
CAMERA_INFO = {"sensor_msgs/CameraInfo", "foxglove.CameraCalibration"}
JOINT_STATES = {"sensor_msgs/JointState", "foxglove.JointStates"}
ARRAYS = {"std_msgs/Float64MultiArray", "std_msgs/Float32MultiArray"}
IMAGES = RAW_IMAGE | COMPRESSED_IMAGE
COMMANDS = JOINT_STATES | ARRAYS

_CHANNELS = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8UC1": 1, "8UC3": 3,
             "16UC1": 1, "mono16": 1, "32FC1": 1}
_DTYPES = {"16UC1": np.uint16, "mono16": np.uint16, "32FC1": np.float32}


def open_recording(stream) -> McapReader:
    """An MCAP reader of a ROS 2 (CDR) or Foxglove (protobuf) recording."""
    return make_reader(stream)


def iter_indexed(reader: McapReader, topics: list[str], wanted: Callable[[str, int], bool] | None = None):
    """Yield (topic, index, log_time, decoded) for every message of ``topics`` in log-time order.

    ``index`` counts the messages of each topic in this order, so two passes over the same
    file with the same ``topics`` give every message the same index. Only messages that
    ``wanted(topic, index)`` accepts are decoded; the others come with ``decoded = None``.
    """
    factories = [Ros2DecoderFactory(), ProtobufDecoderFactory()]
    decoders: dict[int, Callable[[bytes], Any]] = {}
    counts: dict[str, int] = {}
    for schema, channel, message in reader.iter_messages(topics=topics, log_time_order=True):
        index = counts.get(channel.topic, 0)
        counts[channel.topic] = index + 1
        if wanted is not None and not wanted(channel.topic, index):
            yield channel.topic, index, message.log_time, None
            continue
        if channel.id not in decoders:
            decoder = next((d for d in (f.decoder_for(channel.message_encoding, schema) for f in factories) if d),
                           None)
            if decoder is None:
                raise NjfError(f"topic {channel.topic} is encoded as {channel.message_encoding!r} with a "
                               f"{schema.encoding if schema else 'missing'} schema; njf reads ROS 2 (cdr, ros2msg) "
                               "and Foxglove (protobuf) recordings")
            decoders[channel.id] = decoder
        yield channel.topic, index, message.log_time, decoders[channel.id](message.data)


def schema_kind(schema_name: str) -> str:
    """``sensor_msgs/msg/Image`` and ``sensor_msgs/Image`` name the same type."""
    return schema_name.replace("/msg/", "/")


def stamp_ns(message: Any, log_time_ns: int, clock: str) -> int:
    """The message's header stamp (ROS ``header.stamp``, Foxglove ``timestamp``) or the log time."""
    if clock == "header":
        header = getattr(message, "header", None)
        if header is not None:
            return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
        for name in ("timestamp", "start_time"):
            stamp = getattr(message, name, None)
            if stamp is not None and hasattr(stamp, "seconds") and (stamp.seconds or stamp.nanos):
                return int(stamp.seconds) * 1_000_000_000 + int(stamp.nanos)
    return int(log_time_ns)


def _raw_image_array(message: Any, topic: str) -> np.ndarray:
    encoding = message.encoding
    if encoding not in _CHANNELS:
        raise NjfError(f"{topic}: image encoding {encoding!r} is not supported; record rgb8/bgr8/mono8 colour "
                       "and 16UC1/32FC1 depth")
    dtype = np.dtype(_DTYPES.get(encoding, np.uint8))
    if getattr(message, "is_bigendian", False):
        dtype = dtype.newbyteorder(">")
    channels = _CHANNELS[encoding]
    row_bytes = message.width * channels * dtype.itemsize
    data = np.frombuffer(bytes(message.data), np.uint8)
    step = message.step or row_bytes
    if step < row_bytes or len(data) < step * message.height:
        raise NjfError(f"{topic}: a {message.width}x{message.height} {encoding} image has {len(data)} bytes "
                       f"with step {step}; the recording is damaged")
    rows = data[:step * message.height].reshape(message.height, step)[:, :row_bytes]
    pixels = np.ascontiguousarray(rows).view(dtype).reshape(message.height, message.width, channels)
    pixels = pixels.astype(dtype.newbyteorder("="), copy=False)
    if encoding.startswith("bgr"):
        pixels = pixels[..., [2, 1, 0] + ([3] if channels == 4 else [])]
    return pixels[..., 0] if channels == 1 else pixels


def _compressed_image_array(message: Any, topic: str) -> np.ndarray:
    data = bytes(message.data)
    if "compressedDepth" in message.format:
        if message.format.startswith("32FC1"):
            raise NjfError(f"{topic}: 32FC1 compressedDepth is quantised inverse depth; record 16UC1 depth")
        start = data.find(b"\x89PNG")  # compressed_depth_image_transport puts a 12-byte header before the PNG
        data = data[start:] if start >= 0 else data
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise NjfError(f"{topic}: a {message.format or 'compressed'} image could not be decoded; the recording "
                       "is damaged or uses a format OpenCV does not read")
    if image.ndim == 3:  # OpenCV decodes to BGR(A)
        image = image[..., [2, 1, 0]]
    return image


def image_array(kind: str, message: Any, topic: str) -> np.ndarray:
    """The image as stored: (H, W, 3|4) colour in RGB order, or (H, W) grey or depth."""
    return _raw_image_array(message, topic) if kind in RAW_IMAGE else _compressed_image_array(message, topic)


def to_rgb(kind: str, message: Any, topic: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    image = image_array(kind, message, topic)
    if image.dtype != np.uint8:
        raise NjfError(f"{topic}: colour images must be 8-bit, this one is {image.dtype}; map the colour topic")
    if image.ndim == 2:
        image = np.repeat(image[..., None], 3, axis=2)
    return np.ascontiguousarray(image[..., :3])


def to_depth_mm(kind: str, message: Any, topic: str, depth_scale_m: float) -> np.ndarray:
    """(H, W) uint16 millimetres, 0 = invalid. 16-bit millimetre depth is copied bit for bit."""
    image = image_array(kind, message, topic)
    if image.ndim != 2:
        raise NjfError(f"{topic}: depth must be one channel (16UC1 or 32FC1), this image has {image.shape[2]}; "
                       "map the depth topic")
    if image.dtype == np.uint16:
        if depth_scale_m == 1 / MM_PER_M:
            return image
        return metres_to_mm(image.astype(np.float64) * depth_scale_m)
    if image.dtype == np.float32:
        return metres_to_mm(image)
    raise NjfError(f"{topic}: depth of type {image.dtype} is not supported; record 16UC1 or 32FC1 depth")


def to_camera_info(kind: str, message: Any, camera_id: str, topic: str) -> CameraInfo:
    """Intrinsics of a CameraInfo/CameraCalibration message, as plumb_bob."""
    ros = kind == "sensor_msgs/CameraInfo"
    K = np.asarray(message.k if ros else message.K, dtype=np.float64)
    D = np.asarray(message.d if ros else message.D, dtype=np.float64)
    if K.size != 9 or K[8] == 0:
        raise NjfError(f"{topic}: camera info has no intrinsics (K = {K.tolist()}); the camera was not calibrated")
    model = message.distortion_model or "plumb_bob"
    # rational_polynomial with zero k4..k6 is plumb_bob; anything else needs rectified images.
    if model not in ("plumb_bob", "rational_polynomial") or np.any(D[5:] != 0):
        raise NjfError(f"{topic}: distortion model {model} with coefficients {D.tolist()} is not plumb_bob; "
                       "record rectified images (image_rect) with their camera info")
    distortion = np.zeros(5)
    distortion[:min(5, D.size)] = D[:5]
    return CameraInfo(camera_id, int(message.width), int(message.height), K.reshape(3, 3), distortion)


def to_command(kind: str, message: Any, channels: tuple[CommandChannel, ...], field: str, topic: str) -> np.ndarray:
    """The (n,) raw command vector, channels picked by name (joint states) or position (arrays)."""
    if kind in ARRAYS:
        values = np.asarray(message.data, dtype=np.float64)
        if values.size != len(channels):
            raise NjfError(f"{topic}: a command array has {values.size} values, the mapping names "
                           f"{len(channels)} channels; list every channel in order")
        return values
    if kind == "foxglove.JointStates":
        by_name = {j.name: getattr(j, field) for j in message.joints}
    else:
        values = list(getattr(message, field))
        if len(values) != len(message.name):
            raise NjfError(f"{topic}: a JointState has {len(message.name)} names and {len(values)} {field} "
                           f"values; choose another commands.field")
        by_name = dict(zip(message.name, values))
    missing = [c.name for c in channels if c.name not in by_name]
    if missing:
        raise NjfError(f"{topic}: joint {missing[0]!r} of the mapping is not in the message (it has "
                       f"{', '.join(by_name) or 'no joints'}); fix commands.channels")
    return np.array([by_name[c.name] for c in channels], dtype=np.float64)


def is_settled_event(kind: str, message: Any) -> bool:
    """Every message on a settled topic marks a settled state, except Foxglove events of another kind."""
    if kind == "foxglove.Event":
        kinds = [kv.value for kv in message.metadata if kv.key == "kind"]
        return not kinds or kinds[0] == "settled"
    return True
