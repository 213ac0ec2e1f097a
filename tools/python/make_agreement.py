"""Agreement golden case for a trained model (docs/TRAINING.md, "Agreement golden case").

    /usr/bin/python3 tools/python/make_agreement.py --model models/tiny-gr00t \
        --episode /work/data/demos2/visual_matching/pick_place/ep_1000299 --call 6 \
        --out tests/data/agreement_tiny_gr00t

Takes one recorded observation (camera image(s), state, instruction of agent call `--call` of a
recorded episode), x^0 = the runtime's per-episode noise for --noise-seed (core/noise.h,
reproduced bit-exactly here) times the config's head.noise_scale, as Policy::reset does, and runs one control step of the trained model in float64 with
exactly the stored F32 weights. A two-camera model (image.cameras 2) takes the front image and
the episode's wrist.npy (recorded with --wrist-camera). Writes OUT/io.safetensors with the layout of
tests/data/golden_flow/io.safetensors (input.image.{c}, input.state, input.noise, out.vision,
out.llm_layer.{i}, out.head_prepare.*, out.head_step.{m}, out.actions; F32) and metadata
instruction, token_ids, case, generator, model (its folder), model_sha256 (of model.safetensors),
episode, call, noise_seed. It also runs the float32 model and prints its error against float64
(max|a-b|/max|b|), the figure the C++ tolerance is judged against.
"""
import argparse
import hashlib
import json
import os
import sys

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import vla_model as vm  # noqa: E402
from reference import check_f32, f32, io_tensors  # noqa: E402
from safetensors_io import save_file  # noqa: E402


M64 = (1 << 64) - 1


def _splitmix64(x):
    x = (x + 0x9E3779B97F4A7C15) & M64
    x = ((x ^ (x >> 30)) * 0xBF58476D1CE4E5B9) & M64
    x = ((x ^ (x >> 27)) * 0x94D049BB133111EB) & M64
    return x ^ (x >> 31)


def runtime_noise(seed, n):
    """x^0 exactly as core/noise.h fill_normal(seed) (SplitMix64 + Box-Muller), as float32,
    so that `evla step --observation io.safetensors --seed S` starts from the same x^0."""
    out = np.zeros(n, np.float32)
    for i in range(0, n, 2):
        a = _splitmix64((seed * 0x100000001B3 + i) & M64)
        b = _splitmix64(a ^ 0xD1B54A32D192ED03)
        u1 = (float(a >> 11) + 1.0) * 2.0 ** -53
        u2 = float(b >> 11) * 2.0 ** -53
        r = np.sqrt(-2.0 * np.log(u1))
        out[i] = np.float32(r * np.cos(2.0 * np.pi * u2))
        if i + 1 < n:
            out[i + 1] = np.float32(r * np.sin(2.0 * np.pi * u2))
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--model", default="models/tiny-gr00t")
    ap.add_argument("--episode", required=True, help="a recorded episode folder (evla sim --record)")
    ap.add_argument("--call", type=int, default=0, help="agent call (row of images.npy)")
    ap.add_argument("--noise-seed", type=int, default=7,
                    help="x^0 = core/noise.h fill_normal(seed), the x^0 of Policy::reset(seed)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--case", default=None)
    ap.add_argument("--evla", default=None,
                    help="also run `EVLA step --observation OUT/io.safetensors --seed NOISE_SEED "
                         "--print-actions` and compare its chunk (printed to 4 decimals)")
    a = ap.parse_args()
    torch.set_num_threads(1)

    model, tok = vm.load_model_dir(a.model, dtype=torch.float64)
    cfg = model.cfg
    with open(os.path.join(a.episode, "episode.json")) as f:
        meta_ep = json.load(f)
    images = np.load(os.path.join(a.episode, "images.npy"))
    states = np.load(os.path.join(a.episode, "state.npy"))
    chunks = np.load(os.path.join(a.episode, "chunks.npy"))
    c = a.call
    instruction = meta_ep["instruction"]
    ids = tok.encode(instruction, cfg["llm"]["max_text_tokens"], warn=False)
    cams = [images]
    if cfg["image"]["cameras"] == 2:
        wp = os.path.join(a.episode, "wrist.npy")
        if not os.path.exists(wp):
            raise SystemExit(f"{wp}: missing; the model has two cameras (record with --wrist-camera)")
        cams.append(np.load(wp))
    elif cfg["image"]["cameras"] != 1:
        raise SystemExit(f"{a.model}: image.cameras {cfg['image']['cameras']} (1 or 2 supported)")
    imgs = [torch.from_numpy(cam[c].astype(np.float64)) for cam in cams]
    state = f32(torch.from_numpy(states[c].astype(np.float64)))
    h = cfg["head"]
    # x^0 exactly as Policy::reset(seed): the stream times the config's head.noise_scale.
    scale = np.float32(h.get("noise_scale", 1.0))
    noise = f32(torch.from_numpy((scale * runtime_noise(a.noise_seed, h["horizon"] * h["action_dim"]))
                                 .reshape(h["horizon"], h["action_dim"])))

    trace = {}
    with torch.no_grad():
        _, actions = model.step(imgs, ids, state, noise, trace=trace)
    io = io_tensors(cfg, imgs, state, noise, trace, actions)

    with open(os.path.join(a.model, "model.safetensors"), "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    case = a.case or os.path.basename(os.path.normpath(a.out))
    meta = {"instruction": instruction, "token_ids": json.dumps(ids), "case": case,
            "generator": "tools/python/make_agreement.py (float64 reference stored as F32)",
            "model": os.path.normpath(a.model), "model_sha256": sha,
            "episode": f"{meta_ep['task']}/{meta_ep['variant']}/seed {meta_ep['seed']}",
            "call": str(c), "noise_seed": str(a.noise_seed)}
    os.makedirs(a.out, exist_ok=True)
    save_file(io, os.path.join(a.out, "io.safetensors"), dtype="F32", metadata=meta)

    errs = check_f32(model, imgs, ids, state, noise, io, cfg)
    worst = max(max(e for e in v if e == e) for v in errs.values())
    print(f"{case}: {a.model} (sha256 {sha[:16]}...), {meta['episode']} call {c}, "
          f"token_ids {ids}, T = {io['out.vision'].shape[0]}")
    print("float32 vs float64, max|a-b|/max|b|:   chained      isolated")
    for k, (ec, ei) in errs.items():
        print(f"   {k:28s} {ec:10.2e}   {ei:10.2e}")
    print(f"worst {worst:.2e}")
    np.set_printoptions(precision=4, suppress=True, linewidth=150)
    print("out.actions[:3]:\n", actions[:3].numpy())
    print("expert chunk[:3]:\n", chunks[c][:3])
    rc = 0 if worst < 1e-4 else 1
    if a.evla:
        import subprocess
        cmd = [a.evla, "step", "--model", a.model, "--observation",
               os.path.join(a.out, "io.safetensors"), "--seed", str(a.noise_seed), "--steps", "1",
               "--warmup", "0", "--threads", "1", "--print-actions"]
        txt = subprocess.run(cmd, check=True, capture_output=True, text=True).stdout
        lines = txt.split("action chunk")[1].strip().split("\n")[1:1 + h["horizon"]]
        cpp = np.array([[float(v) for v in ln.split()] for ln in lines])
        d = np.abs(cpp - actions.numpy()).max()
        print(f"C++ `evla step` chunk vs float64: max abs diff {d:.2e} (C++ printed to 1e-4; "
              f"max |a| {np.abs(actions.numpy()).max():.3f})")
        if d > 1.5e-4:
            rc = 1
    return rc


if __name__ == "__main__":
    sys.exit(main())
