"""The ``tdcr`` command line: every ``tdcr session`` flag reaches SessionOptions (STYLE item 10),
the help lists the jobs, user errors exit 2 with one line and no traceback.

Parsing is the real parser (``build_parser``) and the options are built by the
function the command runs (``session_options_from_args``); nothing is replaced.
"""

import dataclasses

import pytest
from tdcr.control.cli import build_parser, main, session_options_from_args, session_rerun_args
from tdcr.control.exceptions import InputError
from tdcr.control.session import MODES, Faults, SessionOptions


def _options(*flags):
    return session_options_from_args(build_parser().parse_args(["session", *flags]))


def test_no_flags_give_the_default_session():
    assert _options() == SessionOptions()


@pytest.mark.parametrize("flags, changes", [
    (["--seed", "7"], {"seed": 7}),
    (["--fps", "12.5"], {"fps": 12.5}),
    (["--cameras", "1"], {"n_cameras": 1}),
    (["--cameras", "3"], {"n_cameras": 3}),
    (["--trajectory", "circle"], {"trajectory": "circle"}),
    (["--trajectory", "my/path.csv"], {"trajectory": "my/path.csv"}),
    (["--controller", "broyden"], {"controller": "broyden"}),
    (["--controller", "resolved_rate"], {"controller": "resolved_rate"}),
    (["--kind", "inextensible"], {"kind": "inextensible"}),
    (["--kind", "extensible"], {"kind": "extensible"}),
    (["--strict"], {"strict": True}),
    (["--modes", "closed_loop", "open_loop_nominal"], {"modes": ("closed_loop", "open_loop_nominal")}),
    (["--quick"], {"quick": 4}),
    (["--quick", "8"], {"quick": 8}),
    (["--codec", "mp4v"], {"codec": "mp4v"}),
    (["--no-video"], {"video": False}),
    (["--video-runs", "all"], {"video_runs": "all"}),
    (["--no-rerun"], {"rerun": False}),
    (["--lose-tracking", "20", "1.5"], {"faults": Faults(lost_tracking=(20.0, 1.5))}),
    (["--stall", "2", "30"], {"faults": Faults(stall=(2, 30.0))}),
    (["--lose-tracking", "5", "4", "--stall", "0", "9.5"], {"faults": Faults(lost_tracking=(5.0, 4.0), stall=(0, 9.5))}),
])
def test_each_session_flag_lands_in_its_field_and_only_there(flags, changes):
    got = _options(*flags)
    assert got == dataclasses.replace(SessionOptions(), **changes)
    for name, value in changes.items():
        assert getattr(got, name) == value and type(getattr(got, name)) is type(value)


def test_rerun_sinks_reach_run_sessions_rerun_args():
    p = build_parser()
    assert session_rerun_args(p.parse_args(["session"])) == {"spawn": False, "connect": None, "serve": False}
    assert session_rerun_args(p.parse_args(["session", "--spawn", "--serve", "--connect"])) == {
        "spawn": True, "connect": True, "serve": True, "serve_host": "127.0.0.1", "keep_serving": False}
    assert session_rerun_args(p.parse_args(["session", "--connect", "rerun+http://127.0.0.1:9876/proxy"]))[
        "connect"] == "rerun+http://127.0.0.1:9876/proxy"


def test_an_impossible_option_is_refused_when_the_options_are_built():
    with pytest.raises(InputError, match="unknown mode 'closed'"):
        _options("--modes", "closed")
    with pytest.raises(InputError, match=r"--fps must be in \(0, 240\] Hz"):
        _options("--fps", "0")


def test_help_lists_every_job(capsys):
    with pytest.raises(SystemExit) as e:
        main(["--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    listed = out[out.index("COMMAND"):]
    for job in ("session", "replay", "compare", "fit", "evaluate", "model"):
        assert f"    {job} " in listed or f"    {job}\n" in listed, job


def _one_line_error(capsys, argv, *, exits_via_argparse=False):
    if exits_via_argparse:
        with pytest.raises(SystemExit) as e:
            main(argv)
        code = e.value.code
    else:
        code = main(argv)
    err = capsys.readouterr().err
    assert code == 2
    assert "Traceback" not in err
    lines = [l for l in err.splitlines() if l.startswith("tdcr")]
    assert len(lines) == 1, err
    return lines[0]


def test_user_errors_exit_2_with_one_line(capsys, tmp_path):
    line = _one_line_error(capsys, ["session", "--cameras", "5"], exits_via_argparse=True)
    assert "--cameras" in line and "5" in line
    line = _one_line_error(capsys, ["compare", str(tmp_path / "nonexistent")])
    assert line == f"tdcr compare: error: {tmp_path / 'nonexistent'}: no such session or recording folder"
    out = tmp_path / "never"
    line = _one_line_error(capsys, ["session", "--out", str(out), "--modes", "closed"])
    assert line.startswith("tdcr session: error: unknown mode 'closed'")
    assert not out.exists()                         # refused before anything ran
    line = _one_line_error(capsys, ["session", "--out", str(out), "--rig", "hardware"])
    assert line == "tdcr session: error: --rig hardware needs --rig-config RIG.toml"
    assert not out.exists()


def test_modes_default_to_all_three():
    assert _options().modes == MODES == ("open_loop_nominal", "open_loop_calibrated", "closed_loop")


def test_a_stall_on_a_tendon_the_robot_does_not_have_is_refused_before_the_session_runs(capsys, tmp_path):
    """Regression: ``--stall 5 10`` on a 3-tendon robot ran cameras, excitation and fit, then died with an
    IndexError in the closed-loop worker; ``--stall 1.7 10`` silently jammed tendon 1."""
    out = tmp_path / "never"
    line = _one_line_error(capsys, ["session", "--out", str(out), "--stall", "3", "10"])
    assert line == "tdcr session: error: --stall TENDON must be a tendon index 0..2 of robot 'mosqueda2018', got 3"
    line = _one_line_error(capsys, ["session", "--out", str(out), "--stall", "1.7", "10"])
    assert line == "tdcr session: error: --stall TENDON must be a whole tendon index, got 1.7"
    assert not out.exists()
