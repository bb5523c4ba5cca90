"""`njf eval-depth-flow`: the paper's perception results (Extended Data Table 2) on held-out data.

For every held-out timestep, every camera in turn is the single input view: it is encoded once,
then every target view (the input view itself and the others, ``views="all"``) is rendered with
the sample's command change δu. Per rendered image (docs/evaluation.md):

- depth error, mm: |predicted - reference| averaged over the image's pixels whose reference
  depth is valid (0 < d <= far, as training supervises it), and over its robot pixels;
- flow error, px: ||predicted - reference|| averaged over pixels whose reference flow is known,
  and over robot pixels; also rescaled to the capture resolution (divided by the resize factor).

References: the captured depth and the shard's flow; in the sim also the clean ground-truth depth
and exact flow, brought to the training resolution as the shards resample (robot pixels are the
ground-truth segmentation in the sim, the shard mask otherwise). Baselines in the same table:
zero motion, and the training split's per-camera, per-pixel mean flow (and mean depth). In the
sim the marker Jacobians are compared with the finite-difference ground truth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from njf_data.dataset import SHARDS_DIR, Dataset
from njf_data.errors import NjfError
from njf_data.shards import ShardDataset, ShardIndex, TrainingTuple
from njf_data.shards import resample
from njf_model.inference import TrainedModel, image_pixels
from njf_model.train import checkpoint_at

METRICS_SCHEMA = "metrics.schema.json"
SWEEP_RATIOS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6)
MIN_CHANNEL_NORM_M = 1e-3  # a marker's GT Jacobian column below this (m per unit) has no direction
VISIBLE_TOLERANCE_M, VISIBLE_TOLERANCE_FRACTION = 0.005, 0.02


@dataclass
class EvalOptions:
    split: str = "test"
    views: str = "all"  # "all": render into every camera; "input": only into the input view
    max_samples: int | None = None
    occlusion_ratios: tuple[float, ...] | None = None  # None: no occlusion sweep
    seed: int = 0


# --- error measures (one rendered image) -------------------------------------------------------

def valid_depth(reference: np.ndarray, where: np.ndarray, far: float) -> np.ndarray:
    """The ``where`` pixels whose reference depth is measured and within the far bound."""
    return where & (reference > 0) & (reference <= far)


def depth_error_mm(predicted: np.ndarray, reference: np.ndarray, where: np.ndarray, far: float,
                   statistic=np.mean) -> float:
    """Mean (or ``statistic``, e.g. np.median) |predicted - reference| in mm over ``where`` pixels
    with a valid reference (NaN if none). The mean is carried by a few silhouette and
    self-occlusion pixels, the median by the rest."""
    valid = valid_depth(reference, where, far)
    return float(statistic(np.abs(predicted - reference)[valid]) * 1000.0) if valid.any() else float("nan")


def flow_error_px(predicted: np.ndarray, reference: np.ndarray, where: np.ndarray) -> float:
    """Mean end-point error in px over ``where`` pixels whose reference flow is known (NaN if none)."""
    valid = where & np.isfinite(reference).all(-1)
    return float(np.linalg.norm(predicted - reference, axis=-1)[valid].mean()) if valid.any() else float("nan")


def stats(values) -> dict:
    """{mean, std, count} of the finite values (None where there are none)."""
    values = np.asarray([v for v in values if v is not None and np.isfinite(v)], dtype=float)
    if values.size == 0:
        return {"mean": None, "std": None, "count": 0}
    return {"mean": float(values.mean()), "std": float(values.std()), "count": int(values.size)}


# --- ground truth at the training resolution ---------------------------------------------------

class EpisodeTruth:
    """The sim's ground truth of one episode, resampled the way the shards resample."""

    def __init__(self, root: Path, episode: str, camera_ids: list[str], size: tuple[int, int]):
        import json

        folder = root / "groundtruth" / episode
        self.folder, self.camera_ids, self.size = folder, camera_ids, size
        cameras = {c["id"]: c for c in json.loads((folder / "cameras.json").read_text())["cameras"]}
        self.capture_K = {c: np.asarray(cameras[c]["K"]) for c in camera_ids}
        self.capture_pose = {c: np.asarray(cameras[c]["world_from_camera"]) for c in camera_ids}
        with np.load(folder / "state.npz") as state:
            self.state = {k: state[k] for k in state.files}
        self._cached: tuple = (None, None)

    def observation(self, step: int) -> dict:
        """Per camera (in ``camera_ids`` order): clean depth, robot mask, the robot body at each pixel
        (an index into ``body_names``, -1 off the robot), flow (NaN where occluded), at the training
        resolution; and the clean depth at capture resolution."""
        if self._cached[0] != step:
            self._cached = (step, self._observation(step))
        return self._cached[1]

    def _observation(self, step: int) -> dict:
        with np.load(self.folder / f"obs-{step:06d}.npz") as data:
            obs = {k: data[k] for k in data.files}
        order = [list(obs["camera_ids"]).index(c) for c in self.camera_ids]
        depth, robot, body, flow = [], [], [], []
        for c in order:
            exact = obs["flow"][c].astype(np.float32)
            exact[obs["occluded"][c]] = np.nan
            on_robot = obs["segmentation"][c] >= 0
            # the robot's own depth at a robot pixel, as the shards have it (resample.resize_depth)
            depth.append(resample.resize_depth(obs["depth"][c], self.size, regions=on_robot))
            robot.append(resample.resize_nearest(on_robot, self.size))
            body.append(resample.resize_nearest(obs["segmentation"][c], self.size))
            flow.append(resample.resize_flow(exact, self.size))
        return {"depth": np.stack(depth), "robot": np.stack(robot), "body": np.stack(body), "flow": np.stack(flow),
                "capture_depth": obs["depth"][order]}

    @property
    def body_names(self) -> list[str]:
        """The robot's bodies, in the order the ``body`` images index them."""
        return [str(name) for name in self.state["body_names"]]

    def marker_jacobians(self, step: int) -> tuple[np.ndarray, np.ndarray] | None:
        """(markers (M, 3) world at observation ``step``, GT Jacobians (M, 3, n)) if measured there."""
        steps = list(self.state["jacobian_steps"])
        if step not in steps:
            return None
        return self.state["markers"][step], self.state["marker_jacobians"][steps.index(step)]

    def seen_markers(self, step: int, camera: str) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(markers (M, 3), GT Jacobians (M, 3, n), visible (M,)) at observation ``step`` for ``camera``:
        visible where in its image and not hidden by the clean depth at capture resolution; None where
        the Jacobians were not measured."""
        measured = self.marker_jacobians(step)
        if measured is None:
            return None
        points, jacobians = measured
        clean_depth = self.observation(step)["capture_depth"][self.camera_ids.index(camera)]
        _, visible = visible_markers(points, self.capture_K[camera], self.capture_pose[camera], clean_depth)
        return points, jacobians, visible


def visible_markers(points: np.ndarray, K: np.ndarray, world_from_camera: np.ndarray, clean_depth: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(pixels (M, 2), visible (M,)) of world points in one camera: in the image and not hidden
    according to the clean depth of that camera (at the resolution of K and ``clean_depth``)."""
    camera = (points - world_from_camera[:3, 3]) @ world_from_camera[:3, :3]
    z = camera[:, 2]
    safe = np.where(np.abs(z) < 1e-9, 1e-9, z)
    pixels = np.stack([camera[:, 0] / safe * K[0, 0] + K[0, 2], camera[:, 1] / safe * K[1, 1] + K[1, 2]], -1)
    height, width = clean_depth.shape
    col, row = np.round(pixels[:, 0]).astype(int), np.round(pixels[:, 1]).astype(int)
    inside = (z > 0) & (col >= 0) & (col < width) & (row >= 0) & (row < height)
    seen = clean_depth[row.clip(0, height - 1), col.clip(0, width - 1)]
    visible = inside & (np.abs(seen - z) <= np.maximum(VISIBLE_TOLERANCE_M, VISIBLE_TOLERANCE_FRACTION * z))
    return pixels, visible


