"""The Phidget side of the hardware rig: loading phidget22, the P position loop, error text.

The 1065's DCMotor channel takes a target duty cycle in [-1, 1] (no position
mode), so the position loop runs in software; :func:`duty_from_error` is that
loop's pure core.
"""

from __future__ import annotations

import numpy as np
from tdcr.control.exceptions import RigFault

__all__ = ["import_phidget22", "duty_from_error", "phidget_error_text"]

def import_phidget22():
    """The real ``Phidget22`` package, with its native library loaded.

    Raises
    ------
    RigFault
        With install instructions when the package or the vendor's native
        library (libphidget22, which needs libusb-1.0) is missing.
    """
    try:
        import Phidget22
    except ImportError as e:
        raise RigFault("the hardware rig needs phidget22: pip install 'tdcr[hardware]', and the vendor's "
                       f"Phidget22 library (https://www.phidgets.com/docs/OS_-_Linux) ({e})") from None
    try:
        # The package loads libphidget22 lazily; load it now so a missing native
        # library is reported here, not half-way through opening channels.
        Phidget22.Phidget.getLibraryVersion()
    except OSError as e:
        raise RigFault("phidget22 is installed but its native library could not be loaded: install the vendor's "
                       "libphidget22 and libusb-1.0 (https://www.phidgets.com/docs/OS_-_Linux) "
                       f"({e})") from None
    return Phidget22


def duty_from_error(error, kp, deadband, max_speed, full_speed):
    """Duty cycle of the P position loop, per actuator (pure function).

    ``v = clip(kp e, -max_speed, max_speed)``, 0 where ``|e| < deadband``;
    ``duty = v / full_speed`` (full_speed: actuator speed at duty 1).

    Parameters
    ----------
    error : array_like, shape (n,)
        Target minus encoder position, in the pull direction (m).
    kp : float
        Gain (1/s).
    deadband : float
        (m).
    max_speed : array_like, shape (n,)
        Speed limits (m/s).
    full_speed : float
        (m/s).

    Returns
    -------
    ndarray, shape (n,)
        Duty cycles in [-1, 1], positive = pull (before the motor direction sign).
    """
    e = np.asarray(error, dtype=np.float64)
    v = np.clip(kp * e, -np.asarray(max_speed), np.asarray(max_speed))
    v = np.where(np.abs(e) < deadband, 0.0, v)
    return np.clip(v / full_speed, -1.0, 1.0)


def phidget_error_text(e) -> str:
    """A PhidgetException (real or fake) as one line: code name and details.

    Parameters
    ----------
    e : Exception
        A PhidgetException (real or fake).

    Returns
    -------
    str
    """
    code = getattr(e, "code", None)
    name = getattr(type(code), "getName", None)
    try:
        cname = name(code) if name else str(code)
    except Exception:  # a real ErrorCode.getName on an unknown code returns None; never fail while reporting
        cname = str(code)
    det = (getattr(e, "details", "") or getattr(e, "description", "") or "").strip().splitlines()
    return f"{cname}" + (f": {det[0]}" if det else "")
