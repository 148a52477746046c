"""`tdcr fit` and `tdcr evaluate`: calibrate a robot model from tip data, score it.

Composes tdcr.calib (data loaders, model, fit) for the command line. Tables are
in mm for people; files (``--out``, ``--json``) are SI.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

from tdcr.calib.exceptions import FileFormatError, InputError

__all__ = ["add_fit_arguments", "add_evaluate_arguments", "run_fit", "run_evaluate", "spec_from_args",
           "EXTENSIONS", "DEFAULT_EXTENSIONS", "PRIORS"]

# Model extensions a user can switch on or off, each a parameter group of the model.
EXTENSIONS = ("zero", "gain", "hysteresis", "marker", "stiffness", "stiffening", "compression", "angle")
# The default set: what bought held-out accuracy on the real datasets (README). Per-tendon
# angles did not (opencr val 5.95 mm with them, 5.81 mm without) and stay opt-in.
DEFAULT_EXTENSIONS = ("zero", "gain", "hysteresis", "marker", "stiffness", "stiffening", "compression")
# Priors toward nominal (SI) for the weakly identified groups: a tendon's zero
# within a few mm, gains near 1, backlash below a mm, the marker near its drawing.
PRIORS = {"zero": 2e-3, "gain": 0.2, "hysteresis": 1e-3, "marker": 5e-3, "angle": 0.1}


def add_fit_arguments(p):
    p.add_argument("data", help="tip data: generic CSV, or armlab:PATH / opencr:PATH (else detected by content)")
    p.add_argument("--robot", required=True, help="robot TOML file or built-in name")
    p.add_argument("--out", required=True, help="fit result JSON (SI) to write")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help="hold out a random fraction for evaluation (default 1/3 unless --test)")
    g.add_argument("--test", metavar="DATA2", help="evaluate on this dataset instead of a held-out split")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out split (default 0)")
    p.add_argument("--kind", choices=("inextensible", "extensible"), default="inextensible",
                   help="backbone model (default inextensible: equal pulls do not move it)")
    p.add_argument("--no-slack", action="store_true", help="inextensible model: bilateral tendons (no slack)")
    p.add_argument("--extensions", default=",".join(DEFAULT_EXTENSIONS),
                   help=f"comma-separated model extensions to fit, from {','.join(EXTENSIONS)}; "
                        f"'none' for the plain CC fit (default: {','.join(DEFAULT_EXTENSIONS)})")
    p.add_argument("--base-known", action="store_true",
                   help="the sensor frame is the base frame: do not fit base2sensor")
    # soft_l1 at 20 mm: quadratic for every ordinary residual (same held-out RMSE as linear
    # on both datasets) and robust to tracking glitches. At 5 mm it down-weighted the large
    # bends of opencr and cost 0.7 mm of val RMSE.
    p.add_argument("--loss", default="soft_l1", choices=("linear", "soft_l1", "huber", "cauchy"),
                   help="least_squares loss; soft_l1/huber/cauchy are robust to outliers (default soft_l1)")
    p.add_argument("--f-scale-mm", type=float, default=20.0,
                   help="residual scale of the robust loss, mm (default 20)")
    p.add_argument("--starts", type=int, default=1,
                   help="scaled length/offset starts tried on a subsample (default 1: nominal + closed-form base pose)")
    p.add_argument("--json", action="store_true", help="print the result JSON instead of the table")


def add_evaluate_arguments(p):
    p.add_argument("data", help="tip data: generic CSV, or armlab:PATH / opencr:PATH")
    p.add_argument("--robot", required=True, help="robot TOML file or built-in name (must match the fit's)")
    p.add_argument("--params", required=True, help="FIT.json written by `tdcr fit` (or a model JSON)")
    p.add_argument("--json", action="store_true", help="print JSON (SI) instead of the table")


def spec_from_args(args, robot):
    """The :class:`~tdcr.calib.fit.FitSpec` the options describe."""
    from tdcr.calib.fit import FitSpec
    ext = [] if args.extensions.strip().lower() in ("", "none") else [e.strip() for e in args.extensions.split(",")]
    bad = [e for e in ext if e not in EXTENSIONS]
    if bad:
        raise InputError(f"--extensions: unknown {bad}; choose from {','.join(EXTENSIONS)} or 'none'")
    if args.kind == "extensible" or args.no_slack:
        ext = [e for e in ext if e not in ("stiffness", "stiffening", "compression")]   # inextensible only
    # With per-tendon gains only gain / d is identified (the bend scales with both):
    # keep d at its nominal value then.
    free = ["length"] if "gain" in ext else ["length", "offset"]
    m = len(robot.segments)
    if args.base_known:
        free.append("rotation")
    else:
        free.append("base")
        # base yaw and the first segment's pattern rotation are the same motion: free only the others
        if m > 1:
            free.append("rotation[" + ",".join(str(j) for j in range(1, m)) + "]")
    free += ext
    return FitSpec(kind=args.kind, free=tuple(free), prior={k: v for k, v in PRIORS.items() if k in ext},
                   loss=args.loss, f_scale=args.f_scale_mm * 1e-3, slack=not args.no_slack,
                   starts=args.starts)


def _mm(stats):
    return {k: (v * 1e3 if isinstance(v, float) else v) for k, v in stats.items() if k != "mean_offset"}


def load_fit_data(spec):
    """Tip data from a dataset file or spec (tdcr.calib.tipdata.load_any), or from a recording or session folder.

    Parameters
    ----------
    spec : str or path
        ``armlab:PATH``, ``opencr:PATH``, ``csv:PATH``, a data file, or a folder
        (a recording, or a session: every tracked run in it, its settled holds).

    Returns
    -------
    tdcr.calib.tipdata.TipData
    """
    from tdcr.calib.tipdata import TipData, load_any
    p = Path(str(spec))
    if p.is_dir():
        from tdcr.control.run import recorded_pairs
        q, tip, labels = recorded_pairs(p)
        return TipData(q, tip, labels=tuple(labels), source=str(p))
    return load_any(spec)


def run_fit(args) -> int:
    from tdcr.calib.fit import fit, split
    from tdcr.calib.model import CalibratedModel
    from tdcr.calib.robot import load_robot
    robot = load_robot(args.robot)
    data = load_fit_data(args.data)
    if data.n_tendons != robot.n_tendons:
        raise InputError(f"{args.data}: {data.n_tendons} tendon columns, robot {robot.name!r} has {robot.n_tendons}")
    spec = spec_from_args(args, robot)
    if args.test:
        train, test = data, load_fit_data(args.test)
        if test.n_tendons != robot.n_tendons:
            raise InputError(f"{args.test}: {test.n_tendons} tendon columns, robot has {robot.n_tendons}")
        split_info = {"test": str(args.test)}
    else:
        frac = 1 / 3 if args.holdout is None else args.holdout
        tr, te = split(len(data), frac, args.seed)
        train, test = data.subset(tr), data.subset(te)
        split_info = {"holdout": frac, "seed": args.seed}
    if not args.json:
        print(f"fitting {spec.kind} model of {robot.name} on {len(train)} samples "
              f"({len(test)} held out), free: {', '.join(spec.free)}", flush=True)
    res = fit(train.q, train.tip, robot, spec, direction=train.direction)
    start = CalibratedModel.nominal(robot, spec.kind)
    res = res.with_test(test.q, test.tip, test.direction, start=res_start(res, start, train))
    out = res.to_dict()
    out["data"] = {"train": str(args.data), **split_info, "n_train": len(train), "n_test": len(test)}
    Path(args.out).write_text(json.dumps(out, indent=1), encoding="utf-8")
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        print()
    else:
        print(res.table())
        print(f"held-out tip RMSE {res.test['rmse'] * 1e3:.3f} mm (mean-offset-aligned "
              f"{res.test['aligned_rmse'] * 1e3:.3f} mm); wrote {args.out}")
    return 0


def res_start(res, start, train):
    """The nominal model with the fit's start base pose (so 'before' numbers are not just a frame offset)."""
    from tdcr.calib.fit import initial_base
    if any(f.startswith("base") for f in res.spec.free):
        return start.replace(kind=res.spec.kind, base=initial_base(start, train.q, train.tip, train.direction))
    return start


