"""Controllers: tendon displacement commands from a desired tip and the tracked tip.

A controller is stepped once per camera frame by a run (tdcr.control.run):
``step(t_s, target, measured, tracking_ok) -> q`` with positions in the base
frame (m) and displacements in m (positive = pulled). They rely on a model
with the interface of :class:`tdcr.calib.model.CalibratedModel`:

- ``tip(q) -> (..., 3)``, ``jacobian(q) -> (..., 3, n)``,
- ``inverse(target, q0=None, *, q_min, q_max, pretension) -> q``.

The robot's memory travels with the run. A model whose history a controller
carries (``model.carries_history``: a play-operator memory,
:mod:`tdcr.calib.hysteresis`) has it started at the run's first
configuration (the homed zero, ``start_history``) and advanced after every
command actually sent (after clamping and slewing, ``advance``); each inverse
is solved at that state (``inverse(target, q0, direction=history)``), which
gives the command whose own move leaves the effective displacements the
target needs. A model with a backlash direction (``uses_direction``) is
inverted at the direction each tendon heads in instead (:meth:`_Controller._heading`).

Three kinds, simplest first:

- :class:`OpenLoop`: the model's inverse kinematics, nothing fed back;
- :class:`TaskSpacePI`: the inverse of a corrected target ``p* + Kp e + Ki int e``,
  e = p* - p_measured, with anti-windup (the integral freezes while the command
  saturates and is bounded);
- :class:`ResolvedRate`: ``dq = J^+ (Kp e + Ki int e) dt`` with damped least
  squares, J from the model or estimated online by Broyden's update.

The closed-loop ones guard against lost tracking (nothing measured is acted on:
TaskSpacePI carries on on its model with the last correction, ResolvedRate holds
the last command; both raise :class:`~tdcr.control.exceptions.RigFault` after
``lost_timeout_s``), tendon
slack (a minimum pretension on each segment's least-pulled tendon, applied by
the model's inverse or by shifting each segment's common mode) and actuator
limits (commands clamped to [q_min, q_max]; clamping counted).

A new controller is one class with the :class:`Controller` interface,
registered in one place with :func:`register_controller`; the CLI's
``--controller`` choices are :data:`CONTROLLERS`, and ``--gain NAME=VALUE``
sets any keyword argument of its constructor.
"""

from __future__ import annotations

import inspect
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from tdcr.control.exceptions import InputError, RigFault
from tdcr.control.plugins import Registry
from tdcr.tracking.camera import camera_center

__all__ = ["Controller", "Limits", "ControllerStats", "OpenLoop", "ExcitationPlayback", "TaskSpacePI", "ResolvedRate", "Broyden",
           "make_controller", "register_controller", "controller_gains", "sight_of", "CONTROLLERS"]

#: Controllers by name: built in (:func:`register_controller`), installed (entry points ``tdcr.controllers``)
#: or ``MODULE:FACTORY``; ``CONTROLLERS[name]`` is the class, built as ``cls(model, limits, dt=..., **gains)``.
CONTROLLERS = Registry("tdcr.controllers", "--controller")


def register_controller(name: str):
    """Class decorator: make a controller available as ``--controller NAME``.

    Parameters
    ----------
    name : str

    Returns
    -------
    callable
        The decorator (returns the class unchanged).
    """
    return CONTROLLERS.register(name)


@runtime_checkable
class Controller(Protocol):
    """What a run needs of a controller (tdcr.control.run).

    Attributes
    ----------
    kind : str
        Recorded in recording.json.
    model : object
        The model it inverts (tip, jacobian, inverse); the rerun layer draws its prediction.
    stats : ControllerStats
        Steps, saturation, lost-tracking episodes and events, read at the end of a run.
    """

    kind: str
    model: object
    stats: ControllerStats

    def step(self, t_s, target, measured=None, tracking_ok=True, q_measured=None):
        """The command for this frame (m, (n_tendons,)), given the desired and the measured tip (m, base frame)."""

    def reset(self) -> None:
        """Forget the state of the last run."""

    def back_off(self, t_s, tendon) -> bool:
        """Asked by the run loop when actuator ``tendon`` stalls: True if the controller eased its
        commands and the run may go on, False to stop the run (the default)."""


@dataclass(frozen=True)
class Limits:
    """Command limits: per-tendon displacement range (m) and minimum pretension (m).

    ``pretension`` is the displacement kept on the least-pulled tendon of each
    segment beyond the straight pose, so that no tendon goes slack.

    Attributes
    ----------
    q_min, q_max : ndarray (n_tendons,)
        Actuator limits (m).
    pretension : float
        Minimum pull of each segment's least-pulled tendon (m).
    speed : float
        Actuator speed limit (m/s).
    """

    q_min: np.ndarray
    q_max: np.ndarray
    pretension: float = 0.0
    speed: float = np.inf

    @classmethod
    def from_robot(cls, robot, *, pretension: float = 0.5e-3, centre: float | None = None):
        """Symmetric stroke about the straight pose: q in [-stroke/2, stroke/2] (m), the actuators' speed."""
        half = robot.actuators.stroke / 2 if centre is None else centre
        n = robot.n_tendons
        return cls(np.full(n, -half), np.full(n, robot.actuators.stroke - half), pretension, robot.actuators.speed)

    def clamp(self, q):
        """``q`` clipped into [q_min, q_max]."""
        return np.clip(q, self.q_min, self.q_max)

    def slew(self, q, q_prev, dt):
        """Move from ``q_prev`` toward ``q`` no faster than the actuators can (all tendons scaled together,
        so the direction of motion in tendon space is kept)."""
        if q_prev is None or not np.isfinite(self.speed):
            return q
        step = q - q_prev
        worst = np.max(np.abs(step)) / (self.speed * dt)
        return q_prev + step / worst if worst > 1 else q


