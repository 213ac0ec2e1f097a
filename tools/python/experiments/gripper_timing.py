"""When does a model close the gripper, compared with the expert? (a training diagnostic)

    /usr/bin/python3 tools/python/experiments/gripper_timing.py --model models/tiny-cogact-wrist \
        --episodes "/work/data/s5/dagger2-tiny-cogact-wrist/visual_matching/pick_place/ep_*" --count 40

Reads recorded episodes (`evla sim --record` or `evla eval --record-expert`, two-camera models need
wrist.npy) and takes every agent call where the gripper is open (state[7] > 0.5) and the expert's
chunk closes it within its first 4 actions (gripper action < 0.5 at index k). At each such call the
model samples a chunk for --noises noise draws; printed: how often the sampled gripper action is
already "closed" (< 0.5) at k, at k + 4 and at k - 1 (where the expert is still open). A model
that closes later than the expert moves on before the fingers shut (failure_modes.py's "never
closed" and "closed beside the cube").
"""
import argparse
import glob
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tools/python
import vla_model as vm  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", required=True, help="exported model folder")
    ap.add_argument("--episodes", required=True, help="glob of episode folders")
    ap.add_argument("--count", type=int, default=40, help="episodes to use (sorted, first N)")
    ap.add_argument("--noises", type=int, default=4, help="noise draws per call")
    a = ap.parse_args()
    torch.set_num_threads(1)
    model, tok = vm.load_model_dir(a.model, dtype=torch.float32)
    cfg = model.cfg
    h = cfg["head"]
    eps = sorted(glob.glob(a.episodes))[: a.count]
    if not eps:
        raise SystemExit(f"--episodes {a.episodes}: no episode folders")
    at_k, at_k4, before = [], [], []
    for e in eps:
        with open(os.path.join(e, "episode.json")) as f:
            meta = json.load(f)
        ids = tok.encode(meta["instruction"], cfg["llm"]["max_text_tokens"], warn=False)
        cams = [np.load(os.path.join(e, "images.npy"))]
        if cfg["image"]["cameras"] == 2:
            cams.append(np.load(os.path.join(e, "wrist.npy")))
        st = np.load(os.path.join(e, "state.npy"))
        ch = np.load(os.path.join(e, "chunks.npy"))
        for c in range(len(st)):
            g = ch[c][:, 6]
            if not (st[c][7] > 0.5 and (g[:4] < 0.5).any()):
                continue
            k = int(np.argmax(g < 0.5))
            imgs = [torch.from_numpy(cam[c].astype(np.float32)) for cam in cams]
            state = torch.from_numpy(st[c].astype(np.float32))
            for s in range(a.noises):
                gen = torch.Generator().manual_seed(s)
                noise = torch.randn(h["horizon"], h["action_dim"], generator=gen)
                with torch.no_grad():
                    _, act = model.step(imgs, ids, state, noise)
                act = act.numpy()
                at_k.append(act[k, 6] < 0.5)
                at_k4.append(act[min(k + 4, h["horizon"] - 1), 6] < 0.5)
                before.append(act[max(k - 1, 0), 6] < 0.5)
    if not at_k:
        raise SystemExit("no agent call where the expert closes the gripper: nothing to compare")
    print(f"{a.model}: {len(at_k)} samples ({len(at_k) // a.noises} calls x {a.noises} noises) "
          f"where the expert closes the gripper at chunk index k <= 3")
    print(f"  sampled 'closed' at k: {np.mean(at_k):.0%}, at k + 4: {np.mean(at_k4):.0%}, "
          f"at k - 1 (expert still open): {np.mean(before):.0%}")


if __name__ == "__main__":
    main()
