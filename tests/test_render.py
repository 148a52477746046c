"""SceneRenderer: truth is the camera's projection, determinism, occlusion, lighting, cost."""

import time

import numpy as np
import pytest
from tdcr.calib.robot import builtin_robot
from tdcr.control.robots import marker_appearances
from tdcr.control.sim.render import SceneRenderer, marker_bgr, planar_cc_pose
from tdcr.tracking.camera import Camera, default_camera, project
from tdcr.tracking.exceptions import InputError


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


def test_truth_is_the_projection_and_markers_are_drawn_there(robot):
    cam = default_camera(robot)
    mk, fr = planar_cc_pose(robot, 5.0)
    img, truth, occ = SceneRenderer(cam, robot, seed=0, occlusion_rate=0.0, noise=0.0).render(mk, fr, 0.0)
    assert img.shape == (720, 1280, 3) and img.dtype == np.uint8
    for n, p in mk.items():
        np.testing.assert_allclose(truth[n], project(cam, p), atol=1e-12)
        u, v = np.rint(truth[n]).astype(int)
        assert np.abs(img[v, u].astype(int) - marker_bgr(marker_appearances(robot)[n])).max() <= 12  # gain drift only
    assert not any(occ.values())


def test_planar_pose_markers_stay_in_their_plane(robot):
    for kappa in (-7.0, 0.0, 1e-12, 7.0):
        mk, fr = planar_cc_pose(robot, kappa)
        assert all(abs(p[1] + 0.041) < 1e-12 for p in mk.values())
        np.testing.assert_allclose(fr[-1, :3, :3] @ fr[-1, :3, :3].T, np.eye(3), atol=1e-12)
    mk, _ = planar_cc_pose(robot, 0.0)
    np.testing.assert_allclose(mk["tip"], [0, -0.041, 0.22], atol=1e-15)


def test_tip_colour_is_distinct(robot):
    cols = {n: np.array(marker_bgr(marker_appearances(robot)[n]), float) for n in (m.name for m in robot.markers)}
    assert min(np.linalg.norm(cols["tip"] - c) for n, c in cols.items() if n != "tip") > 100


def test_deterministic_for_a_seed(robot):
    cam = default_camera(robot)
    mk, fr = planar_cc_pose(robot, 3.0)
    a = SceneRenderer(cam, robot, seed=3).render(mk, fr, 1.0)[0]
    b = SceneRenderer(cam, robot, seed=3).render(mk, fr, 1.0)[0]
    c = SceneRenderer(cam, robot, seed=4).render(mk, fr, 1.0)[0]
    np.testing.assert_array_equal(a, b)
    assert np.any(a != c)


def test_occlusion_on_by_default_at_a_low_rate(robot):
    cam = default_camera(robot)
    mk, fr = planar_cc_pose(robot, 2.0)
    r = SceneRenderer(cam, robot, seed=5)
    assert 0 < r.occlusion_rate <= 0.05
    hot = SceneRenderer(cam, robot, seed=5, occlusion_rate=0.1)
    flags = [any(hot.render(mk, fr, i / 30)[2].values()) for i in range(40)]
    assert 5 < sum(flags) < 40
    img, _, occ = r.render(mk, fr, 0.0, occlude=["disk3"])
    assert occ["disk3"]


def test_lighting_drifts_slowly(robot):
    cam = default_camera(robot)
    mk, fr = planar_cc_pose(robot, 0.0)
    r = SceneRenderer(cam, robot, seed=6, occlusion_rate=0.0, lighting_drift=0.06)
    means = [r.render(mk, fr, t)[0].mean() for t in np.arange(0, 23, 2.0)]
    assert np.ptp(means) > 5  # visible over a period
    a, b = r.render(mk, fr, 5.0)[0].mean(), r.render(mk, fr, 5.0 + 1 / 30)[0].mean()
    assert abs(a - b) < 0.2  # but smooth frame to frame


def test_render_cost_is_a_few_ms(robot):
    cam = default_camera(robot)
    r = SceneRenderer(cam, robot, seed=7)
    poses = [planar_cc_pose(robot, k) for k in np.linspace(-6, 6, 10)]
    r.render(*poses[0], 0.0)
    t0 = time.perf_counter()
    for i, (mk, fr) in enumerate(poses):
        r.render(mk, fr, i / 30)
    ms = (time.perf_counter() - t0) / len(poses) * 1e3
    print(f"render {ms:.2f} ms/frame")
    assert ms < 25  # ~4 ms measured alone; slack for a shared machine


def test_needs_extrinsics(robot):
    cam = default_camera(robot)
    with pytest.raises(InputError, match="base2camera"):
        SceneRenderer(Camera(cam.camera_matrix, cam.dist_coeffs, 1280, 720), robot)


def test_planar_pose_agrees_with_the_kinematics_module(robot):
    from tdcr.calib.kinematics import transform_from_arc

    for kappa in (-6.0, 0.0, 4.0):
        mk, fr = planar_cc_pose(robot, kappa, n_points=8)
        s = np.linspace(0, robot.length, 8)
        T = np.asarray(transform_from_arc(np.full(8, kappa), np.zeros(8), s))
        np.testing.assert_allclose(fr, T, atol=1e-12)


def test_second_camera_gives_3d_by_triangulation(robot):
    from tdcr.control.eyes import marker_specs
    from tdcr.tracking.camera import triangulate
    from tdcr.tracking.markers import MarkerTracker

    cams = [default_camera(robot), default_camera(robot, azimuth_deg=40.0)]
    mk, fr = planar_cc_pose(robot, 5.0)
    uvs = []
    for k, cam in enumerate(cams):
        img, truth, _ = SceneRenderer(cam, robot, seed=30 + k, occlusion_rate=0.0).render(mk, fr, 0.0)
        det = MarkerTracker(marker_specs(robot, cam)).detect(img, {n: truth[n] for n in truth})
        uvs.append([det[n].uv for n in mk])
    X = triangulate(cams, np.array(uvs))
    err = np.linalg.norm(X - np.array(list(mk.values())), axis=1)
    print(f"two-camera 3D marker error: RMS {np.sqrt(np.mean(err ** 2)) * 1e3:.4f} mm")
    assert np.sqrt(np.mean(err ** 2)) < 1e-4
