"""A session's folder: checked, created and locked; its provenance; which finished steps ``--resume`` reuses.

A step is reused when the content hash of the inputs and options that
produce it (and of every step it depends on) equals the one recorded in
``manifest.json`` and the files it wrote still have their recorded SHA-256
(:class:`tdcr.control.outputs.Manifest`). Steps and what they depend on::

    cameras -> excitation -> fit -> open_loop_nominal, open_loop_calibrated, closed_loop

Options that do not change a step's data (progress, workers, the rerun file
and live viewers) are not part of its hash.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path

import numpy as np
from tdcr.calib.robot import robot_to_dict
from tdcr.control.outputs import LOCK_NAME, MANIFEST_NAME, Manifest, backup_aside, content_hash, file_sha256

__all__ = ["step_keys", "reusable_steps", "set_aside_the_rest", "load_cameras", "step_files", "session_folder",
           "write_provenance", "runs_on_disk"]

_RESULT_FIELDS = ("seed", "fps", "n_cameras", "rig", "plant", "config", "kind", "excitation_samples", "hold_s",
                  "quick", "codec", "video", "video_runs", "lead_in_s", "task_rounds", "task_samples", "task_gain", "task_spread_m")


def step_keys(robot, opts, test_traj, rig_kind: str) -> dict:
    """The input hash of every step of a session with these options.

    Parameters
    ----------
    robot : tdcr.calib.robot.Robot
    opts : tdcr.control.session.options.SessionOptions
    test_traj : tdcr.control.trajectories.Trajectory
        The test trajectory as loaded (its samples are hashed, not its file name).
    rig_kind : str

    Returns
    -------
    dict
        step name -> 64 hex digits.
    """
    common = {"robot": robot_to_dict(robot), "rig_kind": rig_kind,
              **{k: getattr(opts, k) for k in _RESULT_FIELDS}}
    if opts.config is not None and Path(opts.config).is_file():
        # a rig file edited between the runs (another camera, other limits) invalidates everything
        common["config_sha256"] = file_sha256(opts.config)
    keys = {"cameras": content_hash({"step": "cameras", **common})}
    keys["excitation"] = content_hash({"step": "excitation", "after": keys["cameras"]})
    traj = {"t_s": np.asarray(test_traj.t_s), "tip": np.asarray(test_traj.tip), "name": test_traj.name}
    # the task excitation plays the test trajectory's displacements: another trajectory, another excitation
    # --memory adds the run that identifies the memory to the task step (and the fit offers it)
    memory = {"memory": True} if opts.memory else {}
    keys["task"] = content_hash({"step": "task", "after": keys["excitation"], "trajectory": traj, **memory})
    keys["fit"] = content_hash({"step": "fit", "after": keys["task"]})
    for mode in opts.modes:
        ctrl = {"controller": opts.controller, "gains": opts.gains} if mode == "closed_loop" else {}
        faults = opts.faults.__dict__ if mode == "closed_loop" else {}
        if opts.after_fit:
            ctrl = {**ctrl, "after_fit": list(opts.after_fit)}
        keys[mode] = content_hash({"step": mode, "after": keys["fit"], "trajectory": traj, **ctrl,
                                   "faults": faults})
    return keys


_AFTER = {"excitation": "cameras", "task": "excitation", "fit": "task"}


def reusable_steps(manifest: Manifest, keys: dict) -> dict:
    """The steps whose hash matches, whose files are intact and whose upstream steps are reusable too.

    Parameters
    ----------
    manifest : Manifest
    keys : dict
        :func:`step_keys`.

    Returns
    -------
    dict
        step -> the data stored with it.
    """
    out = {}
    for step, key in keys.items():
        up = _AFTER.get(step, "fit" if step not in ("cameras",) else None)
        if up is not None and up not in out:
            continue
        data = manifest.reusable(step, key)
        if data is not None:
            out[step] = data
    return out


def step_files(manifest: Manifest, step: str) -> list[str]:
    """Top-level entries of the session folder a finished step wrote (e.g. ``cameras``, ``fit.json``).

    Parameters
    ----------
    manifest : Manifest
    step : str

    Returns
    -------
    list of str
    """
    return sorted({rel.split("/")[0] for rel in manifest.steps.get(step, {}).get("files", {})})


def set_aside_the_rest(folder, manifest: Manifest, reused: dict) -> Path | None:
    """Move everything that is not a reused step's output into a backup beside the folder (nothing is deleted).

    Parameters
    ----------
    folder : path
    manifest : Manifest
    reused : dict
        :func:`reusable_steps`.

    Returns
    -------
    Path or None
        The backup folder, if anything was moved.
    """
    folder = Path(folder)
    keep = {LOCK_NAME, MANIFEST_NAME, "session.toml", "command.txt"}   # this invocation's, just written
    for step in reused:
        keep.update(step_files(manifest, step))
    for step in list(manifest.steps):
        if step not in reused:
            manifest.forget(step)
    return backup_aside(folder, keep=tuple(keep))


def load_cameras(folder, data: dict) -> list:
    """The calibrated cameras a finished ``cameras`` step wrote.

    Parameters
    ----------
    folder : path
        The session folder.
    data : dict
        The step's manifest data (``files``: camera files relative to the folder).

    Returns
    -------
    list of tdcr.tracking.camera.Camera
    """
    from tdcr.tracking.camera import load_camera
    return [load_camera(Path(folder) / rel) for rel in data["files"]]


@contextlib.contextmanager
def session_folder(out, on_existing: str):
    """The session folder, checked, created and locked for the duration; left without a trace if nothing ran.

    Parameters
    ----------
    out : path
    on_existing : {"refuse", "resume", "force"}
        :func:`tdcr.control.outputs.prepare_session_folder`.

    Yields
    ------
    backup : Path or None
        Where ``force`` moved the old contents.
    """
    from tdcr.control.outputs import prepare_session_folder
    out = Path(out)
    created = not out.exists()
    # the folder is checked, created and locked before a rig opens: a second writer or a full disk fails now
    lock, backup = prepare_session_folder(out, on_existing)
    try:
        yield backup
    except BaseException:
        if created and lock.held and not any(p.name != LOCK_NAME for p in out.iterdir()):
            lock.release()
            out.rmdir()     # refused, or the rig could not be opened: nothing ran
        raise
    finally:
        lock.release()


def write_provenance(out: Path, files: dict) -> None:
    """``session.toml`` (the resolved configuration, replaced) and ``command.txt`` (appended) into ``out``.

    Parameters
    ----------
    out : Path
    files : dict
        name -> text.
    """
    from tdcr.control.recording import write_text_atomic
    for name, text in files.items():
        if name == "command.txt":
            with open(out / name, "a", encoding="utf-8") as f:
                f.write(text.rstrip("\n") + "\n")
        else:
            write_text_atomic(out / name, text)


def runs_on_disk(out: Path, modes) -> dict:
    """Each run folder's state as its recording.json says (a partial session's report lists them).

    Parameters
    ----------
    out : Path
    modes : sequence of str

    Returns
    -------
    dict
        run name -> {"complete": bool, "frames": int or None}.
    """
    runs = {}
    tasks = sorted((p.name for p in out.glob("excitation_task_*") if p.is_dir()),
                   key=lambda n: int(n.rsplit("_", 1)[1]) if n.rsplit("_", 1)[1].isdigit() else 0)
    for name in ("excitation", *tasks, *modes):
        p = out / name / "recording.json"
        if p.is_file():
            try:
                m = json.loads(p.read_text(encoding="utf-8"))
            except ValueError:
                m = {}
            frames = m.get("n_frames")
            if frames is None and (p.parent / "frames.csv").is_file():
                # still open when stopped: its complete rows (the header and a cut last row are not frames)
                frames = max(0, (p.parent / "frames.csv").read_bytes().count(b"\n") - 1)
            runs[name] = {"complete": bool(m.get("complete")), "frames": frames}
    return runs
