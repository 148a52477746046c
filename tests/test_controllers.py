"""The controllers on real models and a real virtual rig, no mocks.

The controllers' model is the nominal extensible CC model of the built-in robot;
the "plant" is the same model with perturbed parameters (3 % longer, offsets
5 % short, the tendon pattern turned 0.05 rad, zero offsets of up to 1 mm),
stepped as ``p = plant.tip(q)`` each frame, so the mismatch is known and the
figures are exact. The stall detector runs on the VirtualRig (no renderer).
"""

import math
from dataclasses import replace

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.model import CalibratedModel
from tdcr.control.controllers import CONTROLLERS, Limits, OpenLoop, ResolvedRate, TaskSpacePI, make_controller
from tdcr.control.exceptions import InputError, RigFault
from tdcr.control.rigs.virtual import VirtualRig
from tdcr.control.run import StallDetector
from tdcr.control.trajectories import seed_bend

ROBOT = builtin_robot()
MODEL = CalibratedModel.nominal(ROBOT, kind="extensible")
PLANT = MODEL.replace(length=MODEL.length * 1.03, offset=MODEL.offset * 0.95, rotation=[0.05],
                      zero=[1e-3, -0.5e-3, 0.2e-3])
LIMITS = Limits.from_robot(ROBOT)
FPS = 15.0
DT = 1 / FPS
SPEED = ROBOT.actuators.speed
# reachable tendon displacements (m): a small and a large bend
Q_SMALL = np.array([0.0, 0.001, 0.002])
Q_LARGE = np.array([0.0, 0.004, 0.020])


def _fd_jacobian(model, q, h=1e-6):
    """Central-difference d tip / d q (3, n) of ``model`` at ``q``."""
    return np.stack([(model.tip(q + h * e) - model.tip(q - h * e)) / (2 * h) for e in np.eye(len(q))], axis=1)


def _drive(ctrl, target, n, *, t0=0.0, q_act=None, actuator_speed=None):
    """Step ``ctrl`` n frames on PLANT; returns (errors (n,), tips (n, 3), commands (n, n_tendons), q_act).

    With ``actuator_speed`` the plant's actuators follow the command at most
    speed * DT a frame (they lag the command) and the encoder reading fed back
    is where they are; without, they are where commanded.
    """
    q_act = np.zeros(ROBOT.n_tendons) if q_act is None else np.array(q_act, float)
    meas = PLANT.tip(q_act)
    errs, tips, cmds = [], [], []
    for k in range(n):
        q = ctrl.step(t0 + k * DT, target, meas, True, q_measured=q_act)
        if actuator_speed is None:
            q_act = np.array(q, float)
        else:
            q_act = q_act + np.clip(q - q_act, -actuator_speed * DT, actuator_speed * DT)
        meas = PLANT.tip(q_act)
        errs.append(np.linalg.norm(meas - target))
        tips.append(meas)
        cmds.append(np.array(q, float))
    return np.array(errs), np.array(tips), np.array(cmds), q_act


def _frames_to_travel(q_from, q_to):
    """Frames the actuators need at full speed to go from q_from to q_to."""
    return int(math.ceil(np.max(np.abs(np.asarray(q_to) - q_from)) / (SPEED * DT)))


# ------------------------------------------------------------------ open loop

def test_open_loop_reproduces_the_models_inverse():
    rng = np.random.default_rng(0)
    for _ in range(5):
        q_true = rng.uniform(-0.015, 0.015, ROBOT.n_tendons)
        target = MODEL.tip(q_true)
        ctrl = OpenLoop(MODEL, LIMITS, DT)
        expected = MODEL.inverse(target, None, q_min=LIMITS.q_min, q_max=LIMITS.q_max, pretension=LIMITS.pretension)
        # commands slew from the rig's homed zero at the actuators' speed, then sit on the inverse
        for k in range(_frames_to_travel(np.zeros(3), expected) + 1):
            q = ctrl.step(k * DT, target, measured=target + 0.05, tracking_ok=True)   # the measurement is ignored
            assert k > 0 or np.max(np.abs(q)) <= SPEED * DT + 1e-15
        np.testing.assert_allclose(q, expected, rtol=0, atol=1e-10)   # iterative solves (tip tol 1e-9 m), warm-started
        assert np.max(np.abs(MODEL.tip(q) - target)) < 1e-9
        assert ctrl.stats.saturated_steps == 0


