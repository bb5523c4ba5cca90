"""Loading a robot's MJCF and finding its command channels.

Any MJCF works without per-robot code: every actuator with a joint transmission on a hinge
or slide joint becomes one command channel. Position actuators are commanded directly; motor
(torque) actuators are driven by a software PD position loop (see `robot.py`). The channel's
safe range (raw units: radians for hinges, metres for slides) is the actuator's ctrlrange for
a limited position actuator (intersected with the joint range when that is limited too),
else the joint range, else a default with a warning.

Optional per-robot sim options live in the MJCF itself as custom numerics, so a user model
can turn them on without code:

    <custom>
      <numeric name="njf_backlash_deg" data="1.0"/>  <!-- dead band width, degrees -->
      <numeric name="njf_jerk_deg" data="1.5"/>      <!-- overshoot std while moving -->
    </custom>

Marker points for ground truth come from sites named ``njf_marker_<name>`` when the model has
them; otherwise they are chosen generically (see `groundtruth.py`).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np

from njf_data.errors import NjfError

ROBOTS_DIR = Path(__file__).resolve().parent / "robots"
MARKER_SITE_PREFIX = "njf_marker_"
# Everything the sim adds to a user's model is named with this prefix.
ADDED_PREFIX = "njf_"

DEFAULT_HINGE_RANGE = (-1.0, 1.0)  # radians, when neither ctrlrange nor joint range is limited
DEFAULT_SLIDE_RANGE = (-0.05, 0.05)  # metres


class SimModelError(NjfError, ValueError):
    """A robot model the sim cannot use; the message names the file, the problem and the fix."""


@dataclass(frozen=True)
class ActuatorChannel:
    """One command line of the robot: an actuator driving one hinge or slide joint.

    `low`/`high` are the safe range in raw joint units (radians or metres). `gear` maps the
    joint value to the actuator length (ctrl = gear * target for position actuators).
    """

    name: str
    actuator_id: int
    joint_id: int
    joint_type: str  # "hinge" | "slide"
    drive: str  # "position" | "motor"
    low: float
    high: float
    gear: float
    qpos_address: int
    dof_address: int


@dataclass(frozen=True)
class SimOptions:
    """Imperfections applied in the command path; read from the MJCF's custom numerics."""

    backlash_deg: float = 0.0  # full width of the dead band at each hinge joint, degrees
    backlash_m: float = 0.0  # full width of the dead band at each slide joint, metres
    jerk_deg: float = 0.0  # std of the random overshoot at the start of a move, degrees
    jerk_m: float = 0.0  # the same for slide joints, metres


def list_bundled_robots() -> list[str]:
    """Names of the robots shipped in njf_data/sim/robots (file stem of each MJCF). Files with a
    dot in the stem (`hsa-platform.payload.xml`) are option fragments or includes, not robots."""
    return sorted(p.stem for p in ROBOTS_DIR.glob("*.xml") if "." not in p.stem)


def robot_info(robot: str | os.PathLike) -> dict:
    """A robot's command channels without building a scene: {"name", "path",
    "command_names" (n,), "command_low"/"command_high" (n,) raw safe range, "joint_types" (n,)
    ("hinge" = radians, "slide" = metres), "drives" (n,) ("position" | "motor"), "options"
    (the robot options it declares, see options.py)}."""
    from .options import declared_options  # options.py needs nothing from here; keep it a leaf

    path = resolve_robot_path(robot)
    spec = load_robot_spec(path)
    channels = find_command_channels(spec.compile(), path)
    return {
        "name": path.stem if str(robot) != path.stem and spec.modelname in ("", "MuJoCo Model") else spec.modelname,
        "path": str(path),
        "command_names": [c.name for c in channels],
        "command_low": [c.low for c in channels],
        "command_high": [c.high for c in channels],
        "joint_types": [c.joint_type for c in channels],
        "drives": [c.drive for c in channels],
        "options": sorted(declared_options(spec, path)),
    }


