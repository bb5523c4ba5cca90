"""The pipeline's stages, registered in pipeline order.

Importing this module makes every njf_data stage known to the runner, so `njf status`
lists them all, run or not. Each stage module registers itself; add new ones here.
"""

from njf_data.capture.stage import CAPTURE  # noqa: I001 - import order is registration order
from njf_data.calibration.stage import STAGES as CALIBRATION_STAGES
from njf_data.motion.stages import FLOW
from njf_data.masks.stage import SEGMENT
from njf_data.motion.track_stage import TRACK
from njf_data.shards.stage import SHARD, SHARD_INDEX

STAGES = (CAPTURE, *CALIBRATION_STAGES, FLOW, SEGMENT, TRACK, SHARD, SHARD_INDEX)
