"""Stand-in for franky-control (see ../README.md)."""

import numpy as np

LOG = []


class Duration:
    def __init__(self, ms):
        self.ms = ms


class Twist:
    def __init__(self, linear=(0.0, 0.0, 0.0), angular=(0.0, 0.0, 0.0)):
        self.linear, self.angular = list(linear), list(angular)


class CartesianVelocityMotion:
    def __init__(self, twist, duration=None):
        self.twist, self.duration = twist, duration


class CartesianVelocityStopMotion:
    pass


class JointMotion:
    def __init__(self, q):
        self.q = list(q)


class _Pose:
    def __init__(self, p, yaw):
        self.translation = list(p)
        self.quaternion = [0.0, 0.0, float(np.sin(yaw / 2)), float(np.cos(yaw / 2))]


class _PoseHolder:
    def __init__(self, p, yaw):
        self.end_effector_pose = _Pose(p, yaw)


class _CartesianState:
    def __init__(self, p, yaw):
        self.pose = _PoseHolder(p, yaw)


HOME = (0.5, 0.0, 0.2)
# Below this height the stand-in's arm "touches" something (a reflex).
FLOOR = 0.005


class ControlException(Exception):
    pass


class Robot:
    def __init__(self, host):
        self.host = host
        self.p = np.array(HOME, dtype=np.float64)
        self.yaw = 0.0
        self.relative_dynamics_factor = 1.0

    def recover_from_errors(self):
        LOG.append(("recover",))

    def join_motion(self):
        pass

    @property
    def current_cartesian_state(self):
        return _CartesianState(self.p, self.yaw)

    def move(self, motion, asynchronous=False, relative_dynamics_factor=1.0):
        if isinstance(motion, JointMotion):
            self.p = np.array(HOME, dtype=np.float64)
            self.yaw = 0.0
            LOG.append(("joint", motion.q))
        elif isinstance(motion, CartesianVelocityMotion):
            if self.p[2] + motion.twist.linear[2] * motion.duration.ms / 1500.0 < FLOOR:
                # As libfranka's reflex on contact: the motion is refused.
                raise ControlException("cartesian_reflex: the end effector touched the floor")
            tick = motion.duration.ms / 1000.0 / 1.5
            self.p = self.p + np.array(motion.twist.linear) * tick
            self.yaw += motion.twist.angular[2] * tick
            LOG.append(("twist", motion.twist.linear, motion.twist.angular, asynchronous))
        else:
            LOG.append(("stop",))


class _Future:
    def __init__(self, value):
        self.value = value

    def wait(self, timeout):
        return True

    def get(self):
        return self.value


class Gripper:
    def __init__(self, host):
        self.width = 0.08

    def move(self, width, speed):
        self.width = width
        return True

    def move_async(self, width, speed):
        self.width = width
        return _Future(True)

    def grasp_async(self, width, speed, force, epsilon_outer=0.005):
        self.width = 0.04
        return _Future(True)
