"""A FAKE of the phidget22 Python API, with simulated linear actuators behind it.

Used by the tests and by hardware-in-the-loop simulation (a rig file with a
``[simulation]`` table: :mod:`tdcr.control.rigs.hardware.sim` moves the
virtual plant with these actuators and renders its camera).

This is a stand-in, not the real library: the Phidget 1065 boards and their
actuators cannot be here (and the real package's native libphidget22 needs
libusb, absent here). It exists so that ``tdcr.control.rigs.hardware`` is tested
against the same API surface it uses on the real rig.

What of the real API it reproduces (checked against the sources of
``phidget22 1.26.20260821`` from PyPI: ``Phidget22/Phidget.py``,
``Devices/DCMotor.py``, ``Devices/Encoder.py``, ``PhidgetException.py``,
``ErrorCode.py``, ``ErrorEventCode.py``):

- the top-level names ``Phidget``, ``DCMotor``, ``Encoder``, ``PhidgetException``,
  ``ErrorCode``, ``ErrorEventCode`` (``FakeBench.api`` is a namespace with them,
  like ``import Phidget22``);
- ``ErrorCode`` / ``ErrorEventCode``: IntEnums with the real numeric values (a
  subset) and ``getName``;
- ``PhidgetException(code)`` with ``.code``, ``.details``, ``.description`` and
  the real ``__str__`` format;
- ``Phidget``: the constants ``ANY_SERIAL_NUMBER``, ``ANY_HUB_PORT``,
  ``ANY_CHANNEL``, ``INFINITE_TIMEOUT``, ``DEFAULT_TIMEOUT``; the methods
  ``setDeviceSerialNumber``/``getDeviceSerialNumber``, ``setHubPort``/``getHubPort``,
  ``setChannel``/``getChannel``, ``setOnAttachHandler(handler(ch))``,
  ``setOnDetachHandler(handler(ch))``, ``setOnErrorHandler(handler(ch, code, description))``,
  ``open()``, ``openWaitForAttachment(timeout_ms)``, ``close()``, ``getAttached()``,
  ``getIsOpen()``, ``getDeviceSKU()``;
- ``DCMotor``: ``setTargetVelocity``/``getTargetVelocity`` (duty cycle, bounded
  by +-``getMaxVelocity()`` = 1, else EPHIDGET_INVALIDARG), ``getVelocity`` (the
  duty after the acceleration ramp), ``setAcceleration``/``getAcceleration``/
  ``getMinAcceleration``/``getMaxAcceleration``, ``setDataInterval``/
  ``getDataInterval``/``getMinDataInterval``/``getMaxDataInterval``,
  ``getMinVelocity``/``getMaxVelocity``, ``enableFailsafe(failsafeTime)``/
  ``resetFailsafe()``/``getMinFailsafeTime``/``getMaxFailsafeTime``;
- ``Encoder``: ``getPosition``/``setPosition`` (int counts, a local offset like
  the real one), ``setPositionChangeTrigger``/``getPositionChangeTrigger``,
  ``setDataInterval``/``getDataInterval``/min/max, ``setOnPositionChangeHandler(
  handler(ch, positionChange, timeChange_ms, indexTriggered))`` fired every data
  interval from a library thread when the trigger is 0;
- ``DCMotor.setOnVelocityUpdateHandler`` is accepted but never fired (the rig
  does not use it);
- events come from another thread than the caller's, as in the real library;
- errors: ``openWaitForAttachment`` blocks for the timeout and raises
  EPHIDGET_TIMEOUT when no matching channel attaches (no board, detached,
  wrong serial/channel/hub port, already open elsewhere); calls that need the
  device raise EPHIDGET_NOTATTACHED when not attached (before open, after
  detach, after close); out-of-range values raise EPHIDGET_INVALIDARG.

Assumptions where the real behaviour of a 1065 is not in the sources (stated
so they can be checked on the rig):

- the 1065 has no board failsafe: ``enableFailsafe`` raises EPHIDGET_UNSUPPORTED
  (``FakeBoard(failsafe=True)`` models a board that has one, as the real
  docstring describes it: any call but a get resets the timer; on expiry the
  motor is disengaged, an EEPHIDGET_FAILSAFE error event fires and further
  calls raise EPHIDGET_FAILSAFE until the channel is reopened);
- acceleration range [0.1, 100] duty/s; data intervals [8, 60000] ms;
- a detached board's motor stops (its logic is USB-powered);
- ``close()`` fires the detach handler of an attached channel but does NOT
  stop the motor: the pessimistic choice, so that tests prove the rig zeroes
  the motors itself.

The simulated actuator: duty d in [-1, 1] ramped at the acceleration; speed
``d * speed`` (5.7 mm/s at d = 1); hard end stops at 0 and the stroke (0.150 m);
encoder counts ``round(encoder_sign * x * counts_per_m)``. Test hooks on
:class:`FakeBoard` / :class:`FakeBench`: ``detach``, ``reattach``, ``stall``,
``jam_at_end_stop``, ``freeze_encoder``, ``fire_error``.
"""

