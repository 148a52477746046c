"""The calibration session end to end on the virtual rig (slow: a few quick sessions).

Acceptance of issue 6 at the quick size: the modes' true-tip errors in the
right order of magnitude, vision agreeing with truth, faults survived with
nothing lost, and the .rrd read back with rerun's own reader.
"""

import json

import numpy as np
import pytest
import rerun as rr
from tdcr.calib import builtin_robot
from tdcr.control.compare import compare, load_run
from tdcr.control.recording import read_recording
from tdcr.control.session import Faults, SessionOptions, run_session

pytestmark = pytest.mark.slow
ROBOT = builtin_robot()


@pytest.fixture(scope="module")
def lossy_session(tmp_path_factory):
    """A quick session whose closed-loop run loses the tip for 2 s mid-run."""
    out = tmp_path_factory.mktemp("session")
    opts = SessionOptions(seed=1, quick=8, faults=Faults(lost_tracking=(20.0, 2.0)), progress=False)
    return out, run_session(out, ROBOT, opts)


def test_modes_improve_in_order_and_vision_agrees_with_truth(lossy_session):
    out, report = lossy_session
    m = report["modes"]
    nominal, calibrated, closed = (m[k]["rmse_true_m"] for k in ("open_loop_nominal", "open_loop_calibrated",
                                                                 "closed_loop"))
    assert nominal >= 5e-3                     # something to calibrate (the seed's range)
    # the spring backbone shortens under its excitation's common mode: the data choose the extensible model
    assert report["fit"]["kind"] == "extensible" and set(report["fit"]["kinds"]) == {"extensible", "inextensible"}
    assert calibrated < nominal / 3            # the fit bought most of it
    assert calibrated <= 0.6e-3                # issue 14: backlash, the task rounds and the residual (1.2 mm before)
    assert closed < calibrated
    # the task rounds: each predicted before it was learned, on more samples than the last; the first paid
    curve = report["task_excitation"]["curve"]
    learned = [c["samples_learned"] for c in curve]
    assert len(curve) >= 2 and learned == sorted(learned) and len(set(learned)) == len(learned)
    assert curve[1]["held_out_rmse_m"] < curve[0]["held_out_rmse_m"]
    assert report["fit"]["n_train"] + report["fit"]["n_test"] == report["excitation"]["samples"] + sum(
        c["round_samples"] for c in curve)
    fit = json.loads((out / "fit.json").read_text())
    assert fit["model"]["format"] == "tdcr.hybrid_model"
    assert any(p["name"].startswith("hysteresis[") for p in fit["parameters"])
    # away from the 2 s blackout (and the hold after it, spent converging) the loop is on target
    run = load_run(out / "closed_loop")
    from tdcr.control.metrics import settled_errors
    e = settled_errors(run.samples_t, run.samples_tip, run.t_s, run.tip_true)
    clear = (run.samples_t + 2.0 <= 20.0) | (run.samples_t >= 24.0)
    assert np.sqrt(np.mean(e.error_m[clear] ** 2)) <= 0.5e-3
    for k in m:
        assert abs(m[k]["rmse_vision_m"] - m[k]["rmse_true_m"]) <= 0.2e-3
    # report.json is the file, compare recomputes the same figures from the recordings on disk
    on_disk = json.loads((out / "report.json").read_text())
    rows = {r["run"]: r for r in compare([out])}
    for k in m:
        assert on_disk["modes"][k]["rmse_true_m"] == pytest.approx(m[k]["rmse_true_m"])
        assert rows[k]["rmse_true_m"] == pytest.approx(m[k]["rmse_true_m"], rel=1e-6)
    for name in ("report.md", "trajectories.png", "errors.png", "fit.json", "cameras/camera0.yaml"):
        assert (out / name).stat().st_size > 0
    # --video-runs tests (the default): a video per camera of every test run, none of the fit's runs
    for k in m:
        assert sorted(p.name for p in (out / k).glob("video_cam*")) == ["video_cam0.mkv", "video_cam1.mkv"]
    fit_runs = ["excitation"] + [f"excitation_task_{i + 1}" for i in range(len(curve))]
    assert all((out / r / "track.csv").is_file() and not list((out / r).glob("video_cam*")) for r in fit_runs)


