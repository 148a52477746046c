"""Output folders that never lose data (issue 13): checks, lock, refuse / force / resume, atomic replay and compare."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from tdcr.control.cli import main
from tdcr.control.exceptions import InputError
from tdcr.control.outputs import LOCK_NAME, FolderLock, Manifest, check_output_dir, check_output_file, content_hash, prepare_session_folder


def _err_line(capsys):
    err = capsys.readouterr().err.strip().splitlines()
    return err[-1] if err else ""


def test_a_non_empty_folder_is_refused_in_one_line_and_left_unchanged(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "report.json").write_text(json.dumps({"robot": "r", "seed": 3, "complete": True}))
    with pytest.raises(InputError, match=r"--out .*s: not empty \(a complete session of robot 'r', seed 3\)"):
        prepare_session_folder(out)
    assert sorted(p.name for p in out.iterdir()) == ["report.json"]      # no lock left behind


def test_force_moves_everything_aside_and_deletes_nothing(tmp_path):
    out = tmp_path / "s"
    (out / "closed_loop").mkdir(parents=True)
    (out / "closed_loop" / "track.csv").write_text("a\n1\n")
    (out / "fit.json").write_text("{}")
    lock, backup = prepare_session_folder(out, "force")
    try:
        assert backup.parent == tmp_path and backup.name.startswith("s.backup-")
        assert (backup / "closed_loop" / "track.csv").read_text() == "a\n1\n"
        assert (backup / "fit.json").read_text() == "{}"
        assert sorted(p.name for p in out.iterdir()) == [LOCK_NAME]
    finally:
        lock.release()
    assert list(out.iterdir()) == []


def test_resume_needs_a_manifest(tmp_path):
    out = tmp_path / "s"
    out.mkdir()
    (out / "x.txt").write_text("x")
    with pytest.raises(InputError, match="--resume needs manifest.json"):
        prepare_session_folder(out, "resume")


def test_a_second_writer_is_refused_and_a_dead_writers_lock_is_taken_over(tmp_path):
    with FolderLock(tmp_path) as lock:
        held = json.loads(lock.path.read_text())
        assert held["pid"] == os.getpid() and held["host"] == socket.gethostname()
        with pytest.raises(InputError, match=f"in use by another tdcr \\(pid {os.getpid()}"):
            FolderLock(tmp_path).acquire()
    assert not (tmp_path / LOCK_NAME).exists()
    # a lock left by a process that is gone: stale
    p = subprocess.Popen([sys.executable, "-c", "pass"])
    p.wait()
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": p.pid, "host": socket.gethostname()}))
    with FolderLock(tmp_path) as lock:
        assert json.loads(lock.path.read_text())["pid"] == os.getpid()
    # another host's lock cannot be judged: respected
    (tmp_path / LOCK_NAME).write_text(json.dumps({"pid": 1, "host": "elsewhere.example"}))
    with pytest.raises(InputError, match="on elsewhere.example"):
        FolderLock(tmp_path).acquire()


def test_two_sessions_into_one_folder_at_once_one_wins(tmp_path):
    """O_EXCL: of concurrent lockers exactly one gets the lock."""
    code = ("import sys; from tdcr.control.outputs import FolderLock\n"
            "sys.stdin.readline()\n"                                   # all start together
            "try:\n  l = FolderLock(sys.argv[1]).acquire(); print('got', flush=True); sys.stdin.read(); l.release()\n"
            "except ValueError: print('refused', flush=True)\n")
    procs = [subprocess.Popen([sys.executable, "-c", code, str(tmp_path)], stdin=subprocess.PIPE,
                              stdout=subprocess.PIPE, text=True) for _ in range(4)]
    time.sleep(3.0)              # interpreters started and waiting
    for p in procs:
        p.stdin.write("go\n")
        p.stdin.flush()
    outs = sorted(p.stdout.readline().strip() for p in procs)     # the winner holds the lock meanwhile
    for p in procs:
        p.stdin.close()
        p.wait()
    assert outs == ["got", "refused", "refused", "refused"]


def test_output_checks_name_the_option_and_the_problem(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(InputError, match="--out .*file: an existing file; expected a folder"):
        check_output_dir(f)
    link = tmp_path / "dangling"
    link.symlink_to(tmp_path / "nowhere")
    with pytest.raises(InputError, match="dangling symbolic link"):
        check_output_dir(link)
    with pytest.raises(InputError, match="dangling symbolic link"):
        check_output_file(link)
    with pytest.raises(InputError, match="a folder; expected a file name"):
        check_output_file(tmp_path)
    with pytest.raises(InputError, match="does not exist"):
        check_output_file(tmp_path / "no" / "fit.json")
    with pytest.raises(InputError, match="is a file, so the folder cannot be made"):
        check_output_dir(f / "sub")
    with pytest.raises(InputError, match=r"only .* MiB free .* need at least 1048576 MiB"):
        check_output_dir(tmp_path, min_free=2**40)


def _mount_tmpfs(path: Path, size: str, ro: bool = False) -> bool:
    path.mkdir(parents=True, exist_ok=True)
    opts = f"size={size}" + (",ro" if ro else "")
    return subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(path)], capture_output=True).returncode == 0


@pytest.fixture()
def small_fs(tmp_path):
    mnt = tmp_path / "mnt"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "64k"):
        pytest.skip("needs root to mount a tmpfs")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


@pytest.fixture()
def readonly_fs(tmp_path):
    mnt = tmp_path / "ro"
    if os.geteuid() != 0 or not _mount_tmpfs(mnt, "1m", ro=True):
        pytest.skip("needs root to mount a tmpfs")
    yield mnt
    subprocess.run(["umount", str(mnt)], check=False)


def test_a_full_filesystem_is_found_before_the_session_starts(small_fs, capsys):
    t0 = time.perf_counter()
    rc = main(["session", "--quick", "8", "--no-video", "--no-rerun", "--out", str(small_fs / "s")])
    line = _err_line(capsys)
    assert rc == 2 and line.startswith("tdcr session: error: --out "), line
    assert "MiB free" in line or "no space" in line
    assert time.perf_counter() - t0 < 10
    assert list(small_fs.iterdir()) == []


def test_a_read_only_filesystem_is_one_line(readonly_fs, capsys, tmp_path):
    rc = main(["session", "--quick", "8", "--no-video", "--no-rerun", "--out", str(readonly_fs / "s")])
    line = _err_line(capsys)
    assert rc == 2 and "read-only filesystem" in line, line
    data = tmp_path / "tips.csv"
    data.write_text("q0_m,q1_m,q2_m,x_m,y_m,z_m\n0,0,0,0,0,0.1\n")
    rc = main(["fit", str(data), "--robot", "mosqueda2018", "--out", str(readonly_fs / "fit.json")])
    line = _err_line(capsys)
    assert rc == 2 and line.startswith("tdcr fit: error: --out") and "read-only filesystem" in line, line


def test_content_hash_is_canonical():
    assert content_hash({"a": 1, "b": [1.0, 2]}) == content_hash({"b": [1.0, 2], "a": 1})
    assert content_hash({"a": 1}) != content_hash({"a": 2})


def test_manifest_reuses_a_step_only_while_its_key_and_files_match(tmp_path):
    m = Manifest(tmp_path)
    f = tmp_path / "fit.json"
    f.write_text("{}")
    m.record("fit", "k1", [f], {"x": 1.5})
    again = Manifest(tmp_path)
    assert again.reusable("fit", "k1") == {"x": 1.5}
    assert again.reusable("fit", "k2") is None          # other inputs
    f.write_text("{ }")
    assert again.reusable("fit", "k1") is None          # the file changed since


def test_the_session_refuses_its_own_folder_the_second_time(tmp_path, capsys):
    out = tmp_path / "s"
    out.mkdir()
    (out / "fit.json").write_text("{}")
    rc = main(["session", "--out", str(out), "--quick", "8", "--no-video", "--no-rerun"])
    line = _err_line(capsys)
    assert rc == 2 and "not empty" in line and "--resume" in line and "--force" in line, line
    assert sorted(p.name for p in out.iterdir()) == ["fit.json"]


def test_replay_and_compare_never_write_into_a_recording_or_session(tmp_path, capsys):
    rec = tmp_path / "rec"
    rec.mkdir()
    (rec / "recording.json").write_text('{"format_version": 1}')
    (rec / "track.csv").write_text("t\n")
    rc = main(["replay", str(rec), "--out", str(rec), "--no-rrd"])
    line = _err_line(capsys)
    assert rc == 2 and "--out" in line and "recording" in line, line
    sess = tmp_path / "sess"
    sess.mkdir()
    (sess / "report.json").write_text("{}")
    for out in (sess, rec, sess / "closed_loop"):
        rc = main(["compare", str(rec), "--out", str(out)])
        line = _err_line(capsys)
        assert rc == 2 and line.startswith("tdcr compare: error: --out"), line
    assert sorted(p.name for p in sess.iterdir()) == ["report.json"]
    assert sorted(p.name for p in rec.iterdir()) == ["recording.json", "track.csv"]
