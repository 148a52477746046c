"""``tdcr compare`` on recording folders written by hand, with errors known in closed form.

Each run holds 5 samples for 2 s at 15 fps. The tracked tip is off the desired
one by a constant e_k = k mm (k = 1..5) through sample k's hold, so the settled
vision error of sample k is k mm and the RMSE (the seed paper's Eq. 8) is
sqrt((1 + 4 + 9 + 16 + 25) / 5) = sqrt(11) mm; the true tip is 0.5 mm off
throughout (RMSE 0.5 mm, settled at once inside the 1 mm band).
"""

import json
import math

import cv2
import numpy as np
import pytest
from tdcr.control.compare import MODE_ORDER, compare, figures, find_runs, load_run, plot_runs, table
from tdcr.control.exceptions import FileFormatError, InputError
from tdcr.control.recording import track_columns

FPS = 15.0
HOLD = 2.0
N_SAMPLES = 5
SAMPLES_T = np.arange(N_SAMPLES) * HOLD
SAMPLES_TIP = np.stack([0.01 * np.arange(N_SAMPLES), np.full(N_SAMPLES, -0.041), 0.22 - 0.002 * np.arange(N_SAMPLES)],
                       1)
VISION_ERR = 1e-3 * np.arange(1, N_SAMPLES + 1)            # per sample, along the direction below
DIRECTION = np.array([2.0, -1.0, 2.0]) / 3.0                # a unit vector
TRUE_OFFSET = np.array([0.0, 0.0, 0.5e-3])
RMSE_VISION = math.sqrt(np.mean(VISION_ERR ** 2))           # sqrt(11) mm
NAMES = ["disk1", "tip"]
N_CAMERAS = 2


