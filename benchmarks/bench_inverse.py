"""Closed-loop step time on the inextensible model, targets on and off its reachable surface.

The loop of a session's closed-loop run without the rig: a TaskSpacePI
controller on a calibrated inextensible model whose rod is 2.3 % shorter
than the robot file (the rod plant's seed 0), stepped through the seed's
test trajectory (its targets come from the nominal robot, so most lie off the
shorter rod's reachable surface), the measured tip being the model's own tip
of the last command plus a 1 mm offset (what the observer must absorb). Each
``controller.step`` (model tip at the encoders + inverse) is timed, in CPU
time (the step's own work, what the bound is about) and in wall time (which
on a shared machine also holds other processes' time slices).

Baseline, in the same process: the same loop with the inverse as it was
before the bounded one (damped least squares in q, every iteration run on a
target off the surface), copied below as :class:`_LegacyModel`. Target:
p99 <= 2 ms per step.
"""

from __future__ import annotations

import math
import time

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.calib.model import CalibratedModel
from tdcr.control.controllers import Limits, TaskSpacePI
from tdcr.control.trajectories import seed_bend


class _LegacyModel(CalibratedModel):
    """The inverse before the bounded one: every one of the iterations on an unreachable target."""

    def inverse(self, target, q0=None, *, q_min=None, q_max=None, pretension=5e-4, iterations=60,
                damping=1e-3, tol=1e-9):
        target = np.asarray(target, dtype=float)
        n = self.n_tendons
        stroke = self.robot.actuators.stroke
        lo = np.broadcast_to(-stroke if q_min is None else np.asarray(q_min, float), (n,))
        hi = np.broadcast_to(stroke if q_max is None else np.asarray(q_max, float), (n,))
        q = np.zeros(target.shape[:-1] + (n,)) if q0 is None else np.array(
            np.broadcast_to(q0, target.shape[:-1] + (n,)), dtype=float)
        seg_of = self.robot.tendon_segment
        m = len(self.robot.segments)
        C = np.stack([(seg_of == j) / math.sqrt(np.sum(seg_of == j)) for j in range(m)], axis=1)
        B = np.linalg.svd(np.eye(n) - C @ C.T)[0][:, : n - m]
        lam2 = (damping * self.robot.length) ** 2
        for _ in range(iterations):
            q = self._set_pretension(q, pretension, lo, hi)
            e = target - self.tip(q)
            if np.max(np.abs(e), initial=0.0) < tol:
                break
            JB = self.jacobian(q) @ B
            JJt = JB @ np.swapaxes(JB, -1, -2) + lam2 * np.eye(3)
            dz = np.einsum("...ji,...j->...i", JB, np.linalg.solve(JJt, e[..., None])[..., 0])
            q = np.clip(q + dz @ B.T, lo, hi)
        return self._set_pretension(q, pretension, lo, hi)


def _step_times(model, traj, fps, frames_per_sample):
    limits = Limits.from_robot(model.robot)
    ctrl = TaskSpacePI(model, limits, dt=1 / fps)
    offset = np.array([1e-3, 0.0, 0.0])
    times, walls, q = [], [], None
    t = 0.0
    for target in traj.tip:
        for _ in range(frames_per_sample):
            measured = None if q is None else model.tip(q) + offset
            t0, w0 = time.process_time(), time.perf_counter()
            q = ctrl.step(t, target, measured, measured is not None, q_measured=q)
            times.append(time.process_time() - t0)
            walls.append(time.perf_counter() - w0)
            t += 1 / fps
    return np.array(times[1:]), np.array(walls[1:])       # the first step only holds home


def rows(quick: bool = False) -> list[dict]:
    robot = builtin_robot()
    values = dict(kind="inextensible", length=[robot.segments[0].length * 0.977], rotation=[0.04],
                  zero=[1e-3, -5e-4, 2e-4])
    model = CalibratedModel.nominal(robot, **values)
    legacy = _LegacyModel(robot=robot, **values)
    traj = seed_bend(robot)
    traj_fast = traj
    every = 8 if quick else 2
    idx = np.arange(0, len(traj.t_s), every)
    tips_legacy = traj.tip[idx[:: 4 if quick else 2]]
    fast = _step_times(model, type(traj)(**{**traj.__dict__, "tip": traj_fast.tip[idx]}), 15.0, 6)
    slow = _step_times(legacy, type(traj)(**{**traj.__dict__, "tip": tips_legacy}), 15.0, 3)
    out = []
    # CPU time is the step's work; wall time adds whatever else the (shared) machine ran meanwhile
    for clock, k in (("CPU", 0), ("wall", 1)):
        for name, pct in (("p50", 50), ("p99", 99)):
            v, b = np.percentile(fast[k], pct) * 1e3, np.percentile(slow[k], pct) * 1e3
            out.append({"figure": f"closed-loop step {name} ({clock}), inextensible, off-surface targets"
                                  + (" (target p99 <= 2)" if name == "p99" else ""),
                        "value": v, "unit": "ms", "baseline": b, "ratio": b / v})
    return out
