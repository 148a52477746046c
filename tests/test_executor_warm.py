"""The executor started in the background: workers ready with their imports, and nothing left running."""

from __future__ import annotations

import sys

import psutil
from tdcr.control.executor import Executor, Job


def imported(name: str) -> bool:
    """In the worker: whether ``name`` is already imported (nothing in the job imports it)."""
    return name in sys.modules


def _children() -> set[int]:
    """This process's descendants but multiprocessing's resource tracker (started once, kept for the process)."""
    out = set()
    for p in psutil.Process().children(recursive=True):
        try:
            if "resource_tracker" not in " ".join(p.cmdline()):
                out.add(p.pid)
        except psutil.NoSuchProcess:
            pass
    return out


def test_a_background_start_imports_the_warm_modules_in_every_worker_before_the_first_job():
    # nothing in tdcr, Dask or the job imports colorsys: only the warm-up does
    before = _children()
    ex = Executor("local", 2, progress=False)
    ex.start_in_background(["colorsys"])
    try:
        outs = list(ex.map(imported, [Job(f"w{k}", ("colorsys",), {}) for k in range(4)], capture=True))
        assert [o.ok for o in outs] == [True] * 4
        assert all(o.value for o in outs)
        # and a module no warm-up named is not there: the check itself can fail
        cold = list(ex.map(imported, [Job("cold", ("tabnanny",), {})], capture=True))
        assert cold[0].ok and cold[0].value is False
    finally:
        ex.close_in_background().join()
    assert ex.client is None and ex.cluster is None
    assert _children() <= before


def test_without_the_warm_up_the_module_is_not_there():
    # the other half of the first test: Dask's own imports do not bring colorsys in
    ex = Executor("local", 1, progress=False)
    ex.start_in_background(["json"])
    try:
        outs = list(ex.map(imported, [Job("w", ("colorsys",), {})], capture=True))
        assert outs[0].ok and outs[0].value is False
    finally:
        ex.close()


def test_a_background_start_closed_before_any_job_leaves_no_process():
    before = _children()
    ex = Executor("local", 2, progress=False)
    ex.start_in_background(["json"])
    ex.close()
    assert ex.client is None and ex.cluster is None
    assert _children() <= before
