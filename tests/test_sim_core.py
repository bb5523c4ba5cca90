"""Tests of the simulation core (njf_data.sim): models, rig, rendering, ground truth, board."""

import os

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

from njf_data.sim import (  # noqa: E402
    Markers,
    SimModelError,
    SimRenderer,
    SimRobot,
    add_depth_noise,
    calibration_board_poses,
    list_bundled_robots,
    load_scene,
    make_cv_board,
    make_rig,
    marker_jacobian,
    robot_flow,
    set_board_pose,
)
from njf_data.capture.protocol import sample_initial_command, sample_next_command  # noqa: E402
from njf_data.commands import denormalize, normalize  # noqa: E402
from njf_data.sim.calibration import board_fully_visible  # noqa: E402
from njf_data.sim.rig import Camera  # noqa: E402

# A user model that is none of ours: a fixed post with a red beacon, and a two-link arm
# driven by torque motors (so the software PD loop runs), no materials, no floor, no lights.
USER_ARM_XML = """<mujoco model="user-arm">
  <compiler angle="radian"/>
  <asset><material name="glow" emission="1" rgba="1 0 0 1"/></asset>
  <worldbody>
    <geom name="beacon" type="sphere" size="0.004" pos="0.03 0.05 0.09" rgba="1 0 0 1" material="glow"/>
    <body name="upper" pos="0 0 0.02">
      <joint name="shoulder" axis="0 1 0" range="-1 1"/>
      <geom type="capsule" fromto="0 0 0 0 0 0.08" size="0.012"/>
      <body name="fore" pos="0 0 0.08">
        <joint name="elbow" axis="0 1 0" range="-1.2 1.2"/>
        <geom type="box" size="0.01 0.01 0.03" pos="0 0 0.03"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" gear="1" ctrlrange="-2 2"/>
    <motor joint="elbow" gear="2"/>
  </actuator>
</mujoco>
"""
BEACON_POSITION_MUJOCO = np.array([0.03, 0.05, 0.09, 1.0])
BEACON_RADIUS = 0.004


class ProtocolCommands:
    """The capture protocol's random commands for one robot (njf_data.capture.protocol)."""

    def __init__(self, low, high, *, delta_fraction=0.1, seed=0):
        self.low, self.high, self.delta_fraction = low, high, delta_fraction
        self.rng = np.random.default_rng(seed)

    def initial(self):
        return sample_initial_command(self.rng, self.low, self.high)

    def step(self, u):
        return sample_next_command(self.rng, u, self.low, self.high, self.delta_fraction), None


@pytest.fixture(scope="module")
def user_arm_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("models") / "user_arm.xml"
    path.write_text(USER_ARM_XML)
    return path


@pytest.fixture(scope="module")
def user_arm(user_arm_path):
    return load_scene(user_arm_path)


@pytest.fixture(scope="module")
def finger():
    return load_scene("finger")


@pytest.fixture(scope="module")
def poppy():
    return load_scene("poppy-arm")


def test_bundled_robots_and_their_channels(finger, poppy):
    assert {"finger", "poppy-arm"} <= set(list_bundled_robots())
    assert [c.name for c in poppy.channels] == ["m1", "m2", "m3", "m4", "m5", "m6"]
    assert all(c.drive == "position" and c.joint_type == "hinge" for c in poppy.channels)
    assert poppy.options.backlash_deg == 1.0 and poppy.options.jerk_deg > 0
    assert [(c.low, c.high) for c in finger.channels] == [(-1.0, 1.0), (0.1, 1.4)]
    assert finger.options.backlash_deg == 0


def test_model_without_actuators_is_refused(tmp_path):
    path = tmp_path / "statue.xml"
    path.write_text('<mujoco><worldbody><body><joint/><geom size="0.1"/></body></worldbody></mujoco>')
    with pytest.raises(SimModelError, match="statue.xml: the model has no actuators") as error:
        load_scene(path)
    assert "\n" not in str(error.value)
    assert isinstance(error.value, ValueError)


def test_actuator_without_joint_transmission_is_refused(tmp_path):
    path = tmp_path / "tendon.xml"
    path.write_text("""<mujoco><worldbody><body><joint name="j"/><geom size="0.1"/></body></worldbody>
      <tendon><fixed name="t"><joint joint="j" coef="1"/></fixed></tendon>
      <actuator><motor name="pull" tendon="t"/></actuator></mujoco>""")
    with pytest.raises(SimModelError, match="pull has no joint transmission"):
        load_scene(path)


