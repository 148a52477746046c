"""What a session does: :class:`SessionOptions`, one field per option, each field's CLI flag in its metadata.

The dataclass is the single source of every session option: its defaults are
the defaults of ``tdcr session``'s flags, of ``--config SESSION.toml`` and of
the resolved ``session.toml`` a session writes (:mod:`tdcr.control.cli.session`
generates the flags from :func:`flag_specs`). A field without a ``cli``
entry is set only from Python (benchmarks, tests, the sweep).
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path

from tdcr.control.exceptions import InputError
from tdcr.control.recording import MODES
from tdcr.control.rigs import Faults, RigOptions

__all__ = ["SessionOptions", "MODES", "MAX_FPS", "MIN_FIT_SAMPLES",
           "EXCITATION_SAMPLES_PER_PARAMETER", "Flag", "flag_specs", "options_from_args", "check_quick", "MIN_QUICK_SAMPLES"]

#: Highest --fps accepted (Hz): the cameras of a real rig do 30 to 120, and a virtual session's work grows
#: with the frame rate.
MAX_FPS = 240.0
#: Fewer settled excitation holds than this cannot identify the session model's parameters.
MIN_FIT_SAMPLES = 12
# Spiral configurations per free parameter of the session's fit: the seed robot's 36 for its 16 (the
# inextensible fit's with backlash), a multi-segment robot's in proportion
EXCITATION_SAMPLES_PER_PARAMETER = 2.25


#: Fewest test samples a ``--quick N`` session may keep: fewer is no RMSE worth a number.
MIN_QUICK_SAMPLES = 4


def check_quick(quick: int, n_samples: int, trajectory: str = "the test trajectory") -> None:
    """Refuse a ``--quick N`` that keeps fewer than :data:`MIN_QUICK_SAMPLES` of the trajectory's samples.

    Parameters
    ----------
    quick : int
        ``--quick``'s N (0: off).
    n_samples : int
        Samples of the test trajectory.
    trajectory : str
        Its name, for the message.

    Raises
    ------
    InputError
        One line with the largest N the trajectory supports.
    """
    if not quick:
        return
    kept = len(range(0, n_samples, int(quick)))
    if kept < min(MIN_QUICK_SAMPLES, n_samples):
        bound = max(1, (n_samples - 1) // (MIN_QUICK_SAMPLES - 1))
        raise InputError(f"--quick {quick}: keeps {kept} of the {n_samples} samples of {trajectory}; expected "
                         f"1 .. {bound} (at least {MIN_QUICK_SAMPLES} samples), or 0 for the whole trajectory")


@dataclass(frozen=True)
class Flag:
    """One command-line flag of a session option.

    Attributes
    ----------
    flag : str
        The flag, e.g. ``--cameras``.
    dest : str
        The argparse destination (and the key in SESSION.toml).
    kwargs : dict
        ``add_argument`` keywords other than the default (``type``, ``choices``, ``nargs``, ``help``...);
        ``{default}`` in ``help`` is replaced by the default.
    to_arg : callable or None
        The option's default as this flag's default (e.g. ``video=True`` -> ``--no-video`` False).
    """

    flag: str
    dest: str
    kwargs: dict
    to_arg: object = None


def _cli(*flags: Flag, to_option=None):
    """Field metadata: the flags of one option and how their values make the option's value."""
    return {"cli": flags, "to_option": to_option}


def _opt(default=MISSING, *flags, to_option=None, factory=MISSING):
    meta = _cli(*flags, to_option=to_option) if flags else {}
    if factory is not MISSING:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


def _flag(flag, help, dest=None, to_arg=None, **kw) -> Flag:
    return Flag(flag, dest or flag.lstrip("-").replace("-", "_"), {"help": help, **kw}, to_arg)


def _gains_from_args(values) -> tuple:
    gains = []
    for g in values or ():
        name, eq, value = g.partition("=")
        try:
            gains.append((name.strip(), float(value)))
        except ValueError:
            raise InputError(f"--gain {g!r}: expected NAME=VALUE with a number") from None
        if not eq or not name.strip():
            raise InputError(f"--gain {g!r}: expected NAME=VALUE")
    return tuple(gains)


