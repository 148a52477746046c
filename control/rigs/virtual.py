"""The virtual rig: a plant + actuators + rendered cameras, in simulated time (the default rig).

Each :meth:`VirtualRig.read` advances simulated time to the next frame (frame
i at t = i / fps), steps the actuators to that time, solves the plant's
equilibrium for the true tendon displacements and, with cameras, renders one
image per camera. Physics runs at the frame rate: the plant is quasi-static
(no dynamics to resolve) and the actuators move at most 5.7 mm/s, 0.19 mm a
frame at 30 fps, so the warm-started Newton solve needs 2-3 iterations; the
actuator loop is integrated exactly between frames, so its own rate does not
depend on the frame rate.

The plant is any object with the plant contract (:class:`tdcr.control.sim.Plant`
protocol), built by its factory ``FACTORY(robot, fps, seed)``: the spring
backbone by default, or one named with ``--plant``. The rig keeps the factory,
never the plant, as its recipe: :meth:`VirtualRig.fresh` and a pickled rig
(a worker process's copy) build a new plant from it, so a plant that holds an
engine handle, a device or a lock works unchanged. The rig calibrates its own
cameras from rendered board views, records the truth, injects faults (lost
tracking, a seized actuator) and applies changes after calibration (a
payload, a creeping tendon, a bumped base: :mod:`tdcr.control.rigs.changes`).

Deterministic: everything random is drawn from ``np.random.default_rng(seed)``
at construction (true parameters); the physics has no randomness.
"""

from __future__ import annotations

import copy
import math
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tdcr.calib.robot import Robot
from tdcr.control.exceptions import InputError
from tdcr.control.profile import StageTimes
from tdcr.control.recording import camera_to_dict
from tdcr.control.rigs.base import Faults, Rig, RigOptions, RigSample
from tdcr.control.rigs.changes import Change
from tdcr.control.sim import build_plant, load_plant_factory, plant_changes
from tdcr.control.sim.actuators import ActuatorParams, Actuators

__all__ = ["VirtualRig", "Renderer", "run_open_loop", "virtual_cameras", "open_virtual_rig",
           "calibrate_rendered_cameras"]

# render(marker_positions_base, backbone_base (k, 4, 4), t_s) -> BGR image or (image, truth_px, occluded)
Renderer = Callable[[dict, np.ndarray, float], np.ndarray]


