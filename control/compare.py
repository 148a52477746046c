"""``tdcr compare``: the RMSE table of runs, and the plots and report of a session.

Works from the recordings on disk (``recording.json`` with the trajectory's
samples, ``track.csv`` with the tracked tip, ``truth.csv`` where the rig knew
the truth), so it compares any runs: the modes of one session, or runs of
several sessions and robots. Figures (SI in JSON, mm in tables and plots):
vision-measured RMSE over the trajectory's samples (the seed paper's Eq. 8),
the true RMSE where known, mean, max and settling.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tdcr.control.exceptions import FileFormatError, InputError
from tdcr.control.memory_excitation import MEMORY_RUN
from tdcr.control.metrics import completed_holds, rmse_floor, settled_errors, summarise
from tdcr.control.recording import MODES as MODE_ORDER
from tdcr.control.recording import read_csv_table

__all__ = ["RunData", "load_run", "find_runs", "compare", "damage_line", "table", "plot_runs", "figures",
           "sample_errors", "hold_ends", "mode_colour", "MODE_COLOURS", "MODE_STYLES", "report_markdown"]


class RunData:
    """A run read back from its folder: frame times, desired, tracked and true tip, samples.

    Parameters
    ----------
    name : str
        The run (its folder's name).
    folder : Path
    t_s : ndarray (n,)
        Frame times (s).
    target : ndarray (n, 3)
        Desired tip per frame (m).
    tip_vision : ndarray (n, 3)
        Tracked tip (m).
    ok : ndarray of bool (n,)
        Frames with an accepted measurement.
    tip_true : ndarray (n, 3) or None
        The true tip where the rig knew it.
    samples_t : ndarray (k,)
        Trajectory sample times (s).
    samples_tip : ndarray (k, 3)
        Desired tip per sample (m).
    meta : dict
        recording.json.
    """

    def __init__(self, name, folder, t_s, target, tip_vision, ok, tip_true, samples_t, samples_tip, meta):
        self.name, self.folder = name, Path(folder)
        self.t_s, self.target, self.tip_vision, self.tracking_ok = t_s, target, tip_vision, ok
        self.tip_true = tip_true
        self.samples_t, self.samples_tip = samples_t, samples_tip
        self.meta = meta
        #: What is wrong with the recording's tables (a row cut mid-way, rows missing); empty when whole.
        self.damage: list[str] = []

    def summary(self) -> dict:
        """The run's figures (SI): RMSE, mean, max and settling, vision and (where known) true.

        Only the samples whose hold the data covers to its end are scored
        (:func:`tdcr.control.metrics.completed_holds`), whatever recording.json
        says; the others count in ``samples_unfinished``. ``samples_missing_vision``
        counts every sample not scored from vision (unfinished, or no accepted
        frame in its settle window).
        """
        k = len(self.samples_t)
        if not len(self.t_s):
            return {"frames": 0, "samples_total": k, "samples_unfinished": k, "samples_vision": 0,
                    "samples_missing_vision": k}
        end = self.meta.get("samples_end_s")     # holds that ended when settled: the last one's end is recorded
        last = float(end) - float(self.samples_t[-1]) if end is not None and k else None
        n, ends = completed_holds(self.samples_t, self.t_s, hold_s=last)
        out = {"frames": int(len(self.t_s)), "samples_total": k, "samples_unfinished": k - n}
        if n:
            # the last hold's settle window ends at its last frame (as the live run scores it, tdcr.control.run)
            st, sx, t_end = self.samples_t[:n], self.samples_tip[:n], min(float(ends[n - 1]), self.t_s[-1] + 1e-9)
            out.update(summarise(settled_errors(st, sx, self.t_s, self.tip_vision, self.tracking_ok, t_end=t_end),
                                 "vision"))
            if self.tip_true is not None:
                out.update(summarise(settled_errors(st, sx, self.t_s, self.tip_true, None, t_end=t_end), "true"))
        else:
            out["samples_vision"] = 0
            if self.tip_true is not None:
                out["samples_true"] = 0
        out["samples_missing_vision"] = k - out["samples_vision"]
        reach = self.meta.get("reach_distances_m")
        if n and reach is not None and len(reach) == len(self.samples_t):
            # the session's calibrated model could come no closer to these targets (tdcr.control.metrics)
            out["rmse_floor_m"] = rmse_floor(np.asarray(reach[:n], dtype=float))
        return out


def _read_table(path: Path) -> tuple[list[str], np.ndarray, bool]:
    """Columns, rows and whether the last row was cut (:func:`tdcr.control.recording.read_csv_table`)."""
    try:
        return read_csv_table(path)
    except FileNotFoundError:
        raise FileFormatError(path, None, "missing") from None
    except IsADirectoryError:
        raise FileFormatError(path, None, "a folder; expected a CSV file") from None


def _cols(head, data, path, names):
    try:
        idx = [head.index(n) for n in names]
    except ValueError as e:
        raise FileFormatError(path, str(e).split("'")[1] if "'" in str(e) else None,
                              f"missing column; expected {names}") from None
    return data[:, idx]


def load_run(folder) -> RunData:
    """Read a tracked run (a recording folder with track.csv).

    Parameters
    ----------
    folder : path
        A recording folder with recording.json (its trajectory samples) and track.csv.

    Returns
    -------
    RunData
    """
    folder = Path(folder)
    meta_path = folder / "recording.json"
    from tdcr.control.recording import read_meta
    meta = read_meta(folder)   # checks JSON and format_version
    if "samples_t_s" not in meta or "samples_tip_m" not in meta:
        raise FileFormatError(meta_path, "samples_t_s", "missing: the recording has no trajectory samples to score")
    try:
        st = np.asarray(meta["samples_t_s"], float).reshape(-1)
        sx = np.asarray(meta["samples_tip_m"], float).reshape(-1, 3)
    except (TypeError, ValueError) as e:
        raise FileFormatError(meta_path, "samples_t_s/samples_tip_m", f"expected numbers (s, m): {e}") from None
    if len(st) != len(sx):
        raise FileFormatError(meta_path, "samples_tip_m", f"{len(sx)} tips for {len(st)} sample times")
    if not (np.all(np.isfinite(st)) and np.all(np.isfinite(sx))) or np.any(np.diff(st) <= 0):
        raise FileFormatError(meta_path, "samples_t_s", "expected finite, increasing sample times (s) and finite "
                              "tips (m)")
    tables, damage = _read_tables(folder, meta)
    track = folder / "track.csv"
    head, data = tables["track"]
    t = _cols(head, data, track, ["t_s"])[:, 0]
    tip = _cols(head, data, track, ["tip_filt_x_m", "tip_filt_y_m", "tip_filt_z_m"])
    flags = _cols(head, data, track, ["lost", "coasting", "accepted"])
    ok = (flags[:, 0] == 0) & ((flags[:, 1] == 0) | (flags[:, 2] == 1)) & np.all(np.isfinite(tip), axis=1)
    target = (_cols(head, data, track, ["target_x_m", "target_y_m", "target_z_m"])
              if "target_x_m" in head else np.full_like(tip, np.nan))
    tip_true = None
    if "truth" in tables:
        truth = folder / "truth.csv"
        th, td = tables["truth"]
        tt = _cols(th, td, truth, ["t_s"])[:, 0]
        xyz = _cols(th, td, truth, ["tip_x", "tip_y", "tip_z"])
        n = min(len(tt), len(t))
        if n and not np.allclose(tt[:n], t[:n], atol=1e-6):
            raise FileFormatError(truth, "t_s", "frame times disagree with track.csv")
        t, tip, ok, target, tip_true = t[:n], tip[:n], ok[:n], target[:n], xyz[:n]
    if len(t) > 1 and np.any(np.diff(t) <= 0):
        i = int(np.flatnonzero(np.diff(t) <= 0)[0])
        raise FileFormatError(track, "t_s", f"frame times must increase, got {t[i]!r} then {t[i + 1]!r}", line=i + 3)
    run = RunData(meta.get("mode") or folder.name, folder, t, target, tip, ok, tip_true, st, sx, meta)
    run.damage = damage
    return run


#: The tables of a recording folder read by :func:`load_run` (track.csv is required, the others checked
#: for damage where present): a live run writes one row per frame to each.
TABLES = ("track", "frames", "actuators", "targets", "truth")


def _read_tables(folder: Path, meta: dict) -> tuple[dict, list[str]]:
    """Every table of the recording, and what is damaged: a row cut mid-way, or fewer rows than frames."""
    tables, damage, cut = {}, [], {}
    for name in TABLES:
        p = folder / f"{name}.csv"
        if name != "track" and not p.exists():
            continue
        cols, data, cut[name] = _read_table(p)
        tables[name] = (cols, data)
    n_frames = meta.get("n_frames")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 0:
        n_frames = max(len(d) for _, d in tables.values())   # a run killed before it wrote n_frames
    for name, (_, data) in tables.items():
        if cut[name]:
            damage.append(f"{name}.csv cut mid-row ({len(data)} of {n_frames} rows whole)")
        elif len(data) < n_frames:
            damage.append(f"{name}.csv has {len(data)} of {n_frames} rows")
    return tables, damage




def find_runs(paths) -> list[Path]:
    """Recording folders among ``paths``: a session folder contributes its mode folders in order.

    Parameters
    ----------
    paths : sequence of path
        Recording or session folders.

    Returns
    -------
    list of Path
    """
    out = []
    for p in map(Path, paths):
        if (p / "recording.json").exists() and (p / "track.csv").exists():
            out.append(p)
        elif p.is_dir():
            found = [p / m for m in MODE_ORDER if (p / m / "track.csv").exists()]
            found += sorted(q.parent for q in p.glob("*/track.csv")
                            if q.parent.name not in MODE_ORDER and not _is_excitation(q.parent.name)
                            and (q.parent / "recording.json").exists())
            if not found:
                raise InputError(f"{p}: no recording with track.csv in it (expected a session or recording folder)")
            out += found
        else:
            raise InputError(f"{p}: no such session or recording folder")
    return out


def compare(paths) -> list[dict]:
    """One summary row per run found in ``paths`` (SI).

    Parameters
    ----------
    paths : sequence of path
        Recording or session folders (:func:`find_runs`).

    Returns
    -------
    list of dict
        ``run``, ``folder`` and the run's figures (SI).
    """
    rows = []
    for folder in find_runs(paths):
        run = load_run(folder)
        label = run.name if len(paths) == 1 else f"{folder.parent.name}/{run.name}"
        summary = run.summary()
        # whatever recording.json says: damaged tables or holds the data does not finish make a part of a run
        complete = bool(run.meta.get("complete", False)) and not run.damage and not summary.get("samples_unfinished")
        row = {"run": label, "folder": str(folder), "complete": complete, **summary}
        if run.damage:
            row["damage"] = list(run.damage)
        if run.meta.get("fault"):
            row["fault"] = run.meta["fault"]
        rows.append(row)
    return rows


def damage_line(row: dict) -> str | None:
    """The one line that says a run's recording is damaged or cut short, and what was scored; None if whole.

    Parameters
    ----------
    row : dict
        From :func:`compare`.

    Returns
    -------
    str or None
    """
    unfinished, total = row.get("samples_unfinished", 0), row.get("samples_total")
    if not row.get("damage") and not unfinished:
        return None
    what = "damaged recording: " + "; ".join(row["damage"]) if row.get("damage") else "recording ends early"
    scored = row.get("samples_vision", 0)
    return (f"{row['run']}: {what}; marked incomplete: {scored} of {total} samples scored, "
            f"{total - scored} missing ({unfinished} with their hold not in the data)")


def table(rows) -> str:
    """The comparison table in mm, as the terminal shows it.

    Parameters
    ----------
    rows : list of dict
        From :func:`compare`.

    Returns
    -------
    str
    """
    head = ["run", "RMSE vision", "RMSE true", "floor", "mean true", "max true", "max vision", "settle med",
            "settle max", "samples"]
    lines = []

    def mm(v):
        return "-" if v is None else f"{v * 1e3:.2f}"

    def s(v):
        return "-" if v is None else f"{v:.2f}"
    for r in rows:
        # a run that did not finish (killed, interrupted, stopped by a fault) is marked: its figures cover a part
        mark = "" if r.get("complete", True) else " (incomplete)"
        lines.append([r["run"] + mark, mm(r.get("rmse_vision_m")), mm(r.get("rmse_true_m")), mm(r.get("rmse_floor_m")),
                      mm(r.get("mean_true_m")),
                      mm(r.get("max_true_m")), mm(r.get("max_vision_m")),
                      s(r.get("settling_median_true_s", r.get("settling_median_vision_s"))),
                      s(r.get("settling_max_true_s", r.get("settling_max_vision_s"))),
                      _samples_cell(r)])
    w = [max(len(h), *(len(l[i]) for l in lines)) if lines else len(h) for i, h in enumerate(head)]
    out = ["  ".join(h.rjust(x) if i else h.ljust(x) for i, (h, x) in enumerate(zip(head, w)))]
    out.append("  ".join(("" if i else "") + "-" * x for i, x in enumerate(w)))
    for l in lines:
        out.append("  ".join(c.rjust(x) if i else c.ljust(x) for i, (c, x) in enumerate(zip(l, w))))
    out.append("(mm; settling in s to within 1 mm, true where known; RMSE over the trajectory's samples, "
               "each taken at the end of its hold; floor: the RMSE the session's calibrated model could not beat, "
               "its targets' distances to its reachable set within the actuator limits)")
    n_inc = sum(1 for r in rows if not r.get("complete", True))
    if n_inc:
        out.append(f"{n_inc} run(s) marked (incomplete): stopped early or damaged; figures cover the samples whose "
                   "hold completed (samples: scored/total)")
    out += [line for line in map(damage_line, rows) if line]
    return "\n".join(out)


def _samples_cell(r: dict) -> str:
    n, total = r.get("samples_vision"), r.get("samples_total")
    if n is None:
        return "-"
    return str(n) if total in (None, n) else f"{n}/{total}"


# -------------------------------------------------------------------- plots

# one colour per mode, in the plots and in the rerun viewer (tdcr.control.viz)
MODE_COLOURS = {"excitation": "#1f77b4", "excitation_task": "#9467bd", "open_loop_nominal": "#d62728",
                "open_loop_calibrated": "#ff7f0e", "closed_loop": "#2ca02c"}
# line style and marker per mode: modes that overlap stay visible (dashed over solid, hollow over filled)
MODE_STYLES = {"open_loop_nominal": ("-", "s"), "open_loop_calibrated": ("--", "o"), "closed_loop": (":", "^")}
_SESSION_COLOURS = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#8c564b", "#e377c2", "#17becf", "#bcbd22"]
_MOVE_GREY = "0.75"


def mode_colour(name: str) -> str:
    """The colour of a run by its mode (task rounds share one), grey for a run that is not a mode.

    Parameters
    ----------
    name : str
        The run's name (``closed_loop``, ``excitation_task_2``).

    Returns
    -------
    str
        A ``#rrggbb`` colour.
    """
    if name.startswith("excitation_task_") or name == MEMORY_RUN:
        name = "excitation_task"
    return MODE_COLOURS.get(name, "#7f7f7f")


def _runs_as_data(runs):
    """Accept RunResult (live) or RunData (from disk), keyed by run name."""
    out = {}
    for name, r in runs.items():
        if hasattr(r, "traj"):
            out[name] = RunData(name, r.folder, r.t_s, r.target, r.tip_vision, r.tracking_ok, r.tip_true,
                                r.traj.t_s, r.traj.tip, {})
        else:
            out[name] = r
    return out


def hold_ends(run) -> np.ndarray:
    """End of each sample's hold (s): where its settled error is measured (the next sample's start).

    Parameters
    ----------
    run : RunData or RunResult

    Returns
    -------
    ndarray, shape (n,)
        For the samples the run reached (the last one ends with the run or one median hold later).
    """
    r = _runs_as_data({"run": run})["run"]
    hold = float(np.median(np.diff(r.samples_t))) if len(r.samples_t) > 1 else 1.0
    if not len(r.t_s):
        return np.zeros(0)
    n = int(np.searchsorted(r.samples_t, r.t_s[-1] + 1e-9, side="right"))
    t_end = min(r.t_s[-1] + 1e-9, r.samples_t[-1] + hold)
    return np.append(r.samples_t[1:n], t_end)


def sample_errors(run) -> dict:
    """Each sample's settled error, as the RMSE counts it, per source (``vision``, and ``true`` where known).

    Parameters
    ----------
    run : RunData or RunResult

    Returns
    -------
    dict
        Source -> :class:`tdcr.control.metrics.SampleErrors` over the samples the run reached, with the
        hold ends (:func:`hold_ends`) under key ``t_end``.
    """
    r = _runs_as_data({"run": run})["run"]
    ends = hold_ends(r)
    n = len(ends)
    out = {"t_end": ends}
    if not n:
        return out
    out["vision"] = settled_errors(r.samples_t[:n], r.samples_tip[:n], r.t_s, r.tip_vision, r.tracking_ok,
                                   t_end=ends[-1])
    if r.tip_true is not None:
        out["true"] = settled_errors(r.samples_t[:n], r.samples_tip[:n], r.t_s, r.tip_true, None, t_end=ends[-1])
    return out


def _frame_targets(r: RunData) -> np.ndarray:
    """The sample each frame's target is (the hold it is in)."""
    k = np.clip(np.searchsorted(r.samples_t, r.t_s + 1e-9, side="right") - 1, 0, len(r.samples_t) - 1)
    return r.samples_tip[k]


