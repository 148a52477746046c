"""Reliability figures of issue 7, one command::

    python benchmarks/reliability.py            # full: 10,000 fuzz cases, 20 kills, 30 simulated minutes
    python benchmarks/reliability.py --quick    # CI-sized: 500 cases, 3 kills, 1 simulated minute

Parts, one table at the end:

damaged
    The demo session's recordings with one table (track, frames, actuators,
    targets, truth) cut at a seeded random row, mid-row or at a row, then
    ``tdcr compare``'s reading: every sample scored from a hold the data
    completes or reported missing, the run marked incomplete, the table named.

fuzz
    hypothesis feeds mutated and random files to every file reader (robot TOML,
    camera YAML, tip data CSV, trajectory CSV, a recording's recording.json and
    CSVs, compare's tracked run, a calibrated model JSON). Any exception that is
    not a documented user error (tdcr's ``InputError``/``FileFormatError``, both
    ``ValueError``) counts as a failure; the first few are printed.
crash
    A child process runs a closed-loop run on the virtual rig (one rendered
    640x360 camera at 5 fps, JPEG video, recorded by ``run_trajectory``) and is
    SIGKILLed at seeded random times. After each kill: ``read_recording`` reads
    the folder, recording.json is valid JSON, every CSV row on disk equals the
    same row of an unkilled reference run (the rig is deterministic given its
    seed, so a complete row that is missing or different is data lost), and
    ``tdcr replay FOLDER --no-rrd`` exits 0 having tracked every frame up to the
    last complete one.
signals
    ``tdcr session`` (one camera, 5 fps, no video; its test runs in two
    spawned workers) gets SIGTERM, SIGINT, or SIGINT to its process group (a
    terminal's Ctrl-C) once both workers record. Processes of its tree left
    2 s later (0 expected: workers and multiprocessing's resource tracker
    included), report.json (``complete: false``, the steps finished),
    ``tdcr compare`` reads the partial session and marks its runs incomplete,
    the lock is released.
full disk
    A session into a 4 MB tmpfs (below the 16 MiB a session needs): refused
    in one line, exit 2, nothing written; a fit into a full one likewise.
long
    A child process runs a closed-loop (PI) run of the seed's bend stretched to
    30 simulated minutes, one rendered 640x360 camera at 5 fps, tracked live,
    recording written (no video: the encoder is not what is being measured), as
    fast as it goes. Peak RSS (VmHWM) at 5 and 30 simulated minutes and the
    median wall time per frame in the first and last simulated minute.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
FPS = 5.0
SIZE = (640, 360)


# ------------------------------------------------------------------ shared: a small closed-loop run

def _rig_and_eyes(seed: int = 1):
    """A virtual rig with one rendered 640x360 camera, its tracker and the camera."""
    from tdcr.calib.robot import load_robot
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs.virtual import VirtualRig
    from tdcr.tracking.camera import default_camera
    robot = load_robot("mosqueda2018")
    cam = default_camera(robot.length, focal_px=525.0, width=SIZE[0], height=SIZE[1])
    rig = VirtualRig(robot, seed=seed, fps=FPS, cameras=[cam])
    return robot, rig, make_eyes([cam], robot), cam


def _closed_loop(robot):
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.controllers import Limits, make_controller
    return make_controller("pi", CalibratedModel.nominal(robot, kind="extensible"), Limits.from_robot(robot),
                           dt=1 / FPS)


def _short_trajectory(robot):
    from tdcr.control.trajectories import load_test_trajectory, quick_trajectory, with_lead_in
    return with_lead_in(quick_trajectory(load_test_trajectory("seed", robot), 8), 1.0)


def run_small(folder: Path, *, video: bool = True, ready=None):
    """The crash test's child run: closed loop on the short seed bend, recorded into ``folder``.

    Parameters
    ----------
    folder : Path
    video : bool
        Record the JPEG video.
    ready : callable, optional
        Called once the rig is built, just before the run starts.

    Returns
    -------
    RunResult
    """
    from tdcr.control.run import run_trajectory
    robot, rig, eyes, cam = _rig_and_eyes()
    ctrl = _closed_loop(robot)
    traj = _short_trajectory(robot)
    if ready is not None:
        ready()
    return run_trajectory("crash", rig, eyes, ctrl, traj, folder, cameras=[cam], video=video, progress=False,
                          codec="JPEG")


# ------------------------------------------------------------------ fuzz

def _documented():
    from tdcr.calib.exceptions import InputError as CalibInputError
    from tdcr.tracking.exceptions import InputError as TrackingInputError
    return (CalibInputError, TrackingInputError)


TOKENS = ["nan", "inf", "-inf", "-1", "0", "-0.0", "1e308", "1e-320", "abc", "", "[]", '"x"', "true", "{", ",",
          "\n", "=", ":", "#", "\x00", "é", "1,2", "9" * 40]


def _mutations():
    from hypothesis import strategies as st
    op = st.one_of(
        st.tuples(st.just("truncate"), st.floats(0, 1)),
        st.tuples(st.just("delete"), st.floats(0, 1), st.integers(1, 40)),
        st.tuples(st.just("insert"), st.floats(0, 1), st.one_of(st.sampled_from(TOKENS), st.text(max_size=8))),
        st.tuples(st.just("token"), st.integers(0, 10_000), st.sampled_from(TOKENS)),
        st.tuples(st.just("drop_line"), st.integers(0, 10_000)),
        st.tuples(st.just("dup_line"), st.integers(0, 10_000)),
        st.tuples(st.just("bytes"), st.floats(0, 1), st.binary(min_size=1, max_size=8)),
    )
    return st.lists(op, min_size=1, max_size=4)


def _apply(base: str, ops) -> bytes:
    import re
    s = base
    raw = None
    for o in ops:
        kind = o[0]
        if kind == "truncate":
            s = s[:int(o[1] * len(s))]
        elif kind == "delete":
            i = int(o[1] * len(s))
            s = s[:i] + s[i + o[2]:]
        elif kind == "insert":
            i = int(o[1] * len(s))
            s = s[:i] + o[2] + s[i:]
        elif kind == "token":
            nums = list(re.finditer(r"-?\d+(\.\d+)?(e-?\d+)?|[A-Za-z_]+", s))
            if nums:
                m = nums[o[1] % len(nums)]
                s = s[:m.start()] + o[2] + s[m.end():]
        elif kind in ("drop_line", "dup_line"):
            lines = s.split("\n")
            k = o[1] % len(lines)
            lines[k:k + 1] = [] if kind == "drop_line" else [lines[k], lines[k]]
            s = "\n".join(lines)
        elif kind == "bytes":
            b = s.encode("utf-8", "surrogatepass")
            i = int(o[1] * len(b))
            raw = b[:i] + o[2] + b[i:]
            s = raw.decode("utf-8", "replace")
    return raw if raw is not None else s.encode("utf-8", "surrogatepass")


def _fuzz_bases(work: Path) -> dict:
    """Valid files of every format, from the real writers; the fuzzer mutates them."""
    from tdcr.calib.model import CalibratedModel
    from tdcr.calib.robot import load_robot
    from tdcr.tracking.camera import default_camera, save_camera
    robot = load_robot("mosqueda2018")
    rec = work / "base_rec"
    run_small(rec, video=False)
    cam = work / "cam.yaml"
    save_camera(default_camera(), cam)
    from tdcr.calib import kinematics
    traj_rows = ["t_s,x_m,y_m,z_m"]
    for k, kap in enumerate(np.linspace(0, 5, 6)):
        q = np.array([1.0, -0.5, -0.5]) * kap * 2e-3
        tip = kinematics.tip_from_displacements(q, robot)
        traj_rows.append(",".join(repr(float(v)) for v in (2.0 * k, *tip)))
    tips = ["q0_m,q1_m,q2_m,x_m,y_m,z_m"] + [f"{0.001 * k},{-0.0005 * k},{-0.0005 * k},{0.001 * k},0.0,0.1"
                                             for k in range(8)]
    head = lambda p, n=12: "\n".join(p.read_text().split("\n")[:n]) + "\n"  # noqa: E731
    return {
        "robot": (ROOT / "calib" / "robots" / "mosqueda2018.toml").read_text(),
        "camera": cam.read_text(),
        "tipdata": "\n".join(tips) + "\n",
        "trajectory": "\n".join(traj_rows) + "\n",
        "model": CalibratedModel.nominal(robot, kind="extensible").to_json(),
        "rec_json": (rec / "recording.json").read_text(),
        "rec_tables": {n: head(rec / f"{n}.csv") for n in ("frames", "actuators", "targets", "truth")},
        "track": head(rec / "track.csv", 40),
        "robot_obj": robot,
    }


def fuzz(n_cases: int, seed: int = 0, show: int = 8) -> dict:
    """Fuzz every file reader with ``n_cases`` hypothesis cases in total.

    Parameters
    ----------
    n_cases : int
        Split evenly over the readers.
    seed : int
        Hypothesis seed (the cases are reproducible).
    show : int
        Failures kept for printing.

    Returns
    -------
    dict
        ``cases``, ``documented_errors``, ``accepted``, ``failures`` (count), ``examples``, ``per_reader``.
    """
    from hypothesis import HealthCheck, Phase, given, settings
    from hypothesis import seed as hseed
    from hypothesis import strategies as st
    from tdcr.calib.model import CalibratedModel
    from tdcr.calib.robot import load_robot
    from tdcr.calib.tipdata import load_any
    from tdcr.control.compare import load_run
    from tdcr.control.recording import read_recording
    from tdcr.control.trajectories import load_trajectory_csv
    from tdcr.tracking.camera import load_camera

    documented = _documented()
    work = Path(tempfile.mkdtemp(prefix="tdcr_fuzz_"))
    try:
        b = _fuzz_bases(work)
        robot = b["robot_obj"]

        def file_reader(name, fn):
            def run(data: bytes):
                p = work / name
                p.write_bytes(data)
                fn(p)
            return run

        def folder_reader(fn, with_track):
            names = ["recording.json", "frames.csv", "actuators.csv", "targets.csv", "truth.csv"] + (
                ["track.csv"] if with_track else [])
            bases = {"recording.json": b["rec_json"], "track.csv": b["track"],
                     **{f"{n}.csv": t for n, t in b["rec_tables"].items()}}

            def run(data: bytes, which: int):
                d = work / ("run" if with_track else "rec")
                d.mkdir(exist_ok=True)
                target = names[which % len(names)]
                for n in names:
                    (d / n).write_bytes(data if n == target else bases[n].encode())
                fn(d)
            return run, lambda which: bases[names[which % len(names)]]

        readers = {
            "robot TOML (load_robot)": (file_reader("r.toml", load_robot), b["robot"]),
            "camera YAML (load_camera)": (file_reader("c.yaml", load_camera), b["camera"]),
            "tip data CSV (load_any)": (file_reader("tips.csv", load_any), b["tipdata"]),
            "trajectory CSV (load_trajectory_csv)": (file_reader("t.csv", lambda p: load_trajectory_csv(p, robot)),
                                                     b["trajectory"]),
            "model JSON (CalibratedModel.from_json)": (lambda data: CalibratedModel.from_json(
                data.decode("utf-8", "replace")), b["model"]),
        }
        rec_run, rec_base = folder_reader(read_recording, False)
        run_run, run_base = folder_reader(load_run, True)
        folder_readers = {"recording (read_recording)": (rec_run, rec_base),
                          "tracked run (compare.load_run)": (run_run, run_base)}

        per = max(1, -(-n_cases // (len(readers) + len(folder_readers))))   # at least n_cases in total
        stats = {"cases": 0, "documented_errors": 0, "accepted": 0, "failures": 0, "examples": [], "per_reader": {}}

        seen = set()

        def record(name, fn, data):
            stats["cases"] += 1
            try:
                fn()
                stats["accepted"] += 1
            except documented:
                stats["documented_errors"] += 1
            except Exception as e:   # noqa: BLE001 - the point: anything else is a failure
                stats["failures"] += 1
                stats["per_reader"][name] = stats["per_reader"].get(name, 0) + 1
                key = (name, type(e).__name__)
                if len(stats["examples"]) < show and key not in seen:
                    seen.add(key)
                    stats["examples"].append(f"{name}: {type(e).__name__}: {e} <- {data[:120]!r}")

        contents = lambda base: st.one_of(st.binary(max_size=200), _mutations().map(lambda ops: _apply(base, ops)))  # noqa: E731
        cfg = settings(max_examples=per, database=None, deadline=None, phases=[Phase.generate],
                       suppress_health_check=list(HealthCheck))
        def file_case(name, fn, base):
            @hseed(seed)
            @cfg
            @given(contents(base))
            def case(data):
                record(name, lambda: fn(data), data)
            return case

        def folder_case(name, fn, base_of):
            @hseed(seed)
            @cfg
            @given(st.integers(0, 5).flatmap(lambda w: st.tuples(st.just(w), contents(base_of(w)))))
            def case(arg):
                which, data = arg
                record(name, lambda: fn(data, which), data)
            return case

        for name, (fn, base) in readers.items():
            file_case(name, fn, base)()
        for name, (fn, base_of) in folder_readers.items():
            folder_case(name, fn, base_of)()
        return stats
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------ crash safety

def _csv_lines(path: Path) -> list[str]:
    return path.read_text(encoding="utf-8").split("\n") if path.is_file() else []


def _count_video_frames(path: Path) -> int:
    from tdcr.tracking.exceptions import InputError
    from tdcr.tracking.video import VideoReader
    try:
        return sum(1 for _ in VideoReader(path))
    except InputError:
        return 0


def crash(n_kills: int, seed: int = 0) -> dict:
    """SIGKILL the small closed-loop run ``n_kills`` times at seeded random moments; check what is left.

    Parameters
    ----------
    n_kills : int
    seed : int
        Seeds the kill times (uniform over the reference run's wall time).

    Returns
    -------
    dict
        ``kills``, ``readable`` (read_recording and ``tdcr replay`` both fine), ``rows_lost`` (complete CSV rows
        missing or different from the reference run), ``json_invalid``, ``max_video_lag`` (frames.csv rows
        beyond the last decodable video frame: frames in the writer's queue at the kill), ``problems``.
    """
    from tdcr.control.recording import read_recording
    work = Path(tempfile.mkdtemp(prefix="tdcr_crash_"))
    try:
        ref = work / "reference"
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, __file__, "--_crash-child", str(ref)], capture_output=True, text=True)
        if proc.returncode != 0:
            raise RuntimeError(f"reference run failed: {proc.stderr[-2000:]}")
        run_wall = float(proc.stdout.strip().splitlines()[-1])
        ref_lines = {n: _csv_lines(ref / n) for n in ("frames.csv", "actuators.csv", "targets.csv", "truth.csv",
                                                      "track.csv")}
        rng = random.Random(seed)
        out = {"kills": 0, "readable": 0, "rows_checked": 0, "rows_lost": 0, "json_invalid": 0, "max_video_lag": 0,
               "frames_at_kill": [], "problems": [], "reference_frames": len(ref_lines["frames.csv"]) - 2,
               "reference_wall_s": time.perf_counter() - t0}
        for k in range(n_kills):
            folder = work / f"kill{k:02d}"
            delay = rng.uniform(0.0, run_wall)
            p = subprocess.Popen([sys.executable, __file__, "--_crash-child", str(folder)], stdout=subprocess.PIPE,
                                 stderr=subprocess.DEVNULL, text=True)
            assert p.stdout.readline().strip() == "ready"
            time.sleep(delay)
            p.send_signal(signal.SIGKILL)
            p.wait()
            out["kills"] += 1
            problems = []
            if not (folder / "recording.json").exists():
                # killed before the recording was opened: nothing to read, nothing lost
                out["readable"] += 1
                out["frames_at_kill"].append(0)
                continue
            try:
                json.loads((folder / "recording.json").read_text())
            except ValueError as e:
                out["json_invalid"] += 1
                problems.append(f"recording.json: {e}")
            try:
                rec = read_recording(folder)
                n_frames = rec.tables["frames"][1].shape[0]
            except Exception as e:   # noqa: BLE001
                problems.append(f"read_recording: {type(e).__name__}: {e}")
                n_frames = -1
            out["frames_at_kill"].append(n_frames)
            for name, ref_l in ref_lines.items():
                got = _csv_lines(folder / name)
                complete = got[:-1]          # the text after the last newline is an unfinished row
                out["rows_checked"] += len(complete)
                lost = sum(1 for i, ln in enumerate(complete) if i >= len(ref_l) or ln != ref_l[i])
                if lost:
                    problems.append(f"{name}: {lost} complete rows differ from the reference")
                out["rows_lost"] += lost
                if name != "frames.csv" and n_frames >= 0 and len(complete) - 1 < n_frames - 1:
                    # a table more than one row behind frames.csv lost rows that were written
                    problems.append(f"{name}: {len(complete) - 1} rows for {n_frames} frames")
                    out["rows_lost"] += n_frames - 1 - (len(complete) - 1)
            videos = sorted(folder.glob("video_cam*"))
            n_video = _count_video_frames(videos[0]) if videos else 0
            if n_frames > 0:
                out["max_video_lag"] = max(out["max_video_lag"], n_frames - n_video)
            if n_video > 0:
                r = subprocess.run([sys.executable, "-m", "tdcr.control.cli", "replay", str(folder), "--no-rrd"],
                                   capture_output=True, text=True)
                track = folder / "replay" / "track.csv"
                n_track = len(_csv_lines(track)) - 2 if track.is_file() else -1
                if r.returncode != 0 or n_track != min(n_video, n_frames):
                    problems.append(f"tdcr replay: exit {r.returncode}, {n_track} rows for {n_video} video frames "
                                    f"and {n_frames} frames.csv rows: {r.stderr.strip()[-300:]}")
            if problems:
                out["problems"].append(f"kill {k} at {delay:.2f} s: " + "; ".join(problems))
            else:
                out["readable"] += 1
        return out
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _crash_child(folder: str) -> None:
    t = {}

    def ready():
        print("ready", flush=True)
        t["t0"] = time.perf_counter()
    run_small(Path(folder), ready=ready)
    print(f"{time.perf_counter() - t['t0']:.3f}", flush=True)


# ------------------------------------------------------------------ long run

def _vm(field: str) -> float:
    """A /proc/self/status field (VmHWM, VmRSS) in MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


class _Probe:
    """A real controller with a stopwatch: per-frame wall time, RSS at chosen simulated times."""

    def __init__(self, inner, marks_s):
        self.inner = inner
        self.marks = sorted(marks_s)
        self.t, self.wall, self.rss = [], [], {}

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def step(self, t, *a, **kw):
        self.t.append(t)
        self.wall.append(time.perf_counter())
        while self.marks and t >= self.marks[0]:
            self.rss[self.marks.pop(0)] = (_vm("VmHWM"), _vm("VmRSS"))
        return self.inner.step(t, *a, **kw)


def _long_child(minutes: float, folder: str) -> None:
    from tdcr.control.run import run_trajectory
    from tdcr.control.trajectories import seed_bend, with_lead_in
    robot, rig, eyes, cam = _rig_and_eyes()
    duration = minutes * 60.0
    n = max(4, int(round(duration / 2.0)) // 2 * 2)      # the seed's 2 s hold per sample
    traj = with_lead_in(seed_bend(robot, n_samples=n, duration=duration - 2.0 - 1.0), 1.0)
    marks = [m for m in (60.0, 300.0) if m < duration]
    probe = _Probe(_closed_loop(robot), marks)
    t0 = time.perf_counter()
    run = run_trajectory("long", rig, eyes, probe, traj, Path(folder), cameras=[cam], video=False, progress=False)
    wall = time.perf_counter() - t0
    probe.rss[duration] = (_vm("VmHWM"), _vm("VmRSS"))
    t = np.array(probe.t)
    dt = np.diff(np.array(probe.wall))
    first = dt[t[1:] < 60.0]
    last = dt[t[1:] >= t[-1] - 60.0]
    print(json.dumps({"sim_s": float(t[-1] + 1 / FPS), "frames": len(t), "wall_s": wall,
                      "rss": {str(k): v for k, v in probe.rss.items()},
                      "frame_ms_first_min": 1e3 * float(np.median(first)),
                      "frame_ms_last_min": 1e3 * float(np.median(last)),
                      "rmse_true_mm": 1e3 * float(run.summary.get("rmse_true_m") or float("nan")),
                      "fault": run.summary.get("fault")}))


def long_run(minutes: float) -> dict:
    """Run the long closed-loop session in a child process (its own RSS) and return its figures."""
    work = Path(tempfile.mkdtemp(prefix="tdcr_long_"))
    try:
        p = subprocess.run([sys.executable, __file__, "--_long-child", str(minutes), str(work / "long")],
                           capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"long run failed: {p.stderr[-2000:]}")
        return json.loads(p.stdout.strip().splitlines()[-1])
    finally:
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------ signals and a full disk (issue 13)

#: A session small enough to reach its worker processes quickly: one camera at 5 fps, no video, no rerun.
# test runs of 22 samples (--quick 4): at --quick 8 both open loops could finish in the second the signal
# waits, leaving no run to interrupt; no task rounds (the signals, not the calibration, are under test)
SESSION_ARGS = ["--quick", "4", "--fps", "5", "--cameras", "1", "--no-video", "--no-rerun", "--task-rounds", "0"]
#: The signalled session's: test runs of every second sample (about 5 s each here), long beside the 1.2 s from
#: seeing them record to the signal, so a run is still under way when it comes (at ``--quick 4`` an open loop
#: that solves each held target once could finish first)
SIGNAL_ARGS = ["--quick", "2", *SESSION_ARGS[2:]]


def _procs() -> dict:
    """pid -> (ppid, start time in ticks) of every process (/proc)."""
    out = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                f = (d / "stat").read_text().rsplit(")", 1)[1].split()
                if f[0] != "Z":     # a zombie has exited (its parent, init here, has not reaped it yet)
                    out[int(d.name)] = (int(f[1]), int(f[19]))
            except (OSError, IndexError, ValueError):
                pass
    return out


def process_tree(root: int) -> dict:
    """The descendants of ``root`` now: pid -> start time (to tell a pid reused later from the same process)."""
    procs, tree, todo = _procs(), {}, [root]
    while todo:
        p = todo.pop()
        for c, (pp, st) in procs.items():
            if pp == p and c not in tree:
                tree[c] = st
                todo.append(c)
    return tree


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()[:120]
    except OSError:
        return "?"


def still_alive(tree: dict) -> list:
    """The processes of ``tree`` (from :func:`process_tree`) that still run."""
    now = _procs()
    return [p for p, st in tree.items() if p in now and now[p][1] == st]


def signal_session(signum: int, *, group: bool = False, timeout_s: float = 600.0) -> dict:
    """Run ``tdcr session`` (workers on), signal it once its test runs are under way, check what is left.

    Parameters
    ----------
    signum : int
        SIGTERM or SIGINT.
    group : bool
        Signal the whole process group (Ctrl-C in a terminal) instead of the main process only.
    timeout_s : float
        How long the session may take to reach its worker processes.

    Returns
    -------
    dict
        ``processes`` (the session's tree at the signal), ``orphans_after_2s``, ``gone_s`` (time until the
        last one was gone), ``exit_code``, ``report_complete`` (report.json's ``complete``), ``finished``,
        ``runs`` (recording.json states), ``readable`` (compare reads every run folder), ``lock_left``.
    """
    from tdcr.control.compare import compare, table
    work = Path(tempfile.mkdtemp(prefix="tdcr_signal_"))
    out = work / "s"
    try:
        p = subprocess.Popen([sys.executable, "-m", "tdcr.control.cli", "session", *SIGNAL_ARGS, "--out", str(out)],
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, start_new_session=True)
        deadline = time.monotonic() + timeout_s
        tree = {}
        while time.monotonic() < deadline and p.poll() is None:
            tree = process_tree(p.pid)
            # both workers up (plus the resource tracker) and each recording its first test run (the closed
            # loop and whichever open loop the other worker took first)
            recording = [m for m in ("open_loop_nominal", "open_loop_calibrated", "closed_loop")
                         if (out / m / "track.csv").exists()]
            if len(tree) >= 3 and len(recording) >= 2:
                break
            time.sleep(0.2)
        else:
            raise RuntimeError(f"the session did not reach its workers: {p.stderr.read()[-2000:] if p.stderr else ''}")
        time.sleep(1.0)
        tree = process_tree(p.pid)
        t0 = time.monotonic()
        if group:
            os.killpg(p.pid, signum)
        else:
            p.send_signal(signum)
        main_exit_s = None
        while time.monotonic() - t0 < 2.0 and (still_alive(tree) or p.poll() is None):
            if main_exit_s is None and p.poll() is not None:
                main_exit_s = time.monotonic() - t0
            time.sleep(0.02)
        gone_s = time.monotonic() - t0
        orphans = len(still_alive(tree))
        left_cmd = [_cmdline(q) for q in still_alive(tree)]
        try:
            rc = p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            rc = p.wait()
        err = p.stderr.read().strip().splitlines()
        rep = json.loads((out / "report.json").read_text()) if (out / "report.json").is_file() else {}
        try:
            print(table(compare([out])))
            readable = True
        except Exception as e:   # noqa: BLE001
            readable = f"{type(e).__name__}: {e}"
        for t in still_alive(tree):
            os.kill(t, signal.SIGKILL)       # never leave them behind, whatever the figure says
        return {"processes": len(tree), "orphans_after_2s": orphans, "gone_s": gone_s, "exit_code": rc,
                "last_line": err[-1] if err else "",
                "report_complete": rep.get("complete"), "finished": rep.get("finished"), "runs": rep.get("runs"),
                "readable": readable, "lock_left": (out / ".tdcr.lock").exists(), "left": left_cmd,
                "main_exit_s": main_exit_s}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def full_disk(size: str = "4m") -> dict:
    """A session into a small tmpfs: refused in one line (exit 2) before it starts; a fit into a full one too.

    Parameters
    ----------
    size : str
        The tmpfs size (below the session's minimum free space).

    Returns
    -------
    dict
        ``mounted`` (False without root: nothing measured), per case ``exit_code``, ``lines`` (error lines
        on stderr), ``traceback``, ``files_left``, ``seconds``.
    """
    work = Path(tempfile.mkdtemp(prefix="tdcr_disk_"))
    mnt = work / "mnt"
    mnt.mkdir()
    res = {"mounted": False}
    try:
        if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(mnt)],
                          capture_output=True).returncode != 0:
            return res
        res["mounted"] = True
        # a filesystem with some room but not enough, and one that is completely full
        (mnt / "filler").write_bytes(b"\0" * (1 << 20))
        tips = work / "tips.csv"
        tips.write_text("q0_m,q1_m,q2_m,x_m,y_m,z_m\n" + "".join(
            f"{0.001 * k},{-0.0005 * k},{-0.0005 * k},{0.001 * k},0.0,0.1\n" for k in range(40)))
        cases = {"session": ["session", *SESSION_ARGS, "--out", str(mnt / "s")],
                 "fit (full)": ["fit", str(tips), "--robot", "mosqueda2018", "--extensions", "none",
                                "--out", str(mnt / "fit.json")]}
        for name, argv in cases.items():
            if name == "fit (full)":
                try:
                    with open(mnt / "filler2", "wb") as f:
                        while True:
                            f.write(b"\0" * 65536)
                except OSError:
                    pass                # now full
            before = sorted(p.name for p in mnt.iterdir())
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, "-m", "tdcr.control.cli", *argv], capture_output=True, text=True)
            lines = [ln for ln in r.stderr.strip().splitlines() if ": error: " in ln]
            res[name] = {"exit_code": r.returncode, "lines": lines, "traceback": "Traceback" in r.stderr,
                         "files_left": sorted(set(p.name for p in mnt.iterdir()) - set(before)),
                         "seconds": time.perf_counter() - t0}
        return res
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        shutil.rmtree(work, ignore_errors=True)


