#!/usr/bin/python3
"""Writes the fuzzers' seed corpora under tests/fuzz/corpus/<target>/ (committed; rerun to refresh).

    /usr/bin/python3 tests/fuzz/make_corpus.py EPISODE_DIR

EPISODE_DIR: a short recording, e.g.
    evla sim --task pick_place --episodes 1 --record --image-size 16 --max-steps 24 \
        --frame-episodes 0 --quiet --out /tmp/rec      # -> /tmp/rec/pick_place/ep_000000
Only the standard library is used: seeds are small, valid (and a few invalid) files.
"""
import json
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import msgpack_min  # noqa: E402

here = os.path.dirname(os.path.abspath(__file__))
root = os.path.dirname(os.path.dirname(here))


def put(target, name, data):
    d = os.path.join(here, "corpus", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def safetensors(tensors, metadata=None, pad=True):
    header, blobs, off = {}, [], 0
    for name, dtype, shape, raw in tensors:
        header[name] = {"dtype": dtype, "shape": shape, "data_offsets": [off, off + len(raw)]}
        blobs.append(raw)
        off += len(raw)
    if metadata:
        header["__metadata__"] = metadata
    h = json.dumps(header).encode()
    if pad:
        h += b" " * ((8 - len(h) % 8) % 8)
    return struct.pack("<Q", len(h)) + h + b"".join(blobs)


def f32(*v):
    return struct.pack("<%df" % len(v), *v)


# evla run-op (tests/fuzz/harness.h run_op): op index byte (cpu::op_names() order), attribute
# lines, "\n--\n", a safetensors file of the inputs.
RUN_OPS = ["linear", "attention", "rmsnorm", "layernorm", "adaln_modulate", "rope", "gelu_tanh", "silu",
           "swiglu_mlp", "gelu_mlp", "gated_residual", "add", "patch_embed", "timestep_embedding", "euler_step",
           "ddim_step", "linear_cka", "centred_gram", "cka_with_anchor"]


def run_op_input(op, attrs, tensors):
    return (bytes([RUN_OPS.index(op)]) + "\n".join("%s=%s" % kv for kv in attrs).encode() + b"\n--\n" +
            (safetensors(tensors) if tensors else b""))


def ramp(n, scale=0.1):
    return f32(*[scale * ((i * 7) % 11 - 5) for i in range(n)])


def run_op_seeds():
    put("run_op", "attention_qkv", run_op_input("attention", [("heads", "2"), ("kv_heads", "1"), ("causal", "1")],
                                                [("qkv", "F32", [3, 32], ramp(96))]))
    put("run_op", "rmsnorm", run_op_input("rmsnorm", [("eps", "1e-5")], [("x", "F32", [3, 8], ramp(24)), ("w", "F32", [8], ramp(8))]))
    put("run_op", "rope", run_op_input("rope", [("heads", "2"), ("theta", "500000"), ("pos0", "3")], [("x", "F32", [4, 16], ramp(64))]))
    put("run_op", "timestep_embedding", run_op_input("timestep_embedding", [("t", "250"), ("dim", "16")], []))
    put("run_op", "ddim_step", run_op_input("ddim_step", [("alpha_bar", "0.3"), ("alpha_bar_prev", "0.6"), ("clip", "1")],
                                            [("x", "F32", [7], ramp(7)), ("eps", "F32", [7], ramp(7, 0.2))]))
    put("run_op", "gated_residual", run_op_input("gated_residual", [], [("x", "F32", [2, 4], ramp(8)), ("y", "F32", [2, 4], ramp(8)),
                                                                        ("gate", "F32", [4], ramp(4))]))


def serve_seeds():
    # evla serve's observation decoder (tests/fuzz/harness.h serve): openpi-style messages.
    m = msgpack_min
    put("serve", "observation", m.pack(m.observation()))
    put("serve", "reset_true", m.pack(m.observation(reset=True)))
    put("serve", "state_f64", m.pack(m.observation(observation__state=m.ndarray("<f8", (8,), m.f64(*m.STATE)))))
    put("serve", "reset_npgeneric", m.pack(m.observation(reset={b"__npgeneric__": True, b"data": False, b"dtype": "|b1"})))
    put("serve", "extra_keys", m.pack(m.observation(extra=[1, -2, 3.5, None, "x", {"k": b"v"}])))
    put("serve", "reject_nan_state", m.pack(m.observation(observation__state=m.ndarray("<f4", (8,), m.f32(*([float("nan")] * 8))))))
    put("serve", "reject_missing_prompt", m.pack(m.observation(prompt=None)))


def serve_gr00t_seeds():
    # evla serve --protocol gr00t's router and observation decoder (tests/fuzz/harness.h serve_gr00t).
    m = msgpack_min
    put("serve_gr00t", "get_action", m.pack(m.gr00t_request()))
    put("serve_gr00t", "get_action_two_frames", m.pack(m.gr00t_request(observation=m.gr00t_observation(frames=2))))
    put("serve_gr00t", "ping", m.pack(m.gr00t_request("ping")))
    put("serve_gr00t", "reset", m.pack({"endpoint": "reset", "data": {"options": None}}))
    put("serve_gr00t", "get_modality_config", m.pack(m.gr00t_request("get_modality_config")))
    put("serve_gr00t", "state_f64", m.pack(m.gr00t_request(observation=m.gr00t_observation(
        state__eef=m.gr00t_array("<f8", (1, 1, 6), m.f64(*m.STATE[:6]))))))
    nd = lambda dtype, shape, data: {b"nd": True, b"type": dtype, b"kind": b"", b"shape": list(shape), b"data": data}
    put("serve_gr00t", "msgpack_numpy_form", m.pack(m.gr00t_request(observation=m.gr00t_observation(
        video__front=nd("|u1", (1, 1, m.H, m.W, 3), bytes(m.H * m.W * 3)),
        state__eef=nd("<f4", (1, 1, 6), m.f32(*m.STATE[:6]))))))
    put("serve_gr00t", "reject_pickle", b"\x80\x04\x95" + bytes(20))
    put("serve_gr00t", "reject_nan_state", m.pack(m.gr00t_request(observation=m.gr00t_observation(
        state__eef=m.gr00t_array("<f4", (1, 1, 6), m.f32(*([float("nan")] * 6)))))))
    put("serve_gr00t", "reject_batch_2", m.pack(m.gr00t_request(observation=m.gr00t_observation(
        video__front=m.gr00t_array("|u1", (2, 1, m.H, m.W, 3), bytes(2 * m.H * m.W * 3))))))


def main():
    run_op_seeds()
    serve_seeds()
    serve_gr00t_seeds()
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    ep = sys.argv[1]
    # safetensors: F32 / F16 / BF16, metadata, 1-4 dims, an empty tensor, unpadded header.
    put("safetensors", "f32_2d", safetensors([("w", "F32", [2, 3], f32(1, 2, 3, 4, 5, 6)),
                                               ("b", "F32", [3], f32(0.5, -1, 2))], {"format": "pt"}))
    put("safetensors", "f16", safetensors([("h", "F16", [4], struct.pack("<4H", 0x3C00, 0x8000, 0x7C00, 0x0001))]))
    put("safetensors", "bf16", safetensors([("b", "BF16", [2, 2], struct.pack("<4H", 0x3F80, 0xC000, 0x7F80, 0x7FC1))]))
    put("safetensors", "four_dims", safetensors([("x", "F32", [1, 2, 1, 2], f32(1, 2, 3, 4))], pad=False))
    put("safetensors", "empty_tensor", safetensors([("e", "F32", [0, 4], b""), ("s", "F32", [], f32(7))]))
    # config: the committed models' configs and the golden ones.
    for name in ("tiny-gr00t", "tiny-cogact"):
        with open(os.path.join(root, "models", name, "config.json"), "rb") as f:
            put("config", name, f.read())
    for name in ("golden_flow", "golden_ddim"):
        p = os.path.join(root, "tests", "data", name, "config.json")
        if os.path.exists(p):
            with open(p, "rb") as f:
                put("config", name, f.read())
    # tokenizer: vocab, NUL, instruction.
    with open(os.path.join(root, "models", "tiny-gr00t", "vocab.txt"), "rb") as f:
        vocab = f.read()
    put("tokenizer", "model_vocab", vocab + b"\0put the red cube on the plate")
    put("tokenizer", "unknown_words", vocab + b"\0Pick UP the Purple cube, quickly!")
    put("tokenizer", "crlf", b"<unk>\r\n<pad>\r\nopen\r\ndrawer\r\n\0open the drawer")
    put("tokenizer", "special", b"<unk>\n<pad>\n<bos>\ncube\n\0cube cube cube")
    # episode: mode byte 0 (.npy), 1 (episode.json), 2 (whole folder).
    files = {}
    for n in ("episode.json", "state.npy", "actions.npy", "chunks.npy", "time.npy", "images.npy"):
        with open(os.path.join(ep, n), "rb") as f:
            files[n] = f.read()
    for n in ("state.npy", "actions.npy", "time.npy"):
        put("episode", "npy_" + n.split(".")[0], b"\0" + files[n])
    put("episode", "reject_json_only", b"\1" + files["episode.json"])
    sep = b"\n--\n"
    order = ("episode.json", "state.npy", "actions.npy", "chunks.npy", "time.npy", "images.npy")
    put("episode", "folder", b"\2" + sep.join(files[n] for n in order))
    put("episode", "folder_no_images", b"\2" + sep.join(files[n] for n in order[:-1]))


if __name__ == "__main__":
    main()
