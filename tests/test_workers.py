"""Signals reach every worker (issue 13): SIGTERM or SIGINT to a parent running spawned workers leaves no process.

Real processes throughout: a parent that runs ``run_in_workers(time.sleep, ...)`` in spawned workers (with
multiprocessing's resource tracker) is signalled; every process of its tree must be gone within 2 s.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

PARENT = """
import sys, time
from tdcr.control.workers import Interrupted, exit_code, run_in_workers, signals_raise
with signals_raise():
    try:
        print(run_in_workers(time.sleep, [float(a) for a in sys.argv[1:]], 2), flush=True)
    except Interrupted as e:
        print("interrupted", e.signum, flush=True)
        sys.exit(exit_code(e))
"""


def _children() -> dict:
    """pid -> (ppid, start time) of every process."""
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


def _tree(root: int) -> dict:
    procs = _children()
    tree, todo = {}, [root]
    while todo:
        p = todo.pop()
        for c, (pp, st) in procs.items():
            if pp == p and c not in tree:
                tree[c] = st
                todo.append(c)
    return tree


def _alive(tree: dict) -> list:
    now = _children()
    return [p for p, st in tree.items() if p in now and now[p][1] == st]


def _start(*sleeps, new_session=False):
    p = subprocess.Popen([sys.executable, "-c", PARENT, *map(str, sleeps)], stdout=subprocess.PIPE, text=True,
                         start_new_session=new_session)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        tree = _tree(p.pid)
        if len(tree) >= 3:          # two workers and the resource tracker
            return p, tree
        time.sleep(0.2)
    p.kill()
    pytest.fail("the workers did not start")


@pytest.mark.parametrize("how", ["SIGTERM", "SIGINT", "SIGINT to the group"])
def test_a_signal_leaves_no_process_after_2_s(how):
    p, tree = _start(60, 60, new_session=True)
    time.sleep(2.0)             # the workers are in their job
    t0 = time.monotonic()
    if how == "SIGINT to the group":
        os.killpg(p.pid, signal.SIGINT)            # what Ctrl-C in a terminal does
    else:
        p.send_signal(getattr(signal, how))
    rc = p.wait(10)
    while _alive(tree) and time.monotonic() - t0 < 2.0:
        time.sleep(0.05)
    left = _alive(tree)
    elapsed = time.monotonic() - t0
    assert left == [], f"{len(left)} orphaned processes after {elapsed:.1f} s"
    assert rc == 128 + (signal.SIGTERM if how == "SIGTERM" else signal.SIGINT)
    assert p.stdout.read().startswith("interrupted")


def test_results_come_back_in_order_and_a_worker_error_is_reraised():
    from tdcr.control.workers import run_in_workers
    assert run_in_workers(abs, [-3, 2, -1], 2) == [3, 2, 1]
    with pytest.raises(TypeError):
        run_in_workers(abs, [1, "x"], 2)
