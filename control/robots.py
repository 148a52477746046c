"""Robot files with their markers' appearance: tdcr.calib and tdcr.tracking composed.

tdcr.calib reads where each marker sits and keeps the rest of its table
(colour, ArUco id, size) uninterpreted; tdcr.tracking.appearance reads that
rest. The two packages never import each other, so this is where a robot
file is checked whole: :func:`open_robot` is what the CLI loads robots with,
so a bad appearance key fails with the file and field named, before any
long work starts.
"""

from __future__ import annotations

from tdcr.calib.robot import Robot, load_robot
from tdcr.tracking.appearance import appearance_from_dict

__all__ = ["open_robot", "marker_appearances"]


def marker_appearances(robot: Robot, path=None) -> dict:
    """Each marker's appearance, parsed from its table.

    Parameters
    ----------
    robot : Robot
    path : path or None
        The robot file, for error messages.

    Returns
    -------
    dict name -> ColourDisc or ArucoSquare
        In the robot's marker order.

    Raises
    ------
    tdcr.tracking.exceptions.FileFormatError
        A marker's appearance keys are wrong (the message names ``markers[k].key``).
    """
    return {m.name: appearance_from_dict(m.appearance, f"markers[{k}]", path) for k, m in enumerate(robot.markers)}


def open_robot(spec) -> Robot:
    """A robot file or built-in robot name, with every marker's appearance checked.

    Parameters
    ----------
    spec : str or path
        A robot TOML file or a built-in name (``mosqueda2018``, ``mosqueda2018_aruco``, ...).

    Returns
    -------
    Robot
    """
    robot = load_robot(spec)
    from pathlib import Path
    marker_appearances(robot, spec if Path(spec).exists() else f"{spec} (built-in)")
    return robot
