"""Ctrl-C and SIGTERM with a Dask LocalCluster: no worker tracebacks, every process gone within 2 s (issue 22).

Each test starts a real ``tdcr`` command in its own process group, waits for a line of its output that
says the LocalCluster is running its jobs (never a fixed sleep), then sends SIGINT to the whole group
(what Ctrl-C does) or SIGTERM to the command alone (what ``kill`` does). It counts the processes of the
command at that moment (psutil), checks that every one is gone within 2 s, and that stderr holds no
traceback and only the command's own few lines.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import psutil
import pytest

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo_session"
DEADLINE_S = 2.0


def _interrupt(argv, marker, sig: int, cwd: Path, *, group: bool, wait_s: float = 900.0):
    """Run ``tdcr ARGV``, signal it once a stderr line holds ``marker`` (a string, or a tuple of strings all
    in the line); returns (processes, seconds to all gone, stderr before, stderr after, exit code)."""
    marker = (marker,) if isinstance(marker, str) else tuple(marker)
    p = subprocess.Popen([sys.executable, "-m", "tdcr.control.cli", *argv], cwd=cwd, stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    before = []
    t_start = time.monotonic()
    try:
        for line in p.stderr:
            before.append(line)
            if all(m in line for m in marker):
                break
            assert time.monotonic() - t_start < wait_s, "".join(before)
        else:
            pytest.fail(f"ended before {marker!r}:\n{''.join(before)}")
        me = psutil.Process(p.pid)
        procs = [me, *me.children(recursive=True)]
        t0 = time.monotonic()
        if group:
            os.killpg(p.pid, sig)
        else:
            os.kill(p.pid, sig)
        left = list(procs)
        while left and time.monotonic() - t0 < 10.0:
            left = [q for q in left if q.is_running() and q.status() != psutil.STATUS_ZOMBIE]
            time.sleep(0.01)
        gone_s = time.monotonic() - t0
        after = p.stderr.read()
        rc = p.wait(10)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
    return len(procs), gone_s, "".join(before), after, rc


def _check(n_procs, gone_s, before, after, rc, sig, label, *, max_lines=3):
    assert n_procs >= 3, before             # the command, its workers (and multiprocessing's tracker)
    assert gone_s < DEADLINE_S, (gone_s, after)
    assert "Traceback" not in before + after, after
    lines = [ln for ln in after.splitlines() if ln.strip()]
    assert len(lines) <= max_lines, lines
    said = "stopped by SIGTERM" if sig == signal.SIGTERM else "interrupted"
    assert any(ln.startswith(f"tdcr {label}: {said}") for ln in lines), lines
    assert rc == 128 + sig


@pytest.mark.parametrize("sig, group", [(signal.SIGINT, True), (signal.SIGTERM, False)])
def test_batch_replay(tmp_path, sig, group):
    argv = ["replay", str(DEMO / "open_loop_nominal"), str(DEMO / "closed_loop"), "--workers", "2", "--no-rrd",
            "--out", str(tmp_path / "out")]
    res = _interrupt(argv, "jobs on a LocalCluster", sig, tmp_path, group=group)
    _check(*res, sig, "replay")


def test_batch_fit(tmp_path):
    from tdcr.calib.model import CalibratedModel
    from tdcr.calib.robot import load_robot
    model = CalibratedModel.nominal(load_robot("mosqueda2018"))
    for k in range(2):
        q = np.random.default_rng(k).uniform(-0.004, 0.004, (400, 3))
        tip = model.tip(q)
        rows = ["q0_m,q1_m,q2_m,x_m,y_m,z_m"] + [",".join(repr(float(v)) for v in (*a, *b)) for a, b in zip(q, tip)]
        (tmp_path / f"d{k}.csv").write_text("\n".join(rows) + "\n")
    argv = ["fit", str(tmp_path / "d0.csv"), str(tmp_path / "d1.csv"), "--robot", "mosqueda2018", "--workers", "2",
            "--out", str(tmp_path / "fits")]
    res = _interrupt(argv, "jobs on a LocalCluster", signal.SIGINT, tmp_path, group=True)
    _check(*res, signal.SIGINT, "fit")


@pytest.mark.slow
def test_sweep(tmp_path):
    (tmp_path / "grid.toml").write_text("seeds = [0, 1]\n[session]\nquick = 8\nvideo = false\nrerun = false\n")
    argv = ["sweep", str(tmp_path / "grid.toml"), "--workers", "2", "--out", str(tmp_path / "out")]
    res = _interrupt(argv, "jobs on a LocalCluster", signal.SIGINT, tmp_path, group=True)
    _check(*res, signal.SIGINT, "sweep")


@pytest.mark.slow
def test_session_during_its_parallel_test_runs(tmp_path):
    # no task rounds: the signal is for the parallel test runs, the rounds before them only delay it
    argv = ["session", "--quick", "8", "--no-video", "--no-rerun", "--task-rounds", "0", "--out", str(tmp_path / "s")]
    res = _interrupt(argv, SESSION_MARKER, signal.SIGINT, tmp_path, group=True)
    _check(*res, signal.SIGINT, "session", max_lines=6)


#: A progress line of a test run, printed by its worker on the LocalCluster (the runs go in parallel).
SESSION_MARKER = ("open_loop_nominal: ", " frames (")
