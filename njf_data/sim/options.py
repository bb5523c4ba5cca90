"""What a robot model may add to its scene as data: options, joint couplings, scene objects.

Robot options. A robot declares each option in its MJCF as a custom text naming an MJCF
fragment file (relative to the robot's file):

    <custom>
      <text name="njf_option_payload" data="hsa-platform.payload.xml"/>
    </custom>

The fragment is a complete MJCF (`<mujoco>` with its own worldbody, actuators, ...). Its
worldbody is attached through `MjSpec.attach` at the robot's site named by the fragment's
custom text `njf_attach_site` (at the world origin when it has none), and every name in it is
prefixed with `<option>_`. So `--robot-option payload` works for any robot that declares a
`payload`, and nothing in the sim knows which robot it is.

Joint couplings. `<equality><joint joint1=.. joint2=.. polycoef=../>` constraints (a servo that
also drives other joints, a soft finger whose segments bend together) are solved by the physics;
`apply_joint_couplings` applies them in pure kinematics too, so poses set directly (the rig's
range of motion, the robot's first pose) already agree with them.

Scene objects. Static shapes in the world frame (the calibration board's), from task data: a
thing to grasp, occluders. They are not robot bodies (named `njf_object_*`).
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from njf_data.errors import NjfError

OPTION_PREFIX = "njf_option_"
ATTACH_SITE_TEXT = "njf_attach_site"
OBJECT_PREFIX = "njf_object_"
GEOM_TYPES = {"box": mujoco.mjtGeom.mjGEOM_BOX, "sphere": mujoco.mjtGeom.mjGEOM_SPHERE,
              "cylinder": mujoco.mjtGeom.mjGEOM_CYLINDER, "capsule": mujoco.mjtGeom.mjGEOM_CAPSULE,
              "ellipsoid": mujoco.mjtGeom.mjGEOM_ELLIPSOID}
# Scene objects that collide touch every contact group a robot may use.
ALL_CONTACT_GROUPS = 0xFF


class RobotOptionError(NjfError, ValueError):
    """An option the robot does not declare, or a fragment the sim cannot attach."""


def declared_options(spec: mujoco.MjSpec, path: Path) -> dict[str, Path]:
    """{option name: fragment file} from the model's njf_option_* custom texts."""
    return {text.name[len(OPTION_PREFIX):]: (Path(path).parent / text.data).resolve()
            for text in spec.texts if text.name.startswith(OPTION_PREFIX)}


def apply_robot_options(spec: mujoco.MjSpec, path: Path, options) -> None:
    """Attach the fragment of every option in `options` to the robot's spec, in the given order."""
    known = declared_options(spec, path)
    for option in options:
        if option not in known:
            listed = ", ".join(sorted(known)) or "none"
            raise RobotOptionError(f"{Path(path).stem} has no option {option!r}; its options: {listed}")
        fragment_path = known[option]
        try:
            fragment = mujoco.MjSpec.from_file(str(fragment_path))
        except Exception as error:
            first = str(error).strip().splitlines()[0] if str(error).strip() else repr(error)
            raise RobotOptionError(f"{fragment_path}: MuJoCo cannot load option {option!r}: {first}") from error
        site_name = next((t.data for t in fragment.texts if t.name == ATTACH_SITE_TEXT), None)
        prefix = f"{option}_"
        if site_name is None:
            spec.attach(fragment, prefix=prefix, frame=spec.worldbody.add_frame())
            continue
        site = spec.site(site_name)
        if site is None:
            raise RobotOptionError(f"{fragment_path}: option {option!r} attaches at site {site_name!r}, "
                                   f"which {Path(path).name} does not have; add the site or fix {ATTACH_SITE_TEXT}")
        spec.attach(fragment, prefix=prefix, site=site)


def joint_couplings(model: mujoco.MjModel) -> list[tuple[int, int, np.ndarray]]:
    """(qpos address of joint1, of joint2, polycoef (5,)) of every active joint equality, in order.
    joint2 = -1 pins joint1 to polycoef[0]."""
    couplings = []
    for e in range(model.neq):
        if model.eq_type[e] != mujoco.mjtEq.mjEQ_JOINT or not model.eq_active0[e]:
            continue
        joint1, joint2 = model.eq_obj1id[e], model.eq_obj2id[e]
        second = int(model.jnt_qposadr[joint2]) if joint2 >= 0 else -1
        couplings.append((int(model.jnt_qposadr[joint1]), second, model.eq_data[e, :5].copy()))
    return couplings


def apply_joint_couplings(model: mujoco.MjModel, qpos: np.ndarray, passes: int = 3) -> None:
    """Set every coupled joint1 from its joint2 through the polynomial, in place. A few passes, so
    chains of couplings (a joint coupled to a coupled joint) settle too. No-op without couplings."""
    couplings = joint_couplings(model)
    for _ in range(passes if couplings else 0):
        for first, second, coef in couplings:
            reference = qpos[second] - model.qpos0[second] if second >= 0 else 0.0
            # MuJoCo's joint equality: y - y0 = a0 + a1 (x - x0) + a2 (x - x0)^2 + ...
            qpos[first] = model.qpos0[first] + sum(c * reference ** p for p, c in enumerate(coef))


def add_scene_objects(spec: mujoco.MjSpec, objects, mujoco_from_world: np.ndarray) -> None:
    """Add static objects, given in the world frame, to the world body.

    Each object: {"name", "shape" (box|sphere|cylinder|capsule|ellipsoid), "size" (MuJoCo's
    half sizes, metres), "pos" (metres) or "fromto" (capsule/cylinder ends), "frame" ("world",
    the default: the board's frame; "robot": the robot MJCF's own coordinates, which do not
    depend on the board's size),
    "rgba" (default grey), "collide" (default false: the robot passes through it),
    "textured" (default true: a noise texture like the robot's, else a flat colour)}.
    """
    for index, item in enumerate(objects):
        name = str(item.get("name", f"object{index}"))
        frame = item.get("frame", "world")
        if frame not in ("world", "robot"):
            raise NjfError(f"scene object {name!r}: unknown frame {frame!r}; choose world or robot")
        transform = mujoco_from_world if frame == "world" else np.eye(4)
        to_mujoco = lambda p, t=transform: (t @ np.append(np.asarray(p, float), 1.0))[:3]  # noqa: E731
        shape = item.get("shape", "box")
        if shape not in GEOM_TYPES:
            raise NjfError(f"scene object {name!r}: unknown shape {shape!r}; choose from {', '.join(GEOM_TYPES)}")
        size = list(item.get("size", [0.01])) + [0.0] * 3
        collide = bool(item.get("collide", False))
        geom = spec.worldbody.add_geom(name=f"{OBJECT_PREFIX}{name}", type=GEOM_TYPES[shape], size=size[:3],
                                       rgba=list(item.get("rgba", [0.6, 0.6, 0.6, 1.0])),
                                       contype=ALL_CONTACT_GROUPS if collide else 0,
                                       conaffinity=ALL_CONTACT_GROUPS if collide else 0)
        if "fromto" in item:
            ends = np.asarray(item["fromto"], float).reshape(2, 3)
            geom.fromto = [*to_mujoco(ends[0]), *to_mujoco(ends[1])]
        else:
            geom.pos = to_mujoco(item.get("pos", [0, 0, 0])).tolist()
        if not item.get("textured", True):
            material = spec.add_material(name=f"{OBJECT_PREFIX}{name}", rgba=geom.rgba.tolist())
            geom.material = material.name