def test_user_model_loads_settles_and_renders_with_texture(user_arm):
    assert [c.drive for c in user_arm.channels] == ["motor", "motor"]
    # Shoulder: motor actuators use the joint range; elbow likewise (gear 2).
    assert [(c.low, c.high) for c in user_arm.channels] == [(-1.0, 1.0), (-1.2, 1.2)]
    robot = SimRobot(user_arm, seed=0)
    target = np.array([0.4, -0.6])
    robot.set_command(target)
    settled, seconds = robot.settle()
    assert settled and seconds < 1.0
    np.testing.assert_allclose(robot.joint_positions(), target, atol=2e-3)  # PD + gravity comp.
    camera = make_rig(user_arm, count=3, width=160, height=120)[1]
    with SimRenderer(user_arm) as renderer:
        frame = renderer.render(robot.data, camera, segmentation=True)
    assert set(np.unique(frame.segmentation)) == {-1, 0, 1}
    grey = frame.rgb.mean(axis=2)
    for body in (0, 1):  # the sim textured both links: real variation on their surfaces
        assert grey[frame.segmentation == body].std() > 8
    assert grey[frame.segmentation == -1].std() > 8  # textured table and background too


def test_projection_of_a_known_point_matches_the_render(user_arm):
    robot = SimRobot(user_arm, seed=0)
    beacon_world = (user_arm.world_from_mujoco @ BEACON_POSITION_MUJOCO)[:3]
    cameras = make_rig(user_arm, count=4, width=320, height=240)
    # Also an off-centre, non-square K: the renderer must honour any pinhole.
    off_centre = cameras[0].K.copy()
    off_centre[0, 0] *= 1.1
    off_centre[:2, 2] += (7.3, -5.1)
    cameras.append(Camera("skewed", 320, 240, off_centre, cameras[0].world_from_camera))
    with SimRenderer(user_arm) as renderer:
        for camera in cameras:
            frame = renderer.render(robot.data, camera)
            red = (frame.rgb[..., 0] > 200) & (frame.rgb[..., 1] < 60) & (frame.rgb[..., 2] < 60)
            rows, cols = np.nonzero(red)
            assert rows.size > 20, camera.id
            expected, z = camera.project(beacon_world)
            # Measured: within 0.1 px; a half-pixel K error would show as 0.5.
            assert np.hypot(cols.mean() - expected[0], rows.mean() - expected[1]) < 0.25, camera.id
            u, v = np.round(expected).astype(int)
            assert abs(frame.depth[v, u] - (z - BEACON_RADIUS)) < 5e-4  # z-depth, not ray length


def test_lifting_pixels_with_their_depth_inverts_the_projection():
    pose = np.eye(4)
    pose[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    pose[:3, 3] = [0.1, -0.4, 0.9]
    camera = Camera("cam", 64, 48, np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]]), pose)
    points = np.random.default_rng(0).uniform(-0.2, 0.2, (20, 3))
    pixels, z = camera.project(points)
    np.testing.assert_allclose(camera.lift(pixels, z), points, atol=1e-12)


def test_rendering_is_deterministic(poppy):
    def capture():
        robot = SimRobot(poppy, seed=7)
        sampler = ProtocolCommands(robot.command_low, robot.command_high, seed=3)
        robot.set_command(sampler.initial())
        robot.settle()
        camera = make_rig(poppy, count=2, width=96, height=72)[0]
        with SimRenderer(poppy) as renderer:
            first = renderer.render(robot.data, camera, segmentation=True)
            again = renderer.render(robot.data, camera, segmentation=True)
        assert first.rgb.tobytes() == again.rgb.tobytes()
        return first

    one, two = capture(), capture()
    assert one.rgb.tobytes() == two.rgb.tobytes()
    assert one.depth.tobytes() == two.depth.tobytes()
    assert one.segmentation.tobytes() == two.segmentation.tobytes()


def test_backlash_dead_band_and_hysteresis(poppy):
    robot = SimRobot(poppy, seed=0, jerk=0.0)
    half_band = np.radians(0.5)
    start = robot.target
    robot.set_command(start + 0.8 * half_band)  # inside the band: the servo target stays
    np.testing.assert_array_equal(robot.target, start)
    robot.set_command(start + 3 * half_band)  # leaves the band: dragged along at its edge
    np.testing.assert_allclose(robot.target, start + 2 * half_band)
    robot.set_command(start)  # coming back, it stops half a band short
    np.testing.assert_allclose(robot.target, start + half_band)
    with robot.imperfections_bypassed():
        robot.set_command(start)
    np.testing.assert_array_equal(robot.target, start)


