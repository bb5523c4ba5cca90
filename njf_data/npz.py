"""Deterministic compressed ``.npz`` files: the same arrays always give the same bytes.

numpy's own ``savez_compressed`` stamps each zip member with the current time, so a rerun
of a stage would write different bytes; resuming and byte-identical reruns rely on this.
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np


def save_npz(path: Path, *, level: int | None = None, **arrays: np.ndarray) -> None:
    """A compressed .npz (``np.load`` reads it) whose bytes depend only on the arrays.

    ``level``: the deflate level of every member (1 fastest .. 9 smallest); None keeps
    zlib's default (6), which is what members written this way got before the option.
    """
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1) as archive:
        for name, array in arrays.items():
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            if level is not None:  # a member's own level; the archive's compresslevel does not reach it
                setattr(info, "compress_level" if hasattr(info, "compress_level") else "_compresslevel", level)
            with archive.open(info, "w", force_zip64=True) as member:
                np.lib.format.write_array(member, np.asanyarray(array), allow_pickle=False)
    Path(path).write_bytes(buffer.getvalue())
