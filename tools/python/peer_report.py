"""The peers section of docs/PERFORMANCE.md: ours against ONNX Runtime, OpenVINO, PyTorch 2 eager
and torch.compile on the same weights, rounds interleaved (tools/bench-report --peers).

For each model and thread count it runs `rounds` rounds; a round runs ours (`evla bench step`)
and then every peer (tools/python/peers.py time) once, each for `steps` timed steps after
`warmup`; a runtime's figure is the median of its round medians, with the range of the rounds.
The load average before and after each run is kept. The section sits between the markers
<!-- peers --> and <!-- /peers --> of the page; a full `tools/bench-report` keeps it.
"""
import datetime
import json
import os
import platform
import statistics
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PEERS_PY = os.path.join(HERE, "peers.py")
VENV_PY = os.path.join(ROOT, ".venv-peers", "bin", "python")
BIG_MODEL_BYTES = 200e6
MARK_BEGIN, MARK_END = "<!-- peers -->", "<!-- /peers -->"
PEERS_DEFAULT = ("ort", "openvino", "torch", "torch-compile")
PEER_NAMES = {"ort": "ONNX Runtime", "openvino": "OpenVINO", "torch": "PyTorch 2 eager",
              "torch-compile": "torch.compile"}


def sanitize_name(name):
    """The C++ writer's folder name for a model (eval/model_source.cpp, sanitize_name)."""
    r = "".join(ch if ch.isalnum() and ch.isascii() or ch in "._-" else "_" for ch in name[:64]) or "model"
    return "_" + r[1:] if r[0] == "." else r


def private_temp_root():
    """The runtime's private temp folder (eval/model_source.cpp, private_temp_root): mode 0700."""
    root = os.path.join(tempfile.gettempdir(), f"evla-{os.geteuid()}")
    if not os.path.isdir(root):
        os.mkdir(root, 0o700)
    return root


def random_model_dir(name, seed=1):
    """Where `evla bench step --config` writes a config's random weights (random_model_path)."""
    return os.path.join(private_temp_root(), f"random-{sanitize_name(name)}-{seed}")


def model_name(model):
    cfg = os.path.join(model, "config.json") if os.path.isdir(model) else model
    with open(cfg) as f:
        return json.load(f)["name"]


def ours_json(run, log, evla, wdir, threads, steps, warmup, out):
    ok, _, lb, la = run([evla, "bench", "step", "--model", wdir, "--threads", str(threads), "--steps", str(steps),
                         "--warmup", str(warmup), "--json", out], f"ours {os.path.basename(wdir)} x{threads}")
    r = json.load(open(out))[0] if ok else None
    return r, f"{lb} -> {la}"


