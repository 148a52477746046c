"""Constant-curvature kinematics: round trips, limits, analytic cases and an
independent formulation (rotation products and a quadrature of the tangent)."""

import numpy as np
import pytest
from tdcr.calib import InputError, Robot, Segment, builtin_robot
from tdcr.calib import kinematics as K


def random_robot(rng, n_segments=None):
    """1-3 segments, 3-6 tendons each at jittered angles, chord or continuous routing."""
    m = n_segments or int(rng.integers(1, 4))
    segs = []
    for _ in range(m):
        n_t = int(rng.integers(3, 7))
        angles = np.arange(n_t) * 2 * np.pi / n_t + rng.uniform(0, 2 * np.pi) + rng.uniform(-0.2, 0.2, n_t)
        n_sec = None if rng.random() < 0.4 else int(rng.integers(2, 12))
        segs.append(Segment(length=rng.uniform(0.05, 0.3), tendon_offset=rng.uniform(0.003, 0.04),
                            tendon_angles=tuple(angles), n_sections=n_sec))
    return Robot("random", tuple(segs))


def random_arcs(rng, robot, size):
    """Arcs with bends up to 180 degrees a segment and lengths within +-10 %.

    A bend is also kept below the one whose radius reaches the outermost tendon
    passing through the segment (kappa d < 1): beyond it a tendon path would be
    negative, which no robot can do.
    """
    m = len(robot.segments)
    ell = np.array([s.length for s in robot.segments]) * rng.uniform(0.9, 1.1, (size, m))
    d_max = np.maximum.accumulate([s.tendon_offset for s in robot.segments][::-1])[::-1]
    theta = rng.uniform(0, 1, (size, m)) * np.minimum(np.pi, 0.9 * ell / d_max)
    theta[::17] = 0.0  # include straight segments
    phi = rng.uniform(-np.pi, np.pi, (size, m))
    phi = np.where(theta == 0, 0.0, phi)
    return theta / ell, phi, ell


def wrapped(a):
    return (a + np.pi) % (2 * np.pi) - np.pi


def test_round_trips_on_10000_random_configurations():
    rng = np.random.default_rng(0)
    n_total = 0
    for _ in range(200):
        robot = random_robot(rng)
        kappa, phi, ell = random_arcs(rng, robot, 50)
        lengths = K.tendon_lengths_from_arcs(kappa, phi, ell, robot)
        k2, p2, e2 = K.arcs_from_tendon_lengths(lengths, robot)
        theta = kappa * ell
        # arc -> lengths -> arc, measured as angles and lengths (phi is
        # meaningless at theta = 0, so it is weighted by theta)
        assert np.max(np.abs(e2 - ell)) < 1e-10
        assert np.max(np.abs(k2 * e2 - theta)) < 1e-10
        assert np.max(np.abs(wrapped(p2 - phi)) * theta) < 1e-10
        # lengths -> arc -> lengths
        l3 = K.tendon_lengths_from_arcs(k2, p2, e2, robot)
        assert np.max(np.abs(l3 - lengths)) < 1e-10
        n_total += len(kappa)
    assert n_total >= 10_000


def test_three_tendon_lengths_round_trip_from_arbitrary_lengths():
    rng = np.random.default_rng(1)
    sigma = np.radians([90, 210, 330])
    for n in (None, 7):
        lengths = 0.2 + rng.uniform(-0.03, 0.03, (5000, 3))
        arc = K.arc_from_lengths(lengths, 0.03, sigma, n)
        assert np.all(arc[0] >= 0) and np.all(arc[1] > -np.pi) and np.all(arc[1] <= np.pi)
        back = K.lengths_from_arc(*arc, 0.03, sigma, n)
        np.testing.assert_allclose(back, lengths, rtol=0, atol=1e-12)


def test_three_tendon_closed_forms_of_design_md():
    """The general solve equals the closed forms for 3 tendons at 90/210/330 deg."""
    rng = np.random.default_rng(2)
    l = 0.2 + rng.uniform(-0.02, 0.02, (1000, 3))
    l1, l2, l3 = l.T
    d, n = 0.032, 7
    g = np.sqrt(l1**2 + l2**2 + l3**2 - l1 * l2 - l1 * l3 - l2 * l3)
    kappa, phi, ell = K.arc_from_lengths(l, d, np.radians([90, 210, 330]))
    phi_closed = np.arctan2(np.sqrt(3) * (l2 + l3 - 2 * l1), 3 * (l2 - l3))
    assert np.max(np.abs(wrapped(phi - phi_closed)) * kappa * ell) < 1e-13  # phi matters in proportion to the bend
    # the closed form's g cancels (squares minus products), so compare bend angles absolutely
    np.testing.assert_allclose(kappa * ell, 2 * g / (d * (l1 + l2 + l3)) * ell, rtol=0, atol=1e-12)
    np.testing.assert_allclose(ell, (l1 + l2 + l3) / 3, rtol=1e-12)
    _, _, ell_n = K.arc_from_lengths(l, d, np.radians([90, 210, 330]), n)
    np.testing.assert_allclose(ell_n, n * d * (l1 + l2 + l3) / g * np.arcsin(g / (3 * n * d)), rtol=1e-11)


def rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1.0, 0], [-s, 0, c]])


def test_transform_against_rotation_product_and_tangent_quadrature():
    """T = Rz(phi) Ry(kappa ell) Rz(-phi), and p = integral of R(s) e_z ds."""
    rng = np.random.default_rng(3)
    s_nodes, w = np.polynomial.legendre.leggauss(40)
    for _ in range(50):
        kappa, phi, ell = rng.uniform(0, 20), rng.uniform(-np.pi, np.pi), rng.uniform(0.05, 0.3)
        T = K.transform_from_arc(kappa, phi, ell)
        np.testing.assert_allclose(T[:3, :3], rz(phi) @ ry(kappa * ell) @ rz(-phi), atol=1e-14)
        s = 0.5 * ell * (s_nodes + 1)
        tangents = np.stack([rz(phi) @ ry(kappa * si) @ rz(-phi) @ [0, 0, 1.0] for si in s])
        np.testing.assert_allclose(T[:3, 3], 0.5 * ell * w @ tangents, atol=1e-14)
        np.testing.assert_array_equal(T[3], [0, 0, 0, 1])


def test_rotations_orthonormal_with_det_one():
    rng = np.random.default_rng(4)
    T = K.transform_from_arc(rng.uniform(-30, 30, 10000), rng.uniform(-4, 4, 10000), rng.uniform(0.01, 0.5, 10000))
    R = T[:, :3, :3]
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-14)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-14)


def test_straight_limit_is_exact_and_continuous():
    ell = 0.22
    T0 = K.transform_from_arc(0.0, 0.7, ell)
    np.testing.assert_array_equal(T0[:3, :3], np.eye(3))
    np.testing.assert_array_equal(T0[:3, 3], [0, 0, ell])
    # Through kappa = 0: p(kappa) - p(0) is first order, dp/dkappa(0) = (ell^2/2)(cos phi, sin phi, 0).
    for phi in (0.0, 1.0, -2.5):
        for k in np.concatenate([-np.logspace(-12, -1, 23), [0.0], np.logspace(-12, -1, 23)]):
            p = K.position_from_arc(k, phi, ell)
            lin = np.array([0, 0, ell]) + k * ell**2 / 2 * np.array([np.cos(phi), np.sin(phi), 0])
            # the remainder is second order in kappa: |p - lin| <= ell^3 k^2 / 6
            assert np.all(np.abs(p - lin) <= ell**3 * k * k / 6 + 1e-16)  # + rounding of ell
    # relative changes in kappa of 1e-9 to 1e-12 produce no jump
    for k in (1e-9, 1e-10, 1e-11, 1e-12):
        p1, p2 = K.position_from_arc(k, 0, ell), K.position_from_arc(k * (1 + 1e-9), 0, ell)
        assert np.abs(p1 - p2).max() < 1e-18


def test_planar_analytic_case():
    kappa = np.linspace(0.1, 1 / 0.05, 500)
    ell = 0.22
    p = K.position_from_arc(kappa, 0.0, ell)
    np.testing.assert_allclose(p[:, 0], (1 - np.cos(kappa * ell)) / kappa, atol=1e-15)
    np.testing.assert_allclose(p[:, 1], 0.0, atol=0)
    np.testing.assert_allclose(p[:, 2], np.sin(kappa * ell) / kappa, atol=1e-15)


def test_tip_tangent_is_d_position_d_ell():
    rng = np.random.default_rng(5)
    kappa, phi, ell = rng.uniform(0, 15, 200), rng.uniform(-np.pi, np.pi, 200), rng.uniform(0.05, 0.3, 200)
    h = 1e-6
    dp = (K.position_from_arc(kappa, phi, ell + h) - K.position_from_arc(kappa, phi, ell - h)) / (2 * h)
    np.testing.assert_allclose(dp, K.transform_from_arc(kappa, phi, ell)[:, :3, 2], atol=1e-9)


def test_chord_routing_tends_to_continuous_as_sections_grow():
    sigma = np.radians([90, 210, 330])
    kappa, phi, ell, d = 1 / 0.14, 0.3, 0.22, 0.032
    cont = K.lengths_from_arc(kappa, phi, ell, d, sigma)
    errs = [np.abs(K.lengths_from_arc(kappa, phi, ell, d, sigma, n) - cont).max() for n in (1, 2, 4, 8, 16, 1000)]
    assert all(b < a for a, b in zip(errs, errs[1:]))
    assert errs[-1] < 1e-7
    # the error is second order: halving the section length quarters it
    assert 3.5 < errs[3] / errs[4] < 4.5