# ------------------------------------------------------------ task-space PI

def test_pi_converges_on_the_mismatched_plant():
    target = MODEL.tip(Q_LARGE)
    # the open loop on this plant misses by millimetres: the mismatch is real
    assert np.linalg.norm(PLANT.tip(MODEL.inverse(target)) - target) > 3e-3
    q_need = PLANT.inverse(target)
    n = _frames_to_travel(np.zeros(3), q_need) + 30
    errs, *_ = _drive(TaskSpacePI(MODEL, LIMITS, dt=DT), target, n)
    assert errs[-1] < 1e-4


def test_pi_does_not_wind_up_while_the_actuators_slew():
    """A step the actuators need 50+ frames for settles as cleanly as one they do in 5.

    The controller's own slew limit is off, so its command runs ahead of the
    actuators; an integrator on the tip error would wind up while they slew
    and overshoot. The observer (model error at the encoder positions) must not.
    """
    free = Limits(LIMITS.q_min, LIMITS.q_max, LIMITS.pretension)          # speed = inf
    start = PLANT.tip(np.zeros(3))
    figures = {}
    for name, q_goal in (("small", Q_SMALL), ("large", Q_LARGE)):
        target = MODEL.tip(q_goal)
        n_travel = _frames_to_travel(np.zeros(3), PLANT.inverse(target))
        errs, tips, _, _ = _drive(TaskSpacePI(MODEL, free, dt=DT), target, n_travel + 120, actuator_speed=SPEED)
        inside = np.flatnonzero(errs < 1e-4)
        assert len(inside), f"{name} step never came within 0.1 mm"
        first = inside[0]
        assert first <= n_travel + 30, f"{name} step: {first} frames to 0.1 mm, the travel needs {n_travel}"
        d = (target - start) / np.linalg.norm(target - start)
        figures[name] = {"after": errs[first:].max(), "final": errs[-1], "overshoot": np.max((tips - target) @ d)}
    assert figures["large"]["final"] < 1e-6 and figures["small"]["final"] < 1e-6
    # once in, it stays in: no wound-up integral carries it out again
    assert figures["large"]["after"] < 1e-4
    # along the step, the large one overshoots no more than 0.2 mm (5 frames of actuator travel would be 1.9 mm)
    assert figures["large"]["overshoot"] < 2e-4


# ----------------------------------------------------------- lost tracking

@pytest.mark.parametrize("cls", [TaskSpacePI, ResolvedRate])
def test_lost_tracking_holds_resumes_and_faults_after_the_timeout(cls):
    ctrl = cls(MODEL, LIMITS, dt=DT, lost_timeout_s=3.0)
    target = MODEL.tip(Q_SMALL)
    _, _, cmds, q_act = _drive(ctrl, target, 60)
    held = cmds[-1].copy()
    t = 60 * DT
    # 1 s lost, with a wild measurement that must not be acted on
    for _k in range(15):
        q = ctrl.step(t, target, PLANT.tip(q_act) + 0.02, False, q_measured=q_act)
        np.testing.assert_array_equal(q, held)
        t += DT
    assert ctrl.stats.lost_episodes == 1 and ctrl.stats.lost_steps == 15
    assert "lost" in ctrl.stats.events[-1][1] and ctrl.stats.events[-1][0] == pytest.approx(60 * DT)
    # resumes: a new target is reached again
    target2 = MODEL.tip(Q_SMALL * 1.5)
    errs, _, cmds, q_act = _drive(ctrl, target2, 150, t0=t, q_act=q_act)
    assert "back after 1.00 s" in ctrl.stats.events[-1][1]
    assert errs[-1] < 1e-4
    t += 150 * DT
    # lost again, for good (the filter coasts: a stale estimate, flagged): RigFault on the
    # first frame more than lost_timeout_s after the loss
    t_lost, held, stale = t, cmds[-1].copy(), PLANT.tip(q_act)
    with pytest.raises(RigFault, match="tracking lost"):
        for k in range(200):
            t_now = t_lost + k * DT
            q = ctrl.step(t_now, target2, stale, False, q_measured=q_act)
            np.testing.assert_array_equal(q, held)
    assert t_now - t_lost > 3.0 and t_now - DT - t_lost <= 3.0
    assert ctrl.stats.lost_episodes == 2


