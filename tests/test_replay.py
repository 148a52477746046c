"""tdcr replay end to end: rendered video with known truth -> track.csv + .rrd; occlusion robustness."""

import csv
import json

import numpy as np
import pytest
import rerun as rr
from tdcr.calib.robot import builtin_robot, robot_to_dict
from tdcr.control.cli import main
from tdcr.control.eyes import FrameTracker
from tdcr.control.sim.render import SceneRenderer, planar_cc_pose
from tdcr.tracking.camera import default_camera, save_camera
from tdcr.tracking.video import CODECS, DEFAULT_CODEC, VideoWriter


def kappa_of(t):
    # tip speed up to ~0.04 m/s, the bound the actuators (5.7 mm/s) allow
    return 6.0 * np.sin(2 * np.pi * t / 24.0) + 1.0


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


@pytest.fixture(scope="module")
def rendered(tmp_path_factory, robot):
    """60 frames of the default rig camera written with the default (recording) codec."""
    d = tmp_path_factory.mktemp("replay")
    cam = default_camera(robot)
    r = SceneRenderer(cam, robot, seed=11, occlusion_rate=0.0)
    video = d / ("video" + CODECS[DEFAULT_CODEC][1])
    truth = []
    with VideoWriter(video, 30, cam.size, DEFAULT_CODEC) as w:
        for i in range(60):
            mk, fr = planar_cc_pose(robot, kappa_of(i / 30))
            img, _, _ = r.render(mk, fr, i / 30)
            w.write(img)
            truth.append(mk["tip"])
    save_camera(cam, d / "cam.yaml")
    with (d / "frames.csv").open("w") as f:
        f.write("frame,t_s\n" + "".join(f"{i},{i / 30 + 100:.6f}\n" for i in range(60)))
    return d, video, np.array(truth), cam


def _read(path):
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))
    return rows, (lambda key: np.array([float(r[key]) for r in rows]))


def test_replay_plain_video_writes_track_and_rrd(rendered, robot):
    """Acceptance 1 (tip part) on the recording codec, and the .rrd read back."""
    d, video, truth, cam = rendered
    out = d / "out"
    assert main(["replay", str(video), "--camera", str(d / "cam.yaml"), "--robot", "mosqueda2018",
                 "--out", str(out), "--image-every", "20"]) == 0
    rows, col = _read(out / "track.csv")
    assert len(rows) == 60
    for key in ("frame", "t_s", "disk1_u0_px", "disk1_v0_px", "tip_x_m", "tip_y_m", "tip_z_m", "tip_filt_x_m",
                "tip_filt_sx_m", "tip_smooth_x_m", "coasting", "gated", "lost"):
        assert key in rows[0]
    tip = np.stack([col("tip_filt_x_m"), col("tip_filt_y_m"), col("tip_filt_z_m")], 1)
    sm = np.stack([col("tip_smooth_x_m"), col("tip_smooth_y_m"), col("tip_smooth_z_m")], 1)
    err = np.linalg.norm(tip - truth, axis=1)[10:]
    rms, rms_s = np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean(np.linalg.norm(sm - truth, axis=1)[10:] ** 2))
    print(f"{DEFAULT_CODEC}: filtered tip RMS {rms * 1e3:.4f} mm, smoothed {rms_s * 1e3:.4f} mm")
    assert rms <= 1e-4
    assert col("coasting").sum() == 0
    # the rerun file holds the same filtered tip
    chunks = [c for c in rr.chunk.RrdReader(out / "replay.rrd").store().stream() if str(c.entity_path) == "/tip/x_mm"]
    batch = chunks[0].to_record_batch()
    names = batch.schema.names
    frames = np.array(batch.column(names.index("frame")).to_pylist())
    vals = np.array([v[0] for v in batch.column(names.index("Scalars:scalars")).to_pylist()])
    np.testing.assert_array_equal(frames, np.arange(60))
    np.testing.assert_allclose(vals, col("tip_filt_x_m") * 1e3, rtol=1e-6, atol=1e-9)
    images = [c for c in rr.chunk.RrdReader(out / "replay.rrd").store().stream() if str(c.entity_path) == "/video/frame"]
    assert sum(c.num_rows for c in images) == 3  # --image-every 20 reached the logger


def test_replay_flags_reach_the_code(rendered):
    d, video, _, _ = rendered
    out = d / "out2"
    assert main(["replay", str(video), "--camera", str(d / "cam.yaml"), "--robot", "mosqueda2018",
                 "--out", str(out), "--max-frames", "7", "--no-rrd", "--frames-csv", str(d / "frames.csv")]) == 0
    rows, col = _read(out / "track.csv")
    assert len(rows) == 7 and not (out / "replay.rrd").exists()
    np.testing.assert_allclose(col("t_s"), 100 + np.arange(7) / 30, atol=1e-6)


