"""Photograph the simulated rig's camera: board views for ``tdcr camera calibrate``, the base board for ``locate``.

The rehearsal of docs/hardware.md's steps 3 and 4 without a camera: the
renderer stands in for the lab's camera (the same one hardware_rig.sim.toml
renders), so the calibration files it yields are made the way a lab makes
its own. Usage::

    python docs/hardware_sim/render_views.py VIEWS_DIR [--views 14] [--seed 7]

writes VIEWS_DIR/board_00.png ... (a 9x6-corner, 25 mm chessboard at varied
poses) and VIEWS_DIR/base.png (the 12 mm chessboard of board2base.toml).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np

from tdcr.calib import builtin_robot
from tdcr.control.rigs.virtual import virtual_cameras
from tdcr.control.sim.render import SceneRenderer, board_pose
from tdcr.tracking.camera import Chessboard, default_target


def main() -> None:
    """Render the views (see the module docstring)."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--views", type=int, default=14)
    ap.add_argument("--seed", type=int, default=7)
    args = ap.parse_args()
    robot = builtin_robot()
    camera = virtual_cameras(robot, 1)[0]             # the camera hardware_rig.sim.toml renders (seed 0)
    renderer = SceneRenderer(camera, robot, seed=0)
    args.out.mkdir(parents=True, exist_ok=True)
    board = Chessboard(9, 6, 0.025)
    rng = np.random.default_rng(args.seed)
    for k in range(args.views):
        cv2.imwrite(str(args.out / f"board_{k:02d}.png"), renderer.render_board_view(board, board_pose(rng, board)))
    target = default_target(robot.length, robot.markers[0].offset[1])
    cv2.imwrite(str(args.out / "base.png"), renderer.render_target(target))
    print(f"wrote {args.views} board views and base.png into {args.out}")


if __name__ == "__main__":
    main()
