"""A live camera for the hardware rig: OpenCV VideoCapture with settings locked and checked.

Sits between the camera and :class:`tdcr.control.rigs.hardware.HardwareRig`'s
``read()``. Two things the field taught (docs/hardware.md):

- lock exposure and white balance, or the marker colours drift with the
  auto loops; and check that the backend accepted each setting, because
  ``VideoCapture.set`` returns True on backends that then ignore the value;
- keep only the newest frame, in a grabber thread, with a timestamp: a
  consumer slower than the camera must see the present, not a queue of the
  past (the driver's own buffer is shrunk too, where the backend allows).

The source is a device index, a URL, or a video file (a file plays at the
requested fps, like a camera would; used by the tests).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
from tdcr.control.exceptions import InputError, RigFault

__all__ = ["LiveCamera", "SettingCheck"]

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class SettingCheck:
    """One property set on the capture and read back.

    ``accepted`` is whether the read-back value matches the requested one.

    Attributes
    ----------
    name : str
        The setting (exposure, white balance).
    requested : float
    set_returned : bool
        What the backend's set() said.
    read_back : float
    accepted : bool
        The value read back is the one requested.
    """

    name: str
    requested: float
    set_returned: bool
    read_back: float
    accepted: bool


class LiveCamera:
    """A camera (or a video file) read by a grabber thread that keeps only the newest frame.

    Parameters
    ----------
    source : int or str
        Device index, URL, or path of a video file.
    width, height : int
        Resolution (px). Not accepted by the backend: always an error (the
        camera model is calibrated for one resolution).
    fps : float
        Frame rate (Hz).
    exposure : float, optional
        Manual exposure in the backend's units (V4L2: 100 us); sets auto
        exposure off. None leaves exposure alone.
    white_balance : float, optional
        White balance temperature (K); sets auto white balance off.
    strict : bool
        Raise (instead of warning) when fps, exposure or white balance is not
        accepted.
    clock : callable
        Monotonic time source (s) for the frame timestamps.

    Attributes
    ----------
    checks : tuple of SettingCheck
        Every setting, what was asked and what the backend reports.
    grabbed, dropped : int
        Frames read by the grabber, and frames overwritten before anyone took them.
    """

    def __init__(self, source, width: int, height: int, fps: float, exposure=None, white_balance=None, *,
                 strict: bool = False, clock=time.monotonic):
        if isinstance(source, bool) or not isinstance(source, (int, str)):
            raise InputError(f"camera source must be a device index or a URL/path, got {source!r}")
        if not (int(width) > 0 and int(height) > 0 and fps > 0):
            raise InputError(f"camera width, height and fps must be > 0, got {width}, {height}, {fps}")
        self.source = source
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.exposure, self.white_balance = exposure, white_balance
        self.strict = strict
        self._clock = clock
        self._is_file = isinstance(source, str) and Path(source).is_file()
        self._cap = None
        self._thread = None
        self._stop = threading.Event()
        self._cond = threading.Condition()
        self._frame = None
        self._t = None
        self._taken = True
        self._error = None
        self.checks: tuple[SettingCheck, ...] = ()
        self.grabbed = 0
        self.dropped = 0

    # ------------------------------------------------------------- settings
    def _set(self, prop, name, value, tol, accepted_values=None):
        ok = bool(self._cap.set(prop, float(value)))
        got = float(self._cap.get(prop))
        if accepted_values is not None:
            accepted = any(abs(got - v) <= tol for v in accepted_values)
        else:
            accepted = abs(got - float(value)) <= tol
        return SettingCheck(name, float(value), ok, got, accepted)

    def _apply_settings(self):
        cap = self._cap
        backend = cap.getBackendName() if hasattr(cap, "getBackendName") else "?"
        checks = []
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # where supported, the driver keeps one frame too
        checks.append(self._set(cv2.CAP_PROP_FRAME_WIDTH, "CAP_PROP_FRAME_WIDTH", self.width, 0.5))
        checks.append(self._set(cv2.CAP_PROP_FRAME_HEIGHT, "CAP_PROP_FRAME_HEIGHT", self.height, 0.5))
        checks.append(self._set(cv2.CAP_PROP_FPS, "CAP_PROP_FPS", self.fps, 0.01 * self.fps + 0.01))
        if self.exposure is not None:
            # Manual exposure is 1 on V4L2 and 0.25 on DirectShow/MSMF (OpenCV's two conventions).
            manual = 1.0 if backend == "V4L2" else 0.25
            checks.append(self._set(cv2.CAP_PROP_AUTO_EXPOSURE, "CAP_PROP_AUTO_EXPOSURE", manual, 1e-3,
                                    accepted_values=(manual,)))
            checks.append(self._set(cv2.CAP_PROP_EXPOSURE, "CAP_PROP_EXPOSURE", self.exposure,
                                    max(1e-3, 0.02 * abs(self.exposure))))
        if self.white_balance is not None:
            checks.append(self._set(cv2.CAP_PROP_AUTO_WB, "CAP_PROP_AUTO_WB", 0.0, 1e-3))
            checks.append(self._set(cv2.CAP_PROP_WB_TEMPERATURE, "CAP_PROP_WB_TEMPERATURE", self.white_balance,
                                    max(1.0, 0.02 * self.white_balance)))
        self.checks = tuple(checks)
        for c in checks:
            if c.accepted:
                log.info("camera %r: %s = %g accepted", self.source, c.name, c.read_back)
                continue
            msg = (f"camera {self.source!r} ({backend}): {c.name} = {c.requested:g} was not accepted "
                   f"(set() returned {c.set_returned}, reads back {c.read_back:g})")
            if c.name in ("CAP_PROP_FRAME_WIDTH", "CAP_PROP_FRAME_HEIGHT") or self.strict:
                raise RigFault(msg)
            log.warning(msg)

    # -------------------------------------------------------------- running
    def start(self):
        """Open the source, lock and check the settings, read one frame, start the grabber.

        Raises
        ------
        RigFault
            The source did not open, a setting was refused (see ``strict``),
            or no first frame came.
        """
        if self._thread is not None:
            return
        self._cap = cv2.VideoCapture(self.source)
        if not self._cap.isOpened():
            self._cap.release()
            raise RigFault(f"camera {self.source!r} did not open")
        try:
            self._apply_settings()
            ok, frame = self._cap.read()
            if not ok or frame is None:
                raise RigFault(f"camera {self.source!r} opened but gave no frame")
            if frame.shape[:2] != (self.height, self.width):
                raise RigFault(f"camera {self.source!r} gives {frame.shape[1]}x{frame.shape[0]} frames, "
                               f"not the {self.width}x{self.height} requested")
        except BaseException:
            self._cap.release()
            raise
        self._publish(frame)
        self._stop.clear()
        self._thread = threading.Thread(target=self._grab, name=f"tdcr-camera-{self.source}", daemon=True)
        self._thread.start()

    def _publish(self, frame):
        t = self._clock()
        with self._cond:
            if not self._taken:
                self.dropped += 1
            self._frame, self._t, self._taken = frame, t, False
            self.grabbed += 1
            self._cond.notify_all()

    def _grab(self):
        period = 1.0 / self.fps
        nxt = time.monotonic() + period
        fails = 0
        while not self._stop.is_set():
            if self._is_file:
                # A file reads as fast as the disk allows; pace it like a camera.
                if self._stop.wait(max(0.0, nxt - time.monotonic())):
                    break
                nxt += period
            ok, frame = self._cap.read()
            if ok and frame is not None:
                fails = 0
                self._publish(frame)
                continue
            fails += 1
            if self._is_file or fails >= 10:
                with self._cond:
                    self._error = (f"camera {self.source!r}: end of the video" if self._is_file
                                   else f"camera {self.source!r}: {fails} failed reads in a row")
                    self._cond.notify_all()
                return
            time.sleep(0.01)

    def latest(self):
        """The newest frame and its timestamp (clock s): ``(t_s, frame)``; ``(None, None)`` before the first."""
        with self._cond:
            self._taken = True
            return self._t, self._frame

    def wait_newer(self, after_t=None, timeout: float = 1.0):
        """The newest frame with a timestamp later than ``after_t``, waiting up to ``timeout`` s.

        Returns
        -------
        (float, ndarray)
            Timestamp (clock s) and BGR frame.

        Raises
        ------
        RigFault
            No newer frame within the timeout, or the grabber stopped.
        """
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._t is None or (after_t is not None and self._t <= after_t):
                if self._error is not None:
                    raise RigFault(self._error)
                left = deadline - time.monotonic()
                if left <= 0:
                    raise RigFault(f"camera {self.source!r}: no new frame within {timeout:.2f} s")
                self._cond.wait(left)
            self._taken = True
            return self._t, self._frame

    @property
    def error(self):
        """Why the grabber stopped, or None."""
        return self._error

    def close(self):
        """Stop the grabber and release the device; idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None
        if self._cap is not None:
            self._cap.release()
            self._cap = None

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc):
        self.close()
        return False