def test_replay_recording_folder_needs_no_other_argument(rendered, robot):
    d, video, _, cam = rendered
    rec = d / "rec"
    rec.mkdir()
    (rec / video.name).symlink_to(video)
    (rec / "frames.csv").write_text((d / "frames.csv").read_text())
    (rec / "recording.json").write_text(json.dumps({"format_version": 1,
        "camera": {"camera_matrix": cam.camera_matrix.tolist(), "dist_coeffs": cam.dist_coeffs.tolist(),
                   "width": cam.width, "height": cam.height, "base2camera": cam.base2camera.tolist()},
        "robot": robot_to_dict(robot)}))
    assert main(["replay", str(rec), "--max-frames", "5", "--no-rrd"]) == 0
    rows, col = _read(rec / "replay" / "track.csv")  # beside, never over, the run's own track.csv
    assert len(rows) == 5 and col("t_s")[0] == 100.0


def test_replay_user_errors_exit_2(rendered, tmp_path, capsys):
    d, video, _, _ = rendered
    assert main(["replay", str(video), "--robot", "mosqueda2018"]) == 2
    assert "--camera" in capsys.readouterr().err
    assert main(["replay", str(tmp_path / "nope.avi"), "--camera", str(d / "cam.yaml"), "--robot",
                 "mosqueda2018"]) == 2
    assert "nope.avi: no such recording folder or video" in capsys.readouterr().err