def write_run(folder, mode, *, vision_scale=1.0, lost_frames=(), truncate=False, drop_column=None, complete=True):
    """A recording folder: recording.json, track.csv (tracked tip) and truth.csv (true tip).

    ``lost_frames`` are flagged lost and carry a tip 1 m off (they must not count);
    ``truncate`` appends half a line, as a killed run leaves it.
    """
    folder.mkdir(parents=True)
    (folder / "recording.json").write_text(json.dumps(
        {"format_version": 1, "mode": mode, "complete": complete,
         "samples_t_s": SAMPLES_T.tolist(), "samples_tip_m": SAMPLES_TIP.tolist()}), encoding="utf-8")
    t = np.arange(int(N_SAMPLES * HOLD * FPS)) / FPS
    k = np.minimum((t / HOLD).astype(int), N_SAMPLES - 1)
    vision = SAMPLES_TIP[k] + vision_scale * VISION_ERR[k, None] * DIRECTION
    truth = SAMPLES_TIP[k] + TRUE_OFFSET
    head = track_columns(NAMES, N_CAMERAS)
    rows = []
    for i, ti in enumerate(t):
        lost = i in lost_frames
        tip = vision[i] + (1.0 if lost else 0.0)
        r = dict.fromkeys(head, 0.0)
        r.update({"frame": i, "t_s": ti, "tip_filt_x_m": tip[0], "tip_filt_y_m": tip[1], "tip_filt_z_m": tip[2],
                  "tip_filt_sx_m": 1e-4, "tip_filt_sy_m": 1e-4, "tip_filt_sz_m": 1e-4, "detected": int(not lost),
                  "accepted": int(not lost), "coasting": int(lost), "lost": int(lost), "nis": 1.0,
                  "target_x_m": SAMPLES_TIP[k[i], 0], "target_y_m": SAMPLES_TIP[k[i], 1],
                  "target_z_m": SAMPLES_TIP[k[i], 2]})
        rows.append([repr(float(r[c])) for c in head if c != drop_column])
    cols = [c for c in head if c != drop_column]
    text = ",".join(cols) + "\n" + "".join(",".join(r) + "\n" for r in rows)
    if truncate:
        text += ",".join(rows[-1][: len(cols) // 2])
    (folder / "track.csv").write_text(text, encoding="utf-8")
    lines = ["t_s,tip_x,tip_y,tip_z"] + [",".join(repr(float(v)) for v in (ti, *p)) for ti, p in zip(t, truth)]
    (folder / "truth.csv").write_text("\n".join(lines) + "\n", encoding="utf-8")
    return folder


def test_rmse_of_a_run_is_the_closed_form(tmp_path):
    run = write_run(tmp_path / "run", "closed_loop")
    [row] = compare([run])
    assert row["run"] == "closed_loop" and row["frames"] == N_SAMPLES * HOLD * FPS
    assert row["samples_vision"] == row["samples_true"] == N_SAMPLES
    assert row["rmse_vision_m"] == pytest.approx(RMSE_VISION, rel=1e-9)
    assert row["mean_vision_m"] == pytest.approx(3e-3, rel=1e-9)
    assert row["max_vision_m"] == pytest.approx(5e-3, rel=1e-9)
    assert row["rmse_true_m"] == pytest.approx(0.5e-3, rel=1e-9)
    assert row["max_true_m"] == pytest.approx(0.5e-3, rel=1e-9)
    assert row["settling_median_true_s"] == 0.0
    # 1..5 mm off all hold long: never inside the 1 mm band (1 mm is on its edge)
    assert row["unsettled_vision"] >= N_SAMPLES - 1


def test_lost_frames_do_not_count_and_a_truncated_last_line_is_ignored(tmp_path):
    # the last 3 frames of sample 2's settling window are flagged lost and 1 m off
    window_end = int(3 * HOLD * FPS)
    lost = set(range(window_end - 3, window_end))
    clean = compare([write_run(tmp_path / "clean", "closed_loop")])[0]
    dirty = compare([write_run(tmp_path / "dirty", "closed_loop", lost_frames=lost, truncate=True)])[0]
    assert dirty["rmse_vision_m"] == pytest.approx(clean["rmse_vision_m"], rel=1e-12)
    assert dirty["frames"] == clean["frames"]
    assert len(load_run(tmp_path / "dirty").t_s) == N_SAMPLES * HOLD * FPS


def _session(root, modes=MODE_ORDER, scale=1.0):
    for m in modes:
        write_run(root / m, m, vision_scale=scale)
    write_run(root / "excitation", "excitation")
    write_run(root / "zz_extra", "zz_extra", vision_scale=scale)
    return root


def test_find_runs_of_a_session_lists_the_modes_in_order(tmp_path):
    s = _session(tmp_path / "session", modes=("closed_loop", "open_loop_nominal", "open_loop_calibrated"))
    found = find_runs([s])
    assert [p.name for p in found] == [*MODE_ORDER, "zz_extra"]   # modes first, in order; excitation left out
    assert find_runs([s / "excitation"]) == [s / "excitation"]     # asked for by name, it is a recording
    with pytest.raises(InputError, match="no such session"):
        find_runs([tmp_path / "nowhere"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match="no recording"):
        find_runs([tmp_path / "empty"])


def test_compare_rows_and_table_of_two_sessions(tmp_path):
    a = _session(tmp_path / "a", scale=1.0)
    b = _session(tmp_path / "b", scale=2.0)
    rows = compare([a, b])
    assert [r["run"] for r in rows] == [f"{s}/{m}" for s in "ab" for m in (*MODE_ORDER, "zz_extra")]
    for r in rows:
        scale = 1.0 if r["run"].startswith("a/") else 2.0
        assert r["rmse_vision_m"] == pytest.approx(scale * RMSE_VISION, rel=1e-9)
    text = table(rows).splitlines()
    assert text[0].split()[:3] == ["run", "RMSE", "vision"]
    line = next(l for l in text if l.startswith("b/closed_loop"))
    cells = line.split()
    assert cells[1] == f"{2 * RMSE_VISION * 1e3:.2f}" and cells[2] == "0.50"   # vision, true (mm)
    assert cells[3] == "-"                      # these runs recorded no reachability floor
    assert cells[5] == "0.50" and cells[6] == f"{2 * 5:.2f}"                    # max true, max vision
    assert cells[-1] == str(N_SAMPLES)


def test_an_incomplete_run_is_marked_in_the_table_and_the_rows(tmp_path):
    """recording.json complete: false (a run killed or interrupted): its figures cover a part, said so."""
    done = write_run(tmp_path / "a" / "closed_loop", "closed_loop")
    cut = write_run(tmp_path / "b" / "closed_loop", "closed_loop", complete=False, truncate=True)
    rows = compare([done, cut])
    assert [r["complete"] for r in rows] == [True, False]
    text = table(rows).splitlines()
    marked = [l.split()[0:2] for l in text if l.startswith(("a/closed_loop ", "b/closed_loop "))]
    assert marked == [["a/closed_loop", f"{RMSE_VISION * 1e3:.2f}"], ["b/closed_loop", "(incomplete)"]]
    assert text[-2].startswith("1 run(s) marked (incomplete)")
    # its track.csv ends mid-row: said in one line naming the file
    assert text[-1].startswith("b/closed_loop: damaged recording: track.csv cut mid-row")


def test_a_missing_column_names_the_file_and_the_column(tmp_path):
    run = write_run(tmp_path / "run", "closed_loop", drop_column="tip_filt_y_m")
    with pytest.raises(FileFormatError, match="tip_filt_y_m") as e:
        compare([run])
    assert e.value.path == run / "track.csv" and e.value.field == "tip_filt_y_m"
    assert str(e.value).startswith(str(run / "track.csv"))


def _artist(fig, gid, panel=None):
    axes = fig.axes if panel is None else [fig.axes[panel]]
    [line] = [a for ax in axes for a in ax.get_lines() if a.get_gid() == gid]
    return np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)


def test_plots_draw_each_samples_settled_error_and_its_components(tmp_path):
    """The error figure's markers are the samples' settled errors at their hold ends, in closed form: the
    vision error of sample k is k mm along DIRECTION (truth.csv removed), the true one 0.5 mm along z."""
    s = _session(tmp_path / "session")
    (s / "closed_loop" / "truth.csv").unlink()
    runs = {p.name: load_run(p) for p in find_runs([s]) if p.name in MODE_ORDER}
    traj_fig, err_fig = figures(runs)
    x, norm = _artist(err_fig, "error:closed_loop:norm")
    # sample k at k on the plot's sample axis (its hold's end), whatever time the hold took
    assert np.array_equal(x, np.arange(1, len(SAMPLES_T) + 1)) and np.allclose(norm, VISION_ERR * 1e3)
    for c, axis in enumerate("xyz"):
        _, comp = _artist(err_fig, f"error:closed_loop:{axis}")
        assert np.allclose(comp, VISION_ERR * 1e3 * DIRECTION[c])
        _, true = _artist(err_fig, f"error:open_loop_nominal:{axis}")    # truth known: the true error
        assert np.allclose(true, TRUE_OFFSET[c] * 1e3)
    # the settled tips of the trajectory figure: x-z in the first panel, x-y in the second
    xs, zs = _artist(traj_fig, "settled:closed_loop", panel=0)
    settled = SAMPLES_TIP + VISION_ERR[:, None] * DIRECTION
    assert np.allclose(xs, settled[:, 0] * 1e3) and np.allclose(zs, settled[:, 2] * 1e3)
    _, ys = _artist(traj_fig, "settled:closed_loop", panel=1)
    assert np.allclose(ys, settled[:, 1] * 1e3)
    # the modes are told apart by line style too, so a mode under another stays visible
    styles = {m: next(a for a in err_fig.axes[0].get_lines() if a.get_gid() == f"error:{m}:norm").get_linestyle()
              for m in MODE_ORDER}
    assert len(set(styles.values())) == len(MODE_ORDER)


def test_compare_of_several_sessions_colours_by_session_and_styles_by_mode(tmp_path):
    a, b = _session(tmp_path / "a"), _session(tmp_path / "b", scale=2.0)
    runs = {f"{p.parent.name}/{p.name}": load_run(p) for p in find_runs([a, b]) if p.name in MODE_ORDER}
    _, err_fig = figures(runs)
    lines = {a.get_gid(): a for a in err_fig.axes[0].get_lines() if a.get_gid()}
    for m in MODE_ORDER:
        la, lb = lines[f"error:a/{m}:norm"], lines[f"error:b/{m}:norm"]
        assert la.get_color() != lb.get_color() and la.get_linestyle() == lb.get_linestyle()
    assert len({lines[f"error:a/{m}:norm"].get_color() for m in MODE_ORDER}) == 1
    paths = plot_runs(runs, tmp_path)
    assert [p.name for p in paths] == ["trajectories.png", "errors.png"]
    assert all(cv2.imread(str(p)).std() > 10 for p in paths)      # drawn on, not a blank canvas


def test_compare_from_disk_reproduces_the_live_run(tmp_path):
    """A real run (virtual rig, one rendered camera, FrameTracker, open loop on the nominal model):
    what compare reads back from its recording gives the figures the run computed live."""
    from tdcr.calib import builtin_robot
    from tdcr.calib.model import CalibratedModel
    from tdcr.control.controllers import Limits, OpenLoop
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs import RigOptions, open_rig
    from tdcr.control.run import run_trajectory
    from tdcr.control.trajectories import seed_bend
    robot = builtin_robot()
    rig = open_rig("virtual", robot, RigOptions(n_cameras=1, fps=FPS))
    cams = rig.true_cameras
    traj = seed_bend(robot, kappa_max=1.5, n_samples=6, duration=15.0)
    live = run_trajectory("open_loop_nominal", rig, make_eyes(cams, robot),
                          OpenLoop(CalibratedModel.nominal(robot, kind="extensible"), Limits.from_robot(robot), 1 / FPS),
                          traj, tmp_path / "open_loop_nominal", cameras=cams, video=False, progress=False)
    [row] = compare([tmp_path])
    assert row["run"] == "open_loop_nominal" and row["frames"] == live.summary["frames"] == len(live.t_s)
    assert row["samples_true"] == row["samples_vision"] == len(traj.t_s)
    for key, value in live.summary.items():
        if key in row and isinstance(value, float):
            assert row[key] == pytest.approx(value, rel=1e-12, abs=1e-15), key
    # the nominal open loop misses by millimetres on this rig: the figures are not trivially zero
    assert row["rmse_true_m"] > 1e-3


def test_the_error_plot_puts_every_modes_sample_k_at_k_whatever_its_holds_took():
    """Holds of 2 s (planned) and of 0.5-1.5 s (ended when settled) map to the same unit intervals."""
    from tdcr.control.compare import _sample_axis
    planned_starts, planned_ends = np.array([0.0, 2.0, 4.0]), np.array([2.0, 4.0, 6.0])
    settled_starts, settled_ends = np.array([0.0, 1.5, 2.0]), np.array([1.5, 2.0, 3.0])
    for starts, ends in ((planned_starts, planned_ends), (settled_starts, settled_ends)):
        mid = (starts + ends) / 2
        t = np.concatenate([starts, mid, [ends[-1], ends[-1] + 1.0]])
        x, xs = _sample_axis(starts, ends, t)
        np.testing.assert_allclose(xs, [1, 2, 3])
        np.testing.assert_allclose(x[:3], [0, 1, 2])             # each hold's start
        np.testing.assert_allclose(x[3:6], [0.5, 1.5, 2.5])       # its middle
        assert x[6] == pytest.approx(3.0) and np.isnan(x[7])     # the last hold's end; past it, nothing
