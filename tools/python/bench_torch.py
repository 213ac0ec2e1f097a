"""PyTorch-eager peer benchmark of one full control step at batch 1 (docs/PYTHON.md, "Benchmark").

    OPENBLAS_NUM_THREADS=1 /usr/bin/python3 tools/python/bench_torch.py MODEL_DIR --threads 1
    OPENBLAS_NUM_THREADS=1 /usr/bin/python3 tools/python/bench_torch.py \
        --random tools/python/configs/tiny-flow.json --threads 2

MODEL_DIR holds config.json, model.safetensors and vocab.txt (e.g. a directory written by the C++
`evla` random-model writer or by the trainer), so both runtimes time the same weights.
`--random CONFIG.json` builds seeded random weights for a config instead.

Fairness: this script changes no global setting except torch.set_num_threads(--threads). Run it
with OPENBLAS_NUM_THREADS=1 and with OPENBLAS_CORETYPE and OPENBLAS_L2_SIZE unset (it warns
otherwise), on an otherwise idle machine, with the same thread count as the C++ benchmark.

It runs --warmup untimed steps, then --iters timed steps of the segment plan (vision,
llm_layer(0..L-1), head_prepare, head_step(0..M-1)) under torch.inference_mode(), and prints the
mean / median / min latency in ms and the rate in Hz, and the mean time of each segment.
The timed step includes tokenisation and state normalisation, as `Policy::step` does.
"""
import argparse
import json
import os
import statistics
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vla_model as vm  # noqa: E402

# Same words as the C++ random-model writer (runtime/random_model.cpp, default_vocabulary()).
DEFAULT_VOCAB = ["<unk>", "<pad>", "pick", "up", "the", "a", "cube", "and", "place", "it", "on",
                 "onto", "plate", "stack", "red", "green", "blue", "yellow", "open", "close",
                 "drawer", "top", "middle", "bottom", "move", "near", "to", "from", "conveyor",
                 "belt", "center", "of", "object", "put", "in", "into", "can", "coke", "sponge",
                 "apple", "bowl"]


def random_model(cfg_path, seed):
    import reference
    with open(cfg_path) as f:
        cfg = json.load(f)
    tok = vm.Tokenizer(DEFAULT_VOCAB)
    model = vm.VLA(cfg, len(tok)).double()
    reference.init_random(model, seed)
    return model.float().eval(), tok


def timed_step(model, tok, images, instruction, state, noise, seg):
    """One control step through the segment plan; appends segment times (s) to `seg`."""
    c = model.cfg
    pc = time.perf_counter
    t0 = pc()
    ids = tok.encode(instruction, c["llm"]["max_text_tokens"], warn=False)
    x = model.vision_segment(images, ids)
    t1 = pc()
    seg["vision"].append(t1 - t0)
    for i in range(c["llm"]["layers"]):
        x = model.llm_layer(i, x)
        t2 = pc()
        seg["llm_layer"].append(t2 - t1)
        t1 = t2
    prep = model.head_prepare(x, model.normalize_state(state))
    t2 = pc()
    seg["head_prepare"].append(t2 - t1)
    t1 = t2
    xm = noise
    for m in range(c["head"]["steps"]):
        xm = model.head_step(m, xm, prep)
        t2 = pc()
        seg["head_step"].append(t2 - t1)
        t1 = t2
    a = model.unnormalize_actions(xm)
    t2 = pc()
    return a, t2 - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("model_dir", nargs="?", help="config.json + model.safetensors + vocab.txt")
    ap.add_argument("--random", metavar="CONFIG.json", help="random weights for this config")
    ap.add_argument("--seed", type=int, default=1, help="seed for --random weights and inputs")
    ap.add_argument("--threads", type=int, default=1, help="torch.set_num_threads (default 1)")
    ap.add_argument("--warmup", type=int, default=10)
    ap.add_argument("--iters", type=int, default=50)
    ap.add_argument("--instruction", default="pick up the red cube and place it on the plate")
    ap.add_argument("--json", metavar="FILE", help="also write the results as JSON")
    args = ap.parse_args()
    if (args.model_dir is None) == (args.random is None):
        ap.error("give exactly one of MODEL_DIR or --random CONFIG.json")

    env = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OPENBLAS_CORETYPE",
                                          "OPENBLAS_L2_SIZE", "OMP_NUM_THREADS")}
    if env["OPENBLAS_NUM_THREADS"] != "1":
        print("warning: run with OPENBLAS_NUM_THREADS=1 for a fair comparison", file=sys.stderr)
    for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if env[k] is not None:
            print(f"warning: {k} is set ({env[k]}); unset it for a fair comparison",
                  file=sys.stderr)

    torch.set_num_threads(args.threads)
    if args.random:
        model, tok = random_model(args.random, args.seed)
        src = f"random weights for {args.random} (seed {args.seed})"
    else:
        model, tok = vm.load_model_dir(args.model_dir, dtype=torch.float32)
        src = args.model_dir
    c = model.cfg
    im, h = c["image"], c["head"]
    rng = np.random.default_rng(args.seed)
    images = torch.from_numpy(rng.integers(0, 256, (im["cameras"], im["height"], im["width"], 3),
                                           dtype=np.uint8))
    state = torch.tensor(np.asarray(c["normalization"]["state_mean"])
                         + rng.normal(size=h["state_dim"]) * np.asarray(c["normalization"]["state_std"]),
                         dtype=torch.float32)
    noise = torch.from_numpy(rng.normal(size=(h["horizon"], h["action_dim"])).astype(np.float32))

    def fresh():
        return {"vision": [], "llm_layer": [], "head_prepare": [], "head_step": []}

    with torch.inference_mode():
        seg = fresh()
        for _ in range(args.warmup):
            timed_step(model, tok, images, args.instruction, state, noise, seg)
        seg = fresh()
        totals = []
        for _ in range(args.iters):
            _, t = timed_step(model, tok, images, args.instruction, state, noise, seg)
            totals.append(t)

    ms = [t * 1e3 for t in totals]
    mean, med = statistics.mean(ms), statistics.median(ms)
    pcount = vm.param_counts(model)
    print(f"model: {src} ({c['name']}, {h['type']}, {pcount['total'] / 1e6:.3f} M parameters)")
    print(f"torch {torch.__version__}, threads {torch.get_num_threads()}, env "
          + ", ".join(f"{k}={v}" for k, v in env.items()))
    print(f"full step (batch 1), {args.iters} steps after {args.warmup} warm-up: "
          f"mean {mean:.3f} ms, median {med:.3f} ms, min {min(ms):.3f} ms -> "
          f"{1e3 / mean:.1f} Hz (mean), {1e3 / med:.1f} Hz (median)")
    per_step = {}
    counts = {"vision": 1, "llm_layer": c["llm"]["layers"], "head_prepare": 1,
              "head_step": h["steps"]}
    for k, v in seg.items():
        tot = sum(v) / args.iters * 1e3
        per_step[k] = tot
        print(f"  {k:13s} x{counts[k]:<3d} {tot:9.3f} ms per step  "
              f"({tot / counts[k]:.3f} ms each, {100 * tot / mean:5.1f}%)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"model": src, "name": c["name"], "head": h["type"],
                       "parameters": pcount, "threads": args.threads, "iters": args.iters,
                       "warmup": args.warmup, "mean_ms": mean, "median_ms": med,
                       "min_ms": min(ms), "hz_mean": 1e3 / mean,
                       "segments_ms_per_step": per_step, "env": env,
                       "torch": torch.__version__}, f, indent=2)


if __name__ == "__main__":
    main()
