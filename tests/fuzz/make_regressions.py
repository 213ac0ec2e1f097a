#!/usr/bin/python3
"""Writes the hand-made regression inputs under tests/fuzz/regressions/<target>/ (committed).

    /usr/bin/python3 tests/fuzz/make_regressions.py

Each input reaches a guard that keeps a parser from reading out of bounds, overflowing a size
or accepting garbage; all must be rejected (names start with "reject"). Crashes found by
tools/fuzz are copied next to them unchanged (docs/ROBUSTNESS.md, "Fuzzing"). The doctest
suite replays every file (tests/test_fuzz_corpus.cpp) and fails if a target's folder is empty.
Only the standard library is used.
"""
import json
import os
import struct
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import msgpack_min  # noqa: E402

here = os.path.dirname(os.path.abspath(__file__))


def put(target, name, data):
    d = os.path.join(here, "regressions", target)
    os.makedirs(d, exist_ok=True)
    with open(os.path.join(d, name), "wb") as f:
        f.write(data if isinstance(data, bytes) else data.encode())


def safetensors_header(header, data=b""):
    h = json.dumps(header).encode()
    h += b" " * ((8 - len(h) % 8) % 8)
    return struct.pack("<Q", len(h)) + h + data


def npy(descr, shape, payload, version=1):
    shape_txt = "(" + "".join("%d, " % d for d in shape).rstrip(" ") + ")"
    h = ("{'descr': '%s', 'fortran_order': False, 'shape': %s, }" % (descr, shape_txt)).encode()
    pad = (64 - (10 + len(h) + 1) % 64) % 64
    h += b" " * pad + b"\n"
    return b"\x93NUMPY" + bytes([version, 0]) + struct.pack("<H", len(h)) + h + payload


def serve_gr00t_regressions():
    # evla serve --protocol gr00t: the guards of serve/gr00t_msgpack.cpp (the .npy header) and gr00t_protocol.cpp.
    m = msgpack_min

    def with_eef(arr):
        return m.pack(m.gr00t_request(observation=m.gr00t_observation(state__eef=arr)))
    put("serve_gr00t", "reject_npy_header_past_end", with_eef({"__ndarray_class__": True, "as_npy": b"\x93NUMPY\x01\x00\xff\x00{'descr"}))
    put("serve_gr00t", "reject_npy_header_too_long", with_eef({"__ndarray_class__": True, "as_npy": b"\x93NUMPY\x02\x00\xff\xff\xff\xff"}))
    put("serve_gr00t", "reject_npy_shape_overflow", with_eef(m.gr00t_array("<f4", (1 << 40, 1 << 40, 6), b"")))
    put("serve_gr00t", "reject_npy_rank_6", with_eef(m.gr00t_array("<f4", (1, 1, 1, 1, 1, 6), m.f32(*m.STATE[:6]))))
    put("serve_gr00t", "reject_npy_object", with_eef(m.gr00t_array("|O", (1, 1, 6), bytes(48))))
    put("serve_gr00t", "reject_npy_fortran", with_eef(m.gr00t_array("<f4", (1, 2, 3), m.f32(*m.STATE[:6]), fortran=True)))
    put("serve_gr00t", "reject_npy_truncated", with_eef(m.gr00t_array("<f4", (1, 1, 6), m.f32(*m.STATE[:5]))))
    put("serve_gr00t", "reject_npy_unterminated", with_eef({"__ndarray_class__": True, "as_npy": b"\x93NUMPY\x01\x00\x06\x00{'desc"}))
    put("serve_gr00t", "reject_nd_object", with_eef({b"nd": True, b"type": "|O", b"kind": b"O", b"shape": [1, 1, 6],
                                                     b"data": b"\x80\x04N."}))
    put("serve_gr00t", "reject_torch_zip", b"PK\x03\x04" + bytes(30))
    put("serve_gr00t", "reject_unknown_endpoint", m.pack({"endpoint": "kill"}))
    put("serve_gr00t", "reject_language_empty_list", m.pack(m.gr00t_request(observation=m.gr00t_observation(
        language__annotation_human=None, **{"language__annotation.human.task_description": [[]]}))))