def test_occlusions_no_false_lock_on_and_3_sigma_or_flagged(robot):
    """Acceptance 2: 10 % random occluded frames and two runs of 15 lost frames."""
    cam = default_camera(robot)
    r = SceneRenderer(cam, robot, seed=12, occlusion_rate=0.0)
    ft = FrameTracker(cam, robot)
    rng = np.random.default_rng(12)
    n = 240
    occluded = set(rng.choice(np.arange(20, n), n // 10, replace=False).tolist())
    occluded |= set(range(80, 95)) | set(range(170, 185))
    bad, coast_inside, coast_n, lock_on = [], 0, 0, 0
    for i in range(n):
        t = i / 30
        mk, fr = planar_cc_pose(robot, kappa_of(t))
        img, truth_px, occ = r.render(mk, fr, t, occlude=["tip"] if i in occluded else ())
        res = ft.step((img,), t)
        det = res.detections["tip"]
        if i in occluded and det.ok:
            lock_on += 1
        if i == 0:
            continue
        inside = np.all(np.abs(res.tip - mk["tip"]) <= 3 * res.tip_std)
        if res.flags.coasting or res.flags.lost:
            coast_n += 1
            coast_inside += inside
        elif not inside:
            bad.append(i)
    print(f"occluded frames {len(occluded)}, false lock-ons {lock_on}, unflagged outside 3 sigma {len(bad)}, "
          f"coasting frames inside 3 sigma {coast_inside}/{coast_n}")
    assert lock_on == 0
    assert not bad
    assert coast_n >= len(occluded)


def test_sigma_px_flag_reaches_the_filter(rendered):
    d, video, _, _ = rendered
    stds = []
    for sigma in ("0.05", "0.5"):
        out = d / f"sig{sigma}"
        assert main(["replay", str(video), "--camera", str(d / "cam.yaml"), "--robot", "mosqueda2018",
                     "--out", str(out), "--max-frames", "10", "--no-rrd", "--sigma-px", sigma,
                     "--plane-std-mm", "0"]) == 0
        _, col = _read(out / "track.csv")
        stds.append(col("tip_filt_sx_m")[-1])
    assert stds[1] > 3 * stds[0]


def test_plane_std_flag_reaches_the_filter(rendered):
    d, video, _, _ = rendered
    stds = []
    for mm in ("0", "5"):
        out = d / f"plane{mm}"
        assert main(["replay", str(video), "--camera", str(d / "cam.yaml"), "--robot", "mosqueda2018",
                     "--out", str(out), "--max-frames", "10", "--no-rrd", "--plane-std-mm", mm]) == 0
        _, col = _read(out / "track.csv")
        stds.append(col("tip_filt_sy_m")[-1])
    assert stds[0] < 1e-4 and stds[1] > 2e-3  # the depth (y) uncertainty is the plane's


def test_two_cameras_track_the_tip_in_3d(robot):
    from tdcr.control.eyes import MultiCameraTracker

    cams = [default_camera(robot), default_camera(robot, azimuth_deg=40.0)]
    rs = [SceneRenderer(c, robot, seed=40 + k, occlusion_rate=0.0) for k, c in enumerate(cams)]
    mt = MultiCameraTracker(cams, robot)
    errs = []
    for i in range(25):
        t = i / 30
        mk, fr = planar_cc_pose(robot, kappa_of(t))
        res = mt.step([r.render(mk, fr, t)[0] for r in rs], t)
        assert res.flags.accepted
        errs.append(res.tip - mk["tip"])
        assert np.nanmax(np.abs(res.markers_base - np.array([mk[n] for n in mt.names]))) < 2e-4
    e = np.linalg.norm(np.array(errs)[10:], axis=1)
    print(f"two cameras: filtered 3D tip RMS {np.sqrt(np.mean(e ** 2)) * 1e3:.4f} mm")
    assert np.sqrt(np.mean(e ** 2)) < 1e-4


@pytest.mark.slow
def test_virtual_rig_recording_replays_with_no_other_argument(tmp_path, robot):
    """End to end with the rig: VirtualRig + SceneRenderer -> recording (default codec) -> tdcr replay FOLDER."""
    from tdcr.control.recording import RecordingWriter, read_recording
    from tdcr.control.rigs.virtual import VirtualRig, run_open_loop
    from tdcr.control.trajectories import seed_bend

    cam = default_camera(robot)
    renderer = SceneRenderer(cam, robot, seed=0)  # default occlusion rate: on, low
    rig = VirtualRig(robot, seed=0, fps=30.0, renderer=renderer.render, camera=cam)
    video = VideoWriter(tmp_path / ("video" + CODECS[DEFAULT_CODEC][1]), 30.0, cam.size, DEFAULT_CODEC, threaded=True)
    w = RecordingWriter(tmp_path, rig.meta(), robot.n_tendons, [m.name for m in robot.markers], truth=True,
                        video_writer=video)
    run_open_loop(rig, seed_bend(robot), w, duration=4.0)
    w.close()
    assert main(["replay", str(tmp_path), "--image-every", "0"]) == 0
    rows, col = _read(tmp_path / "replay" / "track.csv")
    rec = read_recording(tmp_path)
    truth = np.stack([rec.column("truth", k) for k in ("tip_x", "tip_y", "tip_z")], 1)
    assert len(rows) == len(truth)
    tip = np.stack([col("tip_filt_x_m"), col("tip_filt_y_m"), col("tip_filt_z_m")], 1)
    sd = np.stack([col("tip_filt_sx_m"), col("tip_filt_sy_m"), col("tip_filt_sz_m")], 1)
    flagged = (col("coasting") > 0) | (col("lost") > 0)
    ok = ~flagged
    ok[:10] = False
    # the rig's drawn parameters (pattern twist, base tilt) bend the robot out of
    # its nominal plane: one camera cannot see that depth, so compare the true tip
    # with the measured ray (the image pipeline's error) and check the filter's
    # sigma covers the rest
    from tdcr.tracking.camera import camera_center
    meas = np.stack([col("tip_x_m"), col("tip_y_m"), col("tip_z_m")], 1)
    ray = meas - camera_center(cam)
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    off = truth - camera_center(cam)
    ray_err = np.linalg.norm(off - np.sum(off * ray, axis=1, keepdims=True) * ray, axis=1)
    err = np.linalg.norm(tip - truth, axis=1)
    rms_ray = np.sqrt(np.mean(ray_err[ok] ** 2))
    print(f"virtual rig -> {DEFAULT_CODEC} recording -> replay: distance of the true tip from the measured ray "
          f"RMS {rms_ray * 1e3:.4f} mm; filtered tip RMS {np.sqrt(np.mean(err[ok] ** 2)) * 1e3:.3f} mm with the tip "
          f"{np.abs(truth[:, 1] + 0.041).min() * 1e3:.1f}-{np.abs(truth[:, 1] + 0.041).max() * 1e3:.1f} mm off the "
          f"plane; {flagged.sum()} frames flagged")
    assert rms_ray < 1e-4
    assert np.all(np.abs(tip - truth)[ok] <= 3 * sd[ok])


def test_truth_error_matches_frames_by_time_and_skips_what_it_cannot_match(tmp_path):
    """A replay 1 mm off the truth along x: 1 mm RMS; a NaN frame and a frame with no truth near it are left out."""
    from tdcr.control.replay import truth_error
    t = np.arange(20) / 15.0
    tip = np.stack([0.01 * np.sin(t), 0.002 * t, 0.2 + 0.0 * t], 1)
    rows = ["t_s,tip_x,tip_y,tip_z"] + [",".join(repr(float(v)) for v in (a, *p)) for a, p in zip(t, tip)]
    (tmp_path / "truth.csv").write_text("\n".join(rows) + "\n")
    rep_t = t + 0.2 / 15.0                      # the replay's clock a fifth of a frame off: still the same frames
    rep_t[-1] += 2.0 / 15.0                     # past the truth's end: no truth row within half a period
    rep = tip + [1e-3, 0.0, 0.0]
    rep[3] = np.nan                             # the filter had no tip yet
    smooth = tip + [0.0, 0.0, 2e-3]
    head = "t_s,tip_filt_x_m,tip_filt_y_m,tip_filt_z_m,tip_smooth_x_m,tip_smooth_y_m,tip_smooth_z_m"
    lines = [head] + [",".join(repr(float(v)) for v in (a, *p, *q)) for a, p, q in zip(rep_t, rep, smooth)]
    (tmp_path / "track.csv").write_text("\n".join(lines) + "\n")
    e = truth_error(tmp_path / "track.csv", tmp_path / "truth.csv")
    assert e["frames"] == 18
    assert e["filtered_rmse_m"] == pytest.approx(1e-3, rel=1e-9)
    # frame 3's smoothed tip is there, so it counts; the last frame still has no truth
    assert e["smoothed_rmse_m"] == pytest.approx(2e-3, rel=1e-9)