def load_params(path):
    """A CalibratedModel from a fit result JSON or a bare model JSON."""
    from tdcr.calib.model import CalibratedModel
    p = Path(path)
    if not p.is_file():
        raise FileFormatError(p, None, "no such file")
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError as e:
        raise FileFormatError(p, None, f"not valid JSON: {e}", line=e.lineno) from None
    try:
        return CalibratedModel.from_dict(d["model"] if isinstance(d, dict) and "model" in d else d)
    except (KeyError, TypeError) as e:
        raise FileFormatError(p, str(e), "missing or malformed in the model JSON") from None
    except InputError as e:
        raise FileFormatError(p, None, str(e)) from None


def run_evaluate(args) -> int:
    from tdcr.calib.fit import evaluate
    from tdcr.calib.robot import load_robot

    robot = load_robot(args.robot)
    model = load_params(args.params)
    if model.robot.n_tendons != robot.n_tendons or len(model.robot.segments) != len(robot.segments):
        raise InputError(f"{args.params} is a fit of robot {model.robot.name!r} "
                         f"({model.robot.n_tendons} tendons), not of {robot.name!r} ({robot.n_tendons})")
    data = load_fit_data(args.data)
    if data.n_tendons != robot.n_tendons:
        raise InputError(f"{args.data}: {data.n_tendons} tendon columns, robot has {robot.n_tendons}")
    s = evaluate(model, data.q, data.tip, data.direction)
    if args.json:
        json.dump({"data": str(args.data), "params": str(args.params), **s}, sys.stdout, indent=1)
        print()
    else:
        mm = _mm(s)
        print(f"{args.data}: {s['n']} samples, {model.kind} model")
        print(f"tip error (mm): rmse {mm['rmse']:.3f}  median {mm['median']:.3f}  p95 {mm['p95']:.3f}  "
              f"max {mm['max']:.3f}  mean-offset-aligned rmse {mm['aligned_rmse']:.3f}")
    return 0
