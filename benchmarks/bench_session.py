"""A whole ``tdcr session`` on the virtual rig, over seeds: tip error per mode and wall time.

Rows (the baseline column holds each figure's target; ratio = value / target):

- true-tip RMSE of each mode (the seed paper's Eq. 8 against the rig's truth),
  mean and max over the seeds; targets: open loop with the nominal model
  >= 5 mm (the error calibration is there to remove), open loop with the
  calibrated model <= 2 mm, closed loop <= 0.5 mm;
- max |vision RMSE - true RMSE| over seeds and modes (target <= 0.2 mm): how far
  the session's own figure, measured by its cameras, is from the truth;
- session wall time, mean and max (target <= 180 s), and its CPU time (this
  process and its workers);
- the test runs' profile (``report.json``'s ``modes.<mode>.profile``, from
  :mod:`tdcr.control.profile`): CPU and wall ms per frame of each stage,
  averaged over modes and seeds;
- the previous release beside it: the same seed-0 session run by the code of
  :data:`PREVIOUS` (unpacked from git into a temporary folder and run with
  this environment's libraries, on the same machine in the same benchmark
  run), its wall, CPU and robot time, and this version's ratio to each.

Full: the default :class:`~tdcr.control.session.SessionOptions` for seeds 0..4
(about 2 minutes a seed); quick: seeds 0..1 with ``quick=True`` and neither
video nor rerun file (its figures are on a quarter of the samples and a
smaller excitation, so they are a smoke test of the full ones).
"""

from __future__ import annotations

import contextlib
import io
import json
import logging
import os
import resource
import subprocess
import sys
import tarfile
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tdcr.calib.robot import builtin_robot
from tdcr.control.session import MODES, SessionOptions, run_session

#: The previous release's commit (0.2.0), the baseline of the wall, CPU and robot time rows.
PREVIOUS = "37bf65b"
REPO = Path(__file__).resolve().parents[1]

# target per mode: (bound in m, "min" = value must be >= it, "max" = <= it)
TARGETS = {"open_loop_nominal": (5e-3, "min"), "open_loop_calibrated": (2e-3, "max"), "closed_loop": (0.5e-3, "max")}


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the session's workers)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _session(robot, opts: SessionOptions, out: Path) -> tuple[dict, float, float]:
    """One session into ``out``; its report, wall and CPU time (s), progress chatter swallowed."""
    t0, c0 = time.perf_counter(), _cpu_s()
    with contextlib.redirect_stderr(io.StringIO()):
        report = run_session(out, robot, opts)
    return report, time.perf_counter() - t0, _cpu_s() - c0


def _previous_release(tmp: Path) -> Path | None:
    """:data:`PREVIOUS`'s package unpacked under ``tmp`` as an importable ``tdcr``; None without git or the commit."""
    try:
        tar = subprocess.run(["git", "-C", str(REPO), "archive", PREVIOUS, "calib", "control", "tracking"],
                             capture_output=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    root = tmp / "previous_release"
    (root / "src").mkdir(parents=True)
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(root / "src", filter="data")
    (root / "tdcr").mkdir()
    for d in ("calib", "control", "tracking"):
        (root / "tdcr" / d).symlink_to(root / "src" / d)
    return root


def _cli_session(pythonpath: Path | None, args: list[str], out: Path) -> tuple[dict, float, float]:
    """``tdcr session ARGS --out OUT`` in a subprocess (the code on ``pythonpath`` first); report, wall, CPU (s)."""
    env = dict(os.environ)
    if pythonpath is not None:
        env["PYTHONPATH"] = str(pythonpath)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, "-m", "tdcr.control.cli", "session", *args, "--out", str(out)], env=env,
                       capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"tdcr session {' '.join(args)} ({'this version' if pythonpath is None else pythonpath}) "
                           f"exited {p.returncode}: {p.stderr[-3000:]}")
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = after.ru_utime + after.ru_stime - kids.ru_utime - kids.ru_stime
    return json.loads((out / "report.json").read_text()), wall, cpu


