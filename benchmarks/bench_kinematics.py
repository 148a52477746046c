"""Forward map throughput: tendon lengths -> tip, single segment, one core.

Baseline: the same formulas (Webster & Jones, 3 tendons, chord routing) in a
plain per-configuration Python loop with the math module, run in this process.
"""

from __future__ import annotations

import math
import time

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.calib import kinematics as K


def _loop_tip(lengths, d, n):
    """Per-configuration closed forms (docs/kinematics.md): arc from 3 lengths, then p."""
    out = []
    for l1, l2, l3 in lengths:
        g = math.sqrt(l1 * l1 + l2 * l2 + l3 * l3 - l1 * l2 - l1 * l3 - l2 * l3)
        phi = math.atan2(math.sqrt(3) * (l2 + l3 - 2 * l1), 3 * (l2 - l3))
        if g == 0:
            out.append((0.0, 0.0, (l1 + l2 + l3) / 3))
            continue
        ell = n * d * (l1 + l2 + l3) / g * math.asin(g / (3 * n * d))
        theta = 2 * n * math.asin(g / (3 * n * d))
        r = ell / theta
        out.append((math.cos(phi) * r * (1 - math.cos(theta)), math.sin(phi) * r * (1 - math.cos(theta)),
                    r * math.sin(theta)))
    return np.array(out)


def _best_of(fn, repeats):
    best = math.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def rows(quick: bool = False) -> list[dict]:
    robot = builtin_robot()
    seg = robot.segments[0]
    rng = np.random.default_rng(0)
    n_vec = 200_000 if quick else 2_000_000
    n_loop = 20_000 if quick else 100_000
    q = rng.uniform(-0.04, 0.04, (n_vec, 3))
    lengths = K.lengths_from_displacements(q, robot)
    # same answers first, so the ratio compares like with like
    np.testing.assert_allclose(_loop_tip(lengths[:1000], seg.tendon_offset, seg.n_sections),
                               K.tip_from_lengths(lengths[:1000], robot), atol=1e-12)
    t_vec = _best_of(lambda: K.tip_from_lengths(lengths, robot), 3)
    t_loop = _best_of(lambda: _loop_tip(lengths[:n_loop], seg.tendon_offset, seg.n_sections), 1)
    vec_rate, loop_rate = n_vec / t_vec, n_loop / t_loop
    return [{"figure": "forward map lengths->tip, 1 segment (target >= 5e6)", "value": vec_rate,
             "unit": "config/s", "baseline": loop_rate, "ratio": vec_rate / loop_rate}]
