"""LeRobot's real-robot env (``lerobot.rl.gym_manipulator``, LeRobot 0.4.x)
as a gymnasium env for expo-ft's bridge: SO-100/101, Koch and the other
arms LeRobot drives, with its cameras, its end-effector action space
(inverse kinematics, end-effector bounds) and its time limit and reward
classifier, all from the same JSON config a LeRobot user passes to
``python -m lerobot.rl.gym_manipulator --config_path``.

- Action: LeRobot's, unchanged (``[dx, dy, dz]`` in [-1, 1] times its
  ``end_effector_step_sizes``, then the gripper in [0, 2] when
  ``use_gripper``, as LeRobot's gripper step reads it: 1 holds);
  map expo-ft's devices onto it with ``[actor] action_map`` as for gym-hil.
  Every action also passes :class:`expo_robots.safety.SafetyBox` on the
  commanded end-effector step (``max_speed`` m/s, the box) before LeRobot's
  own ``EEBoundsAndSafety``.
- Observation: ``pixels/<camera>`` (uint8 HxWx3, from LeRobot's
  ``observation.images.<camera>``, resized to ``image_size``) and
  ``agent_pos`` (LeRobot's ``observation.state``).
- ``info["is_success"]``: the step's reward is positive (LeRobot's reward
  classifier or its teleop's success key).
- LeRobot's own teleop interventions are **not carried** in this version:
  the executed action would differ from the one expo-ft records, so a step
  on which LeRobot reports an intervention is refused with an error. Steer
  with expo-ft's devices (``[actor.device]``) instead and leave LeRobot's
  teleop idle.
"""

import gymnasium as gym
import numpy as np

from .safety import SafetyBox


def _image(t, size):
    """A LeRobot image tensor ([1,] 3, H, W, float in [0, 1]) as uint8
    size x size x 3."""
    a = t.detach().cpu().numpy() if hasattr(t, "detach") else np.asarray(t)
    if a.ndim == 4:
        a = a[0]
    if a.ndim != 3 or a.shape[0] != 3:
        raise ValueError(f"expected a LeRobot image [1, 3, H, W], got shape {a.shape}")
    hwc = np.clip(np.transpose(a, (1, 2, 0)), 0.0, 1.0)
    img = np.round(hwc * 255.0).astype(np.uint8)
    if img.shape[:2] != (size, size):
        import cv2

        img = cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img)


class LeRobotEnv(gym.Env):
    metadata = {"render_fps": 10, "render_modes": []}

    def __init__(
        self,
        config_path,
        image_size=64,
        max_speed=0.10,
        workspace_low=(-1.0, -1.0, -1.0),
        workspace_high=(1.0, 1.0, 1.0),
        ee_position=(0, 1, 2),
        device="cpu",
    ):
        import draccus
        from lerobot.rl import gym_manipulator as gm

        self._gm = gm
        from lerobot.processor import TransitionKey, create_transition
        from lerobot.teleoperators.utils import TeleopEvents

        self._key, self._create, self._events = TransitionKey, create_transition, TeleopEvents
        cfg = draccus.parse(config_class=gm.GymManipulatorConfig, config_path=config_path, args=[])
        self.cfg = cfg
        self.env, self.teleop = gm.make_robot_env(cfg.env)
        self.env_processor, self.action_processor = gm.make_processors(self.env, self.teleop, cfg.env, device)
        self.image_size = int(image_size)
        self.fps = int(cfg.env.fps)
        self.metadata = {"render_fps": self.fps, "render_modes": []}
        self.step_sizes = self._step_sizes(cfg)
        # The box is on LeRobot's observed end-effector position (metres),
        # at indices ``ee_position`` of its state.
        self.box = SafetyBox(workspace_low, workspace_high, max_speed, 0.0)
        self.ee_position = list(ee_position)
        self.action_space = self.env.action_space
        self.transition = None
        obs = self._first_observation()
        spaces = {k: gym.spaces.Box(0, 255, v.shape, np.uint8) for k, v in obs.items() if k.startswith("pixels/")}
        spaces["agent_pos"] = gym.spaces.Box(-np.inf, np.inf, obs["agent_pos"].shape, np.float32)
        self.observation_space = gym.spaces.Dict(spaces)

    @staticmethod
    def _step_sizes(cfg):
        ik = getattr(cfg.env.processor, "inverse_kinematics", None)
        sizes = getattr(ik, "end_effector_step_sizes", None) if ik is not None else None
        if not sizes:
            return None
        return np.array([sizes["x"], sizes["y"], sizes["z"]], dtype=np.float64)

    def _convert(self, transition):
        observation = transition[self._key.OBSERVATION]
        out = {}
        prefix = "observation.images."
        for k, v in observation.items():
            if k.startswith(prefix):
                out["pixels/" + k[len(prefix) :]] = _image(v, self.image_size)
        if "observation.state" not in observation:
            raise ValueError(f"LeRobot's observation has no observation.state (keys: {sorted(observation)})")
        state = observation["observation.state"]
        state = state.detach().cpu().numpy() if hasattr(state, "detach") else np.asarray(state)
        out["agent_pos"] = np.asarray(state, dtype=np.float32).reshape(-1)
        return out

    def _first_observation(self):
        obs, info = self.env.reset()
        self.env_processor.reset()
        self.action_processor.reset()
        t = self._create(observation=obs, info=info, complementary_data={})
        self.transition = self.env_processor(data=t)
        return self._convert(self.transition)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self._first_observation(), {"is_success": False}

    def step(self, action):
        import torch

        a = np.asarray(action, dtype=np.float64)
        if a.shape != self.action_space.shape:
            raise ValueError(f"LeRobot's env takes {self.action_space.shape} actions, got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"refusing a non-finite action {a.tolist()}")
        a = np.clip(a, self.action_space.low, self.action_space.high)
        if self.step_sizes is not None:
            pos = self._convert(self.transition)["agent_pos"][self.ee_position]
            dt = 1.0 / self.fps
            v = a[:3] * self.step_sizes / dt
            v, _ = self.box.limit(pos, v, 0.0, dt)
            a[:3] = v * dt / self.step_sizes
        t = self._gm.step_env_and_process_transition(
            env=self.env,
            transition=self.transition,
            action=torch.tensor(a, dtype=torch.float32),
            env_processor=self.env_processor,
            action_processor=self.action_processor,
        )
        info = dict(t[self._key.INFO])
        if info.get(self._events.IS_INTERVENTION, False):
            raise RuntimeError(
                "LeRobot's teleop intervened on this step: expo-ft does not carry LeRobot-side "
                "interventions in this version (the executed action would not be the recorded one); "
                "steer with expo-ft's devices ([actor.device]) and leave LeRobot's teleop idle"
            )
        self.transition = t
        reward = float(t[self._key.REWARD] or 0.0)
        obs = self._convert(t)
        info = {
            "is_success": reward > 0.0,
            "safety_clamps": self.box.clamps,
        }
        terminated = bool(t[self._key.DONE])
        truncated = bool(t[self._key.TRUNCATED])
        return obs, reward, terminated, truncated, info

    def close(self):
        self.env.close()