def run_peers(run, log, evla, models, threads_list, rounds, steps, warmup, work, peers):
    """-> list of per-(model, threads) dicts; raw JSON under work/peers/."""
    pdir = os.path.join(work, "peers")
    os.makedirs(pdir, exist_ok=True)
    results = []
    for model in models:
        name = model_name(model)
        if os.path.isdir(model):
            wdir = model
        else:  # random weights, written by one short step of ours
            ok, _, _, _ = run([evla, "bench", "step", "--config", model, "--threads", "1", "--steps", "1", "--warmup", "0"],
                              f"ours {name}: write random weights")
            wdir = random_model_dir(name)
            if not ok or not os.path.isdir(wdir):
                sys.exit(f"bench-report --peers: {model}: no random weights in {wdir}")
        # A big model (the SmolVLA shape: 1.6 GB, ~1 s a step) gets fewer steps per run.
        big = os.path.getsize(os.path.join(wdir, "model.safetensors")) > BIG_MODEL_BYTES
        m_steps, m_warmup = (min(steps, 5), min(warmup, 1)) if big else (steps, warmup)
        edir = os.path.join(private_temp_root(), "peers", name)  # the graph and per-run JSON: not in docs/
        ok, out, _, _ = run(["/usr/bin/python3", PEERS_PY, "export", wdir, edir], f"export {name} (torch 1.13, ONNX)")
        if not ok:
            sys.exit(f"bench-report --peers: exporting {name} failed")
        run([VENV_PY, PEERS_PY, "census", edir], f"census {name}")
        meta = json.load(open(os.path.join(edir, "meta.json")))
        with open(os.path.join(pdir, f"export_{name}.json"), "w") as f:
            json.dump(meta, f, indent=1)
        for th in threads_list:
            rec = {"name": name, "threads": th, "steps": m_steps, "warmup": m_warmup, "weights": os.path.relpath(wdir, ROOT) if wdir.startswith(ROOT) else wdir,
                   "export": meta, "rounds": [], "runtimes": {}}
            for rd in range(rounds):
                row = {}
                o, load = ours_json(run, log, evla, wdir, th, m_steps, m_warmup, os.path.join(edir, f"ours_t{th}_r{rd}.json"))
                row["ours"] = {"median_ms": o["median_ms"] if o else None, "load": load,
                               "cmd": log[-1]["cmd"]}
                for p in peers:
                    js = os.path.join(edir, f"{p}_t{th}_r{rd}.json")
                    ok, _, lb, la = run([VENV_PY, PEERS_PY, "time", edir, "--peer", p, "--threads", str(th),
                                         "--iters", str(m_steps), "--warmup", str(m_warmup), "--json", js],
                                        f"{p} {name} x{th} round {rd + 1}")
                    r = json.load(open(js)) if ok and os.path.exists(js) else None
                    row[p] = {"median_ms": r["median_ms"] if r else None, "load": f"{lb} -> {la}",
                              "cmd": log[-1]["cmd"], "error": r["error"] if r else None,
                              "runtime": r["runtime"] if r else None, "build_s": r["build_s"] if r else None}
                rec["rounds"].append(row)
            for k in ["ours"] + list(peers):
                ms = [row[k]["median_ms"] for row in rec["rounds"] if row[k]["median_ms"] is not None]
                last = next((row[k] for row in rec["rounds"] if row[k]["median_ms"] is not None), {})
                rec["runtimes"][k] = {"median_ms": statistics.median(ms) if ms else None,
                                      "min_ms": min(ms) if ms else None, "max_ms": max(ms) if ms else None,
                                      "runtime": last.get("runtime"), "error": last.get("error"),
                                      "build_s": last.get("build_s"), "ok_rounds": len(ms)}
            results.append(rec)
            with open(os.path.join(pdir, f"result_{name}_t{th}.json"), "w") as f:
                json.dump(rec, f, indent=1)
    return results


