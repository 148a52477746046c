"""The bounded inverse (issue 12): reached targets, nearest reachable points, bounded iterations,
and the reachability floor the session reports."""

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.calib.model import CalibratedModel
from tdcr.control.controllers import Limits
from tdcr.control.metrics import reach_distances, rmse_floor


@pytest.fixture(scope="module")
def robot():
    return builtin_robot()


def _bare(robot, **values):
    """Inextensible, marker on the backbone's end, identity base: the tip is the end of an arc of fixed length."""
    return CalibratedModel.nominal(robot, kind="inextensible", marker=[0.0, 0.0, 0.0], **values)


def test_reachable_targets_are_reached_in_a_few_iterations(robot):
    rng = np.random.default_rng(0)
    model = CalibratedModel.nominal(robot, kind="inextensible", rotation=[0.05], zero=[1e-3, -5e-4, 2e-4],
                                    gain=[1.02, 0.98, 1.0], base2sensor=[0.01, 0.02, 0, 1e-3, 0, 2e-3])
    for _ in range(10):
        q = rng.uniform(-0.01, 0.01, 3)
        target = model.tip(q)
        qi, used = model.inverse(target, return_info=True)
        assert np.linalg.norm(model.tip(qi) - target) < 1e-8
        assert used <= 10


def test_the_bend_space_displacements_are_an_equilibrium_with_the_pretension(robot):
    # bend(q) of the returned q is the bend solved for, and the least-stretched tendon has the pretension
    model = CalibratedModel.nominal(robot, kind="inextensible", rotation=[0.1], stiffness=[0.03],
                                    stiffening=[0.5], zero=[2e-3, 0, -1e-3])
    rng = np.random.default_rng(1)
    for pre in (5e-4, 1e-4):                       # taut, and inside the slack ramp (beta = 2e-4)
        w = rng.uniform(-0.8, 0.8, (5, 1, 2))
        q = model._q_from_bend(w, pre)
        wb, r = model.bend(q, return_stretch=True)
        np.testing.assert_allclose(wb, w, atol=1e-9)
        np.testing.assert_allclose(r.min(axis=-1), pre, atol=1e-10)


def test_a_target_beyond_the_straight_tip_goes_to_the_straight_tip_at_its_distance(robot):
    # Analytic case: every tip of an arc of length L is within L of the base, the straight one only at L,
    # so (0, 0, L + delta) is delta from the reachable set and its nearest point is the straight tip.
    model = _bare(robot)
    L = float(model.length[0])
    for delta in (1e-3, 5e-3, 2e-2):
        target = np.array([0.0, 0.0, L + delta])
        q, used = model.inverse(target, np.array([2e-3, -1e-3, -1e-3]), return_info=True)
        # the distance is flat (quadratic) about the apex, so the iteration stops once the distance no
        # longer improves: the point within delta / 100 of the apex, the distance to 0.1 um
        np.testing.assert_allclose(model.tip(q), [0, 0, L], atol=delta / 100)
        assert np.linalg.norm(model.tip(q) - target) == pytest.approx(delta, rel=1e-4)
        assert used <= 12                          # stopped by the stall test, far below the cap of 60
        d = reach_distances(model, target[None], Limits.from_robot(robot))
        np.testing.assert_allclose(d, [delta], atol=1e-7)


def test_targets_beyond_the_arc_length_are_at_distance_r_minus_L(robot):
    # A target at radius R > L from the base in any bending direction: nearest reachable point is at
    # most R - L away (the straight-length limit) and, off the z axis, the arc tips curl inward, so the
    # distance is at least R - L. rmse_floor is the RMS of those distances.
    model = _bare(robot)
    L = float(model.length[0])
    limits = Limits.from_robot(robot)
    ang = np.deg2rad([0.0, 10.0, 20.0])
    R = L + 4e-3
    targets = np.stack([R * np.sin(ang), np.zeros(3), R * np.cos(ang)], 1)
    d = reach_distances(model, targets, limits)
    assert np.all(d >= R - L - 1e-7)
    np.testing.assert_allclose(d[0], R - L, atol=1e-7)
    assert rmse_floor(d) == pytest.approx(np.sqrt(np.mean(d ** 2)))


def test_work_is_bounded_off_the_surface_for_every_kind(robot):
    # targets far off the reachable set (beyond the stroke or behind the base): the iteration stops on
    # stalled progress, not at the cap, and ends at a point no worse than where it started
    limits = Limits.from_robot(robot)
    for kind in ("inextensible", "extensible"):
        model = CalibratedModel.nominal(robot, kind=kind)
        for target in ([0.3, 0.0, 0.05], [0.0, 0.0, -0.1], [0.05, 0.05, 0.3]):
            q, used = model.inverse(np.array(target), q_min=limits.q_min, q_max=limits.q_max,
                                    pretension=limits.pretension, return_info=True)
            assert used < 60
            assert np.all(q >= limits.q_min - 1e-12) and np.all(q <= limits.q_max + 1e-12)
            e = np.linalg.norm(model.tip(q) - target)
            assert e <= np.linalg.norm(model.tip(np.zeros(3)) - target) + 1e-9


def _bent_at_constant_length(n, rng):
    """The two-segment robot's nominal extensible model and n random bends at each segment's own length.

    Returns the robot, the model, the segments' lengths, the displacements and their tips.
    """
    from tdcr.calib import kinematics as K
    two = builtin_robot("seed_two_segment")
    model = CalibratedModel.nominal(two, kind="extensible")
    L = np.array([s.length for s in two.segments])
    theta = rng.uniform(0.1, 0.8, (n, 2)) * L / 0.14
    phi = rng.uniform(-np.pi, np.pi, (n, 2))
    q_true = K.displacements_from_arcs(theta / L, phi, np.tile(L, (n, 1)), two)
    return two, model, L, q_true, model.tip(q_true)


def test_a_two_segment_extensible_inverse_bends_to_its_targets_and_keeps_each_segments_length():
    # 6 tendons for a 3D target: 3 directions are free. Targets made by random bends at constant length
    # (each segment's tendons sum to zero) lie on the constant-length set, so the inverse can reach them by
    # bending alone; the plain minimum-norm step released some tendons by tens of mm there instead (a
    # lengthened segment, slack tendons on the spring plant) and threw the straight robot past a half turn.
    from tdcr.calib import kinematics as K
    two, model, L, _, target = _bent_at_constant_length(20, np.random.default_rng(3))
    q = model.inverse(target)
    np.testing.assert_allclose(model.tip(q), target, atol=1e-8)
    _, _, ell = K.arcs_from_displacements(q, two, tol=None)
    # within 1 mm (0.2 mm here); the unweighted step changed them by up to 5 mm on these targets
    np.testing.assert_allclose(ell, np.tile(L, (20, 1)), atol=1e-3)


def test_a_two_segment_extensible_inverse_relaxes_a_warm_starts_common_mode():
    # a controller warm-starts every inverse from its last command: whatever common mode that held (a
    # correction of the last target, another solution) must not stay, or a closed loop walks it along a run
    from tdcr.calib import kinematics as K
    rng = np.random.default_rng(4)
    two, model, L, q_true, target = _bent_at_constant_length(10, rng)
    common = rng.uniform(2e-3, 8e-3, (10, 2))[:, two.tendon_segment]      # each segment shortened 2-8 mm
    q = model.inverse(target, q_true + common)
    np.testing.assert_allclose(model.tip(q), target, atol=1e-8)
    _, _, ell = K.arcs_from_displacements(q, two, tol=None)
    np.testing.assert_allclose(ell, np.tile(L, (10, 1)), atol=1e-3)
