"""Test trajectories for sessions: desired tip positions and nominal tendon displacements.

The seed's test (Mosqueda et al. 2018): a planar bend (phi = 0) from straight
to kappa = 1/0.14 1/m and back, 82 samples over 2.7 minutes (162 s, one every
2 s) on the 0.22 m robot. Desired tips and displacements come from the CC model
of the *nominal* robot (:mod:`tdcr.calib.kinematics`): that is what an
uncalibrated open loop would command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from tdcr.calib import kinematics
from tdcr.calib.model import CalibratedModel
from tdcr.calib.robot import Robot
from tdcr.control.exceptions import FileFormatError, InputError

__all__ = ["Trajectory", "seed_bend", "point_to_point", "circle", "load_trajectory_csv", "TRAJECTORIES", "trajectory",
           "from_arcs", "excitation_trajectory", "quick_trajectory", "with_lead_in", "load_test_trajectory"]


@dataclass(frozen=True)
class Trajectory:
    """Samples of a desired motion.

    Attributes
    ----------
    name : str
    t_s : ndarray, (K,)
        Sample times (s), increasing from 0.
    kappa, phi, ell : ndarray, (K, n_segments)
        Arc parameters of each sample (1/m, rad, m).
    tip : ndarray, (K, 3)
        Desired tip positions in the base frame (m), nominal CC model: the
        robot's tip marker (docs/conventions.md), or the backbone's end if it has none.
    q : ndarray, (K, n_tendons)
        Nominal tendon displacements (m, positive = pulled).
    common : ndarray, (K, n_segments), optional
        The common-mode part of ``q`` per segment (m), where the trajectory
        has one to back off (the excitation).
    """

    name: str
    t_s: np.ndarray
    kappa: np.ndarray
    phi: np.ndarray
    ell: np.ndarray
    tip: np.ndarray
    q: np.ndarray
    common: np.ndarray | None = None

    @property
    def duration(self) -> float:
        return float(self.t_s[-1])

    def index(self, t_s) -> int:
        """Index of the sample held at time ``t_s``: the last k with t_k <= t_s (0 before the start)."""
        return max(int(np.searchsorted(self.t_s, float(t_s) + 1e-9, side="right")) - 1, 0)

    def at(self, t_s, *, interpolate: bool = False):
        """(desired tip (3,), nominal q (n,)) at time ``t_s`` (s).

        By default sample k is held from t_k to t_(k+1) (the convention of
        :mod:`tdcr.control.metrics`: errors are taken at the end of each hold);
        ``interpolate=True`` interpolates linearly between samples instead.
        Both are held beyond the ends.
        """
        if not interpolate:
            k = self.index(t_s)
            return self.tip[k].copy(), self.q[k].copy()
        t = float(t_s)
        tip = np.array([np.interp(t, self.t_s, self.tip[:, j]) for j in range(3)])
        q = np.array([np.interp(t, self.t_s, self.q[:, j]) for j in range(self.q.shape[1])])
        return tip, q


def from_arcs(name, robot, t_s, kappa, phi, ell):
    """A trajectory through arc parameters: nominal displacements and desired tips from the CC model.

    Parameters
    ----------
    name : str
    robot : Robot
    t_s : ndarray, (k,)
        Sample times (s).
    kappa, phi, ell : ndarray, (k, n_segments)
        Curvature (1/m), bending direction (rad), arc length (m).

    Returns
    -------
    Trajectory
    """
    q = kinematics.displacements_from_arcs(kappa, phi, ell, robot)
    tm = robot.tip_marker
    if tm is not None:
        # "the tip" is the tip marker (docs/conventions.md): what the camera sees
        tip = kinematics.marker_positions(kappa, phi, ell, robot, markers=(tm,))[..., 0, :]
    else:
        tip = kinematics.tip_from_displacements(q, robot)
    return Trajectory(name=name, t_s=t_s, kappa=kappa, phi=phi, ell=ell, tip=tip, q=q)


def seed_bend(robot: Robot, kappa_max: float = 1 / 0.14, n_samples: int = 82, duration: float = 162.0) -> Trajectory:
    """The seed's test: phi = 0, kappa ramps 0 -> kappa_max -> 0 in ``n_samples`` samples over ``duration`` s.

    The ramp up and the ramp down have n_samples / 2 samples each, so the peak
    is held for one sample interval (samples 40 and 41 of 82), as in an
    experiment that ramps up, stops and ramps down. Every segment gets the
    same arc (a 1-segment robot is the seed's case).

    Parameters
    ----------
    robot : Robot
    kappa_max : float
        Peak curvature (1/m).
    n_samples : int
    duration : float
        (s).

    Returns
    -------
    Trajectory
    """
    if n_samples < 4 or n_samples % 2 or not duration > 0 or not kappa_max >= 0:
        raise InputError(f"need an even n_samples >= 4, duration > 0 and kappa_max >= 0, got "
                         f"{n_samples}, {duration}, {kappa_max}")
    half = n_samples // 2
    up = np.linspace(0.0, kappa_max, half)
    kap = np.concatenate([up, up[::-1]])
    t = np.linspace(0.0, duration, n_samples)
    m = len(robot.segments)
    kappa = np.repeat(kap[:, None], m, 1)
    ell = np.tile([s.length for s in robot.segments], (n_samples, 1))
    return from_arcs("seed_bend", robot, t, kappa, np.zeros_like(kappa), ell)


def point_to_point(robot: Robot, n_points: int = 12, hold: float = 6.0, seed: int = 0) -> Trajectory:
    """Targets spread over the workspace (bends up to the seed's in every direction), each held ``hold`` s.

    Seeded, and ordered nearest-neighbour from straight so the slow actuators
    are not asked for long traverses.

    Parameters
    ----------
    robot : Robot
    n_points : int
    hold : float
        Hold per target (s).
    seed : int

    Returns
    -------
    Trajectory
    """
    rng = np.random.default_rng(seed)
    m = len(robot.segments)
    theta = np.sqrt(rng.uniform(0, 1, n_points)) * robot.segments[0].length / 0.14
    phi = rng.uniform(-np.pi, np.pi, n_points)
    pts = np.stack([theta * np.cos(phi), theta * np.sin(phi)], 1)
    order, left, cur = [], list(range(n_points)), np.zeros(2)
    while left:
        k = min(left, key=lambda j: np.linalg.norm(pts[j] - cur))
        order.append(k)
        left.remove(k)
        cur = pts[k]
    theta, phi = theta[order], phi[order]
    ell = np.tile([s.length for s in robot.segments], (n_points, 1))
    kappa = np.repeat(theta[:, None], m, 1) / ell
    return from_arcs("point_to_point", robot, np.arange(n_points) * hold, kappa,
                      np.repeat(phi[:, None], m, 1), ell)


def circle(robot: Robot, n_samples: int = 60, duration: float = 120.0, bend_fraction: float = 0.6) -> Trajectory:
    """A 3D circle of the tip marker (needs 2+ cameras): horizontal, about the base z axis.

    Its radius and height are those of the tip marker at a bend of
    ``bend_fraction`` of the seed's (phi = 0); the displacements come from the
    nominal model's inverse. (Sweeping phi at a constant bend would not do:
    the marker sits off the backbone and turns with the tip frame, so it would
    trace a 3D curve 66 mm tall, not a circle.)

    Parameters
    ----------
    robot : Robot
    n_samples : int
    duration : float
        (s).
    bend_fraction : float
        Of the seed's bend.

    Returns
    -------
    Trajectory
    """
    from tdcr.calib.model import CalibratedModel
    m = len(robot.segments)
    ell0 = np.array([[s.length for s in robot.segments]])
    ref = from_arcs("circle", robot, np.zeros(1), np.full((1, m), bend_fraction / 0.14), np.zeros((1, m)), ell0)
    radius, height = float(np.hypot(*ref.tip[0, :2])), float(ref.tip[0, 2])
    t = np.linspace(0.0, duration, n_samples)
    ang = np.linspace(0.0, 2 * np.pi, n_samples, endpoint=False)
    tip = np.stack([radius * np.cos(ang), radius * np.sin(ang), np.full(n_samples, height)], axis=1)
    model = CalibratedModel.nominal(robot, kind="extensible")
    q = model.inverse(tip, np.repeat(ref.q, n_samples, 0))
    if np.max(np.linalg.norm(model.tip(q) - tip, axis=1)) > 1e-6:
        raise InputError(f"robot {robot.name!r} cannot reach the circle of radius {radius:.4f} m at z = {height:.4f} m")
    kappa, phi, ell = kinematics.arcs_from_displacements(q, robot, tol=None)
    return Trajectory(name="circle", t_s=t, kappa=kappa, phi=phi, ell=ell, tip=tip, q=q)


def load_trajectory_csv(path, robot: Robot) -> Trajectory:
    """A user trajectory: CSV with header ``t_s,x_m,y_m,z_m`` (desired tip marker in {B}, held from t_s).

    Displacements for the nominal model come from its inverse kinematics
    (the controllers compute their own; these are the nominal open-loop ones).

    Parameters
    ----------
    path : path
    robot : Robot

    Returns
    -------
    Trajectory
    """
    from tdcr.calib.model import CalibratedModel
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileFormatError(path, None, "no such trajectory file") from None
    except UnicodeDecodeError as e:
        raise FileFormatError(path, None, f"not a UTF-8 text file: {e}") from None
    # (line number in the file, text): blank and comment lines are skipped but keep the numbering
    lines = [(k, l) for k, l in enumerate(text.splitlines(), start=1) if l.strip() and not l.startswith("#")]
    if not lines or [c.strip() for c in lines[0][1].split(",")] != ["t_s", "x_m", "y_m", "z_m"]:
        raise FileFormatError(path, "header", f"expected 't_s,x_m,y_m,z_m', got {lines[0][1] if lines else ''!r}",
                              lines[0][0] if lines else 1)
    rows = []
    for k, line in lines[1:]:
        cells = line.split(",")
        if len(cells) != 4:
            raise FileFormatError(path, None, f"expected 4 columns, got {len(cells)}", k)
        try:
            vals = [float(c) for c in cells]
        except ValueError:
            raise FileFormatError(path, None, f"expected numbers, got {line!r}", k) from None
        if not all(math.isfinite(v) for v in vals):
            raise FileFormatError(path, None, f"expected finite numbers, got {line!r}", k)
        if not rows and vals[0] != 0:
            raise FileFormatError(path, "t_s", f"expected the first time to be 0 s, got {vals[0]!r}", k)
        if rows and not vals[0] > rows[-1][0]:
            raise FileFormatError(path, "t_s", f"expected increasing times, got {vals[0]!r} s after "
                                  f"{rows[-1][0]!r} s", k)
        rows.append(vals)
    if not rows:
        raise FileFormatError(path, None, "expected at least one sample after the header", lines[0][0])
    a = np.array(rows)
    tip = a[:, 1:]
    q = CalibratedModel.nominal(robot, kind="extensible").inverse(tip)
    kappa, phi, ell = kinematics.arcs_from_displacements(q, robot, tol=None)
    return Trajectory(name=path.stem, t_s=a[:, 0], kappa=kappa, phi=phi, ell=ell, tip=tip, q=q)


TRAJECTORIES = {"seed_bend": seed_bend, "seed": seed_bend, "point_to_point": point_to_point, "p2p": point_to_point,
                "circle": circle}


def trajectory(name: str, robot: Robot) -> Trajectory:
    """A named trajectory for a robot.

    Parameters
    ----------
    name : str
        A key of :data:`TRAJECTORIES`.
    robot : Robot

    Returns
    -------
    Trajectory
    """
    if name not in TRAJECTORIES:
        raise InputError(f"unknown trajectory {name!r}; known: {sorted(TRAJECTORIES)}")
    return TRAJECTORIES[name](robot)


def excitation_trajectory(robot: Robot, n_samples: int, hold_s: float, *, common_max: float = 0.02,
                          bend_fraction: float = 0.5) -> Trajectory:
    """Configurations that excite every parameter and cannot hurt a robot of unknown physics.

    A spiral in (theta, phi) from straight to ``bend_fraction`` of the seed's
    bend (consecutive configurations are close: the actuators are slow), commanded as pure
    bends (each segment's displacements sum to zero: the nominal CC bend at
    constant length) plus a common-mode pull ``c >= 0`` per segment that
    starts at 0, grows over the first third of the run in small steps and
    then swings between 0 and ``common_max`` of the segment's length. On a
    robot of several segments each segment after the first turns against the
    first and swings between straight and its full share of the bend, and each
    segment's common mode swings a quarter period after the one before it: the
    segments' bends and shortenings vary independently, so that each
    segment's own parameters are seen (one segment: the plain spiral).

    Why: on a spring backbone the common mode shortens the robot (what the
    extensible model needs to see), on an inextensible rod it only raises
    every tension (a 10 mm pull reaches the actuators' 150 N stall on the rod
    plant), so it is kept small (2 % of 0.22 m is 4.4 mm, about 65 N there)
    and never negative (lengthening past the free length slackened one
    robot's tendons and spoiled its fit, 0.2 -> 4.4 mm held out). Where a
    robot is stiffer still, the run loop backs the common mode off on a
    stalled actuator (:class:`tdcr.control.controllers.ExcitationPlayback`).

    Half the seed's bend by default: the spiral bends every way, also toward
    and away from the cameras, and past about 50 degrees the tip marker faces
    away from them (the full bend, once its holds were long enough to reach
    it, lost 7 of 18 ArUco holds and 9 of 18 single-camera ones). The
    session's task rounds then cover what its trajectory needs; before they
    existed the 1.2 s holds cut the spiral to about 0.4 of its design anyway
    (the actuators slewed at their speed and never got there).

    Parameters
    ----------
    robot : Robot
    n_samples : int
        Configurations (>= 8).
    hold_s : float
        Hold of each (s).
    common_max : float
        Largest common-mode pull, as a fraction of each segment's length.
    bend_fraction : float
        Largest bend, as a fraction of 1.05 times the seed's (kappa = 1 / 0.14 1/m).

    Returns
    -------
    Trajectory
        With ``common`` (n_samples, m): the common-mode part of ``q`` per segment (m).
    """
    if n_samples < 8:
        raise InputError(f"the excitation needs >= 8 samples, got {n_samples}")
    if not 0 <= common_max < 0.1:
        raise InputError(f"common_max is a fraction of the length in [0, 0.1), got {common_max}")
    if not 0 < bend_fraction <= 1:
        raise InputError(f"bend_fraction must be in (0, 1], got {bend_fraction}")
    m = len(robot.segments)
    u = np.linspace(0, 1, n_samples)
    L = np.array([s.length for s in robot.segments])
    theta_max = L / 0.14
    # segment j > 0 turns against the first and swings between straight and its full bend (rates:
    # :func:`_segment_rates`), so that each segment's bend is excited on its own:
    # a spiral with every segment alike leaves the segments' lengths and offsets confounded
    turns, swings = _segment_rates(m)
    swing_bend = 0.5 * (1 + np.cos(2 * np.pi * swings * u[:, None]))
    theta = np.sqrt(u)[:, None] * theta_max * 1.05 * bend_fraction * swing_bend
    phi = (2 * np.pi * 2.5 * u - np.pi)[:, None] + 2 * np.pi * turns * u[:, None]
    ell = np.tile(L, (n_samples, 1))
    bend = from_arcs("excitation", robot, np.arange(n_samples) * hold_s, theta / ell, phi, ell)
    # envelope: 0 -> 1 over the first third in steps of a sixth, times a swing between 0 and 1
    envelope = np.minimum(np.ceil(np.minimum(3 * u, 1) * 6) / 6, 1.0)
    # each segment's swing a quarter period after the one before it: their shortenings are told apart
    swing = 0.5 * (1 - np.cos(2 * np.pi * 3.3 * u[:, None] - 0.5 * np.pi * np.arange(m)))
    common = envelope[:, None] * swing * common_max * L                      # (K, m), m of displacement
    q = bend.q + common[:, robot.tendon_segment]
    # the desired tips of the extensible model (the common mode shortens it): only recorded, never servoed
    tip = from_arcs("excitation", robot, bend.t_s, theta / (ell - common), phi, ell - common).tip
    return replace(bend, q=q, tip=tip, common=common)


def _segment_rates(m: int):
    """Per segment: turns against the first segment's phi and swings of its bend over a spiral (0 for the first)."""
    j = np.arange(m)
    return 1.5 * j, 1.7 * j


def settling_holds(traj: Trajectory, speed: float, *, min_hold_s: float, settle_s: float = 0.8) -> Trajectory:
    """Each sample held long enough for the slowest tendon to travel to it and settle.

    A fit sample is the mean over the end of its hold; if the actuators are
    still travelling there, the encoders and the filtered tip are of a robot
    in motion (the seed's 1.2 s excitation hold left tendons 0.8 mm short of
    20 mm steps at 5.7 mm/s). The hold of sample k becomes
    ``max(min_hold_s, max|q_k - q_(k-1)| / speed + settle_s)``.

    Parameters
    ----------
    traj : Trajectory
    speed : float
        Actuator speed (m/s).
    min_hold_s : float
        Shortest hold (s).
    settle_s : float
        Time left after the travel (s).

    Returns
    -------
    Trajectory
    """
    if not (speed > 0 and min_hold_s > 0 and settle_s >= 0):
        raise InputError(f"speed and min_hold_s must be > 0 and settle_s >= 0, got {speed}, {min_hold_s}, {settle_s}")
    q = np.asarray(traj.q, dtype=float)
    travel = np.abs(np.diff(np.vstack([np.zeros((1, q.shape[1])), q]), axis=0)).max(axis=1)
    hold = np.maximum(min_hold_s, travel / speed + settle_s)
    return replace(traj, t_s=np.concatenate([[0.0], np.cumsum(hold[:-1])]))


def task_excitation(name: str, robot: Robot, q_task, *, samples: int, round_index: int, spread_m: float,
                    limits, seed: int = 0) -> Trajectory:
    """One round of excitation along a task: its tendon displacements, perturbed, both ways in turn.

    The spiral excitation covers the nominal bends, not the displacements a
    task needs (the seed's test on the default rig pulls 42 mm where the spiral
    reached 20): a model fitted on it extrapolates there. A round visits
    ``samples`` of the task's own displacements ``q_task`` (the calibrated
    model's inverse of its targets), every ``stride``-th one from a different
    start each round, forward in odd rounds and backward in even ones (so each
    tendon's backlash is seen from both sides), each moved by a random
    ``spread_m`` (standard deviation, m) so that the rounds sample around the
    path rather than repeat it.

    Parameters
    ----------
    name : str
    robot : Robot
    q_task : array_like, (K, n)
        The task's displacements in order (m).
    samples : int
        Samples in the round (at most K).
    round_index : int
        1, 2, ...: which subsample and which way.
    spread_m : float
        Perturbation (m).
    limits : tdcr.control.controllers.Limits
        The commands stay inside them.
    seed : int

    Returns
    -------
    Trajectory
        One-second holds (:func:`settling_holds` sets the real ones); ``tip`` is
        the nominal model's (only recorded).
    """
    q_task = np.asarray(q_task, dtype=float)
    K = len(q_task)
    if samples < 2 or round_index < 1:
        raise InputError(f"a task round needs >= 2 samples and round_index >= 1, got {samples}, {round_index}")
    stride = max(1, K // samples)
    idx = np.arange((round_index - 1) % stride, K, stride)[:samples]
    if round_index % 2 == 0:
        idx = idx[::-1]
    rng = np.random.default_rng([seed, round_index])
    q = limits.clamp(q_task[idx] + rng.normal(0.0, spread_m, (len(idx), q_task.shape[1])))
    t = np.arange(len(idx), dtype=float)
    model = CalibratedModel.nominal(robot, kind="extensible")
    m = len(robot.segments)
    nan = np.full((len(idx), m), np.nan)
    return Trajectory(name, t, nan, nan, nan.copy(), model.tip(q), q)


def quick_trajectory(traj: Trajectory, every: int = 4, *, speed: float | None = None,
                     settle_s: float = 1.0) -> Trajectory:
    """Every ``every``-th sample: a shorter run of the same motion, with holds the actuators can keep.

    Skipping samples makes each step ``every`` times larger; at the
    trajectory's own hold the slow actuators would still be travelling when a
    sample is scored (the seed's 2 s hold at quick 8 leaves under 0.5 s after
    8.8 mm of travel at 5.7 mm/s), so a quick run would measure the actuator
    speed, not the accuracy. With ``speed`` the hold grows to the longest
    step's travel time plus ``settle_s``, never below the original hold.

    Parameters
    ----------
    traj : Trajectory
    every : int
    speed : float, optional
        Actuator speed (m/s); None keeps the original hold.
    settle_s : float
        Time left to settle after the longest step's travel (s).

    Returns
    -------
    Trajectory
    """
    idx = np.arange(0, len(traj.t_s), every)
    hold = float(np.median(np.diff(traj.t_s)))
    if speed is not None and len(idx) > 1:
        travel = float(np.max(np.abs(np.diff(traj.q[idx], axis=0)))) / float(speed)
        hold = max(hold, travel + float(settle_s))
    return replace(traj, name=traj.name + "_quick", t_s=np.arange(len(idx)) * hold, kappa=traj.kappa[idx],
                   phi=traj.phi[idx], ell=traj.ell[idx], tip=traj.tip[idx], q=traj.q[idx],
                   common=None if traj.common is None else traj.common[idx])


def with_lead_in(traj: Trajectory, lead_in_s: float) -> Trajectory:
    """The first sample held ``lead_in_s`` longer: time to reach the start pose before the motion begins.

    A real experiment moves to its start pose first; without it the first
    sample scores the approach from the rig's home (10 mm of common-mode travel
    took a whole 2 s hold at 5.7 mm/s on one virtual robot).

    Parameters
    ----------
    traj : Trajectory
    lead_in_s : float
        (s).

    Returns
    -------
    Trajectory
    """
    t = traj.t_s + lead_in_s
    t[0] = 0.0
    return replace(traj, t_s=t)


def load_test_trajectory(name: str, robot: Robot) -> Trajectory:
    """A named trajectory (:data:`TRAJECTORIES`) or a trajectory CSV file.

    Parameters
    ----------
    name : str
        A name, or a path (a ``.csv`` suffix or an existing file).
    robot : Robot

    Returns
    -------
    Trajectory
    """
    path = Path(name)
    if path.suffix.lower() == ".csv" or path.exists():
        return load_trajectory_csv(path, robot)
    return trajectory(name, robot)