# ------------------------------------------------------------------ limits

def test_slew_never_moves_a_tendon_faster_than_the_speed():
    rng = np.random.default_rng(1)
    lim = Limits(np.full(3, -0.075), np.full(3, 0.075), 0.0, 0.0057)
    for _ in range(200):
        q_prev = rng.uniform(-0.05, 0.05, 3)
        q = q_prev + rng.normal(0, 1, 3) * 10 ** rng.uniform(-5, -2)
        dt = rng.uniform(0.01, 0.2)
        out = lim.slew(q, q_prev, dt)
        step = out - q_prev
        assert np.max(np.abs(step)) <= lim.speed * dt * (1 + 1e-12)
        if np.max(np.abs(q - q_prev)) <= lim.speed * dt:
            np.testing.assert_array_equal(out, q)             # within reach: untouched
        else:
            # scaled as a whole: the direction in tendon space is kept, the worst tendon at full speed
            np.testing.assert_allclose(np.cross(step, q - q_prev), 0, atol=1e-15)
            assert np.max(np.abs(step)) == pytest.approx(lim.speed * dt, rel=1e-12)


def test_a_far_target_is_approached_at_the_actuator_speed():
    ctrl = OpenLoop(MODEL, LIMITS, DT)
    ctrl.step(0.0, MODEL.tip(np.zeros(3)))
    target = MODEL.tip(Q_LARGE)
    prev = ctrl.q.copy()
    for k in range(1, 80):
        q = ctrl.step(k * DT, target)
        assert np.max(np.abs(q - prev)) <= SPEED * DT * (1 + 1e-12)
        prev = q.copy()
    assert np.max(np.abs(MODEL.tip(prev) - target)) < 1e-9        # and gets there (travel: 53 frames)


def test_clamp_keeps_commands_in_the_stroke_and_counts_saturation():
    rng = np.random.default_rng(2)
    lim = Limits(np.full(3, -0.002), np.full(3, 0.003), 0.0)
    q = rng.uniform(-0.01, 0.01, (500, 3))
    c = lim.clamp(q)
    assert np.all(c >= lim.q_min) and np.all(c <= lim.q_max)
    inside = np.all((q >= lim.q_min) & (q <= lim.q_max), axis=1)
    np.testing.assert_array_equal(c[inside], q[inside])

    # resolved rate toward a target that needs 20 mm on a 3 mm stroke: pinned at the bound, counted
    ctrl = ResolvedRate(MODEL, lim, dt=DT)
    _, _, cmds, _ = _drive(ctrl, MODEL.tip(Q_LARGE), 100)
    assert np.all(cmds >= lim.q_min) and np.all(cmds <= lim.q_max)
    assert np.any(np.isclose(cmds[-1], lim.q_max, rtol=0, atol=1e-15))
    assert ctrl.stats.saturated_steps > 50
    # and none on a reachable target with the whole stroke
    ctrl = ResolvedRate(MODEL, LIMITS, dt=DT)
    _drive(ctrl, MODEL.tip(Q_SMALL), 100)
    assert ctrl.stats.saturated_steps == 0


