"""Run metrics on responses whose errors and settling times are known in closed form."""

import numpy as np
import pytest
from tdcr.control.metrics import settled_errors, summarise


def first_order_run(tau=0.2, hold=2.0, n=10, fps=30.0, offset=np.array([1e-3, 0, -2e-3])):
    """Tip approaching each new sample exponentially, settling onto target + offset."""
    rng = np.random.default_rng(0)
    targets = rng.uniform(-0.05, 0.05, (n, 3))
    t = np.arange(0, n * hold, 1 / fps)
    k = np.minimum((t // hold).astype(int), n - 1)
    start = np.vstack([targets[:1], targets[:-1]])[k] + offset
    goal = targets[k] + offset
    xyz = goal + (start - goal) * np.exp(-(t - k * hold) / tau)[:, None]
    return np.arange(n) * hold, targets, t, xyz, start, goal


def test_settled_error_is_the_steady_offset():
    # tau = 0.1 s: the transient left at the end of a 2 s hold is e^-17 of the jump
    st, targets, t, xyz, start, goal = first_order_run(tau=0.1)
    e = settled_errors(st, targets, t, xyz)
    np.testing.assert_allclose(e.error_m, np.linalg.norm([1e-3, 0, -2e-3]), rtol=1e-6)
    s = summarise(e, "true")
    assert s["rmse_true_m"] == pytest.approx(np.sqrt(5) * 1e-3, rel=1e-6)
    assert s["samples_true"] == 10


def test_settling_time_matches_the_exponential():
    tau, band = 0.2, 1e-3
    st, targets, t, xyz, start, goal = first_order_run(tau=tau, offset=np.zeros(3))
    e = settled_errors(st, targets, t, xyz, band_m=band)
    jump = np.linalg.norm(np.vstack([targets[:1], targets[:-1]]) - targets, axis=1)
    expected = np.where(jump > band, tau * np.log(np.maximum(jump, band) / band), 0.0)
    # frame quantisation: within one frame period after the analytic crossing
    assert np.all(e.settling_s >= expected - 1e-9) and np.all(e.settling_s <= expected + 1 / 30 + 1e-9)


def test_invalid_frames_are_left_out_and_a_sample_without_frames_is_nan():
    st, targets, t, xyz, *_ = first_order_run()
    valid = np.ones(len(t), bool)
    valid[(t >= st[3]) & (t < st[4])] = False
    xyz_bad = xyz.copy()
    xyz_bad[~valid] = 10.0  # garbage where tracking was flagged
    e = settled_errors(st, targets, t, xyz_bad, valid)
    assert np.isnan(e.error_m[3]) and np.all(np.isfinite(np.delete(e.error_m, 3)))
    assert summarise(e, "vision")["samples_vision"] == 9