def test_small_moves_settle_quickly_and_state_restores_exactly(poppy):
    robot = SimRobot(poppy, seed=1)
    sampler = ProtocolCommands(robot.command_low, robot.command_high, seed=1)
    u = sampler.initial()
    robot.set_command(u)
    assert robot.settle()[0]
    saved = robot.save_state()
    u_next, _ = sampler.step(u)
    robot.set_command(u_next)
    settled, seconds = robot.settle()
    assert settled and seconds < 0.6  # measured ~0.47 s for δu up to 10 % of the range
    after = robot.joint_positions()
    robot.restore_state(saved)
    robot.set_command(u_next)
    robot.settle()
    np.testing.assert_array_equal(robot.joint_positions(), after)  # bit-identical replay


def test_markers(poppy, user_arm):
    markers = Markers.for_scene(poppy)
    assert len(markers.names) >= 8 and "tip" in markers.names
    robot = SimRobot(poppy, seed=0)
    tip = markers.positions(robot)[markers.names.index("tip")]
    assert tip[2] > 0.3  # upright at home: the tool tip is about 33 cm above the table
    generic = Markers.for_scene(user_arm)
    assert "tip" in generic.names and generic.points_body.shape == (len(generic.names), 3)


def test_jacobian_predicts_small_motions(poppy):
    robot = SimRobot(poppy, seed=2)
    sampler = ProtocolCommands(robot.command_low, robot.command_high, seed=2)
    robot.set_command(sampler.initial())
    robot.settle()
    markers = Markers.for_scene(poppy)
    before_state = robot.save_state()
    jacobian = marker_jacobian(robot, markers)
    assert jacobian.shape == (len(markers.names), 3, 6)
    robot.restore_state(before_state)  # marker_jacobian restored it already; check nothing moved
    before = markers.positions(robot)
    rng = np.random.default_rng(0)
    delta = rng.uniform(-0.02, 0.02, 6)  # normalised units
    with robot.imperfections_bypassed():
        robot.set_command(denormalize(normalize(robot.target, robot.command_low,
                                                                robot.command_high) + delta,
                                              robot.command_low, robot.command_high))
        robot.settle(speed_tolerance=1e-5)
    actual = markers.positions(robot) - before
    predicted = jacobian @ delta
    # Measured: the error is ~1 % of a ~1 cm motion (second-order terms).
    error = np.linalg.norm(actual - predicted, axis=1)
    assert np.max(error) < 0.05 * np.max(np.linalg.norm(actual, axis=1)) + 2e-5
    assert np.max(np.linalg.norm(actual, axis=1)) > 2e-3


def test_ground_truth_flow_warps_frame_t_onto_t_plus_1(poppy):
    robot = SimRobot(poppy, seed=4, jerk=0.0)
    sampler = ProtocolCommands(robot.command_low, robot.command_high, delta_fraction=0.08, seed=4)
    u = sampler.initial()
    robot.set_command(u)
    robot.settle()
    camera = make_rig(poppy, count=12, width=320, height=240)[5]
    with SimRenderer(poppy) as renderer:
        frame_t = renderer.render(robot.data, camera, segmentation=True)
        _, poses_t = robot.body_poses()
        robot.set_command(sampler.step(u)[0])
        robot.settle()
        frame_t1 = renderer.render(robot.data, camera, segmentation=True)
        _, poses_t1 = robot.body_poses()
    result = robot_flow(camera, frame_t.depth, frame_t.segmentation, poses_t, poses_t1, frame_t1.depth)
    assert np.all(result.flow[~result.robot] == 0) and not result.occluded[~result.robot].any()
    visible = result.robot & ~result.occluded
    # Keep pixels away from silhouettes, where bilinear sampling mixes in the background.
    eroded = cv2.erode((frame_t1.segmentation >= 0).astype(np.uint8), np.ones((3, 3), np.uint8))
    rows, cols = np.nonzero(visible)
    target_x = cols + result.flow[rows, cols, 0]
    target_y = rows + result.flow[rows, cols, 1]
    inner = eroded[np.round(target_y).astype(int), np.round(target_x).astype(int)] > 0
    moving = np.hypot(result.flow[rows, cols, 0], result.flow[rows, cols, 1]) > 1.0
    keep = inner & moving  # static base pixels would make the comparison trivially easy
    rows, cols, target_x, target_y = rows[keep], cols[keep], target_x[keep], target_y[keep]
    assert rows.size > 300
    image_t1 = frame_t1.rgb.astype(np.float32)
    warped = cv2.remap(image_t1, target_x.astype(np.float32)[None], target_y.astype(np.float32)[None],
                       cv2.INTER_LINEAR)[0]
    warp_error = np.abs(warped - frame_t.rgb[rows, cols].astype(np.float32)).mean(axis=1)
    still_error = np.abs(image_t1[rows, cols] - frame_t.rgb[rows, cols].astype(np.float32)).mean(axis=1)
    # Measured here: median 2.2 grey levels (mean 6.6, a tail at texture/geom edges and shading
    # changes as links turn) against a mean of 29 when the motion is ignored.
    assert np.median(warp_error) < 4.0
    assert warp_error.mean() < 0.35 * still_error.mean()


