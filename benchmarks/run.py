"""Run every benchmark and print one table: figure, value, baseline, ratio.

    python benchmarks/run.py [--quick] [--only NAME ...] [--json OUT.json]

Each benchmarks/bench_*.py module exposes ``rows(quick) -> list[dict]`` with
keys figure, value, unit, baseline, ratio; baselines run in the same process,
so ratios are comparable across machines where absolute times are not.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time
import traceback
from pathlib import Path

HERE = Path(__file__).resolve().parent


def _fmt(v):
    if v is None:
        return "-"
    if isinstance(v, str):
        return v
    if v == 0 or 1e-3 <= abs(v) < 1e6:
        return f"{v:.4g}"
    return f"{v:.3e}"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smaller problem sizes (CI, smoke runs)")
    ap.add_argument("--only", nargs="+", metavar="NAME", help="run only these modules, e.g. kinematics fit")
    ap.add_argument("--json", type=Path, help="also write the rows as JSON")
    args = ap.parse_args(argv)
    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as the figures say
    modules = sorted(HERE.glob("bench_*.py"))
    if args.only:
        modules = [m for m in modules if m.stem.removeprefix("bench_") in args.only]
    all_rows, failed, timings = [], [], []
    for path in modules:
        spec = importlib.util.spec_from_file_location(path.stem, path)
        mod = importlib.util.module_from_spec(spec)
        t0 = time.perf_counter()
        try:
            spec.loader.exec_module(mod)
            rows = mod.rows(args.quick)
        except Exception:  # one broken benchmark must not hide the others' figures
            traceback.print_exc()
            failed.append(path.stem)
            continue
        for r in rows:
            r.setdefault("module", path.stem.removeprefix("bench_"))
        all_rows += rows
        timings.append(f"{path.stem.removeprefix('bench_')} {time.perf_counter() - t0:.1f} s")
    head = ("figure", "value", "unit", "baseline", "ratio")
    table = [[str(r.get("figure"))] + [_fmt(r.get(k)) for k in ("value",)] + [str(r.get("unit", ""))]
             + [_fmt(r.get(k)) for k in ("baseline", "ratio")] for r in all_rows]
    widths = [max(len(h), *(len(row[i]) for row in table)) if table else len(h) for i, h in enumerate(head)]
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)))
    print("  ".join("-" * w for w in widths))
    for row in table:
        print("  ".join(c.ljust(w) for c, w in zip(row, widths)))
    print(f"\n(wall time: {', '.join(timings)}; {'quick' if args.quick else 'full'} sizes)")
    if args.json:
        args.json.write_text(json.dumps(all_rows, indent=2, default=float))
    if failed:
        print(f"failed: {', '.join(failed)}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