@pytest.mark.parametrize("cls", [OpenLoop, TaskSpacePI])
def test_open_loop_and_pi_count_saturation_at_the_stroke(cls):
    lim = Limits(np.full(3, -0.002), np.full(3, 0.003), 0.0)
    ctrl = cls(MODEL, lim, dt=DT)
    _, _, cmds, _ = _drive(ctrl, MODEL.tip(Q_LARGE), 5)   # each step a 60-iteration inverse that cannot reach it
    assert np.all(np.isclose(cmds[-1], lim.q_max, rtol=0, atol=1e-15))     # pinned at the stroke ...
    assert ctrl.stats.saturated_steps > 0                                    # ... and counted


def test_pi_follows_a_new_target_on_its_model_while_blind():
    # a target that changes while tracking is lost is followed on the model with the last correction
    # (the open loop, corrected), not held: holding stopped a slew half way through a 1 s occlusion
    ctrl = TaskSpacePI(MODEL, LIMITS, dt=DT)
    _, _, _, q_act = _drive(ctrl, MODEL.tip(Q_SMALL), 60)
    bias = ctrl.bias.copy()
    target2 = MODEL.tip(Q_SMALL * 1.5)
    for k in range(30):
        q = ctrl.step((60 + k) * DT, target2, PLANT.tip(q_act) + 0.02, False, q_measured=q_act)
        q_act = q
    np.testing.assert_array_equal(ctrl.bias, bias)                       # nothing measured was used
    np.testing.assert_allclose(MODEL.tip(q), target2 - bias, atol=1e-9)   # arrived on the corrected model
    # where the observer's estimate still holds (a small move) the plant is on target too: 0.19 mm, uncorrected 6.5
    assert np.linalg.norm(PLANT.tip(q) - target2) < 0.1 * np.linalg.norm(PLANT.tip(MODEL.inverse(target2)) - target2)
    assert ctrl.stats.lost_episodes == 1 and "carrying on" in ctrl.stats.events[-1][1]


@pytest.mark.parametrize("cls", [TaskSpacePI, ResolvedRate])
def test_a_lost_track_given_as_no_measurement_also_times_out(cls):
    ctrl = cls(MODEL, LIMITS, dt=DT, lost_timeout_s=1.0)
    _, _, _, q_act = _drive(ctrl, MODEL.tip(Q_SMALL), 30)
    with pytest.raises(RigFault):
        for k in range(60):
            ctrl.step(30 * DT + k * DT, MODEL.tip(Q_SMALL), None, False, q_measured=q_act)


# ------------------------------------------------------------ resolved rate

def test_resolved_rate_converges_on_the_mismatched_plant():
    target = MODEL.tip(Q_LARGE)
    ctrl = ResolvedRate(MODEL, LIMITS, dt=DT)
    n = _frames_to_travel(np.zeros(3), PLANT.inverse(target)) + 100
    errs, *_ = _drive(ctrl, target, n)
    assert errs[-1] < 1e-4
    assert ctrl.kind == "closed_loop_rr"


def test_broyden_converges_from_a_wrong_jacobian_and_learns_the_plants():
    """The controller's model has tendon offsets 30 % too large (its J is ~25 % off); Broyden's
    update moves J toward the plant's finite-difference Jacobian as the robot moves."""
    wrong = MODEL.replace(offset=MODEL.offset * 1.3)
    ctrl = ResolvedRate(wrong, LIMITS, dt=DT, broyden=True)
    assert ctrl.kind == "closed_loop_broyden"
    q_act, t, ratios = None, 0.0, []
    for q_goal in ([0, 0.004, 0.012], [0.006, 0, 0.003], [0, 0.010, 0]):
        target = MODEL.tip(np.array(q_goal))
        errs, _, _, q_act = _drive(ctrl, target, 200, t0=t, q_act=q_act)
        t += 200 * DT
        assert errs[-1] < 1e-4
        J_plant = _fd_jacobian(PLANT, q_act)
        ratios.append(np.linalg.norm(ctrl.J - J_plant) / np.linalg.norm(wrong.jacobian(q_act) - J_plant))
    assert all(r < 1 for r in ratios)
    assert ratios[-1] < 0.9


