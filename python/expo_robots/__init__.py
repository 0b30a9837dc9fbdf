"""Real robots as gymnasium envs for expo-ft's gymnasium bridge.

Importing this package registers:

- ``expo_robots/Franka-v0`` (:mod:`expo_robots.franka`): a Franka arm
  through the ``franky-control`` package, end-effector velocity control at
  a fixed rate, OpenCV or RealSense cameras;
- ``expo_robots/LeRobot-v0`` (:mod:`expo_robots.lerobot_env`): LeRobot's
  ``gym_manipulator`` real-robot env (SO-100/101, Koch, ...) with its
  processors (end-effector action space through its inverse kinematics).

Both speak the action layout of expo-ft's cube-pick task (translation
velocity, yaw rate, gripper, each in [-1, 1]), so the intervention devices'
action maps and the safety clamps of ``[actor.safety]`` carry over; both
also enforce their own safety box and speed limit (:mod:`expo_robots.safety`)
on the robot side, whatever the learner sends. docs/real-robots.md has the
wiring, the limits to set and the resets.
"""

import gymnasium as gym

gym.register("expo_robots/Franka-v0", entry_point="expo_robots.franka:FrankaEnv")
gym.register("expo_robots/LeRobot-v0", entry_point="expo_robots.lerobot_env:LeRobotEnv")