def test_backbone_and_markers():
    robot = builtin_robot()
    kappa, phi, ell = np.array([1 / 0.14]), np.array([0.0]), np.array([0.22])
    s = np.linspace(0, 0.22, 9)
    T = K.backbone_transforms(kappa, phi, ell, s, robot)
    p = T[:, :3, 3]
    np.testing.assert_allclose(p[1:, 0], (1 - np.cos(kappa * s[1:])) / kappa, atol=1e-15)
    np.testing.assert_allclose(p[:, 2], np.sin(kappa * s) / kappa, atol=1e-15)
    np.testing.assert_allclose(T[-1], K.segment_transforms(kappa, phi, ell)[-1], atol=1e-15)
    # tip marker = tip frame applied to its offset
    tip = robot.marker("tip")
    mp = K.marker_positions(kappa, phi, ell, robot, [tip])[0]
    np.testing.assert_allclose(mp, T[-1, :3, :3] @ tip.offset + T[-1, :3, 3], atol=1e-15)


def test_multisegment_backbone_is_continuous_at_segment_joints():
    rng = np.random.default_rng(6)
    robot = random_robot(rng, 3)
    kappa, phi, ell = random_arcs(rng, robot, 10)
    edges = np.cumsum([0] + [s.length for s in robot.segments])
    for e in edges[1:-1]:
        below = K.backbone_transforms(kappa, phi, ell, [e * (1 - 1e-13)], robot)
        above = K.backbone_transforms(kappa, phi, ell, [e], robot)
        np.testing.assert_allclose(below, above, atol=1e-12)
    tip = K.tip_transform_from_lengths(K.tendon_lengths_from_arcs(kappa, phi, ell, robot), robot)
    np.testing.assert_allclose(K.backbone_transforms(kappa, phi, ell, [edges[-1]], robot)[:, 0], tip, atol=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_jacobian_against_finite_differences(seed):
    rng = np.random.default_rng(10 + seed)
    robot = random_robot(rng, 1 + seed % 3)
    kappa, phi, ell = random_arcs(rng, robot, 20)
    kappa[0] = 0.0  # the straight robot: no special case needed
    q = K.displacements_from_arcs(kappa, phi, ell, robot)
    J = K.tip_jacobian(q, robot)
    h = 1e-7
    cols = []
    for i in range(robot.n_tendons):
        e = np.zeros(robot.n_tendons)
        e[i] = h
        # tol=None: a perturbed tendon of a 4+ tendon segment is off the CC manifold
        cols.append((K.tip_from_displacements(q + e, robot, tol=None)
                     - K.tip_from_displacements(q - e, robot, tol=None)) / (2 * h))
    Jn = np.stack(cols, axis=-1)
    np.testing.assert_allclose(J, Jn, atol=2e-7 * max(1.0, np.abs(J).max()))


def test_single_segment_fast_path_equals_general_path():
    rng = np.random.default_rng(7)
    robot = builtin_robot()
    q = rng.uniform(-0.03, 0.04, (1000, 3))
    L = K.lengths_from_displacements(q, robot)
    np.testing.assert_allclose(K.tip_from_lengths(L, robot), K.tip_transform_from_lengths(L, robot)[:, :3, 3],
                               atol=1e-15)


def test_bad_input_is_named():
    robot = builtin_robot()
    sigma = np.radians([90, 210, 330])
    with pytest.raises(InputError, match=r"shape \(\.\.\., 3\)"):
        K.tip_from_lengths(np.ones((4, 2)), robot)
    with pytest.raises(InputError, match=">= 0"):
        K.arc_from_lengths([0.2, -0.1, 0.2], 0.03, sigma)
    with pytest.raises(InputError, match="d must be > 0"):
        K.arc_from_lengths([0.2, 0.2, 0.2], 0.0, sigma)
    with pytest.raises(InputError, match="finite"):
        K.transform_from_arc(np.nan, 0, 0.2)
    with pytest.raises(InputError, match="no constant-curvature arc"):
        K.arc_from_lengths([0.2, 0.21, 0.2, 0.25], 0.03, np.radians([0, 90, 180, 270]))
    with pytest.raises(InputError, match="no 7-section arc"):
        K.arc_from_lengths([0.2, 0.6, 0.0], 0.01, sigma, 7)
    with pytest.raises(InputError, match="sigma"):
        K.arc_from_lengths([0.2, 0.2], 0.03, np.radians([0, 90]))
    with pytest.raises(InputError, match="n_sections"):
        K.lengths_from_arc(1.0, 0, 0.2, 0.03, sigma, 0)
