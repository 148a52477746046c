"""One executor for every batch: replays, fits, sweeps and a session's test runs.

A batch is a function mapped over named jobs. :class:`Executor` runs it in one
of three places with the same code path:

- ``"serial"``: in this process, one job after the other (no Dask at all);
- ``"local"``: a Dask ``LocalCluster`` on 127.0.0.1 (``processes=True``, one
  thread per worker: our jobs are CPU-bound Python and OpenCV, and a second
  thread per worker would only fight the GIL);
- ``"tcp://HOST:PORT"``: an existing Dask scheduler. Its workers must have tdcr
  installed and see the input and output paths (shared storage): a job travels
  as a function reference and its arguments (paths, options), never as video.

Results come back as :class:`Outcome` objects in completion order, with one
progress line per finished job. A job that raises becomes a failed outcome
carrying its name and a one-line error; the other jobs carry on. Ctrl-C
cancels the pending jobs and closes the cluster, worker processes included.
"""

from __future__ import annotations

import contextlib
import io
import os
import pickle
import sys
import threading
import time
import traceback
import uuid
import warnings
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tdcr.calib.exceptions import InputError as _CalibInputError
from tdcr.control.exceptions import InputError
from tdcr.tracking.exceptions import InputError as _TrackingInputError

__all__ = ["BAD_INPUT", "Executor", "Job", "Outcome", "Submitted", "check_scheduler", "default_workers", "exit_code", "run_job", "WORKER_CONFIG",
           "check_distinct_outputs", "report_batch"]

# What counts as the user's fault (exit code 2): tdcr's input and file-format
# errors (ValueError subclasses) and OS errors (a missing or unreadable file).
BAD_INPUT = (_CalibInputError, _TrackingInputError, OSError)


# Dask's nanny starts workers with MALLOC_TRIM_THRESHOLD_=65536, which turns off
# glibc's adaptive mmap threshold: every frame-sized buffer OpenCV allocates is
# then a fresh mmap with its page faults. Measured on the demo recordings:
# replay 1.8-2.2x slower in a worker than in a plain process (cvtColor 4x,
# resize 3x); unset, a worker replays as fast as the parent. A cluster started
# by hand needs the same setting in its dask config (docs/scale.md).
WORKER_CONFIG = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}


@dataclass(frozen=True)
class Job:
    """One unit of a batch: ``fn(*args, **kwargs)``, known to the user as ``name``.

    Attributes
    ----------
    name : str
        What the user calls this input (a recording folder, a dataset, a sweep cell).
    args : tuple
    kwargs : dict
    """

    name: str
    args: tuple = ()
    kwargs: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Outcome:
    """The result of one job, whether it succeeded or not.

    Attributes
    ----------
    name : str
        The job's name.
    ok : bool
    value : object
        What the function returned (None on failure).
    error : str or None
        ``ExceptionType: first line of the message``.
    bad_input : bool
        The failure was an input or OS error (:data:`BAD_INPUT`).
    seconds : float
        Wall time of the job on its worker.
    exception : BaseException or None
        The exception itself where it survives pickling (tdcr's file-format
        errors do not: they are rebuilt from their message, see ``error``).
    traceback : str or None
    output : str
        What the job printed (when the executor captured it).
    """

    name: str
    ok: bool
    value: Any = None
    error: str | None = None
    bad_input: bool = False
    seconds: float = 0.0
    exception: BaseException | None = None
    traceback: str | None = None
    output: str = ""


@dataclass
class Submitted:
    """A job started by :meth:`Executor.submit`, to be collected by :meth:`Executor.map`.

    Attributes
    ----------
    job : Job
    future : distributed.Future or None
        None until the cluster it was submitted to has started.
    """

    job: Job
    future: Any = None


def _one_line(e: BaseException) -> str:
    if isinstance(e, OSError) and isinstance(e.filename, (str, bytes)):
        from tdcr.control.outputs import os_error_line  # the one wording of a path's OS error
        return os_error_line(e, os.fsdecode(e.filename), "use")
    msg = str(e).strip().splitlines()
    return f"{type(e).__name__}: {msg[0] if msg else ''}".rstrip(": ")


