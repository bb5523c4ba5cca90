"""Training configuration: defaults, a TOML, YAML or JSON file, and command-line overrides.

Every run saves its resolved configuration (``config.json`` in the run folder), so what a
run did can always be read back.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from njf_data.errors import NjfError
from njf_data.settings_file import read_settings_document


@dataclass
class ModelConfig:
    feature_dim: int = 64
    encoder_widths: tuple[int, ...] = (32, 64, 128)  # channels of each stride-2 stage
    encoder_refine_blocks: int = 0  # residual 3x3 blocks on the mixed half-resolution features (encoder.py)
    encoder_stage_blocks: tuple[int, ...] = ()  # extra residual blocks at the end of each stage; (): none
    width: int = 96
    layers: int = 4
    frequencies: int = 6
    jacobian_hidden: int = 128  # width of the Jacobian's hidden layers
    jacobian: str = "surface"  # the Jacobian: an MLP of its own at each ray's surface point, or "samples": a head on
    # the trunk at every sample, composited (the paper's form; njf_model/field.py)
    jacobian_layers: int = 3  # hidden layers of the surface Jacobian's MLP
    feature_skip: bool = False  # feed the image features in again halfway up the trunk, as pixelNeRF does
    depth_prior: bool = True  # the encoder estimates per-pixel depth and the MLP sees offsets from it
    coordinates: str = "world"  # points encoded in the robot box's world frame, or "camera" (the input camera's)
    input_crop: bool = True  # the encoder sees the input image cropped to the robot box's projection (njf_model/crop.py)
    crop_scale: int = 1  # the crop's size in multiples of the training resolution: 2 gives the encoder 4x the pixels
    command_input: bool = False  # the surface Jacobian also sees the command the input image was taken at (field.py)
    command_geometry: bool = False  # the density and colour MLP sees that command too (field.py)


@dataclass
class TrainConfig:
    steps: int = 3000
    batch_size: int = 8  # timesteps (input images) per step: the Jacobian learns from configurations
    rays_per_image: int = 384  # target rays rendered per input image
    learning_rate: float = 2e-3
    final_learning_rate_fraction: float = 0.05  # cosine decay to this fraction of the rate
    coarse_samples: int = 16  # stratified samples per training ray
    fine_samples: int = 8  # per training ray, around the measured depth
    inference_coarse_samples: int = 64  # inference: stratified, then importance samples from their weights
    inference_fine_samples: int = 16
    depth_sigma_m: float = 0.01
    near_m: float | None = None  # None: from the shards' depth statistics
    far_m: float | None = None
    robot_box: bool = True  # sample rays only inside the box the training robot masks span (njf_model/bounds.py)
    robot_box_margin_m: float = 0.03
    robot_box_quantile: float = 0.005  # share of lifted robot points each face of the box may leave outside
    # Rays sampled in a box at this quantile instead, while the input crop and the encoded coordinates keep
    # robot_box_quantile's: a wider box for the rays alone (smaller values widen it). None: one box for both.
    sample_box_quantile: float | None = None
    robot_ray_fraction: float = 0.5  # share of rays drawn from robot pixels of the target view
    moving_ray_fraction: float = 0.0  # share of those robot rays drawn in proportion to the pixel's flow length
    input_view_fraction: float = 0.5  # share of samples whose target view is the input view itself
    rgb_weight: float = 1.0
    depth_weight: float = 1.0
    depth_loss: str = "absolute"  # rendered depth against measured: "absolute", or "squared" (the paper's L2)
    flow_weight: float = 0.1
    empty_weight: float = 1.0  # opacity of rays whose measured surface lies beyond the robot box
    free_space_weight: float = 0.0  # compositing weight in front of a training ray's measured depth (losses.py)
    free_space_margin_m: float = 0.015  # how far before the measured depth that space counts as free
    input_depth_weight: float = 1.0  # the encoder's depth estimate against the input view's measured depth
    jacobian_phase_start: int | None = None  # from this step on, train only the Jacobian head on the flow loss
    background_probability: float = 0.5
    patch_probability: float = 0.3
    recolour_probability: float = 0.0  # background recoloured (not replaced) through the mask (augment.py)
    shuffle_buffer: int = 32
    loader_cache_mb: float = 2048  # decoded training samples kept in memory after their first epoch (0: none)
    checkpoint_every: int = 500
    log_every: int = 10
    seed: int = 0
    threads: int | None = None  # torch intra-op threads; None: torch's default
    model: ModelConfig = field(default_factory=ModelConfig)


# What a run saved before a training setting existed was trained with: its config lacks these keys.
TRAINING_BEFORE_SETTINGS_EXISTED = {"depth_loss": "squared", "robot_box_quantile": 0.005, "sample_box_quantile": None}


def convert_setting(raw: Any, type_name: str, dotted: str) -> Any:
    """A value from a file (already typed) or the command line (a string) as the field's type."""
    if raw is None or (isinstance(raw, str) and raw.lower() in ("none", "null")):
        if "None" not in type_name:
            raise NjfError(f"setting {dotted} cannot be empty")
        return None
    try:
        if type_name.startswith("bool"):
            if isinstance(raw, str):
                if raw.lower() not in ("true", "false"):
                    raise ValueError(raw)
                return raw.lower() == "true"
            return bool(raw)
        if type_name.startswith("int"):
            return int(raw)
        if type_name.startswith("float"):
            return float(raw)
        if type_name.startswith("tuple"):
            return tuple(int(v) for v in (json.loads(raw) if isinstance(raw, str) else raw))
    except (TypeError, ValueError):
        raise NjfError(f"setting {dotted}={raw!r} is not a valid {type_name}") from None
    return raw