def _styles(data: dict) -> dict:
    """Per run: (colour, line style, marker, label). One session: colour and style by mode; several: colour
    by session (the folder's parent), line style by mode."""
    sessions = list(dict.fromkeys(r.folder.parent.name for r in data.values()))
    several = len(sessions) > 1
    out = {}
    for name, r in data.items():
        ls, marker = MODE_STYLES.get(r.name, ("-.", "D"))
        if several:
            colour = _SESSION_COLOURS[sessions.index(r.folder.parent.name) % len(_SESSION_COLOURS)]
            label = f"{r.folder.parent.name}/{r.name}"
        else:
            colour, label = mode_colour(r.name), r.name
        out[name] = (colour, ls, marker, label.replace("_", " "))
    return out


def _settled_source(errs: dict) -> tuple[str, object]:
    """The true errors where the rig knew them, else the vision ones."""
    return ("true", errs["true"]) if "true" in errs else ("vision", errs.get("vision"))


def _rmse_mm(se) -> float:
    e = se.error_m[np.isfinite(se.error_m)]
    return float(np.sqrt(np.mean(e ** 2)) * 1e3) if len(e) else float("nan")


def figures(runs: dict):
    """The two figures of :func:`plot_runs`, not saved (a test reads their artists).

    Parameters
    ----------
    runs : dict
        Run name -> RunResult or RunData.

    Returns
    -------
    (Figure, Figure)
        trajectories and errors. Artists that carry data have a ``gid``: ``settled:RUN`` (the settled tips,
        mm), ``error:RUN:norm|x|y|z`` (each sample's settled error to its target against its hold end, mm),
        ``desired`` (the targets, mm).
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = _runs_as_data(runs)
    styles = _styles(data)
    errs = {name: sample_errors(r) for name, r in data.items()}
    return _trajectory_figure(plt, data, styles, errs), _error_figure(plt, data, styles, errs)


def _trajectory_figure(plt, data, styles, errs):
    """x-z (the bending plane, the seed's Fig. 9) and y against x (out of the plane): desired, settled, moves."""
    fig, (ax, ay) = plt.subplots(1, 2, figsize=(11.0, 5.2), dpi=120, gridspec_kw={"width_ratios": [3, 2]})
    first = next(iter(data.values()))
    for a, (i, j) in ((ax, (0, 2)), (ay, (0, 1))):
        a.plot(first.samples_tip[:, i] * 1e3, first.samples_tip[:, j] * 1e3, "o", mfc="none", mec="k", ms=7,
               mew=1.2, ls="none", label="desired (targets)", gid="desired", zorder=5)
    for name, r in data.items():
        colour, ls, marker, label = styles[name]
        src = r.tip_true if r.tip_true is not None else r.tip_vision
        which, se = _settled_source(errs[name])
        for a, (i, j) in ((ax, (0, 2)), (ay, (0, 1))):
            # the path between the holds in grey: what the RMSE does not measure
            a.plot(src[:, i] * 1e3, src[:, j] * 1e3, "-", color=_MOVE_GREY, lw=0.6, zorder=1)
            if se is not None:
                # each sample's error: a segment from its target to its settled tip
                seg = np.stack([se.desired[:, [i, j]], se.measured[:, [i, j]], np.full((len(se.desired), 2), np.nan)], 1)
                a.plot(seg[..., 0].ravel() * 1e3, seg[..., 1].ravel() * 1e3, "-", color=colour, lw=0.8, alpha=0.7,
                       zorder=4)
                a.plot(se.measured[:, i] * 1e3, se.measured[:, j] * 1e3, marker=marker, ls=ls, color=colour,
                       mfc="none" if ls != "-" else colour, ms=5, lw=1.0, zorder=6, gid=f"settled:{name}",
                       label=f"{label} ({which}): RMSE {_rmse_mm(se):.2f} mm")
    ax.plot([], [], "-", color=_MOVE_GREY, lw=0.6, label="path during moves (not scored)")
    ax.set_xlabel("x (mm)")
    ax.set_ylabel("z (mm)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title("bending plane (x-z): each hold's settled tip")
    ay.set_xlabel("x (mm)")
    ay.set_ylabel("y (mm), out of the bending plane")
    ay.set_title("out of plane (y)")
    for a in (ax, ay):
        a.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.tight_layout()
    return fig


def _sample_axis(samples_t, ends, t_s) -> tuple[np.ndarray, np.ndarray]:
    """Frames and samples on a common axis: hold k (from 1) spans k - 1 .. k, whatever its length in time.

    Runs whose holds ended when the actuators settled take different times for the same samples; on
    this axis every mode's sample k lines up.

    Parameters
    ----------
    samples_t : array_like, shape (K,)
        Each hold's start as run (s).
    ends : array_like, shape (n,)
        The ends of the first n holds (s).
    t_s : array_like, shape (F,)
        Frame times (s).

    Returns
    -------
    frame_x : ndarray, shape (F,)
        NaN past the last hold's end.
    sample_x : ndarray, shape (n,)
        1 .. n.
    """
    starts, ends = np.asarray(samples_t, float)[:len(ends)], np.asarray(ends, float)
    t = np.asarray(t_s, float)
    if not len(ends):
        return np.full(len(t), np.nan), np.empty(0)
    k = np.clip(np.searchsorted(starts, t, side="right") - 1, 0, len(ends) - 1)
    frac = (t - starts[k]) / np.maximum(ends[k] - starts[k], 1e-9)
    x = np.where((t >= starts[0]) & (t <= ends[-1] + 1e-9), k + np.clip(frac, 0.0, 1.0), np.nan)
    return x, np.arange(1, len(ends) + 1, dtype=float)


def _error_figure(plt, data, styles, errs):
    """Per sample: the settled error's norm and its x, y, z components (mm) at its hold's end; frames greyed."""
    fig, axes = plt.subplots(4, 1, figsize=(9.0, 8.4), dpi=120, sharex=True,
                             gridspec_kw={"height_ratios": [1.6, 1, 1, 1]})
    lims = {c: [np.inf, -np.inf] for c in range(4)}
    for name, r in data.items():
        colour, ls, marker, label = styles[name]
        which, se = _settled_source(errs[name])
        if se is None:
            continue
        src = r.tip_true if r.tip_true is not None else np.where(r.tracking_ok[:, None], r.tip_vision, np.nan)
        frame_err = (src - _frame_targets(r)) * 1e3
        sample_err = (se.measured - se.desired) * 1e3
        frame_x, sample_x = _sample_axis(r.samples_t, errs[name]["t_end"], r.t_s)
        for c, a in enumerate(axes):
            fe = np.linalg.norm(frame_err, axis=1) if c == 0 else frame_err[:, c - 1]
            ye = np.linalg.norm(sample_err, axis=1) if c == 0 else sample_err[:, c - 1]
            # every frame's error to the target it is moving to, grey: large just after each target switch
            a.plot(frame_x, fe, "-", color=_MOVE_GREY, lw=0.5, zorder=1)
            a.plot(sample_x, ye, marker=marker, ls=ls, color=colour, mfc="none" if ls != "-" else colour, ms=4,
                   lw=1.0, zorder=5, gid=f"error:{name}:{'norm' if c == 0 else 'xyz'[c - 1]}",
                   label=f"{label} ({which}): RMSE {_rmse_mm(se):.2f} mm" if c == 0 else None)
            ok = ye[np.isfinite(ye)]
            if len(ok):
                lims[c] = [min(lims[c][0], ok.min()), max(lims[c][1], ok.max())]
    # the axes fit the settled errors (the scored ones); transients beyond them are clipped
    lo, hi = lims[0]
    if np.isfinite(lo):
        axes[0].set_yscale("log")
        axes[0].set_ylim(max(lo, 1e-3) / 1.6, hi * 1.6)
    small = min(lims[0][0], 1.0) if np.isfinite(lims[0][0]) else 1.0
    for c in (1, 2, 3):
        lo, hi = lims[c]
        if np.isfinite(lo):
            m = max(abs(lo), abs(hi), 1e-3) * 1.3
            axes[c].set_ylim(-m, m)
            if m > 20 * small:
                # modes millimetres apart in one panel: linear within the small errors, logarithmic beyond
                axes[c].set_yscale("symlog", linthresh=max(2 * small, 0.05), linscale=1.5)
        axes[c].axhline(0, color="k", lw=0.5)
    axes[0].plot([], [], "-", color=_MOVE_GREY, lw=0.5, label="every frame, to its current target (moves)")
    axes[0].set_ylabel("|error| (mm)")
    axes[0].set_title("tip error of each sample at the end of its hold (where the RMSE is measured)")
    for c, axis in ((1, "x"), (2, "y"), (3, "z")):
        axes[c].set_ylabel(f"{axis} error (mm)")
    axes[-1].set_xlabel("sample (hold k runs from k - 1 to k; each point at its hold's end)")
    for a in axes:
        a.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=7, loc="center right", framealpha=0.9)
    fig.tight_layout()
    return fig


def plot_runs(runs: dict, out) -> list[Path]:
    """trajectories.png (the settled tips against the targets, x-z and y) and errors.png (each sample's error).

    Modes have their colour, line style and marker (:data:`MODE_STYLES`); runs of several sessions are
    coloured by session and styled by mode. The path while the robot moves between targets is grey: the
    RMSE is measured at the end of each hold, where the markers are.

    Parameters
    ----------
    runs : dict
        Run name -> RunResult or RunData.
    out : path
        Folder the PNGs go to.

    Returns
    -------
    list of Path
        The files written.
    """
    import matplotlib.pyplot as plt
    out = Path(out)
    paths = [out / "trajectories.png", out / "errors.png"]
    for fig, p in zip(figures(runs), paths):
        fig.savefig(p)
        plt.close(fig)
    return paths


def _param_line(p: dict) -> str:
    """``name: value +- se unit``, rounded, in mm and degrees where the parameter is a length or an angle."""
    name, v, se = p.get("name", "?"), p.get("value"), p.get("se")
    group = str(name).split("[")[0]
    if group in ("length", "offset", "zero", "hysteresis", "marker") or name in ("base.tx", "base.ty", "base.tz"):
        scale, unit, fmt = 1e3, "mm", ".3f"
    elif group in ("rotation", "angle") or name in ("base.rx", "base.ry", "base.rz"):
        scale, unit, fmt = 180.0 / np.pi, "deg", ".3f"
    else:
        scale, unit, fmt = 1.0, "", ".4g"

    def f(x):
        return "-" if not isinstance(x, (int, float)) else format(x * scale, fmt)
    return f"- {name}: {f(v)} +- {f(se)}{(' ' + unit) if unit else ''}"


def report_markdown(report: dict) -> str:
    """report.md of a session: the table, the calibration and fit figures, events (rounded, with units).

    Parameters
    ----------
    report : dict
        report.json's content.

    Returns
    -------
    str
    """
    mm = lambda v: "-" if v is None else f"{v * 1e3:.2f}"  # noqa: E731
    num = lambda v, fmt: "-" if not isinstance(v, (int, float)) else format(v, fmt)  # noqa: E731
    lines = [f"# tdcr session: {report.get('robot')}, {report.get('rig')} rig, seed {report.get('seed')}", ""]
    if not report.get("complete", True):
        lines += [f"**Incomplete**: stopped by {report.get('stopped_by')}; finished: "
                  f"{', '.join(report.get('finished', [])) or 'nothing'}.", ""]
    if report.get("warnings"):
        lines += ["## Warnings", ""] + [f"- **WARNING**: {w}" for w in report["warnings"]] + [""]
    if report.get("after_fit"):
        lines += [f"Changed after the fit (unknown to the calibrated model): {', '.join(report['after_fit'])}.", ""]
    if report.get("verdict"):
        lines += [report["verdict"][0].upper() + report["verdict"][1:] + ".", ""]
    lines += ["| mode | RMSE vision (mm) | RMSE true (mm) | floor (mm) | max true (mm) | settling median (s) | fault |",
              "|---|---|---|---|---|---|---|"]
    for mode, s in report.get("modes", {}).items():
        lines.append(f"| {mode} | {mm(s.get('rmse_vision_m'))} | {mm(s.get('rmse_true_m'))} | "
                     f"{mm(s.get('rmse_floor_m'))} | {mm(s.get('max_true_m'))} | "
                     f"{num(s.get('settling_median_true_s'), '.2f')} | {s.get('fault') or ''} |")
    lines += _lost_lines(report.get("modes", {}))
    lines += ["", "RMSE over the trajectory's samples, each at the end of its hold (the seed paper's Eq. 8). "
              "Floor: the RMSE the calibrated model cannot beat, from its targets' distances to its reachable "
              "set within the actuator limits.", "",
              "In the plots, each marker is a sample's settled tip at the end of its hold (what the RMSE "
              "counts) and its segment the error to its target; the grey lines are every frame, moves "
              "included (the error to a target that just moved is large and not scored). errors.png gives "
              "the norm and the x, y, z components; trajectories.png the bending plane (x-z) and y.", "",
              "![trajectories](trajectories.png)", "", "![errors](errors.png)", "", "## Cameras", ""]
    for c in report.get("camera_calibration", {}).get("cameras", []):
        if "reprojection_rms_px" not in c:
            lines.append(f"- camera {c.get('camera')}: from {c.get('from', 'the rig')}")
            continue
        fe = c.get("focal_error_rel")
        ce = c.get("centre_error_m")
        lines.append(f"- camera {c.get('camera')}: reprojection {num(c.get('reprojection_rms_px'), '.3f')} px, "
                     f"focal error {num(fe * 100 if isinstance(fe, (int, float)) else None, '+.3f')} %, "
                     f"rotation error {num(c.get('rotation_error_deg'), '.3f')} deg, centre error "
                     f"{num(ce * 1e3 if isinstance(ce, (int, float)) else None, '.2f')} mm")
    f = report.get("fit", {})
    if f:
        lines += ["", "## Fit", "",
                  f"Backbone: {f.get('kind', '-')} (chosen by {f.get('chosen_by', '-')}). "
                  f"Held-out RMSE {mm(f['held_out']['rmse'])} mm on {f.get('n_test')} excitation samples "
                  f"(nominal model: {mm(f['held_out_nominal']['rmse'])} mm); fitted in {f['seconds']:.2f} s.", "",
                  "| kind | held-out RMSE (mm) | nominal held-out RMSE (mm) | cross-validated RMSE (mm) |",
                  "|---|---|---|---|"]
        for k, sc in f.get("kinds", {}).items():
            lines.append(f"| {k} | {mm(sc['held_out']['rmse'])} | {mm(sc['held_out_nominal']['rmse'])} | "
                         f"{mm(sc.get('cv_rmse'))} |")
        lines.append("")
        ex, rc = report.get("excitation", {}), report.get("reachability", {})
        if ex:
            lines.append(f"Excitation: {ex.get('samples')} settled samples, {ex.get('back_offs', 0)} back-off(s) "
                         f"(common mode at {100 * ex.get('common_mode_scale', 1):.0f} %).")
        lines += _task_lines(report.get("task_excitation"), f.get("residual"))
        if rc:
            lines.append(f"Reachability ({rc.get('model')} model): {rc.get('out_of_reach')} of {rc.get('samples')} "
                         f"targets out of reach, up to {mm(rc.get('max_distance_m'))} mm; RMSE floor "
                         f"{mm(rc.get('rmse_floor_m'))} mm.")
        lines.append("")
        for p in f.get("parameters", []) if isinstance(f.get("parameters"), list) else []:
            lines.append(_param_line(p))
    lines += ["", "## Events", ""] + [f"- {num(t, '.2f')} s: {m}" for t, m in report.get("events", [])]
    rt = report.get("robot_time_s")
    robot = (f"; robot time {rt['total']:.0f} s (excitation {rt['excitation']:.0f} s, task rounds "
             f"{rt['task_rounds']:.0f} s, test runs {rt['test_runs']:.0f} s)") if rt else ""
    lines += ["", f"Session wall time {report.get('wall_s', 0):.1f} s{robot}."]
    return "\n".join(lines) + "\n"


def _lost_lines(modes: dict) -> list:
    """report.md's line on the frames without a tip measurement, per mode that had any (report.json's counts)."""
    parts = []
    for mode, s in modes.items():
        lost = s.get("tracking_lost_frames") or 0
        if not lost:
            continue
        ep, short = s.get("lost_episodes", 0), s.get("lost_short_gaps", 0)
        what = ([f"{ep} episode(s) of lost tracking, each under Events"] if ep else []) + \
            ([f"{short} shorter gap(s), ridden out"] if short else [])
        parts.append(f"{mode} {lost} of {s.get('frames', '-')}" + (f" ({'; '.join(what)})" if what else ""))
    return ["", "Frames without a tip measurement: " + ", ".join(parts) + "."] if parts else []


def _is_excitation(name: str) -> bool:
    """A session's excitation recordings (the spiral, the task rounds, the memory's reversals): fit data, not test runs."""
    return name in ("excitation", MEMORY_RUN) or name.startswith("excitation_task_")


def _task_lines(task, residual) -> list:
    """report.md lines: the task excitation's learning curve and the residual's cross-validation."""
    lines = []
    if task and task.get("curve"):
        lines += ["", f"Task excitation: {len(task['curve'])} round(s) along the test trajectory's displacements, "
                  f"{task.get('samples')} samples; stopped: {task.get('stopped')}. Each round's error is that of "
                  "the model fitted on everything before it, on the round's new samples (held out by construction):",
                  "", "| round | samples learned from | held-out RMSE of the new round (mm) |", "|---|---|---|"]
        lines += [f"| {c['round']} | {c['samples_learned']} | {1e3 * c['held_out_rmse_m']:.3f} |" for c in task["curve"]]
        lines.append("")
    elif task:
        lines.append(f"Task excitation: {task.get('stopped')}.")
    if residual:
        cv = residual.get("cv_rmse_m", {})
        used = "used" if residual.get("chosen") else "not used (it did not beat the physics)"
        lines.append(f"Residual: {used}; cross-validated RMSE {1e3 * cv.get('random', float('nan')):.3f} mm "
                     f"(random folds), {1e3 * cv.get('blocked', float('nan')):.3f} mm (blocks), physics alone "
                     f"{1e3 * residual.get('physics_cv_rmse_m', float('nan')):.3f} mm.")
    return lines
