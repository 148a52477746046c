"""The run loop's speed: where a run's time goes, and what the video encoder's settings cost and buy.

Rows:

- encoder settings: one two-camera virtual-rig run (the session's rig: 15
  frames/s, seed 0, the quick seed trajectory, open loop) recorded with each
  candidate x264 setting at once (threaded writers, one per camera and
  setting); per setting the encoder's CPU per camera frame (its own threads),
  the bytes per frame, and the tip RMS vs the rig's truth when each recording
  is replayed (``replay_video``, triangulated with the rig's true cameras; the
  filter's first 10 frames left out). Ratios against the setting before
  this benchmark (``veryfast`` with its own searches), measured in the same run;
  the second row is the codec's setting now.
- run profile: ``run_trajectory`` over the same trajectory with the H264 video
  of a session's test run, the per-frame CPU and wall time of each stage
  (:mod:`tdcr.control.profile`), and the run's total against the same run
  without video (ratio: what recording costs).

    python benchmarks/run.py --only runloop [--quick]
"""

from __future__ import annotations

import csv
import logging
import shutil
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

import numpy as np
from tdcr.calib.robot import builtin_robot
from tdcr.tracking.video import CODECS, VideoWriter

_TODAY = "aq-mode=0:chroma-qp-offset=-12:bframes=0"
_FAST = "me=dia:subme=0:weightp=0:rc-lookahead=5"

#: x264 settings measured: name -> options over the codec's own (the first is the baseline: the setting before
#: this benchmark, veryfast with its own searches; the second the codec's setting now)
SETTINGS = {
    "veryfast": {"x264-params": _TODAY},
    "veryfast " + _FAST.replace(":", " "): {"x264-params": f"{_TODAY}:{_FAST}"},
    "veryfast me=dia subme=1 weightp=0 rc-lookahead=5": {"x264-params": _TODAY + ":me=dia:subme=1:weightp=0:"
                                                                           "rc-lookahead=5"},
    "veryfast me=dia subme=1": {"x264-params": _TODAY + ":me=dia:subme=1"},
    "veryfast rc-lookahead=5": {"x264-params": _TODAY + ":rc-lookahead=5"},
    "superfast, mb-tree": {"preset": "superfast", "x264-params": _TODAY + ":mbtree=1:rc-lookahead=10"},
    "ultrafast": {"preset": "ultrafast", "x264-params": _TODAY},
}


def _row(figure, value, unit, baseline=None):
    return {"figure": figure, "value": value, "unit": unit, "baseline": baseline,
            "ratio": None if baseline in (None, 0) else value / baseline}


def _quiet_actuators():
    """The held samples make the actuators ramp at their speed limit: expected warnings, not figures."""
    log = logging.getLogger("tdcr.control.sim.actuators")
    level = log.level
    log.setLevel(logging.ERROR)
    return log, level


def _track_tips(path) -> np.ndarray:
    with open(path, newline="", encoding="utf-8") as f:
        rows = list(csv.reader(f))
    cols = [rows[0].index(f"tip_filt_{a}_m") for a in "xyz"]
    return np.array([[float(r[j]) for j in cols] for r in rows[1:]])


def encoder_rows(tmp: Path, n_frames: int) -> list[dict]:
    """Record one rig run with every setting of :data:`SETTINGS`; encode CPU, size and replayed tip error of each."""
    from tdcr.control.replay import replay_video
    from tdcr.control.rigs import RigOptions
    from tdcr.control.rigs.virtual import open_virtual_rig
    from tdcr.control.trajectories import load_test_trajectory, quick_trajectory
    robot = builtin_robot()
    rig = open_virtual_rig(robot, RigOptions(fps=15.0, seed=0, n_cameras=2))
    traj = quick_trajectory(load_test_trajectory("seed", robot), 8)
    folder = tmp / "enc"
    folder.mkdir()
    ext = CODECS["H264"][1]
    writers = {name: [VideoWriter(folder / f"s{j}_cam{k}{ext}", rig.fps, cam.size, "H264", threaded=True,
                                  encoder_options=opts) for k, cam in enumerate(rig.true_cameras)]
               for j, (name, opts) in enumerate(SETTINGS.items())}
    times, tips = [], []
    log, level = _quiet_actuators()
    rig.start()
    try:
        for i in range(n_frames):
            t = i / rig.fps
            rig.command(t, traj.at(t)[1])
            s = rig.read()
            for ws in writers.values():
                for w, f in zip(ws, s.frame):
                    w.write(f)
            times.append(s.t_s)
            tips.append(s.truth["tip"])
    finally:
        log.setLevel(level)
        for ws in writers.values():
            for w in ws:
                w.close()
    frames_csv = folder / "frames.csv"
    frames_csv.write_text("frame,t_s\n" + "".join(f"{i},{t!r}\n" for i, t in enumerate(times)))
    tips = np.array(tips)
    figs = {}
    for j, (name, ws) in enumerate(writers.items()):
        cpu = sum(w.encode_times[0] for w in ws) / (len(ws) * n_frames) * 1e3
        size = sum(w.path.stat().st_size for w in ws) / (len(ws) * n_frames)
        res = replay_video([w.path for w in ws], list(rig.true_cameras), robot, folder / f"replay{j}",
                           frames_csv=frames_csv, rrd=False, progress=False)
        tip = _track_tips(res.track_csv)
        e = np.linalg.norm(tip[10:] - tips[10:len(tip)], axis=1)
        figs[name] = (cpu, size, float(np.sqrt(np.nanmean(e ** 2))) * 1e3)
    base = next(iter(figs.values()))
    out = []
    for name, (cpu, size, rms) in figs.items():
        out.append(_row(f"H264 {name}: encode CPU per camera frame", cpu, "ms", base[0]))
        out.append(_row(f"H264 {name}: size per camera frame", size / 1e3, "kB", base[1] / 1e3))
        out.append(_row(f"H264 {name}: replayed tip RMS vs truth", rms, "mm", base[2]))
    return out