@dataclass
class ControllerStats:
    """What a run reports about its controller.

    Attributes
    ----------
    steps : int
    saturated_steps : int
        Steps whose command was clamped or whose target was out of reach.
    lost_steps : int
        Steps without tracking (after the first measurement).
    lost_episodes : int
        Runs of such steps that lasted ``blind_after_s`` (the closed loops' gate): each is
        announced by one "tracking lost" event and ended by a "tracking back" event or the fault.
    short_gaps : int
        Runs shorter than the gate, ridden out without an event (counted here only).
    windup_frozen_steps : int
        Steps the integral was frozen (anti-windup).
    events : list of (t_s or None, str)
    """

    steps: int = 0
    saturated_steps: int = 0
    lost_steps: int = 0
    lost_episodes: int = 0
    short_gaps: int = 0
    windup_frozen_steps: int = 0
    events: list = field(default_factory=list)


class _Controller:
    kind = "base"

    def __init__(self, model, limits: Limits, dt: float = 1 / 30):
        self.model = model
        self.limits = limits
        self.dt = float(dt)
        self.stats = ControllerStats()
        self.q = None
        self.reach_tol_m = 1e-4     # a model tip this far from its target at a limit counts as saturated
        self._saturated = False
        self._t_prev = None         # time of the last step, and the time since it (the slew budget)
        self._dt_now = self.dt
        # hysteresis: which way each tendon last moved, and where the goal was when it last changed way
        self.hysteretic = model is not None and model.uses_direction
        self.heading_tol_m = 2e-5   # a goal must move this far to count as a move (about an encoder count)
        self.direction = None
        self._anchor = None
        self._keep_heading = False
        self._held = None           # (target, solution) of the held target (OpenLoop)
        # memory: the model's history state after the last command sent (None before the run's first)
        self.remembers = model is not None and bool(getattr(model, "carries_history", False))
        self.history = None
        self._setpoint_history = None   # the history a set-point's first solve was at (kept through it)

    def _heading(self, q_goal):
        """Direction of each tendon's move toward ``q_goal`` (-1, 0, +1; kept while the goal stays put).

        A Schmitt trigger on the goal: a tendon changes way only once its goal
        has moved from where it last changed by its backlash half-width (a
        smaller reversal does not cross the play) or at least
        ``heading_tol_m``, so a measurement's noise at a hold does not flip
        the side of the backlash the model assumes.
        """
        q_goal = np.asarray(q_goal, dtype=float)
        if self.direction is None:
            self.direction, self._anchor = np.zeros_like(q_goal), np.zeros_like(q_goal)   # homed, no move yet
        moved = np.abs(q_goal - self._anchor) > np.maximum(self.heading_tol_m, self.model.backlash)
        self.direction = np.where(moved, np.sign(q_goal - self._anchor), self.direction)
        self._anchor = np.where(moved, q_goal, self._anchor)
        return self.direction

    def _inverse(self, target, q0):
        """The model's inverse within the limits; a solution pinned at a limit short of the target is saturation.

        A model with hysteresis (:attr:`hysteretic`) is inverted at the
        direction each tendon is heading in: the goal without it says which
        way, the second solve where to stop on that side of the backlash. A
        model with a memory (:attr:`remembers`) is inverted at the history
        the run has left (:meth:`_history_now`), or, for a correction within a
        set-point, at the history that set-point began from.
        """
        kw = dict(q_min=self.limits.q_min, q_max=self.limits.q_max, pretension=self.limits.pretension)
        d = None
        if self.remembers:
            # at the state the run has left (homed at zero before the first command): the model's inverse
            # steps its memory to the solution, so one solve is the command whose own move gives the target. A
            # controller that corrects within a set-point solves its corrections at the state the set-point
            # began from (as one move from there, as it keeps a backlash side): at the state its own last
            # correction left, a small reversal sits in the plays' dead zone, where the model's slope is
            # 1 - sum w and the command jumps by up to the plays' widths each frame (a limit cycle)
            if not (self._keep_heading and self._setpoint_history is not None):
                self._setpoint_history = self._history_now()
            d = self._setpoint_history
            q = self.model.inverse(target, q0, direction=d, **kw)
        elif self.hysteretic and self._keep_heading and self.direction is not None:
            # a controller that corrects within a set-point keeps the backlash side it chose for it (see
            # TaskSpacePI): one solve at that side, from the last goal
            d = self.direction
            q = self.model.inverse(target, q0, direction=d, **kw)
        else:
            q = self.model.inverse(target, q0, **kw)
            if self.hysteretic:
                d = self._heading(q)
                q = self.model.inverse(target, q, direction=d, **kw)
        at_limit = (q <= self.limits.q_min + 1e-9) | (q >= self.limits.q_max - 1e-9)
        saturated = bool(np.any(at_limit)) and np.linalg.norm(self.model.tip(q, d) - target) > self.reach_tol_m
        if saturated:
            self.stats.saturated_steps += 1
            if not self._saturated:
                self.stats.events.append((None, f"target out of reach within the actuator limits: tendon(s) "
                                                f"{np.flatnonzero(at_limit).tolist()} clamped at their limit"))
        self._saturated = saturated
        return q

    def _history_now(self):
        """The model's history after the last command sent; before the first, at rest at the homed zero."""
        if self.history is None:
            return self.model.start_history(np.zeros(self.model.n_tendons))
        return self.history

    def _sent(self, q):
        """Record ``q`` as the command sent: the memory's history steps to it (a no-op without a memory)."""
        if self.remembers:
            prev = np.zeros_like(q) if self.q is None else self.q
            self.history = self.model.advance(self._history_now(), prev, q)
        return q

    def _note_time(self, t_s):
        """The time since the last step: the slew budget (frames may come slower than 1/dt on a real rig)."""
        t_s = float(t_s)
        prev = self._t_prev
        self._dt_now = t_s - prev if prev is not None and t_s > prev else self.dt
        self._t_prev = t_s

    def _clamped(self, q):
        """Inside the stroke and no faster than the actuators; counts saturation."""
        qc = self.limits.clamp(q)
        if np.any(qc != q):
            self.stats.saturated_steps += 1
        if self.q is None:
            # a rig starts at its homed zero (virtual and hardware alike) and a command at t = 0 has had no
            # time to move: the first command holds home, slewing starts from there on the next frame
            return self._sent(np.zeros_like(qc))
        return self._sent(self.limits.slew(qc, self.q, self._dt_now))

    def reset(self):
        """Forget the last command (the next step starts from the homed zero)."""
        self.q = None
        self._t_prev = None
        self.direction = self._anchor = None
        self.history = self._setpoint_history = None

    def back_off(self, t_s, tendon) -> bool:
        """A stalled actuator stops the run (a test run must not be altered behind the user's back).

        Parameters
        ----------
        t_s : float
        tendon : int

        Returns
        -------
        bool
            False.
        """
        return False


