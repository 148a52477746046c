"""Run management (issue 13): --config SESSION.toml, session.toml + command.txt, --resume by content hash, --serve.

One small real session (virtual rig, one camera at 5 fps, no video or rerun, open loop on the nominal model)
is made once; the tests repeat it from its own session.toml, resume it with more modes or other options,
and check what was reused against what the files say.
"""

from __future__ import annotations

import json
import shlex
import socket
from pathlib import Path

import pytest
from tdcr.control.cli import build_parser, main, resolved_session_args, session_options_from_args

# no task rounds: these tests are about the folder, not the calibration (CI time)
SMALL = ["--quick", "8", "--fps", "5", "--cameras", "1", "--no-video", "--no-rerun", "--task-rounds", "0", "--seed", "3"]


def _figures(folder: Path) -> dict:
    rep = json.loads((folder / "report.json").read_text())
    return {m: {k: s.get(k) for k in ("rmse_vision_m", "rmse_true_m", "max_true_m", "frames")}
            for m, s in rep["modes"].items()} | {"fit": rep["fit"]["held_out"]["rmse"]}


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    out = tmp_path_factory.mktemp("manage") / "s"
    assert main(["session", *SMALL, "--modes", "open_loop_nominal", "--out", str(out)]) == 0
    return out


@pytest.mark.slow
def test_the_resolved_configuration_and_the_command_are_written(session):
    cmd = (session / "command.txt").read_text().strip()
    assert shlex.split(cmd)[:2] == ["tdcr", "session"] and "--seed" in cmd
    text = (session / "session.toml").read_text()
    import tomllib
    cfg = tomllib.loads(text)
    assert cfg["seed"] == 3 and cfg["fps"] == 5.0 and cfg["cameras"] == 1 and cfg["no_video"] is True
    assert cfg["modes"] == ["open_loop_nominal"] and "out" not in cfg and "resume" not in cfg


@pytest.mark.slow
def test_repeating_from_session_toml_gives_the_same_figures(session, tmp_path):
    again = tmp_path / "again"
    assert main(["session", "--config", str(session / "session.toml"), "--out", str(again)]) == 0
    assert _figures(again) == _figures(session)
    # the same configuration resolves to the same options either way
    a = session_options_from_args(build_parser().parse_args(["session", "--config", str(session / "session.toml")]))
    b = session_options_from_args(build_parser().parse_args(["session", *SMALL, "--modes", "open_loop_nominal"]))
    assert a == b


