"""Calibration: fit time and held-out accuracy on the two real datasets.

Rows: fit time on 82 samples (the seed paper's test size, synthetic data from a
perturbed seed robot) and on the 30,000 ARM-Lab samples (target <= 50 ms and
<= 5 s); ARM-Lab held-out RMSE on a random third (seed 0) of the plain
9-parameter CC fit (the baseline) and of the calibrated model; opencr ftdcr_v4
val RMSE, plain and mean-offset-aligned, against the lab's MuJoCo model
(9.38 mm, data README). The real datasets are read in place from
../shared/data; their rows are skipped when it is absent.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.calib.fit import FitSpec, evaluate, fit, split
from tdcr.calib.model import CalibratedModel
from tdcr.calib.tipdata import load_armlab, load_opencr

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
PLAIN = FitSpec(kind="extensible", free=("length", "offset", "base"), loss="linear")


def _cli_spec(robot_name, *extra):
    """The FitSpec `tdcr fit DATA --robot ROBOT [extra]` uses (so the rows are the CLI's numbers)."""
    from tdcr.control.cli import build_parser
    from tdcr.control.cli.fit import spec_from_args
    args = build_parser().parse_args(["fit", "DATA", "--robot", robot_name, "--out", "FIT.json", *extra])
    return spec_from_args(args, builtin_robot(robot_name))


# the physics fits of docs/calibration.md's tables (before the physical ranges; the hybrid is bench_hybrid.py)
ARMLAB_FULL = _cli_spec("armlab_tdcr", "--kind", "extensible", "--unconstrained")
OPENCR_FULL = _cli_spec("opencr_ftdcr_v4", "--kind", "inextensible", "--unconstrained")


def _timed(fn, repeats=1):
    best, out = float("inf"), None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return best, out


def rows(quick: bool = False) -> list[dict]:
    out = []
    robot = builtin_robot("mosqueda2018")
    rng = np.random.default_rng(0)
    truth = CalibratedModel.nominal(robot, "extensible", length=[0.23], offset=[0.030],
                                    base2sensor=[0.1, -0.2, 0.05, 0.01, -0.02, 0.3], marker=[0, 0, 0])
    q = rng.uniform(0, 0.04, (82, 3))
    tip = truth.tip(q) + rng.normal(0, 5e-4, (82, 3))
    t82, _ = _timed(lambda: fit(q, tip, robot, PLAIN), repeats=3)
    out.append({"figure": "fit time, 82 samples, 8-parameter CC (target <= 50 ms)", "value": t82 * 1e3,
                "unit": "ms", "baseline": 50.0, "ratio": t82 * 1e3 / 50.0})

    armlab = DATA / "armlab-tdcr" / "Dataset.txt"
    if armlab.is_file():
        d = load_armlab(armlab)
        r = builtin_robot("armlab_tdcr")
        t30k, _ = _timed(lambda: fit(d.q, d.tip, r, PLAIN, direction=d.direction))
        out.append({"figure": "fit time, 30,000 ARM-Lab samples, 8-parameter CC (target <= 5 s)",
                    "value": t30k, "unit": "s", "baseline": 5.0, "ratio": t30k / 5.0})
        if not quick:
            tfull, _ = _timed(lambda: fit(d.q, d.tip, r, ARMLAB_FULL, direction=d.direction))
            out.append({"figure": "fit time, 30,000 ARM-Lab samples, calibrated extensible model (19 parameters)",
                        "value": tfull, "unit": "s", "baseline": 5.0, "ratio": tfull / 5.0})
            tr, te = split(len(d), 1 / 3, 0)
            a, b = d.subset(tr), d.subset(te)
            base = evaluate(fit(a.q, a.tip, r, PLAIN, direction=a.direction).model, b.q, b.tip, b.direction)
            ours = evaluate(fit(a.q, a.tip, r, ARMLAB_FULL, direction=a.direction).model, b.q, b.tip,
                            b.direction)
            out.append({"figure": "ARM-Lab held-out tip RMSE (random 1/3, seed 0; baseline plain CC)",
                        "value": ours["rmse"] * 1e3, "unit": "mm", "baseline": base["rmse"] * 1e3,
                        "ratio": ours["rmse"] / base["rmse"]})

    ocr = DATA / "opencr-ftdcr" / "ftdcr_v4"
    if ocr.is_dir() and not quick:
        tr = load_opencr(ocr / "tdcr_sysid_20260511-183002_train.csv")
        va = load_opencr(ocr / "tdcr_sysid_20260511-183002_val.csv")
        r = builtin_robot("opencr_ftdcr_v4")
        t, res = _timed(lambda: fit(tr.q, tr.tip, r, OPENCR_FULL, direction=tr.direction))
        ev = evaluate(res.model, va.q, va.tip, va.direction)
        out.append({"figure": "opencr ftdcr_v4 val tip RMSE, plain (baseline: lab MuJoCo, aligned)",
                    "value": ev["rmse"] * 1e3, "unit": "mm", "baseline": 9.38, "ratio": ev["rmse"] * 1e3 / 9.38})
        out.append({"figure": "opencr ftdcr_v4 val tip RMSE, mean-offset-aligned (baseline: lab MuJoCo)",
                    "value": ev["aligned_rmse"] * 1e3, "unit": "mm", "baseline": 9.38,
                    "ratio": ev["aligned_rmse"] * 1e3 / 9.38})
        tq, _ = _timed(lambda: res.model.tip(va.q, va.direction), repeats=3)
        out.append({"figure": "opencr model evaluation per sample (lab MuJoCo: 60-190 ms)",
                    "value": tq / len(va) * 1e3, "unit": "ms", "baseline": 60.0,
                    "ratio": tq / len(va) * 1e3 / 60.0})
        out.append({"figure": "opencr fit time, 1620 samples, calibrated model", "value": t, "unit": "s",
                    "baseline": float("nan"), "ratio": float("nan")})
    return out


if __name__ == "__main__":
    import sys
    for row in rows(quick="--quick" in sys.argv):
        print(f"{row['figure']:<78} {row['value']:>10.4g} {row['unit']:<4} baseline {row['baseline']:>8.4g}  "
              f"ratio {row['ratio']:.3g}")
