"""The run loop as a pipeline: its sinks agree with each other, its profile with the process, its eyes take tuples."""

import numpy as np
import pytest
from tdcr.calib.robot import builtin_robot
from tdcr.control.recording import read_csv_table, read_recording

ROBOT = builtin_robot()
FPS = 15.0


def _run(folder, *, video=True, n_cameras=1):
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.controllers import Limits, OpenLoop
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs import RigOptions, open_rig
    from tdcr.control.run import run_trajectory
    from tdcr.control.trajectories import seed_bend
    rig = open_rig("virtual", ROBOT, RigOptions(n_cameras=n_cameras, fps=FPS))
    cams = rig.true_cameras
    traj = seed_bend(ROBOT, kappa_max=1.5, n_samples=4, duration=4.0)
    ctrl = OpenLoop(CalibratedModel.nominal(ROBOT), Limits.from_robot(ROBOT), 1 / FPS)
    return run_trajectory("run", rig, make_eyes(cams, ROBOT), ctrl, traj, folder, cameras=cams, video=video,
                          codec="JPEG", progress=False)


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    folder = tmp_path_factory.mktemp("run") / "run"
    return _run(folder), folder


def test_every_sink_holds_the_same_frames(recorded):
    """The result's buffers, track.csv, the recording's tables and the video: one frame each, the same values."""
    from tdcr.tracking.video import VideoReader
    run, folder = recorded
    n = len(run.t_s)
    assert n == run.summary["frames"] and n > 0
    cols, track, _ = read_csv_table(folder / "track.csv")
    rec = read_recording(folder)
    # numbers are written as repr(float): read back bit for bit
    np.testing.assert_array_equal(track[:, cols.index("t_s")], run.t_s)
    np.testing.assert_array_equal(track[:, [cols.index(f"tip_filt_{a}_m") for a in "xyz"]], run.tip_vision)
    np.testing.assert_array_equal(track[:, cols.index("accepted")] > 0.5, run.tracking_ok)
    np.testing.assert_array_equal(track[:, [cols.index(f"target_{a}_m") for a in "xyz"]], run.target)
    np.testing.assert_array_equal(rec.column("frames", "t_s"), run.t_s)
    np.testing.assert_array_equal(np.stack([rec.column("actuators", f"q_enc_{i}") for i in range(ROBOT.n_tendons)],
                                           1), run.q_enc)
    np.testing.assert_array_equal(np.stack([rec.column("truth", f"tip_{a}") for a in "xyz"], 1), run.tip_true)
    assert len(list(VideoReader(folder / rec.meta["videos"][0]))) == n
    assert rec.meta["complete"] and rec.meta["n_frames"] == n


def test_recording_the_video_does_not_change_the_run(recorded, tmp_path):
    """The video sink only watches: without it, every per-frame figure is the same bit for bit."""
    run, _ = recorded
    bare = _run(tmp_path / "bare", video=False)
    for k in ("t_s", "target", "tip_vision", "tip_std", "tip_true", "q_cmd", "q_enc", "tracking_ok"):
        np.testing.assert_array_equal(getattr(bare, k), getattr(run, k), err_msg=k)
    assert not list((tmp_path / "bare").glob("video_*"))


def test_the_profile_accounts_for_the_run_and_no_more_cpu_than_the_process_spent(recorded):
    """Every stage is there; the stages' CPU (main thread and encoder threads) is within the process's."""
    from tdcr.control.profile import STAGES
    run, folder = recorded
    p = run.profile
    assert p == run.summary["profile"] and p["frames"] == len(run.t_s)
    st = p["stages"]
    assert set(STAGES) <= set(st)
    # the parts that did work report it: rendering, the plant, detection, the filter, encoding, the tables
    for k in ("render", "plant", "track", "filter", "encode", "write", "control"):
        assert st[k]["cpu_ms_per_frame"] > 0, k
    assert st["viewer"]["cpu_ms_per_frame"] == 0          # no viewer in this run
    cpu = sum(v["cpu_ms_per_frame"] for v in st.values())
    assert cpu <= p["total"]["cpu_ms_per_frame"] * (1 + 1e-9)
    import json
    assert json.loads((folder / "recording.json").read_text())["summary"]["profile"]["frames"] == p["frames"]


