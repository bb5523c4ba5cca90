"""The pipeline's stages, registered in pipeline order.

Importing this module makes every njf_data stage known to the runner, so `njf status`
lists them all, run or not. Each stage module registers itself; add new ones here.
"""

from njf_data.capture.stage import CAPTURE  # noqa: I001 - import order is registration order
from njf_data.calibration.stage import STAGES as CALIBRATION_STAGES
from njf_data.shards.stage import SHARD, SHARD_INDEX

STAGES = (CAPTURE, *CALIBRATION_STAGES, SHARD, SHARD_INDEX)
