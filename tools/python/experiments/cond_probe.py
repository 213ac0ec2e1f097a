"""How much does a trained policy's action depend on its observation? (precision probe)

    /usr/bin/python3 tools/python/experiments/cond_probe.py --model models/tiny-cogact-wrist \
        --data /work/data/s8/dagger7-tiny-gr00t-wrist

Draws --samples recorded samples (the trainer's batcher: task-balanced, images un-augmented,
actions and state normalised with the model's statistics) and compares, on the same actions
and the same noise, the model given the true observations against the model given the
observations shuffled across the batch (the control: an observation-blind model scores the
same on both). Printed, in normalised action units:
  ddim_dit only, per train timestep tau: the eps MSE and the one-step x0 MSE
      (x0 = (x_tau - sqrt(1 - abar) eps_hat) / sqrt(abar));
  both heads, for x^0 = S * N(0, I) with S = 1 and 0: the MSE of the sampled chunk, per action
      dimension, and of the first 8 actions' (dx, dy), the directions that decide a grasp.
Needs numpy and torch.
"""
import argparse
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))  # tools/python: vla_model, dataset, ...
import dataset as ds  # noqa: E402
import train_policy as tp  # noqa: E402
import vla_model as vm  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", required=True, help="exported model folder")
    ap.add_argument("--data", nargs="+", required=True, help="recording folder(s) (evla sim --record layout)")
    ap.add_argument("--episodes-per-task", type=int, default=15)
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    model, tok = vm.load_model_dir(a.model)
    h = model.cfg["head"]
    demos = ds.Demos(a.data, max_episodes_per_task=a.episodes_per_task, cameras=model.cfg["image"]["cameras"])
    batcher = tp.Batcher(demos, np.arange(len(demos.episode)), model, tok, torch.device("cpu"), a.seed)
    images, ids, mask, state_n, act_n = batcher.sample(a.samples)
    perm = torch.randperm(a.samples)
    nm = model.cfg["normalization"]
    state = state_n * torch.tensor(nm["state_std"]) + torch.tensor(nm["state_mean"])
    with torch.no_grad():
        if h["type"] == "ddim_dit":
            preps = []
            for order in (torch.arange(a.samples), perm):
                z, tm = model.backbone(images[order], ids[order], mask[order])
                preps.append(model.prepare_batch(z, state_n[order], tm))
            N = h["train_timesteps"]
            for tau in sorted({int(f * (N - 1)) for f in (0.9, 0.7, 0.5, 0.3, 0.1, 0.02)}, reverse=True):
                noise = torch.randn_like(act_n)
                ab = float(model.abar[tau])
                x = ab ** 0.5 * act_n + (1 - ab) ** 0.5 * noise
                row = []
                for p in preps:
                    e = model.ddim_eps(x, torch.full((a.samples,), float(tau), dtype=torch.float64), p["cbase"])
                    x0 = (x - (1 - ab) ** 0.5 * e) / ab ** 0.5
                    row += [((e - noise) ** 2).mean().item(), ((x0 - act_n) ** 2).mean().item()]
                print(f"tau {tau:4d} (abar {ab:.4f}): eps MSE true {row[0]:.4f} shuffled {row[2]:.4f} | "
                      f"x0 MSE true {row[1]:.3f} shuffled {row[3]:.3f}")
        for scale in (1.0, 0.0):
            noise = scale * torch.randn(a.samples, h["horizon"], h["action_dim"])
            x, _ = model(images, ids, state, noise, text_mask=mask)
            xs, _ = model(images[perm], ids[perm], state[perm], noise, text_mask=mask[perm])
            per_dim = ((x - act_n) ** 2).mean((0, 1)).numpy()
            xy = ((x[:, :8, :2] - act_n[:, :8, :2]) ** 2).mean().item()
            xy_s = ((xs[:, :8, :2] - act_n[:, :8, :2]) ** 2).mean().item()
            print(f"sampled chunk, noise scale {scale:g}: MSE true {((x - act_n) ** 2).mean():.3f} "
                  f"shuffled {((xs - act_n) ** 2).mean():.3f}; per dim {[round(float(v), 3) for v in per_dim]}; "
                  f"first 8 actions (dx, dy): true {xy:.3f} shuffled {xy_s:.3f}")


if __name__ == "__main__":
    main()
