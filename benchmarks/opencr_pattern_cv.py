"""Physics variants on opencr, chosen by cross-validation over training pattern families only.

    python benchmarks/opencr_pattern_cv.py [--extensions LIST] [--slack-width-mm W] [--prior-length-mm S]

The physics of the default recipe (``default_spec``, or with other extensions)
is fitted on opencr's ``*_train.csv`` with one group of pattern families left
out and scored on it, for five groups: {single tendon pulls, segment 1},
{segment 2, segment 3}, pairs 1-2, pairs 1-3, pairs 2-3 (a family is the
pattern label less its repeat prefix, ``_hold`` and direction suffixes).
Prints the RMSE of each fold, of all folds ("all folds") and of the three pair
folds ("pair folds", several segments bent at once, the folds most like val);
then the fit on all of train and, for reference only, its val RMSE.
docs/calibration.md's table of attempts lists the figures (about 3 to 8 minutes a
variant on a shared 2-core machine).
"""

from __future__ import annotations

import argparse
import re
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.calib.fit import fit
from tdcr.calib.recipe import DEFAULT_EXTENSIONS, PRIORS, default_spec
from tdcr.calib.tipdata import load_opencr

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
OPENCR = DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_{}.csv"
GROUPS = [("tendon_pull", "seg1"), ("seg2", "seg3"), ("pair12_same", "pair12_opp"),
          ("pair13_same", "pair13_opp"), ("pair23_same", "pair23_opp")]


def family(label: str) -> str:
    """Pattern family of an opencr label: ``rep1_pair13_same_dir60_hold`` -> ``pair13_same``."""
    label = re.sub(r"_hold$", "", label)
    label = re.sub(r"^rep\d+_", "", label)
    label = re.sub(r"_(dir\d+|circle)$", "", label)
    return re.sub(r"tendon\d+_id\d+_pull", "tendon_pull", label)


def _rmse(e):
    return float(np.sqrt(np.mean(np.sum(e ** 2, 1)))) * 1e3


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--extensions", default=",".join(DEFAULT_EXTENSIONS))
    ap.add_argument("--slack-width-mm", type=float, help="fixed toe width (drop slack_width from --extensions)")
    ap.add_argument("--prior-length-mm", type=float, help="prior on the segment lengths toward the drawing")
    args = ap.parse_args(argv)
    robot = builtin_robot("opencr_ftdcr_v4")
    train, val = load_opencr(str(OPENCR).format("train")), load_opencr(str(OPENCR).format("val"))
    spec = default_spec(robot, extensions=[e for e in args.extensions.split(",") if e])
    if args.slack_width_mm is not None:
        spec = replace(spec, slack_width=args.slack_width_mm * 1e-3)
    if args.prior_length_mm is not None:
        spec = replace(spec, prior={**{k: v for k, v in PRIORS.items() if k in spec.prior},
                                    "length": args.prior_length_mm * 1e-3})
    fam = np.array([family(v) for v in train.labels])
    err = np.zeros_like(train.tip)
    t0 = time.perf_counter()
    for g in GROUPS:
        out = np.isin(fam, g)
        part = train.subset(~out)
        m = fit(part.q, part.tip, robot, spec, direction=part.direction).model
        err[out] = m.tip(train.q[out], train.direction[out]) - train.tip[out]
        print(f"  left out {'+'.join(g)}: {_rmse(err[out]):.3f} mm", flush=True)
    pairs = np.char.startswith(fam, "pair")
    full = fit(train.q, train.tip, robot, spec, direction=train.direction)
    ev = full.model.tip(val.q, val.direction) - val.tip
    print(f"{args.extensions} (toe {args.slack_width_mm or 'fitted/0.2'} mm, length prior "
          f"{args.prior_length_mm} mm): all folds {_rmse(err):.3f}, pair folds {_rmse(err[pairs]):.3f}, "
          f"train fit {full.after['rmse'] * 1e3:.3f}, val (reference) {_rmse(ev):.3f} mm "
          f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
