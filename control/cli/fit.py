"""`tdcr fit` and `tdcr evaluate`: calibrate a robot model from tip data, score it.

Composes tdcr.calib (data loaders, model, fit) for the command line. Tables are
in mm for people; files (``--out``, ``--json``) are SI.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from tdcr.calib.exceptions import InputError
from tdcr.calib.modelfile import load_model
from tdcr.calib.recipe import CANDIDATES, DEFAULT_EXTENSIONS, EXTENSIONS
from tdcr.control.cli.common import add_scheduler_arguments
from tdcr.control.executor import Executor, Job, check_distinct_outputs, default_workers, report_batch

__all__ = ["COMMANDS", "add_fit_arguments", "add_evaluate_arguments", "run_fit", "run_evaluate", "spec_from_args"]


def add_fit_arguments(p):
    """Add `tdcr fit`'s options to an argparse parser.

    Parameters
    ----------
    p : argparse.ArgumentParser
    """
    p.add_argument("data", nargs="+", help="tip data: generic CSV, or armlab:PATH / opencr:PATH (else detected by "
                   "content), or a recording or session folder; several datasets or a folder of them run as a batch "
                   "(control/executor.py)")
    p.add_argument("--robot", required=True, help="robot TOML file or built-in name")
    p.add_argument("--out", required=True, help="fit result JSON (SI) to write; for a batch, a folder that gets "
                   "one NAME.json per dataset")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--holdout", type=float, default=None, metavar="FRACTION",
                   help="hold out a random fraction for evaluation (default 1/3 unless --test)")
    g.add_argument("--test", metavar="DATA2", help="evaluate on this dataset instead of a held-out split")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out split (default 0)")
    p.add_argument("--kind", choices=("auto", "inextensible", "extensible"), default="auto",
                   help="backbone model: auto (default) fits both and keeps the one with the lower 3-fold "
                        f"cross-validated RMSE on the training samples (on a random {KIND_SAMPLES} of them when "
                        "there are more), as a session does; inextensible: equal pulls do not move it; "
                        "extensible: equal pulls shorten it")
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
    p.add_argument("--residual", choices=("local", "none"), default="local",
                   help="learned residual on top of the physics (default local: the hybrid model, which falls "
                        "back to the physics where the data give no support); none = physics only")
    p.add_argument("--unconstrained", action="store_true",
                   help="no physical parameter ranges, gains free with d fixed (the fit before the hybrid recipe)")
    p.add_argument("--physics-samples", type=int, default=0, metavar="N",
                   help="with the residual on, fit the physics on a random N of datasets larger than 2N (faster; "
                        "default 0 = all samples, so the hybrid's physics is the physics-only fit)")
    p.add_argument("--json", action="store_true", help="print the result JSON instead of the table")
    p.add_argument("--force", action="store_true", help="replace an existing --out file (the old one is renamed "
                   "to NAME.backup-TIME.json beside it)")


def add_evaluate_arguments(p):
    """Add `tdcr evaluate`'s options to an argparse parser.

    Parameters
    ----------
    p : argparse.ArgumentParser
    """
    p.add_argument("data", help="tip data: generic CSV, or armlab:PATH / opencr:PATH")
    p.add_argument("--robot", required=True, help="robot TOML file or built-in name (must match the fit's)")
    p.add_argument("--params", required=True, help="FIT.json written by `tdcr fit` (or a model JSON)")
    p.add_argument("--json", action="store_true", help="print JSON (SI) instead of the table")


# auto: the kinds are scored on at most this many training samples (the 3-fold cross-validation fits each
# kind three times); the kind kept is then fitted on all of them (docs/calibration.md gives the cost and
# the choices on the real datasets, benchmarks/bench_kind_choice.py measures them)
KIND_SAMPLES = 2000


def spec_options(args) -> dict:
    """The :func:`tdcr.calib.recipe.default_spec` options (all but ``kind``) the `tdcr fit` options describe.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed `tdcr fit` options.

    Returns
    -------
    dict
    """
    ext = [] if args.extensions.strip().lower() in ("", "none") else [e.strip() for e in args.extensions.split(",")]
    bad = [e for e in ext if e not in EXTENSIONS]
    if bad:
        raise InputError(f"--extensions: unknown {bad}; choose from {','.join(EXTENSIONS)} or 'none'")
    return {"extensions": ext, "base_known": args.base_known, "slack": not args.no_slack, "loss": args.loss,
            "f_scale": args.f_scale_mm * 1e-3, "starts": args.starts,
            "physical": not getattr(args, "unconstrained", False)}


def spec_from_args(args, robot, kind=None):
    """The :class:`~tdcr.calib.fit.FitSpec` the options describe (:func:`tdcr.calib.recipe.default_spec`).

    Parameters
    ----------
    args : argparse.Namespace
        Parsed `tdcr fit` options.
    robot : Robot
    kind : {"inextensible", "extensible"}, optional
        The backbone to describe; default ``args.kind`` (``auto`` fits both: give one).

    Returns
    -------
    FitSpec
    """
    from tdcr.calib.recipe import default_spec
    kind = args.kind if kind is None else kind
    if kind == "auto":
        raise InputError("--kind auto fits both backbone kinds: spec_from_args needs kind='inextensible' or "
                         "'extensible'")
    return default_spec(robot, kind=kind, **spec_options(args))


def _mm(stats):
    return {k: (v * 1e3 if isinstance(v, float) else v) for k, v in stats.items() if k != "mean_offset"}


def load_fit_data(spec):
    """Tip data from a dataset file or spec (tdcr.calib.tipdata.load_any), or from a recording or session folder.

    Parameters
    ----------
    spec : str or path
        ``armlab:PATH``, ``opencr:PATH``, ``csv:PATH``, a data file, or a folder
        (a recording, or a session: every tracked run in it, its settled holds
        with the direction of each tendon's last move).

    Returns
    -------
    tdcr.calib.tipdata.TipData
    """
    from tdcr.calib.tipdata import TipData, load_any
    p = Path(str(spec))
    if p.is_dir() and not is_recorded_dataset(p):
        raise InputError(f"{spec}: a folder; expected a tip data file (CSV) or a recording or session folder")
    if p.is_dir():
        from tdcr.control.run import recorded_pairs
        q, tip, labels, direction = recorded_pairs(p, return_direction=True)
        return TipData(q, tip, direction=direction, labels=tuple(labels), source=str(p))
    return load_any(spec)


def run_fit(args) -> int:
    """`tdcr fit`: calibrate with :func:`tdcr.calib.recipe.calibrate`, score held out, write FIT.json.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
        Exit status (0).
    """
    from tdcr.calib.fit import split
    from tdcr.calib.model import CalibratedModel
    from tdcr.calib.recipe import calibrate
    from tdcr.calib.robot import load_robot
    from tdcr.control.outputs import check_output_file, claim_outputs
    _check_fit_options(args)
    check_output_file(args.out, "--out")       # before the fit runs, not after
    robot = load_robot(args.robot)
    data = load_fit_data(args.data)
    if data.n_tendons != robot.n_tendons:
        raise InputError(f"{args.data}: {data.n_tendons} tendon columns, robot {robot.name!r} has {robot.n_tendons}")
    data = _degenerate(args.data, data)
    if args.physics_samples < 0:
        raise InputError(f"--physics-samples must be >= 0, got {args.physics_samples}")
    kinds = ("inextensible", "extensible") if args.kind == "auto" else (args.kind,)
    specs = {k: spec_from_args(args, robot, k) for k in kinds}
    spec = specs[kinds[0]]            # the one with the most free parameters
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
        if len(test) == 0:
            raise InputError(f"--holdout {frac}: holds out none of the {len(data)} samples of {args.data}")
    # auto: each fold of the kinds' cross-validation fits on two thirds of the (scored) training samples
    _enough_samples(args, robot, spec, data, train, 2 / 3 if len(kinds) > 1 else 1.0)
    test = _not_copies(args.test or args.data, test, train)
    claim_outputs([args.out], "--out", force=getattr(args, "force", False), backup=False)   # the inputs first
    if not args.json:
        what = (f"{spec.kind} model" if len(kinds) == 1 else
                "inextensible and extensible models (the lower 3-fold cross-validated RMSE on the training "
                "samples is kept)")
        print(f"fitting the {what} of {robot.name} on {len(train)} samples ({len(test)} held out), free"
              f"{'' if len(kinds) == 1 else ' (inextensible)'}: {', '.join(spec.free)}; residual: {args.residual}",
              flush=True)
    candidates = CANDIDATES if args.extensions == ",".join(DEFAULT_EXTENSIONS) else ()
    common = {"direction": train.direction, "residual": args.residual != "none",
              "physics_samples": args.physics_samples, "labels": train.labels, "candidates": candidates}
    if len(kinds) == 1:
        res = calibrate(train.q, train.tip, robot, spec=spec, **common)
    else:
        # the same choice a session makes (Recipe(kind="auto"): 3-fold cross-validation of both kinds)
        res = calibrate(train.q, train.tip, robot, kind="auto", kind_samples=KIND_SAMPLES, **spec_options(args),
                        **common)
    start = res_start(res.physics, CalibratedModel.nominal(robot, res.physics.spec.kind), train)
    res = res.with_test(test.q, test.tip, test.direction, start=start)
    out = res.to_dict()
    out["data"] = {"train": str(args.data), **split_info, "n_train": len(train), "n_test": len(test)}
    from tdcr.control.outputs import os_error_line
    from tdcr.control.recording import write_json_atomic
    backups = claim_outputs([args.out], "--out", force=getattr(args, "force", False))   # the old one aside, now
    try:
        write_json_atomic(args.out, out)       # a crash never leaves half a FIT.json
    except OSError as e:
        raise InputError(os_error_line(e, f"--out {args.out}")) from None
    if backups and not args.json:
        print(f"moved the old {args.out} to {backups[0]}")
    if args.json:
        json.dump(out, sys.stdout, indent=1)
        print()
    else:
        print(res.table())
        print(f"held-out tip RMSE {res.test['rmse'] * 1e3:.3f} mm (mean-offset-aligned "
              f"{res.test['aligned_rmse'] * 1e3:.3f} mm; physics alone {res.test_physics['rmse'] * 1e3:.3f} mm); "
              f"wrote {args.out}")
    return 0


def _warn(line: str) -> None:
    import logging
    logging.getLogger("tdcr.control.cli").warning("tdcr fit: %s", line)


def _degenerate(name, data):
    """Duplicate rows removed (said), still tendons named, data with nothing to fit refused: before the fit."""
    import numpy as np
    from tdcr.calib.tipdata import duplicate_rows, still_tendons
    n = len(data)
    dup = duplicate_rows(data)
    if len(dup):
        keep = np.setdiff1d(np.arange(n), dup)
        shown = ", ".join(str(i + 1) for i in dup[:5]) + (", ..." if len(dup) > 5 else "")
        if len(keep) < 2:
            raise InputError(f"{name}: all {n} samples are one and the same (q, tip): nothing to fit; expected "
                             "samples at different displacements")
        _warn(f"{name}: {len(dup)} of {n} samples repeat an earlier one exactly (samples {shown}, 1-based); "
              f"removed, fitting on the {len(keep)} distinct")
        data = data.subset(keep)
    still = still_tendons(data.q)
    if len(still) == data.n_tendons:
        raise InputError(f"{name}: no tendon ever moves (every sample at q = "
                         f"{', '.join(f'{1e3 * v:.3f}' for v in data.q[0])} mm): nothing to fit; expected "
                         "displacements that vary")
    for i in still:
        _warn(f"{name}: tendon {i} (column q{i}) never moves (every sample at {1e3 * data.q[0, i]:.3f} mm): "
              "what it does is not in the data, and its parameters are fitted from nothing")
    return data


def _not_copies(name, test, train):
    """Held-out samples that are exact copies of training samples are not scored as held out."""
    import numpy as np
    from tdcr.calib.tipdata import copies_of
    c = copies_of(test, train)
    if not len(c):
        return test
    if len(c) == len(test):
        raise InputError(f"{name}: every one of the {len(test)} held-out samples is a copy of a training sample: "
                         "nothing held out to score; expected held-out samples the fit has not seen")
    _warn(f"{name}: {len(c)} of {len(test)} held-out samples are copies of training samples; not scored as "
          f"held out (scoring {len(test) - len(c)})")
    return test.subset(np.setdiff1d(np.arange(len(test)), c))


def _check_fit_options(args) -> None:
    """Range checks of ``tdcr fit``'s numbers, before any file is read."""
    import math
    if args.holdout is not None and not 0 < args.holdout < 1:
        raise InputError(f"--holdout must be a fraction in (0, 1), got {args.holdout}")
    if args.seed < 0:
        raise InputError(f"--seed must be a whole number >= 0, got {args.seed}")
    if not (math.isfinite(args.f_scale_mm) and args.f_scale_mm > 0):
        raise InputError(f"--f-scale-mm must be a finite number > 0 (mm), got {args.f_scale_mm}")
    if args.starts < 1:
        raise InputError(f"--starts must be >= 1, got {args.starts}")


def _enough_samples(args, robot, spec, data, train, share=1.0) -> None:
    """A fit needs 3 residuals per free parameter at least: refuse a dataset or split that leaves fewer.

    ``share``: the fraction of the training samples the smallest fit sees (2/3 in the kinds' cross-validation).
    """
    from tdcr.calib.fit import n_free_parameters
    n_free = n_free_parameters(robot, spec)
    need = -(-int(math.ceil(n_free / share)) // 3)
    if len(train) < need:
        why = f"--holdout {args.holdout} leaves {len(train)}" if args.holdout and len(data) >= need else \
            f"{len(train)} distinct training samples"
        raise InputError(f"{args.data}: {why} of {len(data)} samples for {n_free} free parameters "
                         f"({', '.join(spec.free)}): need at least {need} (or --extensions none"
                         + (", or --kind inextensible|extensible" if share < 1 else "") + ")")


def res_start(res, start, train):
    """The nominal model with the fit's start base pose (so 'before' numbers are not just a frame offset)."""
    from tdcr.calib.fit import initial_base
    if any(f.startswith("base") for f in res.spec.free):
        return start.replace(kind=res.spec.kind, base=initial_base(start, train.q, train.tip, train.direction))
    return start


def _first_difference(a, b, where=""):
    """The dotted path of the first field where nested dicts/lists ``a`` and ``b`` differ, or None."""
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            d = _first_difference(a.get(k), b.get(k), f"{where}.{k}" if where else k)
            if d is not None:
                return d
        return None
    if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{where}[{i}]")
            if d is not None:
                return d
        return None
    if isinstance(a, float) and isinstance(b, float):
        return None if abs(a - b) <= 1e-12 * max(1.0, abs(a)) else where
    return None if a == b else where


def run_evaluate(args) -> int:
    """`tdcr evaluate`: score a FIT.json (hybrid or older physics-only) on data.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
        Exit status (0).
    """
    from tdcr.calib.recipe import evaluate_hybrid as evaluate
    from tdcr.calib.robot import load_robot
    from tdcr.control.outputs import check_input
    check_input(_split_spec(args.data)[1], args.data, expected="tip data file or recording folder")   # paths first
    robot = load_robot(args.robot)
    model = load_model(args.params)
    from tdcr.calib.robot import robot_to_dict
    diff = _first_difference(robot_to_dict(model.robot), robot_to_dict(robot))
    if diff is not None:
        raise InputError(f"{args.params} is a fit of robot {model.robot.name!r}, not of --robot {args.robot} "
                         f"({robot.name!r}): robot.{diff} differs")
    data = load_fit_data(args.data)
    if data.n_tendons != robot.n_tendons:
        raise InputError(f"{args.data}: {data.n_tendons} tendon columns, robot has {robot.n_tendons}")
    s = evaluate(model, data.q, data.tip, data.direction)
    if args.json:
        json.dump({"data": str(args.data), "params": str(args.params), **s}, sys.stdout, indent=1)
        print()
    else:
        mm = _mm(s)
        from tdcr.calib.hybrid import HybridModel
        hybrid = isinstance(model, HybridModel) and model.residual is not None
        print(f"{args.data}: {s['n']} samples, {model.kind} model" + (" + learned residual (hybrid)" if hybrid else ""))
        print(f"tip error (mm): rmse {mm['rmse']:.3f}  median {mm['median']:.3f}  p95 {mm['p95']:.3f}  "
              f"max {mm['max']:.3f}  mean-offset-aligned rmse {mm['aligned_rmse']:.3f}")
        if "coverage_2sigma" in s:
            print(f"errors within the predicted 2 sigma: {100 * s['coverage_2sigma']:.1f} % (95.4 % expected)")
    return 0


def add_fit(p: argparse.ArgumentParser):
    """``tdcr fit``'s options; returns its runner."""
    add_fit_arguments(p)
    add_scheduler_arguments(p, "default: local for several datasets, serial for one")

    def run(args):
        from tdcr.control.executor import check_scheduler
        if args.workers and not args.scheduler:
            args.scheduler = "local"   # --workers N alone means a LocalCluster of N
        check_scheduler(args.scheduler, args.workers)
        # a batch: several inputs, or one folder of datasets (a recording or session folder is one dataset)
        one = args.data[0].split(":", 1)[-1] if len(args.data) == 1 else None
        if one is None or args.scheduler or (Path(one).is_dir() and not is_recorded_dataset(one)):
            if args.test or args.json:
                raise InputError("--test and --json take one dataset; a batch writes one FIT.json "
                                         "per dataset into --out DIR")
            return run_fit_batch(args)
        args.data = args.data[0]
        return run_fit(args)
    return run


def add_evaluate(p: argparse.ArgumentParser):
    """``tdcr evaluate``'s options; returns its runner."""
    add_evaluate_arguments(p)
    return run_evaluate


FIT_SUFFIXES = (".csv", ".txt")
_PREFIXES = ("armlab", "opencr", "csv")


def _split_spec(spec: str) -> tuple[str, Path]:
    head, sep, rest = spec.partition(":")
    return (head, Path(rest)) if sep and head in _PREFIXES else ("", Path(spec))


def is_recorded_dataset(path) -> bool:
    """True for a folder ``tdcr fit`` reads as one dataset: a recording, or a session of recordings.

    Parameters
    ----------
    path : path

    Returns
    -------
    bool
    """
    p = Path(path)
    if not p.is_dir():
        return False
    return (p / "recording.json").is_file() or any((c / "recording.json").is_file() for c in p.iterdir() if c.is_dir())


def fit_inputs(data) -> list[str]:
    """Expand ``tdcr fit``'s inputs into datasets, one fit each.

    A recording or session folder is one dataset (its settled holds); any other
    folder stands for what it holds: its ``*.csv``/``*.txt`` files (a loader
    prefix such as ``opencr:DIR`` carries over to each) and its recording or
    session subfolders (a sweep's output: one fit per session).

    Parameters
    ----------
    data : sequence of str

    Returns
    -------
    list of str
        Dataset specs.
    """
    specs = []
    for d in data:
        prefix, p = _split_spec(d)
        if p.is_dir() and not is_recorded_dataset(p):
            files = sorted(f for f in p.iterdir() if f.is_file() and f.suffix.lower() in FIT_SUFFIXES)
            subs = [] if prefix else sorted(str(c) for c in p.iterdir() if is_recorded_dataset(c))
            if not files and not subs:
                raise InputError(f"{d}: a folder with no datasets ({'/'.join(FIT_SUFFIXES)} files, recordings "
                                 "or sessions)")
            specs += [f"{prefix}:{f}" if prefix else str(f) for f in files] + subs
        elif not p.exists():
            raise InputError(f"{d}: no such dataset file or folder")
        else:
            specs.append(d)
    return specs


def fit_one(ns: dict) -> dict:
    """One dataset's ``tdcr fit`` (the single-input command, unchanged); returns its FIT.json contents.

    Parameters
    ----------
    ns : dict
        The parsed options of ``tdcr fit`` with ``data`` one dataset and ``out`` its FIT.json.

    Returns
    -------
    dict
    """
    run_fit(argparse.Namespace(**ns))
    return json.loads(Path(ns["out"]).read_text(encoding="utf-8"))


def fit_jobs(args: argparse.Namespace) -> list[Job]:
    """One job per dataset of ``tdcr fit A B ... --out DIR``, writing ``DIR/<dataset stem>.json``.

    Parameters
    ----------
    args : argparse.Namespace
        ``tdcr fit``'s options; ``data`` a list of datasets or folders.

    Returns
    -------
    list of Job
    """
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise InputError(f"--out {out}: with several datasets --out is a folder (one FIT.json each), "
                         "and this is a file")
    specs = fit_inputs(args.data)
    targets = {s: out / (_split_spec(s)[1].stem + ".json") for s in specs}
    check_distinct_outputs(targets)
    from tdcr.control.outputs import claim_outputs
    claim_outputs(targets.values(), "--out", force=getattr(args, "force", False), backup=False)   # each fit backs up its own
    base = {k: v for k, v in vars(args).items() if not k.startswith("_") and k not in ("scheduler", "workers")}
    return [Job(s, ({**base, "data": s, "out": str(t), "json": False},)) for s, t in targets.items()]


def _fit_line(d) -> str:
    t = d.get("test") or {}
    return f"{(d.get('model') or {}).get('kind', '?')} backbone, held-out RMSE {t.get('rmse', float('nan')) * 1e3:.3f} mm"


def run_fit_batch(args: argparse.Namespace) -> int:
    """``tdcr fit A B ... --out DIR`` (or a folder): one fit per dataset; returns the exit code.

    Parameters
    ----------
    args : argparse.Namespace

    Returns
    -------
    int
    """
    jobs = fit_jobs(args)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    scheduler = args.scheduler or ("local" if len(jobs) > 1 else "serial")
    with Executor(scheduler, default_workers(scheduler, args.workers, len(jobs)), label="tdcr fit") as ex:
        # capture: each fit prints its table; the batch shows one line per dataset (the table is in its JSON)
        outcomes = list(ex.map(fit_one, jobs, capture=True, describe=_fit_line))
    return report_batch("tdcr fit", outcomes, debug=getattr(args, "debug", False))


COMMANDS = {"fit": ("fit calibrated model parameters to tip data (held-out evaluation by default)", add_fit),
            "evaluate": ("tip error of a fitted model on tip data (RMSE, median, p95, max in mm)", add_evaluate)}
