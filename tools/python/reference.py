"""Golden reference generator for the C++ whole-model tests (docs/PYTHON.md).

    /usr/bin/python3 tools/python/reference.py --out tests/data

Builds two small models of docs/MODEL.md with seeded random weights (one `flow_dit`, one
`ddim_dit` with classifier-free guidance), runs one control step in float64 and writes, per case,
to OUT/golden_flow/ and OUT/golden_ddim/:
  config.json, vocab.txt, model.safetensors (F32 weights),
  io.safetensors: inputs and every segment's output (computed in float64, stored as F32):
    input.image.{c} [H, W, 3] (pixel values 0..255), input.state [S], input.noise [K, A] (x^0),
    out.vision [T, Dl], out.llm_layer.{i} [T, Dl] (the last one is z, after llm.norm),
    out.head_prepare.state_token [Dh] (flow) / out.head_prepare.cbase [Dh] (ddim),
    out.head_prepare.cross_k.{b} / cross_v.{b} [T, Dh] (flow, odd b; the runtime's head_kv segment),
    out.head_step.{m} [K, A] (x^{m+1}), out.actions [K, A] (un-normalised chunk);
    __metadata__: instruction, token_ids (JSON list), case.
The float64 reference uses exactly the F32-rounded weights and inputs that are stored.
Then it re-runs the model in float32 and prints the max relative error against float64 for
each segment, both chained (float32 end to end) and isolated (each segment fed the golden input).
"""
import argparse
import copy
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vla_model as vm  # noqa: E402
from safetensors_io import save_file  # noqa: E402

VOCAB = ["<unk>", "<pad>", "pick", "up", "the", "red", "block", "put", "into", "top", "drawer",
         "cup", "then", "stop", "open", "close", "green", "move", "near", "stack", "on", "it"]


def _q(x):
    """Round to a multiple of 1/256 (exactly representable in F32 and in JSON)."""
    return [float(round(v * 256) / 256) for v in x]


def case_configs():
    g = np.random.default_rng(7)
    flow = {
        "format": "evla-vla-1",
        "name": "golden-flow",
        "image": {"height": 16, "width": 24, "cameras": 2},
        "vision": {"patch": 4, "width": 32, "layers": 2, "heads": 2, "mlp": 64, "eps": 1e-6},
        "llm": {"width": 48, "layers": 4, "heads": 4, "kv_heads": 2, "head_dim": 16, "mlp": 80,
                "rope_theta": 10000.0, "eps": 1e-6, "max_text_tokens": 8},
        "head": {"type": "flow_dit", "width": 32, "layers": 3, "heads": 2, "mlp": 64,
                 "eps": 1e-6, "steps": 4, "horizon": 6, "action_dim": 7, "state_dim": 8},
        "normalization": {
            "state_mean": _q(g.normal(0, 0.5, 8)), "state_std": _q(g.uniform(0.2, 2.0, 8)),
            "action_mean": _q(g.normal(0, 0.1, 7)), "action_std": _q(g.uniform(0.05, 0.5, 7))},
    }
    ddim = {
        "format": "evla-vla-1",
        "name": "golden-ddim",
        "image": {"height": 16, "width": 16, "cameras": 1},
        "vision": {"patch": 4, "width": 32, "layers": 2, "heads": 4, "mlp": 48, "eps": 1e-6},
        "llm": {"width": 40, "layers": 4, "heads": 4, "kv_heads": 1, "head_dim": 16, "mlp": 72,
                "rope_theta": 1000.0, "eps": 1e-5, "max_text_tokens": 12},
        "head": {"type": "ddim_dit", "width": 32, "layers": 3, "heads": 2, "mlp": 96,
                 "eps": 1e-6, "steps": 5, "horizon": 6, "action_dim": 7, "state_dim": 8,
                 "train_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02,
                 "cfg_scale": 1.5, "clip_sample": 2.0},
        "normalization": {
            "state_mean": _q(g.normal(0, 0.5, 8)), "state_std": _q(g.uniform(0.2, 2.0, 8)),
            "action_mean": _q(g.normal(0, 0.1, 7)), "action_std": _q(g.uniform(0.05, 0.5, 7))},
    }
    # The CogACT cognition-feature condition (head.pool "last"), no guidance.
    ddim_last = copy.deepcopy(ddim)
    ddim_last["name"] = "golden-ddim-last"
    ddim_last["head"].update({"pool": "last", "cfg_scale": 1.0, "clip_sample": 4.0})
    return [
        ("golden_flow", flow, "Put the RED block into the top drawer!", 1001),
        # "zebra" is not in the vocabulary -> <unk>.
        ("golden_ddim", ddim, "pick up the zebra cup,  then stop", 2002),
        ("golden_ddim_last", ddim_last, "open the drawer", 3003),
    ]


