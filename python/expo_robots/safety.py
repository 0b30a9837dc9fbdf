"""The robot-side safety box: every command is limited here before it
reaches the robot, whatever the learner sent (the learner's own clamps,
``[actor.safety]``, come first; this is the second line)."""

import math

import numpy as np


class SafetyBox:
    """An end-effector box and speed limits.

    ``low``/``high`` are the box corners in metres (robot base frame);
    ``max_speed`` the largest translation speed in m/s; ``max_yaw_rate`` in
    rad/s. A command that would leave the box within one tick has its
    outward components zeroed (the arm may still move along the wall or
    back in); a NaN or infinite command is refused with ``ValueError``.
    """

    def __init__(self, low, high, max_speed, max_yaw_rate):
        self.low = np.asarray(low, dtype=np.float64)
        self.high = np.asarray(high, dtype=np.float64)
        if self.low.shape != (3,) or self.high.shape != (3,):
            raise ValueError(f"workspace low/high must be 3 values each, got {low!r} and {high!r}")
        if not np.all(self.low < self.high):
            raise ValueError(f"workspace low {low!r} must be below high {high!r} on every axis")
        if not (max_speed > 0 and math.isfinite(max_speed)):
            raise ValueError(f"max_speed must be a positive number of m/s, got {max_speed!r}")
        if not (max_yaw_rate >= 0 and math.isfinite(max_yaw_rate)):
            raise ValueError(f"max_yaw_rate must be >= 0 rad/s, got {max_yaw_rate!r}")
        self.max_speed = float(max_speed)
        self.max_yaw_rate = float(max_yaw_rate)
        self.clamps = 0

    def limit(self, position, velocity, yaw_rate, dt):
        """The (velocity [3], yaw rate) to send, from the end effector's
        ``position`` [3] (m) and the commanded ones, for a tick of ``dt`` s."""
        v = np.asarray(velocity, dtype=np.float64).copy()
        if v.shape != (3,) or not np.all(np.isfinite(v)) or not math.isfinite(yaw_rate):
            raise ValueError(f"refusing a non-finite or mis-shaped command: velocity {velocity!r}, yaw rate {yaw_rate!r}")
        clamped = False
        speed = float(np.linalg.norm(v))
        if speed > self.max_speed:
            v *= self.max_speed / speed
            clamped = True
        p = np.asarray(position, dtype=np.float64)
        nxt = p + v * dt
        out = ((nxt < self.low) & (v < 0)) | ((nxt > self.high) & (v > 0))
        if np.any(out):
            v[out] = 0.0
            clamped = True
        w = float(np.clip(yaw_rate, -self.max_yaw_rate, self.max_yaw_rate))
        if w != yaw_rate:
            clamped = True
        self.clamps += int(clamped)
        return v, w