from __future__ import annotations

import threading
import time
import types
from enum import IntEnum


class ErrorCode(IntEnum):
    """Subset of the real ``Phidget22.ErrorCode`` (same values)."""

    EPHIDGET_OK = 0
    EPHIDGET_TIMEOUT = 3
    EPHIDGET_BUSY = 9
    EPHIDGET_UNSUPPORTED = 20
    EPHIDGET_INVALIDARG = 21
    EPHIDGET_UNEXPECTED = 28
    EPHIDGET_NOTATTACHED = 52
    EPHIDGET_CLOSED = 56
    EPHIDGET_FAILSAFE = 59

    @classmethod
    def getName(cls, val):
        try:
            return cls(val).name
        except ValueError:
            return None


class ErrorEventCode(IntEnum):
    """Subset of the real ``Phidget22.ErrorEventCode`` (same values)."""

    EEPHIDGET_OK = 4096
    EEPHIDGET_OVERTEMP = 4101
    EEPHIDGET_OVERCURRENT = 4102
    EEPHIDGET_OUTOFRANGE = 4103
    EEPHIDGET_BADPOWER = 4104
    EEPHIDGET_FAILSAFE = 4108
    EEPHIDGET_MOTORSTALL = 4111

    @classmethod
    def getName(cls, val):
        try:
            return cls(val).name
        except ValueError:
            return None


_DESCRIPTIONS = {
    ErrorCode.EPHIDGET_TIMEOUT: "Timed Out",
    ErrorCode.EPHIDGET_UNSUPPORTED: "Not Supported",
    ErrorCode.EPHIDGET_INVALIDARG: "Invalid Argument",
    ErrorCode.EPHIDGET_NOTATTACHED: "Device not Attached",
    ErrorCode.EPHIDGET_CLOSED: "Closed",
    ErrorCode.EPHIDGET_BUSY: "Resource Busy",
    ErrorCode.EPHIDGET_FAILSAFE: "Failsafe Triggered",
}


class PhidgetException(Exception):
    """Like the real one: ``PhidgetException(code)``; ``.code``, ``.details``, ``.description``."""

    def __init__(self, code):
        self.code = ErrorCode(code)
        self.description = _DESCRIPTIONS.get(self.code, self.code.name)
        self.details = ""

    def __str__(self):
        return f"PhidgetException 0x{self.code:02x} ({self.description})\n{self.details}"


def _raise(code, details=""):
    e = PhidgetException(code)
    e.details = details
    raise e


