"""torchvision's RAFT as a flow backend, with a weights file the user has on disk.

Nothing is downloaded: the user passes ``--raft-weights PATH`` (a state dict saved by
torchvision, e.g. ``raft_large_C_T_SKHT_V2-ff5fadd5.pth`` for ``raft_large`` or
``raft_small_C_T_V2-01064c6d.pth`` for ``raft_small``). The file's sha256 goes into the
stage parameters, so other weights make the stage stale.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from njf_data.errors import NjfError
from njf_data.jsonio import sha256_file

RAFT_MODELS = ("large", "small")
HOW_TO_ENABLE = ("install torchvision matching your torch (`pip install torchvision`) and pass a local "
                 "RAFT weights file with --raft-weights PATH (torchvision's raft_large_C_T_SKHT_V2 .pth)")


def raft_params(weights: str | None, model: str = "large") -> dict[str, Any]:
    if importlib.util.find_spec("torchvision") is None:
        raise NjfError(f"--method raft needs torchvision, which is not installed: {HOW_TO_ENABLE}")
    if weights is None:
        raise NjfError(f"--method raft needs a weights file: {HOW_TO_ENABLE}")
    path = Path(weights).expanduser().resolve()
    if not path.is_file():
        raise NjfError(f"RAFT weights file {path} does not exist: {HOW_TO_ENABLE}")
    if model not in RAFT_MODELS:
        raise NjfError(f"unknown RAFT model {model!r}; choose one of {', '.join(RAFT_MODELS)}")
    return {"raft_weights": str(path), "raft_weights_sha256": sha256_file(path), "raft_model": model}


def raft_estimator(params: Mapping[str, Any]):
    import torch
    import torch.nn.functional as F
    from torchvision.models.optical_flow import raft_large, raft_small

    network = (raft_large if params["raft_model"] == "large" else raft_small)(weights=None, progress=False)
    try:
        network.load_state_dict(torch.load(params["raft_weights"], map_location="cpu", weights_only=True))
    except (RuntimeError, KeyError, OSError) as e:
        raise NjfError(f"{params['raft_weights']} is not raft_{params['raft_model']} weights ({e}); "
                       "pass the matching --raft-model") from None
    network.eval()
    device = "cuda" if torch.cuda.is_available() else "cpu"
    network.to(device)

    def estimate(rgb_t: np.ndarray, rgb_t1: np.ndarray) -> np.ndarray:
        height, width = rgb_t.shape[:2]
        pad = (0, (-width) % 8, 0, (-height) % 8)  # RAFT needs sizes divisible by 8

        def prepare(rgb: np.ndarray) -> torch.Tensor:
            x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1)[None].float() / 127.5 - 1.0
            return F.pad(x, pad, mode="replicate").to(device)

        with torch.no_grad():
            flow = network(prepare(rgb_t), prepare(rgb_t1))[-1][0]
        return flow[:, :height, :width].permute(1, 2, 0).cpu().numpy().astype(np.float32)

    return estimate
