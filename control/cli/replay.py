"""``tdcr replay``: track the markers of videos or recording folders (the work is :mod:`tdcr.control.replay`)."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

from tdcr.control.cli.common import add_scheduler_arguments
from tdcr.control.exceptions import InputError
from tdcr.control.executor import Executor, Job, check_distinct_outputs, default_workers, report_batch

__all__ = ["COMMANDS"]


def add_replay(p: argparse.ArgumentParser):
    """``tdcr replay``'s options; returns its runner."""
    p.add_argument("source", metavar="VIDEO", nargs="+",
                   help="video files or recording folders (with recording.json); several run as a batch")
    p.add_argument("--camera", metavar="CAMERA.yaml", help="OpenCV FileStorage camera file with base2camera "
                   "(plain videos only)")
    p.add_argument("--robot", metavar="ROBOT.toml", help="robot file or built-in name, for marker colours "
                   "(plain videos only)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: the recording folder, or VIDEO_replay); "
                   "with several inputs, DIR/NAME for each")
    p.add_argument("--frames-csv", metavar="CSV", help="per-frame timestamps (frame,t_s) for a plain video")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--image-every", type=int, default=10, metavar="N",
                   help="log every N-th camera frame to the .rrd (0: none; default 10)")
    p.add_argument("--no-rrd", action="store_true", help="do not write the rerun file")
    p.add_argument("--sigma-px", type=float, default=0.05, help="centroid noise of a clean detection (px)")
    p.add_argument("--plane-std-mm", type=float, default=2.0,
                   help="how far the markers may be off their plane, 1 sigma (mm; default 2)")
    p.add_argument("--force", action="store_true", help="replace an existing track.csv / replay.rrd in the output "
                   "folder (the old ones are moved into DIR.backup-TIME beside it)")
    add_scheduler_arguments(p, "default: local for several inputs, serial for one")

    def run(args):
        from tdcr.control.executor import check_scheduler
        from tdcr.control.outputs import check_input
        for s in args.source:
            check_input(s, s, expected="recording folder or video")
        many = len(args.source) > 1
        scheduler = check_scheduler(args.scheduler or ("local" if many or args.workers else "serial"), args.workers)
        if any(Path(s).is_dir() for s in args.source) and (args.camera or args.robot or args.frames_csv):
            logging.getLogger("tdcr.control.cli").warning(
                "tdcr replay: a recording folder brings its own camera, robot and timestamps; "
                "--camera/--robot/--frames-csv are ignored for it")
        _check_replay_options(args)
        for opt, v in (("--camera", args.camera), ("--frames-csv", args.frames_csv)):
            if v is not None and not all(Path(s).is_dir() for s in args.source):   # a folder ignores them
                check_input(v, f"{opt} {v}", kind="file", expected="file")
        if args.out:
            from tdcr.control.outputs import check_output_dir, refuse_data_folder
            refuse_data_folder(args.out, "--out", inside=False)   # REC/replay (the default) is fine, REC is not
            check_output_dir(args.out, "--out", min_free=1 << 20)
        kw = dict(rrd=not args.no_rrd, image_every=args.image_every, max_frames=args.max_frames,
                  sigma_px=args.sigma_px, plane_std=args.plane_std_mm * 1e-3)
        if many or scheduler != "serial":
            if args.frames_csv:
                raise InputError("--frames-csv names one video's timestamps; replay such videos one at a time")
            return run_replay_batch(args.source, scheduler=scheduler, workers=args.workers, camera=args.camera,
                                    robot=args.robot, out=args.out, debug=args.debug, force=args.force, **kw)
        from tdcr.control.replay import replay_source
        src = Path(args.source[0])
        _claim_replay_outputs({str(src): replay_out(src, args.out)}, args.force)
        if not src.is_dir():
            kw["frames_csv"] = args.frames_csv
        r = replay_source(src, camera=args.camera, robot=args.robot, out=args.out, **kw)
        print(f"{r.n_frames} frames in {r.seconds:.1f} s ({r.n_frames / max(r.seconds, 1e-9):.0f} frames/s): "
              f"tip accepted in {r.n_accepted}, coasting in {r.n_coasting}, lost in {r.n_lost}")
        print(f"wrote {r.track_csv}" + (f" and {r.rrd}" if r.rrd else ""))
        if src.is_dir() and (src / "truth.csv").is_file():
            from tdcr.control.replay import truth_error
            e = truth_error(r.track_csv, src / "truth.csv")
            if e is not None:
                print(f"against {src / 'truth.csv'} (the simulated rig's truth), {e['frames']} frames: filtered "
                      f"tip {e['filtered_rmse_m'] * 1e3:.3f} mm RMS, smoothed {e['smoothed_rmse_m'] * 1e3:.3f} mm")
        return 0
    return run


