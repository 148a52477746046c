r"""A second virtual plant: an inextensible elastic rod with gravity, tendons that only pull.

Sits under the virtual rig (:mod:`tdcr.control.rigs.virtual`) beside the spring
backbone (:mod:`tdcr.control.sim.plant`), with the same contract: true tendon
displacements in, disk frames, marker positions and tendon tensions out. Where
the spring plant's backbone shortens under tendon tension, this backbone is a
rod that cannot change length: a tendon's pull bends it, and a common-mode pull
on all tendons only raises every tension (the cables stretch, the rod does not
shorten) until the rig's actuators stall at their force limit
(:mod:`tdcr.control.sim.actuators` reads ``state.tensions``). Its tip reaches a
2-D surface per segment, not the 3-D workspace of the extensible CC model.

Model
-----
The rod (true length L, the robot file's length perturbed per seed) is a chain
of N rigid links joined by 2-DOF elastic hinges without torsion (a Hencky bar
chain), ``links_per_section`` hinges per section between spacer disks (2 for
the seed robot's 7 sections: 14 links). Hinges sit at the midpoints of N equal
pieces of the rod, s_j = (j + 1/2) h / m inside each section of length h, so
that the rod starts and ends with a half link, every disk sits in the middle
of a link (perpendicular to the rod there), and under a pure end moment every
hinge turns by the same angle: the hinge stiffness is beam theory's
k = E I / (h / m) (the piece of rod each hinge stands for), and the total bend
M L / (E I) is exact for any N. Hinge j's rotation is exp([w_j]) with
w_j = (-beta_y, beta_x, 0) in the frame of the link before it; its unknowns
beta_j (rad) are the bending vector, as in the spring plant.

Equilibrium minimises, per step,

    Phi(beta) = sum_j k_j |beta_j|^2 / 2                      rod bending
              - sum_b m_b g_base . c_b(beta)                  gravity on links and disks
              + sum_i K_c max(0, path_i - L_i)^2 / 2           one-sided stiff tendons
              + sum_j huber_j(beta_j - z_j)                   optional joint friction
              + sum_j k_lim max(0, |beta_j| - lim)^2 / 2       disks touching

where path_i is the length of tendon i's straight chords between its holes in
consecutive disks (offset d_i, angle sigma_i in each disk's frame) up to the
last disk of its segment, L_i = rest_i - q_i - zero_offset_i is the free cable
length the actuator sets (rest_i: the path on the straight true rod less the
pretension's stretch, so that at q = 0 every tendon carries ``pretension``
before the seed-drawn zero offsets), and the tension is
t_i = K_c max(0, path_i - L_i): zero when slack, and large but finite when the
actuator pulls past the rod's geometric path (a stiff cable of axial
stiffness K_c: the problem stays well-posed where a rigid cable would be an
unsolvable constraint; the kink at slack is rounded over the first 10 um of
stretch so that Newton's method does not cycle there). The friction element is the spring plant's Coulomb
element (pre-sliding stiffness in series with a slider, a play operator
updated after each step).

The gradient is analytic: the tendons' forces t_i (e_(k) - e_(k-1)) on their
holes (e: unit chord vectors) and the weights m_b g, summed distally into the
moment M_j about each hinge point, give dPhi/dbeta_j = k_j beta_j - J_j^T M_j,
J_j the hinge's angular velocity per unit beta (the SO(3) left Jacobian in the
parent link's frame). The Hessian is the forward difference of that gradient,
all 2N + 1 evaluations in one batch (the chain is vectorised over a leading
axis); Newton steps with an Armijo line search, and a warm start extrapolated
from the last two steps, as the spring plant. Seed trajectory through the rig at
15 fps (benchmarks/bench_plants.py, CPU time, both plants interleaved): 0.61 ms a
step on average (spring plant 0.55 ms), 1.5 ms (1.1 ms) on frames where the
actuators move, 3.9 Newton iterations there, mostly without a new Hessian; a cold
solve from the straight rod 3.3 ms, 6.7 iterations; the rig runs 26x real time
(the spring plant's 33x) on a shared 2-core machine.

Default physical numbers (for the seed robot, 0.22 m, 7 sections, 0.08 m disks,
d = 32 mm)
--------------------------------------------------------------------------
- Rod: superelastic nitinol, 2.5 mm diameter, E = 60 GPa (austenite, between the
  40-75 GPa of suppliers' sheets), density 6450 kg/m^3: E I = E pi D^4 / 64 =
  0.115 N m^2, 31.7 g/m. The seed's bend (kappa = 1/0.14) needs E I kappa / d =
  26 N of differential tension and strains the rod by kappa D / 2 = 0.9 %, inside
  nitinol's superelastic range. (A PVC rod, E ~ 3 GPa, of 5.3 mm would have the same
  E I but be strained 1.9 % there, near PVC's yield.)
- Disks: 21 g each (0.08 m PVC, 3 mm thick, density 1400 kg/m^3); the base disk is clamped.
- Tendons: K_c = 1.5e4 N/m (the spring plant's 0.5 mm braided line with its mount),
  pretension 2 N: a common-mode pull of 10 mm reaches the actuators' 150 N stall.
- Tendon compression softens the rod: the straight rod's lowest stiffness (the
  smallest eigenvalue of the Hessian, 7.3 N m/rad unloaded) falls linearly with
  the common-mode tension and reaches zero, where the rod would buckle in a wavy
  mode, at a total tension of 930 N (measured; 8 E I / h^2 for h = 31 mm): twice
  the 3 x 150 N the actuators can apply, so a stalled rod stays straight. (Above
  it a perfectly symmetric straight rod is an unstable equilibrium that Newton's
  method may still return; gravity and the drawn tilt break the symmetry.)
- Joint friction off by default (a rod has no joints; the disk holes' friction
  is optional: ``friction_on``, ``friction_moment`` per hinge).
- Seed-drawn geometry (:func:`draw_rod_params`): the spring plant's ranges and draw
  order, so seed 0 is a rod 2.3 % shorter than its robot file (+-5 %), with
  tendon offsets +-10 %, zero offsets +-2 mm, pattern rotation +-5 deg and base
  tilt +-1 deg about x and y.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

import numpy as np
from tdcr.calib.robot import Robot
from tdcr.control.exceptions import InputError
from tdcr.control.sim.plant import perturbed_geometry

__all__ = [
    "ROD_RANGES",
    "RodParams",
    "RodPlant",
    "RodState",
    "draw_rod_params",
    "nominal_rod_params",
    "rod_plant",
]

# Half-ranges of the true robot around the nominal one: the spring plant's, drawn in
# the same order, so that a seed perturbs both plants' geometry alike.
ROD_RANGES = {
    "tendon_offset_rel": 0.10,
    "length_rel": 0.05,             # the rod's true length, L (1 + U(-0.05, 0.05))
    "zero_offset_m": 0.002,
    "pattern_rotation_rad": math.radians(5.0),
    "base_tilt_rad": math.radians(1.0),
}

# Continuous-routing robots have no disks; the rod still needs sections to route its chords.
_SECTIONS_IF_CONTINUOUS = 10
_I3 = np.eye(3)
# Stretch (m) over which a cable's tension rises smoothly from zero (0.075 N at its end with the
# default K_c): without it the tension's kink at slack/taut makes Newton's method cycle
# around a tendon that is just taut; beyond it the tension is K_c (stretch - band / 2).
_SLACK_BAND = 1e-5
_I2 = np.eye(2)


# ------------------------------------------------------------------ parameters

@dataclass(frozen=True)
class RodParams:
    """True physical parameters of the rod robot (SI units, radians).

    Attributes
    ----------
    segment_lengths : tuple of float, (n_segments,)
        True rod length of each segment (m): the rod's arc length, which never changes.
    sections_per_segment : tuple of int, (n_segments,)
        Spacer sections (disks) per segment.
    tendon_offsets, tendon_angles : tuple of float, (n_tendons,)
        True hole offset d_i (m) and angle sigma_i (rad, pattern rotation included).
    tendon_segment : tuple of int, (n_tendons,)
        Segment each tendon ends in (at that segment's last disk).
    zero_offsets : tuple of float, (n_tendons,)
        Extra pull of each tendon at q = 0 (m): L_i = rest_i - q_i - zero_offset_i.
    pattern_rotation : tuple of float, (n_segments,)
        Drawn rotation of each segment's tendon pattern (rad); for the record.
    base_tilt : tuple of float, (2,)
        Tilt of the base about world x and y (rad): base2world = exp([tx, ty, 0]x).
    links_per_section : int
        Hinges (rigid links) per section; 2 gives the seed robot's 14 links.
    youngs_modulus, rod_diameter, rod_density : float
        The rod's E (Pa), diameter D (m) and density (kg/m^3): E I = E pi D^4 / 64.
    disk_mass : float
        Mass of one spacer disk (kg), at its centre on the rod.
    gravity : tuple of float, (3,)
        Gravitational acceleration in the world frame (m/s^2).
    tendon_stiffness : float
        K_c, axial stiffness of a tendon path, cable plus mount (N/m).
    pretension : float
        Tension of every tendon on the straight rod at q = 0 before zero offsets (N).
    friction_moment, friction_stiffness : float
        Coulomb moment (N m) and pre-sliding stiffness (N m / rad) of each hinge's friction element.
    joint_limit : float
        Bend of one section at which neighbouring disks touch (rad), shared by its hinges.
    limit_stiffness : float
        Contact stiffness beyond the limit, per section (N m / rad).
    gravity_on, friction_on : bool
    """

    segment_lengths: tuple
    sections_per_segment: tuple
    tendon_offsets: tuple
    tendon_angles: tuple
    tendon_segment: tuple
    zero_offsets: tuple
    pattern_rotation: tuple
    base_tilt: tuple = (0.0, 0.0)
    links_per_section: int = 2
    youngs_modulus: float = 60e9
    rod_diameter: float = 2.5e-3
    rod_density: float = 6450.0
    disk_mass: float = 0.021
    gravity: tuple = (0.0, 0.0, -9.81)
    tendon_stiffness: float = 1.5e4
    pretension: float = 2.0
    friction_moment: float = 0.03
    friction_stiffness: float = 100.0
    joint_limit: float = 0.8
    limit_stiffness: float = 200.0
    gravity_on: bool = True
    friction_on: bool = False

    def __post_init__(self):
        for name in ("segment_lengths", "sections_per_segment", "tendon_offsets", "tendon_angles",
                     "tendon_segment", "zero_offsets", "pattern_rotation", "base_tilt", "gravity"):
            object.__setattr__(self, name, tuple(getattr(self, name)))
        m, nt = len(self.segment_lengths), len(self.tendon_offsets)
        if m < 1 or len(self.sections_per_segment) != m or len(self.pattern_rotation) != m:
            raise InputError("rod params: segment_lengths, sections_per_segment and pattern_rotation need one "
                             "entry per segment")
        if not (len(self.tendon_angles) == len(self.tendon_segment) == len(self.zero_offsets) == nt) or nt < 3:
            raise InputError("rod params: tendon_offsets, tendon_angles, tendon_segment and zero_offsets need one "
                             "entry per tendon (>= 3)")
        if len(self.gravity) != 3 or len(self.base_tilt) != 2:
            raise InputError(f"rod params: gravity needs 3 and base_tilt 2 components, got {self.gravity}, "
                             f"{self.base_tilt}")
        positive = {"segment_lengths": min(self.segment_lengths), "tendon_offsets": min(self.tendon_offsets),
                    "youngs_modulus": self.youngs_modulus, "rod_diameter": self.rod_diameter,
                    "tendon_stiffness": self.tendon_stiffness, "friction_stiffness": self.friction_stiffness,
                    "joint_limit": self.joint_limit, "limit_stiffness": self.limit_stiffness}
        for name, v in positive.items():
            if not (math.isfinite(v) and v > 0):
                raise InputError(f"rod params: {name} must be > 0, got {v!r}")
        for name in ("rod_density", "disk_mass", "pretension", "friction_moment"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise InputError(f"rod params: {name} must be >= 0, got {v!r}")
        if min(int(n) for n in self.sections_per_segment) < 1 or int(self.links_per_section) < 1:
            raise InputError(f"rod params: sections_per_segment and links_per_section must be >= 1, got "
                             f"{self.sections_per_segment}, {self.links_per_section}")
        if any(not (0 <= s < m) for s in self.tendon_segment):
            raise InputError(f"rod params: tendon_segment entries must be segment indices < {m}")

    @property
    def bending_stiffness(self) -> float:
        """Flexural rigidity E I = E pi D^4 / 64 of the round rod (N m^2)."""
        return self.youngs_modulus * math.pi * self.rod_diameter ** 4 / 64.0

    @property
    def linear_density(self) -> float:
        """Rod mass per length rho pi D^2 / 4 (kg/m)."""
        return self.rod_density * math.pi * self.rod_diameter ** 2 / 4.0

    @property
    def length(self) -> float:
        """Total rod length (m)."""
        return float(sum(self.segment_lengths))

    def to_dict(self) -> dict:
        """Plain JSON-able dict of the fields (SI units, radians), for recording.json."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, data: dict) -> RodParams:
        """The parameters :meth:`to_dict` wrote.

        Parameters
        ----------
        data : dict

        Returns
        -------
        RodParams
        """
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise InputError(f"rod params: unknown field(s) {sorted(unknown)}")
        return cls(**data)

    def ideal(self) -> RodParams:
        """The same rod with gravity and friction off (the analytic checks' conditions)."""
        return replace(self, gravity_on=False, friction_on=False)


def nominal_rod_params(robot: Robot, **overrides) -> RodParams:
    """Rod parameters with the robot file's nominal geometry (no perturbation).

    Parameters
    ----------
    robot : Robot
    overrides
        Any :class:`RodParams` field.

    Returns
    -------
    RodParams
    """
    segs = robot.segments
    kw = {
        "segment_lengths": tuple(s.length for s in segs),
        "sections_per_segment": tuple(s.n_sections or _SECTIONS_IF_CONTINUOUS for s in segs),
        "tendon_offsets": tuple(s.tendon_offset for s in segs for _ in s.tendon_angles),
        "tendon_angles": tuple(a for s in segs for a in s.tendon_angles),
        "tendon_segment": tuple(int(j) for j in robot.tendon_segment),
        "zero_offsets": (0.0,) * robot.n_tendons,
        "pattern_rotation": (0.0,) * len(segs),
    }
    # disks of diameter D spaced h along the rod touch at their rims near a section bend of 2 h / D
    limits = [2 * s.length / (s.n_sections or _SECTIONS_IF_CONTINUOUS) / s.disk_diameter
              for s in segs if s.disk_diameter]
    if limits:
        kw["joint_limit"] = float(min(limits))
    kw.update(overrides)
    return RodParams(**kw)


def draw_rod_params(robot: Robot, rng: np.random.Generator, ranges: dict | None = None, **overrides) -> RodParams:
    """Seeded true rod parameters: the nominal robot perturbed by uniform draws.

    Parameters
    ----------
    robot : Robot
        The nominal robot.
    rng : numpy.random.Generator
        Source of the draws (``np.random.default_rng(seed)``); the draw order is
        fixed (the spring plant's), so a seed always gives the same robot.
    ranges : dict, optional
        Half-ranges, keys as :data:`ROD_RANGES` (missing keys take the default).
    overrides
        Any other :class:`RodParams` field.

    Returns
    -------
    RodParams
    """
    nominal = nominal_rod_params(robot)
    kw = perturbed_geometry(robot, nominal, rng, ranges, ROD_RANGES)
    kw.update(overrides)
    return replace(nominal, **kw)


def rod_plant(robot: Robot, fps: float, seed: int) -> RodPlant:
    """The plug-in factory ``FACTORY(robot, fps, seed)``: the seed's true rod robot.

    Parameters
    ----------
    robot : Robot
        The nominal robot.
    fps : float
        Frame rate (Hz); unused (the plant is quasi-static), part of the factory signature.
    seed : int
        Seed of the true parameters' draw.

    Returns
    -------
    RodPlant
    """
    return RodPlant(robot, draw_rod_params(robot, np.random.default_rng(int(seed))))


# ------------------------------------------------------------------ small helpers

def _cross(a, b):
    """a x b over the last axis (np.cross is slow on small arrays)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape))
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def _so3_coeffs(theta):
    """C = sin t / t, A = (1 - cos t) / t^2, B = (t - sin t) / t^3 of angles ``theta`` (any shape)."""
    # A and B cancel digits near 0: their series there (error < t^8 / 9! < 3e-14 for t < 0.1)
    small = theta < 0.1
    safe = np.where(small, 1.0, theta)
    s, c = np.sin(safe), np.cos(safe)
    x = theta * theta
    C = np.where(small, 1 - x / 6 * (1 - x / 20 * (1 - x / 42 * (1 - x / 72))), s / safe)
    A = np.where(small, 0.5 - x / 24 * (1 - x / 30 * (1 - x / 56 * (1 - x / 90))), (1 - c) / (safe * safe))
    B = np.where(small, 1 / 6 - x / 120 * (1 - x / 42 * (1 - x / 72 * (1 - x / 110))), (safe - s) / safe ** 3)
    return C, A, B


def _skew_bend(beta):
    """[w]x for w = (-beta_y, beta_x, 0), beta (..., 2) -> (..., 3, 3)."""
    K = np.zeros(beta.shape[:-1] + (3, 3))
    bx, by = beta[..., 0], beta[..., 1]
    K[..., 0, 2], K[..., 2, 0] = bx, -bx
    K[..., 1, 2], K[..., 2, 1] = by, -by
    return K


def _positive_definite(H):
    """H, or H + lambda I with the smallest tried lambda that makes it positive definite.

    Tendon compression can make the potential non-convex (buckling); a shifted
    Newton step still descends there.
    """
    try:
        np.linalg.cholesky(H)
        return H
    except np.linalg.LinAlgError:
        pass
    lam = 1e-6 * (float(np.max(np.abs(np.diag(H)))) or 1.0)
    eye = np.eye(len(H))
    while True:
        try:
            np.linalg.cholesky(H + lam * eye)
            return H + lam * eye
        except np.linalg.LinAlgError:
            lam *= 10.0


def _rotation_from_tilt(tilt):
    """exp([tx, ty, 0]x), (3, 3)."""
    tx, ty = (float(v) for v in tilt)
    K = _skew_bend(np.array([ty, -tx]))      # w = (-beta_y, beta_x, 0) = (tx, ty, 0)
    C, A, _ = _so3_coeffs(np.array(math.hypot(tx, ty)))
    return _I3 + C * K + A * (K @ K)


# ------------------------------------------------------------------ the plant

@dataclass(frozen=True)
class RodState:
    """One solved equilibrium of the rod.

    Attributes
    ----------
    beta : ndarray, (n_hinges, 2)
        Hinge bending vectors (rad).
    tensions : ndarray, (n_tendons,)
        Tendon tensions (N), 0 for slack tendons.
    path_lengths, free_lengths : ndarray, (n_tendons,)
        Chord path length and free cable length L_i (m).
    residual : float
        Largest generalised moment imbalance |dPhi/dbeta| at the solution (N m).
    iterations : int
        Newton iterations taken.
    converged : bool
    """

    beta: np.ndarray
    tensions: np.ndarray
    path_lengths: np.ndarray
    free_lengths: np.ndarray
    residual: float
    iterations: int
    converged: bool


class RodPlant:
    """Quasi-static inextensible rod robot: rigid links, elastic hinges, gravity, one-sided stiff tendons.

    Parameters
    ----------
    robot : Robot
        Nominal robot (markers and tendon count come from it).
    params : RodParams, optional
        True parameters; default the nominal geometry (:func:`nominal_rod_params`).
    gtol : float
        Convergence tolerance on the hinge moment balance (N m).
    max_iter : int
        Newton iterations per step before the step is reported unconverged.

    Attributes
    ----------
    state : RodState
        The last equilibrium (the straight rod at q = 0 after construction).
    n_sections, n_hinges : int
        Spacer sections and hinges (links_per_section per section).
    s_disks : ndarray, (n_sections + 1,)
        Arc length of each disk on the true rod (m), the base disk first.
    s_hinges : ndarray, (n_hinges,)
        Arc length of each hinge (m).
    section_lengths : ndarray, (n_sections,)
    rest_lengths : ndarray, (n_tendons,)
        Free cable length at q = 0 before zero offsets (m).
    n_unconverged : int
        Steps that ended unconverged (a report states it).

    Examples
    --------
    >>> plant = rod_plant(builtin_robot(), 15.0, seed=0)
    >>> state = plant.step([0.02, -0.01, -0.01])
    >>> plant.marker_positions()["tip"]        # (3,) in the base frame, m
    """

    name = "rod"

    def __init__(self, robot: Robot, params: RodParams | None = None, *, gtol: float = 1e-8, max_iter: int = 60):
        self.robot = robot
        self.params = params if params is not None else nominal_rod_params(robot)
        p = self.params
        if len(p.tendon_offsets) != robot.n_tendons:
            raise InputError(f"rod params have {len(p.tendon_offsets)} tendons, robot {robot.name!r} has "
                             f"{robot.n_tendons}")
        self.gtol, self.max_iter = float(gtol), int(max_iter)
        self._build_geometry()
        self._build_loads()
        self._Kc = float(p.tendon_stiffness)
        # t = K_c (path - L) cancels digits of path ~ L: the balance cannot be checked below
        # ~100 eps K_c L d, so the tolerance floors there
        self._tol = max(self.gtol, 100 * np.finfo(float).eps * self._Kc * p.length * max(p.tendon_offsets))
        self._fric = p.friction_on and p.friction_moment > 0
        self._Mf, self._kf = float(p.friction_moment), float(p.friction_stiffness)
        m = int(p.links_per_section)
        self._lim, self._klim = p.joint_limit / m, p.limit_stiffness * m
        self.extrapolate = True
        self.fd_step = 1e-7                   # rad, forward-difference step of the Hessian
        self._H = None                        # last Hessian (reused while it still contracts)
        self.n_hessians = 0                   # Hessian evaluations so far (a benchmark figure)
        self._y = np.zeros((self.n_hinges, 2))
        self._y_prev = self._y
        self._links_of = None                 # the shape _links_cache belongs to
        self.z = np.zeros((self.n_hinges, 2))  # friction sliders (play operator state)
        self.state: RodState | None = None
        self.n_unconverged = 0
        self._marker_where = self._locate_markers()
        self.step(np.zeros(robot.n_tendons))

    # -- set-up -------------------------------------------------------------------
    def _build_geometry(self):
        p = self.params
        m = int(p.links_per_section)
        h = np.concatenate([np.full(int(n), L / n) for L, n in zip(p.segment_lengths, p.sections_per_segment)])
        self.n_sections = len(h)
        self.section_lengths = h
        self.s_disks = np.concatenate([[0.0], np.cumsum(h)])              # disk k at arc length s_disks[k]
        frac = (np.arange(m) + 0.5) / m
        self.s_hinges = (self.s_disks[:-1, None] + h[:, None] * frac[None, :]).ravel()
        self.n_hinges = len(self.s_hinges)
        # each hinge stands for a piece h / m of rod: beam theory's k = E I / (h / m)
        self._k = p.bending_stiffness / np.repeat(h / m, m)
        self._s_ref = np.concatenate([[0.0], self.s_hinges])              # body b starts at s_ref[b]
        self._dz = np.diff(self._s_ref)                                    # (N,) O[b+1] = O[b] + R_b e_z dz[b]
        seg_end = np.cumsum(p.sections_per_segment)
        self._last_disk = seg_end[np.array(p.tendon_segment)]             # (nt,) tendon i ends at this disk
        nd = self.n_sections
        self._chord_mask = (np.arange(nd)[None, :] < self._last_disk[:, None]).astype(float)   # (nt, nd)
        self.rest_lengths = self.s_disks[self._last_disk] - p.pretension / p.tendon_stiffness
        self._zero = np.array(p.zero_offsets, float)

    def _body_of(self, s):
        """Body (0: the clamped base piece, b >= 1: after hinge b - 1) holding arc length s, and s - its start."""
        b = np.searchsorted(self.s_hinges, s, side="right")
        return b, s - self._s_ref[b]

    def _build_loads(self):
        """Load points (tendon holes, then mass centres) with their bodies and local positions."""
        p = self.params
        nt, nd = len(p.tendon_offsets), self.n_sections
        d, sig = np.array(p.tendon_offsets), np.array(p.tendon_angles)
        b, dzs = self._body_of(self.s_disks)
        hole_local = np.zeros((nt, nd + 1, 3))
        hole_local[..., 0] = (d * np.cos(sig))[:, None]
        hole_local[..., 1] = (d * np.sin(sig))[:, None]
        hole_local[..., 2] = dzs[None, :]
        hole_body = np.broadcast_to(b, (nt, nd + 1))
        # rod pieces at their centres (the clamped base piece carries nothing), disks 1..nd
        ends = np.append(self._s_ref[2:], p.length)
        centres = 0.5 * (self._s_ref[1:] + ends)
        s_mass = np.concatenate([centres, self.s_disks[1:]])
        mass = np.concatenate([p.linear_density * (ends - self._s_ref[1:]), np.full(nd, p.disk_mass)])
        mb, mz = self._body_of(s_mass)
        mass_local = np.zeros((len(s_mass), 3))
        mass_local[:, 2] = mz
        self._n_holes = nt * (nd + 1)
        self._pt_body = np.concatenate([hole_body.ravel(), mb])
        self._pt_local = np.concatenate([hole_local.reshape(-1, 3), mass_local])
        self._onehot = (self._pt_body[:, None] == np.arange(self.n_hinges + 1)[None, :]).astype(float)
        self.base2world = _rotation_from_tilt(p.base_tilt)
        g = self.base2world.T @ np.array(p.gravity, float) if p.gravity_on else np.zeros(3)
        self._g = g                                                        # gravity in the base frame
        self._mass = mass
        self._mg = mass[:, None] * g[None, :]                              # (n_mass, 3) weights

    def _locate_markers(self):
        """Arc length on the true rod of each marker: it keeps its nominal place as a fraction of its segment."""
        nominal = np.concatenate([[0.0], np.cumsum([s.length for s in self.robot.segments])])
        true_edges = np.concatenate([[0.0], np.cumsum(self.params.segment_lengths)])
        out = []
        for mk in self.robot.markers:
            j = min(int(np.searchsorted(nominal, mk.s, side="right") - 1), len(self.robot.segments) - 1)
            u = (mk.s - nominal[j]) / self.robot.segments[j].length
            n = self.params.sections_per_segment[j]
            if abs(u * n - round(u * n)) < 1e-4:      # on a disk (the file rounds s to 6 digits)
                u = round(u * n) / n
            out.append((mk.name, float(true_edges[j] + u * self.params.segment_lengths[j]), np.array(mk.offset)))
        return out

    # -- mechanics ------------------------------------------------------------------
    def _chain(self, Y):
        """Link frames of B configurations Y (B, N, 2): rotations (B, N+1, 3, 3), origins (B, N+1, 3), and
        per hinge the skew matrices K, K^2 (B, N, 3, 3) and the SO(3) coefficients (A, B) (B, N).

        Body b's frame sits at the hinge it starts from (b = 0: the base, identity).
        """
        B, N = Y.shape[0], self.n_hinges
        th = np.sqrt(np.einsum("bna,bna->bn", Y, Y))
        C, A, Bc = _so3_coeffs(th)
        K = _skew_bend(Y)
        K2 = K @ K
        R = _I3 + C[..., None, None] * K + A[..., None, None] * K2
        Rw = np.empty((B, N + 1, 3, 3))
        Rw[:, 0] = _I3
        for j in range(N):
            Rw[:, j + 1] = Rw[:, j] @ R[:, j]
        O = np.zeros((B, N + 1, 3))
        O[:, 1:] = np.cumsum(Rw[:, :N, :, 2] * self._dz[None, :, None], axis=1)
        return Rw, O, K, K2, A, Bc

    def _evaluate(self, Y, L, grad):
        """Potential Phi (B,), path lengths and tensions (B, nt), and with ``grad`` dPhi/dbeta (B, N, 2)."""
        p = self.params
        B, N = Y.shape[0], self.n_hinges
        nt, nd = len(p.tendon_offsets), self.n_sections
        Rw, O, K, K2, A, Bc = self._chain(Y)
        P = O[:, self._pt_body] + (Rw[:, self._pt_body] @ self._pt_local[:, :, None])[..., 0]
        holes = P[:, :self._n_holes].reshape(B, nt, nd + 1, 3)
        c = np.diff(holes, axis=2)                                         # chords (B, nt, nd, 3)
        lc = np.sqrt(np.einsum("btki,btki->btk", c, c))
        path = np.einsum("btk,tk->bt", lc, self._chord_mask)
        # one-sided cable, its kink rounded over the first _SLACK_BAND of stretch (C1 tension)
        s = np.maximum(path - L, 0.0)
        band = s < _SLACK_BAND
        t = self._Kc * np.where(band, s * s / (2 * _SLACK_BAND), s - 0.5 * _SLACK_BAND)
        e_t = self._Kc * np.where(band, s ** 3 / (6 * _SLACK_BAND), 0.5 * s * s - 0.5 * _SLACK_BAND * s
                                  + _SLACK_BAND ** 2 / 6)
        x = np.einsum("bna,bna->bn", Y, Y)
        phi = 0.5 * (x @ self._k) + e_t.sum(1)
        phi -= np.einsum("bpi,pi->b", P[:, self._n_holes:], self._mg)
        th = np.sqrt(x)
        over = np.maximum(th - self._lim, 0.0)
        phi += 0.5 * self._klim * np.einsum("bn,bn->b", over, over)
        if self._fric:
            e = Y - self.z
            ne = np.sqrt(np.einsum("bna,bna->bn", e, e))
            r = self._Mf / self._kf
            inside = ne <= r
            phi += np.sum(np.where(inside, 0.5 * self._kf * ne ** 2, self._Mf * (ne - r) + 0.5 * self._kf * r * r), 1)
        if not grad:
            return phi, path, t, None
        # tendon forces on the holes: t (e_k - e_(k-1)), e the unit chords (zero past the tendon's end)
        u = c / lc[..., None] * self._chord_mask[None, :, :, None]
        f = np.zeros((B, nt, nd + 1, 3))
        f[:, :, :-1] += u
        f[:, :, 1:] -= u
        f *= t[:, :, None, None]
        F = np.concatenate([f.reshape(B, -1, 3), np.broadcast_to(self._mg, (B,) + self._mg.shape)], 1)
        # distal force and moment (about the base origin) of every body beyond hinge j: bodies j+1..N
        Fb = self._onehot.T @ F
        Mb = self._onehot.T @ _cross(P, F)
        Fd = np.cumsum(Fb[:, ::-1], axis=1)[:, ::-1][:, 1:]
        Md = np.cumsum(Mb[:, ::-1], axis=1)[:, ::-1][:, 1:]
        M = Md - _cross(O[:, 1:], Fd)                                      # about hinge j's point, (B, N, 3)
        # angular velocity of hinge j per unit beta: R_parent J_l(w) dw/dbeta, dw/dbx = e_y, dw/dby = -e_x
        Jl = _I3 + A[..., None, None] * K + Bc[..., None, None] * K2
        wa = np.stack([Jl[..., :, 1], -Jl[..., :, 0]], axis=2)            # (B, N, 2, 3)
        # dPhi/dbeta_a = k beta_a - omega_a . M, omega_a = R_parent wa_a: (wa R_parent^T M)_a
        Ml = (M[..., None, :] @ Rw[:, :N])[..., 0, :]                      # R_parent^T M, (B, N, 3)
        g = self._k[None, :, None] * Y - (wa @ Ml[..., None])[..., 0]
        hit = th > self._lim
        if np.any(hit):
            g += np.where(hit[..., None], (self._klim * over / np.where(hit, th, 1.0))[..., None] * Y, 0.0)
        if self._fric:
            safe = np.where(inside, 1.0, ne)
            g += np.where(inside[..., None], self._kf * e, self._Mf * e / safe[..., None])
        return phi, path, t, g

    def _newton_system(self, y, L):
        """Gradient (2N,) and forward-difference Hessian (2N, 2N) of Phi at y, in one batched evaluation."""
        n2 = 2 * self.n_hinges
        Y = np.empty((n2 + 1,) + y.shape)
        Y[:] = y
        Y[1:].reshape(n2, n2)[np.arange(n2), np.arange(n2)] += self.fd_step
        _, _, _, G = self._evaluate(Y, L, True)
        G = G.reshape(n2 + 1, n2)
        H = (G[1:] - G[0]) / self.fd_step
        return G[0], 0.5 * (H + H.T)

    def _grad(self, y, L):
        """(phi, path, tensions, gradient (2N,)) at one shape y (N, 2)."""
        phi, path, t, g = (v[0] for v in self._evaluate(y[None], L, True))
        return phi, path, t, g.ravel()

    def _solve_y(self, L, y, H=None):
        """Newton with an Armijo line search from y (N, 2) and Hessian H (or None); returns (y, RodState, H).

        The Hessian (a batched forward difference, the costly part) is kept across
        iterations and steps and refreshed only when a step contracts the
        imbalance by less than a factor 4: between nearby frames it hardly changes.
        """
        phi, path, t, g = self._grad(y, L)
        it, converged, careful = 0, False, False
        for it in range(1, self.max_iter + 1):
            gmax = np.max(np.abs(g))
            if gmax < self._tol:
                converged, it = True, it - 1
                break
            if H is None:
                H = _positive_definite(self._newton_system(y, L)[1])
                self.n_hessians += 1
            step = -np.linalg.solve(H, g)
            slope = float(g @ step)
            if slope >= 0:                          # not a descent direction: steepest descent
                step, slope = -g, -float(g @ g)
            big = np.max(np.abs(step))
            if big > 0.2:                           # a hinge bends at most 0.2 rad per iteration
                step, slope = step * (0.2 / big), slope * (0.2 / big)
            if big < 1e-3 and not careful:
                # a small step near the solution: take it unchecked (saves an evaluation);
                # if it made things worse, the next iteration refreshes H and searches
                y = y + step.reshape(y.shape)
                phi, path, t, g = self._grad(y, L)
            else:
                alpha = 1.0
                while True:
                    trial = y + alpha * step.reshape(y.shape)
                    phi_t = self._evaluate(trial[None], L, False)[0][0]
                    # tolerance for rounding: near the solution Phi changes below its own eps
                    if phi_t <= phi + 1e-4 * alpha * slope + 1e-15 * (1 + abs(phi)) or alpha < 1e-6:
                        break
                    alpha *= 0.5
                y = trial
                phi, path, t, g = self._grad(y, L)
            worse = np.max(np.abs(g)) > 0.25 * gmax
            careful = worse and np.max(np.abs(g)) > gmax
            if worse:
                H = None                             # slow contraction: the Hessian is stale
        else:
            converged = bool(np.max(np.abs(g)) < self._tol)
        state = RodState(beta=y.copy(), tensions=t.copy(), path_lengths=path.copy(), free_lengths=np.array(L, float),
                         residual=float(np.max(np.abs(g))), iterations=it, converged=converged)
        return y, state, H

    # -- public -------------------------------------------------------------------
    @property
    def beta(self) -> np.ndarray:
        """Current hinge bending vectors (rad), (n_hinges, 2); a copy."""
        return self._y.copy()

    def free_lengths(self, q) -> np.ndarray:
        """Free cable lengths L_i = rest_i - q_i - zero_offset_i (m) for true displacements q (m).

        Parameters
        ----------
        q : array_like, (n_tendons,)

        Returns
        -------
        ndarray, (n_tendons,)
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.n_tendons,) or not np.all(np.isfinite(q)):
            raise InputError(f"tendon displacements must be {self.robot.n_tendons} finite numbers (m), got {q!r}")
        return self.rest_lengths - q - self._zero

    def solve(self, L, beta0=None) -> RodState:
        """Equilibrium for free tendon lengths L (m); no state update.

        From ``beta0`` cold (nothing carried over from earlier solves), or by
        default warm from the current shape and its last Hessian.

        Parameters
        ----------
        L : array_like, (n_tendons,)
        beta0 : array_like, (n_hinges, 2), optional

        Returns
        -------
        RodState
        """
        if beta0 is None:
            return self._solve_y(np.asarray(L, float), self._y.copy(), self._H)[1]
        y0 = np.asarray(beta0, float).reshape(self.n_hinges, 2)
        return self._solve_y(np.asarray(L, float), y0.copy())[1]

    def step(self, q) -> RodState:
        """Move to equilibrium for true tendon displacements q (m, positive = pulled), warm-started.

        Parameters
        ----------
        q : array_like, (n_tendons,)

        Returns
        -------
        RodState
            Also kept as :attr:`state`; the friction sliders are updated.
        """
        L = self.free_lengths(q)
        # predictor: the commanded motion is smooth, so extrapolating the last move cuts
        # the starting imbalance several-fold
        guess = self._y
        if self.extrapolate:
            # ... unless the last move was a jump the new target does not continue: keep
            # whichever of the extrapolation and the last shape has the lower potential
            both = np.stack([self._y + (self._y - self._y_prev), self._y])
            guess = both[int(np.argmin(self._evaluate(both, L, False)[0]))]
        y, state, self._H = self._solve_y(L, guess, self._H)
        self._y_prev, self._y = self._y, y
        if self._fric:
            # play operator: each slider stays within M_f / k_f of its hinge's bend
            e = y - self.z
            ne = np.linalg.norm(e, axis=1)
            r = self._Mf / self._kf
            out = ne > r
            self.z[out] = y[out] - (r / ne[out])[:, None] * e[out]
        self.state = state
        self.n_unconverged += not state.converged
        return state

    def fresh(self) -> RodPlant:
        """A new plant with the same robot and parameters, straight, without friction history.

        Returns
        -------
        RodPlant
        """
        return RodPlant(self.robot, self.params, gtol=self.gtol, max_iter=self.max_iter)

    def moments(self, beta=None, L=None) -> np.ndarray:
        """Generalised moment balance dPhi/dbeta (N m), (n_hinges, 2): zero at an equilibrium.

        Parameters
        ----------
        beta : array_like, (n_hinges, 2), optional
            Default: the current shape.
        L : array_like, (n_tendons,), optional
            Free lengths; default the last step's.

        Returns
        -------
        ndarray, (n_hinges, 2)
        """
        y = self._y if beta is None else np.asarray(beta, float).reshape(self.n_hinges, 2)
        L = self.state.free_lengths if L is None else np.asarray(L, float)
        return self._evaluate(y[None], L, True)[3][0]

    def potential(self, beta=None, L=None) -> float:
        """Potential Phi (J) of a shape (default: the current one) at free lengths L (default: the last step's).

        Parameters
        ----------
        beta : array_like, (n_hinges, 2), optional
        L : array_like, (n_tendons,), optional

        Returns
        -------
        float
        """
        y = self._y if beta is None else np.asarray(beta, float).reshape(self.n_hinges, 2)
        L = self.state.free_lengths if L is None else np.asarray(L, float)
        return float(self._evaluate(y[None], L, False)[0][0])

    def _links(self, beta=None):
        """Link rotations (1, N+1, 3, 3) and origins (1, N+1, 3) of ``beta``, or of the current shape (cached)."""
        if beta is not None:
            return self._chain(np.asarray(beta, float).reshape(1, self.n_hinges, 2))[:2]
        if self._links_of is not self._y:            # the rig asks for frames and markers of each step
            self._links_cache, self._links_of = self._chain(self._y[None])[:2], self._y
        return self._links_cache

    def frames_at(self, s, beta=None) -> np.ndarray:
        """Rod frames at arc lengths ``s`` (m) in the base frame, z along the rod, (len(s), 4, 4).

        Parameters
        ----------
        s : array_like, (k,)
            Arc lengths in [0, rod length].
        beta : array_like, (n_hinges, 2), optional
            Shape; default the current one.

        Returns
        -------
        ndarray, (k, 4, 4)
        """
        s = np.atleast_1d(np.asarray(s, float))
        Rw, O = self._links(beta)
        b, dz = self._body_of(s)
        T = np.zeros((len(s), 4, 4))
        T[:, :3, :3] = Rw[0, b]
        T[:, :3, 3] = O[0, b] + Rw[0][b, :, 2] * dz[:, None]
        T[:, 3, 3] = 1.0
        return T

    def centerline(self) -> np.ndarray:
        """The rod's polygon: base, every hinge point and the tip, (n_hinges + 2, 3) in the base frame (m).

        Its length is the rod's arc length (the links are rigid and straight).

        Returns
        -------
        ndarray, (n_hinges + 2, 3)
        """
        _, O = self._links()
        tip = self.frames_at([self.params.length])[0, :3, 3]
        return np.concatenate([O[0], tip[None]], 0)

    def backbone(self, samples_per_section: int = 1) -> np.ndarray:
        """Backbone frames disk2base, base to tip.

        Parameters
        ----------
        samples_per_section : int
            1 gives the disk frames; m > 1 adds m - 1 frames inside each section (on the rod).

        Returns
        -------
        frames : ndarray, shape (n_sections * samples_per_section + 1, 4, 4)
            ``[0]`` is the base disk (identity); every ``samples_per_section``-th is a disk.
        """
        m = max(int(samples_per_section), 1)
        u = np.arange(m) / m
        s = (self.s_disks[:-1, None] + self.section_lengths[:, None] * u[None, :]).ravel()
        return self.frames_at(np.append(s, self.s_disks[-1]))

    def tip(self) -> np.ndarray:
        """Centre of the last disk (the rod's end) in the base frame (m), (3,).

        Returns
        -------
        ndarray, (3,)
        """
        return self.frames_at([self.params.length])[0, :3, 3].copy()

    def marker_positions(self, disks=None) -> dict[str, np.ndarray]:
        """Marker name -> position (3,) in the base frame (m), its offset in the rod's frame at its arc length.

        Parameters
        ----------
        disks : ndarray, optional
            The plant contract passes :meth:`backbone`'s frames; the rod places
            markers from its own link frames (exact at any arc length), so they are not needed.

        Returns
        -------
        dict of str to ndarray (3,)
        """
        T = self.frames_at([s for _, s, _ in self._marker_where])
        return {name: T[k, :3, :3] @ off + T[k, :3, 3] for k, (name, _, off) in enumerate(self._marker_where)}
