"""Controllers: tendon displacement commands from a desired tip and the tracked tip.

A controller is stepped once per camera frame by a run (tdcr.control.run):
``step(t_s, target, measured, tracking_ok) -> q`` with positions in the base
frame (m) and displacements in m (positive = pulled). They rely on a model
with the interface of :class:`tdcr.calib.model.CalibratedModel`:

- ``tip(q) -> (..., 3)``, ``jacobian(q) -> (..., 3, n)``,
- ``inverse(target, q0=None, *, q_min, q_max, pretension) -> q``.

Three kinds, simplest first (DESIGN.md, "Closed-loop options"):

- :class:`OpenLoop`: the model's inverse kinematics, nothing fed back;
- :class:`TaskSpacePI`: the inverse of a corrected target ``p* + Kp e + Ki int e``,
  e = p* - p_measured, with anti-windup (the integral freezes while the command
  saturates and is bounded);
- :class:`ResolvedRate`: ``dq = J^+ (Kp e + Ki int e) dt`` with damped least
  squares, J from the model or estimated online by Broyden's update.

The closed-loop ones guard against lost tracking (hold the last command, then
raise :class:`~tdcr.control.exceptions.RigFault` after ``lost_timeout_s``), tendon
slack (a minimum pretension on each segment's least-pulled tendon, applied by
the model's inverse or by shifting each segment's common mode) and actuator
limits (commands clamped to [q_min, q_max]; clamping counted).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from tdcr.control.exceptions import InputError, RigFault

__all__ = ["Limits", "OpenLoop", "TaskSpacePI", "ResolvedRate", "make_controller", "CONTROLLERS"]


@dataclass(frozen=True)
class Limits:
    """Command limits: per-tendon displacement range (m) and minimum pretension (m).

    ``pretension`` is the displacement kept on the least-pulled tendon of each
    segment beyond the straight pose, so that no tendon goes slack.
    """

    q_min: np.ndarray
    q_max: np.ndarray
    pretension: float = 0.0

    @classmethod
    def from_robot(cls, robot, *, pretension: float = 0.5e-3, centre: float | None = None):
        """Symmetric stroke about the straight pose: q in [-stroke/2, stroke/2] (m)."""
        half = robot.actuators.stroke / 2 if centre is None else centre
        n = robot.n_tendons
        return cls(np.full(n, -half), np.full(n, robot.actuators.stroke - half), pretension)

    def clamp(self, q):
        return np.clip(q, self.q_min, self.q_max)


@dataclass
class ControllerStats:
    """What a run reports about its controller."""

    steps: int = 0
    saturated_steps: int = 0
    lost_steps: int = 0
    lost_episodes: int = 0
    windup_frozen_steps: int = 0
    events: list = field(default_factory=list)


class _Controller:
    kind = "base"

    def __init__(self, model, limits: Limits):
        self.model = model
        self.limits = limits
        self.stats = ControllerStats()
        self.q = None

    def _inverse(self, target, q0):
        return self.model.inverse(target, q0, q_min=self.limits.q_min, q_max=self.limits.q_max,
                                  pretension=self.limits.pretension)

    def _clamped(self, q):
        qc = self.limits.clamp(q)
        if np.any(qc != q):
            self.stats.saturated_steps += 1
        return qc

    def reset(self):
        self.q = None


class OpenLoop(_Controller):
    """Open loop: q = model.inverse(target). Measurements are ignored."""

    kind = "open_loop"

    def step(self, t_s, target, measured=None, tracking_ok=True):
        self.stats.steps += 1
        target = np.asarray(target, dtype=float)
        self.q = self._clamped(self._inverse(target, self.q))
        return self.q


class _Feedback(_Controller):
    """Shared lost-tracking and integral bookkeeping of the closed-loop controllers."""

    def __init__(self, model, limits, *, kp, ki, integral_limit, lost_timeout_s, dt):
        super().__init__(model, limits)
        if not (kp >= 0 and ki >= 0 and dt > 0 and lost_timeout_s > 0):
            raise InputError(f"controller gains must be >= 0 and dt, lost_timeout_s > 0; got kp={kp}, ki={ki}, "
                             f"dt={dt}, lost_timeout_s={lost_timeout_s}")
        self.kp, self.ki, self.dt = float(kp), float(ki), float(dt)
        self.integral_limit = float(integral_limit)
        self.lost_timeout_s = float(lost_timeout_s)
        self.integral = np.zeros(3)
        self._lost_since = None
        self._last_target = None

    def reset(self):
        super().reset()
        self.integral[:] = 0
        self._lost_since = None

    def _tracking(self, t_s, tracking_ok):
        """True to act on the measurement; hold while lost; raise after the timeout."""
        if tracking_ok:
            if self._lost_since is not None:
                self.stats.events.append((t_s, f"tracking back after {t_s - self._lost_since:.2f} s; resuming"))
                self._lost_since = None
            return True
        self.stats.lost_steps += 1
        if self._lost_since is None:
            self._lost_since = t_s
            self.stats.lost_episodes += 1
            self.stats.events.append((t_s, "tracking lost; holding the last command"))
        elif t_s - self._lost_since > self.lost_timeout_s:
            raise RigFault(f"tracking lost for {t_s - self._lost_since:.2f} s (> {self.lost_timeout_s:.2f} s) "
                           f"at t = {t_s:.2f} s; stopped with the actuators held")
        return False

    def _integrate(self, e, saturated):
        """int e dt, frozen while the command saturates (anti-windup) and bounded."""
        if saturated:
            self.stats.windup_frozen_steps += 1
            return
        self.integral = np.clip(self.integral + e * self.dt, -self.integral_limit, self.integral_limit)


class TaskSpacePI(_Feedback):
    """Task-space PI correction around the model's inverse kinematics.

    q = inverse(p* + Kp e + Ki int e dt), e = p* - p_measured: the model does the
    large motion (feedforward), feedback removes what the model gets wrong.
    """

    kind = "closed_loop_pi"

    def __init__(self, model, limits, *, kp=0.3, ki=1.0, integral_limit=0.01, lost_timeout_s=3.0, dt=1 / 30):
        super().__init__(model, limits, kp=kp, ki=ki, integral_limit=integral_limit,
                         lost_timeout_s=lost_timeout_s, dt=dt)

    def step(self, t_s, target, measured=None, tracking_ok=True):
        self.stats.steps += 1
        target = np.asarray(target, dtype=float)
        if self.q is None or measured is None or not self._tracking(t_s, tracking_ok and measured is not None):
            if self.q is None or measured is not None:  # first step, or nothing to feed back yet
                self.q = self._clamped(self._inverse(target, self.q))
            return self.q
        e = target - np.asarray(measured, dtype=float)
        q_raw = self._inverse(target + self.kp * e + self.ki * self.integral, self.q)
        q = self._clamped(q_raw)
        self._integrate(e, saturated=bool(np.any(q != q_raw)))
        self.q = q
        return q


class ResolvedRate(_Feedback):
    """Resolved-rate control: dq = J^+_lambda (Kp e + Ki int e) dt.

    ``J^+_lambda = J^T (J J^T + lambda^2 I)^-1`` (damped least squares) stays
    bounded near singular poses. With ``broyden=True`` J starts from the model
    and is corrected online from observed motion (Broyden's rank-one update),
    ``J += (dp - J dq) dq^T / (dq^T dq)``, applied only when dq is large enough
    to be seen above tracking noise.
    """

    kind = "closed_loop_rr"

    def __init__(self, model, limits, *, kp=2.0, ki=0.5, integral_limit=0.01, damping=0.02,
                 lost_timeout_s=3.0, dt=1 / 30, broyden=False, broyden_min_step=2e-4):
        super().__init__(model, limits, kp=kp, ki=ki, integral_limit=integral_limit,
                         lost_timeout_s=lost_timeout_s, dt=dt)
        self.damping = float(damping)
        self.broyden = bool(broyden)
        self.broyden_min_step = float(broyden_min_step)
        self.J = None
        self._last = None  # (q, measured) at the last Broyden anchor

    @property
    def kind(self):
        return "closed_loop_broyden" if self.broyden else "closed_loop_rr"

    def step(self, t_s, target, measured=None, tracking_ok=True):
        self.stats.steps += 1
        target = np.asarray(target, dtype=float)
        if self.q is None:
            self.q = self._clamped(self._inverse(target, None))
            return self.q
        if measured is None or not self._tracking(t_s, tracking_ok and measured is not None):
            return self.q
        measured = np.asarray(measured, dtype=float)
        if self.J is None or not self.broyden:
            self.J = np.asarray(self.model.jacobian(self.q), dtype=float)
        elif self._last is not None:
            dq = self.q - self._last[0]
            if np.linalg.norm(dq) > self.broyden_min_step:
                dp = measured - self._last[1]
                self.J = self.J + np.outer(dp - self.J @ dq, dq) / (dq @ dq)
                self._last = (self.q.copy(), measured)
        if self._last is None:
            self._last = (self.q.copy(), measured)
        e = target - measured
        v = self.kp * e + self.ki * self.integral
        JJt = self.J @ self.J.T + self.damping**2 * np.eye(3)
        dq = self.J.T @ np.linalg.solve(JJt, v) * self.dt
        q_raw = self.q + dq
        q = self._clamped(self._with_pretension(q_raw))
        self._integrate(e, saturated=bool(np.any(np.abs(q - q_raw) > 1e-12)))
        self.q = q
        return q

    def _with_pretension(self, q):
        """Shift each segment's common mode so its least-pulled tendon keeps the pretension.

        For an inextensible backbone the common mode does not move the robot;
        it only sets tension.
        """
        seg = getattr(self.model, "tendon_segment", None)
        if seg is None or self.limits.pretension is None:
            return q
        q = np.array(q, dtype=float)
        for j in np.unique(seg):
            own = seg == j
            rest = self.model.rest_offsets[own] if hasattr(self.model, "rest_offsets") else 0.0
            q[own] += max(0.0, self.limits.pretension - np.min(q[own] - rest))
        return q


CONTROLLERS = {
    "open_loop": OpenLoop,
    "pi": TaskSpacePI,
    "resolved_rate": ResolvedRate,
    "broyden": lambda model, limits, **kw: ResolvedRate(model, limits, broyden=True, **kw),
}


def make_controller(name: str, model, limits: Limits, **options):
    """A controller by name: ``open_loop``, ``pi``, ``resolved_rate`` or ``broyden``."""
    try:
        cls = CONTROLLERS[name]
    except KeyError:
        raise InputError(f"unknown controller {name!r}; choose one of {sorted(CONTROLLERS)}") from None
    return cls(model, limits, **options)