def _portable(e: BaseException) -> BaseException | None:
    # an exception whose __init__ takes other arguments than its message fails
    # to unpickle on the client; keep it only if the round trip works here
    try:
        pickle.loads(pickle.dumps(e))
        return e
    except Exception:  # noqa: BLE001 - any failure to round-trip means: do not ship it
        return None


def run_job(fn: Callable, job: Job, capture: bool = False, ship: bool = False) -> Outcome:
    """Run one job and never raise (except KeyboardInterrupt/SystemExit): the worker-side wrapper.

    Parameters
    ----------
    fn : callable
        A module-level function (workers import it by reference).
    job : Job
    capture : bool
        Capture what the job prints to stdout and stderr into ``Outcome.output``.
    ship : bool
        The outcome goes back over the wire: keep the exception only if it survives pickling.

    Returns
    -------
    Outcome
    """
    buf = io.StringIO()
    t0 = time.perf_counter()
    redirect = (contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf)) if capture else ()
    try:
        with contextlib.ExitStack() as stack:
            for r in redirect:
                stack.enter_context(r)
            value = fn(*job.args, **job.kwargs)
        return Outcome(job.name, True, value, seconds=time.perf_counter() - t0, output=buf.getvalue())
    except Exception as e:  # noqa: BLE001 - a job's failure of any kind is its outcome, the batch goes on
        return Outcome(job.name, False, error=_one_line(e), bad_input=isinstance(e, BAD_INPUT),
                       seconds=time.perf_counter() - t0, exception=_portable(e) if ship else e,
                       traceback=traceback.format_exc(), output=buf.getvalue())


def check_scheduler(scheduler: str | None, workers: int | None) -> str:
    """Validate ``--scheduler`` and ``--workers``; returns the scheduler (``serial``, ``local`` or ``tcp://...``).

    Parameters
    ----------
    scheduler : str or None
        None means ``serial``.
    workers : int or None
        Worker processes of a LocalCluster (only with ``local``: a ``tcp://`` cluster has its own).

    Returns
    -------
    str
    """
    s = scheduler or "serial"
    if s not in ("serial", "local") and not s.startswith("tcp://"):
        raise InputError(f"--scheduler: expected serial, local or tcp://HOST:PORT, got {s!r}")
    if s.startswith("tcp://") and ":" not in s[len("tcp://"):]:
        raise InputError(f"--scheduler: expected tcp://HOST:PORT, got {s!r} (no port)")
    if workers is not None:
        if workers < 1:
            raise InputError(f"--workers: expected a number >= 1, got {workers}")
        if s != "local":
            raise InputError(f"--workers applies to --scheduler local, not {s}"
                             + ("; a tcp:// cluster brings its own workers" if s.startswith("tcp://") else ""))
    return s