def init_random(model, seed, gain=0.7):
    """Seeded, non-degenerate init: linear W ~ N(0, gain/sqrt(in)) (0.07..0.15 here), biases
    N(0, 0.05), norm weights 1 + N(0, 0.1), LN biases N(0, 0.05), position embeddings N(0, 0.2),
    token embeddings and null_cond N(0, 0.5), adaLN biases N(0, 0.3) so gates and scales matter.
    Values are rounded to F32 (the reference computes with exactly the stored weights)."""
    gen = torch.Generator().manual_seed(seed)

    def rn(shape, std, mean=0.0):
        return torch.randn(shape, generator=gen, dtype=torch.float64) * std + mean

    with torch.no_grad():
        for name, mod in model.named_modules():
            if isinstance(mod, torch.nn.Linear):
                mod.weight.copy_(rn(mod.weight.shape, gain / np.sqrt(mod.in_features)))
                if mod.bias is not None:
                    std = 0.3 if name.endswith("ada") else 0.05
                    mod.bias.copy_(rn(mod.bias.shape, std))
            elif isinstance(mod, torch.nn.LayerNorm):
                mod.weight.copy_(rn(mod.weight.shape, 0.1, 1.0))
                mod.bias.copy_(rn(mod.bias.shape, 0.05))
            elif isinstance(mod, vm.RMSNorm):
                mod.weight.copy_(rn(mod.weight.shape, 0.1, 1.0))
            elif isinstance(mod, torch.nn.Embedding):
                mod.weight.copy_(rn(mod.weight.shape, 0.5))
        for name, p in model.named_parameters():
            if name.endswith("pos_embed"):
                p.copy_(rn(p.shape, 0.2))
            elif name.endswith("null_cond"):
                p.copy_(rn(p.shape, 0.5))
            p.copy_(p.float().double())


def rel_err(a, b):
    a = torch.as_tensor(a, dtype=torch.float64)
    b = torch.as_tensor(b, dtype=torch.float64)
    return float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))


def f32(t):
    return torch.as_tensor(t).float().double()


def io_tensors(cfg, images, state, noise, trace, actions):
    """The tensors of an io.safetensors (the table in the module docstring) from one traced step."""
    h = cfg["head"]
    io = {}
    for c, img in enumerate(images):
        io[f"input.image.{c}"] = img
    io["input.state"] = state
    io["input.noise"] = noise
    io["out.vision"] = trace["out.vision"]
    for i in range(cfg["llm"]["layers"]):
        io[f"out.llm_layer.{i}"] = trace[f"out.llm_layer.{i}"]
    prep = trace["prepared"]
    if h["type"] == "flow_dit":
        io["out.head_prepare.state_token"] = prep["s_tok"][0]
        for b, (K, V) in sorted(prep["kv"].items()):
            io[f"out.head_prepare.cross_k.{b}"] = K[0]
            io[f"out.head_prepare.cross_v.{b}"] = V[0]
    else:
        io["out.head_prepare.cbase"] = prep["cbase"][0]
    for m in range(h["steps"]):
        io[f"out.head_step.{m}"] = trace[f"out.head_step.{m}"]
    io["out.actions"] = actions
    return io