def test_flags_override_the_file_and_every_option_is_a_key(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text('fps = 30\nseed = 7\ngain = {kp = 0.5}\nlose_tracking = [10, 2]\nno_rerun = true\n'
                   'connect = "rerun+http://127.0.0.1:9876/proxy"\nquick = 4\n')
    args = build_parser().parse_args(["session", "--config", str(cfg), "--seed", "9"])
    opts = session_options_from_args(args)
    assert opts.fps == 30.0 and opts.seed == 9 and opts.gains == (("kp", 0.5),)
    assert opts.faults.lost_tracking == (10.0, 2.0) and opts.rerun is False and opts.quick == 4
    r = resolved_session_args(args)
    assert r.connect == "rerun+http://127.0.0.1:9876/proxy"
    # every option of `tdcr session` has a key: write them all out, read them back, nothing changes
    from tdcr.control.cli.config import NOT_WRITTEN, to_toml
    actions = r._session_meta[0]
    dests = {a.dest for a in build_parser()._subparsers._group_actions[0].choices["session"]._actions
             if a.option_strings and a.dest not in ("help", "config", "debug", "log_file")}
    assert dests == set(actions)
    back = tmp_path / "back.toml"
    back.write_text(to_toml(r, actions))
    again = resolved_session_args(build_parser().parse_args(["session", "--config", str(back)]))
    for d in set(actions) - set(NOT_WRITTEN):
        assert getattr(again, d) == getattr(r, d) or (getattr(r, d) in (None, ()) and getattr(again, d) in (None, ())), d


@pytest.mark.slow
def test_resume_reuses_the_finished_steps_and_runs_only_the_rest(session, tmp_path):
    import shutil
    s = tmp_path / "s"
    shutil.copytree(session, s)
    fit_before = (s / "fit.json").read_bytes()
    track_before = (s / "open_loop_nominal" / "track.csv").read_bytes()
    assert main(["session", *SMALL, "--modes", "open_loop_nominal", "open_loop_calibrated", "--resume",
                 "--out", str(s)]) == 0
    rep = json.loads((s / "report.json").read_text())
    assert rep["complete"] is True
    assert rep["reused"] == ["cameras", "excitation", "fit", "open_loop_nominal", "task"]
    assert (s / "fit.json").read_bytes() == fit_before
    assert (s / "open_loop_nominal" / "track.csv").read_bytes() == track_before
    assert (s / "open_loop_calibrated" / "track.csv").is_file()
    assert _figures(s)["open_loop_nominal"] == _figures(session)["open_loop_nominal"]
    # the earlier report and plots were moved aside, not overwritten
    backups = sorted(tmp_path.glob("s.backup-*"))
    assert backups and (backups[0] / "report.json").is_file()
    # another seed: nothing can be reused, everything of before is moved aside and redone
    assert main(["session", *SMALL[:-1], "4", "--modes", "open_loop_nominal", "--resume", "--out", str(s)]) == 0
    rep = json.loads((s / "report.json").read_text())
    assert rep["reused"] == [] and rep["seed"] == 4
    assert any((b / "fit.json").is_file() and (b / "fit.json").read_bytes() == fit_before
               for b in tmp_path.glob("s.backup-*"))


@pytest.mark.slow
def test_a_changed_file_of_a_finished_step_is_not_reused(session, tmp_path):
    import shutil

    from tdcr.control.outputs import Manifest
    s = tmp_path / "s"
    shutil.copytree(session, s)
    m = Manifest(s)
    key = m.steps["fit"]["key"]
    assert m.reusable("fit", key) is not None
    (s / "fit.json").write_text((s / "fit.json").read_text().replace("1", "2", 1))
    assert m.reusable("fit", key) is None


def _listening(port: int) -> list[str]:
    """Local addresses of the TCP sockets listening on ``port`` (/proc/net/tcp and tcp6)."""
    out = []
    for name in ("tcp", "tcp6"):
        p = Path("/proc/net") / name
        if not p.exists():
            continue
        for line in p.read_text().splitlines()[1:]:
            f = line.split()
            addr, port_hex = f[1].rsplit(":", 1)
            if f[3] == "0A" and int(port_hex, 16) == port:      # LISTEN
                out.append(socket.inet_ntop(socket.AF_INET, bytes.fromhex(addr)[::-1]) if name == "tcp" else addr)
    return out


def test_serve_binds_127_0_0_1_and_says_where(tmp_path, capsys):
    from tdcr.calib.robot import load_robot
    from tdcr.control.viz import SessionViz
    with socket.socket() as sk:
        sk.bind(("127.0.0.1", 0))
        port = sk.getsockname()[1]
    viz = SessionViz(tmp_path / "s.rrd", load_robot("mosqueda2018"),
                     rerun_args={"serve": True, "serve_host": "127.0.0.1", "serve_port": port})
    try:
        err = capsys.readouterr().err
        assert f"rerun+http://127.0.0.1:{port}/proxy" in err and viz.serve_url in err
        assert _listening(port) == ["127.0.0.1"]
    finally:
        viz.close()


@pytest.mark.slow
def test_report_md_and_the_event_log_round_numbers_and_state_units(session):
    import re
    md = (session / "report.md").read_text()
    events = [m for _, m in json.loads((session / "report.json").read_text())["events"]]
    for text in [md, *events]:
        assert not re.search(r"\d\.\d{4,}", text), text        # no 1.4666666666666666
    assert re.search(r"reprojection \d+\.\d{3} px, focal error [+-]\d+\.\d{3} %", md)
    assert re.search(r"- length\[s0\]: \d+\.\d{3} \+- \d+\.\d{3} mm", md)
    assert any(re.fullmatch(r"open_loop_nominal: RMSE vision \d+\.\d{2} mm, true \d+\.\d{2} mm"
                            r"( \(reachability floor \d+\.\d{2} mm\))?", e) for e in events)


@pytest.mark.slow
def test_the_plan_and_the_step_lines_come_first_and_its_robot_time_is_what_the_runs_took(session):
    import re
    rep = json.loads((session / "report.json").read_text())
    msgs = [m for _, m in rep["events"]]
    steps = [m.split("]")[0] + "]" for m in msgs if re.match(r"\[\d/\d\] ", m)]
    assert steps == [f"[{k}/6]" for k in range(1, 7)]
    assert msgs[0].startswith("plan: 6 steps") and msgs[1].startswith("plan: robot time at most ")
    # the planned holds bound the frames the runs recorded (their holds end once the actuators settle), and
    # the report's robot time is those frames
    said = float(re.search(r"robot time at most (\d+) s", msgs[1]).group(1))
    fps = rep.get("fps") or json.loads((session / "excitation" / "recording.json").read_text())["fps"]
    runs = ("excitation", "open_loop_nominal")
    took = sum(len((session / run / "frames.csv").read_text().splitlines()) - 1 for run in runs) / fps
    assert took <= said + 0.5 + 2 / fps
    assert rep["robot_time_s"]["total"] == pytest.approx(took, abs=len(runs) / fps)
    # what ended early is what the recordings say: each run's last hold ended at its recorded end
    for run in runs:
        meta = json.loads((session / run / "recording.json").read_text())
        frames = len((session / run / "frames.csv").read_text().splitlines()) - 1
        assert meta["samples_end_s"] == pytest.approx(frames / fps, abs=1.5 / fps)
