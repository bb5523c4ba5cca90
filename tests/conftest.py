"""Shared test helpers: tiny synthetic datasets written through the real writer."""

from __future__ import annotations

import os
import sys
from pathlib import Path

# Headless MuJoCo for every test file, whichever imports mujoco first (test_robots.py alone used
# to pick GLFW and fail without a display).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from hypothesis import settings  # noqa: E402

# Tests assert behaviour, never timing (speed lives in benchmarks/): no per-example deadline, which
# a loaded 2-core machine would otherwise turn into spurious failures.
settings.register_profile("njf", deadline=None)
settings.load_profile("njf")

TESTS_DIR = Path(__file__).parent
sys.path.insert(0, str(TESTS_DIR))  # so spawned workers and subprocesses can import toy_stages

from njf_data.capture import CameraInfo, EpisodeWriter  # noqa: E402
from njf_data.dataset import CameraSpec, CommandChannel, Dataset, EpisodeSpec, Manifest, RobotSpec, \
    episode_file  # noqa: E402


def camera_infos(n: int = 2, width: int = 32, height: int = 24) -> list[CameraInfo]:
    K = np.array([[30.0, 0.0, (width - 1) / 2], [0.0, 30.0, (height - 1) / 2], [0.0, 0.0, 1.0]])
    return [CameraInfo(f"cam{i:02d}", width, height, K, np.zeros(5)) for i in range(n)]


def random_images(rng: np.random.Generator, cameras: list[CameraInfo]) -> dict:
    return {c.camera_id: (rng.integers(0, 256, (c.height, c.width, 3), dtype=np.uint8),
                          rng.integers(0, 65536, (c.height, c.width), dtype=np.uint16)) for c in cameras}


def write_episode(path: Path, cameras: list[CameraInfo], observations: int, seed: int = 0,
                  episode_id: str = "episode-0000", writer_class: type = EpisodeWriter,
                  **writer_options) -> list[tuple]:
    """Write an episode of random frames; return what was written, per observation."""
    rng = np.random.default_rng(seed)
    written = []
    with writer_class(path, episode_id=episode_id, phase="robot", command_names=["shoulder", "elbow"],
                      cameras=cameras, **writer_options) as writer:
        for t in range(observations):
            images = random_images(rng, cameras)
            command = rng.uniform(-1, 1, 2)
            writer.write_observation(1_000_000_000 + t * 500_000_000, command, images)
            written.append((command, images))
    return written


def make_manifest(cameras: list[CameraInfo], episodes: int, observations: int) -> Manifest:
    return Manifest(
        name="synthetic",
        robot=RobotSpec("toy-arm", "sim", (CommandChannel("shoulder", "rad", -1.0, 1.0),
                                            CommandChannel("elbow", "rad", -1.0, 1.0))),
        cameras=tuple(CameraSpec(c.camera_id, c.width, c.height) for c in cameras),
        episodes=tuple(EpisodeSpec(f"episode-{i:04d}", episode_file(i), "robot", observations)
                       for i in range(episodes)),
        provenance={"created_by": "njf tests"},
    )


def make_dataset(root: Path, episodes: int = 1, observations: int = 3, n_cameras: int = 2) -> Dataset:
    cameras = camera_infos(n_cameras)
    dataset = Dataset.create(root, make_manifest(cameras, episodes, observations))
    for i, episode in enumerate(dataset.manifest.episodes):
        write_episode(dataset.path(episode.file), cameras, observations, seed=i, episode_id=episode.id)
    return dataset


# Shard sources that read the sim's truth: fast, for tests of the stages after them.
ORACLE_SOURCES = ["--camera-source", "groundtruth", "--flow-source", "groundtruth", "--mask-source", "groundtruth"]


def njf(*args) -> int:
    """Run the CLI in this process; return its exit code."""
    from njf_cli.main import main

    with pytest.raises(SystemExit) as exit_info:
        main([str(a) for a in args])
    return exit_info.value.code


def njf_output(capsys, *args) -> tuple[int, str, str]:
    """Run the CLI in this process; return (exit code, stdout, stderr) of this command alone."""
    capsys.readouterr()  # drop what earlier commands printed
    code = njf(*args)
    out, err = capsys.readouterr()
    return code, out, err


# The finger at 128x96 with three cameras and no calibration session: the motion and mask tests' rig.
FINGER_128 = ["--robot", "finger", "--cameras", "3", "--width", "128", "--height", "96", "--calibration-views", "0"]


def tiny_finger_shards(root: Path, *, cameras: int, steps: int) -> Path:
    """A finger dataset of 3 episodes at 64x48, sharded at 32x24 from the sim's truth (a third held out):
    the smallest data a model test trains on."""
    assert njf("capture", "sim", root, "--robot", "finger", "--cameras", cameras, "--width", "64", "--height", "48",
               "--episodes", "3", "--steps", steps, "--calibration-views", "0", "--quiet") == 0
    assert njf("shard", root, "--resolution", "32x24", "--input-scale", "2", "--test-fraction", "0.34", *ORACLE_SOURCES,
               "--quiet") == 0
    return root


@pytest.fixture
def dataset(tmp_path: Path) -> Dataset:
    return make_dataset(tmp_path / "ds")