class FakeBoard:
    """A simulated 1065 board (one DCMotor channel 0, one Encoder channel 0) and its actuator.

    Parameters
    ----------
    serial : int
    x0 : float
        Initial rod position (m) in [0, stroke]; 0 is the release end stop.
    counts_per_m : float
    motor_sign : int
        +1 if positive duty moves x up (pulls the tendon).
    encoder_sign : int
        +1 if the counts increase with x.
    stroke, speed : float
        (m), (m/s) at duty 1.
    """

    sku = "1065"

    def __init__(self, bench, serial, *, x0=0.0, counts_per_m=200_000.0, motor_sign=1, encoder_sign=1,
                 stroke=0.150, speed=0.0057, failsafe=False):
        self.bench = bench
        self.failsafe_supported = failsafe
        self.failsafe_deadline = None   # monotonic time the failsafe trips unless reset
        self.failsafe_ms = None
        self.failsafe_tripped = False
        self.serial = serial
        self.x = float(x0)
        self.counts_per_m = counts_per_m
        self.motor_sign = motor_sign
        self.encoder_sign = encoder_sign
        self.stroke = stroke
        self.speed = speed
        self.attached = True
        self.stalled = False
        self.jammed_at_end = False
        self.encoder_frozen = False
        self.duty_target = 0.0
        self.duty = 0.0
        self.acceleration = 1.0        # duty/s, the board default (assumed)
        self.t = time.monotonic()
        self.frozen_counts = None
        self.channels = []              # open channel objects on this board
        self.duty_log = []              # (monotonic time, duty) of every setTargetVelocity

    # ---- physics
    def update(self, now=None):
        """Integrate the actuator up to ``now`` (the bench lock is held)."""
        now = time.monotonic() if now is None else now
        dt = now - self.t
        self.t = now
        if dt <= 0:
            return
        d0, d1 = self.duty, self.duty_target
        a = self.acceleration if d1 >= d0 else -self.acceleration
        t_ramp = abs(d1 - d0) / self.acceleration
        if t_ramp < dt:  # the ramp ends inside the step: trapezoid, then constant duty
            ds = d0 * t_ramp + 0.5 * a * t_ramp ** 2 + d1 * (dt - t_ramp)
            self.duty = d1
        else:
            ds = d0 * dt + 0.5 * a * dt ** 2
            self.duty = d0 + a * dt
        at_end = self.x <= 0.0 or self.x >= self.stroke
        if self.stalled or (self.jammed_at_end and at_end):
            return
        self.x = min(max(self.x + self.motor_sign * self.speed * ds, 0.0), self.stroke)

    def raw_counts(self):
        return int(round(self.encoder_sign * self.x * self.counts_per_m))

    # ---- test hooks
    def detach(self):
        """Unplug the board: both channels detach (handlers from a library thread); the motor stops."""
        with self.bench.lock:
            self.update()
            self.attached = False
            self.duty_target = self.duty = 0.0
            chans = [c for c in self.channels if c._attached]
            for c in chans:
                c._attached = False
        self.bench._fire([(c._onDetach, (c,)) for c in chans])

    def reattach(self):
        with self.bench.lock:
            self.attached = True

    def stall(self, stalled=True):
        """The motor turns no more (overload): duty is accepted, the rod does not move."""
        with self.bench.lock:
            self.update()
            self.stalled = stalled

    def jam_at_end_stop(self, jammed=True):
        """Once at an end stop, the rod stays there (stuck)."""
        with self.bench.lock:
            self.update()
            self.jammed_at_end = jammed

    def freeze_encoder(self, frozen=True):
        """The encoder stops updating: no events, ``getPosition`` returns a stale value."""
        with self.bench.lock:
            self.update()
            self.encoder_frozen = frozen
            self.frozen_counts = self.raw_counts() if frozen else None

    def fire_error(self, code, description):
        """The board reports an error event (e.g. EEPHIDGET_OVERCURRENT) on its motor channel."""
        chans = [c for c in self.channels if isinstance(c, DCMotor) and c._attached]
        self.bench._fire([(c._onError, (c, ErrorEventCode(code), description)) for c in chans])