def resolve_robot_path(robot: str | os.PathLike) -> Path:
    """A bundled robot's name or a path to an MJCF file -> the file's path."""
    if str(robot) in list_bundled_robots():
        return ROBOTS_DIR / f"{robot}.xml"
    path = Path(robot)
    if not path.is_file():
        raise SimModelError(
            f"{path}: no such MJCF file and no bundled robot of that name; "
            f"give a path to an MJCF file or one of {list_bundled_robots()}"
        )
    return path


def load_robot_spec(path: Path) -> mujoco.MjSpec:
    """Parse and compile-check the user's MJCF; MuJoCo's errors become SimModelError."""
    try:
        spec = mujoco.MjSpec.from_file(str(path))
        spec.compile()
    except Exception as error:  # MuJoCo raises ValueError with a multi-line message
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
        raise SimModelError(f"{path}: MuJoCo cannot load this MJCF: {first_line}; fix the file") from error
    return spec


def _is_position_actuator(model: mujoco.MjModel, actuator_id: int) -> bool:
    # MuJoCo's <position> shortcut: force = kp*ctrl - kp*length - kv*velocity.
    gain = model.actuator_gainprm[actuator_id]
    bias = model.actuator_biasprm[actuator_id]
    return (
        model.actuator_gaintype[actuator_id] == mujoco.mjtGain.mjGAIN_FIXED
        and model.actuator_biastype[actuator_id] == mujoco.mjtBias.mjBIAS_AFFINE
        and gain[0] > 0
        and abs(bias[0]) < 1e-12
        and abs(bias[1] + gain[0]) < 1e-9 * max(1.0, gain[0])
    )


def _is_motor_actuator(model: mujoco.MjModel, actuator_id: int) -> bool:
    return (
        model.actuator_dyntype[actuator_id] == mujoco.mjtDyn.mjDYN_NONE
        and model.actuator_gaintype[actuator_id] == mujoco.mjtGain.mjGAIN_FIXED
        and model.actuator_biastype[actuator_id] == mujoco.mjtBias.mjBIAS_NONE
    )


def find_command_channels(model: mujoco.MjModel, path: Path) -> list[ActuatorChannel]:
    """The command channels of a compiled robot model, in actuator order.

    Raises SimModelError if the model has no actuators, or an actuator does not drive a
    hinge/slide joint directly, or is neither a position nor a motor actuator.
    """
    if model.nu == 0:
        raise SimModelError(
            f"{path}: the model has no actuators; add one <position> (or <motor>) actuator "
            "per joint to command, e.g. <actuator><position joint=\"j1\" kp=\"10\"/></actuator>"
        )
    channels = []
    for actuator_id in range(model.nu):
        label = model.actuator(actuator_id).name or f"actuator #{actuator_id}"
        if int(model.actuator_trntype[actuator_id]) != mujoco.mjtTrn.mjTRN_JOINT:
            raise SimModelError(
                f"{path}: {label} has no joint transmission (tendon/site/body actuators are "
                "not supported); drive each commanded joint with an actuator joint=\"...\""
            )
        joint_id = int(model.actuator_trnid[actuator_id, 0])
        joint_type = int(model.jnt_type[joint_id])
        if joint_type not in (mujoco.mjtJoint.mjJNT_HINGE, mujoco.mjtJoint.mjJNT_SLIDE):
            raise SimModelError(
                f"{path}: {label} drives a ball or free joint; only hinge and slide joints "
                "can be command channels"
            )
        if _is_position_actuator(model, actuator_id):
            drive = "position"
        elif _is_motor_actuator(model, actuator_id):
            drive = "motor"
        else:
            raise SimModelError(
                f"{path}: {label} is neither a <position> nor a <motor> actuator; "
                "use one of those two kinds for command channels"
            )
        is_hinge = joint_type == mujoco.mjtJoint.mjJNT_HINGE
        gear = float(model.actuator_gear[actuator_id, 0])
        if gear == 0:
            raise SimModelError(f"{path}: {label} has gear 0; give it a non-zero gear")
        low, high = _safe_range(model, actuator_id, joint_id, drive, gear, is_hinge, label, path)
        joint_name = model.joint(joint_id).name
        channels.append(
            ActuatorChannel(
                name=model.actuator(actuator_id).name or joint_name or f"actuator{actuator_id}",
                actuator_id=actuator_id,
                joint_id=joint_id,
                joint_type="hinge" if is_hinge else "slide",
                drive=drive,
                low=low,
                high=high,
                gear=gear,
                qpos_address=int(model.jnt_qposadr[joint_id]),
                dof_address=int(model.jnt_dofadr[joint_id]),
            )
        )
    return channels


