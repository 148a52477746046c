"""Virtual rig speed: simulated seconds per wall second, and the plant's step cost.

Rows (one core, no rendering; render and encode rows are the camera's):

- the default virtual rig (seed 0, 30 fps, plant + actuators + recording
  writer to a temporary folder) running the seed's trajectory: simulated s per
  wall s (target >= 5x real time on the 2-core CI machine; baseline: real time);
- the plant's equilibrium solve per frame, warm-started from the previous frame
  (what the rig does) against the same solves cold-started from the straight
  robot (baseline), in ms and in Newton iterations.
"""

from __future__ import annotations

import logging
import tempfile
import time
from pathlib import Path

import numpy as np
from tdcr.calib.robot import builtin_robot
from tdcr.control.recording import RecordingWriter
from tdcr.control.rigs.virtual import VirtualRig, run_open_loop
from tdcr.control.sim.plant import Plant
from tdcr.control.trajectories import seed_bend


def rows(quick: bool = False) -> list[dict]:
    robot = builtin_robot()
    traj = seed_bend(robot)
    duration = 30.0 if quick else traj.duration
    rig = VirtualRig(robot, seed=0, fps=30.0)
    # held samples make the actuators ramp at their speed limit once a sample; those
    # (expected) speed-clamp warnings would flood the benchmark table's terminal
    act_log = logging.getLogger("tdcr.control.sim.actuators")
    level = act_log.level
    act_log.setLevel(logging.ERROR)
    with tempfile.TemporaryDirectory() as tmp:
        w = RecordingWriter(tmp, rig.meta(), robot.n_tendons, [m.name for m in robot.markers], truth=True)
        t0 = time.perf_counter()
        samples = run_open_loop(rig, traj, w, duration=duration)
        wall = time.perf_counter() - t0
        w.close()
    sim = samples[-1].t_s
    rate = sim / wall

    # the default rig whole: one rendered 1280x720 camera at 30 fps, recorded (truth, CSVs, JPEG video
    # encoded in the writer's thread), against the same rig without rendering above
    from tdcr.control.sim.render import SceneRenderer
    from tdcr.tracking.camera import default_camera
    from tdcr.tracking.video import CODECS, DEFAULT_CODEC, VideoWriter
    cam = default_camera(robot)
    rig_r = VirtualRig(robot, seed=0, fps=30.0, renderer=SceneRenderer(cam, robot, seed=0).render, camera=cam)
    dur_r = 10.0 if quick else 30.0
    with tempfile.TemporaryDirectory() as tmp:
        video = VideoWriter(Path(tmp) / ("video" + CODECS[DEFAULT_CODEC][1]), 30.0, cam.size, DEFAULT_CODEC,
                            threaded=True)
        w = RecordingWriter(tmp, rig_r.meta(), robot.n_tendons, [m.name for m in robot.markers], truth=True,
                            video_writer=video)
        t0 = time.perf_counter()
        samples_r = run_open_loop(rig_r, traj, w, duration=dur_r)
        w.close()
        wall_r = time.perf_counter() - t0
    act_log.setLevel(level)
    rate_r = samples_r[-1].t_s / wall_r

    # plant alone on the true displacements the rig produced, warm vs cold
    q_true = np.array([s.truth["q_true"] for s in samples])
    pick = q_true[:: 3 if quick else 1][: 900 if quick else 3000]
    plant = Plant(robot, rig.params)
    warm_t, warm_it, Ls = 0.0, [], []
    for q in pick:
        t0 = time.perf_counter()
        st = plant.step(q)
        warm_t += time.perf_counter() - t0
        warm_it.append(st.iterations)
        Ls.append(st.free_lengths)
    cold = Plant(robot, rig.params.__class__(**{**rig.params.__dict__, "friction_on": False}))
    # cold starts without friction (a cold solve has no friction history); warm without friction for a like-for-like ratio
    warm_nf = Plant(robot, cold.params)
    wnf_t, wnf_it = 0.0, []
    for q in pick:
        t0 = time.perf_counter()
        wnf_it.append(warm_nf.step(q).iterations)
        wnf_t += time.perf_counter() - t0
    zero = np.zeros_like(cold.beta)
    rest_h = cold.params.section_lengths        # the straight robot at its rest length
    sub = Ls[:: 10]
    cold_t, cold_it = 0.0, []
    for L in sub:
        cold._Hg_at = None            # nothing carried over from the previous solve
        t0 = time.perf_counter()
        st = cold.solve(L, beta0=zero, h0=rest_h)
        cold_t += time.perf_counter() - t0
        cold_it.append(st.iterations)
    n = len(pick)
    warm_ms, wnf_ms, cold_ms = 1e3 * warm_t / n, 1e3 * wnf_t / n, 1e3 * cold_t / len(sub)
    return [
        {"figure": "default rig: 1 camera 1280x720 at 30 fps rendered and recorded (target >= 5x real time)",
         "value": rate_r, "unit": "sim s / wall s", "baseline": 5.0, "ratio": rate_r / 5.0},
        {"figure": "virtual rig, seed trajectory, 30 fps, no rendering (target >= 5x real time)",
         "value": rate, "unit": "sim s / wall s", "baseline": 1.0, "ratio": rate},
        {"figure": "plant step per frame, warm start, gravity + friction", "value": warm_ms, "unit": "ms",
         "baseline": None, "ratio": None},
        {"figure": "plant step per frame without friction: warm start vs cold (baseline)", "value": wnf_ms,
         "unit": "ms", "baseline": cold_ms, "ratio": cold_ms / wnf_ms},
        {"figure": "plant Newton iterations per step: warm vs cold (baseline)", "value": float(np.mean(wnf_it)),
         "unit": "iterations", "baseline": float(np.mean(cold_it)), "ratio": float(np.mean(cold_it) / np.mean(wnf_it))},
    ]


if __name__ == "__main__":
    import sys
    for r in rows(quick="--quick" in sys.argv):
        print(f"{r['figure']:<80} {r['value']:10.4g} {r['unit']:<14} baseline {r['baseline']}  ratio {r['ratio']}")
