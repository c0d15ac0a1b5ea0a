"""nrio: neural ranging-inertial odometry.

Frames: W world (z up, against gravity), B body (= IMU frame), N nominal (anchor centroid + PCA).
All quantities are SI: metres, seconds, radians, m/s^2, rad/s.
"""

__version__ = "0.1.0"