class ExcitationPlayback(_Controller):
    """Plays an excitation's displacements (``traj.q``), and eases them when an actuator stalls.

    Each sample's command is its bend plus ``scale`` times its common mode
    (``traj.common``). On a stall (:meth:`back_off`) the common-mode scale is
    halved; once it is below 1/8 the bend is scaled down too, by ``bend_scale``
    halving. The robot is of unknown physics (an inextensible rod turns a
    common-mode pull into tension only), so the excitation gives way instead
    of stopping: the fit needs its samples, not the last millimetre of pull.
    After ``max_back_offs`` the run stops as any other.

    Parameters
    ----------
    traj : Trajectory
        :func:`tdcr.control.trajectories.excitation_trajectory`.
    robot : Robot
        Which segment each tendon belongs to.
    limits : Limits
    dt : float
    max_back_offs : int
    """

    kind = "excitation"

    def __init__(self, traj, robot, limits: Limits, dt: float = 1 / 30, *, max_back_offs: int = 6):
        super().__init__(None, limits, dt)
        self.traj = traj
        common = np.zeros((len(traj.t_s), len(robot.segments))) if traj.common is None else traj.common
        self._common = np.asarray(common, dtype=float)[:, robot.tendon_segment]      # per tendon
        self._bend = traj.q - self._common
        self.scale, self.bend_scale = 1.0, 1.0
        self.max_back_offs = int(max_back_offs)
        self.back_offs = 0

    def step(self, t_s, target=None, measured=None, tracking_ok=True, q_measured=None):
        """The sample held at ``t_s``: bend and common mode, each at its current scale (clamped, slewed)."""
        self.stats.steps += 1
        k = self.traj.index(t_s)
        q = self.bend_scale * self._bend[k] + self.scale * self._common[k]
        self.q = self._clamped(q)
        return self.q

    def back_off(self, t_s, tendon) -> bool:
        """Halve the common mode (then the bend); False once ``max_back_offs`` are used.

        Parameters
        ----------
        t_s : float
        tendon : int
            The stalled actuator.

        Returns
        -------
        bool
        """
        if self.back_offs >= self.max_back_offs:
            return False
        self.back_offs += 1
        if self.scale > 1 / 8:
            self.scale *= 0.5
            what = f"common mode to {100 * self.scale:.0f} %"
        else:
            self.bend_scale *= 0.5
            what = f"bends to {100 * self.bend_scale:.0f} % (common mode at {100 * self.scale:.0f} %)"
        self.stats.events.append((t_s, f"actuator {tendon} stalled: excitation backed off, {what}"))
        return True