def test_lost_tracking_holds_resumes_and_is_flagged(lossy_session):
    out, report = lossy_session
    s = report["modes"]["closed_loop"]
    assert s["fault"] is None and s["lost_episodes"] >= 1
    assert s["tracking_lost_frames"] >= int(2.0 * 15) - 2   # 2 s at 15 fps, give or take the gate
    # the injected 2 s blackout is one episode; any other is one of the rig's random occlusions (short)
    import re
    backs = [float(m.group(1)) for _, msg in report["events"]
             if (m := re.search(r"closed_loop t=[\d.]+ s: tracking back after ([\d.]+) s", msg))]
    assert len(backs) == s["lost_episodes"]
    assert sum(1.9 <= b <= 2.2 for b in backs) == 1 and all(b < 1.0 for b in backs if not 1.9 <= b <= 2.2)
    run = load_run(out / "closed_loop")
    blind = (run.t_s >= 20.1) & (run.t_s < 21.9)
    assert not np.any(run.tracking_ok[blind])                 # flagged, not silently guessed
    rec = read_recording(out / "closed_loop")
    q = np.stack([rec.column("actuators", f"q_cmd_{i}") for i in range(3)], 1)
    t_q = rec.column("actuators", "t_s")
    t_tg = rec.column("targets", "t_s")
    tg = np.stack([rec.column("targets", a) for a in "xyz"], 1)
    switches = t_tg[1:][np.any(np.diff(tg, axis=0) != 0, axis=1)]
    t_next = switches[(switches > 20.4) & (switches < 21.6)][0]   # the sample that starts inside the blackout
    held = (t_q >= 20.2) & (t_q < t_next)                     # blind, same target: no tip measurement acted on
    # the observer and the goal hold; only the deadband lead may still settle its width on the encoders, one
    # way per tendon and within its bound (a side flip, the limit cycle this once caught, reverses the sign)
    dq = np.diff(q[held], axis=0)
    assert np.all((dq >= -1e-12).all(axis=0) | (dq <= 1e-12).all(axis=0))
    assert np.ptp(q[held], axis=0).max() <= 5e-4
    moved = (t_q >= t_next) & (t_q < 21.9)                    # blind, the next sample: followed on the model
    assert np.abs(q[moved][-1] - q[held][-1]).max() > 1e-4    # 0.66 mm (holding: 0)
    assert rec.complete and len(rec.column("frames", "t_s")) == len(rec.column("truth", "t_s"))


def test_session_rrd_holds_every_entity(lossy_session):
    out, _ = lossy_session
    chunks = list(rr.chunk.RrdReader(out / "session.rrd").store().stream())
    entities = {str(c.entity_path) for c in chunks}
    for mode in ("open_loop_nominal", "open_loop_calibrated", "closed_loop"):
        for e in (f"/world/{mode}/tip", f"/world/{mode}/tip_3sigma", f"/world/{mode}/target",
                  f"/world/{mode}/desired_path", f"/world/{mode}/model_tip", f"/world/{mode}/backbone/true",
                  f"/world/{mode}/backbone/model", f"/world/{mode}/backbone/measured", f"/errors/{mode}/true_mm",
                  f"/errors/{mode}/vision_mm", f"/errors/{mode}/settled_true_mm"):
            assert e in entities, e
    # camera frames share one path per camera (each run's timeline shows its own frames)
    assert {"/log", "/world/cameras/cam0", "/world/cameras/cam1", "/cameras/cam0/image",
            "/cameras/cam1/detections"} <= entities
    assert not list(out.glob("*.rrd.part"))                   # the workers' parts were merged


def test_the_robot_time_is_what_the_runs_recorded_and_what_the_plan_said(lossy_session):
    from tdcr.control.session.plan import robot_time
    from tdcr.control.trajectories import load_test_trajectory
    out, report = lossy_session
    rt = report["robot_time_s"]
    rounds = [f"excitation_task_{c['round']}" for c in report["task_excitation"]["curve"]]
    runs = {"excitation": ["excitation"], "task_rounds": rounds, "test_runs": list(report["modes"])}
    for part, names in runs.items():       # each run's frames at the rig's rate, counted again from its table
        frames = sum(len(read_recording(out / n).column("frames", "t_s")) for n in names)
        assert rt[part] == pytest.approx(frames / 15.0)
    assert rt["total"] == pytest.approx(sum(rt[p] for p in runs))
    # the plan printed at the start is the planned holds: an upper bound of the runs whose holds end once
    # settled (the excitation, the open loops), and the closed loop's own length to a frame
    plan = robot_time(ROBOT, SessionOptions(seed=1, quick=8), load_test_trajectory("seed", ROBOT))
    assert rt["excitation"] <= plan["excitation_s"] + 1 / 15 + 1e-9
    assert rt["test_runs"] <= len(report["modes"]) * plan["test_run_s"] + 3 / 15 + 1e-9
    closed = len(read_recording(out / "closed_loop").column("frames", "t_s")) / 15.0
    assert closed == pytest.approx(plan["test_run_s"], abs=1 / 15 + 1e-9)
    assert "robot time" in (out / "report.md").read_text()


