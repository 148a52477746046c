"""The hardware rig's configuration: the rig file (TOML) read into frozen dataclasses.

Every field is range-checked here, with the file and the field named in the
error, before anything opens a channel. The format is described in
``docs/hardware.md``; an example is ``docs/hardware_rig.example.toml``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from tdcr.control.exceptions import FileFormatError

__all__ = ["ChannelAddress", "ActuatorConfig", "LoopConfig", "WatchdogConfig", "HomingConfig", "CameraConfig",
           "HardwareConfig", "SimulationConfig", "load_hardware_config", "hardware_config_from_dict"]

@dataclass(frozen=True)
class ChannelAddress:
    """Where a Phidget channel is: board serial number, VINT hub port, channel index.

    ``hub_port`` is None for USB boards such as the 1065 (not set on the channel).

    Attributes
    ----------
    serial : int
        Board serial number.
    channel : int
    hub_port : int or None
        VINT hub port.
    """

    serial: int
    channel: int = 0
    hub_port: int | None = None


@dataclass(frozen=True)
class ActuatorConfig:
    """One tendon actuator: its channels, encoder scale, signs and limits.

    Attributes
    ----------
    name : str
    motor, encoder : ChannelAddress
    counts_per_m : float
        Encoder counts (quadrature edges) per metre of actuator travel, > 0.
    motor_direction : int
        +1 if a positive duty cycle pulls the tendon, -1 if it releases it.
    encoder_direction : int
        +1 if the encoder counts up while the tendon is pulled, else -1.
    home_q : float
        Tendon displacement (m) at the release end stop homing drives to; q = 0
        (the straight robot) is ``-home_q`` further in the pull direction.
    q_min, q_max : float
        Soft limits on the tendon displacement (m), inside the stroke.
    max_speed : float
        Speed limit of the position loop (m/s), <= the actuator's speed.
    """

    name: str
    motor: ChannelAddress
    encoder: ChannelAddress
    counts_per_m: float
    motor_direction: int = 1
    encoder_direction: int = 1
    home_q: float = -0.075
    q_min: float = -0.070
    q_max: float = 0.070
    max_speed: float = 0.0057


@dataclass(frozen=True)
class LoopConfig:
    """Software position loop: ``v = clip(kp e, -max_speed, max_speed)``, 0 inside the deadband.

    Attributes
    ----------
    rate_hz : float
        Control thread rate (Hz).
    kp : float
        Proportional gain (1/s): speed (m/s) per metre of position error.
    deadband : float
        Position error (m) below which the motor is not driven.
    acceleration : float
        The board's duty-cycle ramp (duty cycle per second), ``DCMotor.setAcceleration``.
    encoder_interval_s : float
        Encoder event interval (s), ``Encoder.setDataInterval``; the events prove
        the encoder is alive (watchdog).
    """

    rate_hz: float = 100.0
    kp: float = 10.0
    deadband: float = 1e-4
    acceleration: float = 50.0
    encoder_interval_s: float = 0.02


@dataclass(frozen=True)
class WatchdogConfig:
    """Safety timeouts (s). Any of them trips: motors to zero velocity, RigFault.

    Attributes
    ----------
    command_timeout_s : float
        No ``command`` for this long after the first one.
    encoder_timeout_s : float
        No encoder event for this long (the encoder stopped updating).
    stall_timeout_s : float
        Duty cycle >= ``stall_min_duty`` for this long with less than
        ``stall_min_m`` of travel.
    stall_min_duty : float
    stall_min_m : float
    limit_margin_m : float
        Encoder beyond a soft limit by more than this: runaway (e.g. a wrong
        direction sign).
    """

    command_timeout_s: float = 1.0
    encoder_timeout_s: float = 0.5
    stall_timeout_s: float = 0.5
    stall_min_duty: float = 0.3
    stall_min_m: float = 5e-5
    limit_margin_m: float = 0.002


@dataclass(frozen=True)
class HomingConfig:
    """How ``start()`` finds the encoders' zero.

    Attributes
    ----------
    method : str
        ``"end_stop"``: drive every actuator toward its release end stop at
        ``speed`` until its encoder has not changed for ``settle_s``, and call
        that position ``home_q``. ``"none"``: the current position is q = 0
        (a rig zeroed by hand).
    speed : float
        Homing speed (m/s).
    timeout_s : float
        Homing (and the move to q = 0) fails after this long.
    settle_s : float
    move_to_zero : bool
        After homing, drive to q = 0 and wait until there.
    """

    method: str = "end_stop"
    speed: float = 0.003
    timeout_s: float = 60.0
    settle_s: float = 0.3
    move_to_zero: bool = True


@dataclass(frozen=True)
class CameraConfig:
    """Live camera settings (see :class:`tdcr.control.rigs.hardware.camera.LiveCamera`).

    ``source`` is a device index or a URL/path; ``exposure`` is in the
    backend's units (V4L2: 100 us steps), ``white_balance`` in kelvin; None
    leaves a setting alone. ``calibration_file`` is the camera model
    (OpenCV FileStorage YAML) loaded as ``rig.camera``.

    Attributes
    ----------
    source : int or str
    width, height : int
        (px).
    fps : float
    exposure, white_balance : float or None
    strict : bool
    calibration_file : str or None
    """

    source: int | str
    width: int
    height: int
    fps: float
    exposure: float | None = None
    white_balance: float | None = None
    strict: bool = False
    calibration_file: str | None = None


@dataclass(frozen=True)
class SimulationConfig:
    """Hardware-in-the-loop simulation: the phidget22 fake's actuators move a virtual plant, whose camera is rendered.

    Attributes
    ----------
    plant : str
        The plant (``spring``, ``rod``, an installed name or ``MODULE:FACTORY``).
    seed : int
        Seed of the plant's true parameters and the renderer's noise.
    start_x_m : float
        Where each actuator's rod sits before homing (m from the release end stop).
    """

    plant: str = "spring"
    seed: int = 0
    start_x_m: float = 0.01


@dataclass(frozen=True)
class HardwareConfig:
    """A hardware rig file, parsed and validated.

    Attributes
    ----------
    actuators : tuple of ActuatorConfig
    loop, watchdog, homing : LoopConfig, WatchdogConfig, HomingConfig
    camera : CameraConfig or None
    attach_timeout_s : float
    path : str or None
        The rig file.
    simulation : SimulationConfig or None
        Set: run on the phidget22 fake driving a virtual plant (hardware-in-the-loop simulation).
    """

    actuators: tuple[ActuatorConfig, ...]
    loop: LoopConfig = field(default_factory=LoopConfig)
    watchdog: WatchdogConfig = field(default_factory=WatchdogConfig)
    homing: HomingConfig = field(default_factory=HomingConfig)
    camera: CameraConfig | None = None
    attach_timeout_s: float = 5.0
    path: str | None = None
    simulation: SimulationConfig | None = None


_TOP = {"attach_timeout_s", "loop", "watchdog", "homing", "camera", "actuators", "description", "simulation"}
_SIMULATION = {"plant", "seed", "start_x_m"}
_LOOP = {"rate_hz", "kp_per_s", "deadband_m", "acceleration_duty_per_s", "encoder_interval_s"}
_WATCHDOG = {"command_timeout_s", "encoder_timeout_s", "stall_timeout_s", "stall_min_duty", "stall_min_m",
             "limit_margin_m"}
_HOMING = {"method", "speed_m_s", "timeout_s", "settle_s", "move_to_zero"}
_CAMERA = {"source", "width", "height", "fps", "exposure", "white_balance_k", "strict", "calibration_file"}
_ACTUATOR = {"name", "motor", "encoder", "counts_per_m", "motor_direction", "encoder_direction",
             "home_q_m", "q_min_m", "q_max_m", "max_speed_m_s"}
_MOTOR = {"serial", "channel", "hub_port"}
_HOMING_METHODS = ("end_stop", "none")


class _Reader:
    """Typed access to one TOML table; every error names the file and the field."""

    def __init__(self, table, where, path, allowed):
        self.path, self.where = path, where
        if not isinstance(table, dict):
            raise FileFormatError(path, where or None, f"expected a table, got {type(table).__name__}")
        unknown = set(table) - allowed
        if unknown:
            raise FileFormatError(path, where or None, f"unknown key(s) {sorted(unknown)}; allowed: {sorted(allowed)}")
        self.t = table

    def field(self, key):
        return f"{self.where}.{key}" if self.where else key

    def fail(self, key, problem):
        raise FileFormatError(self.path, self.field(key), problem)

    def number(self, key, default=None, *, lo=None, hi=None, lo_open=False, required=False):
        if key not in self.t:
            if required:
                self.fail(key, "missing (expected a number)")
            return default
        v = self.t[key]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            self.fail(key, f"expected a number {'>' if lo_open else '>='} {lo}, got {v!r}")
        if hi is not None and v > hi:
            self.fail(key, f"expected a number <= {hi}, got {v!r}")
        return float(v)

    def integer(self, key, default=None, *, lo=None, required=False, choices=None):
        if key not in self.t:
            if required:
                self.fail(key, "missing (expected an integer)")
            return default
        v = self.t[key]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {v!r}")
        if lo is not None and v < lo:
            self.fail(key, f"expected an integer >= {lo}, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(key, f"expected one of {list(choices)}, got {v!r}")
        return v

    def boolean(self, key, default):
        v = self.t.get(key, default)
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {v!r}")
        return v

    def string(self, key, default=None, *, choices=None):
        v = self.t.get(key, default)
        if v is None:
            return None
        if not isinstance(v, str) or not v:
            self.fail(key, f"expected a non-empty string, got {v!r}")
        if choices is not None and v not in choices:
            self.fail(key, f"expected one of {list(choices)}, got {v!r}")
        return v

    def table(self, key, allowed, *, required=False):
        if key not in self.t:
            if required:
                self.fail(key, "missing table")
            return _Reader({}, self.field(key), self.path, allowed)
        return _Reader(self.t[key], self.field(key), self.path, allowed)


def _address(r: _Reader, key: str) -> ChannelAddress:
    t = r.table(key, _MOTOR, required=True)
    hub = t.integer("hub_port", None, lo=-1)
    return ChannelAddress(serial=t.integer("serial", required=True, lo=-1),
                          channel=t.integer("channel", 0, lo=0),
                          hub_port=None if hub is None else hub)


def hardware_config_from_dict(data: dict, path=None, *, stroke: float = 0.150) -> HardwareConfig:
    """Validate a parsed rig TOML table (see ``docs/hardware.md``).

    Parameters
    ----------
    data : dict
        The parsed TOML document.
    path : str or Path, optional
        The file, for error messages.
    stroke : float
        Actuator stroke (m) the soft limits must fit in.

    Raises
    ------
    FileFormatError
        Naming the file and the field, for unknown keys and bad values.
    """
    top = _Reader(data, "", path, _TOP)
    lp = top.table("loop", _LOOP)
    loop = LoopConfig(
        rate_hz=lp.number("rate_hz", 100.0, lo=1.0, hi=1000.0),
        kp=lp.number("kp_per_s", 10.0, lo=0.0, lo_open=True),
        deadband=lp.number("deadband_m", 1e-4, lo=0.0),
        acceleration=lp.number("acceleration_duty_per_s", 50.0, lo=0.0, lo_open=True),
        encoder_interval_s=lp.number("encoder_interval_s", 0.02, lo=0.001, hi=1.0),
    )
    wd = top.table("watchdog", _WATCHDOG)
    watchdog = WatchdogConfig(
        command_timeout_s=wd.number("command_timeout_s", 1.0, lo=0.0, lo_open=True),
        encoder_timeout_s=wd.number("encoder_timeout_s", 0.5, lo=0.0, lo_open=True),
        stall_timeout_s=wd.number("stall_timeout_s", 0.5, lo=0.0, lo_open=True),
        stall_min_duty=wd.number("stall_min_duty", 0.3, lo=0.0, lo_open=True, hi=1.0),
        stall_min_m=wd.number("stall_min_m", 5e-5, lo=0.0),
        limit_margin_m=wd.number("limit_margin_m", 0.002, lo=0.0),
    )
    if watchdog.encoder_timeout_s <= 2 * loop.encoder_interval_s:
        wd.fail("encoder_timeout_s", f"must exceed twice loop.encoder_interval_s ({loop.encoder_interval_s} s), "
                                     f"got {watchdog.encoder_timeout_s}")
    hm = top.table("homing", _HOMING)
    homing = HomingConfig(
        method=hm.string("method", "end_stop", choices=_HOMING_METHODS),
        speed=hm.number("speed_m_s", 0.003, lo=0.0, lo_open=True),
        timeout_s=hm.number("timeout_s", 60.0, lo=0.0, lo_open=True),
        settle_s=hm.number("settle_s", 0.3, lo=0.0, lo_open=True),
        move_to_zero=hm.boolean("move_to_zero", True),
    )
    if homing.settle_s <= 2 * loop.encoder_interval_s:
        hm.fail("settle_s", f"must exceed twice loop.encoder_interval_s ({loop.encoder_interval_s} s), "
                            f"got {homing.settle_s}")
    camera = None
    if "camera" in data:
        cm = top.table("camera", _CAMERA)
        src = cm.t.get("source")
        if isinstance(src, bool) or not isinstance(src, (int, str)) or (isinstance(src, int) and src < 0) or src == "":
            cm.fail("source", f"expected a device index >= 0 or a URL/path string, got {src!r}")
        camera = CameraConfig(
            source=src,
            width=cm.integer("width", required=True, lo=1),
            height=cm.integer("height", required=True, lo=1),
            fps=cm.number("fps", required=True, lo=0.0, lo_open=True),
            exposure=cm.number("exposure"),
            white_balance=cm.number("white_balance_k", lo=1000.0, hi=15000.0),
            strict=cm.boolean("strict", False),
            calibration_file=_beside(cm.string("calibration_file"), path),
        )
    simulation = None
    if "simulation" in data:
        sm = top.table("simulation", _SIMULATION)
        simulation = SimulationConfig(plant=sm.string("plant", "spring"), seed=sm.integer("seed", 0, lo=0),
                                      start_x_m=sm.number("start_x_m", 0.01, lo=0.0, hi=stroke))
    acts_raw = data.get("actuators")
    if not isinstance(acts_raw, list) or not acts_raw:
        raise FileFormatError(path, "actuators", "expected at least one [[actuators]] table")
    actuators, names, channels = [], set(), {}
    for k, raw in enumerate(acts_raw):
        a = _Reader(raw, f"actuators[{k}]", path, _ACTUATOR)
        name = a.string("name", f"tendon{k + 1}")
        if name in names:
            a.fail("name", f"duplicate actuator name {name!r}")
        names.add(name)
        act = ActuatorConfig(
            name=name,
            motor=_address(a, "motor"),
            encoder=_address(a, "encoder"),
            counts_per_m=a.number("counts_per_m", required=True, lo=0.0, lo_open=True),
            motor_direction=a.integer("motor_direction", 1, choices=(1, -1)),
            encoder_direction=a.integer("encoder_direction", 1, choices=(1, -1)),
            home_q=a.number("home_q_m", -stroke / 2, hi=0.0),
            q_min=a.number("q_min_m", None, required=True),
            q_max=a.number("q_max_m", None, required=True),
            max_speed=a.number("max_speed_m_s", 0.0057, lo=0.0, lo_open=True),
        )
        if not act.q_min < act.q_max:
            a.fail("q_max_m", f"must exceed q_min_m ({act.q_min}), got {act.q_max}")
        if not act.q_min <= 0.0 <= act.q_max:
            # q = 0 is where homing leaves the actuator (and "none" zeroes it)
            a.fail("q_min_m" if act.q_min > 0 else "q_max_m",
                   f"the soft limits [{act.q_min}, {act.q_max}] m must contain q = 0")
        if act.q_min < act.home_q:
            a.fail("q_min_m", f"below the home end stop home_q_m = {act.home_q} m, got {act.q_min}")
        if act.q_max > act.home_q + stroke:
            a.fail("q_max_m", f"beyond the stroke: home_q_m + {stroke} m = {act.home_q + stroke:.4g} m, "
                              f"got {act.q_max}")
        for kind, addr in (("motor", act.motor), ("encoder", act.encoder)):
            if addr.serial == -1 and len(acts_raw) > 1:
                a.fail(kind, "serial = -1 (any board) is ambiguous with more than one actuator")
            key = (kind, addr.serial, addr.hub_port, addr.channel)
            if addr.serial >= 0 and key in channels:
                a.fail(kind, f"the same channel as {channels[key]}'s {kind} ({addr})")
            channels[key] = name
        actuators.append(act)
    return HardwareConfig(actuators=tuple(actuators), loop=loop, watchdog=watchdog, homing=homing,
                          camera=camera,
                          attach_timeout_s=top.number("attach_timeout_s", 5.0, lo=0.0, lo_open=True),
                          path=None if path is None else str(path), simulation=simulation)


def _beside(name, rig_file):
    """A relative file named in a rig file is found beside the rig file (an absolute one as it is)."""
    if name is None or rig_file is None or Path(name).is_absolute():
        return name
    return str(Path(rig_file).parent / name)


def load_hardware_config(path, *, stroke: float = 0.150) -> HardwareConfig:
    """Read and validate a hardware rig TOML file.

    Parameters
    ----------
    path : path
        The rig file.
    stroke : float
        Actuator stroke (m), bounds the soft limits.

    Returns
    -------
    HardwareConfig

    Raises
    ------
    FileFormatError
        The file is missing, not TOML, or a field is unknown or out of range
        (the message names the file and the field).
    """
    from tdcr.calib.robot import read_toml
    p = Path(path)
    return hardware_config_from_dict(read_toml(p, "no such rig file"), p, stroke=stroke)
