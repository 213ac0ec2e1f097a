"""Peer runtimes on our weights and inputs: ONNX Runtime, OpenVINO, PyTorch 2 eager and
torch.compile (docs/PERFORMANCE.md, "Peers"; docs/PYTHON.md, "Peers").

    /usr/bin/python3 tools/python/peers.py export MODEL_DIR OUT_DIR [--seed 1]
    .venv-peers/bin/python tools/python/peers.py time OUT_DIR --peer ort --threads 1 \
        [--iters 30] [--warmup 5] [--json FILE]

`export` (Debian's PyTorch 1.13, tools/setup.sh --with-python) loads MODEL_DIR (config.json,
model.safetensors, vocab.txt: a trained model or a directory written by `evla bench step
--config`), draws seeded inputs as tools/python/bench_torch.py does, and writes to OUT_DIR:
  model.onnx     the whole control step as one graph (torch.onnx.export, opset 17): vision,
                 every LLM layer, the head's preparation and its M denoising steps unrolled, the
                 action un-normalisation. The tokenizer stays outside (the graph takes ids).
  inputs.npz     images (uint8 [1, C, H, W, 3]), ids (int64 [1, n]), state, noise
  reference.npz  actions of the float64 reference model on those inputs (actions64) and of the
                 float32 PyTorch 1.13 model (actions32)
  meta.json      model, torch version, opset, token count (`census`, in the virtual environment,
                 adds the graph's node count per op type)
`time` (the virtual environment of tools/setup.sh --with-peers) runs one peer on that graph or,
for the PyTorch 2 peers, on MODEL_DIR's weights through tools/python/vla_model.py. It first
checks the peer's actions against actions64 (max-norm error relative to max |actions64|, bound
--tol, default 1e-3: FP32 over a few dozen layers), and refuses to time a peer that misses it;
then --warmup untimed steps and --iters timed steps; prints and writes (--json) the median.

Peers and their settings (what a user would pick; the same thread count as ours):
  ort            onnxruntime CPUExecutionProvider, ORT_ENABLE_ALL, intra-op threads = --threads,
                 inter-op 1, sequential execution
  openvino       OpenVINO CPU plugin, INFERENCE_NUM_THREADS = --threads, PERFORMANCE_HINT
                 LATENCY, INFERENCE_PRECISION_HINT f32 (no silent BF16 on AVX-512 BF16 parts)
  torch          PyTorch 2 eager, torch.set_num_threads(--threads), no_grad
  torch-compile  the same module through torch.compile (inductor, default mode); compile time is
                 reported apart and not timed
Fairness: run with OPENBLAS_NUM_THREADS=1 and OPENBLAS_CORETYPE / OPENBLAS_L2_SIZE unset, on an
otherwise idle machine (tools/bench-report --peers does; it warns otherwise).
"""
import argparse
import collections
import json
import os
import statistics
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

PEERS = ("ort", "openvino", "torch", "torch-compile")
OPSET = 17


def step_module(model):
    """The batched full step as a module: (images, ids, state, noise) -> actions [1, K, A]."""
    import torch

    class Step(torch.nn.Module):
        def __init__(self, m):
            super().__init__()
            self.m = m

        def forward(self, images, ids, state, noise):
            return self.m(images, ids, state, noise)[1]

    return Step(model).eval()


def draw_inputs(model, tok, seed):
    """Seeded inputs drawn as tools/python/bench_torch.py draws them, batch 1."""
    c = model.cfg
    im, h = c["image"], c["head"]
    rng = np.random.default_rng(seed)
    images = rng.integers(0, 256, (1, im["cameras"], im["height"], im["width"], 3), dtype=np.uint8)
    state = (np.asarray(c["normalization"]["state_mean"])
             + rng.normal(size=h["state_dim"]) * np.asarray(c["normalization"]["state_std"]))
    noise = rng.normal(size=(1, h["horizon"], h["action_dim"]))
    # The token count of `evla bench step`'s synthetic observation (eval/model_source.cpp): up to 8
    # words of the model's vocabulary after <unk> and <pad>; the graph is traced at that count.
    n = min(c["llm"]["max_text_tokens"], 8)
    ids = [2 + (i * 5 + seed) % (len(tok) - 2) for i in range(n)]
    return {"images": images, "ids": np.asarray(ids, dtype=np.int64).reshape(1, -1),
            "state": state.astype(np.float32).reshape(1, -1), "noise": noise.astype(np.float32)}


