"""The virtual rig's linear tendon actuators.

Sits between a controller's commanded tendon displacements and the plant:
commanded q -> (clamped) set-point -> command latency -> position loop with
deadband and speed limit -> motor position -> backlash -> (optionally) a
Prandtl-Ishlinskii operator -> true tendon displacement (what the plant sees);
the encoder reads the motor side, before the backlash, quantised to its
resolution, so encoder and truth differ the way they do on a real rig.

The Prandtl-Ishlinskii option (``play_radii``, ``play_weights``; drawn from a
seed by :meth:`ActuatorParams.with_hysteresis`) is rate-independent
hysteresis beyond the one play: the tendon end follows the backlash's output
u through plays y_k of radii r_k, ``x = u + sum_k w_k (y_k - u)``, the
memory of :mod:`tdcr.calib.hysteresis` (friction along the tendon's sheath
that grows with the size of a reversal until it saturates).

Actuator coordinate: ``a = home + q`` (m), within ``[0, stroke]``; q > 0 pulls
the tendon. ``home`` is where the straight robot sits (mid-stroke by default),
because bending releases the antagonist tendons (q < 0). Commands outside the
stroke are clamped to it; commands asking for more than the speed limit since
the previous command are executed at the limit (the position loop saturates).
Both are counted (:attr:`Actuators.clamp_counts`) and logged as warnings
(rate-limited in simulated time, never silent); so is a stall, when the tendon
tension the plant reports reaches the actuator's stall force.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, replace

import numpy as np
from tdcr.control.exceptions import InputError

__all__ = ["ActuatorParams", "Actuators"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ActuatorParams:
    """Linear actuator with a position loop (the seed's Phidget 1065 + linear actuators).

    Attributes
    ----------
    stroke : float
        Travel (m).
    speed : float
        Speed limit (m/s).
    home : float
        Actuator position of tendon displacement q = 0 (m).
    deadband : float
        The position loop stops when |error| <= deadband and restarts when it grows past it (m).
    backlash : float
        Total play between the motor (encoder side) and the tendon (m).
    encoder_resolution : float
        Encoder quantum (m).
    latency : float
        Delay from a command to the loop acting on it (s).
    gain : float
        Proportional gain of the position loop (1/s); the speed saturates at ``speed``.
    stall_force : float
        Tendon tension at which the (non-back-drivable) actuator stalls (N): it
        stops pulling further but holds; releasing still works.
    warn_interval : float
        At most one warning per kind of clamp per this many simulated seconds (s).
    play_radii : tuple of float
        Radii (m) of a Prandtl-Ishlinskii operator between the backlash and the
        tendon (the module docstring); empty: none.
    play_weights : tuple of float
        Its weights, one per radius (the same on every tendon), >= 0 and summing to at most 1.
    """

    stroke: float = 0.150
    speed: float = 0.0057
    home: float = 0.075
    deadband: float = 5e-5
    backlash: float = 1e-4
    encoder_resolution: float = 2e-5
    latency: float = 0.05
    gain: float = 10.0
    stall_force: float = 150.0
    warn_interval: float = 1.0
    play_radii: tuple = ()
    play_weights: tuple = ()

    def __post_init__(self):
        if not (self.stroke > 0 and self.speed > 0 and self.gain > 0 and self.stall_force > 0):
            raise InputError(f"stroke, speed, gain and stall_force must be > 0, got {self.stroke}, {self.speed}, "
                             f"{self.gain}, {self.stall_force}")
        if not 0 <= self.home <= self.stroke:
            raise InputError(f"home must be within the stroke [0, {self.stroke}] m, got {self.home}")
        for name in ("deadband", "backlash", "latency", "warn_interval"):
            if not getattr(self, name) >= 0:
                raise InputError(f"{name} must be >= 0, got {getattr(self, name)}")
        if not self.encoder_resolution > 0:
            raise InputError(f"encoder_resolution must be > 0, got {self.encoder_resolution}")
        r, w = tuple(float(x) for x in self.play_radii), tuple(float(x) for x in self.play_weights)
        if len(r) != len(w) or not all(x > 0 and math.isfinite(x) for x in r) or not all(x >= 0 for x in w) \
                or sum(w) > 1 + 1e-12:
            raise InputError(f"play_radii and play_weights: as many radii (> 0 m) as weights (>= 0, sum <= 1), "
                             f"got {r} and {w}")
        object.__setattr__(self, "play_radii", r)
        object.__setattr__(self, "play_weights", w)

    def with_hysteresis(self, seed: int, k: int = 3, *, radius_m: tuple = (1e-4, 1.5e-3),
                        total_weight: tuple = (0.4, 0.7)) -> ActuatorParams:
        """These parameters with a Prandtl-Ishlinskii operator drawn from ``seed``.

        ``k`` radii log-uniform in ``radius_m`` (sorted), weights uniform then
        scaled to a total drawn uniform in ``total_weight``.

        Parameters
        ----------
        seed : int
        k : int
            Number of plays.
        radius_m : (float, float)
            Range of the radii (m).
        total_weight : (float, float)
            Range of the weights' sum.

        Returns
        -------
        ActuatorParams
        """
        rng = np.random.default_rng([int(seed), 2126])       # a stream of its own: the plant's draws are unchanged
        radii = np.sort(np.exp(rng.uniform(np.log(radius_m[0]), np.log(radius_m[1]), int(k))))
        w = rng.uniform(0.2, 1.0, int(k))
        w *= rng.uniform(*total_weight) / w.sum()
        return replace(self, play_radii=tuple(radii.tolist()), play_weights=tuple(w.tolist()))

    @classmethod
    def from_robot(cls, robot, **overrides) -> ActuatorParams:
        """Stroke and speed from the robot file, home at mid-stroke, other fields default."""
        kw = dict(stroke=robot.actuators.stroke, speed=robot.actuators.speed, home=robot.actuators.stroke / 2)
        kw.update(overrides)
        return cls(**kw)

    def to_dict(self) -> dict:
        """The parameters as plain JSON types (recorded in recording.json)."""
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.__dict__.items()}


def _move(a, target, tau, p: ActuatorParams):
    """Motor position after ``tau`` s of the loop driving ``a`` toward ``target`` (scalars, m).

    v = clip(gain e, +-speed) until |e| <= deadband; integrated exactly: a
    saturated (linear) phase, then an exponential one.
    """
    e = target - a
    ae = abs(e)
    if ae <= p.deadband or tau <= 0:
        return a
    sgn = math.copysign(1.0, e)
    e_sat = max(p.speed / p.gain, p.deadband)        # below this the loop is linear (or stopped)
    if ae > e_sat:
        t_sat = (ae - e_sat) / p.speed
        if tau <= t_sat:
            return a + sgn * p.speed * tau
        tau -= t_sat
        ae = e_sat
    if ae <= p.deadband:
        return target - sgn * ae
    # |e|(t) = ae exp(-gain t), stopping where it reaches the deadband
    t_stop = math.log(ae / p.deadband) / p.gain if p.deadband > 0 else math.inf
    ae = p.deadband if tau >= t_stop else ae * math.exp(-p.gain * tau)
    return target - sgn * ae


class Actuators:
    """n linear actuators stepped in simulated time.

    Parameters
    ----------
    params : ActuatorParams
    n : int
        Number of tendons.
    t0 : float
        Start time (s); the actuators start at home (q = 0) with the play centred.

    Attributes
    ----------
    clamp_counts : dict
        ``{"stroke": k, "speed": k, "stall": k}``: commands (per tendon) clamped so
        far, and steps (per tendon) an actuator was stalled while asked to pull.
    """

    def __init__(self, params: ActuatorParams, n: int, t0: float = 0.0):
        self.params = params
        self.n = int(n)
        p = params
        self.motor = np.full(self.n, p.home)          # actuator coordinate, encoder side
        self.output = np.full(self.n, p.home)         # tendon side of the backlash
        self._radii = np.asarray(p.play_radii, dtype=float)
        self._weights = np.asarray(p.play_weights, dtype=float)
        self._plays = np.full((self.n, self._radii.size), p.home)     # the PI operator's plays, centred
        self._target = np.full(self.n, p.home)        # last accepted (stroke-clamped) set-point
        self._active = np.full(self.n, p.home)        # set-point the loop currently acts on
        self._queue: list[tuple[float, np.ndarray]] = []
        self._t = float(t0)
        self._t_cmd = float(t0)
        self.clamp_counts = {"stroke": 0, "speed": 0, "stall": 0}
        self._last_warn = {"stroke": -math.inf, "speed": -math.inf, "stall": -math.inf}
        self._since_warn = {"stroke": 0, "speed": 0, "stall": 0}
        self._stalled = np.zeros(self.n, bool)
        self._jammed = np.zeros(self.n, bool)   # fault injection: a motor that no longer turns

    @property
    def t(self) -> float:
        return self._t

    def _warn(self, kind, t, count, detail):
        self.clamp_counts[kind] += count
        self._since_warn[kind] += count
        if kind == "speed":
            return      # expected (a step beyond the speed limit): the run says it once, at INFO (tdcr.control.run)
        if t - self._last_warn[kind] >= self.params.warn_interval:
            log.warning("actuator command %s-clamped at t = %.3f s: %s (%d clamp(s) since the last such warning, "
                        "%d in total)", kind, t, detail, self._since_warn[kind], self.clamp_counts[kind])
            self._last_warn[kind] = t
            self._since_warn[kind] = 0

    def _accept(self, t, q):
        """Clamp a commanded q (m) to the stroke, flag it if faster than the speed limit; the set-point (actuator coordinate)."""
        p = self.params
        a = p.home + q
        out = np.clip(a, 0.0, p.stroke)
        bad = out != a
        if np.any(bad):
            self._warn("stroke", t, int(bad.sum()),
                       f"q = {np.array2string(q[bad] * 1e3, precision=3)} mm outside the stroke "
                       f"[{-p.home * 1e3:.1f}, {(p.stroke - p.home) * 1e3:.1f}] mm of tendon(s) {np.flatnonzero(bad).tolist()}")
        dt = t - self._t_cmd
        step = out - self._target
        fast = np.abs(step) > p.speed * dt * (1 + 1e-9) + 1e-12
        if np.any(fast):
            # the set-point is kept: the loop's speed saturation is the clamp, the motor
            # gets there at the limit (a rate-limited set-point would stall short of it
            # when commands stop)
            self._warn("speed", t, int(fast.sum()),
                       f"tendon(s) {np.flatnonzero(fast).tolist()} asked to move "
                       f"{np.array2string(np.abs(step[fast]) * 1e3, precision=3)} mm in {dt:.3f} s "
                       f"(limit {p.speed * 1e3:.2f} mm/s): the actuator moves at the limit")
        self._target = out
        self._t_cmd = t
        return out

    def _advance(self, t_end):
        """Integrate the loop and the backlash from the current time to t_end, switching set-points at their due times."""
        p = self.params
        while self._t < t_end:
            t_next = t_end
            if self._queue and self._queue[0][0] <= self._t:
                self._active = self._queue.pop(0)[1]
                continue
            if self._queue and self._queue[0][0] < t_end:
                t_next = self._queue[0][0]
            tau = t_next - self._t
            for i in range(self.n):
                if self._jammed[i]:
                    continue                   # jammed (injected fault): holds whatever it is asked
                if self._stalled[i] and self._active[i] > self.motor[i]:
                    continue                   # stalled: cannot pull further, holds position
                self.motor[i] = _move(self.motor[i], self._active[i], tau, p)
            # play operator: the tendon end moves only when the motor pushes it at an edge
            half = p.backlash / 2
            self.output = np.clip(self.output, self.motor - half, self.motor + half)
            # within an interval the motor moves monotonically, so one clip is the play's exact step
            self._plays = np.clip(self._plays, self.output[:, None] - self._radii, self.output[:, None] + self._radii)
            self._t = t_next
        while self._queue and self._queue[0][0] <= self._t:
            self._active = self._queue.pop(0)[1]

    def jam(self, tendon: int, jammed: bool = True) -> None:
        """Fault injection: actuator ``tendon`` stops turning (a seized motor or gearbox)."""
        self._jammed[int(tendon)] = bool(jammed)

    def step(self, t_s: float, commanded, load=None) -> tuple[np.ndarray, np.ndarray]:
        """Advance to ``t_s`` and issue ``commanded`` (tendon displacements, m), due after the latency.

        Parameters
        ----------
        t_s : float
            Simulated time (s), not earlier than the previous call's.
        commanded : array_like, shape (n,)
            Commanded tendon displacements (m, positive = pulled); None keeps the last command.
        load : array_like, shape (n,), optional
            Tendon tensions (N) at the start of the interval (the plant's last
            equilibrium); at ``stall_force`` an actuator stops pulling. Acting on
            the last frame's tension, the stall lets the tension overshoot by
            what one interval of travel adds.

        Returns
        -------
        true_q : ndarray, shape (n,)
            Tendon displacement at the robot (m), after backlash.
        encoder_q : ndarray, shape (n,)
            Encoder reading as a tendon displacement (m), quantised.
        """
        t_s = float(t_s)
        if not math.isfinite(t_s) or t_s < self._t - 1e-12:
            raise InputError(f"actuator time must be finite and not go backwards: {t_s} s after {self._t} s")
        if load is not None:
            load = np.asarray(load, dtype=float)
            self._stalled = load >= self.params.stall_force
            if np.any(self._stalled & (self._active > self.motor + self.params.deadband)):
                self._warn("stall", t_s, int(self._stalled.sum()),
                           f"tendon(s) {np.flatnonzero(self._stalled).tolist()} at "
                           f"{np.array2string(load[self._stalled], precision=1)} N >= stall force "
                           f"{self.params.stall_force:.0f} N: actuator holds instead of pulling")
        self._advance(t_s)
        if commanded is not None:
            q = np.asarray(commanded, dtype=float)
            if q.shape != (self.n,) or not np.all(np.isfinite(q)):
                raise InputError(f"commanded displacements must be {self.n} finite numbers (m), got {commanded!r}")
            target = self._accept(t_s, q)
            self._queue.append((t_s + self.params.latency, target.copy()))
            self._advance(t_s)          # zero latency: the loop acts on it now
        return self.true_q(), self.encoder_q()

    def true_q(self) -> np.ndarray:
        """Tendon displacements at the robot (m), shape (n,): after the backlash and the PI operator."""
        x = self.output + np.sum(self._weights * (self._plays - self.output[:, None]), axis=-1)
        return x - self.params.home

    def encoder_q(self) -> np.ndarray:
        """Encoder readings as tendon displacements (m), shape (n,)."""
        r = self.params.encoder_resolution
        # counts relative to home, so a motor at home reads exactly 0
        return np.round((self.motor - self.params.home) / r) * r
