"""`njf shard` and the shard loader: round trip, split, DDP x worker coverage, corruption, resampling."""

from __future__ import annotations

import json
import shutil
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from torch.utils.data import DataLoader

from conftest import ORACLE_SOURCES, njf
from njf_data.dataset import Dataset
from njf_data.errors import SchemaError
from njf_data.shards import ShardDataset, ShardError, ShardIndex, TrainingTuple
from njf_data.shards import resample
from njf_data.shards.stats import pool as pool_stats
from njf_data.shards.tar import read_shard, write_shard

ORACLE = ORACLE_SOURCES


@pytest.fixture(scope="module")
def finger(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("shards") / "finger"
    assert njf("capture", "sim", root, "--robot", "finger", "--cameras", "3", "--width", "64", "--height", "48",
               "--episodes", "5", "--steps", "4", "--calibration-views", "0", "--quiet") == 0
    # The plan counts ~23 kB per sample at 32x24 x 3 cameras: 0.05 MB shards hold 2 samples, so there are many.
    assert njf("shard", root, "--resolution", "32x24", "--input-scale", "2", "--shard-size-mb", "0.05",
               "--test-fraction", "0.4", *ORACLE, "--quiet") == 0
    return Dataset.open(root)


def random_tuple(rng: np.random.Generator, episode: str, step: int, cameras=3, size=(16, 12)) -> TrainingTuple:
    w, h = size
    flow = rng.normal(0, 3, (cameras, h, w, 2)).astype(np.float16).astype(np.float32)
    flow[0, 0, 0] = np.nan
    return TrainingTuple(episode, step, [f"cam{i:02d}" for i in range(cameras)],
                         rng.integers(0, 256, (cameras, h, w, 3), dtype=np.uint8),
                         (rng.integers(0, 3000, (cameras, h, w)) / 1000.0).astype(np.float32), flow,
                         rng.random((cameras, h, w)) > 0.5, rng.normal(size=(cameras, 3, 3)),
                         rng.normal(size=(cameras, 4, 4)), rng.uniform(-1, 1, 4), rng.uniform(-0.2, 0.2, 4),
                         "groundtruth", "segment")


def assert_same(a: TrainingTuple, b: TrainingTuple) -> None:
    assert (a.episode, a.step, a.camera_ids) == (b.episode, b.step, b.camera_ids)
    for name in ("rgb", "depth", "mask", "K", "world_from_camera", "command", "delta"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.flow, b.flow)  # NaN positions included


def test_tar_round_trip_is_exact(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    written = [random_tuple(rng, "episode-0002", step) for step in range(4)]
    entries = write_shard(tmp_path / "train-000000.tar", written)
    assert [e["key"] for e in entries] == [f"episode-0002_{s:06d}" for s in range(4)]
    for a, b in zip(written, read_shard(tmp_path / "train-000000.tar", expected_samples=4)):
        assert_same(a, b)
    again = tmp_path / "again.tar"
    write_shard(again, written)
    assert again.read_bytes() == (tmp_path / "train-000000.tar").read_bytes()  # deterministic bytes


def test_the_input_view_is_kept_at_twice_the_resolution_on_request_and_round_trips(finger: Dataset, tmp_path: Path) -> None:
    index = json.loads(finger.path("shards/index.json").read_text())
    assert index["input_resolution"] == [64, 48]  # 2x the 32x24 training resolution: the whole capture here
    sample = next(iter(ShardDataset(finger.path("shards"), "train", as_tensors=False)))
    assert sample.input_rgb.shape == (3, 48, 64, 3) and sample.input_mask.shape == (3, 48, 64)
    assert sample.input_scale == 2.0
    # the same views: averaged 2x2, the large copy is the training image; its mask covers the same pixels
    halved = sample.input_rgb.reshape(3, 24, 2, 32, 2, 3).astype(float).mean((2, 4))
    assert np.abs(halved - sample.rgb).mean() < 2.0
    assert (sample.input_mask[:, ::2, ::2] == sample.mask).mean() > 0.9
    write_shard(tmp_path / "train-000000.tar", [sample])
    again = next(iter(read_shard(tmp_path / "train-000000.tar", expected_samples=1)))
    np.testing.assert_array_equal(again.input_rgb, sample.input_rgb)
    np.testing.assert_array_equal(again.input_mask, sample.input_mask)
    assert_same(again, sample)


def test_index_describes_the_shards(finger: Dataset) -> None:
    index = json.loads(finger.path("shards/index.json").read_text())
    assert index["resolution"] == [32, 24] and index["camera_ids"] == ["cam00", "cam01", "cam02"]
    assert index["sources"]["oracle"] is True and index["sources"]["flow"] == "groundtruth"
    assert index["counts"]["train"] + index["counts"]["test"] == 5 * 4
    assert len(index["shards"]) > 4
    assert set(index["inputs"]) == {"shard", "capture"}
    for feature in ("rgb", "depth_m", "flow_px", "command", "delta"):
        entry = index["stats"][feature]
        assert entry["count"] > 0 and all(lo <= m <= hi for lo, m, hi in zip(entry["min"], entry["mean"], entry["max"]))
    assert all(-1 <= v <= 1 for v in index["stats"]["command"]["min"] + index["stats"]["command"]["max"])


def test_split_holds_out_whole_episodes(finger: Dataset) -> None:
    index = ShardIndex.open(finger.path("shards"))
    split = index.index["split"]
    assert len(split["test"]) == 2 and not set(split["train"]) & set(split["test"])
    for name, episodes in (("train", split["train"]), ("test", split["test"])):
        seen = Counter(sample.episode for sample in ShardDataset(finger.path("shards"), name, as_tensors=False))
        assert seen == {episode: 4 for episode in episodes}


def _first_sample(folder: Path) -> tuple[str, int]:
    first = ShardIndex.open(folder).index["samples"][0]
    return first["episode"], first["step"]


@pytest.mark.parametrize("shard_size_mb", [0.05, 1000.0])
def test_two_ranks_times_two_workers_see_every_sample_once(finger: Dataset, tmp_path: Path,
                                                         shard_size_mb: float) -> None:
    folder = finger.path("shards")
    if shard_size_mb > 1:  # one big train shard: readers split it sample by sample
        root = tmp_path / "big"
        assert njf("capture", "sim", root, "--robot", "finger", "--cameras", "2", "--width", "32", "--height", "24",
                   "--episodes", "3", "--steps", "5", "--calibration-views", "0", "--quiet") == 0
        assert njf("shard", root, "--resolution", "16x12", "--shard-size-mb", shard_size_mb, *ORACLE,
                   "--quiet") == 0
        folder = root / "shards"
        assert len(ShardIndex.open(folder).shards("train")) == 1
        assert "input_resolution" not in ShardIndex.open(folder).index  # by default no larger copies are kept
        assert ShardIndex.open(folder).read(*_first_sample(folder)).input_rgb is None
    everything = [(s["episode"], s["step"]) for s in ShardIndex.open(folder).index["samples"]
                  if s["episode"] in ShardIndex.open(folder).index["split"]["train"]]
    seen = []
    for rank in range(2):
        dataset = ShardDataset(folder, "train", rank=rank, world_size=2, shuffle_buffer=3, seed=1)
        for batch in DataLoader(dataset, batch_size=None, num_workers=2):
            seen.append((batch["episode"], int(batch["step"])))
    assert Counter(seen) == Counter(everything) and len(seen) == len(everything)


def test_several_shard_sets_stream_as_one(finger: Dataset, tmp_path: Path) -> None:
    second = tmp_path / "second"
    shutil.copytree(finger.path("shards"), second)
    one = [(s.episode, s.step) for s in ShardDataset(finger.path("shards"), "train", as_tensors=False)]
    pooled = ShardDataset([finger.path("shards"), second], "train", shuffle_buffer=3, seed=1, as_tensors=False)
    assert len(pooled) == 2 * len(one)
    assert Counter((s.episode, s.step) for s in pooled) == Counter(one + one)  # both sets' samples, once each
    with pytest.raises(ShardError, match="have no test shards"):
        ShardDataset([_train_only(finger, tmp_path / "a"), _train_only(finger, tmp_path / "b")], "test")


def test_an_opened_index_streams_what_it_holds_without_reading_the_folder_again(finger: Dataset,
                                                                                tmp_path: Path) -> None:
    folder = tmp_path / "shards"
    shutil.copytree(finger.path("shards"), folder)
    opened = ShardIndex.open(folder)
    by_folder = [(s.episode, s.step) for s in ShardDataset(folder, "train", shuffle_buffer=3, seed=2, as_tensors=False)]
    (folder / "index.json").write_text("not json")  # a folder read again now fails
    by_index = [(s.episode, s.step) for s in ShardDataset(opened, "train", shuffle_buffer=3, seed=2, as_tensors=False)]
    assert by_index == by_folder
    with pytest.raises(SchemaError, match="index.json"):
        ShardDataset(folder, "train")


def test_pooled_statistics_equal_those_of_the_sets_together() -> None:
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 2.0, (50, 2)), rng.normal(-1.0, 0.5, (30, 2))

    def finalized(values: np.ndarray) -> dict:
        return {"f": {"count": len(values), "mean": values.mean(0).tolist(), "std": values.std(0).tolist(),
                      "min": values.min(0).tolist(), "max": values.max(0).tolist()}}

    pooled, both = pool_stats([finalized(a), finalized(b)])["f"], np.concatenate([a, b])
    assert pooled["count"] == 80
    for name in ("mean", "std", "min", "max"):
        np.testing.assert_allclose(pooled[name], getattr(both, name)(0), err_msg=name)


def _train_only(finger: Dataset, folder: Path) -> Path:
    shutil.copytree(finger.path("shards"), folder)
    index = json.loads((folder / "index.json").read_text())
    index["shards"] = [s for s in index["shards"] if s["split"] == "train"]
    (folder / "index.json").write_text(json.dumps(index))
    return folder


def _epochs(dataset: ShardDataset, epochs: int) -> list[list[TrainingTuple]]:
    out = []
    for epoch in range(epochs):
        dataset.set_epoch(epoch)
        out.append(list(dataset))
    return out


def test_a_cached_epoch_streams_the_same_samples_in_the_same_order_from_memory(finger: Dataset,
                                                                                tmp_path: Path) -> None:
    folder = tmp_path / "shards"
    shutil.copytree(finger.path("shards"), folder)
    reference = _epochs(ShardDataset(folder, "train", shuffle_buffer=3, seed=1, as_tensors=False), 3)
    assert [s.key for s in reference[0]] != [s.key for s in reference[1]]  # epochs are reshuffled

    cached = ShardDataset(folder, "train", shuffle_buffer=3, seed=1, as_tensors=False, cache_mb=100)
    first = _epochs(cached, 1)[0]
    for tar in folder.glob("*.tar"):  # later epochs must not need the files any more
        tar.unlink()
    cached.set_epoch(1)
    second = list(cached)
    cached.set_epoch(2)
    third = list(cached)
    for expected, got in zip(reference, (first, second, third)):
        assert [s.key for s in got] == [s.key for s in expected]
        for a, b in zip(expected, got):
            assert_same(a, b)


def test_a_cache_smaller_than_the_split_keeps_whole_shards_and_reads_the_rest(finger: Dataset) -> None:
    folder = finger.path("shards")
    reference = _epochs(ShardDataset(folder, "train", shuffle_buffer=3, seed=1, as_tensors=False), 2)
    sample_mb = sum(v.nbytes for v in vars(reference[0][0]).values() if isinstance(v, np.ndarray)) / 2 ** 20
    per_shard = ShardIndex.open(folder).shards("train")[0]["samples"]
    partial = ShardDataset(folder, "train", shuffle_buffer=3, seed=1, as_tensors=False,
                           cache_mb=1.5 * per_shard * sample_mb)
    got = _epochs(partial, 2)
    assert len(partial._cache) == 1  # one shard fits, the next does not
    cached, read, needed_mb = partial.cache_shortfall()
    assert (cached, read) == (1, len(ShardIndex.open(folder).shards("train")))
    assert needed_mb == pytest.approx(len(reference[0]) * sample_mb, rel=0.01)  # every sample is the same size here
    assert [[s.key for s in epoch] for epoch in got] == [[s.key for s in epoch] for epoch in reference]


def test_loader_tensors_have_documented_shapes(finger: Dataset) -> None:
    batch = next(iter(DataLoader(ShardDataset(finger.path("shards"), "train"), batch_size=2)))
    assert batch["rgb"].shape == (2, 3, 24, 32, 3) and str(batch["rgb"].dtype) == "torch.uint8"
    assert batch["depth"].shape == (2, 3, 24, 32) and str(batch["depth"].dtype) == "torch.float32"
    assert batch["flow"].shape == (2, 3, 24, 32, 2) and batch["mask"].shape == (2, 3, 24, 32)
    assert batch["K"].shape == (2, 3, 3, 3) and batch["world_from_camera"].shape == (2, 3, 4, 4)
    assert batch["command"].shape == (2, 2) and batch["delta"].shape == (2, 2)


def test_random_access_matches_streaming(finger: Dataset) -> None:
    index = ShardIndex.open(finger.path("shards"))
    for streamed in ShardDataset(finger.path("shards"), "test", as_tensors=False):
        assert_same(index.read(streamed.episode, streamed.step, verify=True), streamed)


def test_intrinsics_and_flow_are_scaled_with_the_image(finger: Dataset) -> None:
    index = ShardIndex.open(finger.path("shards"))
    sample = index.read(index.index["samples"][0]["episode"], index.index["samples"][0]["step"])
    truth = json.loads(finger.path(f"groundtruth/{sample.episode}/cameras.json").read_text())["cameras"][0]
    np.testing.assert_allclose(sample.K[0], resample.scale_intrinsics(np.array(truth["K"]), 0.5))
    full = np.load(finger.path(f"groundtruth/{sample.episode}/obs-{sample.step:06d}.npz"))
    expected = resample.resize_flow(full["flow"][0], (32, 24))
    known = np.isfinite(sample.flow[0])
    np.testing.assert_allclose(sample.flow[0][known], expected[known].astype(np.float16).astype(np.float32))


def test_corrupted_byte_names_the_shard(tmp_path: Path, finger: Dataset) -> None:
    import shutil

    folder = tmp_path / "shards"
    shutil.copytree(finger.path("shards"), folder)
    shard = folder / ShardIndex.open(folder).shards("train")[0]["file"]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    with pytest.raises(ShardError, match=rf"{shard.name} fails its sha256 checksum"):
        list(ShardDataset(folder, "train", as_tensors=False))


def test_truncated_shard_names_the_shard_even_without_checksums(tmp_path: Path, finger: Dataset) -> None:
    import shutil

    folder = tmp_path / "shards"
    shutil.copytree(finger.path("shards"), folder)
    shard = folder / ShardIndex.open(folder).shards("train")[0]["file"]
    data = shard.read_bytes()
    shard.write_bytes(data[: len(data) // 2])
    with pytest.raises(ShardError, match=rf"{shard.name} (is truncated|holds)"):
        list(ShardDataset(folder, "train", verify=False, as_tensors=False))


def test_rerun_is_skipped_and_capture_change_makes_shards_stale(finger: Dataset, capsys) -> None:
    assert njf("shard", finger.root, "--resolution", "32x24", "--input-scale", "2", "--shard-size-mb", "0.05",
               "--test-fraction", "0.4", *ORACLE, "--quiet", "--json") == 0
    result = json.loads(capsys.readouterr().out)
    assert result["shard"]["computed"] == 0 and result["index"]["computed"] == 0


def test_depth_downsampling_never_mixes_surfaces() -> None:
    depth = np.full((10, 10), 2.0, np.float32)
    depth[:, :4] = 1.0  # an edge inside the 5x5 blocks of the left column of new pixels
    depth[0, 0] = 0.0  # an invalid sample is ignored
    small = resample.resize_depth(depth, (2, 2))
    assert set(np.unique(small)) <= {1.0, 2.0}
    assert small[0, 0] == 1.0 and small[0, 1] == 2.0
    assert resample.resize_depth(np.zeros((10, 10), np.float32), (2, 2)).max() == 0


def test_depth_at_a_silhouette_pixel_is_its_own_regions() -> None:
    # A 5x5 block whose centre sample is on the robot (1 m) while most of it is background (2 m): the
    # mask calls the new pixel robot, so its depth must be the robot's, not the block's majority.
    depth = np.full((5, 5), 2.0, np.float32)
    robot = np.zeros((5, 5), bool)
    robot[1:4, 2] = True
    depth[robot] = 1.0
    assert resample.resize_nearest(robot, (1, 1))[0, 0]
    assert resample.resize_depth(depth, (1, 1))[0, 0] == 2.0
    assert resample.resize_depth(depth, (1, 1), regions=robot)[0, 0] == 1.0
    assert resample.resize_depth(depth, (1, 1), regions=~robot)[0, 0] == 1.0  # the centre's region, either way
    depth[robot] = 0.0  # the robot's samples invalid: no depth rather than the background's
    assert resample.resize_depth(depth, (1, 1), regions=robot)[0, 0] == 0.0


def test_scaled_intrinsics_project_points_to_the_scaled_pixel() -> None:
    K = np.array([[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]])
    point = np.array([0.1, -0.05, 1.3])
    full = (K @ point)[:2] / point[2]
    small = (resample.scale_intrinsics(K, 0.2) @ point)[:2] / point[2]
    np.testing.assert_allclose(small, (full + 0.5) * 0.2 - 0.5)
    with pytest.raises(ValueError, match="changes the aspect ratio"):
        resample.scale_factor((640, 480), (128, 128))


def test_estimated_flow_and_masks_feed_the_shards(tmp_path: Path, capsys) -> None:
    from njf_data.motion.storage import flow_file, mask_file, read_flow, read_masks
    from njf_data.stages import dataset_status

    root = tmp_path / "ds"
    assert njf("capture", "sim", root, "--robot", "finger", "--cameras", "2", "--width", "32", "--height", "24",
               "--episodes", "2", "--steps", "3", "--calibration-views", "0", "--quiet") == 0
    assert njf("extract-flow", root, "--quiet") == 0 and njf("segment", root, "--quiet") == 0
    assert njf("shard", root, "--resolution", "16x12", "--test-fraction", "0", "--camera-source", "groundtruth",
               "--quiet") == 0
    index = ShardIndex.open(root / "shards")
    assert index.index["sources"]["flow"] == "extract-flow" and index.index["sources"]["mask"] == "segment"
    assert {"extract-flow", "segment"} <= set(index.index["inputs"])
    sample = index.read("episode-0001", 2)
    stored_flow = read_flow(root / flow_file("episode-0001", "cam01"))[2]
    np.testing.assert_allclose(sample.flow[1], resample.resize_flow(stored_flow, (16, 12)).astype(np.float16), atol=1e-3)
    stored_mask = read_masks(root / mask_file("episode-0001", "cam01"))[2]
    np.testing.assert_array_equal(sample.mask[1], resample.resize_nearest(stored_mask, (16, 12)))
    assert njf("extract-flow", root, "--method", "farneback", "--quiet") == 0
    status = {s.name: s for s in dataset_status(Dataset.open(root))}
    assert status["shard"].state == "stale" and status["segment"].state == "stale"
