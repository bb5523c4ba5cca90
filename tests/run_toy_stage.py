"""Run the toy 'square' stage in its own process (so a test can SIGKILL it)."""

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from toy_stages import SQUARE  # noqa: E402

from njf_data.dataset import Dataset  # noqa: E402
from njf_data.stages import run_stage  # noqa: E402

if __name__ == "__main__":
    root, scale, workers = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    run_stage(Dataset.open(root), SQUARE, {"units": 10, "scale": scale}, workers=workers)
