"""Does a trained policy look at the image, or copy the arm's own motion? (the copycat shortcut)

    /usr/bin/python3 tools/python/experiments/probe_shortcut.py --model models/tiny-gr00t \
        --episodes /work/data/demos2/visual_matching/pick_place --calls 0 3 8

For recorded expert episodes (the last --count of the folder, by name), at agent call c, the
model's first 8 actions are summed to a displacement (dx, dy) and correlated over the episodes with
the expert's, under three inputs:
  own images            the episode's own observation (what the policy normally sees);
  other episode images  the images of another episode (same call), the episode's own state;
  home state            the episode's own images, the state of call 0 (the arm at its start pose).
A policy that localises the target from the image keeps its correlation with its own images and
loses it with another episode's. A policy that reads the direction from the state (the arm has
already moved a little towards the target at call c > 0) keeps it with another episode's images
and loses it with the home state; in closed loop such a policy starts in the wrong direction at
call 0 and then follows its own motion.
"""
import argparse
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tools/python: vla_model, dataset, ...
import vla_model as vm  # noqa: E402

MODES = ("own images", "other episode images", "home state")


def load_episode(d, call, cameras):
    images = [np.load(os.path.join(d, "images.npy"))]
    if cameras == 2:
        images.append(np.load(os.path.join(d, "wrist.npy")))
    state = np.load(os.path.join(d, "state.npy"))
    chunks = np.load(os.path.join(d, "chunks.npy"))
    if call >= state.shape[0]:
        return None
    with open(os.path.join(d, "episode.json")) as f:
        ins = json.load(f)["instruction"]
    return {"images": [im[call] for im in images], "state": state[call], "home": state[0],
            "expert": chunks[call][:8, :2].sum(0), "instruction": ins}


def probe(model, tok, eps, mode, seed=0):
    g = torch.Generator().manual_seed(seed)
    pred, want = [], []
    n_max = model.cfg["llm"]["max_text_tokens"]
    for i, e in enumerate(eps):
        images = eps[(i + 7) % len(eps)]["images"] if mode == MODES[1] else e["images"]
        state = e["home"] if mode == MODES[2] else e["state"]
        ids = tok.encode(e["instruction"], n_max, warn=False)
        h = model.cfg["head"]
        noise = torch.randn(h["horizon"], h["action_dim"], generator=g)
        with torch.no_grad():
            _, act = model.step([torch.from_numpy(x.astype(np.float32)) for x in images], ids,
                                torch.from_numpy(state.astype(np.float32)), noise)
        pred.append(act.numpy()[:8, :2].sum(0))
        want.append(e["expert"])
    pred, want = np.array(pred), np.array(want)
    return [float(np.corrcoef(pred[:, k], want[:, k])[0, 1]) for k in range(2)]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", required=True, help="exported model folder")
    ap.add_argument("--episodes", required=True, help="folder of recorded episodes of one task")
    ap.add_argument("--count", type=int, default=40, help="episodes used (the last by name)")
    ap.add_argument("--calls", type=int, nargs="+", default=[0, 3, 8])
    ap.add_argument("--json", help="also write the correlations as JSON")
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, tok = vm.load_model_dir(a.model, dtype=torch.float32)
    cams = model.cfg["image"]["cameras"]
    dirs = sorted(d for d in os.listdir(a.episodes)
                  if os.path.exists(os.path.join(a.episodes, d, "episode.json")))[-a.count:]
    if len(dirs) < 3:
        raise SystemExit(f"{a.episodes}: {len(dirs)} recorded episodes, need at least 3")
    out = {"model": a.model, "episodes": a.episodes, "count": len(dirs), "calls": {}}
    print(f"{a.model}: {len(dirs)} episodes of {a.episodes}; correlation of the first 8 actions' "
          f"summed (dx, dy) with the expert's")
    for c in a.calls:
        eps = [e for e in (load_episode(os.path.join(a.episodes, d), c, cams) for d in dirs) if e]
        if len(eps) < 3:
            print(f"call {c}: fewer than 3 episodes that long, skipped")
            continue
        row = {}
        for m in MODES:
            cx, cy = probe(model, tok, eps, m)
            row[m] = {"dx": cx, "dy": cy}
            print(f"call {c:3d}  {m:22s} corr dx {cx:5.2f}  dy {cy:5.2f}")
        out["calls"][str(c)] = row
    if a.json:
        with open(a.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