def _faults_from_args(lose_tracking, stall) -> Faults:
    if stall and stall[0] != int(stall[0]):
        raise InputError(f"--stall TENDON must be a whole tendon index, got {stall[0]}")
    return Faults(lost_tracking=tuple(lose_tracking) if lose_tracking else None,
                  stall=(int(stall[0]), stall[1]) if stall else None)


def _closed_loop_controllers():
    from tdcr.control.controllers import CONTROLLERS
    return tuple(sorted(set(CONTROLLERS) - {"open_loop"}))


@dataclass(frozen=True)
class SessionOptions:
    """What a session does; every flag of ``tdcr session`` except the folder, the robot and the viewer lands here.

    Attributes
    ----------
    seed : int
        The virtual rig's seed (true parameters, noise, occlusions).
    fps : float
        Camera frame rate (Hz); control runs once per frame. The seed's test holds each sample 2 s, so
        15 Hz is 30 control updates a hold.
    n_cameras : int
        1: the seed's planar measurement (rays); 2 or 3: triangulated 3D.
    trajectory : str
        A named trajectory (``seed``, ``p2p``, ``circle``) or a CSV path.
    controller : str
        Closed-loop controller, a name in :data:`tdcr.control.controllers.CONTROLLERS`.
    gains : tuple of (str, float)
        Settings of the controller (``--gain kp=0.5``), checked against its constructor.
    rig : str
        The rig: ``virtual`` (default), ``hardware``, an installed name or ``MODULE:FACTORY``.
    plant : str
        The virtual rig's plant: ``spring`` (default), ``rod``, an installed name or ``MODULE:FACTORY``.
    config : path or None
        The rig file (``--rig hardware``).
    dry_run : bool
        Hardware: open nothing that moves.
    kind : str
        Backbone model fitted and used: ``auto`` (both fitted, the one with the lower held-out error
        chosen), ``extensible`` or ``inextensible``.
    memory : bool
        Also offer the fit a play-operator memory of each tendon's history
        (:mod:`tdcr.calib.hysteresis`) in place of the backlash, kept only where
        it wins cross-validation on the session's samples; when kept, the
        controllers carry its state through every run and invert at it.
    strict : bool
        Exit non-zero when the session warns that calibration or feedback made things worse.
    excitation_samples : int or None
        Configurations held during the excitation run (half in ``quick``); None:
        :data:`EXCITATION_SAMPLES_PER_PARAMETER` times the free parameters of the richer backbone kind's
        fit (:func:`tdcr.control.session.steps.spiral_samples`).
    hold_s : float
        Shortest hold per excitation configuration (s); longer where the actuators need the time to get
        there and settle.
    task_rounds : int
        At most this many rounds (2 with ``quick``) of excitation along the test trajectory's own
        displacements after the spiral (0: none). Rounds go on while each new round's error, predicted
        before it is learned, is at least ``task_gain`` smaller than the last and more than ``task_gain``
        above the cross-validated error of the model that predicted it.
    task_samples : int
        Samples per task round (at most the trajectory's).
    task_gain : float
        Relative improvement of the held-out error a round must bring for the next to run.
    task_spread_m : float
        Random perturbation of a task round's displacements (m, standard deviation).
    quick : int
        0 for the full session; N > 0 for a shortened one (every N-th sample of the trajectory, half the
        excitation, at most 2 task rounds).
    modes : tuple of str
        The test runs, a subset of :data:`MODES`.
    codec : str
        Video codec (:data:`tdcr.tracking.video.CODECS`; accuracy and size in docs/vision.md).
    video : bool
        Record videos (one per camera).
    video_runs : {"tests", "all"}
        Which runs record them: the test runs, or also the excitation and the task rounds.
    rerun : bool
        Write ``session.rrd``.
    image_every : int
        Log every n-th camera frame to rerun.
    after_fit : tuple of str
        Changes to the robot after the fit (``payload:0.02``, ``creep:1:0.5``, ``bump:0.5,0.3``:
        :func:`tdcr.control.rigs.parse_changes`), applied before every test run and unknown to the
        calibrated model.
    faults : Faults
        Injected into the closed-loop run.
    progress : bool or None
        Bars on a terminal, plain lines every 10 % otherwise (None); True: bars; False: none.
    workers : int
        Processes for the test runs of a virtual session (they are independent given the fit).
    lead_in_s : float
        Extra hold of every run's first sample, to reach the start pose (s).
    test_holds : str
        ``settled``: an open-loop test run's hold ends once the encoders have been still for half a second
        (:class:`tdcr.control.holds.SettledHolds`), the rest of the trajectory moving up; ``planned``: every
        hold lasts as long as the trajectory says. The closed loop's holds are always planned: it corrects
        until a hold's end, so its encoders are rarely still for long before it.
    """

    seed: int = _opt(0, _flag("--seed", "virtual rig seed (true parameters, noise), 0 .. 2**32-1", type=int))
    fps: float = _opt(15.0, _flag("--fps", "camera frame rate and control rate (Hz, 0 < fps <= 240; default "
                                  "{default}: 30 updates per 2 s sample of the seed's test)", type=float))
    n_cameras: int = _opt(2, _flag("--cameras", "virtual cameras: 1 = the seed's planar measurement, 2+ = "
                                   "triangulated 3D (default {default})", dest="cameras", type=int,
                                   choices=(1, 2, 3)), to_option=lambda a: a.cameras)
    trajectory: str = _opt("seed", _flag("--trajectory", "seed, p2p, circle, or a CSV file (t_s,x_m,y_m,z_m); "
                                         "default {default}"))
    controller: str = _opt("pi", _flag("--controller", "closed-loop controller: " + ", ".join(_closed_loop_controllers())
                                       + ", an installed one or MODULE:FACTORY (default {default})"))
    gains: tuple = _opt((), _flag("--gain", "a setting of the controller, e.g. kp=0.5 (repeatable; names: "
                                  "docs/extending.md)", dest="gain", action="append", metavar="NAME=VALUE",
                                  to_arg=lambda v: [f"{k}={x}" for k, x in v]),
                        to_option=lambda a: _gains_from_args(a.gain))
    rig: str = _opt("virtual", _flag("--rig", "which rig to drive: virtual (default), hardware, an installed rig, "
                                     "or MODULE:FACTORY", metavar="RIG"))
    plant: str = _opt("spring", _flag("--plant", "the virtual rig's plant: spring (default), rod, an installed "
                                      "plant, or MODULE:FACTORY", metavar="PLANT"))
    config: str | None = _opt(None, _flag("--rig-config", "hardware rig file (--rig hardware)", metavar="RIG.toml"),
                              to_option=lambda a: a.rig_config)
    dry_run: bool = _opt(False, _flag("--dry-run", "hardware: print the commands, open nothing",
                                      action="store_true"))
    kind: str = _opt("auto", _flag("--kind", "backbone model to fit and control with (default {default}: both "
                                   "fitted, the better on held-out samples used)",
                                   choices=("auto", "extensible", "inextensible")))
    memory: bool = _opt(False, _flag("--memory", "also offer the fit a play-operator memory of each tendon's "
                                     "history (hysteresis) in place of the backlash; kept only if it wins "
                                     "cross-validation on the session's samples, and then carried by the "
                                     "controllers through every run", action="store_true"))
    strict: bool = _opt(False, _flag("--strict", "exit 1 when calibration is worse than nominal on held-out data "
                                     "or the closed loop is worse than the open loop", action="store_true"))
    excitation_samples: int | None = None
    hold_s: float = 1.2
    task_rounds: int = _opt(4, _flag("--task-rounds", "at most N rounds of excitation along the test trajectory's "
                                     "displacements after the spiral, while each round improves the held-out "
                                     "error by --task-gain (default {default}; 0: none)", type=int, metavar="N"))
    task_samples: int = _opt(20, _flag("--task-samples", "samples per task-excitation round (default {default})",
                                       type=int, metavar="N"))
    task_gain: float = _opt(0.1, _flag("--task-gain", "the next task round runs while the last one's held-out "
                                       "error improved on the round before by this fraction and is more than "
                                       "this fraction above the model's own cross-validated error (default "
                                       "{default})", type=float, metavar="FRACTION"))
    task_spread_m: float = 5e-4
    quick: int = _opt(0, _flag("--quick", "a shortened session: every N-th trajectory sample (N = 4 when not "
                               "given; 0: off, the whole trajectory), half the excitation; N may keep no fewer than "
                               f"{MIN_QUICK_SAMPLES} samples", type=int, nargs="?", const=4, metavar="N"))
    modes: tuple = _opt(MODES, _flag("--modes", "subset of " + " ".join(MODES), nargs="+", metavar="MODE",
                                     to_arg=list), to_option=lambda a: tuple(a.modes))
    codec: str = _opt("H264", _flag("--codec", "video codec (default {default}; the others and their accuracy "
                                    "and size: docs/vision.md)"))
    video: bool = _opt(True, _flag("--no-video", "do not record videos", action="store_true",
                                   to_arg=lambda v: not v), to_option=lambda a: not a.no_video)
    video_runs: str = _opt("tests", _flag("--video-runs", "which runs record video: tests (default: the test "
                                          "runs, to replay and watch) or all (also the excitation and the task "
                                          "rounds, to track the fit's data again later; about 20 ms of CPU a "
                                          "frame more)", choices=("tests", "all")))
    rerun: bool = _opt(True, _flag("--no-rerun", "do not write session.rrd", action="store_true",
                                   to_arg=lambda v: not v), to_option=lambda a: not a.no_rerun)
    after_fit: tuple = _opt((), _flag("--after-fit", "change the virtual robot after the fit, before the test runs "
                                      "(repeatable): payload:KG at the tip, creep:TENDON:MM (a tendon's zero "
                                      "drifts by MM over each test run), bump:MM,DEG (the base shifts and tilts); "
                                      "the calibrated model does not know it", action="append", metavar="CHANGE",
                                      to_arg=list), to_option=lambda a: tuple(a.after_fit or ()))
    image_every: int = 15
    faults: Faults = _opt(MISSING,
                          _flag("--lose-tracking", "fault injection (virtual): cover the tip marker in the "
                                "closed-loop run from T for DURATION s", nargs=2, type=float,
                                metavar=("T", "DURATION"), to_arg=lambda f: None),
                          _flag("--stall", "fault injection (virtual): seize actuator TENDON at T s in the "
                                "closed-loop run", nargs=2, type=float, metavar=("TENDON", "T"),
                                to_arg=lambda f: None),
                          to_option=lambda a: _faults_from_args(a.lose_tracking, a.stall), factory=Faults)
    progress: bool | None = None
    workers: int = 2
    lead_in_s: float = 3.0
    test_holds: str = _opt("settled", _flag("--test-holds", "settled (default): an open-loop test run's hold "
                                            "ends once the encoders have been still for 0.5 s; planned: each hold "
                                            "lasts as long as the trajectory says (the closed loop's always do)", choices=("settled", "planned")))

    def __post_init__(self):
        self._check_basic()
        self._check_task()
        self._check_controller()

    def _check_basic(self):
        if self.n_cameras not in (1, 2, 3):
            raise InputError(f"--cameras must be 1, 2 or 3, got {self.n_cameras}")
        for m in self.modes:
            if m not in MODES:
                raise InputError(f"unknown mode {m!r}; modes are {MODES}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2**32:
            raise InputError(f"--seed must be a whole number in 0 .. 2**32-1, got {self.seed!r}")
        if not (math.isfinite(self.fps) and 0 < self.fps <= MAX_FPS):
            raise InputError(f"--fps must be in (0, {MAX_FPS:g}] Hz, got {self.fps}")
        self.faults.check()
        self.changes()
        if self.codec not in _codecs():
            raise InputError(f"--codec must be one of {sorted(_codecs())}, got {self.codec!r}")
        if int(self.quick) != self.quick or self.quick < 0:
            raise InputError(f"--quick takes a whole number of samples to step by, got {self.quick!r}")
        if self.test_holds not in ("settled", "planned"):
            raise InputError(f"--test-holds must be settled or planned, got {self.test_holds!r}")
        if self.kind not in ("auto", "extensible", "inextensible"):
            raise InputError(f"--kind must be auto, extensible or inextensible, got {self.kind!r}")

    def _check_task(self):
        if isinstance(self.task_rounds, bool) or int(self.task_rounds) != self.task_rounds or self.task_rounds < 0:
            raise InputError(f"--task-rounds must be a whole number >= 0, got {self.task_rounds!r}")
        if int(self.task_samples) != self.task_samples or self.task_samples < 4:
            raise InputError(f"--task-samples must be a whole number >= 4, got {self.task_samples!r}")
        if not (math.isfinite(self.task_gain) and 0 <= self.task_gain < 1):
            raise InputError(f"--task-gain is a relative improvement in [0, 1), got {self.task_gain}")
        if not (math.isfinite(self.task_spread_m) and 0 <= self.task_spread_m <= 0.01):
            raise InputError(f"task_spread_m must be in [0, 0.01] m, got {self.task_spread_m}")

    def _check_controller(self):
        from tdcr.control.controllers import CONTROLLERS, controller_gains
        if self.controller == "open_loop" or (":" not in self.controller and self.controller not in CONTROLLERS):
            raise InputError(f"--controller must be one of {sorted(set(CONTROLLERS) - {'open_loop'})} or "
                             f"MODULE:FACTORY, got {self.controller!r}")
        CONTROLLERS.load(self.controller)      # a MODULE:FACTORY that does not import fails now
        known = controller_gains(self.controller)
        for name, value in self.gains:
            if name not in known:
                raise InputError(f"--gain {name}: controller {self.controller!r} has no such setting; it takes "
                                 f"{sorted(known)}")
            if not math.isfinite(float(value)):
                raise InputError(f"--gain {name}: expected a finite number, got {value!r}")

    def changes(self) -> tuple:
        """The changes after the fit (:class:`tdcr.control.rigs.Change`), parsed from ``after_fit``."""
        from tdcr.control.rigs import parse_changes
        return parse_changes(self.after_fit)

    def rig_options(self) -> RigOptions:
        """What the rig factory gets (:class:`tdcr.control.rigs.RigOptions`)."""
        return RigOptions(fps=self.fps, seed=self.seed, n_cameras=self.n_cameras, plant=self.plant,
                          config=None if self.config is None else Path(self.config), dry_run=self.dry_run)

    def replace(self, **changes) -> SessionOptions:
        """A copy with ``changes`` (validated again)."""
        return SessionOptions(**{**{f.name: getattr(self, f.name) for f in fields(self)}, **changes})


def _codecs():
    from tdcr.tracking.video import CODECS
    return CODECS


def _default(f):
    return f.default_factory() if f.default is MISSING else f.default


def flag_specs() -> list[tuple[Flag, object]]:
    """Every session option's flags with their defaults, in field order.

    Returns
    -------
    list of (Flag, default)
        The default is the field's default as the flag takes it (``to_arg``); a callable ``choices``
        is evaluated here, so that the controller registry is read when the parser is built.
    """
    out = []
    for f in fields(SessionOptions):
        for flag in f.metadata.get("cli", ()):
            d = _default(f)
            kw = dict(flag.kwargs)
            if callable(kw.get("choices")):
                kw["choices"] = tuple(kw["choices"]())
            out.append((Flag(flag.flag, flag.dest, kw, flag.to_arg), flag.to_arg(d) if flag.to_arg else d))
    return out


def options_from_args(args) -> SessionOptions:
    """The :class:`SessionOptions` a resolved namespace of the generated flags asks for.

    Parameters
    ----------
    args : argparse.Namespace
        Every generated flag's destination set (defaults, SESSION.toml, flags).

    Returns
    -------
    SessionOptions
        Validated (an impossible combination raises :class:`~tdcr.control.exceptions.InputError`).
    """
    values = {}
    for f in fields(SessionOptions):
        flags = f.metadata.get("cli")
        if not flags:
            continue
        conv = f.metadata.get("to_option")
        values[f.name] = conv(args) if conv else getattr(args, flags[0].dest)
    return SessionOptions(**values)
