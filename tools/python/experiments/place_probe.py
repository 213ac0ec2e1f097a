"""Is the placing offset readable from a model's features, or from the pixels at all?

    /usr/bin/python3 tools/python/experiments/place_probe.py --model models/tiny-gr00t-wrist \
        --data /work/data/s10/dagger-c7 /work/data/s10/dagger-c6 --task stack

Takes every agent call of the recorded episodes (`evla eval --record-expert` or `evla sim
--record`, two cameras) where the robot holds a cube above 6 cm (state[7] < 0.5, finger gap
0.35-0.65, z > 0.06) and the expert's label chunk opens the gripper within its horizon; the
target is the expert's remaining (dx, dy) before that release: how far the cube still has to
travel. Regressors fitted on 90% of the episodes, scored on the other 10% (RMSE in cm, and the
share of calls within 1 and 2 cm, stack's tolerance is 2 cm; over all calls and over those with
under 6 cm to go, where the release is decided):
  mean     predicts the training mean (the spread of the target);
  state    an MLP on the normalised robot state;
  vit      an MLP on the model's frozen vision tokens (after the projection) and the state;
  llm      an MLP on the model's frozen LLM output at the vision tokens and the state;
  cnn      a small CNN on the raw front and wrist pixels and the state, trained from scratch.
If cnn reads the offset much better than vit, the model's 16-pixel patches (or its training) lose
it; if neither reads it, the images do not hold it at this resolution. Needs numpy and torch.
"""
import argparse
import glob
import json
import os
import sys

import numpy as np
import torch
import torch.nn as nn

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # tools/python
import vla_model as vm  # noqa: E402


def collect(folders, task, max_per_folder):
    """-> dict of arrays: images [N, 2, H, W, 3] uint8, state [N, S], target [N, 2], episode [N]."""
    out = {"images": [], "state": [], "target": [], "episode": [], "instruction": None}
    ep_id = 0
    for folder in folders:
        eps = sorted(glob.glob(os.path.join(folder, "*", task, "ep_*")))
        if not eps:
            eps = sorted(glob.glob(os.path.join(folder, task, "ep_*")))
        if not eps:
            raise SystemExit(f"--data {folder}: no {task} episodes (<folder>/<variant>/{task}/ep_*)")
        taken = 0
        for d in eps:
            if taken >= max_per_folder:
                break
            if not os.path.exists(os.path.join(d, "wrist.npy")):
                raise SystemExit(f"{d}: no wrist.npy (two-camera recordings only)")
            s = np.load(os.path.join(d, "state.npy"))
            c = np.load(os.path.join(d, "chunks.npy"))
            keep = []
            for k in range(len(s)):
                held = s[k, 7] < 0.5 and 0.35 < s[k, 6] < 0.65 and s[k, 2] > 0.06
                opens = np.where(c[k, :, 6] > 0.5)[0]
                if held and len(opens):
                    keep.append((k, opens[0]))
            if not keep:
                continue
            if out["instruction"] is None:
                with open(os.path.join(d, "episode.json")) as f:
                    out["instruction"] = json.load(f)["instruction"]
            im = np.load(os.path.join(d, "images.npy"), mmap_mode="r")
            wr = np.load(os.path.join(d, "wrist.npy"), mmap_mode="r")
            for k, n in keep:
                out["images"].append(np.stack([im[k], wr[k]]))
                out["state"].append(s[k])
                out["target"].append(c[k, :n, :2].sum(0))
                out["episode"].append(ep_id)
                taken += 1
            ep_id += 1
    if not out["state"]:
        raise SystemExit("no calls matched (held cube above 6 cm, expert release ahead)")
    return {k: (v if k == "instruction" else np.asarray(v)) for k, v in out.items()}


class Cnn(nn.Module):
    def __init__(self, state_dim):
        super().__init__()
        self.conv = nn.Sequential(
            nn.Conv2d(6, 32, 5, stride=2, padding=2), nn.ReLU(),
            nn.Conv2d(32, 64, 3, stride=2, padding=1), nn.ReLU(),
            nn.Conv2d(64, 64, 3, stride=2, padding=1), nn.ReLU())
        self.mlp = nn.Sequential(nn.Linear(64 * 8 * 8 + state_dim, 256), nn.ReLU(), nn.Linear(256, 2))

    def forward(self, images, state):
        B = images.shape[0]
        x = images.float() / 127.5 - 1.0                  # [B, 2, H, W, 3]
        x = x.permute(0, 1, 4, 2, 3).reshape(B, 6, x.shape[2], x.shape[3])
        return self.mlp(torch.cat([self.conv(x).reshape(B, -1), state], 1))


class Mlp(nn.Module):
    def __init__(self, din):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(din, 256), nn.ReLU(), nn.Linear(256, 256), nn.ReLU(), nn.Linear(256, 2))

    def forward(self, feats, state):
        return self.net(torch.cat([feats, state], 1))


