"""The two virtual plants side by side: the rod (tdcr.control.sim.rod) against the spring backbone.

Rows, per plant (seed 0, the seed's trajectory driven open loop through the
virtual rig at 15 fps, no rendering; one core):

- the rig: simulated s per wall s (target: > 1, real time at 15 fps);
- the plant's step per frame on the rig's true displacements, warm-started as
  the rig does it: mean and 99th percentile ms, Newton iterations, over all
  frames and over the frames where the actuators move (the seed's samples are
  held 2 s, so most frames repeat the last equilibrium);
- the same equilibria solved cold from the straight robot (nothing carried over):
  ms and iterations, the baseline of the warm start.

The spring plant is the baseline of the rod's rows (ratio = rod / spring for
times). Run: ``python benchmarks/bench_plants.py [--quick]``.
"""

from __future__ import annotations

import logging
import time

import numpy as np
from tdcr.calib.robot import builtin_robot
from tdcr.control.rigs.virtual import VirtualRig, run_open_loop
from tdcr.control.sim.plant import Plant, draw_true_params
from tdcr.control.sim.rod import rod_plant
from tdcr.control.trajectories import seed_bend

FPS = 15.0


def _rig_rate(robot, plant, traj, duration):
    """Simulated s per wall s of the rig with ``plant``, and the true displacements it produced."""
    rig = VirtualRig(robot, seed=0, fps=FPS, plant=plant)
    t0 = time.perf_counter()
    samples = run_open_loop(rig, traj, duration=duration)
    wall = time.perf_counter() - t0
    return samples[-1].t_s / wall, np.array([s.truth["q_true"] for s in samples]), rig


def _warm(plant, qs):
    times, its = [], []
    for q in qs:
        t0 = time.perf_counter()
        st = plant.step(q)
        times.append(time.perf_counter() - t0)
        its.append(st.iterations)
    return 1e3 * np.array(times), np.array(its), plant


def _cold_spring(plant, Ls):
    cold = Plant(plant.robot, plant.params.__class__(**{**plant.params.__dict__, "friction_on": False}))
    zero, rest_h = np.zeros_like(cold.beta), cold.params.section_lengths
    times, its = [], []
    for L in Ls:
        cold._Hg_at = None               # nothing carried over from the previous solve
        t0 = time.perf_counter()
        its.append(cold.solve(L, beta0=zero, h0=rest_h).iterations)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.array(times), np.array(its)


def _cold_rod(plant, Ls):
    zero = np.zeros_like(plant.beta)
    times, its = [], []
    for L in Ls:
        t0 = time.perf_counter()
        its.append(plant.solve(L, beta0=zero).iterations)
        times.append(time.perf_counter() - t0)
    return 1e3 * np.array(times), np.array(its)


def rows(quick: bool = False) -> list[dict]:
    """The benchmark's figures, one dict per row (figure, value, unit, baseline, ratio)."""
    robot = builtin_robot()
    traj = seed_bend(robot)
    duration = 40.0 if quick else traj.duration
    logging.getLogger("tdcr.control.sim.actuators").setLevel(logging.ERROR)   # held samples clamp speed
    out = {}
    for name, make in (("spring", lambda: None), ("rod", lambda: rod_plant(robot, FPS, 0))):
        rate, qs, rig = _rig_rate(robot, make(), traj, duration)
        fresh = Plant(robot, draw_true_params(robot, np.random.default_rng(0))) if name == "spring" \
            else rod_plant(robot, FPS, 0)
        ms, its, plant = _warm(fresh, qs)
        Ls = [plant.free_lengths(q) for q in qs[:: 10]]
        cms, cits = (_cold_spring if name == "spring" else _cold_rod)(plant, Ls)
        moving = np.r_[True, np.any(np.abs(np.diff(qs, axis=0)) > 1e-9, axis=1)]
        out[name] = {"rate": rate, "ms": ms, "its": its, "cms": cms, "cits": cits, "moving": moving,
                     "stalls": rig.actuators.clamp_counts["stall"], "unconverged": plant.n_unconverged}
    table = []
    for name in ("spring", "rod"):
        o, base = out[name], out["spring"]

        def row(figure, value, unit, ref, o=o, name=name):
            ratio = None if name == "spring" or ref is None else value / ref
            table.append({"figure": f"{name}: {figure}", "value": value, "unit": unit,
                          "baseline": None if name == "spring" else ref, "ratio": ratio})

        row("rig, seed trajectory, 15 fps, no rendering", o["rate"], "sim s / wall s", base["rate"])
        row("plant step, warm, mean", float(o["ms"].mean()), "ms", float(base["ms"].mean()))
        row("plant step, warm, p99", float(np.percentile(o["ms"], 99)), "ms", float(np.percentile(base["ms"], 99)))
        mv, bmv = o["moving"], base["moving"]
        row("plant step, warm, frames where the actuators move", float(o["ms"][mv].mean()), "ms",
            float(base["ms"][bmv].mean()))
        row("plant step, cold from straight, mean", float(o["cms"].mean()), "ms", float(base["cms"].mean()))
        row("Newton iterations, warm", float(o["its"].mean()), "iterations", float(base["its"].mean()))
        row("Newton iterations, warm, frames where the actuators move", float(o["its"][mv].mean()), "iterations",
            float(base["its"][bmv].mean()))
        row("Newton iterations, cold", float(o["cits"].mean()), "iterations", float(base["cits"].mean()))
        row("unconverged steps", float(o["unconverged"]), "steps", None)
        row("actuator stall steps in the rig run", float(o["stalls"]), "steps", None)
    return table


if __name__ == "__main__":
    import sys
    for r in rows(quick="--quick" in sys.argv):
        ratio = "" if r["ratio"] is None else f"{r['ratio']:.3g}"
        base = "" if r["baseline"] is None else f"{r['baseline']:.4g}"
        print(f"{r['figure']:<60} {r['value']:10.4g} {r['unit']:<16} baseline {base:<10} ratio {ratio}")
