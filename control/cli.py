"""The ``tdcr`` command line: one subcommand per job.

Each subcommand's options reach the code that uses them (tests/test_cli.py
proves it). User errors (bad files, bad options) print one line naming the file
and field and exit with code 2; ``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import sys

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
