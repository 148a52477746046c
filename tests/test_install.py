"""Installation: the tdcr namespace imports, the CLI answers, and our
tdcr.control never shadows python-control's `control`."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run(code, cwd):
    return subprocess.run([sys.executable, "-c", code], cwd=cwd, capture_output=True, text=True, check=True).stdout


def test_python_control_owns_import_control_from_anywhere(tmp_path):
    code = ("import control, tdcr.control, tdcr.calib, tdcr.tracking;"
            "print(hasattr(control, 'tf'), control.__name__, tdcr.control.__name__)")
    for cwd in (tmp_path, ROOT):  # the checkout's root has a folder named control/
        assert run(code, cwd).split() == ["True", "control", "tdcr.control"]


def test_no_bare_datasets_package_is_installed(tmp_path):
    code = "import importlib.util as u; s = u.find_spec('datasets'); print(s is None or 'site-packages' in str(s.origin))"
    assert run(code, tmp_path).strip() == "True"


def test_cli_lists_the_jobs(tmp_path):
    out = subprocess.run([sys.executable, "-m", "tdcr.control.cli", "--help"], cwd=tmp_path,
                         capture_output=True, text=True, check=True).stdout
    for job in ("session", "replay", "compare"):
        assert job in out
