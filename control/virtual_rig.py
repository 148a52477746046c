"""The virtual rig: plant + actuators (+ an injected camera renderer), in simulated time.

The embedded default rig (DESIGN.md "The virtual rig"). Each :meth:`VirtualRig.read`
advances simulated time to the next frame (frame i at t = i / fps), steps the
actuators to that time, solves the plant's equilibrium for the true tendon
displacements and, if a renderer was given, draws the camera image. Physics runs
at the frame rate: the plant is quasi-static (no dynamics to resolve) and the
actuators move at most 5.7 mm/s, 0.19 mm a frame at 30 fps, so the warm-started
Newton solve needs 2-3 iterations; the actuator loop is integrated exactly
between frames, so its own rate does not depend on the frame rate.

Deterministic: everything random is drawn from ``np.random.default_rng(seed)``
at construction (true parameters); the physics has no randomness.
"""

from __future__ import annotations

import math
from typing import Callable

import numpy as np

from tdcr.calib.robot import Robot, robot_to_dict

from .actuators import ActuatorParams, Actuators
from .exceptions import InputError
from .plant import Plant, PlantParams, draw_true_params
from .rig import Rig, RigSample

__all__ = ["VirtualRig", "Renderer", "run_open_loop", "camera_to_dict"]

# render(marker_positions_base, backbone_base (k, 4, 4), t_s) -> BGR image or (image, truth_px, occluded)
Renderer = Callable[[dict, np.ndarray, float], np.ndarray]


