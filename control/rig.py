"""The one rig interface a session drives: virtual, hardware or recorded.

A rig takes tendon displacement commands and gives samples: a camera frame,
what was commanded, what the encoders read and, for the virtual rig, the
ground truth. Sessions, the recording writer and replay only see this
interface; :class:`tdcr.control.virtual_rig.VirtualRig` is the simulated kind.
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import numpy as np

__all__ = ["RigSample", "Rig", "RIG_KINDS"]

RIG_KINDS = ("virtual", "hardware", "recorded")


@dataclass(frozen=True)
class RigSample:
    """One read of a rig.

    Attributes
    ----------
    t_s : float
        Time of the sample (s since start).
    frame : ndarray or None
        Camera image, BGR uint8 (H, W, 3), or None when the rig has no camera (renderer).
    q_cmd : ndarray, (n_tendons,)
        Last commanded tendon displacements (m, positive = pulled), as given.
    q_enc : ndarray, (n_tendons,)
        Encoder readings as tendon displacements (m).
    truth : dict or None
        Virtual rig only: ``tip`` (3,) the tip marker (docs/conventions.md),
        ``end`` (3,) the backbone's end, ``markers`` {name: (3,)}, all in the base
        frame (m), ``q_true`` (n_tendons,) tendon displacements after backlash
        (m), ``tensions`` (n_tendons,) (N), ``backbone`` (n_sections + 1, 4, 4) disk2base.
    """

    t_s: float
    frame: np.ndarray | None
    q_cmd: np.ndarray
    q_enc: np.ndarray
    truth: dict | None = None


class Rig(abc.ABC):
    """Interface of every rig; use as a context manager (``close()`` on exit).

    Attributes
    ----------
    kind : str
        One of :data:`RIG_KINDS`.
    robot : tdcr.calib.robot.Robot
        The nominal robot.
    fps : float
        Camera frame rate (Hz); one :meth:`read` per frame.
    camera : object or None
        The camera model (intrinsics, base2camera) or None.
    """

    kind: str
    robot: object
    fps: float
    camera: object | None = None

    @abc.abstractmethod
    def start(self) -> None:
        """Home the actuators and begin acquisition."""

    @abc.abstractmethod
    def command(self, t_s: float, q) -> None:
        """Command tendon displacements ``q`` (m, positive = pulled), shape (n_tendons,), at time ``t_s`` (s)."""

    @abc.abstractmethod
    def read(self) -> RigSample:
        """The next sample (blocks for hardware, advances simulated time by 1/fps for the virtual rig)."""

    @abc.abstractmethod
    def stop(self) -> None:
        """Stop moving (hold position)."""

    def close(self) -> None:
        """Release the rig; safe to call twice."""
        self.stop()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False