@register_controller("open_loop")
class OpenLoop(_Controller):
    """Open loop: q = model.inverse(target). Measurements are ignored."""

    kind = "open_loop"

    def step(self, t_s, target, measured=None, tracking_ok=True, q_measured=None):
        """q = model.inverse(target), clamped and slewed; the measurements are ignored.

        A held target is solved once: its solution is kept until the target
        changes (the inverse depends on the target alone, and on the heading,
        which a repeated goal does not change). With a memory the one solve is
        at the state the run has when the target comes, and its solution is
        the command whose own move leaves the effective displacements the
        target needs; the slewed move toward it is monotone in every tendon,
        so it leaves the state the solve assumed, and the same solve at any
        state along the way, or at its end, gives the same command (a fixed
        point: tests/test_memory_control.py).
        """
        self.stats.steps += 1
        self._note_time(t_s)
        target = np.asarray(target, dtype=float)
        if self._held is not None and np.array_equal(target, self._held[0]):
            q_goal = self._held[1]
            self.stats.saturated_steps += self._saturated
        else:
            q_goal = self._inverse(target, self.q)
            self._held = (target.copy(), q_goal)
        self.q = self._clamped(q_goal)
        return self.q

    def reset(self):
        super().reset()
        self._held = None


class _Feedback(_Controller):
    """Shared lost-tracking and integral bookkeeping of the closed-loop controllers.

    A gap in tracking counts as an episode of lost tracking (an event, and
    ``stats.lost_episodes``) once it has lasted :attr:`blind_after_s`, 0.5 s:
    longer than the few frames a passing occluder hides a marker for (the
    virtual cameras' random occlusions last 2 to 12 frames), short enough
    that a real loss is told while it lasts.

    ``cameras`` (the rig's calibrated cameras, given at construction) set
    :attr:`sight`: None for two or more (the tip is triangulated), else the
    one camera's centre (m, base frame). One camera measures only across its
    line of sight (its eyes put the tip where the ray meets a plane, whatever
    the true depth), so the feedback then drops the component of the error
    along the ray: depth is the model's, what the camera sees is the
    camera's.
    """

    blind_after_s = 0.5

    def __init__(self, model, limits, *, kp, ki, integral_limit, lost_timeout_s, dt, cameras=()):
        super().__init__(model, limits, dt)
        if not (kp >= 0 and ki >= 0 and dt > 0 and lost_timeout_s > 0):
            raise InputError(f"controller gains must be >= 0 and dt, lost_timeout_s > 0; got kp={kp}, ki={ki}, "
                             f"dt={dt}, lost_timeout_s={lost_timeout_s}")
        self.kp, self.ki = float(kp), float(ki)
        self.integral_limit = float(integral_limit)
        self.lost_timeout_s = float(lost_timeout_s)
        self.integral = np.zeros(3)
        self.sight = sight_of(cameras)
        self._lost_since = None
        self._last_target = None
        self._seen = False
        self._blind_action = "holding the last command"      # what the controller does while lost (events)
        self._episode = False        # the current gap has lasted blind_after_s: an episode, told as events

    def reset(self):
        super().reset()
        self.integral[:] = 0
        self._lost_since, self._episode = None, False

    def _tracking(self, t_s, tracking_ok):
        """True to act on the measurement; False while lost (the controller holds or carries on); raise after the timeout.

        Every frame without a measurement is blind (nothing is acted on). A gap
        is an episode of lost tracking once it has lasted ``blind_after_s``:
        then, and only then, it is counted in ``stats.lost_episodes`` and told as
        an event dated at its start ("tracking lost"), and its end as another
        ("tracking back"). A shorter gap (a marker occluded for a few frames)
        is counted in ``stats.short_gaps``; the run summarises those once.
        Before the first measurement (the filter's start-up) nothing is lost yet.
        """
        if tracking_ok:
            self._seen = True
            if self._lost_since is not None:
                if self._episode:
                    self.stats.events.append((t_s, f"tracking back after {t_s - self._lost_since:.2f} s; resuming"))
                else:
                    self.stats.short_gaps += 1
                self._lost_since, self._episode = None, False
            return True
        if not self._seen:
            return False
        self.stats.lost_steps += 1
        if self._lost_since is None:
            self._lost_since = t_s
        gone = t_s - self._lost_since
        if not self._episode and (gone >= self.blind_after_s - 1e-9 or gone > self.lost_timeout_s):
            self._episode = True       # (a timeout shorter than the gate still ends an episode, told as one)
            self.stats.lost_episodes += 1
            self.stats.events.append((self._lost_since, f"tracking lost; {self._blind_action}"))
        if t_s - self._lost_since > self.lost_timeout_s:
            raise RigFault(f"tracking lost for {t_s - self._lost_since:.2f} s (> {self.lost_timeout_s:.2f} s) "
                           f"at t = {t_s:.2f} s; stopped with the actuators held")
        return False

    def _across(self, v, measured):
        """``v`` without its component along the line of sight to ``measured`` (with ``sight`` set)."""
        if self.sight is None:
            return v
        d = measured - np.asarray(self.sight, dtype=float)
        d = d / np.linalg.norm(d)
        return v - (v @ d) * d

    def _integrate(self, e, saturated):
        """int e dt, frozen while the command saturates (anti-windup) and bounded."""
        if saturated:
            self.stats.windup_frozen_steps += 1
            return
        self.integral = np.clip(self.integral + e * self.dt, -self.integral_limit, self.integral_limit)


