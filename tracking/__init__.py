"""tdcr.tracking: seeing the robot (OpenCV, filterpy).

Camera models and calibration, colour-marker detection, the tip Kalman filter
and video input/output. Knows nothing of the robot model (tdcr.calib) or of
rigs and sessions (tdcr.control): it is handed marker colours and planes.
"""