def previous_rows(quick: bool, tmp: Path) -> list[dict]:
    """The seed-0 session by this version and by :data:`PREVIOUS`, one after the other: wall, CPU, robot time.

    Parameters
    ----------
    quick : bool
        ``--quick --no-video --no-rerun`` sessions instead of default ones.
    tmp : Path
        Scratch folder.

    Returns
    -------
    list of dict
    """
    from tdcr.control.session.report import measured_robot_time
    prev = _previous_release(tmp)
    if prev is None:
        print(f"(previous release {PREVIOUS} not in this clone's history: no baseline rows)", file=sys.stderr)
        return []
    args = ["--seed", "0", *(["--quick", "--no-video", "--no-rerun"] if quick else [])]
    tag = f"seed 0, {'quick' if quick else 'default'} session; baseline {PREVIOUS}, the previous release"
    figs = {}
    for who, path in (("previous", prev), ("now", None)):
        report, wall, cpu = _cli_session(path, args, tmp / f"session_{who}")
        figs[who] = (wall, cpu, measured_robot_time(tmp / f"session_{who}", report["modes"]))
    out = []
    for i, (what, unit) in enumerate((("wall time", "s"), ("CPU time (with its workers)", "s"))):
        out.append({"figure": f"session {what} ({tag})", "value": figs["now"][i], "unit": unit,
                    "baseline": figs["previous"][i], "ratio": figs["now"][i] / figs["previous"][i]})
    for part in ("excitation", "task_rounds", "test_runs", "total"):
        now, before = figs["now"][2][part], figs["previous"][2][part]
        out.append({"figure": f"session robot time: {part.replace('_', ' ')} ({tag})", "value": now, "unit": "s",
                    "baseline": before, "ratio": now / before if before else None})
    return out


def profile_rows(profiles: list[dict], tag: str) -> list[dict]:
    """Mean CPU and wall ms per frame of each stage over the given run profiles (``RunResult.profile``).

    Parameters
    ----------
    profiles : list of dict
        :meth:`tdcr.control.profile.RunProfile.to_dict` of each run.
    tag : str
        Named in each row.

    Returns
    -------
    list of dict
    """
    out = []
    if not profiles:
        return out
    stages = list(profiles[0]["stages"]) + ["total"]
    for k in stages:
        for key, what in (("cpu_ms_per_frame", "CPU"), ("wall_ms_per_frame", "wall")):
            v = [(p["total"] if k == "total" else p["stages"].get(k, {})).get(key, 0.0) for p in profiles]
            out.append({"figure": f"test-run profile: {k} {what} per frame ({tag})", "value": float(np.mean(v)),
                        "unit": "ms", "baseline": None, "ratio": None})
    return out


def rows(quick: bool = False) -> list[dict]:
    """Session figures over seeds 0..1 (quick) or 0..4 (full); see the module docstring.

    Parameters
    ----------
    quick : bool
        Two quick sessions without video and rerun file instead of five full ones.

    Returns
    -------
    list of dict
        Rows with keys figure, value, unit, baseline (the target), ratio.
    """
    robot = builtin_robot()
    seeds = range(2) if quick else range(5)
    base = SessionOptions(quick=True, video=False, rerun=False) if quick else SessionOptions()
    # held samples make the actuators ramp at their speed limit: expected warnings, not figures
    act_log = logging.getLogger("tdcr.control.sim.actuators")
    level = act_log.level
    act_log.setLevel(logging.ERROR)
    true = {m: [] for m in MODES}
    gap, walls, cpus, profiles = [], [], [], []
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in seeds:
                report, wall, cpu = _session(robot, replace(base, seed=seed), Path(tmp) / f"seed{seed}")
                walls.append(wall)
                cpus.append(cpu)
                for mode in MODES:
                    s = report["modes"][mode]
                    if s.get("fault"):
                        raise RuntimeError(f"seed {seed}, {mode}: {s['fault']}")
                    true[mode].append(s["rmse_true_m"])
                    gap.append(abs(s["rmse_vision_m"] - s["rmse_true_m"]))
                    if s.get("profile"):
                        profiles.append(s["profile"])
    finally:
        act_log.setLevel(level)
    tag = f"{'quick' if quick else 'full'}, seeds 0..{len(walls) - 1}"
    out = []
    for mode in MODES:
        bound, sense = TARGETS[mode]
        v = np.array(true[mode])
        for stat, value in (("mean", v.mean()), ("max", v.max())):
            out.append({"figure": f"session {mode} true RMSE, {stat} ({tag}; target {'>=' if sense == 'min' else '<='}"
                                  f" {bound * 1e3:g} mm)",
                        "value": value * 1e3, "unit": "mm", "baseline": bound * 1e3, "ratio": value / bound})
    g = max(gap)
    out.append({"figure": f"session max |vision - true RMSE| over seeds and modes ({tag}; target <= 0.2 mm)",
                "value": g * 1e3, "unit": "mm", "baseline": 0.2, "ratio": g / 0.2e-3})
    w = np.array(walls)
    for stat, value in (("mean", w.mean()), ("max", w.max())):
        out.append({"figure": f"session wall time, {stat} ({tag}; target <= 180 s)", "value": value, "unit": "s",
                    "baseline": 180.0, "ratio": value / 180.0})
    out.append({"figure": f"session CPU time, mean ({tag}; this process and its workers)",
                "value": float(np.mean(cpus)), "unit": "s", "baseline": None, "ratio": None})
    with tempfile.TemporaryDirectory() as tmp:
        out += previous_rows(quick, Path(tmp))
    return out + profile_rows(profiles, tag)