def _check_replay_options(args) -> None:
    if not (math.isfinite(args.sigma_px) and args.sigma_px > 0):
        raise InputError(f"--sigma-px must be a finite number > 0 (px), got {args.sigma_px}")
    if not (math.isfinite(args.plane_std_mm) and args.plane_std_mm >= 0):
        raise InputError(f"--plane-std-mm must be a finite number >= 0 (mm; 0: on the plane), "
                                 f"got {args.plane_std_mm}")
    if args.image_every < 0:
        raise InputError(f"--image-every must be >= 0 (0: no images), got {args.image_every}")
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames must be >= 1, got {args.max_frames}")



#: What a replay writes into its output folder.
REPLAY_OUTPUTS = ("track.csv", "replay.rrd")


def replay_out(source, out=None, *, batch: bool = False) -> Path:
    """The folder a replay of ``source`` writes: ``out`` (``out/NAME`` in a batch), else ``REC/replay`` or ``VIDEO_replay``.

    Parameters
    ----------
    source : path
    out : path or None
    batch : bool

    Returns
    -------
    Path
    """
    p = Path(source)
    if out is not None:
        return Path(out) / (p.name if p.is_dir() else p.stem) if batch else Path(out)
    return p / "replay" if p.is_dir() else p.with_name(p.stem + "_replay")


def _claim_replay_outputs(targets: dict, force: bool) -> None:
    """Refuse (or with ``force`` move aside) the track.csv and replay.rrd a replay would replace."""
    from tdcr.control.outputs import claim_outputs
    files = [Path(o) / name for o in targets.values() for name in REPLAY_OUTPUTS]
    claim_outputs(files, "--out", force=force, backup=False)     # every one checked before any is moved
    for b in claim_outputs(files, "--out", force=force):
        logging.getLogger("tdcr.control.cli").warning("tdcr replay: moved the old outputs to %s", b)


def replay_jobs(sources, *, camera=None, robot=None, out=None, force: bool = False, **kw) -> list[Job]:
    """One :class:`~tdcr.control.executor.Job` per recording folder or video, checked before any runs.

    Parameters
    ----------
    sources : sequence of path
        Recording folders (with recording.json) or videos (then ``camera`` and ``robot`` are needed).
    camera, robot : path or None
        For plain videos, as for ``replay_source``.
    out : path or None
        With it, input ``X`` writes ``out/<X's name>/``; without, each input's
        default (``REC/replay/``, ``VIDEO_replay/``).
    force : bool
        Move existing track.csv / replay.rrd aside instead of refusing.
    **kw
        Passed to :func:`~tdcr.control.replay.replay_source` (``rrd``, ``max_frames``, ...).

    Returns
    -------
    list of Job
        Named by the source as given; each writes where a one-at-a-time replay would.
    """
    jobs, targets = [], {}
    for s in sources:
        p = Path(s)
        if not p.exists():
            raise InputError(f"{s}: no such recording folder or video")
        if p.is_dir() and not (p / "recording.json").is_file():
            raise InputError(f"{s}: a folder to replay must be a recording (no recording.json)")
        if not p.is_dir() and (camera is None or robot is None):
            raise InputError(f"{s}: a plain video needs --camera CAMERA.yaml and --robot ROBOT.toml")
        o = replay_out(p, out, batch=True)
        targets[str(s)] = o
        jobs.append(Job(str(s), (str(p),), dict(camera=camera, robot=robot, out=str(o), progress=False, **kw)))
    check_distinct_outputs(targets)
    _claim_replay_outputs(targets, force)
    return jobs


def _replay_line(r) -> str:
    return (f"{r.n_frames} frames, {r.n_frames / max(r.seconds, 1e-9):.0f} frames/s, "
            f"tip lost in {r.n_lost} -> {r.track_csv.parent}")


def run_replay_batch(sources, *, scheduler: str, workers: int | None, camera=None, robot=None, out=None,
                     debug: bool = False, force: bool = False, **kw) -> int:
    """``tdcr replay A B C``: replay every source as one job; returns the exit code.

    Parameters
    ----------
    sources : sequence of path
    scheduler : str
        ``serial``, ``local`` or ``tcp://HOST:PORT``.
    workers : int or None
        LocalCluster size (default: min(inputs, CPUs)).
    camera, robot, out, force, **kw
        See :func:`replay_jobs`.
    debug : bool
        Print tracebacks of failed jobs.

    Returns
    -------
    int
    """
    from tdcr.control.replay import replay_source
    jobs = replay_jobs(sources, camera=camera, robot=robot, out=out, force=force, **kw)
    with Executor(scheduler, default_workers(scheduler, workers, len(jobs)), label="tdcr replay") as ex:
        outcomes = list(ex.map(replay_source, jobs, describe=_replay_line))
    return report_batch("tdcr replay", outcomes, debug=debug)


COMMANDS = {"replay": ("track the markers of videos or recording folders: DIR/track.csv and DIR/replay.rrd", add_replay)}
