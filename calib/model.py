r"""The calibrated robot model: tendon displacements -> tip marker in the sensor frame.

Sits between the nominal :class:`~tdcr.calib.robot.Robot` (what the builder
measured) and everything that needs a model that matches the real robot: the
fit (:mod:`tdcr.calib.fit`) estimates its parameters, the closed-loop
controller and the session call :meth:`CalibratedModel.tip`,
:meth:`CalibratedModel.jacobian` and :meth:`CalibratedModel.inverse`.

Parameters (groups; all SI, angles in rad)

=============  ========  ==================================================
group          shape     meaning
=============  ========  ==================================================
``length``     (m,)      effective segment lengths ell_j (m)
``offset``     (m,)      tendon offset d_j of each segment's tendons (m)
``rotation``   (m,)      rotation of each segment's tendon pattern about z
``angle``      (n,)      per-tendon angle correction (rad), on top of its
                         segment's pattern rotation
``zero``       (n,)      per-tendon zero offset: displacement at which the
                         model's zero is (m)
``gain``       (n,)      per-tendon gain on displacement (1 nominal)
``base``       (6,)      ``base2sensor``: rotation vector (3) + translation (3, m)
``marker``     (3,)      tip marker in the tip frame (m)
``hysteresis`` (n,)      per-tendon backlash: the effective displacement lags
                         by this much against the direction of the last move (m)
``stiffness``  (m,)      inextensible model: backbone bending stiffness of each
                         segment relative to tendon stiffness, kappa_j / d_j^2
                         (dimensionless); small = stiff tendons
``stiffening`` (m,)      inextensible model: the backbone stiffens at large
                         bends, bending energy 1/2 kappa |w|^2 (1 + c |w|^2 / 2),
                         c in rad^-2 (0 = linear)
``compression`` (m,)     inextensible model: axial compliance, segment j
                         shortens by c_j sum k_i tau_i over the tendons
                         through it (tension in stretch units; 0 = rigid)
``slack_width`` (1,)     inextensible model with slack: width beta (m) of the
                         tendons' toe, the smooth ramp from slack to taut
                         (tension (r + beta)^2 / 4 beta for |r| < beta): a
                         tendon's low-tension compliance
``tendon``     (m,)      inextensible model: stiffness of the tendons ending in
                         segment j relative to the nominal 1 / rest length
                         (servo and cable compliance; 1 nominal)
``through``    (m,)      inextensible model: offset of the distal segments'
                         tendons in segment j relative to their own
                         segment's d (1 nominal; the last entry is unused)
``friction``   (m,)      inextensible model: capstan friction coefficient
                         mu_j of the tendons sliding through segment j's
                         disks (0 = frictionless; needs ``direction``)
=============  ========  ==================================================

Effective displacement of tendon i, with ``direction`` the sign of its last move:

    u_i = gain_i (q_i - zero_i) - hysteresis_i direction_i

Two backbone models (``kind``):

``extensible``
    :mod:`tdcr.calib.kinematics` as is: tendon lengths ``rest - u`` give every
    segment's arc, the arc length is the mean tendon length, so pulling all
    tendons of a segment shortens it.
``inextensible``
    The backbone does not compress: segment j has length ``length_j`` and a
    bend w_j = (a_j, b_j) (arc coordinates, a = theta cos phi). A tendon of
    segment k at angle sigma_i runs through segments 1..k and needs the path
    shortening ``G_i w = sum_{j<=k} d_k (a_j cos sigma_i + b_j sin sigma_i)``
    (continuous routing). Its stretch ``r_i = u_i - G_i w`` carries tension
    ``k_i tau(r_i)``; the bend is the quasi-static equilibrium that minimises

        E(w) = 1/2 sum_j kappa_j |w_j|^2 (1 + c_j |w_j|^2 / 2) + sum_i k_i rho(r_i),   rho' = tau,

    with tendon stiffness ``k_i`` proportional to 1 / (its rest length). With
    ``slack=True`` tau is a smooth ramp (a tendon cannot push: released tendons
    go slack), else tau(r) = r (bilateral, a linear map). The common mode of a
    segment's tendons only stretches them and does not bend the robot (while
    they are taut), and a distal tendon's tension bends the proximal segments
    when their own tendons are slack: the coupling of proximal segments.

Friction (``friction``, inextensible model, with s_i the direction of tendon
i's last move): a tendon pulled from the base loses tension to the disks it
slides over in proportion to the angle it has turned through (capstan,
T = T_0 exp(-mu theta)); one being released gains it. Tendon i acts in
segment j with the factor

    f_ij = exp(-s_i Theta_j),   Theta_j = sum_{l<j} mu_l theta_l + mu_j theta_j / 2,

theta_l = |w_l| (smoothed at 0) the bend angle of segment l (half of segment
j's own: its mean along it). The equilibrium is then the root of the
non-conservative force balance

    F(w) = kappa w (+ stiffening) - sum_i k_i tau(r_i) f_i(w) G_i = 0,

solved by Newton from the frictionless equilibrium (:meth:`CalibratedModel.force`).
A distal segment bends less while its tendons are pulled through bent
proximal segments than while they are released: a hysteresis that grows with
the bend, where ``hysteresis`` is a fixed backlash. Without a direction
(s = 0, what a controller's ``tip(q)`` gets) the model is the frictionless
one, the middle of the friction band, as the hysteresis term without a
direction is the middle of the backlash.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation
from tdcr.calib import kinematics as K
from tdcr.calib.exceptions import InputError
from tdcr.calib.protocol import directions_advance
from tdcr.calib.robot import Robot, Segment, robot_from_dict, robot_to_dict
from tdcr.calib.tipdata import directions_from_sequence

__all__ = ["CalibratedModel", "GROUPS", "KINDS", "Backbone", "BACKBONES"]

GROUPS = ("length", "offset", "rotation", "angle", "zero", "gain", "base", "marker", "hysteresis",
          "stiffness", "stiffening", "compression", "tendon", "through", "friction", "slack_width")
KINDS = ("inextensible", "extensible")
_FORMAT = "tdcr.calibrated_model"

# Cost of a multi-segment extensible inverse's common-mode steps against its bends' (per unit of
# displacement, as a ratio of step sizes): :meth:`CalibratedModel.inverse`.
COMMON_MODE_COST = 10.0
# Largest tendon step of one such iteration (m): a far target cannot throw it past a half turn.
MAX_STEP_M = 5e-3
# Common mode left (m) below which such an inverse counts as relaxed (see CalibratedModel._dls)
RELAXED_M = 1e-6


@dataclass(frozen=True)
class Backbone:
    """What distinguishes a backbone model (``kind``), declared once: the model asks these, not the name.

    Attributes
    ----------
    name : str
        The ``kind`` it is.
    equilibrium : bool
        The bend is the quasi-static equilibrium of tendon tensions (inextensible):
        a segment's common mode only stretches its tendons, so the inverse steps
        in the differential modes and sets a pretension; False: the tendon lengths
        give the arcs directly (extensible), and a common mode shortens the segment.
    closed_form_jacobian : bool
        :func:`tdcr.calib.kinematics.tip_jacobian` applies (with the marker on the tip frame's origin).
    """

    name: str
    equilibrium: bool
    closed_form_jacobian: bool


BACKBONES = {"inextensible": Backbone("inextensible", equilibrium=True, closed_form_jacobian=False),
             "extensible": Backbone("extensible", equilibrium=False, closed_form_jacobian=True)}


def _ramp(r, beta):
    """Smooth ramp tau(r) (tendon tension per stiffness), its derivative and its integral rho.

    tau = 0 for r <= -beta, (r + beta)^2 / (4 beta) for |r| < beta, r for r >= beta:
    C1, and exactly zero for a slack tendon (a heavier tail, e.g. the hyperbolic
    ramp, lets a released tendon at -10 mm still pull a little, which moved a
    stiff-tendon model by a mm). rho is elementary, for the Newton line search.
    """
    if beta is None:                      # bilateral tendon: tension = stretch
        return r, np.ones_like(r), 0.5 * r * r
    lo, hi = r <= -beta, r >= beta
    mid = ~(lo | hi)
    rb = r + beta
    tau = np.where(hi, r, np.where(mid, rb * rb / (4 * beta), 0.0))
    dtau = np.where(hi, 1.0, np.where(mid, rb / (2 * beta), 0.0))
    rho = np.where(hi, 0.5 * r * r + beta * beta / 6, np.where(mid, rb ** 3 / (12 * beta), 0.0))
    return tau, dtau, rho


@dataclass(frozen=True, eq=False)
class CalibratedModel:
    """A robot with calibrated parameters (see the module docstring for the groups).

    Build one with :meth:`nominal` and change it with :meth:`replace` (or
    ``dataclasses.replace``); every array is read-only.

    Attributes
    ----------
    robot : Robot
        The nominal robot (segments, tendon angles, markers).
    kind : {"inextensible", "extensible"}
    length, offset, rotation, stiffness : ndarray, shape (m,)
    zero, gain, hysteresis : ndarray, shape (n,)
    angle : ndarray, shape (n,)
        Per-tendon angle corrections (rad) on top of the pattern rotation.
    stiffening, compression : ndarray, shape (m,)
        Bend-dependent stiffening and axial compression per segment (the module docstring's groups).
    tendon : ndarray, shape (m,)
        Stiffness of the tendons ending in each segment, relative to nominal.
    through : ndarray, shape (m,)
        Offset of the tendons passing through segment j to distal segments, relative to their d.
    friction : ndarray, shape (m,)
        Capstan friction coefficient of the tendons in each segment (the module docstring).
    _cache : dict
        Internal: derived arrays, not part of the model's value.
    base2sensor : ndarray, shape (6,)
        Rotation vector (rad) and translation (m) mapping base-frame points to
        the sensor frame; zeros = the sensor frame is the base frame.
    marker : ndarray, shape (3,)
        Tip marker position in the tip frame (m).
    slack : bool
        Inextensible model: tendons only pull (one-sided, smooth ramp of width
        ``slack_width``); False: bilateral tendons.
    slack_width : float
        Width beta (m) of the smooth ramp.
    sigma : float
        Predictive standard deviation per axis (m) of the tip, the fit's error
        level (:meth:`predict`); NaN: not known (a model not fitted to data).
    """

    robot: Robot
    kind: str = "inextensible"
    length: np.ndarray = None
    offset: np.ndarray = None
    rotation: np.ndarray = None
    angle: np.ndarray = None
    zero: np.ndarray = None
    gain: np.ndarray = None
    base2sensor: np.ndarray = None
    marker: np.ndarray = None
    hysteresis: np.ndarray = None
    stiffness: np.ndarray = None
    stiffening: np.ndarray = None
    compression: np.ndarray = None
    tendon: np.ndarray = None
    through: np.ndarray = None
    friction: np.ndarray = None
    slack: bool = True
    slack_width: float = 2e-4
    sigma: float = math.nan
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    def __post_init__(self):
        r = self.robot
        m, n = len(r.segments), r.n_tendons
        if self.kind not in KINDS:
            raise InputError(f"kind must be one of {KINDS}, got {self.kind!r}")
        tipm = r.tip_marker
        defaults = {
            "length": [s.length for s in r.segments], "offset": [s.tendon_offset for s in r.segments],
            "rotation": np.zeros(m), "angle": np.zeros(n), "zero": np.zeros(n), "gain": np.ones(n), "base2sensor": np.zeros(6),
            "marker": tipm.offset if tipm is not None and abs(tipm.s - r.length) < 1e-9 else np.zeros(3),
            "hysteresis": np.zeros(n), "stiffness": np.full(m, 0.01), "stiffening": np.zeros(m),
            "compression": np.zeros(m), "tendon": np.ones(m), "through": np.ones(m), "friction": np.zeros(m),
        }
        shapes = {"length": m, "offset": m, "rotation": m, "stiffness": m, "stiffening": m, "compression": m,
                  "tendon": m, "through": m, "friction": m, "angle": n, "zero": n, "gain": n,
                  "hysteresis": n, "base2sensor": 6, "marker": 3}
        for name, size in shapes.items():
            v = getattr(self, name)
            v = np.array(defaults[name] if v is None else v, dtype=float).reshape(-1)
            if v.shape != (size,):
                raise InputError(f"{name} must have shape ({size},) for robot {r.name!r}, got {v.shape}")
            if not np.all(np.isfinite(v)):
                raise InputError(f"{name} must be finite, got {v}")
            v.setflags(write=False)
            object.__setattr__(self, name, v)
        if np.any(self.length <= 0) or np.any(self.offset <= 0):
            raise InputError(f"segment lengths and tendon offsets must be > 0, got {self.length}, {self.offset}")
        if np.any(self.compression < 0):
            raise InputError(f"compression must be >= 0, got {self.compression}")
        if np.any(self.tendon <= 0):
            raise InputError(f"tendon must be > 0, got {self.tendon}")
        if np.any(self.through <= 0):
            raise InputError(f"through must be > 0, got {self.through}")
        if np.any(self.friction < 0):
            raise InputError(f"friction must be >= 0, got {self.friction}")
        if np.any(self.stiffening < 0):
            raise InputError(f"stiffening must be >= 0, got {self.stiffening}")
        if np.any(self.stiffness <= 0):
            raise InputError(f"stiffness must be > 0, got {self.stiffness}")
        sw = np.asarray(self.slack_width, dtype=float).reshape(-1)
        if sw.shape != (1,):
            raise InputError(f"slack_width must be one number (m), got shape {sw.shape}")
        object.__setattr__(self, "slack_width", float(sw[0]))
        if not self.slack_width > 0:
            raise InputError(f"slack_width must be > 0 m, got {self.slack_width}")
        object.__setattr__(self, "sigma", float(self.sigma))
        if not (math.isnan(self.sigma) or self.sigma > 0):
            raise InputError(f"sigma must be > 0 m (or NaN: unknown), got {self.sigma}")

    # ------------------------------------------------------------ construction

    @classmethod
    def nominal(cls, robot: Robot, kind: str = "inextensible", **values) -> CalibratedModel:
        """The robot's nominal model (identity base pose unless given), any group overridden by ``values``."""
        return cls(robot=robot, kind=kind, **values)

    def replace(self, **changes) -> CalibratedModel:
        """A copy with some fields changed (``base`` is accepted for ``base2sensor``)."""
        if "base" in changes:
            changes["base2sensor"] = changes.pop("base")
        return replace(self, _cache={}, **changes)

    def group(self, name: str) -> np.ndarray:
        """Values of a parameter group by its :data:`GROUPS` name."""
        if name == "slack_width":
            return np.array([self.slack_width])
        return self.base2sensor if name == "base" else getattr(self, name)

    @property
    def n_tendons(self) -> int:
        return self.robot.n_tendons

    @property
    def backbone(self) -> Backbone:
        """The declared traits of this model's ``kind``."""
        return BACKBONES[self.kind]

    @property
    def uses_direction(self) -> bool:
        """The tip depends on the direction of each tendon's last move (a nonzero hysteresis)."""
        return bool(np.any(self.hysteresis))

    # the Model protocol's history: the direction of each tendon's last move (tdcr.calib.protocol)
    history_size = property(lambda self: self.n_tendons, doc="History numbers per sample: one direction per tendon.")

    @property
    def uses_history(self) -> bool:
        """The tip depends on the history (the direction of the last moves: backlash or friction)."""
        return self.uses_direction or bool(np.any(self.friction))

    # the direction after a move is the move's own sign, which the inverse does not know in advance: the
    # controllers choose it by their heading (tdcr.control.controllers), they do not carry it
    carries_history = property(lambda self: False, doc="A controller carries the history and inverts at it: no.")

    def start_history(self, q):
        """History of a robot at rest at q: no tendon has moved yet (direction 0), (..., n).

        Parameters
        ----------
        q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n)
        """
        return np.zeros(np.shape(q))

    def advance(self, history, q_prev, q):
        """History after the move q_prev -> q (:func:`tdcr.calib.protocol.directions_advance`).

        Parameters
        ----------
        history, q_prev, q : array_like, shape (..., n)

        Returns
        -------
        ndarray, shape (..., n)
        """
        return directions_advance(history, q_prev, q)

    def history_from_sequence(self, q):
        """Direction of each tendon's last move at each row of a run (:func:`tdcr.calib.tipdata.directions_from_sequence`).

        Parameters
        ----------
        q : array_like, shape (N, n)
            Displacements in recording order.

        Returns
        -------
        ndarray, shape (N, n)
        """
        return directions_from_sequence(q)

    def history_of_run(self, q, direction=None, runs=None):
        """The history of recorded samples: their recorded directions (None: the middle of the backlash).

        Parameters
        ----------
        q : array_like, shape (N, n)
        direction : array_like, shape (N, n), optional
        runs : array_like, shape (N,), optional
            Run of each row (the directions are recorded per row: not needed here).

        Returns
        -------
        ndarray or None
        """
        return direction

    def predict(self, q, direction=None, *, return_std=False):
        """The tip and, with ``return_std``, its standard deviation per axis: the fit's ``sigma`` everywhere.

        Parameters
        ----------
        q, direction : array_like, shape (..., n)
        return_std : bool

        Returns
        -------
        tip : ndarray, shape (..., 3)
        std : ndarray, shape (..., 3), only with ``return_std`` (NaN where ``sigma`` is unknown)
        """
        p = self.tip(q, direction)
        return (p, np.full(p.shape, self.sigma)) if return_std else p

    @property
    def backlash(self) -> np.ndarray:
        """Half-width of each tendon's backlash in displacement (m): ``hysteresis / gain``, (n,)."""
        return self.hysteresis / self.gain

    def at_direction(self, direction) -> CalibratedModel:
        """This model with one fixed direction of the last moves folded into the tendon zeros.

        ``u = gain (q - zero) - hysteresis direction = gain (q - zero')`` with
        ``zero' = zero + hysteresis direction / gain``: the copy, without
        hysteresis, gives the same tip for every q as this model at
        ``direction`` (what :meth:`inverse` solves with, and a controller
        that knows which way each tendon will move).

        Parameters
        ----------
        direction : array_like, shape (n,)
            -1, 0 or +1 per tendon (0: the middle of the backlash).

        Returns
        -------
        CalibratedModel
        """
        d = np.asarray(direction, dtype=float)
        if d.shape != (self.n_tendons,):
            raise InputError(f"direction must have shape ({self.n_tendons},), got {d.shape}")
        if not self.uses_direction:
            return self
        return self.replace(zero=self.zero + self.hysteresis * d / self.gain, hysteresis=np.zeros(self.n_tendons))

    # --------------------------------------------------------------- geometry

    def _robot_eff(self) -> Robot:
        """The robot with calibrated lengths, offsets and pattern rotations (extensible model)."""
        if "robot" not in self._cache:
            seg_of = self.robot.tendon_segment
            segs = tuple(Segment(length=float(L), tendon_offset=float(d),
                                 tendon_angles=tuple(np.asarray(s.tendon_angles) + rot + self.angle[seg_of == j]),
                                 n_sections=s.n_sections, disk_diameter=s.disk_diameter)
                         for j, (s, L, d, rot) in enumerate(zip(self.robot.segments, self.length, self.offset,
                                                                self.rotation)))
            self._cache["robot"] = Robot(self.robot.name, segs, self.robot.actuators)  # markers stay on the nominal body
        return self._cache["robot"]

    def _statics(self):
        """G (n, 2m), tendon stiffness k (n,), bending stiffness kappa (2m,) of the inextensible model."""
        if "statics" not in self._cache:
            r = self.robot
            seg_of = r.tendon_segment
            sigma = (np.concatenate([np.asarray(s.tendon_angles) for s in r.segments]) + self.rotation[seg_of]
                     + self.angle)
            d = self.offset[seg_of]
            m = len(r.segments)
            G = np.zeros((r.n_tendons, 2 * m))
            for j in range(m):
                through = seg_of >= j
                # tendons to distal segments may pass segment j at another radius than their own
                dj = d[through] * np.where(seg_of[through] > j, self.through[j], 1.0)
                G[through, 2 * j] = dj * np.cos(sigma[through])
                G[through, 2 * j + 1] = dj * np.sin(sigma[through])
            # same tendon material: stiffness ~ 1 / length, scaled to 1 for the shortest
            rest = np.cumsum(self.length)[seg_of]
            k = rest.min() / rest * self.tendon[seg_of]
            kappa = np.repeat(self.stiffness * self.offset ** 2, 2)
            self._cache["statics"] = (G, k, kappa)
        return self._cache["statics"]

    def _base2sensor_matrix(self):
        if "R" not in self._cache:
            self._cache["R"] = Rotation.from_rotvec(np.array(self.base2sensor[:3])).as_matrix()
        return self._cache["R"], self.base2sensor[3:]

    def effective(self, q, direction=None):
        """Effective displacements u = gain (q - zero) - hysteresis direction, (..., n) (m)."""
        q = np.asarray(q, dtype=float)
        if q.shape[-1:] != (self.n_tendons,):
            raise InputError(f"q must have shape (..., {self.n_tendons}) for robot {self.robot.name!r}, got {q.shape}")
        u = self.gain * (q - self.zero)
        if direction is not None and np.any(self.hysteresis):
            u = u - self.hysteresis * np.asarray(direction, dtype=float)
        return u

    def bend(self, q, direction=None, *, w0=None, return_stretch=False):
        """Inextensible model: the equilibrium bends w, shape (..., m, 2) (arc coordinates a, b; rad).

        Damped Newton on the convex energy E(w) of the module docstring, all
        samples at once; ``w0`` (..., m, 2) warm-starts it.

        Returns
        -------
        w : ndarray, shape (..., m, 2)
        stretch : ndarray, shape (..., n), only with ``return_stretch``
            r = u - G w (m): negative = slack.
        """
        u = self.effective(q, direction)
        G, k, kappa = self._statics()
        batch = u.shape[:-1]
        uf = u.reshape(-1, u.shape[-1])
        A = G.T * k                                           # (2m, n)
        # Bilateral tendons: (kappa I + G^T diag(k) G) w = G^T diag(k) u, a linear map.
        H_lin = np.diag(kappa) + A @ G
        c3 = np.repeat(self.stiffening, 2)
        if not self.slack and not np.any(c3):
            w = np.linalg.solve(H_lin, (uf @ A.T).T).T
        else:
            w = (np.zeros((uf.shape[0], G.shape[1])) if w0 is None
                 else np.array(w0, dtype=float).reshape(uf.shape[0], -1))
            beta = self.slack_width if self.slack else None

            E = energy_rows(w, uf, G, k, kappa, beta, c3)
            active = np.ones(uf.shape[0], dtype=bool)
            for _ in range(60):
                idx = np.flatnonzero(active)
                if idx.size == 0:
                    break
                wa = w[idx]
                r = uf[idx] - wa @ G.T
                tau, dtau, _ = _ramp(r, beta)
                # grad E = kappa w - G^T (k tau) (+ stiffening);  Hess E = kappa I + G^T diag(k tau') G (+ ...)
                grad = wa * kappa - (tau * k) @ G + _stiffening_grad(wa, kappa, c3)
                H = np.einsum("ai,ni,ib->nab", A, dtau, G) + np.diag(kappa) + _stiffening_hess(wa, kappa, c3)
                step = np.linalg.solve(H, grad[..., None])[..., 0]
                t = np.ones(idx.size)
                Ea = E[idx]
                for _ in range(8):  # backtracking: the ramp's curvature jumps near r = 0
                    wn = wa - t[:, None] * step
                    En = energy_rows(wn, uf[idx], G, k, kappa, beta, c3)
                    bad = En > Ea + 1e-18
                    if not np.any(bad):
                        break
                    t = np.where(bad, 0.5 * t, t)
                w[idx] = wn
                E[idx] = En
                done = np.max(np.abs(t[:, None] * step), axis=1) < 1e-11
                active[idx[done]] = False
        if direction is not None and np.any(self.friction):
            sf = np.sign(np.broadcast_to(np.asarray(direction, float), u.shape)).reshape(uf.shape)
            w = self._bend_friction(w, uf, sf)
        w = w.reshape(batch + (len(self.robot.segments), 2))
        if return_stretch:
            return w, u - np.einsum("ia,...a->...i", G, w.reshape(batch + (-1,)))
        return w

    def force(self, w, u, s, jac=True):
        """Force balance F(w) (N, 2m) of the module docstring and dF/dw (N, 2m, 2m), friction included.

        Without friction F is the gradient of the energy E(w) and dF/dw its Hessian.

        Parameters
        ----------
        w : ndarray, shape (N, 2m)
            Bends (rad).
        u : ndarray, shape (N, n)
            Effective displacements (m).
        s : ndarray, shape (N, n) or None
            Signs of the tendons' last moves (None or 0: no friction).
        jac : bool
            Also return dF/dw.

        Returns
        -------
        F : ndarray, shape (N, 2m)
        dF : ndarray, shape (N, 2m, 2m), only with ``jac``
        """
        G, k, kappa = self._statics()
        beta = self.slack_width if self.slack else None
        c3 = np.repeat(self.stiffening, 2)
        tau, dtau, _ = _ramp(u - w @ G.T, beta)
        fr = s is not None and np.any(self.friction) and np.any(s)
        if fr:
            f, dTheta = _friction_factors(w, s, self.friction)          # (N, n, 2m), (N, 2m, 2m)
            Gf = G * f
        else:
            Gf = np.broadcast_to(G, (len(w),) + G.shape)
        F = w * kappa + _stiffening_grad(w, kappa, c3) - np.einsum("ni,nic->nc", tau * k, Gf)
        if not jac:
            return F
        dF = np.einsum("ni,nic,id->ncd", dtau * k, Gf, G) + np.diag(kappa) + _stiffening_hess(w, kappa, c3)
        if fr:
            # d f_ic / d w_d = -s_i f_ic dTheta_cd
            dF = dF + np.einsum("ni,nic,ncd->ncd", tau * k * s, Gf, dTheta)
        return F, dF

    def _bend_friction(self, w, u, s):
        """Equilibrium with friction (N, 2m): Newton on F(w) = 0 from the frictionless w, |F| backtracking;
        the rare sample where that stalls (a nearly singular dF/dw at a kink of the slack ramp) is solved
        on its own by MINPACK's hybrid method from the frictionless w. The force balance is not a
        gradient, and for directions no recording produces (drawn independently per tendon) it can
        have no root: such a sample keeps the point of least |F| found (tests/test_model.py checks
        that recorded sequences reach |F| < 1e-14)."""
        w0 = w
        w = w.copy()
        F, dF = self.force(w, u, s)
        nrm = np.einsum("nc,nc->n", F, F)
        active = np.ones(len(w), bool)
        for _ in range(40):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            step = np.linalg.solve(dF[idx], F[idx][..., None])[..., 0]
            t = np.ones(idx.size)
            # backtracking on |F|^2: the Newton step descends it, but past a kink of the slack ramp only
            # a short one (rarely below 1e-3 of the step)
            for _ in range(30):
                wn = w[idx] - t[:, None] * step
                Fn = self.force(wn, u[idx], s[idx], jac=False)
                nn = np.einsum("nc,nc->n", Fn, Fn)
                bad = nn > nrm[idx]
                if not np.any(bad):
                    break
                t = np.where(bad, 0.5 * t, t)
            ok = ~bad
            w[idx[ok]] = wn[ok]
            Fa, dFa = self.force(w[idx], u[idx], s[idx])
            F[idx], dF[idx] = Fa, dFa
            nrm[idx] = np.einsum("nc,nc->n", Fa, Fa)
            done = (np.max(np.abs(t[:, None] * step), axis=1) < 1e-11) | bad
            active[idx[done]] = False
        tol = 1e-9 * float(np.max(self._statics()[2]))        # force units: kappa times 1e-9 rad
        from scipy.optimize import root
        for i in np.flatnonzero(np.max(np.abs(F), axis=1) > tol):
            sol = root(lambda x, i=i: self.force(x[None], u[i:i + 1], s[i:i + 1], jac=False)[0], w0[i],
                       jac=lambda x, i=i: self.force(x[None], u[i:i + 1], s[i:i + 1])[1][0], method="hybr",
                       options={"xtol": 1e-13})
            if np.max(np.abs(sol.fun)) < np.max(np.abs(F[i])):
                w[i] = sol.x
        return w

    def coords(self, q, direction=None):
        """Arc coordinates (ell, a, b) of every segment, shape (..., m, 3)."""
        if not self.backbone.equilibrium:
            r = self._robot_eff()
            lengths = r.rest_lengths - self.effective(q, direction)
            return K._coords_from_tendon_lengths(lengths, r, None)
        w = self.bend(q, direction)
        return self.coords_from_bend(w, self.effective(q, direction))

    def coords_from_bend(self, w, u):
        """Inextensible model: arc coordinates (..., m, 3) from bends w (..., m, 2) and effective
        displacements u (..., n); the lengths shorten with the tendon tension (``compression``)."""
        w = np.asarray(w, dtype=float)
        ell = np.broadcast_to(self.length, w.shape[:-1])
        if np.any(self.compression):
            G, k, _ = self._statics()
            r = u - np.einsum("ia,...a->...i", G, w.reshape(w.shape[:-2] + (-1,)))
            tension = k * _ramp(r, self.slack_width if self.slack else None)[0]
            seg_of = self.robot.tendon_segment
            # tendons through segment j: those ending in j or beyond
            through = np.stack([tension[..., seg_of >= j].sum(-1) for j in range(len(self.robot.segments))], -1)
            ell = ell - self.compression * through
        return np.concatenate([ell[..., None], w], axis=-1)

    def tip2base(self, q, direction=None):
        """Tip frame in the base frame, shape (..., 4, 4)."""
        x = self.coords(q, direction)
        if x.shape[-2] == 1:                     # one segment: no product to form
            return K._transform_from_coords(x[..., 0, :])
        return K._compose(K._transform_from_coords(x))[..., -1, :, :]

    def _to_sensor(self, p):
        R, t = self._base2sensor_matrix()
        return p @ R.T + t

    def tip(self, q, direction=None):
        """Tip marker position in the sensor frame.

        Parameters
        ----------
        q : array_like, shape (..., n)
            Tendon displacements (m), positive = pulled.
        direction : array_like, shape (..., n), optional
            Sign of each tendon's last move (for the hysteresis term); None
            puts every tendon in the middle of its backlash.

        Returns
        -------
        tip : ndarray, shape (..., 3)
            Tip marker position (m) in the sensor frame.
        """
        T = self.tip2base(q, direction)
        return self._to_sensor(T[..., :3, :3] @ self.marker + T[..., :3, 3])

    def markers(self, q, direction=None):
        """Positions of the robot's markers in the sensor frame, shape (..., K, 3).

        The markers of the robot file, at their material arc lengths on the
        calibrated arcs; the tip marker (if it is at the tip) uses the
        calibrated ``marker`` offset.
        """
        x = self.coords(q, direction)
        kappa, phi, ell = K.arc_from_coords(x)
        # marker s is measured on the nominal body; backbone_transforms maps it to
        # the same fraction of the calibrated arc
        p = K.marker_positions(kappa, phi, ell, self.robot)
        tipm = self.robot.tip_marker
        for k, mk in enumerate(self.robot.markers):
            if mk is tipm and abs(mk.s - self.robot.length) < 1e-9:
                T = K._compose(K._transform_from_coords(x))[..., -1, :, :]
                p[..., k, :] = T[..., :3, :3] @ self.marker + T[..., :3, 3]
        return self._to_sensor(p)

    def jacobian(self, q, direction=None, *, step=1e-7):
        """d tip / d q, shape (..., 3, n) (m/m).

        Extensible model with the marker on the tip frame's origin: analytic,
        :func:`tdcr.calib.kinematics.tip_jacobian` and the chain rule through
        gains and the base rotation. Otherwise central differences of
        :meth:`tip` (one vectorised call for all 2n perturbations).
        """
        q = np.asarray(q, dtype=float)
        R, _ = self._base2sensor_matrix()
        if self.backbone.closed_form_jacobian and not np.any(self.marker):
            J = K.tip_jacobian(self.effective(q, direction), self._robot_eff())
            return R @ J * self.gain
        n = self.n_tendons
        E = np.eye(n) * step
        qq = np.concatenate([q[..., None, :] + E, q[..., None, :] - E], axis=-2)   # (..., 2n, n)
        dd = None if direction is None else np.broadcast_to(np.asarray(direction, float)[..., None, :], qq.shape)
        p = self.tip(qq, dd)
        return np.swapaxes((p[..., :n, :] - p[..., n:, :]) / (2 * step), -1, -2)

    # --------------------------------------------------------------- inverse

    def inverse(self, target, q0=None, *, direction=None, q_min=None, q_max=None, pretension=5e-4, iterations=60,
                damping=1e-3, tol=1e-9, stall=1e-3, return_info=False):
        """Tendon displacements that put the tip marker at ``target``, or at the nearest point it can reach.

        Bounded work whatever the target: the iteration stops at ``tol``, and
        also when two iterations in a row improve the worst tip error by less
        than a fraction ``stall`` of its best so far (a target off the
        reachable set: the solution is then the nearest reachable point, where
        the error stops shrinking; one bad step far from the start, which the
        undamped first steps of a batch can take, does not stop it).

        Inextensible model without axial compression (:meth:`_inverse_bend`):
        the tip depends on the bends w alone, so the target is solved for in
        bend space by Gauss-Newton on the kinematics (no equilibrium solve in
        the loop), and q follows in closed form from the equilibrium
        ``kappa w = G^T k tau`` with each segment's least-stretched tendon at
        ``pretension``. Where that q leaves the bounds, and for the other
        models: damped least squares in q, ``dq = J^T (J J^T + lambda^2 I)^-1 e``,
        clipped to the bounds; in the inextensible model the steps use only
        the differential modes and each segment's common mode is then set so
        that its least-stretched tendon keeps ``pretension`` of stretch (m).
        The extensible model of several segments is redundant (n tendons, a 3D
        target): its steps weigh each segment's common mode ``COMMON_MODE_COST``
        times its bends, so the bends reach the target and a segment's length
        changes only where bending cannot (released tendons go slack); each
        step also takes the common modes toward zero inside the tip's null
        space (so a warm start leaves none behind) and moves no tendon by more
        than ``MAX_STEP_M``; where those steps stop short, plain ones go on.

        Parameters
        ----------
        target : array_like, shape (..., 3)
            Tip marker positions in the sensor frame (m).
        q0 : array_like, shape (..., n), optional
            Start (default: zeros, the straight robot).
        direction : array_like, shape (n,), optional
            Direction each tendon will have moved in (hysteresis: :meth:`at_direction`);
            None: the middle of the backlash.
        q_min, q_max : float or array_like (n,), optional
            Displacement bounds (m); default +- the actuator stroke.
        pretension : float
            Minimum stretch (m) on the least-pulled tendon of each segment
            (inextensible model only).
        iterations : int
            At most this many iterations.
        damping : float
            Damping lambda of the least-squares steps, relative to the robot's length.
        tol : float
            Tip error (m, per axis) at which a target counts as reached.
        stall : float
            Relative improvement of the tip error below which an iteration has stalled.
        return_info : bool
            Also return the iterations used (the largest over the batch).

        Returns
        -------
        q : ndarray, shape (..., n)
        iterations : int, only with ``return_info``
        """
        if direction is not None and self.uses_direction:
            return self.at_direction(direction).inverse(target, q0, q_min=q_min, q_max=q_max, pretension=pretension,
                                                        iterations=iterations, damping=damping, tol=tol, stall=stall,
                                                        return_info=return_info)
        target, lo, hi, q = self._inverse_start(target, q0, q_min, q_max)
        compress = self._compresses
        used = 0
        if self.backbone.equilibrium and not compress:
            qb, used, inside = self._inverse_bend(target, q, pretension, lo, hi, iterations, tol, stall)
            if np.all(inside):
                return (qb, used) if return_info else qb
            # where the bend-space solution needs more than the stroke: the bounded q iteration from there
            q = np.where(inside[..., None], qb, np.clip(qb, lo, hi))
        q, used_q = self._inverse_q(self.tip, self.jacobian, target, q, pretension, lo, hi, iterations, damping,
                                    tol, stall, compress)
        return (q, used + used_q) if return_info else q

    def solve_inverse(self, tip, jacobian, target, q0=None, *, q_min=None, q_max=None, pretension=5e-4,
                      iterations=60, damping=1e-3, tol=1e-9, stall=None):
        """:meth:`inverse` for another forward model of this robot (e.g. physics plus a learned residual).

        The damped least-squares steps of :meth:`inverse` use ``tip`` and
        ``jacobian``; the tendon modes, bounds and pretension are this model's
        (a property of the tendons, not of the tip map). By default every
        iteration runs until ``tol`` (a learned map need not improve
        monotonically); ``stall`` as in :meth:`inverse` bounds the work.

        Parameters
        ----------
        tip : callable
            ``tip(q) -> (..., 3)``.
        jacobian : callable
            ``jacobian(q) -> (..., 3, n)``.
        target, q0, q_min, q_max, pretension, iterations, damping, tol, stall
            As :meth:`inverse`.

        Returns
        -------
        q : ndarray, shape (..., n)
        """
        target, lo, hi, q = self._inverse_start(target, q0, q_min, q_max)
        compress = self._compresses
        return self._inverse_q(tip, jacobian, target, q, pretension, lo, hi, iterations, damping, tol, stall,
                               compress)[0]

    @property
    def _compresses(self) -> bool:
        """An equilibrium backbone with axial compliance: the tip depends on the common modes too."""
        return self.backbone.equilibrium and bool(np.any(self.compression))

    def _inverse_start(self, target, q0, q_min, q_max):
        """Checked target, bounds (lo, hi) and start q of an inverse."""
        target = np.asarray(target, dtype=float)
        if target.shape[-1:] != (3,):
            raise InputError(f"target must have shape (..., 3), got {target.shape}")
        n = self.n_tendons
        stroke = self.robot.actuators.stroke
        lo = np.broadcast_to(-stroke if q_min is None else np.asarray(q_min, float), (n,))
        hi = np.broadcast_to(stroke if q_max is None else np.asarray(q_max, float), (n,))
        q = np.zeros(target.shape[:-1] + (n,)) if q0 is None else np.array(
            np.broadcast_to(q0, target.shape[:-1] + (n,)), dtype=float)
        return target, lo, hi, q

    def _inverse_q(self, tip, jacobian, target, q, pretension, lo, hi, iterations, damping, tol, stall, compress):
        """Damped least squares in q on the forward map ``tip`` within the bounds (see :meth:`inverse`);
        (q, iterations used)."""
        n = self.n_tendons
        seg_of = self.robot.tendon_segment
        m = len(self.robot.segments)
        # each segment's common mode (unit columns) and an orthonormal basis of the differential modes
        C = np.stack([(seg_of == j) / math.sqrt(np.sum(seg_of == j)) for j in range(m)], axis=1)
        D = np.linalg.svd(np.eye(n) - C @ C.T)[0][:, : n - m]
        if self.backbone.equilibrium and not compress:
            phases = [(D, np.inf, stall, None)]
        elif m > 1 and not self.backbone.equilibrium:
            # extensible, several segments: a 3D target leaves n - 3 directions free, and the plain
            # minimum-norm step spends them on lengthening one segment and shortening another (released
            # tendons, slack on a real robot). Steps in the common modes cost COMMON_MODE_COST^2 times
            # more, so the bends reach the target and the lengths change only where bends cannot;
            # those steps are long from the straight robot (its lateral Jacobian is small): capped.
            # Where they stop short (a short robot's bends are far from linear over a step), the plain
            # steps go on from there.
            # Each step also relaxes the common modes toward zero inside the steps' null space (what a
            # warm start from another solution, or a controller's correction, left there stays otherwise:
            # a closed loop walked a segment's common mode to 20 mm along a run).
            weighted = np.concatenate([D, C / COMMON_MODE_COST], axis=1)
            phases = [(weighted, MAX_STEP_M, 1e-3 if stall is None else stall, C), (np.eye(n), np.inf, stall, None)]
        else:
            phases = [(np.eye(n), np.inf, stall, None)]
        lam2 = (damping * self.robot.length) ** 2
        used = 0
        for B, cap, phase_stall, relax in phases:
            q, used, err = self._dls(tip, jacobian, target, q, B, cap, lam2, pretension, lo, hi, iterations - used,
                                     tol, phase_stall, compress, used, relax)
            if err < tol:
                break
        if self.backbone.equilibrium:
            q = self._set_pretension(q, pretension, lo, hi, floor_only=compress)
        return q, used

    def _dls(self, tip, jacobian, target, q, B, cap, lam2, pretension, lo, hi, iterations, tol, stall, compress,
             used, relax=None):
        """Damped least-squares steps ``dq = B dz`` (each at most ``cap`` on any tendon) until ``tol``, a
        stall or ``iterations``; (q, iterations used in all, worst tip error). With ``relax`` (n, m: the
        last m columns of B scaled), half of ``relax^T q`` is also removed per step inside the null space."""
        worst, idle, patience = np.inf, 0, 2
        err = np.inf
        for _ in range(max(iterations, 0)):
            used += 1                     # iterations are counted as checks of the error, the last included
            if self.backbone.equilibrium:
                q = self._set_pretension(q, pretension, lo, hi, floor_only=compress)
            e = target - tip(q)
            err = np.max(np.abs(e), initial=0.0)
            if stall is not None:
                worst, idle = (err, 0) if err < worst * (1 - stall) else (worst, idle + 1)
            left = 0.0 if relax is None else np.max(np.abs(q @ relax), initial=0.0)
            if (err < tol and left < RELAXED_M) or idle >= patience:
                break                     # reached, or no longer improving: the nearest reachable point
            JB = jacobian(q) @ B                                # (..., 3, n')
            JJt = JB @ np.swapaxes(JB, -1, -2) + lam2 * np.eye(3)
            dz = np.einsum("...ji,...j->...i", JB, np.linalg.solve(JJt, e[..., None])[..., 0])
            if relax is not None:
                # secondary task: common modes -> 0, projected on the null space of the primary step
                # (B's common columns are C / COMMON_MODE_COST, so a z step of -c COST moves them by -c)
                sz = np.zeros(dz.shape)
                sz[..., -relax.shape[1]:] = -0.5 * COMMON_MODE_COST * (q @ relax)
                sz = sz - np.einsum("...ji,...j->...i", JB, np.linalg.solve(JJt, JB @ sz[..., None])[..., 0])
                dz = dz + sz
            dq = dz @ B.T
            big = np.max(np.abs(dq), axis=-1, keepdims=True)
            q = np.clip(q + dq * np.minimum(1.0, cap / np.maximum(big, 1e-300)), lo, hi)
        return q, used, err

    def _tip_from_bend(self, w):
        """Inextensible model without compression: tip marker (..., 3) in the sensor frame from bends (..., m, 2)."""
        x = np.concatenate([np.broadcast_to(self.length, w.shape[:-1])[..., None], w], axis=-1)
        T = K._transform_from_coords(x[..., 0, :]) if x.shape[-2] == 1 else \
            K._compose(K._transform_from_coords(x))[..., -1, :, :]
        return self._to_sensor(T[..., :3, :3] @ self.marker + T[..., :3, 3])

    def _inverse_bend(self, target, q0, pretension, lo, hi, iterations, tol, stall):
        """Bend-space inverse of the inextensible model: (q, iterations used, inside the bounds)."""
        G, k, kappa = self._statics()
        m = len(self.robot.segments)
        batch = target.shape[:-1]
        # start: the bilateral (linear) equilibrium of q0, exact while every tendon is taut
        A = G.T * k
        w = np.linalg.solve(np.diag(kappa) + A @ G, (self.effective(q0).reshape(-1, self.n_tendons) @ A.T).T).T
        w = w.reshape(batch + (2 * m,))
        h = 1e-6
        E = np.eye(2 * m) * h
        lam2 = (1e-6) ** 2
        worst, idle, patience = np.inf, 0, 2
        used = 0
        for used in range(1, iterations + 1):  # noqa: B007 (the count is returned)
            # one batched kinematics call: the point and its 2m forward differences
            ww = np.concatenate([w[..., None, :], w[..., None, :] + E], axis=-2)
            p = self._tip_from_bend(ww.reshape(ww.shape[:-1] + (m, 2)))
            e = target - p[..., 0, :]
            err = np.max(np.abs(e), initial=0.0)
            worst, idle = (err, 0) if err < worst * (1 - stall) else (worst, idle + 1)
            if err < tol or idle >= patience:
                break
            J = np.swapaxes(p[..., 1:, :] - p[..., :1, :], -1, -2) / h       # (..., 3, 2m)
            # Gauss-Newton (Levenberg-damped): a target off the surface converges to its nearest point
            JtJ = np.swapaxes(J, -1, -2) @ J + lam2 * np.eye(2 * m)
            dw = np.linalg.solve(JtJ, np.einsum("...ji,...j->...i", J, e)[..., None])[..., 0]
            # at most 0.3 rad of bend a step: a far target cannot throw the iterate past a half turn
            big = np.max(np.abs(dw), axis=-1, keepdims=True)
            w = w + dw * np.minimum(1.0, 0.3 / np.maximum(big, 1e-300))
        q = self._q_from_bend(w.reshape(batch + (m, 2)), pretension)
        inside = np.all((q >= lo - 1e-12) & (q <= hi + 1e-12), axis=-1)
        return q, used, inside

    def _q_from_bend(self, w, pretension):
        """Displacements (..., n) whose equilibrium is the bend w (..., m, 2), each segment's least-stretched
        tendon at ``pretension``: solves kappa w + stiffening = G^T (k tau) for the tensions, then
        u = G w + r with r = tau^-1 (the ramp inverted)."""
        G, k, kappa = self._statics()
        seg_of = self.robot.tendon_segment
        m = len(self.robot.segments)
        wf = w.reshape(-1, 2 * m)
        f = wf * kappa + _stiffening_grad(wf, kappa, np.repeat(self.stiffening, 2))       # (N, 2m)
        P = G.T * k                                                                      # (2m, n)
        beta = self.slack_width if self.slack else None
        tau_min = _ramp(np.array([float(pretension)]), beta)[0][0]
        # the minimum-norm tensions, then each segment's common mode (in tension) lifted to the pretension
        # and the equilibrium restored by a minimum-norm correction (exact when the common modes are
        # null modes of P, as for evenly spaced tendons; a few rounds otherwise)
        Pp = np.linalg.pinv(P)
        tau = f @ Pp.T
        for _ in range(4):
            for j in range(m):
                own = seg_of == j
                tau[:, own] += (tau_min - tau[:, own].min(axis=1))[:, None]
            tau = tau - (tau @ P.T - f) @ Pp.T
        if beta is None:
            r = tau
        else:
            tau = np.maximum(tau, 1e-18)
            r = np.where(tau >= beta, tau, 2 * np.sqrt(beta * tau) - beta)
        u = wf @ G.T + r
        q = u / self.gain + self.zero
        return q.reshape(w.shape[:-2] + (self.n_tendons,))

    def _set_pretension(self, q, pretension, lo, hi, floor_only=False):
        """Shift each segment's common mode so its least-stretched tendon has ``pretension`` of stretch
        (with ``floor_only``: at least that much)."""
        seg_of = self.robot.tendon_segment
        for _ in range(3):  # a distal shift changes proximal stretches a little: repeat
            _, r = self.bend(q, return_stretch=True)
            for j in range(len(self.robot.segments)):
                own = seg_of == j
                # r is in effective units (gain); divide to get displacement
                shift = (pretension - np.min(r[..., own], axis=-1)) / np.mean(self.gain[own])
                if floor_only:
                    shift = np.maximum(shift, 0.0)
                q = q.copy()
                q[..., own] = np.clip(q[..., own] + shift[..., None], lo[own], hi[own])
        return q

    # -------------------------------------------------------------- JSON

    def to_dict(self) -> dict:
        """Plain-JSON form (SI); ``from_dict(to_dict(m)) == m`` in every value."""
        return {"format": _FORMAT, "version": 1, "kind": self.kind,
                "robot": robot_to_dict(self.robot),
                "params": {g: self.group(g).tolist() for g in GROUPS if g != "slack_width"},
                "slack": self.slack, "slack_width_m": self.slack_width,
                **({} if math.isnan(self.sigma) else {"sigma_m": self.sigma}),
                "units": "SI: m, rad; base = rotation vector (rad) + translation (m) of base2sensor"}

    def to_json(self, **kw) -> str:
        """The model as JSON text (``json.dumps`` keywords in ``kw``); :meth:`from_json` reads it back."""
        return json.dumps(self.to_dict(), **kw)

    @classmethod
    def from_dict(cls, d: dict) -> CalibratedModel:
        if not isinstance(d, dict) or d.get("format") != _FORMAT:
            raise InputError(f"not a {_FORMAT} JSON document (format = {d.get('format') if isinstance(d, dict) else d!r})")
        p = d["params"]
        unknown = set(p) - set(GROUPS)
        if unknown:
            raise InputError(f"unknown parameter group(s) {sorted(unknown)}; known: {GROUPS}")
        vals = {("base2sensor" if g == "base" else g): p[g] for g in GROUPS if g in p and g != "slack_width"}
        return cls(robot=robot_from_dict(d["robot"]), kind=d["kind"], slack=bool(d.get("slack", True)),
                   slack_width=float(d.get("slack_width_m", 2e-4)), sigma=float(d.get("sigma_m", math.nan)), **vals)

    @classmethod
    def from_json(cls, text: str) -> CalibratedModel:
        """A model from :meth:`to_json`'s text.

        Raises
        ------
        InputError
            Not JSON, not a model document, or a field missing or malformed (naming it).
        """
        try:
            d = json.loads(text)
        except json.JSONDecodeError as e:
            raise InputError(f"not valid JSON: {e}") from None
        try:
            return cls.from_dict(d)
        except KeyError as e:
            raise InputError(f"model JSON: field {e.args[0]!r} missing") from None
        except (TypeError, AttributeError) as e:
            raise InputError(f"model JSON: a field has the wrong type: {e}") from None


# bend angle below which theta = |w| is rounded off (its derivative is undefined at the straight segment)
_THETA_EPS = 1e-3


def _friction_factors(w, s, mu):
    """Capstan factors f (N, n, 2m) = exp(-s_i Theta_j(c)) per tendon and bend coordinate, and
    dTheta (N, 2m, 2m) = d Theta_j(c) / d w_d (the module docstring's friction)."""
    N, P = w.shape
    m = P // 2
    wj = w.reshape(N, m, 2)
    rt = np.sqrt((wj * wj).sum(-1) + _THETA_EPS ** 2)
    theta = rt - _THETA_EPS                                          # (N, m)
    C = np.tril(np.ones((m, m)), -1) + 0.5 * np.eye(m)              # Theta_j = sum_l C_jl mu_l theta_l
    Theta = (theta * mu) @ C.T                                       # (N, m)
    f = np.exp(-s[:, :, None] * np.repeat(Theta, 2, axis=1)[:, None, :])
    dth = (wj / rt[..., None]).reshape(N, P)                         # d theta_l / d w_d, d in segment l
    dTheta = np.repeat(np.repeat(C * mu, 2, axis=0), 2, axis=1)[None] * dth[:, None, :]
    return f, dTheta


def energy_rows(w, u, G, k, kappa, beta, c3=None):
    """E(w) of :meth:`CalibratedModel.bend` for rows of w (N, 2m) and u (N, n); beta None = bilateral."""
    r = u - w @ G.T
    rho = _ramp(r, beta)[2]
    E = 0.5 * (w * w) @ kappa + rho @ k
    if c3 is not None and np.any(c3):
        s2 = _seg_sq(w)
        E = E + 0.25 * (s2 * s2 * c3.reshape(-1, 2)[:, 0] * kappa.reshape(-1, 2)[:, 0]).sum(-1)
    return E


def _seg_sq(w):
    """|w_j|^2 per segment, (N, m), from w (N, 2m)."""
    return (w.reshape(w.shape[0], -1, 2) ** 2).sum(-1)


def _stiffening_grad(w, kappa, c3):
    """d/dw of 1/4 kappa c |w_j|^4 = kappa c |w_j|^2 w_j, (N, 2m)."""
    if not np.any(c3):
        return 0.0
    return np.repeat(_seg_sq(w), 2, axis=1) * w * kappa * c3


def _stiffening_hess(w, kappa, c3):
    """Hessian of the stiffening energy: kappa c (|w_j|^2 I + 2 w_j w_j^T) per segment block, (N, 2m, 2m)."""
    if not np.any(c3):
        return 0.0
    N, P = w.shape
    H = np.zeros((N, P, P))
    s2 = _seg_sq(w)
    for j in range(P // 2):
        wj = w[:, 2 * j:2 * j + 2]
        f = kappa[2 * j] * c3[2 * j]
        H[:, 2 * j:2 * j + 2, 2 * j:2 * j + 2] = f * (s2[:, j, None, None] * np.eye(2)
                                                     + 2 * wj[:, :, None] * wj[:, None, :])
    return H