class Phidget:
    """Base channel class (fake), see the module docstring."""

    ANY_SERIAL_NUMBER = -1
    ANY_HUB_PORT = -1
    ANY_CHANNEL = -1
    ANY_LABEL = None
    INFINITE_TIMEOUT = 0
    DEFAULT_TIMEOUT = 1000

    _bench: FakeBench = None      # set on the per-bench subclasses
    _kind = None

    def __init__(self):
        self._serial = Phidget.ANY_SERIAL_NUMBER
        self._hub_port = Phidget.ANY_HUB_PORT
        self._channel = Phidget.ANY_CHANNEL
        self._onAttach = self._onDetach = self._onError = None
        self._open = False
        self._attached = False
        self._board = None
        if self._bench is not None:
            self._bench.created.append(self)

    # ---- addressing (before open, as in the real library)
    def setDeviceSerialNumber(self, DeviceSerialNumber):
        self._serial = int(DeviceSerialNumber)

    def getDeviceSerialNumber(self):
        return self._board.serial if self._attached else self._serial

    def setHubPort(self, HubPort):
        self._hub_port = int(HubPort)

    def getHubPort(self):
        return self._hub_port

    def setChannel(self, Channel):
        self._channel = int(Channel)

    def getChannel(self):
        return 0 if self._attached else self._channel

    def getDeviceSKU(self):
        self._need_attached()
        return self._board.sku

    def setOnAttachHandler(self, handler):
        self._onAttach = handler

    def setOnDetachHandler(self, handler):
        self._onDetach = handler

    def setOnErrorHandler(self, handler):
        self._onError = handler

    def getAttached(self):
        return self._attached

    def getIsOpen(self):
        return self._open

    # ---- open / close
    def _match(self):
        b = self._bench
        for board in b.boards:
            if not board.attached:
                continue
            if self._serial not in (Phidget.ANY_SERIAL_NUMBER, board.serial):
                continue
            if self._hub_port != Phidget.ANY_HUB_PORT:  # a 1065 is a USB board: no hub ports
                continue
            if self._channel not in (Phidget.ANY_CHANNEL, 0):
                continue
            if any(type(c)._kind == self._kind and c is not self and c._attached for c in board.channels):
                continue  # already open elsewhere
            return board
        return None

    def open(self):
        self._open = True
        self._bench.opened.append(self)
        self._try_attach()

    def _try_attach(self):
        with self._bench.lock:
            if self._attached or not self._open:
                return False
            board = self._match()
            if board is None:
                return False
            self._board = board
            self._attached = True
            board.channels.append(self)
        self._bench._fire([(self._onAttach, (self,))])
        return True

    def openWaitForAttachment(self, timeout):
        if not isinstance(timeout, int) or timeout < 0:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"timeout must be a non-negative int (ms), got {timeout!r}")
        self.open()
        deadline = None if timeout == 0 else time.monotonic() + timeout / 1000
        while not self._attached:
            if deadline is not None and time.monotonic() >= deadline:
                _raise(ErrorCode.EPHIDGET_TIMEOUT, "no matching channel attached within the timeout "
                                                   f"(serial {self._serial}, hub port {self._hub_port}, "
                                                   f"channel {self._channel})")
            time.sleep(0.002)
            self._try_attach()

    def close(self):
        with self._bench.lock:
            was = self._attached
            self._open = False
            self._attached = False
            if self._board is not None and self in self._board.channels:
                self._board.channels.remove(self)
            self._bench.closed.append(self)
        if was:
            self._bench._fire([(self._onDetach, (self,))])

    def _need_attached(self):
        if not self._attached:
            _raise(ErrorCode.EPHIDGET_NOTATTACHED, f"{type(self).__name__} is not attached")


