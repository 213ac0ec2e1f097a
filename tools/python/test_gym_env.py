"""evla_gym.EvlaSimEnv (python/evla_gym.py) against gymnasium's own checker and a scripted
check: gymnasium.utils.env_checker.check_env (spaces, reset seeding, step's 5-tuple, observations
inside the space), the same seed gives the same images, and holding still never solves open_drawer
within its step limit while the episode ends truncated. Run by tools/test-clients.sh in
.venv-clients with PYTHONPATH=build/python:python. Prints `N passed, N failed`.
"""
import sys

import numpy as np
from gymnasium.utils.env_checker import check_env

import evla_gym

results = []


def check(name, ok, detail=""):
    results.append(bool(ok))
    print("%s  %s%s" % ("ok  " if ok else "FAIL", name, "" if ok else "  (" + str(detail) + ")"))


env = evla_gym.EvlaSimEnv("open_drawer")
try:
    check_env(env, skip_render_check=True)
    check("gymnasium check_env passes", True)
except Exception as e:  # the checker raises on any violation of the Env API
    check("gymnasium check_env passes", False, repr(e)[:300])
a, _ = env.reset(seed=5)
b, _ = env.reset(seed=5)
c, _ = env.reset(seed=6)
check("reset(seed): the same seed renders the same scene, another seed another",
      np.array_equal(a["front"], b["front"]) and not np.array_equal(a["front"], c["front"]))
obs, info = env.reset(seed=0)
hold = np.array([0, 0, 0, 0, 0, 0, 1], np.float32)
steps, terminated, truncated = 0, False, False
while not (terminated or truncated):
    obs, reward, terminated, truncated, info = env.step(hold)
    steps += 1
check("holding still: truncated at the task's step limit, never solved",
      truncated and not terminated and steps == env._env.step_limit and info["instruction"] == "open the drawer",
      "steps %d, terminated %s, truncated %s" % (steps, terminated, truncated))
failed = results.count(False)
print("%d passed, %d failed" % (results.count(True), failed))
sys.exit(1 if failed else 0)