def test_make_controller_by_name_and_rejects_unknown_names():
    kinds = {"open_loop": "open_loop", "pi": "closed_loop_pi", "resolved_rate": "closed_loop_rr",
             "broyden": "closed_loop_broyden"}
    assert set(CONTROLLERS) == set(kinds)
    for name, kind in kinds.items():
        assert make_controller(name, MODEL, LIMITS).kind == kind
    with pytest.raises(InputError, match="'pid'.*broyden"):
        make_controller("pid", MODEL, LIMITS)


# ----------------------------------------------------------- stall detector

def test_stall_detector_flags_a_jammed_actuator_within_a_second():
    rig = VirtualRig(ROBOT, seed=0, fps=FPS)
    rig.start()
    det = StallDetector(ROBOT.n_tendons, FPS)
    pull = seed_bend(ROBOT).q[40]          # the peak bend: tendon 2 pulled by 44 mm
    t_jam, found = 1.0, None
    for i in range(int(3 * FPS)):
        t = i / FPS
        if i == int(t_jam * FPS):
            rig.actuators.jam(2)
        rig.command(t, np.zeros(3) if t < t_jam else pull)
        s = rig.read()
        bad = det.update(s.q_cmd, s.q_enc)
        if bad is not None:
            found = (s.t_s, bad)
            break
    assert found is not None and found[1] == 2
    # the detector needs its window of frames (0.5 s) and flags within 1 s
    assert (det.window - 1) / FPS - 1e-9 <= found[0] - t_jam <= 1.0


def test_stall_detector_never_flags_healthy_actuators_over_the_seed_run():
    rig = VirtualRig(ROBOT, seed=0, fps=FPS)
    traj = seed_bend(ROBOT)
    rig.start()
    det = StallDetector(ROBOT.n_tendons, FPS)
    moved = 0.0
    for i in range(int((traj.duration + 2.0) * FPS) + 1):
        t = i / FPS
        rig.command(t, traj.at(t)[1])
        s = rig.read()
        assert det.update(s.q_cmd, s.q_enc) is None, f"healthy actuator flagged at t = {s.t_s:.2f} s"
        moved = max(moved, np.max(np.abs(s.q_enc)))
    assert moved > 0.04                  # the actuators did move (44 mm at the peak), and held between samples


# ------------------------------------------ in a run: rendered rig, real tracking

def _run(tmp_path, name, *, faults=None, stall=None):
    """The PI controller on the nominal model driving a short gentle bend (holds of 3 s) on the
    virtual rig (seed 0, one rendered camera, the tip tracked by FrameTracker); a RunResult."""
    from tdcr.control.eyes import make_eyes
    from tdcr.control.rigs import Faults, RigOptions, open_rig
    from tdcr.control.run import run_trajectory
    rig = open_rig("virtual", ROBOT, RigOptions(n_cameras=1, fps=FPS))
    rig.inject(Faults(lost_tracking=(faults or Faults()).lost_tracking, stall=stall))
    cams = rig.true_cameras
    traj = seed_bend(ROBOT, kappa_max=1.5, n_samples=6, duration=15.0)
    return run_trajectory(name, rig, make_eyes(cams, ROBOT), TaskSpacePI(MODEL, LIMITS, dt=DT), traj,
                          tmp_path / name, cameras=cams, video=False, progress=False)