# ------------------------------------------------------------------ main

def damaged(n_cuts: int, seed: int = 0) -> dict:
    """Tables of the demo session's recordings cut at seeded random rows (mid-row or at a row), then compared.

    Every sample must be scored from a hold the data completes or reported missing: the number scored is
    checked against what the cut allows (computed from the frame times alone), the run must be marked
    incomplete and the cut table named in its damage line.
    """
    import shutil
    import tempfile

    from tdcr.control.compare import TABLES, compare, damage_line, load_run
    from tdcr.control.metrics import completed_holds
    demo = ROOT / "datasets" / "demo_session"
    rng = np.random.default_rng(seed)
    out = {"cuts": 0, "ok": 0, "scored": 0, "missing": 0, "problems": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        sources = []
        for mode in ("open_loop_nominal", "open_loop_calibrated", "closed_loop"):
            d = tmp / "intact" / mode
            d.mkdir(parents=True)
            for f in (demo / mode).iterdir():
                if f.suffix in (".csv", ".json"):
                    shutil.copy(f, d / f.name)
            sources.append(d)
        for i in range(n_cuts):
            src = sources[int(rng.integers(len(sources)))]
            name = TABLES[int(rng.integers(len(TABLES)))]
            whole = load_run(src)
            lines = (src / f"{name}.csv").read_text().splitlines(keepends=True)
            kept = int(rng.integers(1, len(lines) - 1))
            mid = bool(rng.integers(2))
            dst = tmp / f"cut{i}" / src.name
            shutil.copytree(src, dst)
            text = "".join(lines[: 1 + kept]) + (lines[1 + kept][: len(lines[1 + kept]) // 2] if mid else "")
            (dst / f"{name}.csv").write_text(text)
            [row] = compare([dst])
            total = len(whole.samples_t)
            dt = float(np.median(np.diff(whole.t_s)))
            ends = completed_holds(whole.samples_t, whole.t_s)[1]
            expect = int(np.sum(ends <= kept * dt + 1e-6)) if name in ("track", "truth") else total
            problems = []
            if row["samples_vision"] + row["samples_missing_vision"] != total:
                problems.append("a sample neither scored nor missing")
            if total - row["samples_unfinished"] != expect:
                problems.append(f"{total - row['samples_unfinished']} holds taken as complete, {expect} are")
            if row["complete"] or f"{name}.csv" not in (damage_line(row) or ""):
                problems.append("not marked incomplete with the table named")
            out["cuts"] += 1
            out["scored"] += row["samples_vision"]
            out["missing"] += row["samples_missing_vision"]
            if problems:
                out["problems"].append(f"{src.name}/{name}.csv cut after {kept} rows{' mid-row' if mid else ''}: "
                                       + "; ".join(problems))
            else:
                out["ok"] += 1
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="500 fuzz cases, 3 kills, 1 simulated minute")
    ap.add_argument("--cases", type=int, help="fuzz cases in total (default 10000; --quick 500)")
    ap.add_argument("--kills", type=int, help="SIGKILLs (default 20; --quick 3)")
    ap.add_argument("--minutes", type=float, help="simulated minutes of the long run (default 30; --quick 1)")
    ap.add_argument("--cuts", type=int, help="damaged recordings: tables cut (default 300; --quick 30)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--_crash-child", dest="crash_child", help=argparse.SUPPRESS)
    ap.add_argument("--_long-child", dest="long_child", nargs=2, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.crash_child:
        _crash_child(a.crash_child)
        return 0
    if a.long_child:
        _long_child(float(a.long_child[0]), a.long_child[1])
        return 0
    cases = a.cases or (500 if a.quick else 10_000)
    kills = a.kills if a.kills is not None else (3 if a.quick else 20)
    minutes = a.minutes or (1.0 if a.quick else 30.0)

    t0 = time.perf_counter()
    dm = damaged(a.cuts or (30 if a.quick else 300), seed=a.seed)
    t_damaged = time.perf_counter() - t0
    for pr in dm["problems"]:
        print("damaged recording problem:", pr)
    t0 = time.perf_counter()
    fz = fuzz(cases, seed=a.seed)
    t_fuzz = time.perf_counter() - t0
    for ex in fz["examples"]:
        print("fuzz failure:", ex)
    t0 = time.perf_counter()
    cr = crash(kills, seed=a.seed)
    t_crash = time.perf_counter() - t0
    for pr in cr["problems"]:
        print("crash problem:", pr)
    t0 = time.perf_counter()
    lr = long_run(minutes)
    t_long = time.perf_counter() - t0
    t0 = time.perf_counter()
    sigs = {name: signal_session(sig, group=grp) for name, sig, grp in
            (("SIGTERM", signal.SIGTERM, False), ("SIGINT", signal.SIGINT, False),
             ("SIGINT to the group (Ctrl-C)", signal.SIGINT, True))}
    disk = full_disk()
    t_sig = time.perf_counter() - t0
    rss = lr["rss"]
    mark5 = "300.0" if "300.0" in rss else min(rss, key=float)
    end = max(rss, key=float)
    rows = [
        ("damaged recordings (tables cut at random rows)", f"{dm['ok']}/{dm['cuts']}",
         f"{t_damaged:.0f} s; every sample scored from a completed hold or reported missing "
         f"({dm['scored']} scored, {dm['missing']} missing), run marked incomplete, table named"),
        ("fuzz cases tried (7 readers)", f"{fz['cases']}", f"{t_fuzz:.0f} s"),
        ("  rejected with a documented error", f"{fz['documented_errors']}", ""),
        ("  read as valid", f"{fz['accepted']}", ""),
        ("  undocumented exceptions", f"{fz['failures']}", ", ".join(f"{k}: {v}" for k, v in fz["per_reader"].items())),
        ("faults injected (SIGKILL)", f"{cr['kills']}", f"{t_crash:.0f} s; reference run "
                                                         f"{cr['reference_frames']} frames"),
        ("recordings readable after a kill", f"{cr['readable']}/{cr['kills']}",
         "read_recording + tdcr replay up to the last complete frame"),
        ("  frames recorded at the kills", f"{min(cr['frames_at_kill'])}..{max(cr['frames_at_kill'])}", ""),
        ("  complete CSV rows checked / lost", f"{cr['rows_checked']} / {cr['rows_lost']}",
         "vs the unkilled reference run, byte for byte"),
        ("  invalid recording.json", f"{cr['json_invalid']}", "atomic replace"),
        ("  video frames in flight at a kill, max", f"{cr['max_video_lag']}", "queued, not yet on disk"),
        ("long run: simulated / wall", f"{lr['sim_s']:.0f} s / {lr['wall_s']:.0f} s",
         f"{lr['sim_s'] / lr['wall_s']:.1f}x real time, {lr['frames']} frames, 1 camera 640x360 @ 5 fps, PI"),
        *[(f"  peak RSS (VmHWM) at {float(m) / 60:.0f} simulated min", f"{rss[m][0]:.1f} MiB",
            f"current RSS {rss[m][1]:.1f} MiB") for m in sorted({mark5, end}, key=float)],
        ("  wall per frame, first / last minute", f"{lr['frame_ms_first_min']:.2f} / {lr['frame_ms_last_min']:.2f} ms",
         "median"),
        ("  true tip RMSE / fault", f"{lr['rmse_true_mm']:.2f} mm / {lr['fault']}", ""),
        *[row for name, r in sigs.items() for row in (
            (f"session with 2 workers, {name}", f"{r['orphans_after_2s']} orphans",
             f"of {r['processes'] + 1} processes; all gone in {r['gone_s']:.2f} s, exit {r['exit_code']}"),
            ("  partial session", "readable" if r["readable"] is True else "UNREADABLE",
             f"report.json complete: {str(r['report_complete']).lower()}, finished {r['finished']}, "
             f"lock {'LEFT' if r['lock_left'] else 'released'}"))],
        *([("full disk (tmpfs)", "not measured", "needs root to mount a tmpfs")] if not disk["mounted"] else
          [(f"full disk (tmpfs): {k}", f"exit {v['exit_code']}",
            f"{len(v['lines'])} error line, traceback {v['traceback']}, files left {v['files_left']}, "
            f"{v['seconds']:.1f} s") for k, v in disk.items() if k != "mounted"]),
    ]
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    print(f"{'figure':<{w0}}  {'value':>{w1}}  note")
    for r in rows:
        print(f"{r[0]:<{w0}}  {r[1]:>{w1}}  {r[2]}")
    ok = dm["ok"] == dm["cuts"] and fz["failures"] == 0 and cr["readable"] == cr["kills"] and cr["rows_lost"] == 0 and cr["json_invalid"] == 0
    ok = ok and all(r["orphans_after_2s"] == 0 and r["readable"] is True and r["report_complete"] is False
                    and not r["lock_left"] for r in sigs.values())
    ok = ok and all(v["exit_code"] == 2 and len(v["lines"]) == 1 and not v["traceback"] and not v["files_left"]
                    for k, v in disk.items() if k != "mounted")
    print(f"total {t_damaged + t_fuzz + t_crash + t_long + t_sig:.0f} s; " + ("all checks passed" if ok else "CHECKS FAILED"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
