"""Writing and reading WebDataset tar shards of training tuples.

Shards are plain tar files, one sample's members next to each other, readable by any
WebDataset-style reader. Members carry fixed metadata (mtime 0, root, mode 644) so the
same samples give the same bytes.
"""

from __future__ import annotations

import io
import tarfile
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import BinaryIO

from njf_data.errors import NjfError
from njf_data.jsonio import sha256_file
from njf_data.shards import sample as sample_io
from njf_data.shards.sample import TrainingTuple

_RECREATE = "recreate the shards with `njf shard DATASET --force`"


class ShardError(NjfError):
    """A shard is truncated, corrupt or does not match its index."""


def write_shard(path: Path, samples: Iterable[TrainingTuple]) -> list[dict]:
    """Stream ``samples`` into the tar at ``path``; return per sample its key, episode, step, byte offset."""
    entries = []
    with open(path, "wb") as f, tarfile.open(fileobj=f, mode="w", format=tarfile.USTAR_FORMAT) as tar:
        for sample in samples:
            entries.append({"key": sample.key, "episode": sample.episode, "step": sample.step, "offset": tar.offset})
            for name, data in sample_io.encode(sample):
                info = tarfile.TarInfo(name)
                info.size, info.mtime, info.mode = len(data), 0, 0o644
                tar.addfile(info, io.BytesIO(data))
            tar.members.clear()  # tarfile keeps every member's header otherwise: memory would grow
    return entries


def _split_name(name: str) -> tuple[str, str]:
    key, _, suffix = name.partition(".")
    return key, suffix


def _samples_from_stream(stream: BinaryIO, source: Path, stop_after_first: bool = False) -> Iterator[TrainingTuple]:
    key, members = None, {}
    try:
        with tarfile.open(fileobj=stream, mode="r|") as tar:
            for info in tar:
                member_key, suffix = _split_name(info.name)
                if key is not None and member_key != key:
                    yield sample_io.decode(members)
                    if stop_after_first:
                        return
                    members = {}
                key = member_key
                data = tar.extractfile(info)
                members[suffix] = data.read() if data is not None else b""
        if members:
            yield sample_io.decode(members)
    except (tarfile.TarError, EOFError, KeyError, ValueError, OSError) as e:
        raise ShardError(f"{source} is truncated or corrupt near sample {key!r} ({type(e).__name__}: {e}); "
                         f"{_RECREATE}") from None


def verify_shard(path: Path, sha256: str, size: int) -> None:
    """Raise ShardError naming the shard if it is missing or its bytes differ from the index."""
    if not path.is_file():
        raise ShardError(f"{path} is missing; {_RECREATE}")
    if path.stat().st_size != size:
        raise ShardError(f"{path} is {path.stat().st_size} bytes, its index says {size} (truncated?); {_RECREATE}")
    if sha256_file(path) != sha256:
        raise ShardError(f"{path} fails its sha256 checksum (corrupt); {_RECREATE}")


def read_shard(path: Path, expected_samples: int | None = None) -> Iterator[TrainingTuple]:
    """Every sample of a shard, in order; raises ShardError if it holds fewer or more than expected."""
    count = 0
    with open(path, "rb") as f:
        for sample in _samples_from_stream(f, path):
            count += 1
            yield sample
    if expected_samples is not None and count != expected_samples:
        raise ShardError(f"{path} holds {count} samples, its index says {expected_samples}; {_RECREATE}")


def read_sample_at(path: Path, offset: int) -> TrainingTuple:
    """The sample whose first member starts at byte ``offset`` (random access)."""
    with open(path, "rb") as f:
        f.seek(offset)
        for sample in _samples_from_stream(f, path, stop_after_first=True):
            return sample
    raise ShardError(f"{path} has no sample at byte {offset}; {_RECREATE}")