def _set(config: Any, dotted: str, raw: Any) -> None:
    """Set ``a.b=value`` on nested dataclasses, converting ``raw`` to the field's type."""
    *path, name = dotted.split(".")
    target = config
    for part in path:
        target = getattr(target, part, None)
        if not dataclasses.is_dataclass(target):
            raise NjfError(f"unknown setting {dotted!r}; see njf_model/config.py for the settings")
    fields = {f.name: f for f in dataclasses.fields(target)}
    if name not in fields:
        raise NjfError(f"unknown setting {dotted!r}; known here: {', '.join(sorted(fields))}")
    setattr(target, name, convert_setting(raw, str(fields[name].type), dotted))


def _flatten(values: dict, prefix: str = "") -> dict[str, Any]:
    flat = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = value
    return flat


def load_config(path: Path | None = None, overrides: list[str] | None = None) -> TrainConfig:
    """Defaults, then the file (``.toml``, ``.yaml``/``.yml`` or ``.json``), then ``key=value`` overrides."""
    config = TrainConfig()
    if path is not None:
        values = read_settings_document(path, "config")
        for key, value in _flatten(values).items():
            _set(config, key, value)
    for item in overrides or []:
        key, sep, value = item.partition("=")
        if not sep:
            raise NjfError(f"override {item!r} is not key=value (e.g. steps=200 or model.width=96)")
        _set(config, key.strip(), value.strip())
    _check_shares(config)
    return config


def _check_shares(config: TrainConfig) -> None:
    """Probabilities and fractions must lie in [0, 1]; say which one does not."""
    for item in dataclasses.fields(config):
        if item.name.endswith(("_probability", "_fraction")):
            value = getattr(config, item.name)
            if not 0.0 <= value <= 1.0:
                raise NjfError(f"setting {item.name}={value} must lie between 0 and 1")


def to_json(config: TrainConfig) -> dict:
    return dataclasses.asdict(config)


def from_json(values: dict) -> TrainConfig:
    config = TrainConfig()
    for key, value in _flatten(values).items():
        _set(config, key, value)
    return config
