"""Tests of `import evla` (python/evla_module.cpp), run by ctest when the module is built:
    PYTHONPATH=build/python /usr/bin/python3 tools/python/test_evla_module.py --evla build/evla
Each check can fail; prints `N passed, N failed` and exits non-zero on a failure.
  - Policy: properties from the model's config; step returns a new float32 (horizon, action_dim)
    array with the levels and FLOPs; bad input raises evla.Error naming the field;
  - reset gives the episode's first chunk again (the scheduler's caches do not carry over);
  - SimEnv + Policy in a Python loop (one call per tick, the chunk's first action) give the same
    episodes as `evla eval --call-every 1` on the same seeds: success, calls and FLOPs, exactly.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

import evla

results = []


def check(name, ok, detail=""):
    results.append(bool(ok))
    print("%s  %s%s" % ("ok  " if ok else "FAIL", name, "" if ok else "  (" + str(detail) + ")"))


def raises(fn, *words):
    try:
        fn()
    except evla.Error as e:
        return all(w in str(e) for w in words), str(e)
    return False, "no evla.Error"


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--evla", default="build/evla")
    ap.add_argument("--model", default="models/tiny-gr00t-wrist")
    args = ap.parse_args()
    sched = "learned:" + os.path.join(args.model, "scheduler.safetensors")
    ladder = dict(head_reuse="aligned", probe="last-probe", execute_actions=1)
    cfg = json.load(open(os.path.join(args.model, "config.json")))

    p = evla.Policy.load(args.model, scheduler=sched, **ladder)
    check("Policy properties follow config.json",
          (p.horizon, p.action_dim, p.state_dim, p.cameras, p.image_size)
          == (cfg["head"]["horizon"], cfg["head"]["action_dim"], cfg["head"]["state_dim"], cfg["image"]["cameras"],
              cfg["image"]["height"]))
    env = evla.SimEnv("open_drawer")
    obs, info = env.reset(seed=3)
    check("SimEnv.reset: one image per camera, HxWx3 uint8, and the state",
          len(obs["images"]) == 2 and obs["images"][0].shape == (64, 64, 3) and obs["images"][0].dtype == np.uint8
          and obs["state"].shape == (8,) and info["tick"] == 0)
    first = p.step(obs["images"], obs["state"], env.instruction)
    a = first["actions"]
    check("step: actions float32 (horizon, action_dim), finite; level 0 at an episode's first call",
          a.dtype == np.float32 and a.shape == (p.horizon, p.action_dim) and np.isfinite(a).all()
          and first["backbone_level"] == 0 and first["flops"] >= first["full_flops"] * 0.99)
    second = p.step(obs["images"], obs["state"], env.instruction)
    check("step returns a new array: the first is unchanged by the second call", np.array_equal(a, first["actions"])
          and a is not second["actions"])
    p.reset(seed=0)
    again = p.step(obs["images"], obs["state"], env.instruction)
    check("reset: the next chunk equals the episode's first, bit for bit", np.array_equal(again["actions"], a))

    ok, why = raises(lambda: p.step(obs["images"][:1], obs["state"], env.instruction), "camera")
    check("step: a missing camera raises evla.Error naming the cameras", ok, why)
    ok, why = raises(lambda: p.step([obs["images"][0][:, :, :2], obs["images"][1]], obs["state"], env.instruction),
                     "images[0]")
    check("step: a 2-channel image raises evla.Error naming images[0]", ok, why)
    bad_state = obs["state"].copy()
    bad_state[2] = np.nan
    ok, why = raises(lambda: p.step(obs["images"], bad_state, env.instruction), "state")
    check("step: a NaN state raises evla.Error naming the state", ok, why)
    ok, why = raises(lambda: env.step(np.zeros(3, np.float32)), "action")
    check("SimEnv.step: a wrong-sized action raises evla.Error", ok, why)

    # The closed loop in Python against evla eval on the same seeds.
    seeds, task = [0, 1], "open_drawer"
    env = evla.SimEnv(task)
    mine = []
    for s in seeds:
        obs, _ = env.reset(seed=s)
        pol = evla.Policy.load(args.model, scheduler=sched, episode_steps=env.step_limit + 2, seed=s, **ladder)
        calls, flops, done, solved = 0, 0.0, False, False
        while not done:
            out = pol.step(obs["images"], obs["state"], env.instruction)
            calls += 1
            flops += out["flops"]
            obs, reward, solved, truncated, _ = env.step(out["actions"][0])
            done = solved or truncated
        mine.append((s, bool(solved), calls, flops))
    with tempfile.TemporaryDirectory() as d:
        out = os.path.join(d, "eval.json")
        subprocess.run([args.evla, "eval", "--model", args.model, "--tasks", task, "--episodes", str(len(seeds)),
                        "--seed", str(seeds[0]), "--threads", "1", "--call-every", "1", "--latency", "none",
                        "--scheduler", sched, "--head-reuse", "aligned", "--probe", "last-probe", "--json", out],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        ref = json.load(open(out))["tasks"][0]["per_episode"]
    theirs = [(e["seed"], bool(e["success"]), e["calls"], float(e["flops"])) for e in ref]
    check("Python loop == evla eval --call-every 1: success, calls and FLOPs per episode", mine == theirs,
          "python %s, evla eval %s" % (mine, theirs))

    failed = results.count(False)
    print("%d passed, %d failed" % (results.count(True), failed))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
