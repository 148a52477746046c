"""Hardware rig control loop: compute latency of one tick with the phidget22 fake.

One tick = read 3 encoders, watchdog checks, P loop, write 3 duty cycles
(``HardwareRig.tick``), timed in the rig's own control thread at 100 Hz while
the caller commands a moving target at 50 Hz, as in a session. The fake's API
calls are cheap Python; the real library's are USB round trips, so on the rig
the figure is a lower bound of the tick time, and what it bounds is our share.

Baseline: the target, p99 <= 5 ms (half the 10 ms loop period); ratio =
value / target. A third row gives the p99 of the loop's period (10 ms
nominal), i.e. how fixed the fixed rate is on this machine.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np
from tdcr.calib import builtin_robot
from tdcr.control.rigs.hardware import HardwareRig, hardware_config_from_dict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from tdcr.control.rigs.hardware import fake_phidget22 as fake  # noqa: E402

TARGET_MS = 5.0


def _run(seconds: float):
    bench = fake.FakeBench()
    serials = (1, 2, 3)
    for s in serials:
        bench.add_board(s, x0=0.075, counts_per_m=200_000.0)
    cfg = hardware_config_from_dict({
        "attach_timeout_s": 0.5, "homing": {"method": "none"},
        "actuators": [{"name": f"t{s}", "motor": {"serial": s}, "encoder": {"serial": s}, "counts_per_m": 200_000.0,
                       "q_min_m": -0.07, "q_max_m": 0.07} for s in serials]})
    robot = builtin_robot()
    try:
        with HardwareRig(robot, cfg, api=bench.api) as rig:
            rig.start()
            t0 = time.monotonic()
            while (t := time.monotonic() - t0) < seconds:
                phase = 2 * np.pi * 0.5 * t + np.array([0.0, 2.1, 4.2])
                rig.command(t, 0.003 * np.sin(phase))
                rig.read()
                time.sleep(0.02)
            ticks = np.array(rig.stats["tick_s"]) * 1e3
            periods = np.diff(rig.stats["tick_start_s"]) * 1e3
    finally:
        bench.shutdown()
    return ticks, periods


def rows(quick: bool = False) -> list[dict]:
    ticks, periods = _run(1.0 if quick else 5.0)
    p50, p99 = np.percentile(ticks, [50, 99])
    n = len(ticks)
    return [
        {"figure": f"hardware loop tick latency p50, fake, 3 actuators ({n} ticks)", "value": float(p50),
         "unit": "ms", "baseline": TARGET_MS, "ratio": float(p50) / TARGET_MS},
        {"figure": f"hardware loop tick latency p99, fake, 3 actuators (target <= {TARGET_MS:g} ms)",
         "value": float(p99), "unit": "ms", "baseline": TARGET_MS, "ratio": float(p99) / TARGET_MS},
        {"figure": "hardware loop period p99 (100 Hz: 10 ms nominal)", "value": float(np.percentile(periods, 99)),
         "unit": "ms", "baseline": 10.0, "ratio": float(np.percentile(periods, 99)) / 10.0},
    ]


if __name__ == "__main__":
    for r in rows("--quick" in sys.argv):
        print(r)
