"""Hybrid calibration against physics alone and pure learning, on every split of the real datasets.

    python benchmarks/bench_hybrid.py [--quick] [--markdown OUT.md]
    python benchmarks/run.py --only hybrid

Splits (held-out tip RMSE, mm, all methods measured in the same run):

- ARM-Lab random third (seed 0): interpolation, what `tdcr fit` holds out;
- opencr ftdcr_v4 train -> val: patterns not seen in training;
- two extrapolation splits per dataset (train on part of the workspace, score
  on the rest): "inner -> outer" (train on the half with the smaller bends,
  |q - per-segment mean of q| summed over segments, score on the larger bends)
  and "half -> half" (train on the tips below the median along the tip cloud's
  first principal axis, score on the other half). opencr's use train + val.

Methods: k-nearest neighbours (k = 4, raw tips on q), thin-plate spline on the
raw data (scipy RBFInterpolator, smoothing 1e-3 on q in mm, on a random 3,000
of larger training sets), the physics of the default recipe alone
(`tdcr fit --residual none`), the unconstrained physics fit of before
(`--residual none --unconstrained`), and the hybrid (`tdcr fit`, the default),
scored with the direction of each tendon's last move (as `tdcr fit` scores) and
on q alone ("q only": what a controller's ``model.tip(q)`` gets).
Also: hybrid fit time on all 30,000 ARM-Lab samples (target <= 10 s), its
evaluation time per sample (target <= 0.05 ms), and the 2-sigma coverage (the
fraction of held-out per-axis errors within 2 predicted sigma, 95.4 % for a
calibrated Gaussian) of the hybrid and of its physics alone (the same physics
and prior, no residual: what `tdcr fit --residual none` gives).
--quick uses 6,000 of the ARM-Lab samples and skips the unconstrained fit.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from scipy.interpolate import RBFInterpolator
from scipy.spatial import cKDTree
from tdcr.calib import builtin_robot
from tdcr.calib.fit import split
from tdcr.calib.hybrid import HybridModel
from tdcr.calib.recipe import RECIPES, Recipe, calibrate, evaluate_hybrid
from tdcr.calib.specs import DEFAULT_EXTENSIONS
from tdcr.calib.tipdata import load_armlab, load_opencr

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
ARMLAB = DATA / "armlab-tdcr" / "Dataset.txt"
OPENCR = DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_{}.csv"


def _rmse(p, tip):
    return float(np.sqrt(np.mean(np.sum((p - tip) ** 2, 1))))


def knn(train, test, k=4):
    """Mean tip of the k nearest training q (the issue's anchor)."""
    _, i = cKDTree(train.q).query(test.q, k)
    return train.tip[i].mean(1)


def tps(train, test, n_max=3000):
    """Thin-plate spline on the raw data (q in mm), on a random 3,000 of larger training sets.

    (A local spline on neighbours fails on ARM-Lab: its inputs lie on three planes, one
    cable always at 0, and 64 neighbours on one plane leave the linear term singular.)
    """
    sub = np.sort(np.random.default_rng(0).permutation(len(train))[:n_max])
    f = RBFInterpolator(train.q[sub] * 1e3, train.tip[sub], kernel="thin_plate_spline", smoothing=1e-3)
    return f(test.q * 1e3)


def _bend(robot, q):
    seg = robot.tendon_segment
    return sum(np.linalg.norm(q[:, seg == j] - q[:, seg == j].mean(1, keepdims=True), axis=1)
               for j in range(len(robot.segments)))


def extrapolation_splits(robot, data):
    """{"inner -> outer": (train idx, test idx), "half -> half": ...} (see the module docstring)."""
    b = _bend(robot, data.q)
    inner = b <= np.median(b)
    c = data.tip - data.tip.mean(0)
    axis = np.linalg.svd(c, full_matrices=False)[2][0]
    s = c @ axis
    low = s < np.median(s)
    return {"inner -> outer": (np.flatnonzero(inner), np.flatnonzero(~inner)),
            "half -> half": (np.flatnonzero(low), np.flatnonzero(~low))}


def _score(recipe, robot, train, test):
    """Held-out RMSE (m) of a recipe fitted on train (the memory's state carried through the test run)."""
    r = recipe.set_params().fit(train.q, train.tip, robot, direction=train.direction, labels=train.labels)
    return r.result_.with_test(test.q, test.tip, test.direction).test["rmse"], r


def frozen(recipe_fitted):
    """The recipe with the groups its fit kept fixed, nothing chosen on new data but the residual."""
    kept = tuple(g for g in recipe_fitted.groups_ if g != "memory")
    return Recipe(extensions=DEFAULT_EXTENSIONS + kept, candidates=())


def run_split(name, robot, train, test, quick, others=True):
    """Every method on one split: dict of held-out RMSE (m) and timings."""
    row = {"split": name, "n_train": len(train), "n_test": len(test)}
    row["previous"], _ = _score(RECIPES["previous"], robot, train, test)
    if others:
        row["memory"], mem = _score(RECIPES["memory"], robot, train, test)
        row["memory_kept"] = mem.groups_
    row["knn"] = _rmse(knn(train, test), test.tip)
    row["tps"] = _rmse(tps(train, test), test.tip)
    t0 = time.perf_counter()
    # labels (opencr's pattern_label, as `tdcr fit` passes them): the residual's blocks are whole patterns
    hyb = calibrate(train.q, train.tip, robot, direction=train.direction, labels=train.labels).with_test(
        test.q, test.tip, test.direction)
    row["hybrid_fit_s"] = time.perf_counter() - t0
    row["hybrid"] = hyb.test["rmse"]
    row["hybrid_physics"] = hyb.test_physics["rmse"]
    # what a controller gets: tip(q) with no direction of the last move
    row["hybrid_q_only"] = _rmse(hyb.model.tip(test.q), test.tip)
    row["hybrid_aligned"] = hyb.test["aligned_rmse"]
    row["coverage"] = hyb.test.get("coverage_2sigma")
    physics_only = HybridModel(hyb.model.physics, None, hyb.model.prior)
    row["coverage_physics"] = evaluate_hybrid(physics_only, test.q, test.tip, test.direction).get("coverage_2sigma")
    row["distance_median"] = hyb.test.get("distance_median")
    row["residual_used"] = hyb.model.residual is not None
    row["groups"] = hyb.groups["groups"] if hyb.groups else {}
    row["kept"] = tuple(g for g, v in row["groups"].items() if v["kept"])
    # physics alone = `tdcr fit --residual none`: the same fit as the hybrid's physics (same spec, all
    # samples, deterministic), so it is the hybrid's physics part; checked, not assumed
    phys = calibrate(train.q, train.tip, robot, direction=train.direction, residual=False) if quick else None
    if phys is not None:
        assert np.allclose(phys.model.tip(test.q), hyb.model.physics.tip(test.q), atol=1e-9)
    row["physics"] = hyb.test_physics["rmse"]
    row["physics_aligned"] = hyb.test_physics["aligned_rmse"]
    reps = max(1, 2000 // len(test))
    t0 = time.perf_counter()
    for _ in range(reps):
        hyb.model.tip(test.q)
    row["eval_ms"] = (time.perf_counter() - t0) / (reps * len(test)) * 1e3
    t0 = time.perf_counter()
    for _ in range(reps):
        hyb.model.physics.tip(test.q)
    row["eval_physics_ms"] = (time.perf_counter() - t0) / (reps * len(test)) * 1e3
    print(f"  {name}: " + ", ".join(f"{k} {v * 1e3:.3f}" for k, v in row.items()
                                    if k in ("knn", "tps", "physics", "physics_old", "hybrid", "hybrid_physics",
                                             "previous", "memory")) + f", kept {row['kept']}",
          file=sys.stderr,
          flush=True)
    return row


def measure(quick=False, extrapolation=False):
    """The splits (ARM-Lab random third and inner -> outer, opencr v4 train -> val; with ``extrapolation``
    also the half -> half splits and opencr's inner -> outer), the transfer rows, and the 30,000-sample
    fit time: list of row dicts and a dict of extras."""
    rows, extra = [], {}
    fitted = {}
    if ARMLAB.is_file():
        robot_a = builtin_robot("armlab_tdcr")
        data = load_armlab(ARMLAB)
        if quick:
            data = data.subset(np.sort(np.random.default_rng(0).permutation(len(data))[:6000]))
        tr, te = split(len(data), 1 / 3, 0)
        rows.append(run_split("ARM-Lab, random third", robot_a, data.subset(tr), data.subset(te), quick))
        for name, (a, b) in extrapolation_splits(robot_a, data).items():
            if name == "inner -> outer" or extrapolation:
                rows.append(run_split(f"ARM-Lab, {name}", robot_a, data.subset(a), data.subset(b), quick))
        # the recipe as ARM-Lab's own data choose it (all samples), to be frozen and carried to opencr
        fitted["ARM-Lab"] = Recipe().fit(data.q, data.tip, robot_a, direction=data.direction)
        extra["fit_all_s"] = (fitted["ARM-Lab"].seconds_, len(data))
        t0 = time.perf_counter()
        calibrate(data.q, data.tip, robot_a, direction=data.direction, physics_samples=5000)
        extra["fit_all_fast_s"] = (time.perf_counter() - t0, len(data))
    if OPENCR.parent.is_dir():
        robot_o = builtin_robot("opencr_ftdcr_v4")
        train, val = load_opencr(str(OPENCR).format("train")), load_opencr(str(OPENCR).format("val"))
        rows.append(run_split("opencr v4, train -> val", robot_o, train, val, quick))
        fitted["opencr"] = Recipe().fit(train.q, train.tip, robot_o, direction=train.direction, labels=train.labels)
        if extrapolation:
            both = load_opencr(str(OPENCR).format("keypoints"))
            for name, (a, b) in extrapolation_splits(robot_o, both).items():
                rows.append(run_split(f"opencr v4, {name}", robot_o, both.subset(a), both.subset(b), quick))
    # transfer: each robot's recipe, frozen (its kept groups fixed), on the other robot's split
    if len(fitted) == 2:
        for src, dst in (("ARM-Lab", "opencr"), ("opencr", "ARM-Lab")):
            rec = frozen(fitted[src])
            if dst == "opencr":
                rmse, _ = _score(rec, robot_o, train, val)
                split_name = "opencr v4, train -> val"
            else:
                rmse, _ = _score(rec, robot_a, data.subset(tr), data.subset(te))
                split_name = "ARM-Lab, random third"
            extra.setdefault("transfer", []).append(
                {"from": src, "split": split_name, "extensions": rec.extensions, "rmse": rmse})
    return rows, extra


def _pct(v):
    return "-" if v is None else f"{100 * v:.1f} %"


def _groups(r):
    def bought(v):
        if "gain" not in v:
            return f"{v['gain_m'] * 1e3:+.3f} mm"
        return " / ".join(f"{100 * x:+.1f} %" for x in v["gain"].values())
    return ", ".join(f"{g} {'kept' if v['kept'] else 'dropped'} ({bought(v)})"
                     for g, v in r["groups"].items()) or "none applicable"


def markdown(rows, extra) -> str:
    """The table of docs/calibration.md."""
    old = any("physics_old" in r for r in rows)
    head = ["split", "train / test", "kNN (k=4)", "thin-plate spline", "physics"] + (
        ["physics, unconstrained"] if old else []) + ["previous recipe", "**default**", "default + memory",
                                                      "hybrid, q only", "hybrid 2-sigma coverage", "residual used"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["split"], f"{r['n_train']} / {r['n_test']}", f"{r['knn'] * 1e3:.3f}", f"{r['tps'] * 1e3:.3f}",
                 f"{r['physics'] * 1e3:.3f}"] + ([f"{r['physics_old'] * 1e3:.3f}"] if old else []) + [
            f"{r['previous'] * 1e3:.3f}", f"**{r['hybrid'] * 1e3:.3f}**",
            "-" if "memory" not in r else f"{r['memory'] * 1e3:.3f}",
            f"{r['hybrid_q_only'] * 1e3:.3f}", _pct(r["coverage"]), "yes" if r["residual_used"] else "no (physics)"]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    lines.append("Optional groups the default recipe's fit kept, and what each bought on held-out blocks of its "
                 "own training data (relative gain of the cross-validated tip RMSE, blocks in recording order / "
                 "blocks of the workspace; kept when either is above the 0.5 % margin):")
    lines.append("")
    for r in rows:
        mem = "" if "memory_kept" not in r else f"; with the memory candidate the data kept {r['memory_kept'] or 'nothing'}"
        lines.append(f"- {r['split']}: {_groups(r)}{mem}")
    lines.append("")
    for t in extra.get("transfer", []):
        lines.append(f"- transfer: the recipe frozen on {t['from']} (groups {', '.join(t['extensions'])}) on "
                     f"{t['split']}: {t['rmse'] * 1e3:.3f} mm")
    for r in rows:
        far = "" if r.get("distance_median") is None else (
            f"; held-out samples a median {r['distance_median']:.1f} sample spacings from the training data")
        lines.append(f"- {r['split']}: default fit {r['hybrid_fit_s']:.1f} s, evaluation {r['eval_ms']:.4f} ms per "
                     f"sample (its physics alone {r['eval_physics_ms']:.4f} ms){far}")
    if "fit_all_s" in extra:
        s, n = extra["fit_all_s"]
        lines.append(f"- default fit on all {n} ARM-Lab samples: {s:.1f} s (physics on all samples); "
                     f"{extra['fit_all_fast_s'][0]:.1f} s with `--physics-samples 5000`")
    return "\n".join(lines)


def rows(quick: bool = False) -> list[dict]:
    """benchmarks/run.py interface: one row per split and method (mm), ratio = hybrid / physics."""
    measured, extra = measure(quick)
    out = []
    for r in measured:
        out.append({"figure": f"hybrid held-out RMSE, {r['split']} (physics / kNN / TPS: "
                              f"{r['physics'] * 1e3:.2f} / {r['knn'] * 1e3:.2f} / {r['tps'] * 1e3:.2f} mm)",
                    "value": r["hybrid"] * 1e3, "unit": "mm", "baseline": r["physics"] * 1e3,
                    "ratio": r["hybrid"] / r["physics"]})
        out.append({"figure": f"hybrid 2-sigma coverage, {r['split']} (physics alone {_pct(r['coverage_physics'])}; "
                              "calibrated: 95.4 %)", "value": 100 * r["coverage"], "unit": "%", "baseline": 95.45,
                    "ratio": r["coverage"] / 0.9545})
        out.append({"figure": f"hybrid evaluation per sample, {r['split']} (target <= 0.05 ms)",
                    "value": r["eval_ms"], "unit": "ms", "baseline": r["eval_physics_ms"],
                    "ratio": r["eval_ms"] / r["eval_physics_ms"]})
    if "fit_all_s" in extra:
        s, n = extra["fit_all_s"]
        out.append({"figure": f"hybrid fit time, {n} ARM-Lab samples (target <= 10 s)", "value": s, "unit": "s",
                    "baseline": None, "ratio": None})
        out.append({"figure": f"hybrid fit time, {n} ARM-Lab samples, physics on 5000 (target <= 10 s)",
                    "value": extra["fit_all_fast_s"][0], "unit": "s", "baseline": s,
                    "ratio": extra["fit_all_fast_s"][0] / s})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--extrapolation", action="store_true", help="also the half -> half and opencr's inner -> outer splits")
    ap.add_argument("--markdown", type=Path, help="also write the markdown table here")
    args = ap.parse_args(argv)
    measured, extra = measure(args.quick, args.extrapolation)
    table = markdown(measured, extra)
    print(table)
    if args.markdown:
        args.markdown.write_text(table + "\n", encoding="utf-8")
    worse = [r["split"] for r in measured if r["hybrid"] > r["physics"]]
    if worse:
        print(f"WORSE than physics alone on: {', '.join(worse)}", file=sys.stderr)
    regress = [r["split"] for r in measured if r["hybrid"] > 1.02 * r["previous"]]
    if regress:
        print(f"WORSE than the previous recipe by more than 2 % on: {', '.join(regress)}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
