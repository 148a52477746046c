"""A whole ``tdcr session --rig hardware`` in hardware-in-the-loop simulation (docs/hardware_rig.sim.toml).

The hardware rig's own code (channels, homing to the end stops, the 100 Hz
position loop, watchdog, camera pacing) runs against the phidget22 fake,
whose actuators move the virtual spring plant; the camera is rendered. Real
time: a ``--quick 8`` session takes about two minutes.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from tdcr.calib import builtin_robot
from tdcr.control.cli import main
from tdcr.control.rigs import RigOptions, open_rig

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "docs" / "hardware_rig.sim.toml"


def test_the_simulated_rig_homes_and_moves_its_plant_with_its_encoders():
    """Homing ends at q = 0 on every axis; a command moves the plant by what the encoders read.

    The bench is the registered hardware-sim rig; ``--rig hardware`` with a rig file that has a
    [simulation] table opens the same.
    """
    robot = builtin_robot()
    for name in ("hardware-sim", "hardware"):
        with open_rig(name, robot, RigOptions(config=SIM)) as rig:
            assert rig.kind == "hardware" and rig._camera_src is not None
    with open_rig("hardware-sim", robot, RigOptions(config=SIM)) as rig:
        assert rig.kind == "hardware" and not rig.has_truth and not rig.parallel
        rig.start()
        s0 = rig.read()
        np.testing.assert_allclose(s0.q_enc, 0.0, atol=2e-4)       # homed, then moved to zero (deadband 0.1 mm)
        q = np.array([0.004, -0.002, -0.002])
        for _ in range(30):                                          # 2 s at 15 fps: 4 mm at 5.7 mm/s
            rig.command(0.0, q)
            s = rig.read()
        np.testing.assert_allclose(s.q_enc, q, atol=2e-4)
        # the plant sits where the rods are (home_q + travel), so the rendered frame shows the bend
        bench = rig._camera_src.bench
        np.testing.assert_allclose(bench.q_true(), s.q_enc, atol=3e-4)
        assert s.frame is not None and s.frame.shape == (720, 1280, 3)
        lo, hi = rig.limits()
        np.testing.assert_allclose(lo, -0.070) and np.testing.assert_allclose(hi, 0.070)


def test_the_dry_run_of_the_simulated_rig_checks_and_moves_nothing(tmp_path, capsys):
    out = tmp_path / "never"
    assert main(["session", "--rig", "hardware", "--rig-config", str(SIM), "--dry-run", "--quick", "8",
                 "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "dry run: ready" in text and "camera 0: 1280x720" in text
    assert not out.exists()


@pytest.mark.slow
def test_a_quick_hardware_session_closes_the_loop_in_simulation(tmp_path):
    out = tmp_path / "hil"
    # the rig file with the watchdog's encoder and command timeouts at 2 s: the simulated boards are threads
    # of this process and, on a loaded machine, may be starved past the hardware's 0.5 s (the watchdog itself
    # is tested in tests/test_hardware.py); everything else as docs/hardware_rig.sim.toml says
    text = SIM.read_text(encoding="utf-8")
    for old, new in (("encoder_timeout_s = 0.5", "encoder_timeout_s = 2.0"),
                     ("command_timeout_s = 1.0", "command_timeout_s = 2.0"),
                     ('calibration_file = "hardware_sim/', f'calibration_file = "{SIM.parent.as_posix()}/hardware_sim/')):
        assert old in text
        text = text.replace(old, new)
    rig_file = tmp_path / "rig.toml"
    rig_file.write_text(text, encoding="utf-8")
    # no task rounds and one test run: each is the same run loop again, at a minute of real time; the
    # excitation, the fit and the closed loop are the hardware rig's whole path
    rc = main(["session", "--rig", "hardware", "--rig-config", str(rig_file), "--quick", "8", "--out", str(out),
               "--no-rerun", "--no-video", "--task-rounds", "0", "--modes", "closed_loop"])
    report = json.loads((out / "report.json").read_text())
    assert report["rig"] == "hardware" and "true_params" not in report
    closed = report["modes"]["closed_loop"]
    assert rc == 0 and closed["fault"] is None
    assert closed["rmse_vision_m"] <= 1.0e-3
    meta = json.loads((out / "closed_loop" / "recording.json").read_text())
    assert meta["rig"] == "hardware" and meta["complete"] is True
