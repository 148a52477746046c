"""The ``tdcr`` command line: one subcommand per job.

Each subcommand's options reach the code that uses them (tests/test_cli.py
proves it). User errors (bad files, bad options) print one line naming the file
and field and exit with code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

# Our matrices are small (3x3 to a few thousand x 3): a multi-threaded BLAS only
# spins on the second core, which the video decoder thread of `tdcr replay`
# needs (measured: replay 0.97 of decode-only throughput with one BLAS thread,
# 0.67 with the default). Must be set before numpy loads OpenBLAS.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

from tdcr.control.exceptions import InputError as _ControlInputError
from tdcr.tracking.exceptions import InputError as _TrackingInputError

USER_ERRORS = (_ControlInputError, _TrackingInputError, FileNotFoundError)

COMMANDS: dict[str, tuple[str, callable]] = {}


def command(name: str, help: str):
    """Register ``fn(subparser) -> runner`` as a subcommand."""
    def deco(fn):
        COMMANDS[name] = (help, fn)
        return fn
    return deco


@command("model", "evaluate the constant-curvature model of a robot (tip from tendon displacements)")
def _model(p: argparse.ArgumentParser):
    p.add_argument("--robot", default="mosqueda2018", help="robot TOML file or built-in name")
    p.add_argument("--q-mm", type=float, nargs="+", metavar="Q",
                   help="tendon displacements in mm (positive = pulled); default: the seed's test bend")

    def run(args):
        from tdcr.control.model_cmd import run_model
        return run_model(args.robot, args.q_mm)
    return run


@command("replay", "track the markers of a video or recording folder: DIR/track.csv and DIR/replay.rrd")
def _replay(p: argparse.ArgumentParser):
    p.add_argument("source", metavar="VIDEO", help="a video file, or a recording folder (with recording.json)")
    p.add_argument("--camera", metavar="CAMERA.yaml", help="OpenCV FileStorage camera file with base2camera "
                   "(plain videos only)")
    p.add_argument("--robot", metavar="ROBOT.toml", help="robot file or built-in name, for marker colours "
                   "(plain videos only)")
    p.add_argument("--out", metavar="DIR", help="output folder (default: the recording folder, or VIDEO_replay)")
    p.add_argument("--frames-csv", metavar="CSV", help="per-frame timestamps (frame,t_s) for a plain video")
    p.add_argument("--max-frames", type=int, metavar="N", help="stop after N frames")
    p.add_argument("--image-every", type=int, default=10, metavar="N",
                   help="log every N-th camera frame to the .rrd (0: none; default 10)")
    p.add_argument("--no-rrd", action="store_true", help="do not write the rerun file")
    p.add_argument("--sigma-px", type=float, default=0.05, help="centroid noise of a clean detection (px)")
    p.add_argument("--plane-std-mm", type=float, default=2.0,
                   help="how far the markers may be off their plane, 1 sigma (mm; default 2)")

    def run(args):
        from tdcr.control.replay import replay_source
        src = Path(args.source)
        if src.is_dir() and (args.camera or args.robot or args.frames_csv):
            print("tdcr replay: a recording folder brings its own camera, robot and timestamps; "
                  "--camera/--robot/--frames-csv are ignored", file=sys.stderr)
        kw = dict(rrd=not args.no_rrd, image_every=args.image_every, max_frames=args.max_frames,
                  sigma_px=args.sigma_px, plane_std=args.plane_std_mm * 1e-3)
        if not src.is_dir():
            kw["frames_csv"] = args.frames_csv
        r = replay_source(args.source, camera=args.camera, robot=args.robot, out=args.out, **kw)
        print(f"{r.n_frames} frames in {r.seconds:.1f} s ({r.n_frames / max(r.seconds, 1e-9):.0f} frames/s): "
              f"tip accepted in {r.n_accepted}, coasting in {r.n_coasting}, lost in {r.n_lost}")
        print(f"wrote {r.track_csv}" + (f" and {r.rrd}" if r.rrd else ""))
        return 0
    return run


# --- calibration (issue 5): tdcr fit / tdcr evaluate, see control/fit_cmd.py
@command("fit", "fit calibrated model parameters to tip data (held-out evaluation by default)")
def _fit(p: argparse.ArgumentParser):
    from tdcr.control.fit_cmd import add_fit_arguments, run_fit
    add_fit_arguments(p)
    return run_fit


@command("evaluate", "tip error of a fitted model on tip data (RMSE, median, p95, max in mm)")
def _evaluate(p: argparse.ArgumentParser):
    from tdcr.control.fit_cmd import add_evaluate_arguments, run_evaluate
    add_evaluate_arguments(p)
    return run_evaluate


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="tdcr",
        description="Vision-based calibration and closed-loop control of tendon-driven continuum robots.\n"
                    "Jobs: `tdcr session` runs a calibration session, `tdcr replay` tracks a recorded video, "
                    "`tdcr compare` tabulates open- and closed-loop RMSE.",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help="show tracebacks for user errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (help_, fn) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(_run=fn(sp))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except USER_ERRORS as e:
        if args.debug:
            raise
        print(f"tdcr {args.command}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"tdcr {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
