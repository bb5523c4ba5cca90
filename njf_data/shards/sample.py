"""One training tuple (the paper's equation 1) and its members in a WebDataset tar shard.

A sample is one timestep t of one episode: for every camera its RGB, depth, flow t -> t+1
and robot mask at the training resolution, with its K and world_from_camera; plus the
normalised command u_t and change δu_t. In the tar, the sample's key is
``<episode>_<step:06d>`` and its members are::

    <key>.meta.json          episode, step, camera_ids, K (C,3,3), world_from_camera (C,4,4),
                             command (n,), delta (n,), flow_source, mask_source
    <key>.<camera>.rgb.png   8-bit RGB
    <key>.<camera>.depth.png 16-bit millimetres, 0 = invalid
    <key>.<camera>.mask.png  8-bit, 255 = robot
    <key>.flow.npy           (C, H, W, 2) float16 pixels, NaN where the flow is unknown

and, where the shards keep the input view at a higher resolution (``input_scale`` > 1 in the
meta: the encoder's crop, njf_model/crop.py, then has real pixels to zoom into)::

    <key>.<camera>.input_rgb.png   8-bit RGB at input_scale x the training resolution
    <key>.<camera>.input_mask.png  its robot mask
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass

import cv2
import numpy as np

from njf_data.capture.types import metres_to_mm


@dataclass
class TrainingTuple:
    """A decoded sample. C cameras, H x W pixels, n command channels.

    rgb (C, H, W, 3) uint8; depth (C, H, W) float32 metres, 0 = invalid; flow (C, H, W, 2)
    float32 pixels t -> t+1, NaN = unknown; mask (C, H, W) bool, True on the robot;
    K (C, 3, 3) and world_from_camera (C, 4, 4) float64; command and delta (n,) float64,
    normalised (docs/conventions.md). ``input_rgb`` (C, sH, sW, 3) and ``input_mask`` (C, sH, sW):
    the same views at ``input_scale`` = s times the resolution (their K is K scaled by s), or None.
    """

    episode: str
    step: int
    camera_ids: list[str]
    rgb: np.ndarray
    depth: np.ndarray
    flow: np.ndarray
    mask: np.ndarray
    K: np.ndarray
    world_from_camera: np.ndarray
    command: np.ndarray
    delta: np.ndarray
    flow_source: str = ""
    mask_source: str = ""
    input_rgb: np.ndarray | None = None
    input_mask: np.ndarray | None = None
    input_scale: float = 1.0

    @property
    def key(self) -> str:
        return sample_key(self.episode, self.step)


def sample_key(episode: str, step: int) -> str:
    """WebDataset keys end at the first dot, so the key has none."""
    return f"{episode}_{step:06d}"


def _png(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("OpenCV could not encode a PNG")
    return data.tobytes()


def encode(sample: TrainingTuple) -> list[tuple[str, bytes]]:
    """The tar members (name, bytes) of a sample, in a fixed order."""
    key = sample.key
    meta = {"episode": sample.episode, "step": sample.step, "camera_ids": list(sample.camera_ids),
            "K": sample.K.tolist(), "world_from_camera": sample.world_from_camera.tolist(),
            "command": sample.command.tolist(), "delta": sample.delta.tolist(),
            "flow_source": sample.flow_source, "mask_source": sample.mask_source}
    if sample.input_rgb is not None:
        meta["input_scale"] = sample.input_scale
    members = [(f"{key}.meta.json", json.dumps(meta).encode())]
    for c, camera in enumerate(sample.camera_ids):
        members.append((f"{key}.{camera}.rgb.png", _png(np.ascontiguousarray(sample.rgb[c][..., ::-1]))))
        members.append((f"{key}.{camera}.depth.png", _png(metres_to_mm(sample.depth[c]))))
        members.append((f"{key}.{camera}.mask.png", _png(sample.mask[c].astype(np.uint8) * 255)))
        if sample.input_rgb is not None:
            large = np.ascontiguousarray(sample.input_rgb[c][..., ::-1])
            members.append((f"{key}.{camera}.input_rgb.png", _png(large)))
            members.append((f"{key}.{camera}.input_mask.png", _png(sample.input_mask[c].astype(np.uint8) * 255)))
    flow = io.BytesIO()
    np.save(flow, sample.flow.astype(np.float16), allow_pickle=False)
    members.append((f"{key}.flow.npy", flow.getvalue()))
    return members


def _decode_png(data: bytes, flags: int) -> np.ndarray:
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if image is None:
        raise ValueError("not a decodable PNG")
    return image


def decode(members: dict[str, bytes]) -> TrainingTuple:
    """Inverse of :func:`encode`; ``members`` maps the part after the key (``cam00.rgb.png``) to bytes."""
    meta = json.loads(members["meta.json"])
    cameras = meta["camera_ids"]
    rgb = np.stack([_decode_png(members[f"{c}.rgb.png"], cv2.IMREAD_COLOR)[..., ::-1] for c in cameras])
    depth = np.stack([_decode_png(members[f"{c}.depth.png"], cv2.IMREAD_UNCHANGED) for c in cameras])
    mask = np.stack([_decode_png(members[f"{c}.mask.png"], cv2.IMREAD_UNCHANGED) > 127 for c in cameras])
    flow = np.load(io.BytesIO(members["flow.npy"]), allow_pickle=False).astype(np.float32)
    input_rgb = input_mask = None
    if "input_scale" in meta:
        input_rgb = np.ascontiguousarray(np.stack([
            _decode_png(members[f"{c}.input_rgb.png"], cv2.IMREAD_COLOR)[..., ::-1] for c in cameras]))
        input_mask = np.stack([_decode_png(members[f"{c}.input_mask.png"], cv2.IMREAD_UNCHANGED) > 127
                               for c in cameras])
    return TrainingTuple(meta["episode"], meta["step"], cameras, np.ascontiguousarray(rgb),
                         depth.astype(np.float32) / np.float32(1000.0), flow, mask,
                         np.asarray(meta["K"], dtype=np.float64), np.asarray(meta["world_from_camera"], np.float64),
                         np.asarray(meta["command"], np.float64), np.asarray(meta["delta"], np.float64),
                         meta.get("flow_source", ""), meta.get("mask_source", ""), input_rgb, input_mask,
                         float(meta.get("input_scale", 1.0)))