class Executor:
    """Map a function over jobs in this process, on a LocalCluster or on a Dask cluster.

    Parameters
    ----------
    scheduler : str
        ``serial`` (default), ``local`` or ``tcp://HOST:PORT``.
    workers : int or None
        LocalCluster worker processes (default: the number of CPUs).
    label : str
        Prefix of the progress lines (``tdcr replay``).
    progress : bool or file
        Where progress lines go: True (default) for stderr, False for nowhere.

    Examples
    --------
    >>> with Executor("local", 2) as ex:                      # doctest: +SKIP
    ...     for out in ex.map(replay_source, [Job("a", ("rec_a",))]):
    ...         print(out.name, out.ok)
    """

    def __init__(self, scheduler: str = "serial", workers: int | None = None, *, label: str = "tdcr",
                 progress=True):
        self.scheduler = check_scheduler(scheduler, workers)
        self.workers = workers
        self.label = label
        self.progress = progress
        self.cluster = None
        self.client = None
        self._starting: threading.Thread | None = None
        self._start_error: BaseException | None = None
        # jobs submitted while the background start runs: it submits them once the cluster is up
        self._lock = threading.Lock()
        self._queued: list | None = None

    @property
    def distributed(self) -> bool:
        """True when jobs run on Dask workers (``local`` or ``tcp://``)."""
        return self.scheduler != "serial"

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, exc_type, exc, tb):
        if exc_type is not None and issubclass(exc_type, KeyboardInterrupt) and (self.cluster is not None
                                                                                 or self._starting is not None):
            # Ctrl-C or SIGTERM: the workers (which ignore SIGINT, workers.dask_setup) are ended now, not
            # after the cluster's polite shutdown (4 s a worker busy in a job): every process gone in < 2 s
            import signal

            from distributed.core import Status
            from tdcr.control.workers import stop_process_tree
            for nanny in getattr(self.cluster, "workers", {}).values():
                # a nanny closing gracefully closes itself when its worker ends, instead of starting another
                nanny.status = Status.closing_gracefully
            stop_process_tree(getattr(exc, "signum", signal.SIGTERM), grace_s=0.5)
            self.close(timeout=1)
        else:
            self.close()
        return False

    def start(self) -> None:
        """Start the LocalCluster or connect to the scheduler (nothing for ``serial``)."""
        if self._starting is not None and threading.current_thread() is not self._starting:
            self._wait_started()
        if not self.distributed or self.client is not None:
            return
        import dask
        from distributed import Client, LocalCluster
        try:
            if self.scheduler == "local":
                n = self.workers or os.cpu_count() or 1
                # no dashboard: it needs a free port and bokeh, and nobody looks at it in a batch
                # one BLAS thread per worker (see cli.py: replay's decoder thread needs the other core)
                with dask.config.set(WORKER_CONFIG):
                    # the dashboard on any free port: two sessions at once must not collide on 8787
                    # preload: the workers ignore SIGINT, this process decides (tdcr.control.workers.dask_setup)
                    self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True, host="127.0.0.1",
                                                dashboard_address=":0", silence_logs=40,
                                                env={"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"},
                                                preload=["tdcr.control.workers"])
                self.client = Client(self.cluster)
            else:
                self.client = Client(self.scheduler, timeout="10s")
        except OSError as e:
            self.close()
            raise InputError(f"--scheduler {self.scheduler}: cannot reach the scheduler ({e})") from None
        except BaseException:
            self.close()
            raise

    def start_in_background(self, modules: Iterable[str] = ()) -> None:
        """Start the cluster in a thread, and import ``modules`` in every worker, while this process works on.

        A LocalCluster takes seconds to start and its workers as long again to import what the first
        job needs; a caller that knows a batch is coming hides both behind its own work. :meth:`map` and
        :meth:`close` wait for the start; an error in it is raised by :meth:`map`.

        Parameters
        ----------
        modules : iterable of str
            Modules each worker imports once started (a module that fails to import is left for the job
            to report).
        """
        if not self.distributed or self.client is not None or self._starting is not None:
            return
        modules = list(modules)
        self._queued = []

        def work():
            try:
                self.start()
                with self._lock:
                    queued, self._queued = self._queued, None
                for sub, fn, capture in queued:
                    sub.future = self._submit_now(fn, sub.job, capture)
                if modules:
                    self.client.run(_import_modules, modules)
            except BaseException as e:  # noqa: BLE001 - handed to the thread that maps
                self._start_error = e
            finally:
                with self._lock:
                    self._queued = None

        self._starting = threading.Thread(target=work, name="ExecutorStart", daemon=True)
        self._starting.start()

    def _wait_started(self, timeout: float | None = None) -> None:
        """Wait for :meth:`start_in_background`; raise what it met."""
        th = self._starting
        if th is None:
            return
        th.join(timeout)
        if th.is_alive():
            return
        self._starting = None
        e, self._start_error = self._start_error, None
        if e is not None:
            raise e

    def close_in_background(self) -> threading.Thread:
        """:meth:`close` in a thread (a cluster takes seconds to close); join the thread returned before exiting.

        Returns
        -------
        threading.Thread
        """
        th = threading.Thread(target=self.close, name="ExecutorClose", daemon=True)
        th.start()
        return th

    def close(self, timeout: float = 5.0) -> None:
        """Close the client and, for ``local``, the cluster and its worker processes.

        A start still running in the background (:meth:`start_in_background`) is waited for first, for up
        to twice ``timeout``.

        Parameters
        ----------
        timeout : float
            Seconds the client gets to close (the cluster twice that).
        """
        with contextlib.suppress(BaseException):
            self._wait_started(2 * timeout)
        client, cluster = self.client, self.cluster
        self.client = self.cluster = None
        with contextlib.suppress(Exception):
            if client is not None:
                client.close(timeout=timeout)
        with contextlib.suppress(Exception):
            if cluster is not None:
                cluster.close(timeout=2 * timeout)

    def _say(self, msg: str) -> None:
        if self.progress is not False:
            print(f"{self.label}: {msg}", file=sys.stderr if self.progress is True else self.progress, flush=True)

    def map(self, fn: Callable, jobs: Iterable[Job], *, capture: bool | None = None,
            describe: Callable[[Any], str] | None = None, submitted: Iterable[Submitted] = ()) -> Iterator[Outcome]:
        """Run ``fn`` over ``jobs``; yield an :class:`Outcome` per job as each finishes.

        Parameters
        ----------
        fn : callable
            Module-level (Dask workers import it by reference).
        jobs : iterable of Job
        capture : bool or None
            Capture each job's stdout/stderr (default: on Dask workers, where
            it would otherwise interleave on the terminal).
        describe : callable or None
            ``describe(value) -> str``: the progress line's summary of a result.
        submitted : iterable of Submitted
            Jobs started earlier by :meth:`submit`, collected with these.

        Yields
        ------
        Outcome
            In completion order; failed jobs too (``ok`` False), never an exception.
        """
        jobs = list(jobs)
        submitted = list(submitted)
        if submitted and not self.distributed:
            raise RuntimeError("submitted jobs need a Dask scheduler")
        names = [j.name for j in jobs] + [s.job.name for s in submitted]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise InputError(f"two jobs with the same name: {dup}")
        capture = self.distributed if capture is None else capture
        n = len(jobs) + len(submitted)
        where = {"serial": "this process (serial)", "local": f"a LocalCluster of {self.workers or os.cpu_count()} workers"}.get(
            self.scheduler, self.scheduler)
        self._say(f"{n} job{'s' if n != 1 else ''} on {where}")
        results = (self._map_dask(fn, jobs, capture, submitted) if self.distributed else
                   (run_job(fn, j, capture) for j in jobs))
        for done, out in enumerate(results, 1):
            if out.ok:
                extra = f": {describe(out.value)}" if describe is not None else ""
                self._say(f"[{done}/{n}] {out.name} done in {out.seconds:.1f} s{extra}")
            else:
                self._say(f"[{done}/{n}] {out.name} FAILED: {out.error}")
            yield out

    def submit(self, fn: Callable, job: Job, *, capture: bool | None = None) -> Submitted:
        """Start one job now and collect it later, with a batch: ``map(..., submitted=[...])``.

        Parameters
        ----------
        fn : callable
            Module-level, as for :meth:`map`.
        job : Job
        capture : bool or None
            As for :meth:`map`.

        Returns
        -------
        Submitted
        """
        if not self.distributed:
            raise RuntimeError("submit needs a Dask scheduler (local or tcp://); serial jobs run in map")
        capture = self.distributed if capture is None else capture
        sub = Submitted(job)
        with self._lock:
            if self._queued is not None:
                # the cluster is still starting (start_in_background): its thread submits the job, this one goes on
                self._queued.append((sub, fn, capture))
                return sub
        self._wait_started()
        self.start()
        sub.future = self._submit_now(fn, job, capture)
        return sub

    def wait(self, sub: Submitted) -> Outcome:
        """Wait for a job started by :meth:`submit` and return its outcome (for a caller that will not map it).

        Parameters
        ----------
        sub : Submitted

        Returns
        -------
        Outcome
        """
        self._wait_started()
        try:
            return sub.future.result()
        except Exception as e:  # noqa: BLE001 - around the job (a lost worker): its outcome, as in map
            return Outcome(sub.job.name, False, error=_one_line(e), bad_input=False)

    def _submit_now(self, fn, job: Job, capture: bool):
        """The one place a job goes to the cluster (:meth:`map`, :meth:`submit`)."""
        with warnings.catch_warnings():
            # a job carries its arguments by value (a session's test run: its virtual rig, about
            # 10 MB, as the process pool before); Dask's advice to load data in the graph does not apply
            warnings.filterwarnings("ignore", message="Sending large graph", category=UserWarning)
            # pure=False: the same input twice is two runs; the key names the job on the dashboard
            return self.client.submit(run_job, fn, job, capture, True,
                                      key=f"tdcr-{job.name}-{uuid.uuid4().hex[:8]}", pure=False)

    def _map_dask(self, fn, jobs, capture, submitted=()) -> Iterator[Outcome]:
        from distributed import as_completed
        self._wait_started()
        self.start()
        futures = {s.future: s.job for s in submitted}
        for j in jobs:
            futures[self._submit_now(fn, j, capture)] = j
        try:
            for fut in as_completed(futures):
                job = futures[fut]
                if fut.status == "finished":
                    yield fut.result()
                else:
                    # not raised by the job (run_job catches those) but around it: a worker
                    # killed by the OS or by a crash in native code, a lost connection
                    e = fut.exception()
                    yield Outcome(job.name, False, error=_one_line(e), bad_input=False)
        finally:
            # Ctrl-C, or a caller that stops early: nothing keeps running for nobody
            pending = [f for f in futures if not f.done()]
            if pending and self.client is not None:
                with contextlib.suppress(Exception):
                    self.client.cancel(pending, force=True)