def test_the_nominal_open_loop_started_before_the_fit_is_the_one_run_after_it(lossy_session, tmp_path, monkeypatch):
    """The nominal open loop starts beside the excitation with a guess of the fit's backbone; a wrong guess is
    run again with the kind the fit chose, and gives the figures of the right guess to the bit.
    """
    from tdcr.control.session import parallel
    _, report = lossy_session
    assert any("open_loop_nominal: started beside the excitation" in msg for _, msg in report["events"])
    chosen = report["fit"]["kind"]
    monkeypatch.setattr(parallel, "_expected_kind", lambda ctx: "inextensible" if chosen == "extensible" else
                        "extensible")
    opts = SessionOptions(seed=1, quick=8, faults=Faults(lost_tracking=(20.0, 2.0)), progress=False, video=False,
                          rerun=False, modes=("open_loop_nominal", "open_loop_calibrated"))
    again = run_session(tmp_path, ROBOT, opts)
    assert again["fit"]["kind"] == chosen
    assert any(f"run again with the nominal {chosen} backbone" in msg for _, msg in again["events"])
    for mode in ("open_loop_nominal", "open_loop_calibrated"):
        assert again["modes"][mode]["rmse_true_m"] == report["modes"][mode]["rmse_true_m"]
        assert again["modes"][mode]["rmse_vision_m"] == report["modes"][mode]["rmse_vision_m"]
    assert not list(tmp_path.glob("*.rrd.part"))


def test_stalled_actuator_stops_the_run_safely_within_a_second(tmp_path):
    opts = SessionOptions(seed=2, quick=True, modes=("closed_loop",), video=False, rerun=False, progress=False,
                          task_rounds=0, faults=Faults(stall=(2, 9.1)))  # seized while moving toward a new sample
    report = run_session(tmp_path, ROBOT, opts)
    s = report["modes"]["closed_loop"]
    assert s["fault"] and "actuator 2 stalled" in s["fault"]
    rec = read_recording(tmp_path / "closed_loop")
    t_stop = rec.column("frames", "t_s")[-1]
    assert 9.1 < t_stop <= 10.1                               # detected within 1 s of seizing
    assert not rec.complete and rec.meta["fault"] == s["fault"]
    n = len(rec.column("frames", "t_s"))                      # every table holds every frame up to the stop
    assert n == len(rec.column("actuators", "t_s")) == len(rec.column("truth", "t_s"))
    assert len(load_run(tmp_path / "closed_loop").t_s) == n


def test_target_beyond_the_stroke_is_clamped_and_reported(tmp_path):
    # straight, then a tip that needs more than the actuators' +-75 mm, then straight again
    csv_path = tmp_path / "far.csv"
    csv_path.write_text("t_s,x_m,y_m,z_m\n0,0,-0.041,0.22\n4,0.21,-0.041,-0.02\n10,0,-0.041,0.22\n")
    opts = SessionOptions(seed=0, modes=("closed_loop",), video=False, rerun=False, progress=False,
                          trajectory=str(csv_path), lead_in_s=0.0, excitation_samples=18, task_rounds=0)
    report = run_session(tmp_path / "s", ROBOT, opts)
    s = report["modes"]["closed_loop"]
    assert s["fault"] is None and s["saturated_steps"] > 0      # clamped at the stroke, counted
    rec = read_recording(tmp_path / "s" / "closed_loop")
    q = np.stack([rec.column("actuators", f"q_cmd_{i}") for i in range(3)], 1)
    assert np.all(np.abs(q) <= ROBOT.actuators.stroke / 2 + 1e-12)
    dq = np.abs(np.diff(q, axis=0)).max()
    assert dq <= ROBOT.actuators.speed / 15 + 1e-12               # and never faster than the actuators go
    events = " ".join(msg for _, msg in report["events"])
    assert "out of reach within the actuator limits" in events  # reported, not silent