def test_a_run_rides_out_a_short_loss_of_tracking_and_stops_on_a_long_one(tmp_path):
    import json

    from tdcr.control.rigs import Faults
    clean = _run(tmp_path, "clean")
    short = _run(tmp_path, "short", faults=Faults(lost_tracking=(4.0, 1.0)))
    assert clean.fault is None and short.fault is None and clean.events == []
    # the command for frame k is decided on the estimate after frame k-1: the loss is seen one frame late
    assert [e[0] for e in short.events] == pytest.approx([4.0 + DT, 5.0 + DT])
    assert "tracking lost" in short.events[0][1] and "back after 1.00 s" in short.events[1][1]
    assert short.summary["lost_episodes"] == 1 and short.summary["tracking_lost_frames"] == FPS * 1.0
    # held through the loss, the run ends as well as the clean one (the loss is inside a 3 s hold)
    assert short.summary["rmse_true_m"] == pytest.approx(clean.summary["rmse_true_m"], abs=1e-4)

    long = _run(tmp_path, "long", faults=Faults(lost_tracking=(4.0, 5.0)))
    assert long.fault is not None and "tracking lost" in long.fault
    # stopped on the first frame more than lost_timeout_s (3 s) after the loss was seen, before its read:
    # the last frame recorded is the one before
    t_fault = 4.0 + DT + 3.0 + DT
    assert f"at t = {t_fault:.2f} s" in long.fault and long.t_s[-1] == pytest.approx(t_fault - DT)
    meta = json.loads((tmp_path / "long" / "recording.json").read_text())
    assert meta["complete"] is False and "tracking lost" in meta["fault"]


def _gaps(ok, t_s):
    """Gaps in the recorded tracking as the controller saw them (frame k's flag at step k + 1, so the last
    frame's is never seen): (start time of each gap the controller saw, its duration to its last blind step,
    closed?), counted from the recording alone."""
    seen = ok[:-1]
    first = int(np.argmax(seen)) if seen.any() else len(seen)
    out, k = [], first
    while k < len(seen):
        if seen[k]:
            k += 1
            continue
        j = k
        while j < len(seen) and not seen[j]:
            j += 1
        out.append((t_s[k + 1], t_s[j] - t_s[k + 1], j < len(seen)))
        k = j
    return out


@pytest.mark.parametrize("lost_s", [0.3, 1.0])
def test_a_runs_lost_tracking_events_summary_and_report_count_the_same_episodes(tmp_path, caplog, lost_s):
    import logging

    from tdcr.control.compare import report_markdown
    from tdcr.control.rigs import Faults
    caplog.set_level(logging.INFO, logger="tdcr.control.run")
    run = _run(tmp_path, "lossy", faults=Faults(lost_tracking=(4.0, lost_s)))
    s, gate = run.summary, TaskSpacePI.blind_after_s
    assert run.fault is None and not np.any(run.tracking_ok[(run.t_s >= 4.0 + 1e-6) & (run.t_s < 4.0 + lost_s - 1e-6)])
    gaps = _gaps(run.tracking_ok, run.t_s)
    long = [g for g in gaps if g[1] >= gate - 1e-9]
    short = [g for g in gaps if g[1] < gate - 1e-9 and g[2]]
    # the injected loss is one of them: an episode when it outlasts the gate, a short gap when not
    assert any(abs(g[0] - (4.0 + DT)) < 1e-6 for g in (long if lost_s > gate else short))
    # events, summary and the recording's own flags: one count of episodes, one of short gaps
    lost_ev = [t for t, msg in run.events if msg.startswith("tracking lost")]
    back_ev = [t for t, msg in run.events if msg.startswith("tracking back")]
    assert s["lost_episodes"] == len(lost_ev) == len(long) and len(back_ev) == sum(g[2] for g in long)
    assert lost_ev == pytest.approx([g[0] for g in long])          # each dated at the start of its gap
    assert s["lost_short_gaps"] == len(short) and s["tracking_lost_frames"] == int(np.sum(~run.tracking_ok))
    # said once, at INFO, with the same counts; report.md repeats them
    said = [r for r in caplog.records if "without a tip measurement" in r.getMessage()]
    assert len(said) == 1 and said[0].levelno == logging.INFO
    assert f"{s['tracking_lost_frames']} of {s['frames']} frames" in said[0].getMessage()
    assert (f"{s['lost_episodes']} episode(s)" in said[0].getMessage()) == bool(s["lost_episodes"])
    assert (f"{s['lost_short_gaps']} shorter gap(s)" in said[0].getMessage()) == bool(s["lost_short_gaps"])
    md = report_markdown({"modes": {"closed_loop": s}})
    assert f"closed_loop {s['tracking_lost_frames']} of {s['frames']}" in md
    assert (f"{s['lost_episodes']} episode(s) of lost tracking" in md) == bool(s["lost_episodes"])