def jacobian_scores(predicted: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per marker: relative Frobenius error (M,), and cosine similarity per channel (M, n),
    NaN for channels whose GT column is shorter than MIN_CHANNEL_NORM_M."""
    relative = np.linalg.norm(predicted - truth, axis=(1, 2)) / np.maximum(np.linalg.norm(truth, axis=(1, 2)), 1e-12)
    p_norm, t_norm = np.linalg.norm(predicted, axis=1), np.linalg.norm(truth, axis=1)
    cosine = (predicted * truth).sum(1) / np.maximum(p_norm * t_norm, 1e-12)
    return relative, np.where(t_norm >= MIN_CHANNEL_NORM_M, cosine, np.nan)


# --- the evaluation ----------------------------------------------------------------------------

def training_means(folder: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per camera, per pixel mean flow (C, H, W, 2) and mean valid depth (C, H, W) of the train split
    (0 where nothing was known): the "mean of the training set" baseline."""
    flow_sum = flow_count = depth_sum = depth_count = 0
    for sample in ShardDataset(folder, "train", as_tensors=False):
        known = np.isfinite(sample.flow).all(-1)
        flow_sum = flow_sum + np.where(known[..., None], sample.flow, 0.0)
        flow_count = flow_count + known
        depth_sum, depth_count = depth_sum + sample.depth, depth_count + (sample.depth > 0)
    return (flow_sum / np.maximum(flow_count, 1)[..., None], depth_sum / np.maximum(depth_count, 1))


def evaluation_samples(folder: Path, split: str, max_samples: int | None) -> list[TrainingTuple]:
    """The split's samples, or ``max_samples`` of them spread evenly over it (in stored order, so from
    every episode) rather than its first few: consecutive steps of one episode are nearly the same
    poses, and three of them judged a model on one configuration of the robot."""
    dataset = ShardDataset(folder, split, as_tensors=False)
    total = len(dataset)
    if max_samples is None or max_samples >= total:
        return list(dataset)
    wanted = set(np.linspace(0, total - 1, max_samples).round().astype(int).tolist())
    samples = []
    for n, sample in enumerate(dataset):
        if n in wanted:
            samples.append(sample)
        if len(samples) == len(wanted):
            break
    return samples


def black_patches(image: np.ndarray, ratio: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """Black squares at random places until at least ``ratio`` of the image is covered (Ext. Data
    Fig. 6); returns the patched image and the fraction covered."""
    height, width = image.shape[:2]
    covered = np.zeros((height, width), bool)
    while covered.mean() < ratio:
        side = max(1, int(round(np.sqrt(height * width) * rng.uniform(0.08, 0.2))))
        top, left = rng.integers(0, max(1, height - side + 1)), rng.integers(0, max(1, width - side + 1))
        covered[top:top + side, left:left + side] = True
    out = image.copy()
    out[covered] = 0
    return out, float(covered.mean())


class Evaluator:
    """One trained model on one dataset's shards (and ground truth, if the dataset has it)."""

    def __init__(self, model: TrainedModel, dataset_root: Path, options: EvalOptions):
        self.model, self.options = model, options
        self.dataset = Dataset.open(dataset_root)
        self.folder = self.dataset.path(SHARDS_DIR)
        self.index = ShardIndex.open(self.folder).index
        self.size = tuple(self.index["resolution"])
        if self.size != model.resolution or self.index["command_names"] != model.command_names:
            raise NjfError(f"the shards of {dataset_root} ({self.size[0]}x{self.size[1]}, commands "
                           f"{self.index['command_names']}) are not what the run was trained on; pass its --dataset")
        self.camera_ids = list(self.index["camera_ids"])
        capture = self.dataset.manifest.camera(self.camera_ids[0])
        self.capture_size = (capture.width, capture.height)
        self.scale = resample.scale_factor(self.capture_size, self.size)
        self.has_truth = (self.dataset.root / "groundtruth").is_dir()
        self.pixels = image_pixels(*self.size)
        self._truth: dict[str, EpisodeTruth] = {}
        self.timing = {"encodes": 0, "encode_s": 0.0, "renders": 0, "render_s": 0.0}

    def truth(self, episode: str) -> EpisodeTruth | None:
        if not self.has_truth:
            return None
        if episode not in self._truth:
            self._truth[episode] = EpisodeTruth(self.dataset.root, episode, self.camera_ids, self.size)
        return self._truth[episode]

    def encode(self, image, K, pose, command=None):
        started = time.perf_counter()
        encoding = self.model.encode(image, K, pose, command)
        self.timing["encodes"] += 1
        self.timing["encode_s"] += time.perf_counter() - started
        return encoding

    def render(self, encoding, K, pose, delta=None):
        started = time.perf_counter()
        out = self.model.render(encoding, K, pose, self.pixels, delta=delta)
        self.timing["renders"] += 1
        self.timing["render_s"] += time.perf_counter() - started
        width, height = self.size
        depth = out.depth.numpy().reshape(height, width)
        flow = out.flow.numpy().reshape(height, width, 2) if out.flow is not None else None
        return depth, flow

    def targets(self, i: int) -> list[int]:
        return [i] if self.options.views == "input" else list(range(len(self.camera_ids)))

    def sample_records(self, sample: TrainingTuple, means: tuple[np.ndarray, np.ndarray]
                       ) -> tuple[list[dict], list[dict]]:
        """One record per (input camera, target camera) of a sample with every error of every predictor;
        and one Jacobian record per input camera that sees a marker (sim). One encode per input view."""
        truth = self.truth(sample.episode)
        gt = truth.observation(sample.step) if truth is not None else None
        robot = gt["robot"] if gt is not None else sample.mask
        far, s = self.model.far, self.scale
        records, jacobians = [], []
        for i, input_camera in enumerate(sample.camera_ids):
            encoding = self.encode(self.model.input_image(sample, i), sample.K[i], sample.world_from_camera[i],
                                   sample.command)
            jacobian = self.jacobian_record(sample, i, encoding)
            if jacobian is not None:
                jacobians.append(jacobian)
            for j in self.targets(i):
                depth, flow = self.render(encoding, sample.K[j], sample.world_from_camera[j], sample.delta)
                everywhere = np.ones(robot[j].shape, bool)
                # Robot pixels whose surface (by each reference depth) lies outside the robot box: the
                # run samples no ray there, so their depth is out of its reach whatever it learnt.
                outside_boxes = {name: self.model.outside_box(reference, sample.K[j], sample.world_from_camera[j])
                                 for name, reference in (("captured", sample.depth[j]),
                                                         ("groundtruth", None if gt is None else gt["depth"][j]))
                                 if reference is not None}
                best = outside_boxes["groundtruth" if gt is not None else "captured"]
                best_depth = gt["depth"][j] if gt is not None else sample.depth[j]
                robot_valid = valid_depth(best_depth, robot[j], far)
                predictors = {"model": (depth, flow), "zero_motion": (None, np.zeros_like(flow)),
                              "train_mean": (means[1][j], means[0][j])}
                values = {}
                for name, (d, f) in predictors.items():
                    v = {}
                    references = [("captured", sample.depth[j], "shard", sample.flow[j])]
                    if gt is not None:
                        references.append(("groundtruth", gt["depth"][j], "groundtruth", gt["flow"][j]))
                    for depth_ref, depth_image, flow_ref, flow_image in references:
                        outside = robot[j] & outside_boxes[depth_ref]
                        for pixels, where in (("all", everywhere), ("robot", robot[j]),
                                              ("robot_outside_box", outside)):
                            if d is not None:
                                v[f"depth_{depth_ref}_{pixels}_mm"] = depth_error_mm(d, depth_image, where, far)
                                v[f"depth_{depth_ref}_{pixels}_median_mm"] = depth_error_mm(d, depth_image, where,
                                                                                           far, np.median)
                            error = flow_error_px(f, flow_image, where)
                            v[f"flow_{flow_ref}_{pixels}_px"] = error
                            v[f"flow_{flow_ref}_{pixels}_capture_px"] = error / s
                    values[name] = v
                records.append({"episode": sample.episode, "step": int(sample.step), "input_camera": input_camera,
                                "target_camera": sample.camera_ids[j], "values": values,
                                "robot_pixels": int(robot_valid.sum()),
                                "robot_pixels_outside_box": int((robot_valid & best).sum())})
        return records, jacobians

    def jacobian_record(self, sample: TrainingTuple, i: int, encoding) -> dict | None:
        """Input camera i: the visible markers' predicted vs ground-truth Jacobians (sim only)."""
        truth = self.truth(sample.episode)
        camera = sample.camera_ids[i]
        seen = truth.seen_markers(sample.step, camera) if truth is not None else None
        if seen is None or not seen[2].any():
            return None
        points, gt_jacobians, visible = seen
        pixels, _ = visible_markers(points, sample.K[i], sample.world_from_camera[i], np.zeros(self.size[::-1]))
        rendered = self.model.render(encoding, sample.K[i], sample.world_from_camera[i],
                                     torch.as_tensor(pixels[visible], dtype=torch.float32))
        relative, cosine = jacobian_scores(rendered.jacobian.numpy().astype(float), gt_jacobians[visible])
        return {"episode": sample.episode, "step": int(sample.step), "input_camera": camera,
                "markers": int(visible.sum()), "relative_frobenius": relative.tolist(),
                "cosine": np.where(np.isfinite(cosine), cosine, None).tolist()}

    def sweep(self, samples: list[TrainingTuple], ratios) -> list[dict]:
        """Depth error against the best reference vs the black-patch ratio of the input image."""
        reference = "groundtruth" if self.has_truth else "captured"
        rows = []
        for ratio in ratios:
            errors = {"all": [], "robot": []}
            achieved = []
            for sample in samples:
                truth = self.truth(sample.episode)
                gt = truth.observation(sample.step) if truth is not None else None
                depth_refs, robot = (gt["depth"], gt["robot"]) if gt is not None else (sample.depth, sample.mask)
                for i in range(len(sample.camera_ids)):
                    rng = np.random.default_rng([self.options.seed, sample.step, i, int(ratio * 1000),
                                                 sum(map(ord, sample.episode))])
                    image, covered = black_patches(self.model.input_image(sample, i), ratio, rng)
                    achieved.append(covered)
                    encoding = self.encode(image, sample.K[i], sample.world_from_camera[i], sample.command)
                    for j in self.targets(i):
                        depth, _ = self.render(encoding, sample.K[j], sample.world_from_camera[j])
                        errors["all"].append(depth_error_mm(depth, depth_refs[j], np.ones_like(robot[j]),
                                                            self.model.far))
                        errors["robot"].append(depth_error_mm(depth, depth_refs[j], robot[j], self.model.far))
            rows.append({"ratio": float(ratio), "achieved_ratio": float(np.mean(achieved)), "reference": reference,
                         "depth_all_mm": stats(errors["all"]), "depth_robot_mm": stats(errors["robot"])})
        return rows


def _aggregate(records: list[dict], camera_ids: list[str]) -> dict:
    """metric -> predictor -> {overall, input_view, other_views, per_camera (by input camera)}."""
    table: dict = {}
    for predictor in records[0]["values"]:
        for metric in records[0]["values"][predictor]:
            def pick(keep):
                return stats(r["values"][predictor][metric] for r in records if keep(r))
            table.setdefault(metric, {})[predictor] = {
                "overall": pick(lambda r: True),
                "input_view": pick(lambda r: r["input_camera"] == r["target_camera"]),
                "other_views": pick(lambda r: r["input_camera"] != r["target_camera"]),
                "per_camera": {c: pick(lambda r, c=c: r["input_camera"] == c) for c in camera_ids}}
    return table


def _outside_share(records: list[dict]) -> float | None:
    """The share of all evaluated robot pixels (with a valid reference depth) whose surface lies
    outside the run's robot box."""
    robot = sum(r["robot_pixels"] for r in records)
    return sum(r["robot_pixels_outside_box"] for r in records) / robot if robot else None


HEADLINES = {"depth_error_robot_mm": ("depth", "robot"), "depth_error_all_mm": ("depth", "all"),
             "depth_median_error_robot_mm": ("depth", "robot", "median_"),
             "depth_error_robot_outside_box_mm": ("depth", "robot_outside_box"),
             "flow_error_robot_px": ("flow", "robot"), "flow_error_all_px": ("flow", "all")}


def headline_metric(headline: str, ground_truth: bool) -> str:
    """The per-image record metric a headline averages: against the sim's ground truth where the
    dataset has it, else against the captured depth and the shard's flow."""
    if headline not in HEADLINES:
        raise NjfError(f"unknown headline {headline!r}; choose one of {', '.join(HEADLINES)}")
    quantity, pixels, *statistic = HEADLINES[headline]
    statistic = statistic[0] if statistic else ""
    if quantity == "depth":
        return f"depth_{'groundtruth' if ground_truth else 'captured'}_{pixels}_{statistic}mm"
    return f"flow_{'groundtruth' if ground_truth else 'shard'}_{pixels}_px"


def _sample_means(records: list[dict], metric: str) -> dict:
    """(episode, step) -> the model's ``metric`` averaged over that sample's images (NaN-free ones)."""
    by_sample: dict = {}
    for r in records:
        by_sample.setdefault((r["episode"], r["step"]), []).append(r["values"]["model"][metric])
    means = {}
    for key, values in by_sample.items():
        values = np.asarray([np.nan if v is None else v for v in values], dtype=float)
        if np.isfinite(values).any():
            means[key] = float(np.nanmean(values))
    return means


def _standard_error_over_samples(records: list[dict], metric: str) -> float | None:
    """The standard error of the model's mean ``metric`` over the evaluated samples: each sample's
    images averaged first, since the images of one sample share its pose and move together (the
    flow error of a sample with large motion is high in every camera). None under two samples."""
    means = list(_sample_means(records, metric).values())
    if len(means) < 2:
        return None
    return float(np.std(means, ddof=1) / np.sqrt(len(means)))


def paired_difference(document: dict, baseline: dict, headline: str = "depth_error_robot_mm") -> dict:
    """``document``'s headline minus ``baseline``'s, sample by sample, on the samples both scored.

    Two runs scored on the same samples differ less than either's own standard error suggests,
    because hard poses are hard for both: the standard error of the per-sample differences is the
    one that says whether a change helped."""
    # By the dataset's folder name: the same capture rebuilt elsewhere holds the same samples.
    for what, read in (("dataset", lambda d: Path(d["dataset"]).name), ("split", lambda d: d["split"]),
                       ("views", lambda d: d["views"])):
        if read(document) != read(baseline):
            raise NjfError(f"the two evaluations differ in {what} ({read(document)} against {read(baseline)}); "
                           "compare evaluations of the same samples")
    if document["ground_truth"] != baseline["ground_truth"]:
        raise NjfError("one evaluation has ground truth and the other has not; evaluate both on the same dataset")
    metric = headline_metric(headline, document["ground_truth"])
    ours, theirs = _sample_means(document["records"], metric), _sample_means(baseline["records"], metric)
    shared = sorted(set(ours) & set(theirs))
    if not shared:
        raise NjfError("the two evaluations share no sample; evaluate both with the same --split and --max-samples")
    differences = np.array([ours[k] - theirs[k] for k in shared])
    error = float(np.std(differences, ddof=1) / np.sqrt(len(shared))) if len(shared) > 1 else None
    return {"headline": headline, "metric": metric, "samples": len(shared),
            "only_in_one": len(set(ours) ^ set(theirs)),
            "mean": float(np.mean([ours[k] for k in shared])),
            "baseline_mean": float(np.mean([theirs[k] for k in shared])),
            "difference": float(differences.mean()), "standard_error": error,
            "better_samples": int((differences < 0).sum()), "worse_samples": int((differences > 0).sum()),
            "per_sample": [{"episode": episode, "step": step, "difference": float(d)}
                           for (episode, step), d in zip(shared, differences)]}


def _jacobian_summary(records: list[dict], command_names: list[str]) -> dict | None:
    if not records:
        return None
    relative = [v for r in records for v in r["relative_frobenius"]]
    cosine = np.array([row for r in records for row in r["cosine"]], dtype=float).reshape(-1, len(command_names))
    return {"reference": "marker_jacobians (finite differences, per normalised servo target)",
            "pairs": len(records), "markers": int(sum(r["markers"] for r in records)),
            "relative_frobenius": stats(relative), "cosine": stats(cosine.flatten()),
            "cosine_per_channel": {name: stats(cosine[:, k]) for k, name in enumerate(command_names)},
            "records": records}


def evaluate(run: Path | str, dataset_root: Path | str | None = None, options: EvalOptions | None = None,
             progress=None, checkpoint_step: int | None = None) -> dict:
    """Evaluate a run (its latest checkpoint, or the one saved at ``checkpoint_step``) on a split of
    its dataset; returns the metrics document (metrics.schema.json)."""
    options = options or EvalOptions()
    run = Path(run)
    checkpoint = checkpoint_at(run, checkpoint_step) if checkpoint_step is not None else None
    model = TrainedModel.load(run, checkpoint)
    dataset_root = Path(dataset_root or model.meta["dataset"])
    evaluator = Evaluator(model, dataset_root, options)
    started = time.perf_counter()
    samples = evaluation_samples(evaluator.folder, options.split, options.max_samples)
    means = training_means(evaluator.folder)
    records, jacobians = [], []
    for n, sample in enumerate(samples):
        images, markers = evaluator.sample_records(sample, means)
        records.extend(images)
        jacobians.extend(markers)
        if progress is not None:
            progress(n + 1, len(samples))
    table = _aggregate(records, evaluator.camera_ids)
    reference = "groundtruth" if evaluator.has_truth else None

    metric = {name: headline_metric(name, evaluator.has_truth) for name in HEADLINES}

    timing = evaluator.timing
    document = {
        "run": str(run), "checkpoint_step": model.step, "dataset": str(evaluator.dataset.root),
        "split": options.split, "views": options.views, "samples": len(samples), "images": len(records),
        "cameras": evaluator.camera_ids, "command_names": model.command_names,
        "resolution": list(evaluator.size), "capture_resolution": list(evaluator.capture_size),
        "capture_scale": evaluator.scale, "far_m": model.far, "ground_truth": evaluator.has_truth,
        "sources": evaluator.index["sources"], "headline_reference": reference or "captured depth, shard flow",
        **{name: table[metric[name]]["model"]["overall"]["mean"] for name in HEADLINES},
        "robot_outside_box_share": _outside_share(records),
        "standard_errors": {name: _standard_error_over_samples(records, metric[name]) for name in HEADLINES},
        "metrics": table, "jacobian": _jacobian_summary(jacobians, model.command_names),
        "occlusion_sweep": evaluator.sweep(samples, options.occlusion_ratios) if options.occlusion_ratios else None,
        "timing": {"encode_ms": 1000 * timing["encode_s"] / max(timing["encodes"], 1),
                   "render_ms_per_image": 1000 * timing["render_s"] / max(timing["renders"], 1),
                   "seconds": time.perf_counter() - started, "threads": torch.get_num_threads()},
        "records": records,
    }
    return _finite(document)


# --- the report ----------------------------------------------------------------------------------

def _finite(value):
    """The document with NaN/inf turned into null (JSON has no NaN)."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not np.isfinite(value):
        return None
    return value
