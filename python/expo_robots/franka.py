"""A Franka arm (Panda or FR3) through ``franky-control`` as a gymnasium
env: end-effector velocity control at a fixed control rate.

Action, 5 values in [-1, 1] (the layout of expo-ft's cube-pick): x, y, z
translation velocity (times ``max_speed`` m/s, base frame), yaw rate (times
``max_yaw_rate`` rad/s), gripper (as cube-pick's finger speed: < -0.5
closes, a grasp; > +0.5 opens; between holds). Every command passes :class:`expo_robots.safety.SafetyBox` first.

Observation: ``pixels/<camera>`` (uint8 size x size x 3) for each camera
and ``agent_pos`` (float32 [6]: x, y, z in m, yaw in rad, gripper width in
m, grasped flag). ``info["is_success"]`` is always false: on a real robot
the person labels outcomes (expo-ft's ``act`` labelling keys).

``reset`` moves to ``reset_joints`` (synchronously, at
``reset_dynamics``), opens the gripper and waits ``reset_wait_s`` so a
person can put the object back; the seed cannot randomise the world.
"""

import math
import sys
import time

import gymnasium as gym
import numpy as np

from .cameras import open_cameras
from .safety import SafetyBox

DEFAULT_RESET = [0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785]


class FrankaEnv(gym.Env):
    metadata = {"render_fps": 10, "render_modes": []}

    def __init__(
        self,
        host,
        cameras,
        image_size=64,
        control_hz=10,
        workspace_low=(0.30, -0.25, 0.02),
        workspace_high=(0.70, 0.25, 0.40),
        max_speed=0.10,
        max_yaw_rate=0.5,
        dynamics=0.1,
        reset_joints=DEFAULT_RESET,
        reset_dynamics=0.05,
        reset_wait_s=2.0,
        gripper_speed=0.05,
        gripper_force=20.0,
        gripper_open_width=0.08,
        time_limit=100,
    ):
        import franky

        self._franky = franky
        if not cameras:
            raise ValueError("FrankaEnv needs at least one camera (cameras = {name = {kind, device}})")
        self.robot = franky.Robot(host)
        self.robot.recover_from_errors()
        self.robot.relative_dynamics_factor = float(dynamics)
        self.gripper = franky.Gripper(host)
        self.box = SafetyBox(workspace_low, workspace_high, max_speed, max_yaw_rate)
        self.dt = 1.0 / float(control_hz)
        self.metadata = {"render_fps": int(control_hz), "render_modes": []}
        self.reset_joints = list(reset_joints)
        if len(self.reset_joints) != 7:
            raise ValueError(f"reset_joints must be 7 joint angles, got {len(self.reset_joints)}")
        self.reset_dynamics = float(reset_dynamics)
        self.reset_wait_s = float(reset_wait_s)
        self.gripper_speed, self.gripper_force = float(gripper_speed), float(gripper_force)
        self.gripper_open_width = float(gripper_open_width)
        self.time_limit = int(time_limit)
        self.cameras = open_cameras(cameras, image_size)
        spaces = {
            f"pixels/{c.name}": gym.spaces.Box(0, 255, (c.size, c.size, 3), np.uint8) for c in self.cameras
        }
        spaces["agent_pos"] = gym.spaces.Box(-np.inf, np.inf, (6,), np.float32)
        self.observation_space = gym.spaces.Dict(spaces)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (5,), np.float32)
        self._closed_gripper = False
        self._grasped = False
        self._grasp = None
        self._ticks = 0
        self._deadline = None

    # -- robot state ---------------------------------------------------
    def _pose(self):
        pose = self.robot.current_cartesian_state.pose.end_effector_pose
        p = np.asarray(pose.translation, dtype=np.float64)
        x, y, z, w = pose.quaternion
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return p, yaw

    def _observe(self):
        p, yaw = self._pose()
        state = np.array([p[0], p[1], p[2], yaw, self.gripper.width, float(self._grasped)], np.float32)
        obs = {f"pixels/{c.name}": c.read() for c in self.cameras}
        obs["agent_pos"] = state
        return obs

    # -- gymnasium -----------------------------------------------------
    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        f = self._franky
        try:
            self.robot.join_motion()
        except Exception as e:  # the last motion ended in a reflex or an error
            print(f"franka: the last motion ended with {e!r}; recovering", file=sys.stderr)
        self.robot.recover_from_errors()
        self.robot.move(f.JointMotion(self.reset_joints), relative_dynamics_factor=self.reset_dynamics)
        self.gripper.move(self.gripper_open_width, self.gripper_speed)
        self._closed_gripper = self._grasped = False
        self._ticks = 0
        time.sleep(self.reset_wait_s)
        self._deadline = time.monotonic() + self.dt
        return self._observe(), {"is_success": False}

    def step(self, action):
        f = self._franky
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (5,):
            raise ValueError(f"FrankaEnv takes 5 action values (vx, vy, vz, yaw rate, gripper), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"FrankaEnv refuses a non-finite action {a.tolist()}")
        a = np.clip(a, -1.0, 1.0)
        p, _ = self._pose()
        v, w = self.box.limit(p, a[:3] * self.box.max_speed, a[3] * self.box.max_yaw_rate, self.dt)
        # Held for a little more than one tick, so the arm never stops between
        # commands; the next tick's command preempts it.
        hold = f.Duration(int(1500 * self.dt))
        motion = f.CartesianVelocityMotion(f.Twist(v.tolist(), [0.0, 0.0, w]), duration=hold)
        try:
            self.robot.move(motion, asynchronous=True)
        except Exception as e:
            # A reflex (contact, a limit) stopped the arm: the episode ends
            # here, cut short, and the next reset recovers.
            print(f"franka: motion refused ({e!r}); the episode is cut short", file=sys.stderr)
            info = {"is_success": False, "safety_clamps": self.box.clamps, "robot_error": str(e)}
            return self._observe(), 0.0, False, True, info
        if a[4] < -0.5 and not self._closed_gripper:
            self._closed_gripper = True
            self._grasp = self.gripper.grasp_async(0.0, self.gripper_speed, self.gripper_force, epsilon_outer=1.0)
        elif a[4] > 0.5 and self._closed_gripper:
            self._closed_gripper = False
            self._grasped = False
            self.gripper.move_async(self.gripper_open_width, self.gripper_speed)
        if self._closed_gripper and self._grasp is not None and self._grasp.wait(0):
            self._grasped = bool(self._grasp.get())
            self._grasp = None
        # Hold the control rate.
        now = time.monotonic()
        if self._deadline is not None and now < self._deadline:
            time.sleep(self._deadline - now)
        self._deadline = max(self._deadline or now, time.monotonic()) + self.dt
        self._ticks += 1
        truncated = self._ticks >= self.time_limit
        info = {"is_success": False, "safety_clamps": self.box.clamps}
        return self._observe(), 0.0, False, truncated, info

    def close(self):
        try:
            self.robot.move(self._franky.CartesianVelocityStopMotion())
        finally:
            for c in self.cameras:
                c.close()