def test_eyes_take_a_tuple_of_frames_whatever_the_camera_count():
    """One camera or two: a tuple of images; a bare image or the wrong count is an InputError."""
    from tdcr.control.eyes import Eyes, make_eyes
    from tdcr.control.rigs.virtual import virtual_cameras
    from tdcr.tracking.exceptions import InputError
    cams = virtual_cameras(ROBOT, 2)
    img = np.zeros((cams[0].height, cams[0].width, 3), np.uint8)
    one, two = make_eyes(cams[:1], ROBOT), make_eyes(cams, ROBOT)
    assert isinstance(one, Eyes) and isinstance(two, Eyes)
    assert (one.n_cameras, two.n_cameras) == (1, 2)
    with pytest.raises(InputError, match="tuple of frames"):
        one.step(img, 0.0)
    with pytest.raises(InputError, match="expected 2 image"):
        two.step((img,), 0.0)
    r = one.step((img,), 0.0)
    assert not r.flags.accepted and np.all(np.isnan(r.markers_base))   # a black frame shows no marker


def _excitation_run(folder, settle):
    from tdcr.control.controllers import ExcitationPlayback, Limits
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs import RigOptions, open_rig
    from tdcr.control.run import run_trajectory
    from tdcr.control.trajectories import excitation_trajectory, settling_holds
    rig = open_rig("virtual", ROBOT, RigOptions(n_cameras=1, fps=FPS))
    cams = rig.true_cameras
    traj = settling_holds(excitation_trajectory(ROBOT, 12, 1.2, bend_fraction=0.25), ROBOT.actuators.speed,
                          min_hold_s=1.2, settle_s=2.0)
    ctrl = ExcitationPlayback(traj, ROBOT, Limits.from_robot(ROBOT), 1 / FPS)
    return run_trajectory("exc", rig, make_eyes(cams, ROBOT, min_update_quality=0.5), ctrl, traj, folder,
                          cameras=cams, video=False, progress=False, settle=settle)


def test_holds_that_end_when_the_actuators_settle_give_the_same_samples_in_less_robot_time(tmp_path):
    """The same (q, tip) pairs as holds of the planned length, to encoder counts and microns, in fewer frames.

    Holds 2 s longer than the travel (the session plans 0.8 s, about 0.45 s after the encoders stop, where
    ending them saves little)."""
    from tdcr.control.run import SettledHolds, recorded_pairs, settled_pairs
    full = _excitation_run(tmp_path / "full", None)
    fast = _excitation_run(tmp_path / "fast", SettledHolds())
    assert full.fault is None and fast.fault is None
    # a planned run's last hold is not a whole number of frames (1.6 periods past its last frame with a floor
    # on the frame count): the run's frames still reach its end, and it is scored
    assert (full.traj.duration + float(np.median(np.diff(full.traj.t_s)))) * FPS % 1 > 0.25
    assert full.summary["samples_unfinished"] == 0
    assert len(fast.t_s) < 0.9 * len(full.t_s)
    # each hold but the last ended once every encoder had been still for still_s (0.5 s); the last one, as
    # settling_holds plans it, is a median hold and ends with the trajectory (its actuators may still move)
    assert np.all(np.diff(fast.traj.t_s) > 0) and fast.t_end <= fast.t_s[-1] + 1.5 / FPS
    for t1 in fast.traj.t_s[1:]:
        sel = (fast.t_s >= t1 - 0.5 + 0.5 / FPS) & (fast.t_s < t1)
        assert np.ptp(fast.q_enc[sel], axis=0).max() <= 3e-5, t1
    q0, p0, d0 = settled_pairs(full, return_direction=True)
    q1, p1, d1 = settled_pairs(fast, return_direction=True)
    assert len(q1) == len(q0) == len(full.traj.t_s)
    # every settled hold (the last is still moving in both runs, see above)
    np.testing.assert_allclose(q1[:-1], q0[:-1], atol=4e-5)        # two encoder counts
    np.testing.assert_allclose(p1[:-1], p0[:-1], atol=5e-5)        # 0.05 mm: the settled robot is where it was
    np.testing.assert_array_equal(d1, d0)
    # the recording keeps the as-run holds: the pairs read back from disk are the same
    q2, p2, _ = recorded_pairs(tmp_path / "fast")
    np.testing.assert_allclose(q2, q1, atol=1e-12)
    np.testing.assert_allclose(p2, p1, atol=1e-12)
    # and it is scored as the live run scored it: every hold finished (the last one ended when it settled)
    from tdcr.control.compare import load_run
    back = load_run(tmp_path / "fast").summary()
    assert back["samples_unfinished"] == fast.summary["samples_unfinished"] == 0
    for k in ("rmse_vision_m", "rmse_true_m", "samples_vision"):
        assert back[k] == pytest.approx(fast.summary[k], rel=1e-9), k