def _safe_range(model, actuator_id, joint_id, drive, gear, is_hinge, label, path):
    joint_limited = bool(model.jnt_limited[joint_id])
    joint_range = tuple(float(v) for v in model.jnt_range[joint_id])
    if drive == "position" and model.actuator_ctrllimited[actuator_id]:
        low, high = sorted(float(v) / gear for v in model.actuator_ctrlrange[actuator_id])
        if joint_limited:  # never command past the joint's own stops
            low, high = max(low, joint_range[0]), min(high, joint_range[1])
    elif joint_limited:
        low, high = joint_range
    else:
        low, high = DEFAULT_HINGE_RANGE if is_hinge else DEFAULT_SLIDE_RANGE
        unit = "rad" if is_hinge else "m"
        warnings.warn(
            f"{path}: {label} has neither a limited ctrlrange nor a joint range; "
            f"using a safe range of [{low}, {high}] {unit}; set ctrlrange to choose one",
            stacklevel=3,
        )
    if not high > low:
        raise SimModelError(f"{path}: {label} has an empty safe range [{low}, {high}]; widen its ctrlrange/range")
    return low, high


def read_sim_options(model: mujoco.MjModel) -> SimOptions:
    """The njf_* custom numerics of the model; missing ones are 0 (off)."""
    values = {}
    for field in SimOptions.__dataclass_fields__:
        numeric_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, f"njf_{field}")
        if numeric_id >= 0:
            address = model.numeric_adr[numeric_id]
            values[field] = float(model.numeric_data[address])
    return SimOptions(**values)


def robot_body_ids(model: mujoco.MjModel) -> list[int]:
    """Ids of the robot's bodies: every body but the world and those the sim added."""
    return [b for b in range(1, model.nbody) if not model.body(b).name.startswith(ADDED_PREFIX)]


def body_label(model: mujoco.MjModel, body_id: int) -> str:
    return model.body(body_id).name or f"body{body_id}"


def marker_sites(model: mujoco.MjModel) -> list[tuple[str, int]]:
    """(marker name, site id) for every site named njf_marker_<name>, in site order."""
    return [
        (model.site(s).name[len(MARKER_SITE_PREFIX):], s)
        for s in range(model.nsite)
        if model.site(s).name.startswith(MARKER_SITE_PREFIX)
    ]


def geom_local_aabb_points(model: mujoco.MjModel, geom_id: int) -> np.ndarray:
    """The two surface points at the ends of a geom's longest local axis, in its body's frame.

    (2, 3) metres. Uses MuJoCo's per-geom bounding box, so it works for every geom type.
    """
    center, half = model.geom_aabb[geom_id, :3], model.geom_aabb[geom_id, 3:]
    axis = int(np.argmax(half))
    offsets = np.zeros((2, 3))
    offsets[0, axis], offsets[1, axis] = half[axis], -half[axis]
    rotation = np.empty(9)
    mujoco.mju_quat2Mat(rotation, model.geom_quat[geom_id])
    local = center + offsets  # in the geom's frame
    return model.geom_pos[geom_id] + local @ rotation.reshape(3, 3).T
