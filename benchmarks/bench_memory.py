"""Open loop with and without the robot's memory on actuator plants with hysteresis (issue 21).

The plants are the virtual rig's actuators (latency, position loop, speed limit) with a known
play (0.3 mm half-width, weight 1) or a Prandtl-Ishlinskii operator (``ActuatorParams.with_hysteresis(0)``)
between motor and tendon, driving a constant-curvature backbone with zero offsets (the tip a known
function of the true tendon displacements; deadband and encoder quantum near zero). Each model
drives ``OpenLoop`` (and ``TaskSpacePI``) through 8 seeded targets, each held 4 s; the table gives
the true tip error at the end of each hold (um, mean and max). The fitted memory is
``fit_play`` (default radii) on a 60-sample random walk of the same plant (another seed than the
targets'); the session row is ``fit_session_model(..., memory=True)`` on that walk (physics fitted
too), with whether its group selection kept the memory.

Run: ``python benchmarks/bench_memory.py``.

:func:`pi_rig` is the session's virtual rig with that Prandtl-Ishlinskii operator in its actuators, a
rig plug-in for trying ``--memory`` in a whole session:
``PYTHONPATH=benchmarks tdcr session --rig bench_memory:pi_rig --quick 8 --no-video --no-rerun --memory``.
"""

from __future__ import annotations

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.calib.hybrid import HybridModel
from tdcr.calib.hysteresis import MAX_WEIGHT, PlayOperators, fit_play
from tdcr.calib.model import CalibratedModel
from tdcr.calib.recipe import fit_session_model
from tdcr.control.controllers import Limits, OpenLoop, TaskSpacePI
from tdcr.control.rigs.virtual import open_virtual_rig
from tdcr.control.sim.actuators import ActuatorParams, Actuators

ROBOT = builtin_robot()
BACKBONE = CalibratedModel.nominal(ROBOT, kind="extensible").replace(zero=[2e-4, -1e-4, 0.0])
LIMITS = Limits.from_robot(ROBOT)
DT = 1 / 15
EXACT = dict(deadband=1e-7, encoder_resolution=1e-9)
HALF = 3e-4
PLANTS = {"play 0.3 mm": ActuatorParams.from_robot(ROBOT, backlash=2 * HALF, **EXACT),
          "PI seed 0": ActuatorParams.from_robot(ROBOT, backlash=0.0, **EXACT).with_hysteresis(0)}


def pi_rig(robot, options):
    """The session's virtual rig (``open_virtual_rig``) with ``with_hysteresis(seed)`` in its actuators.

    The rig's seed (``--seed``) draws both the plant's true parameters and its
    Prandtl-Ishlinskii operator, so each seed is another robot with another memory.

    Parameters
    ----------
    robot : Robot
    options : RigOptions

    Returns
    -------
    VirtualRig
    """
    return open_virtual_rig(robot, options, actuator_params=ActuatorParams.from_robot(robot).with_hysteresis(options.seed))


def drive(params, ctrl, targets, hold_s=4.0):
    act = Actuators(params, ROBOT.n_tendons)
    t, ends, true, enc = 0.0, [], np.zeros(3), np.zeros(3)
    for target in targets:
        for _ in range(int(round(hold_s / DT))):
            q = ctrl.step(t, target, BACKBONE.tip(true), True, enc)
            true, enc = act.step(t, q)
            t += DT
        ends.append(BACKBONE.tip(true))
    return np.linalg.norm(np.array(ends) - targets, axis=1)


def walk(params, n=60, seed=3, hold_s=3.0):
    rng = np.random.default_rng(seed)
    act = Actuators(params, ROBOT.n_tendons)
    commands = np.clip(np.cumsum(rng.uniform(-0.004, 0.004, (n, 3)), axis=0), -0.012, 0.012)
    t, q, tip = 0.0, [], []
    for c in commands:
        act.step(t, c)
        t += hold_s
        true, enc = act.step(t, None)
        q.append(enc)
        tip.append(BACKBONE.tip(true))
    return np.array(q), np.array(tip)


def main():
    targets = BACKBONE.tip(np.random.default_rng(30).uniform(-0.008, 0.008, (8, 3)))
    print("| plant | model | open loop mean / max (um) | PI closed loop mean / max (um) |")
    print("|---|---|---|---|")
    for name, params in PLANTS.items():
        q, tip = walk(params)
        if params.play_radii:
            exact = PlayOperators(params.play_radii, np.tile(params.play_weights, (3, 1)))
        else:
            exact = PlayOperators([HALF], [[MAX_WEIGHT]] * 3)
        d = BACKBONE.history_from_sequence(q)          # each tendon's last direction of motion
        session, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d, memory=True)
        plain, _ = fit_session_model(ROBOT, q, tip, "extensible", direction=d)
        kept = session.groups["groups"]["memory"]["kept"]
        models = {"no memory (the backbone alone)": BACKBONE,
                  "backlash direction, half-width exact": BACKBONE.replace(hysteresis=np.full(3, HALF))
                  if not params.play_radii else None,
                  "memory exact" + ("" if params.play_radii else f" (weight {MAX_WEIGHT})"): HybridModel(BACKBONE, memory=exact),
                  "memory fitted (fit_play)": HybridModel(BACKBONE, memory=fit_play(q, tip, BACKBONE.tip,
                                                                                     BACKBONE.jacobian)),
                  "session fit, no --memory": plain.model,
                  f"session fit --memory (memory {'kept' if kept else 'not kept'})": session.model}
        for label, model in models.items():
            if model is None:
                continue
            ol = drive(params, OpenLoop(model, LIMITS, DT), targets) * 1e6
            pi = drive(params, TaskSpacePI(model, LIMITS, dt=DT), targets, hold_s=6.0) * 1e6
            print(f"| {name} | {label} | {ol.mean():.1f} / {ol.max():.1f} | {pi.mean():.1f} / {pi.max():.1f} |")


if __name__ == "__main__":
    main()
