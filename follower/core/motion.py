"""What the vehicles, the simulator and the fence share about motion: gravity, the tilt law, the
control period.

A multirotor's autopilot flies a commanded tilt; a level-flying tilt gives g * tan(tilt) of horizontal
acceleration along its axis, so a commanded acceleration a becomes the tilt atan(a / g).
"""

from __future__ import annotations

import numpy as np

# m/s^2. Local gravity is 9.78-9.83; 9.81 is what the simulator and the Bebop link have always used and
# what every simulated figure (the demo, the closed loop, the datasets' flights) was made with. The
# autopilots' 9.80665 differs by 0.04 %, far below the tilt they resolve.
GRAVITY = 9.81
RATE_HZ = 30.0  # the control rate: the camera's frame rate, one command per frame
CONTROL_PERIOD = 1.0 / RATE_HZ  # s, one command is held this long


def tilt_for(acceleration):
    """The tilt (rad) that gives a horizontal acceleration (m/s^2), per axis; arrays work elementwise."""
    return np.arctan(np.asarray(acceleration, dtype=np.float64) / GRAVITY)


def acceleration_for(tilt):
    """The horizontal acceleration (m/s^2) a tilt (rad) gives, per axis: the inverse of tilt_for."""
    return GRAVITY * np.tan(np.asarray(tilt, dtype=np.float64))