def serve_regressions():
    # evla serve's observation decoder: the guards of serve/msgpack_doc.cpp, msgpack_numpy.cpp, mapping.cpp.
    m = msgpack_min
    put("serve", "reject_deep_nesting", m.pack(m.observation(extra=m.Raw(b"\x91" * 100000 + b"\xc0"))))
    put("serve", "reject_array_claims_4g_items", b"\xdd\xff\xff\xff\xff\xc0")
    put("serve", "reject_bin_past_end", m.pack(m.observation())[:-40] + b"\xc6\xff\xff\xff\xf0")
    put("serve", "reject_shape_overflow", m.pack(m.observation(observation__image=m.ndarray("|u1", (1 << 40, 1 << 40, 3), b""))))
    put("serve", "reject_truncated_data", m.pack(m.observation(observation__state=m.ndarray("<f4", (8,), m.f32(1, 2, 3)))))
    put("serve", "reject_rank_5", m.pack(m.observation(observation__state=m.ndarray("<f4", (1, 1, 1, 1, 8), m.f32(*m.STATE)))))
    put("serve", "reject_negative_dim", m.pack(m.observation(observation__state=m.ndarray("<f4", (-8,), m.f32(*m.STATE)))))
    put("serve", "reject_big_endian", m.pack(m.observation(observation__state=m.ndarray(">f4", (8,), m.f32(*m.STATE)))))
    put("serve", "reject_image_size", m.pack(m.observation(observation__image=m.ndarray("|u1", (6, 4, 3), bytes(72)))))
    put("serve", "reject_duplicate_key", m.pack(m.observation())[:1] + struct.pack(">I", 5) + m.pack(m.observation())[5:] +
        m.pack("prompt") + m.pack("other"))
    put("serve", "reject_inf_f64", m.pack(m.observation(observation__state=m.ndarray("<f8", (8,), m.f64(1e300, *m.STATE[1:])))))
    put("serve", "reject_prompt_too_long", m.pack(m.observation(prompt="a" * 2000)))
    put("serve", "reject_reset_string", m.pack(m.observation(reset="yes")))
    put("serve", "reject_trailing_bytes", m.pack(m.observation()) + b"\x00")


def main():
    serve_regressions()
    serve_gr00t_regressions()
    # safetensors
    # 2^32 x 2^32 x 16 floats: the element count wraps a 64-bit product (the overflow guard).
    put("safetensors", "reject_shape_overflow",
        safetensors_header({"w": {"dtype": "F32", "shape": [1 << 32, 1 << 32, 16], "data_offsets": [0, 0]}}))
    # A header length near 2^64: 8 + length wraps around.
    put("safetensors", "reject_header_length_wraps", struct.pack("<Q", 0xFFFFFFFFFFFFFFF8) + b"{}")
    # The byte range ends past the data area by one byte.
    put("safetensors", "reject_range_past_end",
        safetensors_header({"w": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]}}, struct.pack("<f", 1.0) + b"\0\0\0"))
    # Two tensors sharing bytes.
    put("safetensors", "reject_overlap",
        safetensors_header({"a": {"dtype": "F32", "shape": [2], "data_offsets": [0, 8]},
                            "b": {"dtype": "F32", "shape": [2], "data_offsets": [4, 12]}}, b"\0" * 12))
    # config
    with open(os.path.join(here, "corpus", "config", "golden_flow"), "rb") as f:
        base = json.loads(f.read())
    c = json.loads(json.dumps(base))
    c["llm"]["kv_heads"] = 0  # a zero divisor
    put("config", "reject_zero_kv_heads", json.dumps(c, indent=1))
    c = json.loads(json.dumps(base))
    c["vision"]["patch"] = 0  # a zero patch size (division, zero patches)
    put("config", "reject_zero_patch", json.dumps(c, indent=1))
    c = json.loads(json.dumps(base))
    c["image"]["height"] = 1 << 40  # does not fit an int
    put("config", "reject_huge_image", json.dumps(c, indent=1))
    put("config", "reject_truncated", json.dumps(base)[:-7])
    # tokenizer: vocab, NUL, instruction.
    put("tokenizer", "reject_duplicate_word", b"<unk>\n<pad>\ncube\ncube\n\0cube")
    put("tokenizer", "reject_punctuation_only", b"<unk>\n<pad>\ncube\n\0?!,.")
    put("tokenizer", "reject_empty_vocab", b"\0cube")
    put("tokenizer", "reject_too_many_words", b"<unk>\n<pad>\ncube\n\0" + b"cube " * 17)
    # episode: mode byte 0 (.npy), 1 (episode.json), 2 (folder).
    # .npy whose shape's element count overflows 64 bits.
    put("episode", "reject_npy_shape_overflow", b"\0" + npy("<f4", [1 << 62, 1 << 62], b""))
    # .npy whose header length runs past the file.
    put("episode", "reject_npy_header_past_end", b"\0" + b"\x93NUMPY\x01\x00" + struct.pack("<H", 0xFFFF) + b"{'descr'")
    # .npy with one float missing from its payload.
    put("episode", "reject_npy_truncated", b"\0" + npy("<f4", [2, 3], struct.pack("<5f", 1, 2, 3, 4, 5)))
    # A whole recorded folder (the corpus seed) whose episode.json claims more records than the
    # arrays hold, and one claiming a negative count.
    with open(os.path.join(here, "corpus", "episode", "folder"), "rb") as f:
        parts = f.read()[1:].split(b"\n--\n")
    meta = json.loads(parts[0])
    for name, records in (("reject_folder_records_past_arrays", meta["records"] + 1),
                          ("reject_folder_negative_records", -3)):
        m = dict(meta, records=records)
        put("episode", name, b"\2" + b"\n--\n".join([json.dumps(m, indent=2).encode()] + parts[1:]))
    hostile(base)