def test_depth_noise_model():
    clean = np.full((200, 200), 2.0, np.float32)
    clean[:, :100] = 1.0
    clean[:10, :10] = 0.0
    noisy = add_depth_noise(clean, np.random.default_rng(0))
    again = add_depth_noise(clean, np.random.default_rng(0))
    assert noisy.tobytes() == again.tobytes()
    assert np.all(noisy[:10, :10] == 0)
    assert np.all(noisy[:, 99:101] == 0)  # the depth edge between 1 m and 2 m is lost
    near, far = noisy[20:, 10:90], noisy[20:, 110:190]
    near, far = near[near > 0], far[far > 0]
    assert 0.001 < np.std(near - 1.0) < 0.003  # a*1^2 + b = 2 mm
    assert 0.0045 < np.std(far - 2.0) < 0.008  # a*2^2 + b = 6.5 mm: grows with z squared
    dropped = np.mean(noisy[20:, 10:90] == 0)
    assert 0.001 < dropped < 0.02


def test_board_is_detected_and_pnp_recovers_camera_pose(poppy):
    cameras = make_rig(poppy)  # 12 cameras, 640x480
    poses = calibration_board_poses(poppy, cameras, count=9, seed=0)
    np.testing.assert_array_equal(poses[0], np.diag([1.0, -1.0, -1.0, 1.0]))
    views = np.array([[board_fully_visible(c, p, poppy.board_spec) for c in cameras] for p in poses])
    assert views.sum(axis=0).min() >= 3  # every camera sees the whole board in >= 3 poses
    board = make_cv_board(poppy.board_spec)
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(board.getDictionary(), parameters)
    robot = SimRobot(poppy, seed=0)
    translation_errors, angle_errors = [], []
    detected_views = np.zeros(len(cameras), int)
    with SimRenderer(poppy) as renderer:
        for pose_index, pose in enumerate(poses):
            set_board_pose(poppy, robot.data, pose)
            for camera_index, camera in enumerate(cameras):
                if not views[pose_index, camera_index]:
                    continue
                frame = renderer.render(robot.data, camera, depth=False, show_robot=False, show_board=True)
                corners, ids, _ = detector.detectMarkers(cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2GRAY))
                if ids is None or len(ids) < 4:
                    continue
                detected_views[camera_index] += 1
                object_points, image_points = board.matchImagePoints(corners, ids)
                ok, rvec, tvec = cv2.solvePnP(object_points, image_points, camera.K, None)
                assert ok
                camera_from_board = camera.camera_from_world @ pose
                translation_errors.append(np.linalg.norm(tvec.ravel() - camera_from_board[:3, 3]))
                relative = cv2.Rodrigues(rvec)[0].T @ camera_from_board[:3, :3]
                angle_errors.append(np.degrees(np.arccos(np.clip((np.trace(relative) - 1) / 2, -1, 1))))
    assert detected_views.min() >= 3  # OpenCV finds the board in >= 3 poses of every camera
    # Measured over 84 views (tags ~19 px wide at ~1 m): median 1.3 mm / 0.16 deg, worst
    # 5.1 mm / 0.66 deg (a view where only 4 tags were read).
    assert np.median(translation_errors) < 0.003 and np.max(translation_errors) < 0.008
    assert np.median(angle_errors) < 0.3 and np.max(angle_errors) < 1.0
