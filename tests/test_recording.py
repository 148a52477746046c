"""Recording format: round trip, a run killed halfway stays readable, versions are checked."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from tdcr.calib.robot import builtin_robot, robot_from_dict, robot_to_dict
from tdcr.control.exceptions import FileFormatError, InputError
from tdcr.control.recording import FORMAT_VERSION, RecordingWriter, read_recording
from tdcr.control.rigs.virtual import VirtualRig, run_open_loop
from tdcr.control.trajectories import seed_bend

ROBOT = builtin_robot()


def _record(folder, seed=0, fps=10.0, duration=3.0):
    rig = VirtualRig(ROBOT, seed=seed, fps=fps)
    traj = seed_bend(ROBOT)
    w = RecordingWriter(folder, {**rig.meta(), "trajectory": traj.name, "mode": "open_loop"},
                        ROBOT.n_tendons, [m.name for m in ROBOT.markers], truth=True)
    samples = run_open_loop(rig, traj, w, duration=duration)
    w.close()
    return samples


def test_round_trip_is_exact(tmp_path):
    samples = _record(tmp_path)
    rec = read_recording(tmp_path)
    assert rec.complete and rec.meta["format_version"] == FORMAT_VERSION
    assert rec.meta["n_frames"] == len(samples)
    assert rec.meta["robot"] == robot_to_dict(ROBOT)
    back = robot_from_dict(rec.meta["robot"])        # degrees -> radians may move an angle by 1 ulp
    np.testing.assert_allclose(back.segments[0].tendon_angles, ROBOT.segments[0].tendon_angles, rtol=1e-15)
    assert rec.meta["true_params"]["tendon_offsets"] != [s.tendon_offset for s in ROBOT.segments] * 3
    np.testing.assert_array_equal(rec.column("frames", "frame"), np.arange(len(samples)))
    tip = np.array([s.truth["tip"] for s in samples])
    got = np.stack([rec.column("truth", f"tip_{a}") for a in "xyz"], -1)
    assert np.array_equal(got, tip)                          # repr(float) reads back bit-exactly
    tipm = np.stack([rec.column("truth", f"marker_tip_{a}") for a in "xyz"], -1)
    assert np.array_equal(tipm, np.array([s.truth["markers"]["tip"] for s in samples]))
    enc = np.stack([rec.column("actuators", f"q_enc_{i}") for i in range(3)], -1)
    assert np.array_equal(enc, np.array([s.q_enc for s in samples]))
    assert rec.tables["targets"][1].shape == (len(samples), 4)


def test_run_killed_halfway_leaves_a_readable_recording(tmp_path):
    """SIGKILL a recording subprocess mid-run: every table reads, up to its last complete row."""
    out = tmp_path / "rec"
    script = textwrap.dedent(f"""
        from tdcr.calib.robot import builtin_robot
        from tdcr.control.recording import RecordingWriter
        from tdcr.control.trajectories import seed_bend
        from tdcr.control.rigs.virtual import VirtualRig, run_open_loop
        robot = builtin_robot()
        rig = VirtualRig(robot, seed=0, fps=30.0)
        w = RecordingWriter({str(out)!r}, rig.meta(), robot.n_tendons, [m.name for m in robot.markers], truth=True)
        run_open_loop(rig, seed_bend(robot), w)       # 162 s simulated: far longer than we wait
        w.close()
    """)
    proc = subprocess.Popen([sys.executable, "-c", script])
    try:
        deadline = time.monotonic() + 60
        truth = out / "truth.csv"
        while time.monotonic() < deadline:
            if truth.exists() and truth.read_bytes().count(b"\n") > 60:
                break
            assert proc.poll() is None, "the writer ended before it could be killed"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    rec = read_recording(out)
    assert not rec.complete
    rows = {name: data.shape[0] for name, (cols, data) in rec.tables.items()}
    assert set(rows) == {"frames", "actuators", "targets", "truth"}
    assert rows["truth"] >= 60
    assert max(rows.values()) - min(rows.values()) <= 1      # killed between two tables of one frame at most
    t = rec.column("truth", "t_s")
    np.testing.assert_allclose(np.diff(t), 1 / 30.0, rtol=1e-9)
    assert np.all(np.isfinite(rec.tables["truth"][1]))


def test_an_existing_recording_is_not_overwritten_by_accident(tmp_path):
    _record(tmp_path, duration=0.5)
    before = (tmp_path / "truth.csv").read_bytes()
    with pytest.raises(InputError, match="already holds a recording"):
        RecordingWriter(tmp_path, {"rig": "virtual"}, 3)
    assert (tmp_path / "truth.csv").read_bytes() == before
    RecordingWriter(tmp_path, {"rig": "virtual"}, 3, overwrite=True).close()
    assert not (tmp_path / "truth.csv").exists()            # no stale table of the earlier run
    assert read_recording(tmp_path).tables["frames"][1].shape == (0, 2)


def test_truncated_last_row_is_dropped(tmp_path):
    _record(tmp_path, duration=1.0)
    p = tmp_path / "truth.csv"
    text = p.read_text()
    p.write_text(text[:-25])                                 # cut into the last row
    rec = read_recording(tmp_path)
    assert rec.truncated["truth"] and not rec.truncated["frames"]
    assert rec.tables["truth"][1].shape[0] == rec.tables["frames"][1].shape[0] - 1


def test_newer_format_version_is_refused_naming_file_and_field(tmp_path):
    _record(tmp_path, duration=0.5)
    j = tmp_path / "recording.json"
    meta = json.loads(j.read_text())
    meta["format_version"] = FORMAT_VERSION + 1
    j.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match=r"recording\.json: format_version: version 2 is newer") as e:
        read_recording(tmp_path)
    assert e.value.field == "format_version"
    del meta["format_version"]
    j.write_text(json.dumps(meta))
    with pytest.raises(FileFormatError, match="format_version"):
        read_recording(tmp_path)


def test_corrupt_row_names_the_line(tmp_path):
    _record(tmp_path, duration=0.5)
    p = tmp_path / "actuators.csv"
    lines = p.read_text().split("\n")
    lines[2] = lines[2].replace(",", ";", 1)
    p.write_text("\n".join(lines))
    with pytest.raises(FileFormatError, match=r"actuators\.csv:3"):
        read_recording(tmp_path)


def test_add_frame_reaches_the_video_writer_and_is_a_no_op_without_one(tmp_path):
    class NpyVideo:
        """A minimal real writer: one .npy file per frame."""
        def __init__(self, folder):
            self.folder, self.n, self.closed = folder, 0, False
            folder.mkdir()

        def write(self, image):
            np.save(self.folder / f"{self.n:05d}.npy", image)
            self.n += 1

        def close(self):
            self.closed = True

    video = NpyVideo(tmp_path / "video")
    w = RecordingWriter(tmp_path, {"rig": "virtual"}, 3, video_writer=video)
    img = np.full((4, 5, 3), 7, np.uint8)
    w.add_frame(img)
    w.add_frame(None)
    w.close()
    assert video.n == 1 and video.closed
    assert np.array_equal(np.load(tmp_path / "video" / "00000.npy"), img)
    w2 = RecordingWriter(tmp_path / "b", {"rig": "virtual"}, 3)
    w2.add_frame(img)                                        # no writer: nothing happens, nothing written
    w2.close()
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["actuators.csv", "frames.csv", "recording.json",
                                                                  "targets.csv"]