def hostile(base):
    """The crafted hostile inputs, one or more per class (docs/ROBUSTNESS.md, "Hostile input")."""
    # Deep nesting: an error path once serialised the value and recursed off the stack.
    c = json.loads(json.dumps(base))
    c["name"] = "@"
    text = json.dumps(c)
    put("config", "reject_deep_array_name", text.replace('"@"', "[" * 100000 + "]" * 100000))
    put("config", "reject_deep_objects", text.replace('"@"', '{"a":' * 30000 + "1" + "}" * 30000))
    put("config", "reject_deep_unterminated", "[" * 100000)
    # Nested objects with long keys: the duplicate-key check once copied the path per level.
    key = "k" * 4096
    put("config", "reject_long_keys_nested", "".join('{"%s%d":' % (key, i) for i in range(60)) + "1" + "}" * 60)
    # The token count's product once overflowed int64 (2^72 tokens wrapped to a few).
    c = json.loads(json.dumps(base))
    c["image"] = {"height": 1 << 24, "width": 1 << 24, "cameras": 1 << 24}
    c["vision"]["patch"] = 1
    put("config", "reject_token_overflow", json.dumps(c, indent=1))
    c = json.loads(json.dumps(base))
    c["name"] = "\u001b[2Jtiny"  # a control character: printed, and part of a folder name
    put("config", "reject_name_control", json.dumps(c))
    c = json.loads(json.dumps(base))
    c["llm"]["head_dim"] = 258  # beyond the attention kernel's 256, once found at the first step
    put("config", "reject_head_dim_limit", json.dumps(c, indent=1))
    put("safetensors", "reject_deep_shape",
        safetensors_header({"t": {"dtype": "F32", "shape": "@", "data_offsets": [0, 4]}}).replace(
            b'"@"', b"[" * 100000 + b"1" + b"]" * 100000))
    put("safetensors", "reject_deep_metadata", safetensors_header({"__metadata__": "@"}).replace(
        b'"@"', b'{"k":' * 1000 + b'"v"' + b"}" * 1000))
    # A zero-width tensor with 2^40 rows (88 bytes) once made row-wise ops spin for hours.
    put("safetensors", "reject_empty_huge_extent",
        safetensors_header({"x": {"dtype": "F32", "shape": [1 << 40, 0], "data_offsets": [0, 0]}}))
    put("episode", "reject_deep_episode_json", b"\1" + b"[" * 100000 + b"]" * 100000)
    # run-op: the attribute parser and the ops' checks (op index byte, attributes, "\n--\n", tensors).
    ops = ["linear", "attention", "rmsnorm", "layernorm", "adaln_modulate", "rope", "gelu_tanh", "silu",
           "swiglu_mlp", "gelu_mlp", "gated_residual", "add", "patch_embed", "timestep_embedding", "euler_step",
           "ddim_step", "linear_cka", "centred_gram", "cka_with_anchor"]

    def run_op(name, attrs, tensors):
        tensors_bytes = b""
        if tensors:
            header, blobs, off = {}, [], 0
            for tname, shape in tensors:
                n = 1
                for d in shape:
                    n *= d
                raw = struct.pack("<%df" % n, *([0.25] * n))
                header[tname] = {"dtype": "F32", "shape": shape, "data_offsets": [off, off + len(raw)]}
                blobs.append(raw)
                off += len(raw)
            tensors_bytes = safetensors_header(header, b"".join(blobs))
        return bytes([ops.index(name)]) + "\n".join(attrs).encode() + b"\n--\n" + tensors_bytes

    put("run_op", "reject_attention_kv_heads_negative", run_op("attention", ["heads=2", "kv_heads=-1"], [("qkv", [3, 32])]))
    put("run_op", "reject_attention_heads_wrap", run_op("attention", ["heads=4294967298"], [("qkv", [3, 32])]))
    put("run_op", "reject_attention_heads_suffix", run_op("attention", ["heads=2abc"], [("q", [3, 16]), ("k", [3, 8]), ("v", [3, 8])]))
    put("run_op", "reject_rope_theta_zero", run_op("rope", ["heads=2", "theta=0"], [("x", [3, 16])]))
    put("run_op", "reject_rmsnorm_negative_eps", run_op("rmsnorm", ["eps=-1e-6"], [("x", [3, 8]), ("w", [8])]))
    put("run_op", "reject_timestep_huge_t", run_op("timestep_embedding", ["t=1e300", "dim=16"], []))
    put("run_op", "reject_ddim_alpha_zero", run_op("ddim_step", ["alpha_bar=0", "alpha_bar_prev=0.5"], [("x", [4]), ("eps", [4])]))
    for name, extra in (("rmsnorm", [("w", [0])]), ("rope", []), ("gated_residual", [("y", [1 << 40, 0]), ("gate", [0])])):
        put("run_op", "reject_%s_zero_width_huge_rows" % name,
            run_op(name, ["heads=1"] if name == "rope" else [], [("x", [1 << 40, 0])] + extra))


if __name__ == "__main__":
    main()