def _import_modules(modules: list[str]) -> None:
    """A worker's warm-up (:meth:`Executor.start_in_background`): import what its first job will."""
    import importlib
    for name in modules:
        with contextlib.suppress(ImportError):
            importlib.import_module(name)


def default_workers(scheduler: str, workers: int | None, n_jobs: int) -> int | None:
    """``--workers`` as given, else for a LocalCluster one worker per job up to the CPU count.

    Parameters
    ----------
    scheduler : str
    workers : int or None
    n_jobs : int

    Returns
    -------
    int or None
        None where the scheduler decides (serial, ``tcp://``).
    """
    if scheduler != "local" or workers is not None:
        return workers
    return max(1, min(n_jobs, os.cpu_count() or 1))


def exit_code(outcomes: Iterable[Outcome]) -> int:
    """The command's exit code for a batch: 0 all ok, 2 if every failure was bad input, else 1.

    Parameters
    ----------
    outcomes : iterable of Outcome

    Returns
    -------
    int
    """
    failed = [o for o in outcomes if not o.ok]
    if not failed:
        return 0
    return 2 if all(o.bad_input for o in failed) else 1


def check_distinct_outputs(targets: dict) -> None:
    """Refuse a batch in which two jobs would write the same output (before any job starts).

    Parameters
    ----------
    targets : dict
        job name -> output path.

    Raises
    ------
    InputError
    """
    seen: dict[Path, str] = {}
    for name, path in targets.items():
        from tdcr.control.outputs import resolved
        key = resolved(path, str(name))
        if key in seen:
            raise InputError(f"{seen[key]} and {name} would both write {path}; give them separate --out folders")
        seen[key] = name


def report_batch(label: str, outcomes: list[Outcome], *, debug: bool = False, stream=None) -> int:
    """Print the batch's last line (and each failure), return its exit code.

    Parameters
    ----------
    label : str
        ``tdcr replay`` etc.
    outcomes : list of Outcome
    debug : bool
        Also print each failure's traceback.
    stream : file or None
        Default: stderr.

    Returns
    -------
    int
        0, 2 (every failure was bad input) or 1; see :func:`~tdcr.control.executor.exit_code`.
    """
    stream = sys.stderr if stream is None else stream
    failed = [o for o in outcomes if not o.ok]
    print(f"{label}: {len(outcomes) - len(failed)} of {len(outcomes)} done"
          + (f"; FAILED: {', '.join(o.name for o in failed)}" if failed else ""), file=stream)
    for o in failed:
        print(f"{label}: error: {o.name}: {o.error}", file=stream)
        if debug and o.traceback:
            print(o.traceback, file=stream)
    return exit_code(outcomes)