class DCMotor(Phidget):
    """DC motor channel of a 1065 (fake); velocities are duty cycles."""

    _kind = "DCMotor"

    def __init__(self):
        super().__init__()
        self._data_interval = 100
        self._onVelocityUpdate = None

    def setTargetVelocity(self, TargetVelocity):
        self._set_call()
        v = float(TargetVelocity)
        if not -1.0 <= v <= 1.0:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"TargetVelocity {v} outside [-1, 1]")
        with self._bench.lock:
            self._board.update()
            self._board.duty_target = v
            self._board.duty_log.append((time.monotonic(), v))

    def getTargetVelocity(self):
        self._need_attached()
        return self._board.duty_target

    def getVelocity(self):
        self._need_attached()
        with self._bench.lock:
            self._board.update()
            return self._board.duty

    def getMinVelocity(self):
        self._need_attached()
        return 0.0

    def getMaxVelocity(self):
        self._need_attached()
        return 1.0

    def setAcceleration(self, Acceleration):
        self._set_call()
        a = float(Acceleration)
        if not self.getMinAcceleration() <= a <= self.getMaxAcceleration():
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"Acceleration {a} outside [0.1, 100]")
        with self._bench.lock:
            self._board.update()
            self._board.acceleration = a

    def getAcceleration(self):
        self._need_attached()
        return self._board.acceleration

    def getMinAcceleration(self):
        self._need_attached()
        return 0.1

    def getMaxAcceleration(self):
        self._need_attached()
        return 100.0

    def setDataInterval(self, DataInterval):
        self._need_attached()
        if not 8 <= int(DataInterval) <= 60000:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"DataInterval {DataInterval} outside [8, 60000] ms")
        self._data_interval = int(DataInterval)

    def getDataInterval(self):
        self._need_attached()
        return self._data_interval

    def getMinDataInterval(self):
        self._need_attached()
        return 8

    def getMaxDataInterval(self):
        self._need_attached()
        return 60000

    def setOnVelocityUpdateHandler(self, handler):
        self._onVelocityUpdate = handler

    def _set_call(self):
        """Every call but a get: needs attachment, fails after a failsafe trip, resets the failsafe timer."""
        self._need_attached()
        b = self._board
        if b.failsafe_tripped:
            _raise(ErrorCode.EPHIDGET_FAILSAFE, "failsafe triggered: close and reopen the channel")
        if b.failsafe_ms is not None:
            b.failsafe_deadline = time.monotonic() + b.failsafe_ms / 1000

    def getMinFailsafeTime(self):
        self._need_attached()
        if not self._board.failsafe_supported:
            _raise(ErrorCode.EPHIDGET_UNSUPPORTED, "the 1065 has no failsafe")
        return 100

    def getMaxFailsafeTime(self):
        self._need_attached()
        if not self._board.failsafe_supported:
            _raise(ErrorCode.EPHIDGET_UNSUPPORTED, "the 1065 has no failsafe")
        return 30000

    def enableFailsafe(self, failsafeTime):
        self._need_attached()
        if not self._board.failsafe_supported:
            _raise(ErrorCode.EPHIDGET_UNSUPPORTED, "the 1065 has no failsafe")
        if not 100 <= int(failsafeTime) <= 30000:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"failsafeTime {failsafeTime} outside [100, 30000] ms")
        with self._bench.lock:
            self._board.failsafe_ms = int(failsafeTime)
            self._set_call()
        self._bench._ensure_event_thread()

    def resetFailsafe(self):
        self._need_attached()
        if self._board.failsafe_ms is None:
            _raise(ErrorCode.EPHIDGET_UNSUPPORTED if not self._board.failsafe_supported
                   else ErrorCode.EPHIDGET_UNEXPECTED, "no failsafe enabled")
        self._set_call()


