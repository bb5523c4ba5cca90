"""`njf capture import`: ROS 2 bags and Foxglove MCAPs become captures equal to direct ones."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from mcap_ros2.writer import Writer as Ros2Writer

from conftest import njf, njf_output
from njf_data.capture import read_episode
from njf_data.dataset import Dataset
from njf_data.capture.mapping import read_mapping_document
from njf_data.errors import NjfError, SchemaError

TIME = "builtin_interfaces/Time"
HEADER = "std_msgs/Header"
MSGDEFS = {
    TIME: "int32 sec\nuint32 nanosec",
    HEADER: "builtin_interfaces/Time stamp\nstring frame_id",
    "sensor_msgs/RegionOfInterest": "uint32 x_offset\nuint32 y_offset\nuint32 height\nuint32 width\nbool do_rectify",
}


def msgdef(body: str, *dependencies: str) -> str:
    """A ROS 2 message definition with its dependencies appended, as rosbag2 stores it."""
    parts = [body]
    for name in dependencies:
        parts.append("=" * 80 + f"\nMSG: {name}\n{MSGDEFS[name]}")
    return "\n".join(parts)


IMAGE = msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
               "uint32 step\nuint8[] data", HEADER, TIME)
CAMERA_INFO = msgdef("std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
                     "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
                     "sensor_msgs/RegionOfInterest roi", HEADER, TIME, "sensor_msgs/RegionOfInterest")
JOINT_STATE = msgdef("std_msgs/Header header\nstring[] name\nfloat64[] position\nfloat64[] velocity\n"
                     "float64[] effort", HEADER, TIME)

TINY = ["--robot", "finger", "--cameras", "2", "--episodes", "1", "--steps", "2", "--width", "64", "--height", "48",
        "--calibration-views", "0", "--quiet"]
COMMAND_LEAD_NS = 150_000_000  # the command is sent this long before the frames of its settled state


def header(ns: int, frame_id: str) -> dict:
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": frame_id}


def write_ros2_bag(path: Path, episode: Path, extra_frames: bool = True, skip: tuple | None = None) -> None:
    """The direct capture's episode as a ROS 2 bag, as a RealSense + ros2_control rig records it.

    ``skip`` = (camera, "depth", observation) leaves out that one depth frame.
    """
    info, observations = read_episode(episode)
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        image = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        camera_info = writer.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        joints = writer.register_msgdef("sensor_msgs/msg/JointState", JOINT_STATE)
        for t, obs in enumerate(observations):
            sent = obs.timestamp_ns - COMMAND_LEAD_NS
            writer.write_message("/arm/joint_commands", joints, {
                "header": header(sent, ""), "name": info.command_names, "position": obs.command.tolist(),
                "velocity": [], "effort": []}, log_time=sent)
            stamps = [obs.timestamp_ns] + ([obs.timestamp_ns - 100_000_000] if extra_frames else [])
            for camera_id, frame in obs.frames.items():
                for stamp in stamps:  # a frame while moving, which no settled state may use
                    h, w = frame.depth_mm.shape
                    K = frame.calibration.K
                    writer.write_message(f"/{camera_id}/color/image_raw", image, {
                        "header": header(stamp, camera_id), "height": h, "width": w, "encoding": "rgb8",
                        "is_bigendian": 0, "step": 3 * w, "data": frame.rgb.tobytes()}, log_time=stamp)
                    if skip != (camera_id, "depth", t):
                        writer.write_message(f"/{camera_id}/aligned_depth_to_color/image_raw", image, {
                            "header": header(stamp, camera_id), "height": h, "width": w, "encoding": "16UC1",
                            "is_bigendian": 0, "step": 2 * w, "data": frame.depth_mm.astype("<u2").tobytes()},
                            log_time=stamp)
                    writer.write_message(f"/{camera_id}/color/camera_info", camera_info, {
                        "header": header(stamp, camera_id), "height": h, "width": w, "distortion_model": "plumb_bob",
                        "d": [0.0] * 5, "k": K.ravel().tolist(), "r": np.eye(3).ravel().tolist(),
                        "p": np.hstack([K, np.zeros((3, 1))]).ravel().tolist(), "binning_x": 0, "binning_y": 0,
                        "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False}},
                        log_time=stamp)
        writer.finish()


def ros2_mapping(direct: Dataset, settle_time_s: float = 0.1) -> dict:
    return {
        "robot": {"name": "finger", "source": "sim"},
        "cameras": [{"id": c, "color": f"/{c}/color/image_raw", "depth": f"/{c}/aligned_depth_to_color/image_raw",
                     "camera_info": f"/{c}/color/camera_info"} for c in direct.manifest.camera_ids],
        "commands": {"topic": "/arm/joint_commands", "channels": [c.to_json() for c in direct.manifest.robot.commands]},
        "steps": {"settle_time_s": settle_time_s},
        "tolerance_s": 0.08,
    }


@pytest.fixture(scope="module")
def direct(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("direct") / "ds"
    assert njf("capture", "sim", root, *TINY) == 0
    return Dataset.open(root)


def assert_same_capture(imported: Dataset, direct: Dataset) -> None:
    assert imported.manifest.robot == direct.manifest.robot
    assert imported.manifest.cameras == direct.manifest.cameras
    assert [e.observations for e in imported.manifest.episodes] == [e.observations for e in direct.manifest.episodes]
    info_a, obs_a = read_episode(imported.path(imported.manifest.episodes[0].file))
    info_b, obs_b = read_episode(direct.path(direct.manifest.episodes[0].file))
    assert info_a.command_names == info_b.command_names
    for camera_id in info_b.cameras:
        assert info_a.cameras[camera_id].same_as(info_b.cameras[camera_id])
    assert len(obs_a) == len(obs_b)
    for a, b in zip(obs_a, obs_b):
        assert a.timestamp_ns == b.timestamp_ns
        np.testing.assert_array_equal(a.command, b.command)
        for camera_id, frame in b.frames.items():
            np.testing.assert_array_equal(a.frames[camera_id].rgb, frame.rgb)
            np.testing.assert_array_equal(a.frames[camera_id].depth_mm, frame.depth_mm)


def test_ros2_bag_imports_into_the_dataset_captured_directly(direct: Dataset, tmp_path: Path, capsys) -> None:
    bag = tmp_path / "rig.mcap"
    write_ros2_bag(bag, direct.path(direct.manifest.episodes[0].file))
    mapping = tmp_path / "mapping.json"
    mapping.write_text(json.dumps(ros2_mapping(direct)))
    code, out, err = njf_output(capsys, "capture", "import", bag, tmp_path / "imported", "--mapping", mapping,
                                "--quiet", "--json")
    assert code == 0, err
    report = json.loads(out)["recordings"][0]
    assert report["observations"] == 3 and report["dropped_states"] == 0
    # Each camera stream had one frame per settled state plus one while moving: reported, not used.
    assert report["frames"]["cam00"]["color"] == {"total": 6, "matched": 3, "unmatched": 3}
    imported = Dataset.open(tmp_path / "imported")
    assert_same_capture(imported, direct)
    record = json.loads((tmp_path / "imported/.njf/stages/capture.json").read_text())
    assert record["complete"] and record["units"]["episode-0000"]["info"]["frames"]["cam01"]["depth"]["unmatched"] == 3
    assert njf("validate", tmp_path / "imported") == 0
    # The plain report names the unmatched frames per camera too.
    code, out, _ = njf_output(capsys, "capture", "import", bag, tmp_path / "again", "--mapping", mapping, "--quiet")
    assert code == 0 and "cam01: color 3/6 matched, 3 unmatched" in out


def test_foxglove_mcap_imports_with_settled_events(direct: Dataset, tmp_path: Path) -> None:
    """An njf capture file is a Foxglove MCAP: importing it by its events gives it back."""
    ids = direct.manifest.camera_ids
    mapping = {
        "robot": {"name": "finger", "source": "sim"},
        "cameras": [{"id": c, "color": f"/camera/{c}/color", "depth": f"/camera/{c}/depth",
                     "camera_info": f"/camera/{c}/calibration"} for c in ids],
        "commands": {"topic": "/robot/command", "channels": [c.to_json() for c in direct.manifest.robot.commands]},
        "steps": {"settled_topic": "/capture/events"},
        "tolerance_s": 0.001,
    }
    (tmp_path / "mapping.toml").write_text(_toml(mapping))
    episode = direct.path(direct.manifest.episodes[0].file)
    assert njf("capture", "import", episode, tmp_path / "imported", "--mapping", tmp_path / "mapping.toml",
               "--quiet") == 0
    assert_same_capture(Dataset.open(tmp_path / "imported"), direct)


def _toml(mapping: dict) -> str:
    """The mapping as TOML (tomllib reads, but does not write)."""
    lines = [f'tolerance_s = {mapping["tolerance_s"]}', "[robot]",
             f'name = "{mapping["robot"]["name"]}"', f'source = "{mapping["robot"]["source"]}"',
             "[steps]", f'settled_topic = "{mapping["steps"]["settled_topic"]}"',
             "[commands]", f'topic = "{mapping["commands"]["topic"]}"']
    for channel in mapping["commands"]["channels"]:
        lines += ["[[commands.channels]]"] + [f"{k} = {json.dumps(v)}" for k, v in channel.items()]
    for camera in mapping["cameras"]:
        lines += ["[[cameras]]"] + [f"{k} = {json.dumps(v)}" for k, v in camera.items()]
    return "\n".join(lines) + "\n"


def test_a_mapping_reads_the_same_as_json_toml_or_yaml(tmp_path: Path) -> None:
    mapping = {"robot": {"name": "finger", "source": "sim"},
               "cameras": [{"id": "cam00", "color": "/cam00/color", "depth": "/cam00/depth", "K": [500.0, 0, 320, 0,
                                                                                                 500.0, 240, 0, 0, 1]}],
               "commands": {"topic": "/robot/command", "channels": [{"name": "m1", "low": -1.0, "high": 1.0}]},
               "steps": {"settled_topic": "/capture/events"}, "tolerance_s": 0.001}
    (tmp_path / "mapping.json").write_text(json.dumps(mapping))
    (tmp_path / "mapping.toml").write_text(_toml(mapping))
    (tmp_path / "mapping.yaml").write_text(yaml.safe_dump(mapping))
    read = [read_mapping_document(tmp_path / f"mapping.{kind}") for kind in ("json", "toml", "yaml")]
    assert read[0] == mapping and read[1] == mapping and read[2] == mapping
    (tmp_path / "bad.yml").write_text("cameras: [\n")
    with pytest.raises(SchemaError, match="bad.yml is not valid YAML .*; fix the mapping file"):
        read_mapping_document(tmp_path / "bad.yml")


def test_a_mapping_naming_a_missing_topic_is_one_line_and_writes_nothing(direct: Dataset, tmp_path: Path,
                                                                        capsys) -> None:
    bag = tmp_path / "rig.mcap"
    write_ros2_bag(bag, direct.path(direct.manifest.episodes[0].file), extra_frames=False)
    mapping = ros2_mapping(direct)
    mapping["cameras"][1]["depth"] = "/cam01/depth/image_rect_raw"
    (tmp_path / "mapping.json").write_text(json.dumps(mapping))
    code, out, err = njf_output(capsys, "capture", "import", bag, tmp_path / "imported", "--mapping",
                                tmp_path / "mapping.json", "--quiet")
    assert code == 1
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert "no topic /cam01/depth/image_rect_raw (the mapping's camera cam01 depth)" in err
    assert not (tmp_path / "imported").exists()


def test_settled_states_without_frames_are_reported_not_dropped_silently(direct: Dataset, tmp_path: Path) -> None:
    from njf_data.capture.importer import plan_recording
    from njf_data.capture.mapping import parse_mapping

    bag = tmp_path / "rig.mcap"
    write_ros2_bag(bag, direct.path(direct.manifest.episodes[0].file), extra_frames=False,
                   skip=("cam01", "depth", 1))
    plan = plan_recording(bag, parse_mapping(ros2_mapping(direct), "test"))
    assert len(plan.observations) == 2 and plan.settled_states == 3
    assert len(plan.dropped) == 1 and "no cam01 depth frame within 0.08 s" in plan.dropped[0]
    assert plan.frames["cam00"]["color"] == {"total": 3, "matched": 2, "unmatched": 1}
    assert plan.frames["cam01"]["depth"] == {"total": 2, "matched": 2, "unmatched": 0}
    # Settled states at the command times find no frame: the 150 ms lag is beyond the tolerance.
    mapping = ros2_mapping(direct)
    mapping["steps"] = {"settled_topic": "/arm/joint_commands"}
    mapping["tolerance_s"] = 0.1
    with pytest.raises(NjfError, match="only 0 of 3 settled states"):
        plan_recording(bag, parse_mapping(mapping, "test"))


def test_bad_mapping_file_is_one_clear_error(tmp_path: Path, capsys) -> None:
    (tmp_path / "mapping.json").write_text('{"cameras": []}')
    (tmp_path / "rig.mcap").write_bytes(b"")
    code, _, err = njf_output(capsys, "capture", "import", tmp_path / "rig.mcap", tmp_path / "ds", "--mapping",
                              tmp_path / "mapping.json")
    assert code == 1 and "import-mapping.schema.json" in err and err.count("\n") == 1
    assert not (tmp_path / "ds").exists()