def test_a_run_stops_within_a_second_of_a_jammed_actuator_being_asked_to_move(tmp_path):
    from tdcr.control.run import StallDetector
    t_jam = 4.0
    run = _run(tmp_path, "stall", stall=(2, t_jam))
    assert run.fault is not None and run.fault.startswith("actuator 2 stalled")
    after = run.t_s >= t_jam + 0.1                 # past the command latency and the last travel
    # the jammed motor does not move ...
    assert np.ptp(run.q_enc[after, 2]) == 0
    # ... and is flagged within 1 s of being commanded away from where it is stuck
    asked = np.flatnonzero(after & (np.abs(run.q_cmd[:, 2] - run.q_enc[:, 2]) > StallDetector(3, FPS).min_error))
    assert len(asked)
    assert run.t_s[-1] - run.t_s[asked[0]] <= 1.0


# ------------------------------------------------------------ the model's sigma

def _with_sigma(sigma):
    """The nominal model with a stated predictive sigma (m, the same on every axis and everywhere)."""
    return replace(MODEL, sigma=sigma)


def test_the_observer_gain_is_a_kalman_gain_on_the_models_sigma():
    R = 3e-5
    for sigma in (1e-6, 1e-4, 1e-3):
        ctrl = TaskSpacePI(_with_sigma(sigma), LIMITS, dt=DT, vision_std_m=R)
        first = ctrl._observer_gain(np.zeros(3), True, True)
        # P = sigma^2 + Q, K = P / (P + R^2) with Q = kp^2 R^2 / (1 - kp)
        P = sigma ** 2 + ctrl.kp ** 2 * R ** 2 / (1 - ctrl.kp)
        np.testing.assert_allclose(first, P / (P + R ** 2))
        for _ in range(200):
            K = ctrl._observer_gain(np.zeros(3), False, True)
        # at one set-point the random walk's steady gain is kp, whatever the model's sigma
        np.testing.assert_allclose(K, ctrl.kp, rtol=1e-6)
        if sigma >= 1e-3:
            assert np.all(first > 0.99)                # an unsure model: the first frame takes vision whole
    # without a sigma (the CalibratedModel has no predict) the gain is kp
    assert TaskSpacePI(MODEL, LIMITS, dt=DT)._observer_gain(np.zeros(3), True, True) == 0.4


def test_where_the_model_is_unsure_the_loop_leans_on_vision():
    """A 1 mm model error appears at a new set-point: an unsure model re-learns it in fewer frames."""
    target = MODEL.tip(Q_SMALL)
    frames = {}
    for sigma in (1e-5, 2e-3):
        ctrl = TaskSpacePI(_with_sigma(sigma), LIMITS, dt=DT, pass_gain=0.0)
        q = ctrl.step(0.0, target)
        for k in range(1, 60):                          # settled on the exact model
            q = ctrl.step(k * DT, target, MODEL.tip(q), True, q_measured=q)
        shift = np.array([1e-3, 0.0, 0.0])              # the robot now sits 1 mm off the model
        target2 = MODEL.tip(Q_LARGE)
        n = None
        for k in range(60, 400):
            q = ctrl.step(k * DT, target2, MODEL.tip(q) + shift, True, q_measured=q)
            if np.linalg.norm(ctrl.bias - shift) < 1e-4 and n is None:
                n = k - 60
        frames[sigma] = n
    # sure: the gain stays at kp (4 frames to within 0.1 mm); unsure: the first frame takes vision whole
    assert frames[2e-3] is not None and frames[1e-5] is not None, frames
    assert frames[2e-3] <= 1 < 3 <= frames[1e-5], frames
