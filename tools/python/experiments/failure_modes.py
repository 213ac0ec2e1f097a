"""Where do a policy's grasping episodes fail? Counts per task from recorded rollouts.

    /usr/bin/python3 tools/python/experiments/failure_modes.py /work/data/s5/dagger2-tiny-gr00t-wrist/visual_matching

Reads `evla eval --record-expert` (or `evla sim --record`) folders, <dir>/<task>/ep_*/, and sorts
every episode of the tasks that grasp a cube (pick_place, stack, move_near, conveyor_pick) into the
first matching class, from the robot state at each agent call (docs/SIM.md: state[6] is the
finger gap / 8 cm, state[7] the last gripper command):
  success            the episode succeeded;
  held and lifted    closed with the fingers stopped by a 4 cm cube (gap 0.35-0.65) and the
                     TCP above 8 cm: grasped, then transport or placing failed;
  held, not lifted   closed on a cube but never lifted it that high;
  closed on nothing  closed until the fingers (almost) met: missed the cube;
  never closed       never commanded the gripper closed.
Only the states at agent calls are recorded (every 8 ticks by default), so a brief grasp between
two calls can be missed. Needs numpy only.
"""
import argparse
import collections
import glob
import json
import os

import numpy as np

TASKS = ("pick_place", "stack", "move_near", "conveyor_pick")
CLASSES = ("success", "held and lifted", "held, not lifted", "closed on nothing", "never closed")


def classify(episode_dir):
    with open(os.path.join(episode_dir, "episode.json")) as f:
        meta = json.load(f)
    if meta["success"]:
        return "success"
    s = np.load(os.path.join(episode_dir, "state.npy"))
    closed = s[:, 7] < 0.5
    held = closed & (s[:, 6] > 0.35) & (s[:, 6] < 0.65)
    if (held & (s[:, 2] > 0.08)).any():
        return "held and lifted"
    if held.any():
        return "held, not lifted"
    if (closed & (s[:, 6] < 0.15)).any():
        return "closed on nothing"
    return "never closed"


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("folder", help="a recorded variant folder with <task>/ep_*/ inside")
    args = ap.parse_args()
    print(f"{'task':15s} {'episodes':>8s} " + " ".join(f"{c:>17s}" for c in CLASSES))
    for task in TASKS:
        eps = sorted(glob.glob(os.path.join(args.folder, task, "ep_*")))
        if not eps:
            continue
        counts = collections.Counter(classify(d) for d in eps)
        print(f"{task:15s} {len(eps):8d} " + " ".join(f"{counts[c]:17d}" for c in CLASSES))


if __name__ == "__main__":
    main()
