"""Sim rendering speed: camera-frames per second for RGB + depth (+ D415 noise).

For each robot and resolution, runs a short episode of the paper's protocol (random command,
settle, every camera renders RGB and clean depth, noise added) and reports frames per second
of rendering alone and of the whole step (physics included). PNG encoding is not included.

    MUJOCO_GL=egl PYTHONPATH=. python benchmarks/bench_sim.py [--steps 5] [--cameras 12]

Prints one JSON object naming the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from njf_data.capture.protocol import sample_initial_command, sample_next_command  # noqa: E402

from njf_data.sim import (  # noqa: E402
    SimRenderer,
    SimRobot,
    add_depth_noise,
    load_scene,
    make_rig,
)

RESOLUTIONS = ((640, 480), (128, 96))
ROBOTS = ("finger", "poppy-arm")


def bench_one(robot_name: str, width: int, height: int, steps: int, camera_count: int) -> dict:
    scene = load_scene(robot_name)
    robot = SimRobot(scene, seed=0)
    cameras = make_rig(scene, count=camera_count, width=width, height=height)
    command_rng = np.random.default_rng(0)
    low, high = robot.command_low, robot.command_high
    noise_rng = np.random.default_rng(0)
    render_seconds = noise_seconds = settle_seconds = 0.0
    frames = 0
    with SimRenderer(scene) as renderer:
        renderer.render(robot.data, cameras[0])  # warm up: texture upload, shader compile
        u = sample_initial_command(command_rng, low, high)
        for step in range(steps + 1):
            start = time.perf_counter()
            robot.set_command(u)
            robot.settle()
            settle_seconds += time.perf_counter() - start
            for camera in cameras:
                start = time.perf_counter()
                frame = renderer.render(robot.data, camera)
                middle = time.perf_counter()
                add_depth_noise(frame.depth, noise_rng, focal_px=camera.K[0, 0])
                noise_seconds += time.perf_counter() - middle
                render_seconds += middle - start
                frames += 1
            u = sample_next_command(command_rng, u, low, high, 0.1)
    return {
        "robot": robot_name,
        "resolution": f"{width}x{height}",
        "camera_frames": frames,
        "fps_rgb_depth": round(frames / render_seconds, 1),
        "fps_rgb_depth_noise": round(frames / (render_seconds + noise_seconds), 1),
        "fps_including_physics": round(frames / (render_seconds + noise_seconds + settle_seconds), 1),
        "settle_ms_per_step": round(1000 * settle_seconds / (steps + 1), 2),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=5, help="protocol steps per case")
    parser.add_argument("--cameras", type=int, default=12, help="cameras in the rig")
    args = parser.parse_args()
    results = [bench_one(robot, width, height, args.steps, args.cameras)
               for robot in ROBOTS for width, height in RESOLUTIONS]
    print(json.dumps({
        "benchmark": "sim_render",
        "machine": {"node": platform.node(), "cpu_count": os.cpu_count(),
                    "processor": platform.processor() or platform.machine(),
                    "platform": platform.platform(), "gl": os.environ.get("MUJOCO_GL")},
        "results": results,
    }, indent=2))


if __name__ == "__main__":
    main()