class VirtualRig(Rig):
    """Simulated rig.

    Parameters
    ----------
    robot : Robot
        The nominal robot.
    seed : int
        Seed of the true parameters' draw (and of the renderers' noise).
    fps : float
        Frame (and physics) rate (Hz).
    plant : str or callable
        The plant's factory ``FACTORY(robot, fps, seed) -> plant``, or its name
        or ``MODULE:FACTORY`` (default ``"spring"``); the rig builds
        ``FACTORY(robot, fps, seed)`` now and again for every :meth:`fresh` rig
        and in every process a pickled rig arrives in (the factory must then
        pickle: a module-level function, or ``functools.partial`` of one, e.g.
        ``partial(spring_plant, params=p)``). A plant object already built is
        accepted for a one-off rig, whose :meth:`fresh` and pickling refuse.
    actuator_params : ActuatorParams, optional
        Default ``ActuatorParams.from_robot(robot)``.
    renderer : callable, optional
        ``render(marker_positions_base, backbone_base, t_s) -> image`` or
        ``-> (image, truth_px, occluded)`` (SceneRenderer.render; the two dicts go
        into the sample's truth as ``pixels`` and ``occluded``). For a rig
        with its own rendered cameras pass ``cameras`` instead.
    camera : object, optional
        The camera model ``renderer`` uses.
    cameras : list of Camera, optional
        True cameras, each rendered by a SceneRenderer (frames come as a
        tuple, one per camera); the rig calibrates them from rendered boards.
    """

    kind = "virtual"
    has_truth = True
    parallel = True
    faults = frozenset({"lost_tracking", "stall"})

    def __init__(self, robot: Robot, seed: int = 0, fps: float = 30.0, *, plant="spring",
                 actuator_params: ActuatorParams | None = None, renderer: Renderer | None = None, camera=None,
                 cameras=None):
        if not (math.isfinite(fps) and fps > 0):
            raise InputError(f"fps must be > 0, got {fps!r}")
        if renderer is not None and cameras:
            raise InputError("give a VirtualRig either renderer= or cameras=, not both")
        self.robot = robot
        self.seed = int(seed)
        self.fps = float(fps)
        if isinstance(plant, str):
            self.plant_spec, self.plant_factory = plant, load_plant_factory(plant)
        elif callable(plant) and (isinstance(plant, type) or not hasattr(plant, "step")):
            self.plant_spec, self.plant_factory = getattr(plant, "__name__", repr(plant)), plant
        else:                                   # a plant already built: this rig cannot make another
            self.plant_spec, self.plant_factory = type(plant).__name__, None
            self.parallel = False
        self._changes: tuple = ()
        self._creep_duration = None
        self._bump = None
        self.plant = self._build_plant() if self.plant_factory is not None else plant
        self.params = self.plant.params
        self.actuator_params = actuator_params if actuator_params is not None else ActuatorParams.from_robot(robot)
        self.true_cameras = list(cameras) if cameras else ([camera] if camera is not None else [])
        self.renderers = []
        if cameras:
            from tdcr.control.sim.render import SceneRenderer
            self.renderers = [SceneRenderer(c, robot, seed=self.seed * 100 + k) for k, c in enumerate(cameras)]
        # their state as built: every fresh() rig starts from it, whether its run goes in this process or another
        self._renderers0 = copy.deepcopy(self.renderers)
        self._renderer0 = copy.deepcopy(renderer)
        self.renderer = renderer
        self.render_samples = 8      # backbone frames per section handed to the renderer (a smooth tube)
        self.camera = self.true_cameras[0] if self.true_cameras else None
        self._faults = Faults()
        self._reset()

    def _reset(self):
        self.actuators = Actuators(self.actuator_params, self.robot.n_tendons)
        self._q_cmd = np.zeros(self.robot.n_tendons)
        self._frame = 0
        self._jammed = False
        self._stages = StageTimes()
        self.t = 0.0
        self.started = False
        self.closed = False

    @property
    def cameras(self) -> list:
        """The true cameras (what the renderers draw with)."""
        return list(self.true_cameras)

    def _build_plant(self):
        """A new plant from the factory, with this rig's changes after calibration applied."""
        plant = build_plant(self.plant_factory, self.robot, self.fps, self.seed, self.plant_spec)
        self._apply_to_plant(plant)
        return plant

    def _apply_to_plant(self, plant):
        for c in self._changes:
            if c.kind == "payload":
                plant.set_payload(c.mass_kg)
            elif c.kind == "bump":
                plant.tilt_base(c.bump2base()[:3, :3])

    @property
    def changes(self) -> frozenset:
        """Changes after calibration this rig applies: a creep always; a payload and a bump where the plant
        declares ``payload`` and ``tilt`` (a bump turns the plant's gravity with its base)."""
        declared = plant_changes(self.plant)
        return frozenset({"creep"} | ({"payload"} & declared) | ({"bump"} if "tilt" in declared else set()))

    def apply_changes(self, changes, *, duration_s: float | None = None) -> None:
        """Change the robot for the runs that follow (this rig from its next frame, and every :meth:`fresh` rig).

        Parameters
        ----------
        changes : sequence of Change
            At most one of each kind; empty undoes earlier changes.
        duration_s : float, optional
            The test run's length (s): a creep drifts linearly from t = 0 to it, then stays.

        Raises
        ------
        InputError
            A change the rig or its plant cannot take, two of one kind, or a creep without a duration.
        """
        changes = tuple(changes)
        super().apply_changes(changes, duration_s=duration_s)
        kinds = [c.kind for c in changes]
        if len(set(kinds)) != len(kinds):
            raise InputError(f"apply_changes: one change of each kind, got {kinds}")
        for c in changes:
            if not isinstance(c, Change):
                raise InputError(f"apply_changes: expected Change objects, got {c!r}")
            c.check(self.robot.n_tendons)
        if "creep" in kinds and not (duration_s is not None and math.isfinite(duration_s) and duration_s > 0):
            raise InputError(f"creep: the rig needs the test run's duration (s) to drift over, got {duration_s!r}")
        self._changes = changes
        self._creep_duration = float(duration_s) if "creep" in kinds else None
        bump = [c for c in changes if c.kind == "bump"]
        self._bump = bump[0].bump2base() if bump else None
        if self.plant_factory is not None:
            self.plant = self._build_plant()
            return
        declared = plant_changes(self.plant)       # a one-off rig's plant: undo earlier changes, then apply
        if "payload" in declared:
            self.plant.set_payload(0.0)
        if "tilt" in declared:
            self.plant.tilt_base(None)
        self._apply_to_plant(self.plant)

    def _creep(self, t: float) -> np.ndarray:
        """Drift of every tendon's zero at time t (m), (n_tendons,)."""
        out = np.zeros(self.robot.n_tendons)
        for c in self._changes:
            if c.kind == "creep":
                out[c.tendon] = c.drift_m * min(t / self._creep_duration, 1.0)
        return out

    def __getstate__(self):
        # the recipe, not the plant: the receiving process builds its own (see __setstate__)
        if self.plant_factory is None:
            raise TypeError("this VirtualRig was given a built plant, which is never pickled: give it the plant's "
                            "factory (plant=FACTORY, a module-level function) to send it to another process")
        state = self.__dict__.copy()
        state["plant"] = None
        return state

    def __setstate__(self, state):
        # a new plant from the factory (changes applied) and the actuators at rest; the rest as pickled
        # (faults, renderers): the session pickles rigs straight from fresh() and inject()
        self.__dict__.update(state)
        self.plant = self._build_plant()
        self.params = self.plant.params
        self._reset()

    def fresh(self) -> VirtualRig:
        """A new rig with the same robot, plant factory, changes and cameras, at t = 0, its plant built anew.

        Raises
        ------
        InputError
            The rig was given a built plant (no factory to build another from).
        """
        if self.plant_factory is None:
            raise InputError("this VirtualRig was given a built plant: give it the plant's factory "
                             "(plant=FACTORY) for fresh rigs")
        new = object.__new__(type(self))          # copy.copy would go through __setstate__ and build twice
        new.__dict__.update(self.__dict__)
        new.plant = self._build_plant()
        # renderers as built (their noise and occlusion draws), not shared with this rig: a run is the same
        # in a worker process and inline (a shared generator made one worker's runs differ from two workers')
        new.renderers = copy.deepcopy(self._renderers0)
        new.renderer = copy.deepcopy(self._renderer0)
        new._faults = Faults()
        new._reset()
        return new

    def inject(self, faults: Faults) -> None:
        """Arm lost tracking (the tip marker covered in every camera) and a seized actuator at their times."""
        super().inject(faults)
        st = faults.stall
        if st is not None and not (int(st[0]) == st[0] and 0 <= st[0] < self.robot.n_tendons):
            raise InputError(f"stall: tendon must be 0..{self.robot.n_tendons - 1}, got {st[0]}")
        self._faults = faults

    def calibrate_cameras(self, out, *, n_views: int, seed: int) -> tuple[list, dict]:
        """Calibrate every camera from rendered boards (:func:`calibrate_rendered_cameras`)."""
        if not self.renderers:
            return super().calibrate_cameras(out, n_views=n_views, seed=seed)
        return calibrate_rendered_cameras(self.robot, self.true_cameras, self.renderers, out, n_views=n_views,
                                          seed=seed)

    def stage_times(self) -> dict:
        """CPU and wall seconds of the reads since the run began: ``plant`` (actuators, equilibrium), ``render``."""
        return self._stages.snapshot()

    def counters(self) -> dict:
        """Actuator clamps (stroke, speed, stall) counted in the run."""
        return {"actuator_clamps": dict(self.actuators.clamp_counts)}

    def start(self) -> None:
        """Begin (the virtual actuators are homed at zero)."""
        if self.closed:
            raise InputError("the rig is closed")
        self.started = True

    def command(self, t_s: float, q) -> None:
        """Command displacements q (m); acts at ``t_s`` clipped into [time of the last read, time of the next].

        The virtual clock is simulated, so a command cannot act in the past (before
        the last read) or skip frames.

        Parameters
        ----------
        t_s : float
            (s).
        q : array_like, (n_tendons,)
            (m).
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (self.robot.n_tendons,) or not np.all(np.isfinite(q)):
            raise InputError(f"q must be {self.robot.n_tendons} finite displacements (m), got {q!r}")
        t_next = self._frame / self.fps
        t = min(max(float(t_s), self.actuators.t), t_next)
        st = self._faults.stall
        if st is not None and not self._jammed and t >= st[1]:
            self.actuators.jam(int(st[0]))
            self._jammed = True
        self._q_cmd = q.copy()
        self.actuators.step(t, q)

    def _render(self, markers, t):
        if self.renderers:
            occlude = ()
            lt = self._faults.lost_tracking
            tm = self.robot.tip_marker
            if lt is not None and tm is not None and lt[0] <= t < lt[0] + lt[1]:
                occlude = (tm.name,)
            backbone = self._tube()
            outs = [r.render(markers, backbone, t, occlude=occlude) for r in self.renderers]
            return tuple(o[0] for o in outs), {"pixels": [o[1] for o in outs], "occluded": [o[2] for o in outs]}
        if self.renderer is None:
            return None, {}
        out = self.renderer(markers, self._tube(), t)
        if isinstance(out, tuple):
            # tdcr.control.sim.render's SceneRenderer.render returns (image, truth_px, occluded)
            return out[0], ({"pixels": out[1], "occluded": out[2]} if len(out) >= 3 else {})
        return out, {}

    def _tube(self):
        """The backbone frames the renderer draws (a smooth tube), in the base frame as calibrated."""
        tube = self.plant.backbone(self.render_samples)
        return tube if self._bump is None else self._bump @ tube

    def read(self) -> RigSample:
        """Advance to the next frame time and return its sample (truth included)."""
        if not self.started or self.closed:
            raise InputError("call start() before read(), and not after close()")
        t = self._frame / self.fps
        clock = self._stages.tic()
        # the tensions of the last equilibrium load the actuators (stall), one frame behind
        q_true, q_enc = self.actuators.step(t, None, load=self.plant.state.tensions)
        if self._creep_duration is not None:
            q_true = q_true - self._creep(t)      # a creeping tendon is longer: the same pull moves it less
        state = self.plant.step(q_true)
        backbone = self.plant.backbone()
        markers = self.plant.marker_positions(backbone)
        if self._bump is not None:
            # the base moved and the cameras did not: everything in the base frame as calibrated
            backbone = self._bump @ backbone
            R, p = self._bump[:3, :3], self._bump[:3, 3]
            markers = {k: R @ v + p for k, v in markers.items()}
        clock = self._stages.toc("plant", clock)
        frame, extra = self._render(markers, t)
        self._stages.toc("render", clock)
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
        """Hold and release; safe to call twice."""
        if not self.closed:
            self.stop()
            self.closed = True

    def meta(self) -> dict:
        """recording.json fields this rig knows (kind, robot, fps, seed, plant, true parameters, actuators)."""
        out = {**super().meta(), "camera": camera_to_dict(self.camera), "seed": self.seed,
               "plant": getattr(self.plant, "name", type(self.plant).__name__),
               "true_params": self.params.to_dict(), "actuator_params": self.actuator_params.to_dict()}
        if self._changes:
            out["changes"] = [c.to_dict() for c in self._changes]
            if self._creep_duration is not None:
                out["creep_duration_s"] = self._creep_duration
        return out


def virtual_cameras(robot: Robot, n: int):
    """The virtual rig's true cameras: the first faces the bending plane, the others turned about z.

    Parameters
    ----------
    robot : Robot
    n : int
        1 to 3.

    Returns
    -------
    list of Camera
    """
    from tdcr.tracking.camera import default_camera
    if n not in (1, 2, 3):
        raise InputError(f"--cameras must be 1, 2 or 3, got {n}")
    azimuths = (0.0, 55.0, -55.0)[:n]
    return [default_camera(robot, azimuth_deg=a) for a in azimuths]


def open_virtual_rig(robot: Robot, options: RigOptions = RigOptions(), *, actuator_params=None) -> VirtualRig:
    """The session's virtual rig: ``options.n_cameras`` rendered cameras and the plant ``options.plant``.

    Parameters
    ----------
    robot : Robot
    options : RigOptions
    actuator_params : ActuatorParams, optional
        The actuators (default: the robot's own, ``ActuatorParams.from_robot``).

    Returns
    -------
    VirtualRig
    """
    return VirtualRig(robot, seed=options.seed, fps=options.fps, cameras=virtual_cameras(robot, options.n_cameras),
                      plant=options.plant, actuator_params=actuator_params)


def calibrate_rendered_cameras(robot: Robot, true_cameras, renderers, out, *, n_views: int,
                               seed: int) -> tuple[list, dict]:
    """Intrinsics from rendered chessboard views, extrinsics from the base-fixed target, per camera.

    Returns the calibrated cameras (what tracking uses from now on: never the
    rig's true cameras) and a report with the errors against the truth.

    Parameters
    ----------
    robot : Robot
    true_cameras : list of Camera
    renderers : list of SceneRenderer
        One per camera.
    out : path
        The calibrated cameras are written there as ``camera{k}.yaml``.
    n_views : int
        Board views per camera.
    seed : int
        Seed of the board poses.

    Returns
    -------
    cameras : list of Camera
    report : dict
    """
    from tdcr.control.sim.render import board_pose
    from tdcr.tracking.calibration import calibrate_intrinsics
    from tdcr.tracking.camera import (
        Chessboard,
        camera_center,
        default_target,
        extrinsics_from_target,
        save_camera,
    )
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    board = Chessboard(9, 6, 0.025)
    target = default_target(robot.length, robot.markers[0].offset[1] if robot.markers else 0.0)
    rng = np.random.default_rng(seed)
    # every camera's board poses drawn first, in camera order (the same poses whatever runs in parallel)
    poses = [[board_pose(rng, board) for _ in range(n_views)] for _ in true_cameras]
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from tdcr.control.console import progress_bar
    lock = threading.Lock()

    def one(k, bar):
        true, renderer = true_cameras[k], renderers[k]

        def step():
            with lock:
                bar.update(1)

        # n views rendered, their corners searched, then the calibration itself
        views = []
        for pose in poses[k]:
            views.append(renderer.render_board_view(board, pose))
            step()
        cam, rep = calibrate_intrinsics(views, board, on_view=step)
        step()
        T = extrinsics_from_target(cam, renderer.render_target(target), target)
        cam = cam.with_extrinsics(T)
        R_err = true.base2camera[:3, :3].T @ T[:3, :3]
        return cam, {
            "camera": k, "views_used": len(rep.used), "views_rejected": len(rep.rejected),
            "reprojection_rms_px": float(rep.rms_px),
            "focal_error_rel": float(cam.focal_px / true.focal_px - 1),
            "rotation_error_deg": float(np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1)))),
            "centre_error_m": float(np.linalg.norm(camera_center(cam) - camera_center(true))),
        }

    # one thread per camera: OpenCV's finders and calibrateCamera release the GIL, so two cameras take the
    # time of one on two cores; each camera's result depends only on its own views
    n = len(true_cameras)
    with progress_bar(n * (2 * n_views + 1), f"{n} camera calibration{'s' if n > 1 else ''}", unit="step",
                      every_s=10.0) as bar, ThreadPoolExecutor(max_workers=max(1, min(n, os.cpu_count() or 1)),
                                                               thread_name_prefix="calibrate") as pool:
        done = list(pool.map(lambda k: one(k, bar), range(n)))
    cams, report = [c for c, _ in done], [r for _, r in done]
    for k, cam in enumerate(cams):
        save_camera(cam, out / f"camera{k}.yaml")
    return cams, {"cameras": report}

def run_open_loop(rig: Rig, traj, writer=None, duration: float | None = None, *, interpolate: bool = False):
    """Drive a trajectory's nominal displacements open-loop, one command per frame (the seed's experiment).

    Samples are held (``Trajectory.at``), so each new sample is a step the
    actuators take at their speed limit: the speed clamp counts and warns once
    a sample (rate-limited); ``interpolate=True`` ramps between samples instead.

    Parameters
    ----------
    interpolate : bool
        Ramp between samples instead of holding.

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
