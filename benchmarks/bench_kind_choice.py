"""`tdcr fit --kind auto` (the default) against one given kind: wall time, the kind kept, held-out RMSE.

One row per dataset and setting, all in one process (ratios against ``--kind inextensible``
on the same machine at the same time): ARM-Lab (a random third held out, seed 0) and
opencr ftdcr_v4 (train -> val), read in place from ../shared/data (rows skipped
without it). ``auto`` scores both kinds by 3-fold cross-validation on at most
``KIND_SAMPLES`` training samples (tdcr.control.cli.fit), ``auto, all samples`` on
every one. The recipe is the CLI's default otherwise (hybrid, candidate groups).

    python benchmarks/bench_kind_choice.py
"""

from __future__ import annotations

import time
from pathlib import Path

from tdcr.calib.fit import split
from tdcr.calib.recipe import Recipe
from tdcr.calib.result import evaluate_hybrid
from tdcr.calib.robot import load_robot
from tdcr.calib.tipdata import load_any
from tdcr.control.cli.fit import KIND_SAMPLES

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
OPENCR = "opencr:" + str(DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_{}.csv")
SETS = {"armlab": ("armlab_tdcr", "armlab:" + str(DATA / "armlab-tdcr" / "Dataset.txt"), None),
        "opencr": ("opencr_ftdcr_v4", OPENCR.format("train"), OPENCR.format("val"))}
SETTINGS = [("--kind inextensible", {"kind": "inextensible"}), ("--kind extensible", {"kind": "extensible"}),
            ("auto (default)", {"kind": "auto", "kind_samples": KIND_SAMPLES}),
            ("auto, all samples", {"kind": "auto"})]


def main():
    print("| dataset | setting | kind kept | cross-validated RMSE per kind (mm) | held-out RMSE (mm) | wall s | "
          "x inextensible |")
    print("|---|---|---|---|---|---|---|")
    for name, (robot_name, train_spec, test_spec) in SETS.items():
        if not Path(train_spec.split(":", 1)[1]).is_file():
            print(f"| {name} | skipped: {train_spec} not found | | | | | |")
            continue
        robot = load_robot(robot_name)
        data = load_any(train_spec)
        if test_spec is None:
            tr, te = split(len(data), 1 / 3, 0)
            train, test = data.subset(tr), data.subset(te)
        else:
            train, test = data, load_any(test_spec)
        base = None
        for label, settings in SETTINGS:
            t0 = time.perf_counter()
            r = Recipe(**settings).fit(train.q, train.tip, robot, direction=train.direction, labels=train.labels)
            wall = time.perf_counter() - t0
            base = wall if base is None else base
            s = evaluate_hybrid(r.model_, test.q, test.tip, test.direction)
            cv = r.result_.kinds
            figures = "-" if cv is None else ", ".join(f"{k} {v * 1e3:.3f}" for k, v in cv["cv_rmse_m"].items())
            print(f"| {name} | {label} | {r.kind_} | {figures} | {s['rmse'] * 1e3:.3f} | {wall:.1f} | "
                  f"{wall / base:.2f} |", flush=True)


if __name__ == "__main__":
    main()
