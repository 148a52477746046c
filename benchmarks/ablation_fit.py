"""What each model choice buys: one `tdcr fit` per row on both real datasets.

Prints a markdown table (held-out RMSE in mm) with the command of each row, for
the README. Run: ``python benchmarks/ablation_fit.py [armlab|opencr]``.
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from pathlib import Path

from tdcr.control.cli import main

ROOT = Path(__file__).resolve().parents[1]
DATA = next((p / "shared" / "data" for p in ROOT.parents if (p / "shared" / "data").is_dir()),
            ROOT.parent / "shared" / "data")
D = DATA / "opencr-ftdcr" / "ftdcr_v4" / "tdcr_sysid_20260511-183002_"
SETS = {
    "armlab": (["armlab:../shared/data/armlab-tdcr/Dataset.txt", "--robot", "armlab_tdcr"],
               [f"armlab:{DATA / 'armlab-tdcr' / 'Dataset.txt'}", "--robot", "armlab_tdcr"]),
    "opencr": (["opencr:../shared/data/opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_train.csv",
                "--test", "opencr:../shared/data/opencr-ftdcr/ftdcr_v4/tdcr_sysid_20260511-183002_val.csv",
                "--robot", "opencr_ftdcr_v4"],
               [f"opencr:{D}train.csv", "--test", f"opencr:{D}val.csv", "--robot", "opencr_ftdcr_v4"]),
}
ROWS = [
    ("extensible CC, plain", ["--kind", "extensible", "--extensions", "none"]),
    ("extensible + zero, gain, hysteresis, marker", ["--kind", "extensible", "--extensions",
                                                     "zero,gain,hysteresis,marker"]),
    ("inextensible, bilateral tendons, plain", ["--no-slack", "--extensions", "none"]),
    ("inextensible + slack", ["--extensions", "none"]),
    ("  + stiffness (coupling of segments)", ["--extensions", "stiffness"]),
    ("  + zero offsets", ["--extensions", "stiffness,zero"]),
    ("  + gains", ["--extensions", "stiffness,zero,gain"]),
    ("  + hysteresis", ["--extensions", "stiffness,zero,gain,hysteresis"]),
    ("  + marker offset", ["--extensions", "stiffness,zero,gain,hysteresis,marker"]),
    ("  + stiffening", ["--extensions", "stiffness,zero,gain,hysteresis,marker,stiffening"]),
    ("  + compression (all, the default)", []),
]

# single extensions on the extensible model (ARM-Lab, where it fits best)
ROWS_EXT = [(f"extensible + {e}", ["--kind", "extensible", "--extensions", e])
            for e in ("zero", "gain", "hysteresis", "marker")]


def run(which, rows=ROWS):
    shown, real = SETS[which]
    print(f"\n{which}: held-out tip RMSE (mm); fit on the train part, default loss (soft_l1, 20 mm)\n")
    print("| model | train | held out | held out, aligned | fit s | command |")
    print("|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for label, extra in rows:
            # the physics terms alone, as measured before the hybrid recipe (docs/calibration.md)
            extra = [*extra, "--residual", "none", "--unconstrained"]
            if "--kind" not in extra:
                extra += ["--kind", "inextensible"]     # the rows' backbone (the default, auto, would choose)
            out = Path(tmp) / "fit.json"
            t0 = time.perf_counter()
            import contextlib
            import io
            with contextlib.redirect_stdout(io.StringIO()):
                rc = main(["fit", *real, "--out", str(out), *extra])
            dt = time.perf_counter() - t0
            if rc != 0:
                print(f"| {label} | failed ({rc}) | | | | |")
                continue
            r = json.loads(out.read_text())
            cmd = " ".join(["tdcr fit", *shown, "--out FIT.json", *extra])
            print(f"| {label} | {r['fit']['rmse'] * 1e3:.3f} | {r['test']['rmse'] * 1e3:.3f} | "
                  f"{r['test']['aligned_rmse'] * 1e3:.3f} | {dt:.1f} | `{cmd}` |", flush=True)


if __name__ == "__main__":
    for w in sys.argv[1:] or ["armlab", "opencr"]:
        if w.endswith("-ext"):
            run(w[:-4], ROWS_EXT)
        else:
            run(w)
