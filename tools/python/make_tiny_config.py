"""Writes the "tiny" benchmark configs and prints their parameter counts per module.

    /usr/bin/python3 tools/python/make_tiny_config.py [--out tools/python/configs]

tiny-flow.json: the docs/MODEL.md example (64x64 image, 1 camera, ViT patch 8 width 128 x 4
layers, LLM width 192 x 8 layers with GQA 6/2 heads of 32, flow_dit head width 128 x 4 layers,
M = 4 Euler steps, K = 16 actions of dim 7, state dim 8). tiny-ddim.json: the same backbone
with a ddim_dit head, M = 10 DDIM steps, no guidance (cfg_scale 1). Normalization is left at its
default (mean 0, std 1). Counts use the 41-word vocabulary of the random-model writer
(bench_torch.DEFAULT_VOCAB); the embedding is llm.embed (vocab x 192).
"""
import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vla_model as vm  # noqa: E402
from bench_torch import DEFAULT_VOCAB  # noqa: E402


def tiny(head_type):
    head = {"type": head_type, "width": 128, "layers": 4, "heads": 4, "mlp": 512, "eps": 1e-6,
            "steps": 4, "horizon": 16, "action_dim": 7, "state_dim": 8}
    if head_type == "ddim_dit":
        head.update({"steps": 10, "train_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02,
                     "cfg_scale": 1.0, "clip_sample": 0.0})
    return {
        "format": "evla-vla-1",
        "name": "tiny-flow" if head_type == "flow_dit" else "tiny-ddim",
        "image": {"height": 64, "width": 64, "cameras": 1},
        "vision": {"patch": 8, "width": 128, "layers": 4, "heads": 4, "mlp": 512, "eps": 1e-6},
        "llm": {"width": 192, "layers": 8, "heads": 6, "kv_heads": 2, "head_dim": 32, "mlp": 512,
                "rope_theta": 10000.0, "eps": 1e-6, "max_text_tokens": 16},
        "head": head,
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "configs"))
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    for ht in ("flow_dit", "ddim_dit"):
        cfg = tiny(ht)
        path = os.path.join(args.out, cfg["name"] + ".json")
        with open(path, "w") as f:
            json.dump(cfg, f, indent=2)
            f.write("\n")
        m = vm.VLA(cfg, len(DEFAULT_VOCAB))
        pc = vm.param_counts(m)
        emb = m.llm.embed.weight.numel()
        print(f"{os.path.relpath(path)}: total {pc['total']:,} parameters ({pc['total'] / 1e6:.3f} M): "
              f"vision {pc['vision']:,}, llm {pc['llm']:,} (of which embed {emb:,}), "
              f"head {pc['head']:,}")


if __name__ == "__main__":
    main()