class Encoder(Phidget):
    """Encoder channel of a 1065 (fake)."""

    _kind = "Encoder"

    def __init__(self):
        super().__init__()
        self._data_interval = 256
        self._trigger = 1
        self._offset = 0
        self._onPositionChange = None
        self._last_reported = None
        self._last_event_t = None

    def _counts(self):
        b = self._board
        b.update()
        raw = b.frozen_counts if b.encoder_frozen else b.raw_counts()
        return raw + self._offset

    def getPosition(self):
        self._need_attached()
        with self._bench.lock:
            return self._counts()

    def setPosition(self, Position):
        self._need_attached()
        with self._bench.lock:
            self._offset += int(Position) - self._counts()

    def setPositionChangeTrigger(self, PositionChangeTrigger):
        self._need_attached()
        if int(PositionChangeTrigger) < 0:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, "PositionChangeTrigger must be >= 0")
        self._trigger = int(PositionChangeTrigger)

    def getPositionChangeTrigger(self):
        self._need_attached()
        return self._trigger

    def setDataInterval(self, DataInterval):
        self._need_attached()
        if not 8 <= int(DataInterval) <= 60000:
            _raise(ErrorCode.EPHIDGET_INVALIDARG, f"DataInterval {DataInterval} outside [8, 60000] ms")
        self._data_interval = int(DataInterval)

    def getDataInterval(self):
        self._need_attached()
        return self._data_interval

    def getMinDataInterval(self):
        self._need_attached()
        return 8

    def getMaxDataInterval(self):
        self._need_attached()
        return 60000

    def setOnPositionChangeHandler(self, handler):
        self._onPositionChange = handler
        self._bench._ensure_event_thread()

    def _due_event(self, now):
        """(handler, args) if a PositionChange event is due at ``now`` (bench lock held)."""
        if not self._attached or self._onPositionChange is None or self._board.encoder_frozen:
            return None
        if self._last_event_t is None:
            self._last_event_t, self._last_reported = now, self._counts()
            return None
        if now - self._last_event_t < self._data_interval / 1000:
            return None
        c = self._counts()
        change = c - self._last_reported
        if self._trigger and abs(change) < self._trigger:
            return None
        dt_ms = (now - self._last_event_t) * 1000
        self._last_event_t, self._last_reported = now, c
        return (self._onPositionChange, (self, change, dt_ms, False))


class FakeBench:
    """The simulated rig: boards, and the fake ``Phidget22`` namespace bound to them.

    ``bench.api`` is what the rig gets as ``api``. ``created``, ``opened`` and
    ``closed`` list channel objects, for tests (a dry run creates none).
    """

    def __init__(self):
        self.lock = threading.RLock()
        self.boards: list[FakeBoard] = []
        self.created, self.opened, self.closed = [], [], []
        self._stop = threading.Event()
        self._thread = None
        self.api = types.SimpleNamespace(
            Phidget=Phidget, PhidgetException=PhidgetException, ErrorCode=ErrorCode,
            ErrorEventCode=ErrorEventCode,
            DCMotor=type("DCMotor", (DCMotor,), {"_bench": self}),
            Encoder=type("Encoder", (Encoder,), {"_bench": self}),
        )

    def add_board(self, serial, **kw) -> FakeBoard:
        b = FakeBoard(self, serial, **kw)
        self.boards.append(b)
        return b

    def board(self, serial) -> FakeBoard:
        return next(b for b in self.boards if b.serial == serial)

    def _fire(self, calls):
        """Run event handlers on another thread, like the library's event thread; wait for them."""
        calls = [(h, a) for h, a in calls if h is not None]
        if not calls:
            return
        t = threading.Thread(target=lambda: [h(*a) for h, a in calls], name="fake-phidget22-events")
        t.start()
        t.join()

    def _ensure_event_thread(self):
        if self._thread is None:  # one library thread for encoder events and failsafe timers
            self._thread = threading.Thread(target=self._event_loop, name="fake-phidget22-encoders", daemon=True)
            self._thread.start()

    def _event_loop(self):
        while not self._stop.wait(0.004):  # a 4 ms tick: finer than the 8 ms minimum data interval
            now = time.monotonic()
            with self.lock:
                due = [e for b in self.boards for c in list(b.channels) if isinstance(c, Encoder)
                       for e in [c._due_event(now)] if e is not None]
                for b in self.boards:
                    if b.failsafe_deadline is not None and not b.failsafe_tripped and now > b.failsafe_deadline:
                        b.update(now)
                        b.failsafe_tripped = True
                        b.duty_target = b.duty = 0.0  # the board disengages the motor by itself
                        due += [(c._onError, (c, ErrorEventCode.EEPHIDGET_FAILSAFE, "Failsafe condition detected"))
                                for c in b.channels if isinstance(c, DCMotor) and c._onError is not None]
            for h, args in due:
                try:
                    h(*args)
                except Exception as e:  # the real library prints and carries on
                    print(f"fake phidget22: exception in an event handler: {e!r}")

    def shutdown(self):
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=1.0)
