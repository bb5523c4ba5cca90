"""Per-feature statistics of a shard set (count, mean, std, min, max per channel), as LeRobot keeps them.

Accumulated shard by shard as JSON-able partial sums, so the shard stage's units can
report them in their records and the index merges them without reading a sample again.
"""

from __future__ import annotations

import numpy as np

from njf_data.shards.sample import TrainingTuple


def _values(sample: TrainingTuple) -> dict[str, np.ndarray]:
    """Feature -> (N, channels) values that count (valid depth, known flow)."""
    valid_depth = sample.depth > 0
    known_flow = np.isfinite(sample.flow).all(axis=-1)
    return {
        "rgb": sample.rgb.reshape(-1, 3).astype(np.float64) / 255.0,
        "depth_m": sample.depth[valid_depth].reshape(-1, 1).astype(np.float64),
        "robot_depth_m": sample.depth[valid_depth & sample.mask].reshape(-1, 1).astype(np.float64),
        "flow_px": sample.flow[known_flow].reshape(-1, 2).astype(np.float64),
        "robot_flow_px": sample.flow[known_flow & sample.mask].reshape(-1, 2).astype(np.float64),
        "mask": sample.mask.reshape(-1, 1).astype(np.float64),
        "command": sample.command.reshape(1, -1),
        "delta": sample.delta.reshape(1, -1),
    }


def empty() -> dict:
    return {}


def add(partial: dict, sample: TrainingTuple) -> dict:
    """Fold one sample into the partial sums (returns the updated dict)."""
    for name, values in _values(sample).items():
        if values.size == 0:
            continue
        entry = partial.get(name)
        if entry is None:
            entry = partial[name] = {"count": 0, "sum": [0.0] * values.shape[1], "sum_sq": [0.0] * values.shape[1],
                                     "min": [float("inf")] * values.shape[1], "max": [float("-inf")] * values.shape[1]}
        entry["count"] += int(values.shape[0])
        entry["sum"] = (np.asarray(entry["sum"]) + values.sum(axis=0)).tolist()
        entry["sum_sq"] = (np.asarray(entry["sum_sq"]) + (values ** 2).sum(axis=0)).tolist()
        entry["min"] = np.minimum(entry["min"], values.min(axis=0)).tolist()
        entry["max"] = np.maximum(entry["max"], values.max(axis=0)).tolist()
    return partial


def merge(partials: list[dict]) -> dict:
    merged: dict = {}
    for partial in partials:
        for name, entry in partial.items():
            into = merged.setdefault(name, {"count": 0, "sum": np.zeros(len(entry["sum"])),
                                            "sum_sq": np.zeros(len(entry["sum"])),
                                            "min": np.full(len(entry["sum"]), np.inf),
                                            "max": np.full(len(entry["sum"]), -np.inf)})
            into["count"] += entry["count"]
            into["sum"] = into["sum"] + np.asarray(entry["sum"])
            into["sum_sq"] = into["sum_sq"] + np.asarray(entry["sum_sq"])
            into["min"] = np.minimum(into["min"], entry["min"])
            into["max"] = np.maximum(into["max"], entry["max"])
    return merged


def finalize(merged: dict) -> dict:
    """Partial sums -> {feature: {count, mean, std, min, max}} lists per channel."""
    stats = {}
    for name, entry in merged.items():
        count = max(entry["count"], 1)
        mean = np.asarray(entry["sum"]) / count
        variance = np.maximum(np.asarray(entry["sum_sq"]) / count - mean ** 2, 0.0)
        stats[name] = {"count": int(entry["count"]), "mean": mean.tolist(), "std": np.sqrt(variance).tolist(),
                       "min": np.asarray(entry["min"], dtype=float).tolist(),
                       "max": np.asarray(entry["max"], dtype=float).tolist()}
    return stats


def pool(finalized: list[dict]) -> dict:
    """The statistics of several shard sets together, from each set's finalized statistics: each is
    turned back into partial sums and merged. Only features every set has are kept."""
    common = set.intersection(*(set(stats) for stats in finalized))
    partials = [{name: {"count": entry["count"], "sum": (np.asarray(entry["mean"]) * entry["count"]).tolist(),
                        "sum_sq": ((np.square(entry["std"]) + np.square(entry["mean"])) * entry["count"]).tolist(),
                        "min": entry["min"], "max": entry["max"]}
                 for name, entry in stats.items() if name in common} for stats in finalized]
    return finalize(merge(partials))
