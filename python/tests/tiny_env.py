"""A tiny gymnasium env for the bridge's tests (crates/gym/tests/bridge.rs).

Importing this module registers `ExpoTiny-v0` (10-step time limit).

Observation: {"pixels": {"top": SxSx3 uint8}, "state": float32[3]}, with
  S = `side` (default 16; larger only to measure the bridge with big images).
  state = [x, y, t / 10]: a 2-D point drawn from the reset seed, moved by
  0.1 * action each step, and the step count.
  The image is a fixed pattern the tests recompute: at row r, column c,
  R = (16 r + c) mod 256, G = 255 - R, B = (17 t + r + c) mod 256.
Action: Box(-1, 1, (2,), float32).
Dynamics: `progress` counts consecutive steps whose action is positive in
  both components (any other action sets it back to 0). Once it reaches
  `success_after` (default 3) the episode terminates with reward 1 and
  info["is_success"] = True; before that the reward is 0.1 * progress.
info also carries the last action as received (`action0`, `action1`), a
  string and an array (which the bridge drops: not scalars).

`made_log`, a path: each instance appends its process id there when made
  (the learner's tests count how many bridge children a run opened).

Failure modes for the tests, all kwargs: `crash_at_step` calls os._exit
  (`crash_code`, default 3) on that step; `hang_at_step` sleeps
  `hang_seconds`; `raise_at_step` raises ValueError.

It also writes to stdout on purpose, through print() and straight to fd 1:
  the bridge must keep both out of its protocol stream.
"""

import os
import sys
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces


def pattern(t, side):
    rows, cols = np.mgrid[0:side, 0:side]
    image = np.empty((side, side, 3), dtype=np.uint8)
    image[..., 0] = (16 * rows + cols) % 256
    image[..., 1] = 255 - (16 * rows + cols) % 256
    image[..., 2] = (17 * t + rows + cols) % 256
    return image


class TinyEnv(gym.Env):
    metadata = {"render_modes": [], "render_fps": 20}

    def __init__(self, side=16, success_after=3, crash_at_step=None, crash_code=3, hang_at_step=None,
                 hang_seconds=60.0, raise_at_step=None, made_log=None):
        if made_log is not None:
            with open(made_log, "a") as f:
                f.write(f"{os.getpid()}\n")
        self.observation_space = spaces.Dict(
            {
                "pixels": spaces.Dict({"top": spaces.Box(0, 255, (side, side, 3), dtype=np.uint8)}),
                "state": spaces.Box(-np.inf, np.inf, (3,), dtype=np.float32),
            }
        )
        self.action_space = spaces.Box(-1.0, 1.0, (2,), dtype=np.float32)
        self.side = side
        self.success_after = success_after
        self.crash_at_step, self.crash_code = crash_at_step, crash_code
        self.hang_at_step, self.hang_seconds = hang_at_step, hang_seconds
        self.raise_at_step = raise_at_step
        self.pos = np.zeros(2, dtype=np.float32)
        self.t = 0
        self.progress = 0
        self.wrote_to_fd1 = False
        print("tiny_env: made (print to stdout)")

    def observation(self):
        state = np.array([self.pos[0], self.pos[1], self.t / 10], dtype=np.float32)
        return {"pixels": {"top": pattern(self.t, self.side)}, "state": state}

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, size=2).astype(np.float32)
        self.t = 0
        self.progress = 0
        if not self.wrote_to_fd1:
            os.write(1, b"tiny_env: first reset (raw write to fd 1)\n")
            self.wrote_to_fd1 = True
        return self.observation(), {"progress": 0}

    def step(self, action):
        self.t += 1
        if self.t == self.crash_at_step:
            sys.stderr.write("tiny_env: crashing on purpose\n")
            sys.stderr.flush()
            os._exit(self.crash_code)
        if self.t == self.hang_at_step:
            time.sleep(self.hang_seconds)
        if self.t == self.raise_at_step:
            raise ValueError(f"tiny_env: raising on purpose at step {self.t}")
        action = np.asarray(action, dtype=np.float32)
        self.pos = self.pos + 0.1 * action
        self.progress = self.progress + 1 if bool(np.all(action > 0)) else 0
        success = self.progress >= self.success_after
        reward = 1.0 if success else 0.1 * self.progress
        info = {
            "is_success": success,
            "progress": self.progress,
            "action0": float(action[0]),
            "action1": float(action[1]),
            "note": "a string",
            "array": np.zeros(3),
        }
        return self.observation(), reward, success, False, info


gym.register(id="ExpoTiny-v0", entry_point=TinyEnv, max_episode_steps=10)
