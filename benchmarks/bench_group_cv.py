"""CPU time of `tdcr fit`'s recipe with the optional groups' two kinds of held-out block, against one kind.

    python benchmarks/bench_group_cv.py

Fits, in one process and alternating, the default recipe (groups cross-validated on blocks in
recording order and blocks of the workspace), the same recipe with recording-order blocks only
(``group_schemes=("recording",)``, the release before) and the previous release's recipe (fixed
groups, no group cross-validation), on opencr v4's training file (1,620 samples, three segments) and
on all 30,000 ARM-Lab samples. Prints CPU seconds (``time.process_time``) and the ratio of each to
the recording-only recipe; the groups each kept.
"""

from __future__ import annotations

import sys
import time

from bench_hybrid import ARMLAB, OPENCR
from tdcr.calib import builtin_robot
from tdcr.calib.recipe import RECIPES, Recipe
from tdcr.calib.tipdata import load_armlab, load_opencr

RECIPES_TIMED = (("recording-order blocks only", Recipe(group_schemes=("recording",))),
                 ("default (recording order + workspace)", Recipe()),
                 ("previous release (fixed groups)", RECIPES["previous"]))


def measure(repeats: int = 2) -> list[dict]:
    """One row per dataset and recipe: mean CPU seconds over ``repeats`` alternating fits, groups kept."""
    data = []
    if OPENCR.parent.is_dir():
        data.append(("opencr v4 train", builtin_robot("opencr_ftdcr_v4"), load_opencr(str(OPENCR).format("train"))))
    if ARMLAB.is_file():
        data.append(("ARM-Lab, all samples", builtin_robot("armlab_tdcr"), load_armlab(ARMLAB)))
    rows = []
    for name, robot, d in data:
        cpu = {k: [] for k, _ in RECIPES_TIMED}
        kept = {}
        for _ in range(repeats):
            for k, recipe in RECIPES_TIMED:
                t0 = time.process_time()
                r = recipe.set_params().fit(d.q, d.tip, robot, direction=d.direction, labels=d.labels)
                cpu[k].append(time.process_time() - t0)
                kept[k] = r.groups_
        base = sum(cpu[RECIPES_TIMED[0][0]]) / repeats
        for k, _ in RECIPES_TIMED:
            s = sum(cpu[k]) / repeats
            rows.append({"data": name, "n": len(d), "recipe": k, "cpu_s": s, "ratio": s / base, "kept": kept[k]})
    return rows


def main() -> int:
    print("| data | samples | recipe | CPU s | ratio to recording-only | groups kept |")
    print("|---|---|---|---|---|---|")
    for r in measure():
        print(f"| {r['data']} | {r['n']} | {r['recipe']} | {r['cpu_s']:.1f} | {r['ratio']:.2f} | "
              f"{', '.join(r['kept']) or '-'} |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