@register_controller("pi")
class TaskSpacePI(_Feedback):
    """Task-space correction of the model's inverse kinematics by the tracked tip.

    The model does the large motion (feedforward); feedback removes what it
    gets wrong, through the model error at the *measured* actuator positions

        r = p_measured - model.tip(q_encoder),    b <- b + kp (r - b),
        q = inverse(p* - b + Ki int e dt),        e = p* - p_measured.

    r holds no actuator lag (both are of the same instant), so slewing between
    targets does not wind b up: b is a disturbance observer, and at its fixed
    point the tip is on target (p_measured = model.tip(q) + b = p*). The
    observer is the loop's integrating action, ``kp`` its gain per frame; with
    a model that states its predictive sigma (``model.predict``, the hybrid)
    the gain is a Kalman gain on it (:meth:`_observer_gain`): near 1 on the
    first frames of a set-point where the model is unsure, ``kp`` where it is
    sure. The goal ``inverse(p* - b)`` is where the *encoders* must stop; an
    actuator whose position loop has a deadband stops short of its command,
    so the command leads the goal by a learned width on the side each tendon
    approaches from (:meth:`_through_deadband`). Each tendon's backlash side
    (a hysteretic model's direction) is chosen on a set-point's first frame
    and kept through it; a model with a memory is inverted at the history the
    commands had left on a set-point's first frame (its corrections through
    the set-point are solved as one move from there) and its tip at the
    encoders evaluated at that history stepped to them, as one move too.
    A separate integral of e (``ki`` > 0) is redundant with it and, worse,
    becomes an offset that decays only at rate ki (0.45 mm against 0.1-0.2 mm
    on the virtual rig at 15 fps), so ``ki`` defaults to 0; when used it is
    taken only once the actuators have arrived (anti-windup), bounded, and
    reset when the target moves. Without encoder readings the observer falls
    back to ``b <- b + kp (p_measured - p*)``, the plain task-space integral.
    While tracking is lost b is kept and the command follows the target on the
    model, ``q = inverse(p* - b)``: the open loop with the last correction, as
    good as the calibrated open loop is, where holding the last command would
    stop a slew half way (the virtual cameras' random occlusions last up to 12
    frames); after ``lost_timeout_s`` the run faults.

    Parameters
    ----------
    model : CalibratedModel
        What it inverts.
    limits : Limits
    kp, ki : float
        Proportional and integral gains on the observed model error.
    integral_limit : float
        (m).
    lost_timeout_s : float
        Hold this long without tracking, then fault (s).
    dt : float
        Control period (s).
    arrived_m : float
        Within this distance (m) of the target the correction stops growing.
    pass_gain : float
        Gain per frame of the deadband lead's integral (0: no lead, the
        actuators stop where their deadband leaves them).
    pass_max_m : float
        Bound on the lead (m).
    vision_std_m : float
        Standard deviation of one frame's measured tip (m), the R of the observer's Kalman gain.
    use_sigma : float
        1: weigh the observer by the model's predictive sigma where it has one; 0: fixed gain ``kp``.
    cameras : sequence of Camera
        The rig's cameras (see :class:`_Feedback`).
    """

    kind = "closed_loop_pi"

    def __init__(self, model, limits, *, kp=0.4, ki=0.0, integral_limit=0.005, lost_timeout_s=3.0, dt=1 / 30,
                 arrived_m=3e-4, pass_gain=0.5, pass_max_m=5e-4, vision_std_m=3e-5, use_sigma=1.0, cameras=()):
        super().__init__(model, limits, kp=kp, ki=ki, integral_limit=integral_limit,
                         lost_timeout_s=lost_timeout_s, dt=dt, cameras=cameras)
        if not 0 < kp <= 1:
            raise InputError(f"kp is a per-frame observer gain in (0, 1], got {kp}")
        self.bias = np.zeros(3)
        self._blind_action = "carrying on on the model with the last correction"
        self.arrived_m = float(arrived_m)
        self.new_target_m = 1e-4
        self._q_goal = None
        self.pass_gain, self.pass_max_m = float(pass_gain), float(pass_max_m)
        self.pass_tol_m, self.pass_flip_m = 4e-6, 1e-5
        self.pass_m = self.approach = self._enc_prev = None
        if not vision_std_m > 0:
            raise InputError(f"vision_std_m must be > 0 m, got {vision_std_m}")
        self.vision_std_m, self.use_sigma = float(vision_std_m), bool(use_sigma)
        self.bias_var = None        # variance of the observer's estimate per axis (m^2); None: fixed gain kp

    def reset(self):
        super().reset()
        self.bias[:] = 0
        self.pass_m = self.approach = self._enc_prev = None
        self.bias_var = None

    def model_sigma(self, q):
        """The model's predictive standard deviation of the tip per axis at ``q`` (m, (3,)), or None without one.

        Parameters
        ----------
        q : array_like, shape (n,)

        Returns
        -------
        ndarray (3,) or None
        """
        predict = getattr(self.model, "predict", None)
        if not self.use_sigma or predict is None:
            return None
        d = self.direction if self.hysteretic and self.direction is not None else None
        if self.remembers:
            d = self._history_now()
        _, sigma = predict(np.asarray(q, dtype=float), d, return_std=True)     # the Model protocol
        sigma = np.asarray(sigma, dtype=float)
        return sigma if sigma.shape == (3,) and np.all(np.isfinite(sigma)) else None

    def _observer_gain(self, q, new_setpoint, seen):
        """Per-axis gain of ``b <- b + K (r - b)`` this frame: a Kalman gain on the model's sigma, or ``kp``.

        The bias is a random walk seen through vision of variance R =
        ``vision_std_m``^2: ``P <- P + Q``, ``K = P / (P + R)``, ``P <- (1 - K) P``,
        with Q = kp^2 R / (1 - kp), the process noise whose steady gain is
        ``kp``. At a new set-point the model's own variance there is added
        (``P <- P + sigma(q)^2``): the error it makes at the new pose may
        differ from the bias held by about its sigma. Where the model is
        unsure (sigma >> vision noise) the first frames take the measured
        bias nearly whole (lean on vision); where it is sure the observer
        averages vision's noise at ``kp``. While tracking is lost no update
        is made but P keeps growing, so the first frames after it lean on
        vision again.
        """
        if self.bias_var is not None and not new_setpoint:
            sigma = np.zeros(3)                 # the same set-point: only the process noise
        else:
            sigma = self.model_sigma(q)
            if sigma is None:
                self.bias_var = None
                return self.kp
        R = self.vision_std_m ** 2
        P = (sigma ** 2 if self.bias_var is None else self.bias_var + sigma ** 2) \
            + self.kp ** 2 * R / max(1.0 - self.kp, 1e-9)
        K = P / (P + R)
        self.bias_var = (1.0 - K) * P if seen else P
        return K

    def step(self, t_s, target, measured=None, tracking_ok=True, q_measured=None):
        """The command for this frame: see :class:`Controller`."""
        self.stats.steps += 1
        self._note_time(t_s)
        target = np.asarray(target, dtype=float)
        if self.q is None:
            self._q_goal = self._inverse(target, None)
            self.q = self._clamped(self._q_goal)
            return self.q
        # no measurement is lost tracking too (not only a flagged one): the observer keeps its last estimate
        # and the model carries on alone (a blind frame is open loop on the corrected model); time out later.
        # Holding the last command instead stopped the actuators mid-slew: a 1 s occlusion just after a new
        # target left the tip 19 mm short at the end of its hold (CC plant, 10 fps), where the open loop was on it
        if self._last_target is not None and np.max(np.abs(target - self._last_target)) > self.new_target_m:
            # the integral holds the residual of one set-point; a new one starts from zero
            self.integral[:] = 0
        # the backlash side of each tendon is chosen once per set-point, on its first frame: the observer
        # removes what that side gets wrong, where re-choosing it from a goal the observer keeps moving
        # made the two chase each other (the goal jumps by the backlash each time the side flips)
        self._keep_heading = self._last_target is not None and np.max(np.abs(target - self._last_target)) <= self.new_target_m
        self._last_target = target
        seen = self._tracking(t_s, tracking_ok and measured is not None)
        # the model's sigma where the new set-point takes the robot (its inverse without the backlash side)
        new_setpoint = not self._keep_heading
        at = {"direction": self._history_now()} if self.remembers else {}
        q_at = self.model.inverse(target - self.bias, self.q, q_min=self.limits.q_min, q_max=self.limits.q_max,
                                  pretension=self.limits.pretension, **at) \
            if new_setpoint and self.use_sigma and hasattr(self.model, "predict") else self.q
        gain = self._observer_gain(q_at, new_setpoint, seen)
        if seen:
            measured = np.asarray(measured, dtype=float)
            if q_measured is not None:
                # at the direction the tendons last moved: the backlash side they sit on; with a memory at
                # the set-point's history stepped to the encoders (as the inverse solves)
                q_enc = np.asarray(q_measured, dtype=float)
                r = self._across(measured - np.asarray(self.model.tip(q_enc, self._measured_history(q_enc))),
                                 measured)
            else:
                r = self.bias + self._across(measured - target, measured)
            self.bias += gain * (r - self.bias)
            arrived = (q_measured is not None and self._q_goal is not None
                       and np.max(np.abs(np.asarray(q_measured) - self._q_goal)) < self.arrived_m)
            if arrived:
                self._integrate(self._across(target - measured, measured), saturated=False)
            else:
                self.stats.windup_frozen_steps += 1
        # within a set-point the goal moves by the observer's small updates: the last one is the nearest start
        q0 = self._q_goal if self._keep_heading and self._q_goal is not None else self.q
        goal = self._inverse(target - self.bias + self.ki * self.integral, q0)
        self._q_goal = self.limits.clamp(goal)
        q = goal + self._through_deadband(self._q_goal, q_measured, seen)
        self.q = self._clamped(q)
        self._slewed = bool(np.any(np.abs(self.q - self.limits.clamp(q)) > 1e-12))
        return self.q

    def _measured_history(self, q_enc):
        """The history the model's tip at the encoders ``q_enc`` is evaluated at.

        The backlash direction of the commands, or with a memory the history
        the set-point's commands are solved at (where it began, or the run's
        now on a set-point's first frame) stepped to the encoders as one move:
        the observer's bias is then the model's error in the very form the
        inverse uses, so at a fixed point (encoders on the goal) the measured
        tip is the target. Stepped along the encoders' own path, a small
        overshoot and return of a tendon (a reversal in the plays' dead zone)
        would make the two disagree by the resting plays' weights times the
        overshoot, an error the loop would hold for good (docs/closed_loop.md).
        None for a model without either.
        """
        if not self.remembers:
            return self.direction if self.hysteretic else None
        start = self._setpoint_history if self._keep_heading and self._setpoint_history is not None \
            else self._history_now()
        return self.model.advance(start, self.q, q_enc)

    def _through_deadband(self, goal, q_measured, seen=True):
        """The command's offset from ``goal`` (m, (n,)) that makes each actuator stop on it, not short of it.

        A position loop with a deadband stops as soon as its error is inside
        it: ``deadband`` short of the command, on the side it came from. The
        observer cannot see that gap (it measures the model error at the
        encoders, wherever they stopped), but ``goal - q_encoder`` is the
        measured tip error in tendon coordinates (the observer's bias holds the
        rest), so it shows. Each tendon's command leads its goal by a learned
        pass width ``w`` on the side it approaches from, ``q = goal + s w``;
        ``w`` is an integral of the gap, taken only while the encoder is at
        rest close to its goal, bounded in [0, ``pass_max_m``]. The side ``s``
        changes only when the gap exceeds ``pass_flip_m`` the other way (a
        Schmitt trigger: noise inside it cannot flip the lead by 2 w and
        make the actuator hunt).
        """
        if q_measured is None or not self.pass_gain:
            return 0.0
        q_enc = np.asarray(q_measured, dtype=float)
        if self.pass_m is None:
            self.pass_m, self.approach, self._enc_prev = np.zeros_like(q_enc), np.zeros_like(q_enc), q_enc
            self._slewed, self._goal_prev = True, goal
            self._since_move = np.zeros_like(q_enc)
        gap = goal - q_enc
        moved = np.abs(q_enc - self._enc_prev) > 1e-12
        self._since_move = np.where(moved, 0, self._since_move + 1)
        # at rest: the tendon's encoder has not moved for two frames, the last command was not slew-limited (a
        # tendon whose own move is short waits, slow, for the others: it is not stopped short) and no goal jumped
        steady = not self._slewed and np.all(np.abs(goal - self._goal_prev) < self.pass_flip_m)
        short = self.approach * gap
        # stopped short of the goal: lead more; stopped past it just after a move (the lead overshot): less. Past
        # it without a move is the goal drifting (measurement noise), which a smaller lead would not undo
        learn = (steady & (np.min(self._since_move) >= 2) & (self.approach != 0) & (np.abs(gap) < self.arrived_m)
                 & ((short > self.pass_tol_m) | ((short < -self.pass_tol_m) & (self._since_move <= 5))))
        self.pass_m = np.clip(self.pass_m + np.where(learn, self.pass_gain * short, 0.0), 0.0, self.pass_max_m)
        if seen:
            # blind, the side is kept: the encoders' gap to a goal the observer no longer corrects is no
            # evidence, and re-deciding the side from it made the command toggle by 2 w (a limit cycle)
            self.approach = np.where(np.abs(gap) > self.pass_flip_m, np.sign(gap), self.approach)
        self._enc_prev, self._goal_prev = q_enc, goal
        return self.approach * self.pass_m


