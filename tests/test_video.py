"""Video I/O: lossless round trip, timestamps, clear errors, the recording codec's accuracy cost."""

import numpy as np
import pytest
from tdcr.calib.robot import builtin_robot
from tdcr.control.eyes import marker_specs
from tdcr.control.sim.render import SceneRenderer, planar_cc_pose
from tdcr.tracking.camera import default_camera
from tdcr.tracking.exceptions import FileFormatError, InputError
from tdcr.tracking.markers import MarkerTracker
from tdcr.tracking.video import CODECS, DEFAULT_CODEC, VideoReader, VideoWriter


def _noise_frames(n, w=160, h=96, seed=0):
    return [np.random.default_rng(seed + i).integers(0, 256, (h, w, 3), dtype=np.uint8) for i in range(n)]


def test_ffv1_is_lossless_and_timestamps_come_from_the_container(tmp_path):
    frames = _noise_frames(5)
    p = tmp_path / "v.mkv"
    with VideoWriter(p, 25, (160, 96), "FFV1") as w:
        for f in frames:
            w.write(f)
    got = list(VideoReader(p))
    assert [g[0] for g in got] == list(range(5))
    for (_, _, g), f in zip(got, frames):
        np.testing.assert_array_equal(g, f)
    np.testing.assert_allclose([g[1] for g in got], np.arange(5) / 25, atol=1e-3)


def test_timestamps_from_frames_csv(tmp_path):
    p = tmp_path / "v.avi"
    with VideoWriter(p, 30, (160, 96), "MJPG") as w:
        for f in _noise_frames(4):
            w.write(f)
    csv = tmp_path / "frames.csv"
    csv.write_text("frame,t_s\n0,1.5\n1,1.54\n2,1.57\n3,1.6\n")
    assert [t for _, t, _ in VideoReader(p, csv)] == [1.5, 1.54, 1.57, 1.6]
    csv.write_text("frame,time\n0,1\n")
    with pytest.raises(FileFormatError, match="frame,t_s"):
        VideoReader(p, csv)


def test_missing_and_corrupt_videos_raise_file_format_error(tmp_path):
    with pytest.raises(FileFormatError, match="no such video"):
        VideoReader(tmp_path / "missing.mp4")
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"RIFF" + bytes(np.random.default_rng(0).integers(0, 256, 5000, dtype=np.uint8)))
    with pytest.raises(FileFormatError, match="bad.avi"):
        VideoReader(bad)


def test_writer_checks_codec_extension_and_frame_shape(tmp_path):
    with pytest.raises(InputError, match="unknown codec"):
        VideoWriter(tmp_path / "v.avi", 30, (160, 96), "H264")
    with pytest.raises(InputError, match=".mkv"):
        VideoWriter(tmp_path / "v.avi", 30, (160, 96), "FFV1")
    with pytest.raises(FileFormatError, match="does not exist"):
        VideoWriter(tmp_path / "no" / "v.avi", 30, (160, 96), "MJPG")
    with VideoWriter(tmp_path / "v.avi", 30, (160, 96), "MJPG") as w, pytest.raises(InputError, match="uint8"):
        w.write(np.zeros((96, 160, 3)))


def test_recording_codec_centroid_error(tmp_path):
    """Acceptance 1 (codec part): the figure for the recording codec on rendered 1280x720 frames."""
    robot = builtin_robot()
    cam = default_camera(robot)
    r = SceneRenderer(cam, robot, seed=21, occlusion_rate=0.0)
    p = tmp_path / ("v" + CODECS[DEFAULT_CODEC][1])
    truths = []
    with VideoWriter(p, 30, cam.size, DEFAULT_CODEC) as w:
        for k, kappa in enumerate(np.linspace(-6, 6, 6)):
            img, truth, _ = r.render(*planar_cc_pose(robot, kappa), k / 30)
            w.write(img)
            truths.append(truth)
    tracker = MarkerTracker(marker_specs(robot, cam))
    errs = []
    for (_i, _, frame), truth in zip(VideoReader(p), truths):
        det = tracker.detect(frame, {n: truth[n] for n in truth})
        errs += [np.hypot(*(det[n].uv - truth[n])) for n in truth]
    rms = float(np.sqrt(np.mean(np.square(errs))))
    print(f"{DEFAULT_CODEC}: centroid RMS {rms:.4f} px, {p.stat().st_size / 6 / 1e3:.0f} kB/frame")
    assert rms < 0.1


def test_prefetch_thread_yields_the_same_frames_and_stops_early(tmp_path):
    frames = _noise_frames(6, seed=3)
    p = tmp_path / "v.mkv"
    with VideoWriter(p, 30, (160, 96), "FFV1") as w:
        for f in frames:
            w.write(f)
    got = list(VideoReader(p, prefetch=2))
    assert len(got) == 6
    for (_, _, g), f in zip(got, frames):
        np.testing.assert_array_equal(g, f)
    for i, _, _ in VideoReader(p, prefetch=2):  # leaving early must not hang
        if i == 1:
            break


def test_threaded_writer_writes_the_same_video(tmp_path):
    frames = _noise_frames(5, seed=9)
    for threaded in (False, True):
        p = tmp_path / f"v{int(threaded)}.mkv"
        with VideoWriter(p, 30, (160, 96), "FFV1", threaded=threaded) as w:
            for f in frames:
                w.write(f)
        got = [g for _, _, g in VideoReader(p)]
        assert len(got) == 5
        for g, f in zip(got, frames):
            np.testing.assert_array_equal(g, f)
