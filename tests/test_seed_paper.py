"""The seed paper (Mosqueda et al., ICINCO 2018) reproduced with corrected formulas.

Source of the numbers: its Table 1 (cable lengths and curvature) and Table 2
(RMSE of three tests), ../shared/seed/mosqueda-2018-icinco-constant-curvature.txt.
"""

import numpy as np
import pytest
from tdcr.calib import kinematics as K

SIGMA = np.radians([90, 210, 330])
# Table 1: l1, l2, l3 (m) and k_theo; k_theo is printed in metres, i.e. a bending radius.
TABLE1 = [((0.20, 0.20, 0.20), None), ((0.20, 0.24, 0.16), 0.14), ((0.20, 0.22, 0.14), 0.20)]


def implied_offset(lengths, radius):
    """d such that kappa(lengths; d) = 1 / radius (kappa is proportional to 1/d)."""
    kappa_at_unit_d, _, _ = K.arc_from_lengths(lengths, 1.0, SIGMA)
    return kappa_at_unit_d * radius


def test_table1_equal_lengths_are_the_straight_robot():
    kappa, phi, ell = K.arc_from_lengths(TABLE1[0][0], 0.032, SIGMA)
    # "Ind" in the paper: phi is undefined; tdcr's convention puts it at 0.
    assert kappa == 0 and phi == 0 and ell == pytest.approx(0.20)


def test_table1_rows_imply_inconsistent_tendon_offsets():
    d2 = implied_offset(TABLE1[1][0], TABLE1[1][1])
    d3 = implied_offset(TABLE1[2][0], TABLE1[2][1])
    # docs/kinematics.md: "the two rows imply d of about 32 mm and 52 mm"
    assert d2 == pytest.approx(0.0323, abs=5e-4)
    assert d3 == pytest.approx(0.0515, abs=5e-4)
    assert d3 / d2 > 1.5  # no single offset explains both rows
    # with one d (row 2's), row 3's radius would be 0.125 m, not the printed 0.20 m
    kappa3, phi3, _ = K.arc_from_lengths(TABLE1[2][0], d2, SIGMA)
    assert 1 / kappa3 == pytest.approx(0.20 * d2 / d3, rel=1e-9)


def test_table1_row2_bends_in_the_x_z_plane():
    """l2 = l3 +- delta with l1 at rest: phi = 0 by the atan2 form (Eq. 4 needs atan2)."""
    kappa, phi, ell = K.arc_from_lengths(TABLE1[1][0], 0.0323, SIGMA)
    assert phi == pytest.approx(0.0, abs=1e-15)
    # the printed arctan of Eq. 4 cannot tell phi = 0 from phi = pi; atan2 can:
    kappa_m, phi_m, _ = K.arc_from_lengths((0.20, 0.16, 0.24), 0.0323, SIGMA)
    assert phi_m == pytest.approx(np.pi) and kappa_m == pytest.approx(kappa)


def test_misprinted_eq1_puts_a_straight_robot_infinitely_far():
    """Eq. 1-3 print cos(ks - 1)/k where (cos(ks) - 1)/k is meant."""
    s = 0.22
    k = np.array([1e-2, 1e-4, 1e-6])
    printed_x = np.cos(k * s - 1) / k
    assert np.all(np.diff(np.abs(printed_x)) > 0) and abs(printed_x[-1]) > 1e5
    correct = K.position_from_arc(k, 0.0, s)[:, 0]
    assert np.all(np.abs(correct) < 1e-3)


def test_table2_mean_is_not_the_mean_of_its_tests():
    tests, printed_mean = np.array([0.0156, 0.0352, 0.0016]), 0.0023
    assert tests.mean() == pytest.approx(0.0175, abs=1e-4)
    assert abs(tests.mean() - printed_mean) > 0.01
