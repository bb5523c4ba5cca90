"""The Neural Jacobian Field: density, colour and Jacobian at any 3D point, from one image.

pixelNeRF's recipe (the paper's "Neural 3D Reconstruction"): a point x is projected into the
input camera, the image features there are sampled bilinearly, joined with a sine-cosine
encoding of x in the input camera's frame, and an MLP maps them to density σ, colour c and the
Jacobian J (3 x n). Working in the input camera's frame makes the field a function of what
the camera sees, not of where the camera stands.

The Jacobian (``jacobian="surface"``, the default) is a separate MLP, queried once per ray at
its surface point instead of at every sample along it. Flow is rendered from the composited
surface point and its motion, Σ w (x + J δu) = x̄ + Σ w J δu, so only the composited
Jacobian matters; where the weights concentrate at the surface, as they do once the geometry
is learnt, that is the Jacobian at the surface point. Querying it there costs one evaluation
per ray instead of one per sample (24 in training), which pays for a network of its own:
features trained for density and colour carry too little of a point's kinematics (a head on
the shared trunk learnt almost nothing of the flow, docs/training.md). It has its own
projection of the image features and sees the same point encoding. ``jacobian="samples"``
is the paper's form: a head on the shared trunk at every sample, predicted in the input
camera's frame and rotated to the world (runs trained before the surface Jacobian existed
load as this).

``command_input`` (off by default; surface Jacobian only) also gives the Jacobian's MLP the
command u the input image was taken at, the one thing besides the image that a controller always
knows: it sent it. Where the image shows a joint too faintly to place it (poppy's wrist is a few
pixels at 128x96), the command says where that joint was sent. Such a run needs the command at
every encode (training takes the shards', control the one it last sent).

``command_geometry`` (off by default) gives the same command to the density and colour MLP, as a
term in its first layer. The geometry's largest errors are on the distal links, whose pose one
128x96 view shows only faintly (docs/benchmarks.md, "Depth by robot link"); for a robot whose pose
its command sets, the command says where they were sent. It starts at zero, as the model without it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from njf_model.cameras import to_camera
from njf_model.config import ModelConfig
from njf_model.crop import crop_to_box, resample
from njf_model.encoder import ImageEncoder, pixelwise
from njf_model.shapes import Float, Tensor, UInt8, shaped


_ARCHITECTURE = ModelConfig()  # the architecture's defaults live in one place: njf_model/config.py

JACOBIAN_FORMS = ("surface", "samples")
# What a run saved before a setting existed was trained with: its model settings lack these keys.
BEFORE_SETTINGS_EXISTED = {"jacobian": "samples", "feature_skip": True, "input_crop": False}


@dataclass
class FieldConfig:
    n_commands: int
    feature_dim: int = _ARCHITECTURE.feature_dim
    encoder_widths: tuple[int, ...] = _ARCHITECTURE.encoder_widths
    encoder_refine_blocks: int = _ARCHITECTURE.encoder_refine_blocks
    encoder_stage_blocks: tuple[int, ...] = _ARCHITECTURE.encoder_stage_blocks
    width: int = _ARCHITECTURE.width
    layers: int = _ARCHITECTURE.layers
    frequencies: int = _ARCHITECTURE.frequencies
    jacobian_hidden: int = _ARCHITECTURE.jacobian_hidden
    scene_depth_m: float = 1.0  # typical depth of the scene from a camera: points are centred there
    scene_scale_m: float = 0.5  # and divided by this, so encoded coordinates are about [-1, 1]
    jacobian_scale_m: float = 0.1  # typical |J| in metres per normalised command unit
    density_scale: float = 10.0  # density per metre at raw output 1, for well-conditioned alphas
    depth_prior: bool = _ARCHITECTURE.depth_prior
    coordinates: str = _ARCHITECTURE.coordinates
    world_centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)  # "world" coordinates: centred here
    world_scale_m: float = 0.5  # and divided by this
    near_m: float = 0.3  # range of the encoder's per-pixel depth estimate
    far_m: float = 2.0
    depth_offset_scale_m: float = 0.05  # unit of a point's offset from that estimate, before encoding
    jacobian: str = _ARCHITECTURE.jacobian  # "surface": own MLP at each ray's surface point; "samples": trunk head
    jacobian_layers: int = _ARCHITECTURE.jacobian_layers  # hidden layers of the surface Jacobian's MLP
    feature_skip: bool = _ARCHITECTURE.feature_skip  # feed the image features in again halfway up the trunk
    input_crop: bool = _ARCHITECTURE.input_crop  # encode the input image cropped to the robot box's projection
    crop_scale: int = _ARCHITECTURE.crop_scale  # input_size is the training resolution times this
    command_input: bool = _ARCHITECTURE.command_input  # the surface Jacobian also sees the input's command
    command_geometry: bool = _ARCHITECTURE.command_geometry  # the density and colour MLP sees it too
    box_low_m: tuple[float, float, float] | None = None  # the robot box (world) the crop frames
    box_high_m: tuple[float, float, float] | None = None
    input_size: tuple[int, int] | None = None  # (width, height) the encoder sees (the training resolution);
    # None: the input image's own. A cropped input may come from a larger image of the same view.


@dataclass
class Encoding:
    """One encoded input view: its feature volume (already mapped into the MLP's input and skip
    layers, see :class:`NeuralJacobianField`, with the depth estimate as its last channel when the
    field has one, so one bilinear lookup per point serves both) and its camera."""

    features: Float[Tensor, "B F h w"]
    depth: Float[Tensor, "B 1 h w"] | None  # the volume's last channel: the per-pixel depth estimate (m)
    # the encoder's own features (with the depth estimate as the last channel, when the field has one):
    # the surface Jacobian samples them and projects them per point
    jacobian_features: Float[Tensor, "B G h w"] | None
    K: Float[Tensor, "B 3 3"]  # of the encoded image: the crop's when the input was cropped
    world_from_camera: Float[Tensor, "B 4 4"]
    image_size: tuple[int, int]  # (width, height) of the input image
    crop_grid: Tensor | None = None  # (B, H, W, 2) where the crop's pixels lie in the input image; None: not cropped
    command_features: Tensor | None = None  # (B, G) the command's term in the surface Jacobian's first layer
    geometry_command: Tensor | None = None  # (B, width) the command's term in the density MLP's first layer


@dataclass
class FieldOutputs:
    density: Float[Tensor, "B N"]  # per metre
    rgb: Float[Tensor, "B N 3"]  # in [0, 1]
    jacobian: Float[Tensor, "B N 3 n"] | None  # world frame, metres per normalised command unit; None: ask
    # the query's ``jacobian(points)`` at the surface points instead (the surface Jacobian, see above)


def positional_encoding(x: Tensor, frequencies: int) -> Tensor:
    """[x, sin(2^k π x), cos(2^k π x)] for k < frequencies (the NeRF encoding)."""
    scales = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * math.pi
    angles = x[..., None] * scales  # (..., 3, L)
    return torch.cat([x, angles.sin().flatten(-2), angles.cos().flatten(-2)], dim=-1)


class NeuralJacobianField(nn.Module):
    """Encoder plus field MLP. :meth:`encode` once per input image, then :meth:`query` points."""

    def __init__(self, config: FieldConfig):
        super().__init__()
        self.config = config
        self.encoder = ImageEncoder(config.feature_dim, tuple(config.encoder_widths), config.encoder_refine_blocks,
                                    tuple(config.encoder_stage_blocks))
        encoded = 3 + 6 * config.frequencies
        # The first layer acts on [encoding(x), features(x)]; its feature half (and the skip that
        # feeds features in again halfway, as pixelNeRF does) is linear, and so is bilinear
        # sampling, so both are applied once per feature-map pixel at encode time instead of
        # once per sample point: the same function, a fraction of the cost.
        self.point_input = nn.Linear(encoded, config.width)
        self.feature_input = nn.Conv2d(config.feature_dim, config.width, 1, bias=False)
        if config.feature_skip:
            self.feature_skip = nn.Conv2d(config.feature_dim, config.width, 1, bias=False)
        self.trunk = nn.ModuleList([nn.Linear(config.width, config.width) for _ in range(config.layers - 1)])
        self.density_head = nn.Linear(config.width, 1)
        if config.command_geometry:
            self.command_geometry = nn.Linear(config.n_commands, config.width, bias=False)
            nn.init.zeros_(self.command_geometry.weight)  # start as the model that does not see the command
        self.rgb_head = nn.Linear(config.width, 3)
        # The depth prior: the encoder also estimates each pixel's depth, supervised directly by the
        # input view's measured depth in training (every pixel of every encoded image, not only the
        # rendered rays), and the MLP sees each point's offset from that estimate along the input
        # ray. Geometry then starts from "the surface is where the estimate says" instead of being
        # discovered through volume rendering alone, which learns far too slowly on a CPU budget.
        if config.depth_prior:
            self.depth_head = nn.Conv2d(config.feature_dim, 1, 1)
            self.offset_input = nn.Linear(1 + 2 * config.frequencies, config.width)
        if config.jacobian not in JACOBIAN_FORMS:
            raise ValueError(f"model.jacobian must be 'surface' or 'samples', not {config.jacobian!r}")
        if config.command_input and config.jacobian != "surface":
            raise ValueError("model.command_input needs model.jacobian='surface': the command enters its MLP")
        if config.jacobian == "samples":
            self.jacobian_head = nn.Sequential(nn.Linear(config.width, config.jacobian_hidden), nn.ReLU(inplace=True),
                                               nn.Linear(config.jacobian_hidden, 3 * config.n_commands))
            last = self.jacobian_head[-1]
        else:
            self.jacobian_network = SurfaceJacobian(config, encoded)
            last = self.jacobian_network.output
        # Start half-opaque across the scene (σ·scale ≈ 2.3, opacity ≈ 0.9 over one scene scale), so
        # rays render the scene from the first step instead of first having to grow density.
        start_density = 2.3 / config.scene_scale_m / config.density_scale
        nn.init.constant_(self.density_head.bias, 1.0 + math.log(math.expm1(start_density)))
        nn.init.zeros_(last.weight)  # start from "nothing moves"
        nn.init.zeros_(last.bias)

    @shaped
    def encode(self, images: UInt8[Tensor, "B H W 3"], K: Float[Tensor, "B 3 3"],
               world_from_camera: Float[Tensor, "B 4 4"], command: Tensor | None = None) -> Encoding:
        """Encode input images; ``command`` (B, n), the normalised command each was taken at, is
        needed by a field with ``command_input`` or ``command_geometry`` and ignored by one without."""
        command_features = geometry_command = None
        if self.config.command_input or self.config.command_geometry:
            if command is None:
                raise ValueError("this run's field sees the command its input image was taken at "
                                 "(model.command_input or model.command_geometry): give the command with the image")
            command = command.to(torch.float32)
            if self.config.command_input:
                command_features = self.jacobian_network.command_input(command)
            if self.config.command_geometry:
                geometry_command = self.command_geometry(command)
        crop_grid = None
        if self.config.input_crop and self.config.box_low_m is not None:
            size = tuple(self.config.input_size) if self.config.input_size else None
            images, K, crop_grid = crop_to_box(images, K, world_from_camera, torch.tensor(self.config.box_low_m),
                                               torch.tensor(self.config.box_high_m), size)
        features = self.encoder(images)
        c = self.config
        # The density MLP's 1x1 projections of the features (and the depth estimate's) are one product
        # over the feature map's pixels, made here once, since far more sample points than pixels
        # read them. The encoder's maps are channels-last (the image comes in pixel by pixel), so
        # their pixels are already rows, and the volumes come out channels-last, the layout
        # _sample_volume reads fastest. The surface Jacobian is read at one point per ray, far fewer
        # than the pixels: it samples the features themselves and projects them there
        # (query_jacobian; sampling and projecting commute).
        layers = {"volume": self.feature_input}
        if c.feature_skip:
            layers["skip"] = self.feature_skip
        if c.depth_prior:
            layers["depth"] = self.depth_head
        projected = pixelwise(features, torch.cat([layer.weight.flatten(1) for layer in layers.values()]))
        parts = dict(zip(layers, projected.split([layer.out_channels for layer in layers.values()], -1)))
        volume = [parts["volume"]] + ([parts["skip"]] if c.feature_skip else [])
        jacobian_features = [features.permute(0, 2, 3, 1)] if c.jacobian == "surface" else None
        if c.depth_prior:
            depth_m = c.near_m + (c.far_m - c.near_m) * torch.sigmoid(parts["depth"] + self.depth_head.bias)
            volume.append(depth_m)
            if jacobian_features is not None:  # one lookup serves the Jacobian's features and the depth estimate
                jacobian_features.append(depth_m)

        def maps(channels: list[Tensor]) -> Tensor:
            """(B, h, w, C) pieces joined and viewed as (B, C, h, w) maps: channels-last in memory when
            joined, or when the one piece is (the encoder's features are as their maps are)."""
            return (torch.cat(channels, -1) if len(channels) > 1 else channels[0]).permute(0, 3, 1, 2)

        volume = maps(volume)
        depth = volume[:, -1:] if c.depth_prior else None
        jacobian_features = maps(jacobian_features) if jacobian_features is not None else None
        return Encoding(volume, depth, jacobian_features, K, world_from_camera, (images.shape[2], images.shape[1]),
                        crop_grid, command_features, geometry_command)

    def bind(self, encoding: Encoding) -> "EncodedField":
        """The field of one encoded image, as the renderer's query: ``query(points)``, ``query.jacobian(points)``."""
        return EncodedField(self, encoding)

    @shaped
    def depth_estimate(self, encoding: Encoding) -> Float[Tensor, "B H W"]:
        """The encoder's depth estimate at every pixel of the input image (m)."""
        width, height = encoding.image_size
        return F.interpolate(encoding.depth, size=(height, width), mode="bilinear", align_corners=False)[:, 0]

    @staticmethod
    def as_encoded(encoding: Encoding, maps: Tensor) -> Tensor:
        """Per-pixel maps (B, H, W) of the input image (its measured depth, its robot mask) as the
        encoder saw them: through the crop, nearest pixel, zero outside the image."""
        return maps if encoding.crop_grid is None else resample(maps, encoding.crop_grid, "nearest").to(maps.dtype)

    def jacobian_parameters(self) -> list[nn.Parameter]:
        """What the optional second phase trains: the Jacobian's own parameters."""
        module = self.jacobian_head if self.config.jacobian == "samples" else self.jacobian_network
        return list(module.parameters())

    def _centred(self, points: Tensor, camera_points: Tensor) -> Tensor:
        """Points in the frame the MLPs see: the robot box's world frame or the input camera's, about [-1, 1]."""
        c = self.config
        if c.coordinates == "world":
            return (points - points.new_tensor(c.world_centre_m)) / c.world_scale_m
        return (camera_points - camera_points.new_tensor([0.0, 0.0, c.scene_depth_m])) / c.scene_scale_m

    def _offset_encoding(self, camera_points: Tensor, estimate: Tensor) -> Tensor:
        """A point's offset from the depth estimate along its input ray, sine-encoded."""
        c = self.config
        offset = (camera_points[..., 2:3] - estimate) / c.depth_offset_scale_m
        return positional_encoding(offset.clamp(-8.0, 8.0) / 8.0, c.frequencies)

    def query_jacobian(self, encoding: Encoding, points: Float[Tensor, "B N 3"]) -> Float[Tensor, "B N 3 n"]:
        """J at world points (B, N, 3), world frame, metres per normalised command unit."""
        c = self.config
        if c.jacobian == "samples":
            return self.query(encoding, points).jacobian
        camera_points = to_camera(points, encoding.world_from_camera)
        sampled = _sample_volume(encoding.jacobian_features, encoding, camera_points)
        first = self.jacobian_network.point_input(positional_encoding(self._centred(points, camera_points),
                                                                      c.frequencies))
        groups = sampled.split(_channel_groups([c.feature_dim], c), -1)
        first = first + F.linear(groups[0], self.jacobian_network.feature_input.weight.flatten(1))
        if c.depth_prior:
            first = first + self.jacobian_network.offset_input(self._offset_encoding(camera_points, groups[-1]))
        if encoding.command_features is not None:
            first = first + encoding.command_features[:, None, :]
        jacobian = self.jacobian_network(first).unflatten(-1, (3, c.n_commands)) * c.jacobian_scale_m
        if c.coordinates == "world":
            return jacobian
        return encoding.world_from_camera[:, None, :3, :3] @ jacobian

    def query(self, encoding: Encoding, points: Float[Tensor, "B N 3"]) -> FieldOutputs:
        """σ, c and J at world points (B, N, 3)."""
        c = self.config
        camera_points = to_camera(points, encoding.world_from_camera)
        sampled = _sample_volume(encoding.features, encoding, camera_points)
        groups = sampled.split(_channel_groups([c.width] * (2 if c.feature_skip else 1), c), -1)
        skip = groups[1] if c.feature_skip else None
        first = self.point_input(positional_encoding(self._centred(points, camera_points), c.frequencies))
        first = first + groups[0]
        if c.depth_prior:
            first = first + self.offset_input(self._offset_encoding(camera_points, groups[-1]))
        if encoding.geometry_command is not None:
            first = first + encoding.geometry_command[:, None, :]
        h = F.relu(first)
        skip_at = len(self.trunk) // 2
        for i, layer in enumerate(self.trunk):
            if i == skip_at and skip is not None:
                h = h + skip
            h = F.relu(layer(h)) + h  # residual: trains faster from scratch
        density = F.softplus(self.density_head(h)[..., 0] - 1.0) * c.density_scale
        rgb = torch.sigmoid(self.rgb_head(h))
        if c.jacobian != "samples":
            return FieldOutputs(density, rgb, None)
        jacobian_camera = self.jacobian_head(h).unflatten(-1, (3, c.n_commands)) * c.jacobian_scale_m
        rotation = encoding.world_from_camera[:, None, :3, :3]
        return FieldOutputs(density, rgb, rotation @ jacobian_camera)


class SurfaceJacobian(nn.Module):
    """The surface Jacobian's MLP: its input layer's pieces (applied by the field, see
    :meth:`NeuralJacobianField.query_jacobian`), residual hidden layers, and J's 3·n outputs."""

    def __init__(self, config: FieldConfig, encoded: int):
        super().__init__()
        width = config.jacobian_hidden
        self.point_input = nn.Linear(encoded, width)
        self.feature_input = nn.Conv2d(config.feature_dim, width, 1, bias=False)  # applied to the sampled features
        if config.depth_prior:
            self.offset_input = nn.Linear(1 + 2 * config.frequencies, width)
        if config.command_input:
            self.command_input = nn.Linear(config.n_commands, width, bias=False)
        self.hidden = nn.ModuleList([nn.Linear(width, width) for _ in range(config.jacobian_layers)])
        self.output = nn.Linear(width, 3 * config.n_commands)

    def forward(self, first: Tensor) -> Tensor:
        h = F.relu(first)
        for layer in self.hidden:
            h = F.relu(layer(h)) + h
        return self.output(h)


class EncodedField:
    """One encoded image's field, as the renderer queries it (:data:`njf_model.render.Query`)."""

    def __init__(self, field: NeuralJacobianField, encoding: Encoding):
        self.field, self.encoding = field, encoding

    def __call__(self, points: Tensor) -> FieldOutputs:
        return self.field.query(self.encoding, points)

    def jacobian(self, points: Tensor) -> Tensor:
        return self.field.query_jacobian(self.encoding, points)


def _channel_groups(features: list[int], c: FieldConfig) -> list[int]:
    """The channel groups of an encoded volume (see :meth:`NeuralJacobianField.encode`): its feature
    groups, then the depth estimate's one channel when the model has the depth prior."""
    return features + ([1] if c.depth_prior else [])


def _bilinear_corners(x: Tensor, y: Tensor, width: int, height: int) -> tuple[Tensor, Tensor]:
    """The four feature pixels around each point (x, y: (B, N), in feature pixels, centres at
    integers) as flat row indices into the batch's (B·height·width) pixels, and their bilinear
    weights; (B·N, 4) each. A corner outside the map, or a point that is not finite, has weight 0
    (the map is zero outside, as grid_sample's zeros padding)."""
    batch = x.shape[0]
    finite = torch.isfinite(x) & torch.isfinite(y)
    # clamped a little outside the map: far-off points floor to indices that still fit a long
    x = torch.where(finite, x, -2.0).clamp(-2.0, width + 1.0)
    y = torch.where(finite, y, -2.0).clamp(-2.0, height + 1.0)
    left, top = x.floor(), y.floor()
    right_share, bottom_share = x - left, y - top
    left, top = left.long(), top.long()
    first_row = (torch.arange(batch, device=x.device) * (height * width))[:, None]
    indices, weights = [], []
    for dx, dy, weight in ((0, 0, (1 - right_share) * (1 - bottom_share)), (1, 0, right_share * (1 - bottom_share)),
                           (0, 1, (1 - right_share) * bottom_share), (1, 1, right_share * bottom_share)):
        column, row = left + dx, top + dy
        inside = (column >= 0) & (column < width) & (row >= 0) & (row < height)
        indices.append(torch.where(inside, first_row + row * width + column, 0))
        weights.append(torch.where(inside, weight, 0.0))
    return torch.stack(indices, -1).reshape(-1, 4), torch.stack(weights, -1).reshape(-1, 4)


def _sample_volume(volume: Tensor, encoding: Encoding, camera_points: Tensor) -> Tensor:
    """A feature volume of the input view, bilinearly, at the points' projections into it (zeros outside).

    The lookup is a weighted sum of each point's four nearest feature pixels (F.embedding_bag over
    the volume's pixels as rows of channels). It equals grid_sample(align_corners=False, zeros
    padding), and on a channels-last volume (as :meth:`NeuralJacobianField.encode` makes them) its
    backward adds whole rows of channels where grid_sample's scatters channel by channel: a
    training step's two lookups, forward and back, take about half the time."""
    K = encoding.K
    z = camera_points[..., 2].clamp(min=1e-4)
    x = camera_points[..., 0] / z * K[:, None, 0, 0] + K[:, None, 0, 2]
    y = camera_points[..., 1] / z * K[:, None, 1, 1] + K[:, None, 1, 2]
    batch, channels, height, width = volume.shape
    image_width, image_height = encoding.image_size
    # Image pixel centres at integers; the map covers the image edge to edge, so an image pixel
    # edge at -0.5 is the map's edge at -0.5 too.
    indices, weights = _bilinear_corners((x + 0.5) * (width / image_width) - 0.5,
                                         (y + 0.5) * (height / image_height) - 0.5, width, height)
    rows = volume.permute(0, 2, 3, 1).reshape(batch * height * width, channels)  # a view when channels-last
    sampled = F.embedding_bag(indices, rows, per_sample_weights=weights.to(rows.dtype), mode="sum")
    # callers split the channels rather than slice them: a select or a slice makes autograd fill and
    # copy a zero gradient of the whole sampled volume, split's backward is one cat.
    return sampled.reshape(batch, camera_points.shape[1], channels)
