"""tdcr.tracking: seeing the robot (OpenCV, filterpy).

Camera models and calibration, marker appearances and their detectors
(colour discs, ArUco squares, behind the :mod:`~tdcr.tracking.detectors`
registry), the tip Kalman filter and video input/output. Knows nothing of the
robot model (tdcr.calib) or of rigs and sessions (tdcr.control): it is handed
marker appearances, sizes and planes.
"""
