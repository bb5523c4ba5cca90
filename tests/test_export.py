"""`njf export nerfstudio|ply`: other tools' conventions, converted at the edge and checked."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from conftest import njf, njf_output
from njf_data.capture import read_episode
from njf_data.dataset import Dataset

TINY = ["--robot", "finger", "--cameras", "2", "--episodes", "1", "--steps", "2", "--width", "64", "--height", "48",
        "--calibration-views", "0", "--quiet"]


@pytest.fixture(scope="module")
def sim(tmp_path_factory) -> Dataset:
    root = tmp_path_factory.mktemp("sim") / "ds"
    assert njf("capture", "sim", root, *TINY) == 0
    return Dataset.open(root)


def true_cameras(dataset: Dataset) -> dict:
    document = json.loads(dataset.path("groundtruth/episode-0000/cameras.json").read_text())
    return {c["id"]: (np.array(c["K"]), np.array(c["world_from_camera"])) for c in document["cameras"]}


def project_opencv(K: np.ndarray, world_from_camera: np.ndarray, point: np.ndarray) -> np.ndarray:
    """njf's projection: OpenCV optical frame, pixel centres at integers."""
    x, y, z = (np.linalg.inv(world_from_camera) @ np.append(point, 1.0))[:3]
    return np.array([K[0, 0] * x / z + K[0, 2], K[1, 1] * y / z + K[1, 2]])


def project_nerfstudio(frame: dict, point: np.ndarray) -> np.ndarray:
    """nerfstudio's: OpenGL camera (looks down -z, +y up), pixel corner at 0, so centre of pixel i at i + 0.5."""
    x, y, z = (np.linalg.inv(np.array(frame["transform_matrix"])) @ np.append(point, 1.0))[:3]
    assert z < 0, "a point in front of the camera has negative z in OpenGL's camera frame"
    u = frame["cx"] + frame["fl_x"] * x / -z
    v = frame["cy"] - frame["fl_y"] * y / -z
    return np.array([u, v]) - 0.5  # back to njf's pixel-centre coordinates


def test_nerfstudio_export_projects_points_to_the_same_pixels(sim: Dataset, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ns"
    code, stdout, err = njf_output(capsys, "export", "nerfstudio", sim.root, "--out", out, "--camera-source",
                                   "groundtruth", "--mask-source", "groundtruth", "--step", "0", "--step", "2",
                                   "--json")
    assert code == 0, err
    assert json.loads(stdout)["frames"] == 4
    transforms = json.loads((out / "transforms.json").read_text())
    cameras = true_cameras(sim)
    rng = np.random.default_rng(0)
    for frame in transforms["frames"]:
        K, world_from_camera = cameras[frame["njf_camera"]]
        assert (frame["w"], frame["h"]) == (64, 48)
        # Points in front of the camera, across its view: both projections must agree.
        for _ in range(20):
            pixel = rng.uniform([0, 0], [63, 47])
            depth = rng.uniform(0.2, 1.0)
            in_camera = np.append(np.linalg.inv(K) @ np.append(pixel, 1.0) * depth, 1.0)
            point = (world_from_camera @ in_camera)[:3]
            np.testing.assert_allclose(project_opencv(K, world_from_camera, point), pixel, atol=1e-9)
            np.testing.assert_allclose(project_nerfstudio(frame, point), pixel, atol=1e-9)
    # Images and depth are the capture's, bit for bit; masks are 0/255.
    _, observations = read_episode(sim.path("capture/episode-0000.mcap"))
    frame = next(f for f in transforms["frames"] if f["njf_step"] == 2 and f["njf_camera"] == "cam01")
    captured = observations[2].frames["cam01"]
    np.testing.assert_array_equal(cv2.imread(str(out / frame["file_path"]))[..., ::-1], captured.rgb)
    depth = cv2.imread(str(out / frame["depth_file_path"]), cv2.IMREAD_UNCHANGED)
    assert depth.dtype == np.uint16
    np.testing.assert_array_equal(depth, captured.depth_mm)
    mask = cv2.imread(str(out / frame["mask_path"]), cv2.IMREAD_UNCHANGED)
    assert set(np.unique(mask)) <= {0, 255} and (mask == 255).any()
    assert transforms["njf"]["depth_unit_scale_factor"] == 0.001


def test_nerfstudio_export_replaces_only_its_own_output(sim: Dataset, tmp_path: Path, capsys) -> None:
    out = tmp_path / "ns"
    assert njf("export", "nerfstudio", sim.root, "--out", out, "--camera-source", "groundtruth") == 0
    assert njf("export", "nerfstudio", sim.root, "--out", out, "--camera-source", "groundtruth") == 0
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep")
    code, _, err = njf_output(capsys, "export", "nerfstudio", sim.root, "--out", tmp_path / "mine",
                              "--camera-source", "groundtruth")
    assert code == 1 and "not an earlier export" in err and (tmp_path / "mine" / "notes.txt").exists()
    code, _, err = njf_output(capsys, "export", "nerfstudio", sim.root, "--out", tmp_path / "x")
    assert code == 1 and "run `njf calibrate`" in err and err.count("\n") == 1
    assert not (tmp_path / "x").exists()


def test_ply_export_fuses_every_camera_onto_the_sim_geometry(sim: Dataset, tmp_path: Path, capsys) -> None:
    import open3d as o3d

    out = tmp_path / "step1.ply"
    code, stdout, err = njf_output(capsys, "export", "ply", sim.root, "--step", "1", "--out", out,
                                   "--camera-source", "groundtruth", "--json")
    assert code == 0, err
    cloud = o3d.io.read_point_cloud(str(out))
    _, observations = read_episode(sim.path("capture/episode-0000.mcap"))
    valid = sum(int((f.depth_mm > 0).sum()) for f in observations[1].frames.values())
    assert len(cloud.points) == valid == json.loads(stdout)["points"] > 0
    assert cloud.has_colors()
    # The reference: the sim's clean depth back-projected with the true cameras by hand.
    with np.load(sim.path("groundtruth/episode-0000/obs-000001.npz")) as truth:
        clean, camera_ids = truth["depth"], list(truth["camera_ids"])
    cameras = true_cameras(sim)
    reference = []
    for c, camera_id in enumerate(camera_ids):
        K, world_from_camera = cameras[camera_id]
        v, u = np.nonzero(clean[c] > 0)
        z = clean[c][v, u]
        in_camera = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z, np.ones_like(z)])
        reference.append((world_from_camera @ in_camera)[:3].T)
    reference_cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.concatenate(reference)))
    distances = np.asarray(cloud.compute_point_cloud_distance(reference_cloud))
    assert np.median(distances) < 0.003, f"median distance to the sim's surfaces {np.median(distances) * 1e3:.2f} mm"