def fit(net, x_tr, s_tr, y_tr, x_va, s_va, y_va, steps, lr, batch=64, seed=0):
    """Adam with weight decay; returns the validation predictions of the best-validation step."""
    g = torch.Generator().manual_seed(seed)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-2)
    best, best_pred = float("inf"), None
    for it in range(1, steps + 1):
        idx = torch.randint(0, len(y_tr), (batch,), generator=g)
        loss = ((net(x_tr[idx], s_tr[idx]) - y_tr[idx]) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        if it % 200 == 0 or it == steps:
            with torch.no_grad():
                pred = torch.cat([net(x_va[i:i + 256], s_va[i:i + 256]) for i in range(0, len(y_va), 256)])
            v = ((pred - y_va) ** 2).mean().item()
            if v < best:
                best, best_pred = v, pred
    return best_pred


def report(name, pred_m, y_m):
    """All validation calls, then those with under 6 cm to go (the release decisions)."""
    near = np.hypot(y_m[:, 0], y_m[:, 1]) < 0.06
    parts = []
    for sel in (np.ones(len(y_m), bool), near):
        e = pred_m[sel] - y_m[sel]
        d = np.hypot(e[:, 0], e[:, 1])
        rmse = np.sqrt((e ** 2).mean(0)) * 100
        parts.append(f"RMSE {rmse[0]:5.2f} / {rmse[1]:5.2f} cm, median {np.median(d) * 100:5.2f} cm, "
                     f"< 1 cm {100 * (d < 0.01).mean():5.1f}%, < 2 cm {100 * (d < 0.02).mean():5.1f}%")
    print(f"{name:6s} all: {parts[0]} | near ({near.sum()}): {parts[1]}", flush=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", required=True, help="exported two-camera model folder (frozen features)")
    ap.add_argument("--data", nargs="+", required=True, help="recording folder(s) with <variant>/<task>/ep_*")
    ap.add_argument("--task", default="stack")
    ap.add_argument("--max-per-folder", type=int, default=4000, help="calls taken from each folder")
    ap.add_argument("--steps", type=int, default=3000, help="optimiser steps per regressor")
    ap.add_argument("--probes", default="mean,state,vit,llm,cnn")
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model, tok = vm.load_model_dir(a.model, dtype=torch.float32)
    if model.cfg["image"]["cameras"] != 2:
        raise SystemExit(f"--model {a.model}: needs a two-camera model")
    d = collect(a.data, a.task, a.max_per_folder)
    n_ep = d["episode"].max() + 1
    rng = np.random.default_rng(0)
    val_eps = set(rng.choice(n_ep, size=max(1, n_ep // 10), replace=False).tolist())
    va = np.array([e in val_eps for e in d["episode"]])
    print(f"{len(va)} calls from {n_ep} episodes ({va.sum()} validation calls); target |(dx, dy)| "
          f"median {np.median(np.hypot(*d['target'].T)) * 100:.2f} cm", flush=True)
    y = torch.tensor(d["target"], dtype=torch.float32) * 100.0  # cm, for well-scaled losses
    state = model.normalize_state(torch.tensor(d["state"], dtype=torch.float64)).float()
    images = torch.from_numpy(d["images"])
    tr_i, va_i = torch.from_numpy(np.where(~va)[0]), torch.from_numpy(np.where(va)[0])
    y_va_m = d["target"][va]
    probes = a.probes.split(",")
    if "mean" in probes:
        report("mean", np.tile(d["target"][~va].mean(0), (va.sum(), 1)), y_va_m)

    def run(name, net, feats, lr):
        pred = fit(net, feats[tr_i], state[tr_i], y[tr_i], feats[va_i], state[va_i], y[va_i], a.steps, lr)
        report(name, pred.numpy() / 100.0, y_va_m)

    if "state" in probes:
        run("state", Mlp(state.shape[1]), torch.zeros(len(y), 0), 1e-3)
    ids = torch.tensor([tok.encode(d["instruction"], model.cfg["llm"]["max_text_tokens"])], dtype=torch.long)
    if "vit" in probes:
        with torch.no_grad():
            vit = torch.cat([model.vision(images[i:i + 256]) for i in range(0, len(y), 256)]).flatten(1)
        run("vit", Mlp(vit.shape[1] + state.shape[1]), vit, 5e-4)
    if "llm" in probes:
        nv = model.vision.np_ * 2
        with torch.no_grad():
            z = torch.cat([model.backbone(images[i:i + 256], ids.expand(min(256, len(y) - i), -1))[0][:, :nv]
                           for i in range(0, len(y), 256)]).flatten(1)
        run("llm", Mlp(z.shape[1] + state.shape[1]), z, 5e-4)
    if "cnn" in probes:
        run("cnn", Cnn(state.shape[1]), images, 1e-3)


if __name__ == "__main__":
    main()
