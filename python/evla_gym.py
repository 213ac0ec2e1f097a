"""The simulated arm as a gymnasium.Env (the `gymnasium` package from PyPI, pinned in
tools/python/requirements-clients.txt), over `evla.SimEnv` (python/evla_module.cpp):

    sys.path[:0] = ["build/python", "python"]
    import evla_gym
    env = evla_gym.EvlaSimEnv("open_drawer")
    obs, info = env.reset(seed=0)          # obs: {"front", "wrist": HxWx3 uint8, "state": float32 (8,)}
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

Actions: (dx, dy, dz, droll, dpitch, dyaw, gripper) per control tick (0.1 s), in the simulator's
clamps (0.05 m, 0.25 rad; gripper 0 closed .. 1 open; docs/SIM.md). The instruction is in info.
"""
import gymnasium as gym
import numpy as np

import evla

MAX_TRANSLATION_M = 0.05
MAX_ROTATION_RAD = 0.25


class EvlaSimEnv(gym.Env):
    metadata = {"render_modes": [], "render_fps": 10}

    def __init__(self, task="open_drawer", variant="visual_matching", image_size=64, wrist=True):
        self._env = evla.SimEnv(task, variant=variant, image_size=image_size, wrist=wrist)
        self._cameras = ["front", "wrist"] if wrist else ["front"]
        img = gym.spaces.Box(0, 255, (image_size, image_size, 3), np.uint8)
        spaces = {c: img for c in self._cameras}
        spaces["state"] = gym.spaces.Box(-10.0, 10.0, (8,), np.float32)  # metres, radians, gripper fractions
        self.observation_space = gym.spaces.Dict(spaces)
        t, r = MAX_TRANSLATION_M, MAX_ROTATION_RAD
        self.action_space = gym.spaces.Box(np.array([-t, -t, -t, -r, -r, -r, 0], np.float32),
                                           np.array([t, t, t, r, r, r, 1], np.float32))
        self.instruction = self._env.instruction

    def _obs(self, o):
        d = {c: o["images"][i] for i, c in enumerate(self._cameras)}
        d["state"] = o["state"]
        return d

    def _info(self, info):
        info = dict(info)
        info["instruction"] = self.instruction
        return info

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        if seed is None:
            seed = int(self.np_random.integers(0, 2**31))
        o, info = self._env.reset(seed=seed)
        return self._obs(o), self._info(info)

    def step(self, action):
        o, reward, terminated, truncated, info = self._env.step(np.asarray(action, np.float32))
        return self._obs(o), float(reward), bool(terminated), bool(truncated), self._info(info)