def make_case(name, cfg, instruction, seed, out_dir, verbose=True):
    tok = vm.Tokenizer(VOCAB)
    ids = tok.encode(instruction, cfg["llm"]["max_text_tokens"], warn=False)
    model = vm.VLA(cfg, len(tok)).double().eval()
    init_random(model, seed)
    h, im = cfg["head"], cfg["image"]
    g = torch.Generator().manual_seed(seed + 1)
    images = [torch.randint(0, 256, (im["height"], im["width"], 3), generator=g).double()
              for _ in range(im["cameras"])]
    sm, ss = np.array(cfg["normalization"]["state_mean"]), np.array(cfg["normalization"]["state_std"])
    state = f32(torch.randn(h["state_dim"], generator=g, dtype=torch.float64) * torch.tensor(ss)
                + torch.tensor(sm))
    noise = f32(torch.randn(h["horizon"], h["action_dim"], generator=g, dtype=torch.float64))

    trace = {}
    with torch.no_grad():
        _, actions = model.step(images, ids, state, noise, trace=trace)

    io = io_tensors(cfg, images, state, noise, trace, actions)

    d = os.path.join(out_dir, name)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    tok.save(os.path.join(d, "vocab.txt"))
    save_file(dict(model.state_dict()), os.path.join(d, "model.safetensors"), dtype="F32",
              metadata={"generator": "tools/python/reference.py", "seed": str(seed)})
    meta = {"instruction": instruction, "token_ids": json.dumps(ids), "case": name,
            "generator": "tools/python/reference.py (float64 reference stored as F32)"}
    save_file(io, os.path.join(d, "io.safetensors"), dtype="F32", metadata=meta)

    errs = check_f32(model, images, ids, state, noise, io, cfg)
    if verbose:
        sizes = {f: os.path.getsize(os.path.join(d, f)) for f in sorted(os.listdir(d))}
        T = io["out.vision"].shape[0]
        print(f"== {name}: {h['type']}, T={T} tokens, token_ids={ids}, params="
              f"{vm.param_counts(model)}")
        print("   files: " + ", ".join(f"{k} {v / 1024:.1f} KiB" for k, v in sizes.items()))
        xM = trace["out.head_step.%d" % (h["steps"] - 1)]
        print(f"   max |out.actions| = {float(actions.abs().max()):.4g}, "
              f"max |x^M| = {float(xM.abs().max()):.4g}")
        print("   float32 vs float64, max|a-b|/max|b|:   chained      isolated")
        for k, (ec, ei) in errs.items():
            print(f"   {k:28s} {ec:10.2e}   {ei:10.2e}")
    return errs


def check_f32(model64, images, ids, state, noise, io, cfg):
    """float32 model vs the float64 golden values. 'chained' runs float32 end to end;
    'isolated' feeds each segment its golden (F32-rounded) input."""
    m32 = copy.deepcopy(model64).float()
    errs = {}
    tr = {}
    with torch.no_grad():
        m32.step([i.float() for i in images], ids, state.float(), noise.float(), trace=tr)
        iso = {}
        iso["out.vision"] = m32.vision_segment([i.float() for i in images], ids)
        L = cfg["llm"]["layers"]
        prev = io["out.vision"]
        for i in range(L):
            iso[f"out.llm_layer.{i}"] = m32.llm_layer(i, prev.float())
            prev = io[f"out.llm_layer.{i}"]
        z = io[f"out.llm_layer.{L - 1}"].float()
        prep = m32.head_prepare(z, m32.normalize_state(state.float()))
        xm = noise
        for m in range(cfg["head"]["steps"]):
            iso[f"out.head_step.{m}"] = m32.head_step(m, xm.float(), prep)
            xm = io[f"out.head_step.{m}"]
    for k in io:
        if k.startswith("out.") and k in tr:
            errs[k] = (rel_err(tr[k], io[k]), rel_err(iso[k], f32(io[k])) if k in iso else
                       float("nan"))
    return errs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="tests/data", help="output folder (default tests/data)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    worst = 0.0
    for name, cfg, instr, seed in case_configs():
        errs = make_case(name, cfg, instr, seed, args.out)
        worst = max([worst] + [x for e in errs.values() for x in e if x == x])
    print(f"worst float32-vs-float64 relative error over all segments: {worst:.2e}")
    if worst > 1e-4:
        print("ERROR: float32 disagrees with the float64 reference by more than 1e-4")
        sys.exit(1)


if __name__ == "__main__":
    main()