class VirtualRig(Rig):
    """Simulated rig.

    Parameters
    ----------
    robot : Robot
        The nominal robot.
    seed : int
        Seed of the true parameters' draw.
    fps : float
        Frame (and physics) rate (Hz).
    plant_params : PlantParams, optional
        True parameters; default ``draw_true_params(robot, default_rng(seed))``.
    actuator_params : ActuatorParams, optional
        Default ``ActuatorParams.from_robot(robot)``.
    renderer : callable, optional
        ``render(marker_positions_base, backbone_base, t_s) -> image`` or
        ``-> (image, truth_px, occluded)`` (SceneRenderer.render; the two dicts go
        into the sample's truth as ``pixels`` and ``occluded``); None: no images.
        ``backbone_base`` has :attr:`render_samples` frames per section, disks
        at every ``render_samples``-th (57 frames for 7 sections).
    camera : object, optional
        The camera model the renderer uses (exposed as :attr:`camera`).
    """

    kind = "virtual"

    def __init__(self, robot: Robot, seed: int = 0, fps: float = 30.0, *, plant_params: PlantParams | None = None,
                 actuator_params: ActuatorParams | None = None, renderer: Renderer | None = None, camera=None):
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be > 0, got {fps!r}")
        self.robot = robot
        self.seed = int(seed)
        self.fps = float(fps)
        self.params = plant_params if plant_params is not None else draw_true_params(robot, np.random.default_rng(seed))
        self.actuator_params = actuator_params if actuator_params is not None else ActuatorParams.from_robot(robot)
        self.renderer = renderer
        self.render_samples = 8      # backbone frames per section handed to the renderer (a smooth tube)
        self.camera = camera
        self.plant = Plant(robot, self.params)
        self.actuators = Actuators(self.actuator_params, robot.n_tendons)
        self._q_cmd = np.zeros(robot.n_tendons)
        self._frame = 0
        self.t = 0.0
        self.started = False
        self.closed = False

    def start(self) -> None:
        if self.closed:
            raise InputError("the rig is closed")
        self.started = True

    def command(self, t_s: float, q) -> None:
        """Command displacements q (m); acts at ``t_s`` clipped into [time of the last read, time of the next].

        The virtual clock is simulated, so a command cannot act in the past (before
        the last read) or skip frames.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.n_tendons,) or not np.all(np.isfinite(q)):
            raise InputError(f"q must be {self.robot.n_tendons} finite displacements (m), got {q!r}")
        t_next = self._frame / self.fps
        t = min(max(float(t_s), self.actuators.t), t_next)
        self._q_cmd = q.copy()
        self.actuators.step(t, q)

    def read(self) -> RigSample:
        """Advance to the next frame time and return its sample (truth included)."""
        if not self.started or self.closed:
            raise InputError("call start() before read(), and not after close()")
        t = self._frame / self.fps
        # the tensions of the last equilibrium load the actuators (stall), one frame behind
        q_true, q_enc = self.actuators.step(t, None, load=self.plant.state.tensions)
        state = self.plant.step(q_true)
        backbone = self.plant.backbone()
        markers = self.plant.marker_positions(backbone)
        frame, extra = None, {}
        if self.renderer is not None:
            out = self.renderer(markers, self.plant.backbone(self.render_samples), t)
            if isinstance(out, tuple):
                # tdcr.control.render's SceneRenderer.render returns (image, truth_px, occluded)
                frame = out[0]
                if len(out) >= 3:
                    extra = {"pixels": out[1], "occluded": out[2]}
            else:
                frame = out
        self.t = t
        self._frame += 1
        end = backbone[-1, :3, 3].copy()
        tm = self.robot.tip_marker
        truth = {"tip": markers[tm.name].copy() if tm is not None else end, "end": end, "markers": markers,
                 "q_true": q_true, "tensions": state.tensions.copy(), "backbone": backbone,
                 "converged": state.converged, **extra}
        return RigSample(t_s=t, frame=frame, q_cmd=self._q_cmd.copy(), q_enc=q_enc, truth=truth)

    def stop(self) -> None:
        """Hold: command the current encoder position (no further motion beyond the deadband)."""
        if self.started and not self.closed:
            self.actuators.step(self.actuators.t, self.actuators.encoder_q())
            self._q_cmd = self.actuators.encoder_q()

    def close(self) -> None:
        if not self.closed:
            self.stop()
            self.closed = True

    def meta(self) -> dict:
        """recording.json fields this rig knows (kind, robot, fps, seed, true parameters, actuators)."""
        return {"rig": self.kind, "robot": robot_to_dict(self.robot), "camera": camera_to_dict(self.camera),
                "markers": [m.name for m in self.robot.markers], "fps": self.fps, "seed": self.seed,
                "true_params": self.params.to_dict(), "actuator_params": self.actuator_params.to_dict()}


def camera_to_dict(camera) -> dict | None:
    """recording.json's ``camera`` table from a camera object (tdcr.tracking.camera.Camera's fields), or None.

    Keys: camera_matrix (3x3), dist_coeffs, width, height, base2camera (4x4 or
    null), as tdcr.control.replay's ``camera_from_dict`` reads them.
    """
    if camera is None:
        return None
    if isinstance(camera, dict):
        return camera
    b2c = getattr(camera, "base2camera", None)
    return {"camera_matrix": np.asarray(camera.camera_matrix, float).tolist(),
            "dist_coeffs": np.asarray(camera.dist_coeffs, float).ravel().tolist(),
            "width": int(camera.width), "height": int(camera.height),
            "base2camera": None if b2c is None else np.asarray(b2c, float).tolist()}


def run_open_loop(rig: Rig, traj, writer=None, duration: float | None = None, *, interpolate: bool = False):
    """Drive a trajectory's nominal displacements open-loop, one command per frame (the seed's experiment).

    Samples are held (``Trajectory.at``), so each new sample is a step the
    actuators take at their speed limit: the speed clamp counts and warns once
    a sample (rate-limited); ``interpolate=True`` ramps between samples instead.

    Parameters
    ----------
    rig : Rig
    traj : tdcr.control.trajectories.Trajectory
    writer : RecordingWriter, optional
        Gets every sample and its desired tip.
    duration : float, optional
        Stop after this many seconds (default: the trajectory's last sample plus one hold).

    Returns
    -------
    samples : list of RigSample
    """
    if duration is None:
        hold = float(np.median(np.diff(traj.t_s))) if len(traj.t_s) > 1 else 0.0
        duration = traj.duration + hold
    n = int(math.floor(duration * rig.fps + 1e-9)) + 1
    samples = []
    rig.start()
    for i in range(n):
        t = i / rig.fps
        target, q = traj.at(t, interpolate=interpolate)
        rig.command(t, q)
        s = rig.read()
        if writer is not None:
            writer.write_sample(s, target)
        samples.append(s)
    return samples
