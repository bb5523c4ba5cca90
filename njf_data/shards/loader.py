"""Reading a shard set: a streaming torch IterableDataset, and random access by (episode, step).

Use it without the rest of njf::

    from torch.utils.data import DataLoader
    from njf_data.shards import ShardDataset

    train = ShardDataset("DATASET/shards", split="train", shuffle_buffer=64, seed=0)
    for batch in DataLoader(train, batch_size=4, num_workers=2):
        print(batch["rgb"].shape)            # (4, C, H, W, 3) uint8

``ShardDataset([folder_a, folder_b], ...)`` streams several shard sets of one robot and rig
as one, their shards pooled and shuffled together.

Tensors per sample (C cameras, H x W, n commands): ``rgb`` uint8 (C, H, W, 3); ``depth``
float32 (C, H, W) metres, 0 = invalid; ``flow`` float32 (C, H, W, 2) pixels t -> t+1, NaN =
unknown; ``mask`` bool (C, H, W); ``K`` float32 (C, 3, 3); ``world_from_camera`` float32
(C, 4, 4); ``command``, ``delta`` float32 (n,) normalised; ``episode`` str; ``step`` int.

Shards are split across DDP ranks and DataLoader workers so that every sample is seen
exactly once per epoch: whole shards round-robin when there are at least as many shards as
readers, otherwise every reader scans every shard and keeps every k-th sample. Memory is
bounded by the shuffle buffer, whatever the dataset's size, plus ``cache_mb``: with it, a
reader keeps the decoded samples of whole shards, as many as fit, and later epochs take those
from memory in the same order (decoding the PNGs is most of a sample's reading time).
"""

from __future__ import annotations

import random
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from njf_data.jsonio import read_json
from njf_data.shards.sample import TrainingTuple
from njf_data.shards.tar import ShardError, read_sample_at, read_shard, verify_shard

INDEX_NAME = "index.json"
INDEX_SCHEMA = "shard-index.schema.json"


def to_tensors(sample: TrainingTuple) -> dict:
    """A decoded sample as the documented tensors."""
    return {"rgb": torch.from_numpy(sample.rgb), "depth": torch.from_numpy(sample.depth),
            "flow": torch.from_numpy(sample.flow), "mask": torch.from_numpy(sample.mask),
            "K": torch.from_numpy(sample.K.astype(np.float32)),
            "world_from_camera": torch.from_numpy(sample.world_from_camera.astype(np.float32)),
            "command": torch.from_numpy(sample.command.astype(np.float32)),
            "delta": torch.from_numpy(sample.delta.astype(np.float32)),
            "episode": sample.episode, "step": sample.step,
            **({} if sample.input_rgb is None else {"input_rgb": torch.from_numpy(sample.input_rgb),
                                                    "input_mask": torch.from_numpy(sample.input_mask)})}


@dataclass(frozen=True)
class ShardIndex:
    """``shards/index.json``, validated, with the folder it lives in."""

    folder: Path
    index: dict

    @classmethod
    def open(cls, folder: Path | str) -> ShardIndex:
        folder = Path(folder)
        return cls(folder, read_json(folder / INDEX_NAME, INDEX_SCHEMA))

    def shards(self, split: str) -> list[dict]:
        if split not in ("train", "test"):
            raise ShardError(f"split must be 'train' or 'test', not {split!r}")
        return [s for s in self.index["shards"] if s["split"] == split]

    def read(self, episode: str, step: int, verify: bool = False) -> TrainingTuple:
        """Random access to one sample (for evaluation)."""
        for entry in self.index["samples"]:
            if entry["episode"] == episode and entry["step"] == step:
                shard = self.index["shards"][entry["shard"]]
                path = self.folder / shard["file"]
                if verify:
                    verify_shard(path, shard["sha256"], shard["bytes"])
                return read_sample_at(path, entry["offset"])
        raise ShardError(f"{self.folder / INDEX_NAME} has no sample for episode {episode!r} step {step}")


def _reader_slot(rank: int | None, world_size: int | None) -> tuple[int, int]:
    """(this reader's slot, number of readers) over DDP ranks x DataLoader workers."""
    if rank is None or world_size is None:
        if torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world_size = torch.distributed.get_rank(), torch.distributed.get_world_size()
        else:
            rank, world_size = 0, 1
    worker = get_worker_info()
    worker_id, workers = (worker.id, worker.num_workers) if worker is not None else (0, 1)
    return rank * workers + worker_id, world_size * workers