def torch_inputs(inp):
    import torch
    return tuple(torch.from_numpy(inp[k]) for k in ("images", "ids", "state", "noise"))


def export(model_dir, out_dir, seed):
    import warnings

    import torch
    import torch.nn.functional as F
    import vla_model as vm

    # The tracer warns at every shape check and constant table of the reference; the graph is
    # traced at this model's fixed shapes on purpose.
    warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
    os.makedirs(out_dir, exist_ok=True)
    model, tok = vm.load_model_dir(model_dir, dtype=torch.float32)
    inp = draw_inputs(model, tok, seed)
    with torch.inference_mode():
        a32 = step_module(model)(*torch_inputs(inp)).numpy()
        m64 = vm.load_model_dir(model_dir, dtype=torch.float64)[0]
        a64 = step_module(m64)(*torch_inputs(inp)).numpy()
    # A layer norm without parameters does not export in torch 1.13: give it explicit ones / zeros
    # (the same values).
    plain_ln = vm.ln0

    def ln0_export(x, eps):
        n = x.shape[-1]
        return F.layer_norm(x, (n,), torch.ones(n, dtype=x.dtype), torch.zeros(n, dtype=x.dtype), eps)

    vm.ln0 = ln0_export
    path = os.path.join(out_dir, "model.onnx")
    try:
        with torch.no_grad():
            torch.onnx.export(step_module(model), torch_inputs(inp), path, opset_version=OPSET,
                              input_names=["images", "ids", "state", "noise"], output_names=["actions"],
                              do_constant_folding=True)
    finally:
        vm.ln0 = plain_ln
    np.savez(os.path.join(out_dir, "inputs.npz"), **inp)
    np.savez(os.path.join(out_dir, "reference.npz"), actions64=a64, actions32=a32)
    meta = {"model_dir": os.path.abspath(model_dir), "name": model.cfg["name"], "seed": seed,
            "torch_export": torch.__version__, "opset": OPSET, "tokens": int(inp["ids"].shape[1]),
            "onnx_bytes": os.path.getsize(path),
            "torch32_error": rel_error(a32, a64)}
    with open(os.path.join(out_dir, "meta.json"), "w") as f:
        json.dump(meta, f, indent=1)
    print(f"peers export: {path} ({meta['onnx_bytes'] / 1e6:.1f} MB, opset {OPSET}, {meta['tokens']} text "
          f"tokens); torch {torch.__version__} float32 vs float64: {meta['torch32_error']:.2e}")


def census(out_dir):
    """Adds the exported graph's node count per op type to meta.json (needs the onnx package)."""
    import onnx
    g = onnx.load(os.path.join(out_dir, "model.onnx"), load_external_data=False).graph
    mp = os.path.join(out_dir, "meta.json")
    meta = json.load(open(mp))
    meta["nodes"] = dict(collections.Counter(n.op_type for n in g.node).most_common())
    with open(mp, "w") as f:
        json.dump(meta, f, indent=1)
    print(f"peers census: {sum(meta['nodes'].values())} nodes in {out_dir}/model.onnx")


def rel_error(a, ref):
    a, ref = np.asarray(a, dtype=np.float64), np.asarray(ref, dtype=np.float64)
    if a.shape != ref.shape:
        raise ValueError(f"actions: shape {a.shape}, expected {ref.shape}")
    if not np.isfinite(a).all():
        return float("inf")
    return float(np.max(np.abs(a - ref)) / max(1e-12, np.max(np.abs(ref))))