def fmt(x, nd=3):
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(results, peers, started, finished, rounds, steps, warmup, command):
    L = [MARK_BEGIN, "## Peers: ONNX Runtime, OpenVINO, PyTorch 2 (`tools/bench-report --peers`)", ""]
    w = L.append
    w(f"Generated by `{command}` from {started} to {finished} on {platform.machine()} "
      f"({os.cpu_count()} CPUs; {cpu_model()}). Every runtime runs the same weights at F32, batch 1, under "
      "`env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OPENBLAS_NUM_THREADS=1` with the thread count of the row. "
      f"{rounds} round{'s' if rounds != 1 else ''}, interleaved (ours, then each peer, then the next round); each run times {steps} steps "
      f"after {warmup} warm-up steps ({min(steps, 5)} after {min(warmup, 1)} for a model of over {BIG_MODEL_BYTES / 1e6:.0f} MB); the figure is the median of the round medians, [the range of the rounds].")
    w("")
    w("What each runtime runs (tools/python/peers.py):")
    w("- **ours**: `evla bench step --model DIR`: the whole `Policy::step`, tokenizer and state normalisation included.")
    w("- **ONNX Runtime / OpenVINO**: the graph exported from the PyTorch reference (tools/python/vla_model.py) by "
      "torch 1.13's `torch.onnx.export`, opset 17: one graph with the M denoising steps unrolled, constants folded; "
      "the tokenizer stays outside (the graph takes token ids). ONNX Runtime: CPU provider, ORT_ENABLE_ALL, "
      "sequential, intra-op threads = the row's. OpenVINO: CPU plugin, LATENCY hint, f32 precision hint, "
      "INFERENCE_NUM_THREADS = the row's. Both fuse ops (attention, layer norm, GELU) by their own graph passes.")
    w("- **PyTorch 2 eager / torch.compile**: the reference module's batched forward on the same weights "
      "(torch.set_num_threads = the row's); torch.compile with inductor, default mode, compiled before the timed steps.")
    w("- Before timing, each peer's actions are checked against the float64 reference on the same inputs "
      "(relative max-norm error, bound 1e-3); the column `error` shows it. Ours is checked by the test suite "
      "against the same reference (tests/test_model_golden.cpp and the goldens of tests/data/).")
    w("")
    versions = {}
    for rec in results:
        for k, v in rec["runtimes"].items():
            if v.get("runtime"):
                versions[k] = v["runtime"]
    if versions:
        w("Versions: " + "; ".join(f"{PEER_NAMES.get(k, k)}: {v}" for k, v in versions.items()) + ".")
        w("")
    head = "| model | threads | ours ms | " + " | ".join(f"{PEER_NAMES[p]} ms | /ours" for p in peers) + " |"
    w(head)
    w("| --- | ---: | ---: | " + " | ".join("---: | ---:" for _ in peers) + " |")
    for rec in results:
        o = rec["runtimes"]["ours"]
        cells = [rec["name"], str(rec["threads"]), f"{fmt(o['median_ms'])} [{fmt(o['min_ms'])}-{fmt(o['max_ms'])}]"]
        for p in peers:
            r = rec["runtimes"][p]
            if r["median_ms"] is None:
                cells += ["failed", "-"]
                continue
            cells.append(f"{fmt(r['median_ms'])} [{fmt(r['min_ms'])}-{fmt(r['max_ms'])}]")
            cells.append(f"**{r['median_ms'] / o['median_ms']:.2f}x**" if o["median_ms"] else "-")
        w("| " + " | ".join(cells) + " |")
    w("")
    w("`/ours` is the peer's time over ours (above 1: ours is faster). Target: at least 1.3x against "
      "every peer at 1 and 2 threads.")
    w("")
    w("| model | threads | peer | error vs float64 | build / compile s | rounds ok |")
    w("| --- | ---: | --- | ---: | ---: | ---: |")
    for rec in results:
        for p in peers:
            r = rec["runtimes"][p]
            err = "-" if r["error"] is None else f"{r['error']:.1e}"
            w(f"| {rec['name']} | {rec['threads']} | {PEER_NAMES[p]} | {err} | {fmt(r['build_s'], 1)} | "
              f"{r['ok_rounds']} |")
    w("")
    w("Graph of each export (node count, most frequent op types first), and the load average of every run: "
      "docs/perf/peers/ (export_*.json, result_*.json; the graphs themselves are written to "
      "$TMPDIR/evla-<uid>/peers/, not kept).")
    w("")
    for rec in results:
        if rec["threads"] != results[0]["threads"]:
            continue
        m = rec["export"]
        nodes = m.get("nodes")
        if nodes:
            top = ", ".join(f"{k} {v}" for k, v in list(nodes.items())[:8])
            w(f"- {rec['name']}: {sum(nodes.values())} nodes ({top}, ...); {m['tokens']} text tokens; "
              f"{m['onnx_bytes'] / 1e6:.1f} MB.")
        else:
            w(f"- {rec['name']}: {m['tokens']} text tokens; {m['onnx_bytes'] / 1e6:.1f} MB.")
    w(MARK_END)
    return L


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    flags = open("/proc/cpuinfo").read()
                    isa = "AVX-512" if " avx512f" in flags else ("AVX2" if " avx2" in flags else "no AVX2")
                    return line.split(":", 1)[1].strip() + f", {isa}"
    except OSError:
        pass
    return "unknown CPU"


def splice(page_path, block_lines):
    """Writes the block between the markers of the page (appended before "## Raw data" if absent)."""
    old = open(page_path).read() if os.path.exists(page_path) else "# Performance\n"
    block = "\n".join(block_lines)
    a, b = old.find(MARK_BEGIN), old.find(MARK_END)
    if a >= 0 and b > a:
        new = old[:a] + block + old[b + len(MARK_END):]
    else:
        at = old.find("\n## Raw data")
        new = (old[:at + 1] + block + "\n\n" + old[at + 1:]) if at >= 0 else old.rstrip("\n") + "\n\n" + block + "\n"
    with open(page_path, "w") as f:
        f.write(new)


def kept_block(page_path):
    """The peers block of an existing page, for a full regeneration to keep."""
    if not os.path.exists(page_path):
        return None
    old = open(page_path).read()
    a, b = old.find(MARK_BEGIN), old.find(MARK_END)
    return old[a:b + len(MARK_END)] if a >= 0 and b > a else None


def now():
    return datetime.datetime.utcnow().strftime("%Y-%m-%d %H:%M UTC")