@register_controller("resolved_rate")
class ResolvedRate(_Feedback):
    """Resolved-rate control: dq = J^+_lambda (Kp e + Ki int e) dt.

    ``J^+_lambda = J^T (J J^T + lambda^2 I)^-1`` (damped least squares) stays
    bounded near singular poses. Commanding a rate is already integral action
    (q accumulates J^+ Kp e dt), so ``ki`` defaults to 0: an extra task-space
    integral only added a slow tail (0.12 mm left after 100 frames, against
    < 1 um without, on a mismatched model in tests/test_controllers.py). With ``broyden=True`` J starts from the model
    and is corrected online from observed motion (Broyden's rank-one update),
    ``J += (dp - J dq) dq^T / (dq^T dq)``, applied only when dq is large enough
    to be seen above tracking noise.

    Parameters
    ----------
    model : CalibratedModel
    limits : Limits
    kp, ki : float
        Gains (1/s).
    integral_limit : float
        (m).
    damping : float
        Damped least squares factor.
    lost_timeout_s : float
        (s).
    dt : float
        (s).
    broyden : bool
        Estimate the Jacobian online.
    broyden_min_step : float
        Smallest actuator step that updates the estimate (m).
    cameras : sequence of Camera
        The rig's cameras (see :class:`_Feedback`).
    """

    def __init__(self, model, limits, *, kp=2.0, ki=0.0, integral_limit=0.01, damping=0.02,
                 lost_timeout_s=3.0, dt=1 / 30, broyden=False, broyden_min_step=2e-4, cameras=()):
        super().__init__(model, limits, kp=kp, ki=ki, integral_limit=integral_limit,
                         lost_timeout_s=lost_timeout_s, dt=dt, cameras=cameras)
        self.damping = float(damping)
        self.broyden = bool(broyden)
        self.broyden_min_step = float(broyden_min_step)
        self.J = None
        self._last = None  # (q, measured) at the last Broyden anchor

    @property
    def kind(self):
        return "closed_loop_broyden" if self.broyden else "closed_loop_rr"

    def step(self, t_s, target, measured=None, tracking_ok=True, q_measured=None):
        """The command for this frame: see :class:`Controller`."""
        self.stats.steps += 1
        self._note_time(t_s)
        target = np.asarray(target, dtype=float)
        if self.q is None:
            self.q = self._clamped(self._inverse(target, None))
            return self.q
        if not self._tracking(t_s, tracking_ok and measured is not None):
            return self.q
        measured = np.asarray(measured, dtype=float)
        if self.J is None or not self.broyden:
            # with a memory at the state the run has left (the plays at rest there flatten dv / dq)
            self.J = np.asarray(self.model.jacobian(self.q, self.history if self.remembers else None), dtype=float)
        elif self._last is not None:
            dq = self.q - self._last[0]
            if np.linalg.norm(dq) > self.broyden_min_step:
                dp = measured - self._last[1]
                self.J = self.J + np.outer(dp - self.J @ dq, dq) / (dq @ dq)
                self._last = (self.q.copy(), measured)
        if self._last is None:
            self._last = (self.q.copy(), measured)
        e = self._across(target - measured, measured)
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
        # Only where the common mode does not move the robot (inextensible model
        # without compression); on an extensible (spring) backbone it shortens it.
        if (getattr(self.model, "kind", None) != "inextensible" or np.any(getattr(self.model, "compression", 0))
                or not self.limits.pretension):
            return q
        seg = self.model.robot.tendon_segment
        q = np.array(q, dtype=float)
        for j in np.unique(seg):
            own = seg == j
            q[own] += max(0.0, self.limits.pretension - np.min(q[own]))
        return q