def make_runner(peer, out_dir, inp, threads):
    """-> (run() -> actions ndarray, description, seconds spent building)."""
    t0 = time.perf_counter()
    onnx_path = os.path.join(out_dir, "model.onnx")
    if peer == "ort":
        import onnxruntime as ort
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads
        so.inter_op_num_threads = 1
        so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        sess = ort.InferenceSession(onnx_path, so, providers=["CPUExecutionProvider"])
        feeds = {k: inp[k] for k in ("images", "ids", "state", "noise")}
        return (lambda: sess.run(["actions"], feeds)[0]), f"onnxruntime {ort.__version__}", time.perf_counter() - t0
    if peer == "openvino":
        import openvino as ov
        core = ov.Core()
        compiled = core.compile_model(core.read_model(onnx_path), "CPU",
                                      {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                                       "INFERENCE_PRECISION_HINT": "f32", "NUM_STREAMS": 1})
        req = compiled.create_infer_request()
        feeds = {k: inp[k] for k in ("images", "ids", "state", "noise")}
        out = compiled.output(0)

        def run():
            req.infer(feeds)
            return req.get_tensor(out).data.copy()
        return run, f"openvino {ov.__version__}", time.perf_counter() - t0
    if peer in ("torch", "torch-compile"):
        import torch
        import vla_model as vm
        torch.set_num_threads(threads)
        meta = json.load(open(os.path.join(out_dir, "meta.json")))
        model, _ = vm.load_model_dir(meta["model_dir"], dtype=torch.float32)
        mod = step_module(model)
        if peer == "torch-compile":
            mod = torch.compile(mod)
        args = torch_inputs(inp)

        def run():  # no_grad, not inference_mode: dynamo's guards fail on inference tensors
            with torch.no_grad():
                return mod(*args).numpy()
        desc = f"torch {torch.__version__}" + (" torch.compile (inductor)" if peer == "torch-compile" else " eager")
        if peer == "torch-compile":
            run()  # the compilation, reported apart
        return run, desc, time.perf_counter() - t0
    raise ValueError(f"--peer: '{peer}' is not one of {', '.join(PEERS)}")


def time_peer(out_dir, peer, threads, iters, warmup, tol, json_path):
    for k in ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE"):
        if os.environ.get(k) is not None:
            print(f"warning: {k} is set; unset it for a fair comparison", file=sys.stderr)
    inp = dict(np.load(os.path.join(out_dir, "inputs.npz")))
    ref = np.load(os.path.join(out_dir, "reference.npz"))["actions64"]
    run, desc, build_s = make_runner(peer, out_dir, inp, threads)
    err = rel_error(run(), ref)
    if not err <= tol:
        sys.exit(f"peers: {peer} ({desc}) on {out_dir}: actions differ from the float64 reference by "
                 f"{err:.3e} (relative max-norm), above --tol {tol:g}: not timed")
    for _ in range(warmup):
        run()
    ms = []
    for _ in range(iters):
        t0 = time.perf_counter()
        run()
        ms.append((time.perf_counter() - t0) * 1e3)
    res = {"peer": peer, "runtime": desc, "threads": threads, "iters": iters, "warmup": warmup,
           "median_ms": statistics.median(ms), "mean_ms": statistics.mean(ms), "min_ms": min(ms),
           "error": err, "build_s": build_s, "onnx": os.path.join(out_dir, "model.onnx")}
    print(f"{peer}: {desc}, {threads} thread(s): median {res['median_ms']:.3f} ms, min {res['min_ms']:.3f} ms "
          f"over {iters} steps after {warmup}; error vs float64 {err:.2e}; built in {build_s:.1f} s")
    if json_path:
        with open(json_path, "w") as f:
            json.dump(res, f, indent=1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="the graph, the inputs and the reference actions")
    e.add_argument("model_dir")
    e.add_argument("out_dir")
    e.add_argument("--seed", type=int, default=1)
    c = sub.add_parser("census", help="count the exported graph's nodes per op type into meta.json")
    c.add_argument("out_dir")
    t = sub.add_parser("time", help="time one peer on an exported directory")
    t.add_argument("out_dir")
    t.add_argument("--peer", required=True, choices=PEERS)
    t.add_argument("--threads", type=int, default=1)
    t.add_argument("--iters", type=int, default=30)
    t.add_argument("--warmup", type=int, default=5)
    t.add_argument("--tol", type=float, default=1e-3)
    t.add_argument("--json", metavar="FILE")
    a = ap.parse_args()
    if a.cmd == "export":
        export(a.model_dir, a.out_dir, a.seed)
    elif a.cmd == "census":
        census(a.out_dir)
    else:
        time_peer(a.out_dir, a.peer, a.threads, a.iters, a.warmup, a.tol, a.json)


if __name__ == "__main__":
    main()
