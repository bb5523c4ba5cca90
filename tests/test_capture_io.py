"""Episode MCAP files: bit-exact round trip, Foxglove schemas, and clear errors on damage."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from mcap.reader import make_reader

from conftest import camera_infos, write_episode
from njf_data.capture import EpisodeReader, EpisodeWriter, metres_to_mm, read_episode
from njf_data.capture import topics, writer as writer_module
from njf_data.errors import CaptureFileError


def test_round_trip_is_bit_exact(tmp_path: Path) -> None:
    cameras = camera_infos(3, width=40, height=30)
    written = write_episode(tmp_path / "ep.mcap", cameras, observations=4)
    info, observations = read_episode(tmp_path / "ep.mcap")
    assert info.observations == 4 and info.command_names == ["shoulder", "elbow"]
    assert [o.index for o in observations] == [0, 1, 2, 3]
    for (command, images), obs in zip(written, observations):
        np.testing.assert_array_equal(obs.command, command)  # float64 survives exactly
        for camera in cameras:
            frame = obs.frames[camera.camera_id]
            rgb, depth = images[camera.camera_id]
            assert frame.rgb.dtype == np.uint8 and np.array_equal(frame.rgb, rgb)
            assert frame.depth_mm.dtype == np.uint16 and np.array_equal(frame.depth_mm, depth)
            assert frame.calibration.same_as(camera)
    assert observations[1].timestamp_ns - observations[0].timestamp_ns == 500_000_000


def test_plain_mcap_reader_sees_foxglove_schemas(tmp_path: Path) -> None:
    cameras = camera_infos(2)
    write_episode(tmp_path / "ep.mcap", cameras, observations=2)
    with open(tmp_path / "ep.mcap", "rb") as f:
        summary = make_reader(f).get_summary()
    schema_of = {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()}
    assert schema_of[topics.COMMAND_TOPIC] == "foxglove.JointStates"
    assert schema_of[topics.EVENTS_TOPIC] == "foxglove.Event"
    for camera in cameras:
        assert schema_of[f"/camera/{camera.camera_id}/color"] == "foxglove.CompressedImage"
        assert schema_of[f"/camera/{camera.camera_id}/depth"] == "foxglove.RawImage"
        assert schema_of[f"/camera/{camera.camera_id}/calibration"] == "foxglove.CameraCalibration"
    assert all(c.message_encoding == "protobuf" for c in summary.channels.values())


def test_subset_of_cameras(tmp_path: Path) -> None:
    cameras = camera_infos(3)
    write_episode(tmp_path / "ep.mcap", cameras, observations=2)
    _, observations = read_episode(tmp_path / "ep.mcap", cameras=["cam01"])
    assert all(list(o.frames) == ["cam01"] for o in observations)


def test_writer_leaves_nothing_on_failure(tmp_path: Path) -> None:
    cameras = camera_infos(1)
    with pytest.raises(ValueError, match="expected uint16"):
        with EpisodeWriter(tmp_path / "ep.mcap", episode_id="e", phase="robot", command_names=["a"],
                           cameras=cameras) as w:
            rgb = np.zeros((24, 32, 3), np.uint8)
            w.write_observation(1, [0.0], {"cam00": (rgb, np.zeros((24, 32), np.float32))})
    assert list(tmp_path.iterdir()) == []


def _flip_bytes_in_middle(path: Path) -> None:
    data = bytearray(path.read_bytes())
    middle = len(data) // 2
    data[middle:middle + 64] = bytes(b ^ 0xFF for b in data[middle:middle + 64])
    path.write_bytes(bytes(data))


def test_corrupt_file_is_reported(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, camera_infos(2), observations=6)
    _flip_bytes_in_middle(path)
    with pytest.raises(CaptureFileError, match=r"ep\.mcap is (corrupt|truncated or damaged)"):
        read_episode(path)


def test_truncated_file_says_what_is_recoverable(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, camera_infos(2), observations=6, chunk_size=4096)  # small chunks: some survive
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(CaptureFileError, match=r"ep\.mcap is truncated .*; ([1-5]) complete observations are "
                                               r"recoverable"):
        read_episode(path)


def test_not_an_mcap_file(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    path.write_bytes(b"hello, this is not a recording")
    with pytest.raises(CaptureFileError, match="is not an MCAP file"):
        EpisodeReader(path)


class _WriterWithoutDepthOfCam01(EpisodeWriter):
    def _register(self, topic, message_class):
        if topic != "/camera/cam01/depth":
            super()._register(topic, message_class)

    def _write(self, topic, message, timestamp_ns, sequence):
        if topic != "/camera/cam01/depth":
            super()._write(topic, message, timestamp_ns, sequence)


def test_missing_topic_is_named(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, camera_infos(2), observations=2, writer_class=_WriterWithoutDepthOfCam01)
    with pytest.raises(CaptureFileError, match=r"topic /camera/cam01/depth is missing"):
        EpisodeReader(path)


class _WriterDroppingOneFrame(EpisodeWriter):
    def _write(self, topic, message, timestamp_ns, sequence):
        if not (topic == "/camera/cam00/color" and sequence == 1):
            super()._write(topic, message, timestamp_ns, sequence)


def test_missing_frame_is_never_silently_skipped(tmp_path: Path) -> None:
    path = tmp_path / "ep.mcap"
    write_episode(path, camera_infos(2), observations=3, writer_class=_WriterDroppingOneFrame)
    with pytest.raises(CaptureFileError, match=r"topic /camera/cam00/color has 2 messages, expected 3"):
        EpisodeReader(path)


def test_image_size_disagreeing_with_calibration(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = writer_module.calibration_message

    def calibration_claiming_vga(camera, timestamp_ns):
        msg = real(camera, timestamp_ns)
        msg.width, msg.height = 640, 480
        return msg

    monkeypatch.setattr(writer_module, "calibration_message", calibration_claiming_vga)
    path = tmp_path / "ep.mcap"
    write_episode(path, camera_infos(1), observations=1)
    with pytest.raises(CaptureFileError, match=r"/camera/cam00/color observation 0 is 32x24, expected 640x480 as "
                                               r"/camera/cam00/calibration says"):
        read_episode(path)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(min_value=0.0005, max_value=65.0), min_size=1, max_size=20))
def test_metres_to_mm_is_within_half_a_millimetre(depths: list[float]) -> None:
    depth_m = np.array(depths)
    mm = metres_to_mm(depth_m)
    assert mm.dtype == np.uint16
    assert np.all(np.abs(mm / 1000.0 - depth_m) <= 0.0005 + 1e-12)


def test_metres_to_mm_marks_invalid_as_zero() -> None:
    mm = metres_to_mm(np.array([np.nan, -1.0, 0.0, 70.0, np.inf, 1.0]))
    assert mm.tolist() == [0, 0, 0, 0, 0, 1000]
