"""How far off does a model place a held cube, and is the error the same from call to call?

    evla eval --model models/tiny-gr00t-wrist --tasks stack --episodes 60 --seed 5001000 \
        --threads 1 --execute-actions 2 --record-expert /tmp/rec/visual_matching
    /usr/bin/python3 tools/python/experiments/place_error.py --model models/tiny-gr00t-wrist \
        --episodes "/tmp/rec/*/stack/ep_*"

Takes every agent call of the recorded episodes (two-camera models need wrist.npy) where the arm
holds a cube above 6 cm (state[7] < 0.5, finger gap 0.3-0.7, z > 0.06) and the expert's label chunk
opens the gripper within its horizon. At each call the model's chunk (noise 0, the deterministic
chunk) and the expert's are summed over their translations up to their own release: the "travel"
each would give the cube before letting go. Printed, in cm:
  - the RMSE per axis of (model travel - expert travel), over all such calls and over those with
    under 6 cm to go (where the release is decided), and its mean (a bias);
  - the correlation of that error between consecutive calls of one episode (record with a small
    --execute-actions so that there are several): near 1 the model makes the same mistake at every
    call (a misreading of the scene: replanning or averaging successive chunks cannot remove it);
    near 0 the calls err independently (averaging successive chunks would);
  - per failed episode that released, the error of the executed travel from the call before the
    release to the call after it against the expert's label at the former.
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


def travel(chunk):
    """(dx, dy) summed over the actions before the chunk's first open command (gripper > 0.5)."""
    opens = np.where(chunk[:, 6] > 0.5)[0]
    n = opens[0] if len(opens) else len(chunk)
    return chunk[:n, :2].sum(0)


def held_release_calls(state, chunks):
    return [k for k in range(len(state))
            if state[k, 7] < 0.5 and 0.3 < state[k, 6] < 0.7 and state[k, 2] > 0.06
            and (chunks[k, :, 6] > 0.5).any()]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", required=True, help="exported model folder")
    ap.add_argument("--episodes", required=True, help="glob of recorded episode folders")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    model, tok = vm.load_model_dir(a.model, dtype=torch.float32)
    cams = model.cfg["image"]["cameras"]
    eps = sorted(glob.glob(a.episodes))
    if not eps:
        raise SystemExit(f"--episodes {a.episodes}: no episode folders")
    rows = []        # (episode index, call, err x, err y, |expert travel|)
    executed = []    # failed episodes: |executed travel - expert travel| at the call before the release
    for e, d in enumerate(eps):
        meta = json.load(open(os.path.join(d, "episode.json")))
        s = np.load(os.path.join(d, "state.npy"))
        c = np.load(os.path.join(d, "chunks.npy"))
        ks = held_release_calls(s, c)
        if ks:
            views = [np.load(os.path.join(d, "images.npy"))[ks]]
            if cams == 2:
                wrist = os.path.join(d, "wrist.npy")
                if not os.path.exists(wrist):
                    raise SystemExit(f"{d}: no wrist.npy (the model has two cameras)")
                views.append(np.load(wrist)[ks])
            ids = torch.tensor([tok.encode(meta["instruction"], model.cfg["llm"]["max_text_tokens"])] * len(ks))
            with torch.no_grad():
                _, act = model(torch.from_numpy(np.stack(views, 1)), ids, torch.tensor(s[ks], dtype=torch.float32),
                               torch.zeros(len(ks), c.shape[1], c.shape[2]))
            for i, k in enumerate(ks):
                want = travel(c[k])
                err = travel(act[i].numpy()) - want
                rows.append((e, k, err[0], err[1], np.hypot(*want)))
        released = [k for k in range(1, len(s)) if s[k - 1, 7] < 0.5 and s[k, 7] > 0.5 and s[k - 1, 6] > 0.3]
        if released and not meta["success"]:
            k = released[0]
            executed.append(np.hypot(*(s[k, :2] - s[k - 1, :2] - travel(c[k - 1]))))
    if not rows:
        raise SystemExit("no call holds a cube with a release in the expert's chunk")
    r = np.array(rows)
    err = r[:, 2:4] * 100
    near = r[:, 4] < 0.06
    print(f"{len(eps)} episodes, {len(r)} calls ({near.sum()} with under 6 cm to go)")
    rmse = lambda x: np.sqrt((x ** 2).mean(0))  # noqa: E731
    print("model - expert travel, cm: RMSE x %.2f y %.2f (near: %.2f / %.2f), mean x %+.2f y %+.2f"
          % (*rmse(err), *(rmse(err[near]) if near.any() else (np.nan, np.nan)), *err.mean(0)))
    pair = [(i, i + 1) for i in range(len(r) - 1) if r[i, 0] == r[i + 1, 0] and r[i + 1, 1] == r[i, 1] + 1]
    if len(pair) >= 3:
        p = np.array(pair)
        cx = np.corrcoef(err[p[:, 0], 0], err[p[:, 1], 0])[0, 1]
        cy = np.corrcoef(err[p[:, 0], 1], err[p[:, 1], 1])[0, 1]
        print(f"error correlation between consecutive calls ({len(p)} pairs): x {cx:.2f} y {cy:.2f}")
    else:
        print("fewer than 3 pairs of consecutive calls: record with a smaller --execute-actions")
    if executed:
        x = np.array(executed) * 100
        print(f"failed episodes that released ({len(x)}): executed - expert travel at the call before the "
              f"release, cm: median {np.median(x):.1f}, quartiles {np.percentile(x, 25):.1f} / {np.percentile(x, 75):.1f}")


if __name__ == "__main__":
    main()