class ShardDataset(IterableDataset):
    """Streams one split of a shard set; call :meth:`set_epoch` between epochs to reshuffle."""

    def __init__(self, folder: Path | str | ShardIndex | Sequence[Path | str | ShardIndex], split: str = "train", *,
                 shuffle_buffer: int = 0, seed: int = 0, verify: bool = True, rank: int | None = None,
                 world_size: int | None = None, as_tensors: bool = True, cache_mb: float = 0):
        sets = [folder] if isinstance(folder, (str, Path, ShardIndex)) else list(folder)
        # Several shard sets (captures of one robot and rig) stream as one: their shards are pooled,
        # so an epoch shuffles across them. ``index`` is the first set's. An index already opened
        # (and checked) by the caller is streamed as it is, not read again.
        self.indexes = [s if isinstance(s, ShardIndex) else ShardIndex.open(s) for s in sets]
        self.index = self.indexes[0]
        self.cache_bytes = int(cache_mb * 2 ** 20)
        self._cache: dict[int, list[TrainingTuple]] = {}  # shard number -> this reader's samples of it
        self._cached_bytes = 0
        self._uncached: dict[int, int] = {}  # shard number -> decoded bytes of its samples that did not fit
        self.split, self.shuffle_buffer, self.seed, self.verify = split, shuffle_buffer, seed, verify
        self.rank, self.world_size, self.as_tensors = rank, world_size, as_tensors
        self.epoch = 0
        self._shards = [(index.folder, shard) for index in self.indexes for shard in index.shards(split)]
        if not self._shards:
            raise ShardError(f"{' and '.join(str(i.folder / INDEX_NAME) for i in self.indexes)} "
                             f"{'have' if len(self.indexes) > 1 else 'has'} no {split} shards")

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return sum(shard["samples"] for _, shard in self._shards)

    def _my_samples(self) -> Iterator[TrainingTuple]:
        slot, readers = _reader_slot(self.rank, self.world_size)
        order = list(range(len(self._shards)))
        if self.shuffle_buffer:
            random.Random(f"{self.seed}/{self.epoch}").shuffle(order)  # same order in every reader
        whole_shards = len(order) >= readers
        position = 0
        for n, shard_number in enumerate(order):
            shard_folder, shard = self._shards[shard_number]
            if whole_shards and n % readers != slot:
                continue
            if shard_number in self._cache:
                yield from self._cache[shard_number]
                position += shard["samples"]
                continue
            path = shard_folder / shard["file"]
            if self.verify:
                verify_shard(path, shard["sha256"], shard["bytes"])
            kept, kept_bytes = [], 0
            for sample in read_shard(path, shard["samples"]):
                if whole_shards or position % readers == slot:
                    kept_bytes += _nbytes(sample)
                    if kept is not None:
                        kept.append(sample)
                        if self._cached_bytes + kept_bytes > self.cache_bytes:
                            kept = None  # this shard does not fit: read it from disk every epoch
                    yield sample
                position += 1
            if kept is not None:
                self._cache[shard_number] = kept
                self._cached_bytes += kept_bytes
            elif self.cache_bytes:
                self._uncached[shard_number] = kept_bytes

    def cache_shortfall(self) -> tuple[int, int, float] | None:
        """After an epoch with a cache too small for this reader's samples: (shards cached, shards read,
        MB the cache would need to hold them all); None when everything read so far fits (or no cache)."""
        if not self._uncached:
            return None
        needed = (self._cached_bytes + sum(self._uncached.values())) / 2 ** 20
        return len(self._cache), len(self._cache) + len(self._uncached), needed

    def __iter__(self) -> Iterator:
        slot, _ = _reader_slot(self.rank, self.world_size)
        samples = self._my_samples()
        if self.shuffle_buffer:
            samples = _shuffled(samples, self.shuffle_buffer, random.Random(f"{self.seed}/{self.epoch}/{slot}"))
        for sample in samples:
            yield to_tensors(sample) if self.as_tensors else sample


def _nbytes(sample: TrainingTuple) -> int:
    return sum(value.nbytes for value in vars(sample).values() if isinstance(value, np.ndarray))


def _shuffled(samples: Iterator, size: int, rng: random.Random) -> Iterator:
    """A shuffle buffer of ``size`` samples: memory is bounded by it."""
    buffer = []
    for sample in samples:
        if len(buffer) < size:
            buffer.append(sample)
            continue
        i = rng.randrange(size)
        yield buffer[i]
        buffer[i] = sample
    rng.shuffle(buffer)
    yield from buffer