def _run(folder: Path, video: bool, n_frames: int):
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.controllers import Limits, OpenLoop
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs import RigOptions
    from tdcr.control.rigs.virtual import open_virtual_rig
    from tdcr.control.run import run_trajectory
    from tdcr.control.trajectories import load_test_trajectory, quick_trajectory
    robot = builtin_robot()
    rig = open_virtual_rig(robot, RigOptions(fps=15.0, seed=0, n_cameras=2))
    traj = quick_trajectory(load_test_trajectory("seed", robot), 8)
    k = max(2, int(np.searchsorted(traj.t_s, n_frames / rig.fps)))   # the samples that fit in n_frames
    traj = replace(traj, **{f: getattr(traj, f)[:k] for f in ("t_s", "kappa", "phi", "ell", "tip", "q")},
                   common=None if traj.common is None else traj.common[:k])
    cams = list(rig.true_cameras)
    ctrl = OpenLoop(CalibratedModel.nominal(robot, kind="extensible"), Limits.from_robot(robot), 1 / rig.fps)
    log, level = _quiet_actuators()
    try:
        return run_trajectory("bench", rig, make_eyes(cams, robot), ctrl, traj, folder, cameras=cams, video=video,
                              codec="H264", progress=False)
    finally:
        log.setLevel(level)


def profile_rows(tmp: Path, n_frames: int) -> list[dict]:
    """One run with H264 video, one without: per-stage CPU and wall per frame, totals against the video-less run."""
    runs = {v: _run(tmp / f"run_{v}", v, n_frames) for v in (True, False)}
    p, q = runs[True].profile, runs[False].profile
    out = []
    for k, v in p["stages"].items():
        out.append(_row(f"run profile (2 cameras, H264): {k} CPU per frame", v["cpu_ms_per_frame"], "ms"))
        out.append(_row(f"run profile (2 cameras, H264): {k} wall per frame", v["wall_ms_per_frame"], "ms"))
    for key in ("cpu_ms_per_frame", "wall_ms_per_frame"):
        what = key.split("_")[0]
        out.append(_row(f"run total {what} per frame, H264 video vs none", p["total"][key], "ms", q["total"][key]))
    out.append(_row("run frames", p["frames"], "frames"))
    return out


def rows(quick: bool = True) -> list[dict]:
    """Encoder settings and a run's profile (see the module docstring).

    Parameters
    ----------
    quick : bool
        60 frames instead of 120 for the encoder sweep, the first 20 s of the run for the profile.

    Returns
    -------
    list of dict
    """
    tmp = Path(tempfile.mkdtemp(prefix="bench_runloop_"))
    try:
        return encoder_rows(tmp, 60 if quick else 120) + profile_rows(tmp, 300 if quick else 10 ** 6)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    which = sys.argv[1:] or ["encoder", "profile"]
    tmp = Path(tempfile.mkdtemp(prefix="bench_runloop_"))
    try:
        out = (encoder_rows(tmp, 60) if "encoder" in which else []) + \
              (profile_rows(tmp, 300) if "profile" in which else [])
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for row in out:
        ratio = "" if row["ratio"] is None else f"  ratio {row['ratio']:.3f}"
        base = "" if row["baseline"] is None else f"  (baseline {row['baseline']:.4g})"
        print(f"{row['figure']:<64} {row['value']:>10.4f} {row['unit']:<4}{base}{ratio}")
