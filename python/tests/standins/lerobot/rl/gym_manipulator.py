"""Stand-in for lerobot.rl.gym_manipulator (lerobot 0.4.4; see
../../README.md): a point end effector in metres, moved by LeRobot's
end-effector action ([dx, dy, dz] in [-1, 1] times the step sizes, then the
gripper in [0, 2]) and kept inside ``end_effector_bounds``; one camera,
``front``, whose red channel encodes x. Reward 1 (and done) within 1 cm of
``target``; a teleop intervention on step ``intervene_at_step``."""

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

from lerobot.processor import TransitionKey, create_transition
from lerobot.teleoperators.utils import TeleopEvents


@dataclass
class GymManipulatorConfig:
    env: object
    dataset: object = None
    mode: str | None = None
    device: str = "cpu"


class RobotEnv(gym.Env):
    def __init__(self, cfg):
        self.cfg = cfg
        self.action_space = gym.spaces.Box(
            low=np.array([-1, -1, -1, 0], np.float32), high=np.array([1, 1, 1, 2], np.float32), dtype=np.float32
        )
        self.start = np.array(cfg.robot.start, np.float64)
        self.p = self.start.copy()
        self.gripper = 0.0
        self.steps = 0
        self.closed = False

    def _obs(self):
        img = np.zeros((48, 48, 3), np.uint8)
        img[..., 0] = np.uint8(np.clip(self.p[0], 0.0, 1.0) * 255)
        return {"agent_pos": np.array([*self.p, self.gripper], np.float32), "pixels": {"front": img}}

    def reset(self, seed=None, options=None):
        self.p = self.start.copy()
        self.steps = 0
        return self._obs(), {TeleopEvents.IS_INTERVENTION: False}

    def step(self, target):
        self.p = np.asarray(target[:3], np.float64)
        self.gripper = float(target[3])
        self.steps += 1
        return self._obs(), 0.0, False, False, {TeleopEvents.IS_INTERVENTION: False}

    def get_raw_joint_positions(self):
        return {"x.pos": self.p[0], "y.pos": self.p[1], "z.pos": self.p[2]}

    def close(self):
        self.closed = True


class _Pipeline:
    def __init__(self, fn):
        self.fn = fn
        self.resets = 0

    def __call__(self, data):
        return self.fn(data)

    def reset(self):
        self.resets += 1


def make_robot_env(cfg):
    return RobotEnv(cfg), object()


def make_processors(env, teleop_device, cfg, device="cpu"):
    ik = cfg.processor.inverse_kinematics
    steps = np.array([ik.end_effector_step_sizes[k] for k in "xyz"], np.float64)
    bounds = ik.end_effector_bounds
    limit = int(cfg.processor.reset.control_time_s * cfg.fps)

    def action_fn(t):
        a = np.asarray(t[TransitionKey.ACTION], np.float64)
        target = np.clip(env.p + a[:3] * steps, bounds["min"], bounds["max"])
        out = dict(t)
        out[TransitionKey.ACTION] = np.array([*target, a[3]], np.float32)
        out[TransitionKey.INFO] = {TeleopEvents.IS_INTERVENTION: env.steps + 1 == cfg.intervene_at_step}
        reached = np.linalg.norm(target - np.asarray(cfg.target)) < 0.01
        out[TransitionKey.REWARD] = 1.0 if reached else 0.0
        out[TransitionKey.DONE] = bool(reached)
        out[TransitionKey.TRUNCATED] = env.steps + 1 >= limit
        return out

    def env_fn(t):
        obs = t[TransitionKey.OBSERVATION]
        img = obs["pixels"]["front"].astype(np.float32) / 255.0
        out = dict(t)
        out[TransitionKey.OBSERVATION] = {
            "observation.images.front": np.transpose(img, (2, 0, 1))[None],
            "observation.state": obs["agent_pos"][None],
        }
        return out

    return _Pipeline(env_fn), _Pipeline(action_fn)


def step_env_and_process_transition(env, transition, action, env_processor, action_processor):
    transition[TransitionKey.ACTION] = action
    transition[TransitionKey.OBSERVATION] = env.get_raw_joint_positions()
    processed = action_processor(transition)
    obs, reward, terminated, truncated, info = env.step(processed[TransitionKey.ACTION])
    new_info = dict(processed[TransitionKey.INFO])
    new_info.update({k: v for k, v in info.items() if k != TeleopEvents.IS_INTERVENTION or v})
    new = create_transition(
        observation=obs,
        action=processed[TransitionKey.ACTION],
        reward=reward + processed[TransitionKey.REWARD],
        done=terminated or processed[TransitionKey.DONE],
        truncated=truncated or processed[TransitionKey.TRUNCATED],
        info=new_info,
        complementary_data=dict(processed[TransitionKey.COMPLEMENTARY_DATA]),
    )
    return env_processor(new)
