"""TipFilter: consistency (NEES in the chi-square band), gating, coasting, reacquisition, RTS."""

import numpy as np
import pytest
from tdcr.tracking.exceptions import InputError
from tdcr.tracking.filter import TipFilter, cv_model, nees_band, process_noise_from_speed, rts_smooth

DT = 1 / 30
Q_DENSITY = process_noise_from_speed(0.039, 1.0)  # the seed robot: ell/d * 5.7 mm/s, tau = 1 s
R = np.diag([2e-5, 1e-6, 2e-5]) ** 2  # m^2


def simulate(rng, n, q=Q_DENSITY):
    """A constant-velocity truth driven by the same white acceleration the filter assumes."""
    F, Q = cv_model(DT, q)
    L = np.linalg.cholesky(Q + 1e-30 * np.eye(6))
    x = np.concatenate([[0.1, -0.041, 0.15], rng.normal(0, 0.01, 3)])
    xs = []
    for _ in range(n):
        x = F @ x + L @ rng.normal(size=6)
        xs.append(x)
    xs = np.array(xs)
    zs = xs[:, :3] + rng.multivariate_normal(np.zeros(3), R, size=n)
    return xs, zs


def run(zs, f=None, skip=()):
    f = f or TipFilter(Q_DENSITY)
    out = []
    for k, z in enumerate(zs):
        f.predict(DT)
        if k in skip:
            f.miss()
        else:
            f.update(z, R)
        out.append((f.x, f.P, f.last))
    return f, out


def test_nees_inside_95_percent_chi_square_band():
    rng = np.random.default_rng(0)
    runs, n, burn = 40, 120, 10
    nees = np.zeros((runs, n))
    for r in range(runs):
        xs, zs = simulate(rng, n)
        f = TipFilter(Q_DENSITY, init_velocity_std=0.03)
        for k in range(n):
            f.predict(DT)
            f.update(zs[k], R)
            nees[r, k] = f.nees(xs[k])
    lo, hi = nees_band(runs, 6)
    mean = nees[:, burn:].mean(axis=0)
    inside = np.mean((mean >= lo) & (mean <= hi))
    print(f"NEES: mean {mean.mean():.2f} (dof 6), band [{lo:.2f}, {hi:.2f}], {inside:.0%} of steps inside")
    assert inside >= 0.9
    lo_all, hi_all = nees_band(runs * (n - burn), 6)
    # time-correlated, so this band is only a sanity check with 2x slack
    assert lo_all * 0.8 <= mean.mean() <= hi_all * 1.2


def test_gate_rejects_outlier_and_counts_a_miss():
    rng = np.random.default_rng(1)
    xs, zs = simulate(rng, 40)
    f, _ = run(zs[:30])
    f.predict(DT)
    assert not f.update(zs[30] + [0.01, 0, 0], R)  # 10 mm jump: far outside the gate
    assert f.last.gated and f.last.coasting and f.n_missed == 1
    f.predict(DT)
    assert f.update(zs[31], R)
    assert f.last.accepted and f.n_missed == 0


def test_coasting_grows_covariance_then_lost_then_reacquires():
    rng = np.random.default_rng(2)
    xs, zs = simulate(rng, 80)
    f = TipFilter(Q_DENSITY, max_coast=15)
    _, out = run(zs, f, skip=set(range(30, 47)))
    var = [np.trace(P[:3, :3]) for _, P, _ in out]
    assert all(b > a for a, b in zip(var[30:45], var[31:46]))  # grows while coasting
    assert out[44][2].coasting and not out[44][2].lost  # 15th miss: still tracked
    assert out[46][2].lost
    assert out[47][2].reacquired and not out[47][2].coasting
    # every estimate while coasting is within 3 sigma of truth (per axis)
    for k in range(30, 46):
        x, P, _ = out[k]
        assert np.all(np.abs(x[:3] - xs[k, :3]) <= 3 * np.sqrt(np.diag(P)[:3]))


def test_update_wants_shapes():
    f = TipFilter(Q_DENSITY)
    with pytest.raises(ValueError):
        f.update(np.zeros(2), R)


def test_rts_smoother_beats_filter_and_matches_function_form():
    rng = np.random.default_rng(3)
    xs, zs = simulate(rng, 200)
    f, out = run(zs)
    xf = np.array([o[0] for o in out])
    xsm, Psm = f.smoothed()
    ef = np.sqrt(np.mean(np.sum((xf[20:, :3] - xs[20:, :3]) ** 2, axis=1)))
    es = np.sqrt(np.mean(np.sum((xsm[20:, :3] - xs[20:, :3]) ** 2, axis=1)))
    print(f"RMS filter {ef * 1e6:.1f} um, smoother {es * 1e6:.1f} um")
    assert es < ef
    F, Q = cv_model(DT, Q_DENSITY)
    x2, _ = rts_smooth(xf, np.array([o[1] for o in out]), [F] * len(xf), [Q] * len(xf))
    np.testing.assert_allclose(x2[1:], xsm[1:], atol=1e-12)


def test_a_filter_without_history_estimates_the_same_and_refuses_to_smooth():
    """A live tracker keeps no per-frame history (flat memory over long runs); its estimates are unchanged."""
    rng = np.random.default_rng(3)
    kept, live = TipFilter(1e-3), TipFilter(1e-3, history=False)
    R = np.eye(3) * 1e-8
    for k in range(300):
        z = np.array([0.01 * np.sin(k / 30), 0.0, 0.2]) + rng.normal(0, 1e-4, 3)
        for f in (kept, live):
            f.predict(1 / 30)
            if k % 17:
                f.update(z, R)
            else:
                f.miss()
        np.testing.assert_array_equal(live.position, kept.position)
        np.testing.assert_array_equal(live.P, kept.P)
    assert kept.smoothed()[0].shape == (300, 6)
    with pytest.raises(InputError, match="no history"):
        live.smoothed()