@register_controller("broyden")
class Broyden(ResolvedRate):
    """Resolved rate with the Jacobian estimated online by Broyden's update (see :class:`ResolvedRate`).

    Parameters
    ----------
    model : CalibratedModel
    limits : Limits
    **options
        As :class:`ResolvedRate`.
    """

    def __init__(self, model, limits, **options):
        super().__init__(model, limits, broyden=True, **options)


def controller_gains(name: str) -> dict:
    """The settable keyword arguments (gains and limits) of controller ``name`` and their defaults.

    Parameters
    ----------
    name : str

    Returns
    -------
    dict
    """
    cls = CONTROLLERS.load(name)
    sig = inspect.signature(cls.__init__)
    if cls is Broyden:
        sig = inspect.signature(ResolvedRate.__init__)
    return {k: p.default for k, p in sig.parameters.items()
            if p.kind == p.KEYWORD_ONLY and k not in ("dt", "broyden", "cameras")
            and p.default is not inspect.Parameter.empty}


def make_controller(name: str, model, limits: Limits, *, cameras=(), **options):
    """A controller by its registered name (:data:`CONTROLLERS`).

    Parameters
    ----------
    name : str
    model : object
        The model it inverts.
    limits : Limits
    cameras : sequence of Camera
        The rig's calibrated cameras (what the feedback can see), given to a
        controller whose constructor takes ``cameras`` (a plug-in that does
        not is built without them).
    **options
        Constructor keywords: ``dt`` and the gains of :func:`controller_gains`.

    Returns
    -------
    Controller

    Raises
    ------
    InputError
        Unknown name or gain.
    """
    cls = CONTROLLERS.load(name)
    known = set(controller_gains(name)) | {"dt"} if name != "open_loop" else {"dt"}
    bad = sorted(set(options) - known)
    if bad:
        raise InputError(f"--gain {bad[0]}: controller {name!r} has no such setting; it takes "
                         f"{sorted(known - {'dt'})}")
    try:
        params = inspect.signature(cls).parameters
    except (TypeError, ValueError):
        params = {}
    # the cameras go to a constructor that names them (or passes keywords on to a built-in one that does)
    var_kw = any(p.kind == p.VAR_KEYWORD for p in params.values())
    if "cameras" in params or (var_kw and isinstance(cls, type) and issubclass(cls, _Feedback)):
        options["cameras"] = tuple(cameras)
    return cls(model, limits, **options)


def sight_of(cameras):
    """The one camera's centre (m, base frame, (3,)) the feedback sees along, or None for zero or several cameras.

    Parameters
    ----------
    cameras : sequence of Camera

    Returns
    -------
    ndarray (3,) or None
    """
    cameras = tuple(cameras)
    if len(cameras) != 1:
        return None
    return camera_center(cameras[0])
