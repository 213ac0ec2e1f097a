"""PyTorch implementation of the VLA model family defined in docs/MODEL.md (normative).

`state_dict()` keys are exactly the tensor names of docs/MODEL.md / model.safetensors.
Everything works in float32 or float64 (`model.double()`), on CPU or CUDA, PyTorch >= 1.13.

Inference API (batch 1, unbatched tensors, one segment at a time, as the C++ plan runs):
    model = VLA(cfg, vocab_size)                       # or load_model_dir(dir)
    x   = model.vision_segment(images, text_ids)       # images [C, H, W, 3] 0..255 -> [T, Dl]
    x   = model.llm_layer(i, x)                        # i = 0..L-1; the last one applies llm.norm
    prep = model.head_prepare(z, state_n)              # per-step-invariant head state
    x   = model.head_step(m, x, prep)                  # x^m [K, A] -> x^{m+1}
    x_norm, actions = model.step(images, text_ids, state, noise)

Batched API (trainer): `backbone(images [B,C,H,W,3], ids [B,n], text_mask [B,n])` -> z [B,T,Dl],
`prepare_batch`, `flow_velocity`, `ddim_eps`, `sample`, and the losses `flow_matching_loss`,
`ddim_loss`, `training_loss`. Text padding must be at the end of each row (`text_mask` False
there); the LLM is causal, so real tokens never see the padding, and the head masks it out.

Precision note (resolution of docs/MODEL.md, followed by the C++ runtime): the RoPE cos/sin
tables, the sinusoidal timestep embedding temb(t, D) and the DDPM/DDIM schedule are computed in
double precision and then rounded to the compute dtype (F32); all other compute is in the
compute dtype.
"""
import json
import math
import os
import re

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

FORMAT = "evla-vla-1"

# ----------------------------------------------------------------------------------------------
# Config

_SCHEMA = {
    "image": {"height": int, "width": int, "cameras": int},
    "vision": {"patch": int, "width": int, "layers": int, "heads": int, "mlp": int, "eps": float},
    "llm": {"width": int, "layers": int, "heads": int, "kv_heads": int, "head_dim": int,
            "mlp": int, "rope_theta": float, "eps": float, "max_text_tokens": int},
    "head": {"type": str, "width": int, "layers": int, "heads": int, "mlp": int, "eps": float,
             "steps": int, "horizon": int, "action_dim": int, "state_dim": int,
             "train_timesteps": int, "beta_start": float, "beta_end": float,
             "cfg_scale": float, "clip_sample": float, "noise_scale": float, "pool": str,
             "state_since_vision": bool},
    "normalization": {"state_mean": list, "state_std": list, "action_mean": list,
                      "action_std": list},
}
HEAD_DEFAULTS = {"train_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02,
                 "cfg_scale": 1.0, "clip_sample": 0.0, "noise_scale": 1.0, "pool": "mean",
                 "state_since_vision": False}
HEAD_TYPES = ("flow_dit", "ddim_dit")
HEAD_POOLS = ("mean", "last")  # ddim_dit condition: mean of z over the tokens, or the last token's z


class ConfigError(ValueError):
    pass


def validate_config(cfg, source="config.json"):
    """Validates a config dict per docs/MODEL.md and returns a copy with defaults filled in
    (head ddim keys, normalization). Raises ConfigError naming the field."""
    def err(field, msg):
        raise ConfigError(f"{source}: {field}: {msg}")

    if not isinstance(cfg, dict):
        err("(root)", "not an object")
    allowed_top = {"format", "name", "image", "vision", "llm", "head", "normalization"}
    for k in cfg:
        if k not in allowed_top:
            err(k, "unknown key")
    if cfg.get("format") != FORMAT:
        err("format", f"must be {FORMAT!r}, got {cfg.get('format')!r}")
    if not isinstance(cfg.get("name"), str):
        err("name", "missing or not a string")
    out = {"format": FORMAT, "name": cfg["name"]}
    for sec, fields in _SCHEMA.items():
        if sec not in cfg:
            if sec == "normalization":
                continue
            err(sec, "missing")
        src = cfg[sec]
        if not isinstance(src, dict):
            err(sec, "not an object")
        for k in src:
            if k not in fields:
                err(f"{sec}.{k}", "unknown key")
        d = {}
        for k, typ in fields.items():
            if k not in src:
                if sec == "head" and k in HEAD_DEFAULTS:
                    d[k] = HEAD_DEFAULTS[k]
                    continue
                err(f"{sec}.{k}", "missing")
            v = src[k]
            if typ is int:
                if isinstance(v, bool) or not isinstance(v, int):
                    err(f"{sec}.{k}", f"must be an integer, got {v!r}")
                if v < 1:
                    err(f"{sec}.{k}", f"must be >= 1, got {v}")
            elif typ is float:
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    err(f"{sec}.{k}", f"must be a finite number, got {v!r}")
                v = float(v)
            elif typ is bool:
                if not isinstance(v, bool):
                    err(f"{sec}.{k}", f"must be true or false, got {v!r}")
            elif typ is str:
                if not isinstance(v, str):
                    err(f"{sec}.{k}", "must be a string")
            elif typ is list:
                if not isinstance(v, list) or not all(
                        isinstance(e, (int, float)) and not isinstance(e, bool) and math.isfinite(e)
                        for e in v):
                    err(f"{sec}.{k}", "must be a list of finite numbers")
                v = [float(e) for e in v]
            d[k] = v
        out[sec] = d
    im, vi, ll, hd = out["image"], out["vision"], out["llm"], out["head"]
    if im["height"] % vi["patch"] or im["width"] % vi["patch"]:
        err("vision.patch", f"{vi['patch']} does not divide the image {im['height']}x{im['width']}")
    if vi["width"] % vi["heads"]:
        err("vision.heads", f"{vi['heads']} does not divide vision.width {vi['width']}")
    if ll["heads"] % ll["kv_heads"]:
        err("llm.kv_heads", f"{ll['kv_heads']} does not divide heads {ll['heads']}")
    if hd["type"] not in HEAD_TYPES:
        err("head.type", f"must be one of {HEAD_TYPES}, got {hd['type']!r}")
    if hd["width"] % hd["heads"]:
        err("head.heads", f"{hd['heads']} does not divide head.width {hd['width']}")
    if hd["width"] % 2:
        err("head.width", f"must be even, got {hd['width']}")
    if ll["layers"] < 2:
        err("llm.layers", f"must be >= 2, got {ll['layers']}")
    if hd["pool"] not in HEAD_POOLS:
        err("head.pool", f"'{hd['pool']}' is not a pooling (expected one of {', '.join(HEAD_POOLS)})")
    if not (math.isfinite(hd["noise_scale"]) and hd["noise_scale"] >= 0):
        err("head.noise_scale", f"must be finite and >= 0, got {hd['noise_scale']}")
    if hd["type"] == "ddim_dit":
        if hd["train_timesteps"] < 2:
            err("head.train_timesteps", "must be >= 2")
        if hd["steps"] > hd["train_timesteps"]:
            err("head.steps", "must be <= head.train_timesteps")
        if hd["clip_sample"] < 0:
            err("head.clip_sample", "must be >= 0")
    nrm = out.get("normalization")
    if nrm is None:
        nrm = {"state_mean": [0.0] * hd["state_dim"], "state_std": [1.0] * hd["state_dim"],
               "action_mean": [0.0] * hd["action_dim"], "action_std": [1.0] * hd["action_dim"]}
        out["normalization"] = nrm
    for k, n in (("state_mean", hd["state_dim"]), ("state_std", hd["state_dim"]),
                 ("action_mean", hd["action_dim"]), ("action_std", hd["action_dim"])):
        if len(nrm[k]) != n:
            err(f"normalization.{k}", f"length {len(nrm[k])}, expected {n}")
        if k.endswith("std") and not all(s > 0 for s in nrm[k]):
            err(f"normalization.{k}", "every std must be > 0")
    return out


def load_config(path):
    with open(path) as f:
        return validate_config(json.load(f), source=path)


# ----------------------------------------------------------------------------------------------
# Tokenizer

class Tokenizer:
    """Word tokenizer per docs/MODEL.md. Lower-casing is ASCII-only (A-Z -> a-z); every other
    byte that is not [a-z0-9] (including every byte of a non-ASCII UTF-8 character) becomes a
    space; words are the non-empty runs between spaces. Unknown words -> id 0 (<unk>). If a word
    appears on several vocab lines, the first line wins."""

    def __init__(self, words):
        self.words = list(words)
        self.ids = {}
        for i, w in enumerate(self.words):
            self.ids.setdefault(w, i)

    @classmethod
    def load(cls, path):
        with open(path, "rb") as f:
            text = f.read().decode("utf-8")
        lines = text.split("\n")
        if lines and lines[-1] == "":
            lines.pop()
        return cls([ln[:-1] if ln.endswith("\r") else ln for ln in lines])

    def save(self, path):
        with open(path, "w", newline="\n") as f:
            for w in self.words:
                f.write(w + "\n")

    def __len__(self):
        return len(self.words)

    @staticmethod
    def split(text):
        b = text.encode("utf-8") if isinstance(text, str) else bytes(text)
        chars = []
        for c in b:
            if 65 <= c <= 90:
                c += 32
            chars.append(chr(c) if (97 <= c <= 122 or 48 <= c <= 57) else " ")
        return "".join(chars).split()

    def encode(self, text, max_tokens, warn=True):
        words = self.split(text)
        if not words:
            raise ValueError("instruction: empty (no word after normalisation)")
        if len(words) > max_tokens:
            raise ValueError(f"instruction: {len(words)} words, more than max_text_tokens "
                             f"{max_tokens}")
        ids = []
        for w in words:
            i = self.ids.get(w)
            if i is None:
                if warn:
                    print(f"warning: unknown word {w!r} -> <unk>")
                i = 0
            ids.append(i)
        return ids


# ----------------------------------------------------------------------------------------------
# Numerics helpers

def temb(t, dim, dtype=torch.float32, device=None):
    """Sinusoidal timestep embedding of docs/MODEL.md, computed in float64 and cast.
    t: float, or tensor [B] -> [dim] / [B, dim]."""
    half = dim // 2
    j = torch.arange(half, dtype=torch.float64, device=device)
    f = torch.exp(-math.log(10000.0) * j / half)
    tt = torch.as_tensor(t, dtype=torch.float64, device=device)
    ang = tt[..., None] * f
    return torch.cat([torch.cos(ang), torch.sin(ang)], dim=-1).to(dtype)


def rope_tables(T, hd, theta, dtype, device=None):
    """cos/sin [T, hd/2] computed in float64 and cast."""
    j = torch.arange(hd // 2, dtype=torch.float64, device=device)
    inv = theta ** (-2.0 * j / hd)
    p = torch.arange(T, dtype=torch.float64, device=device)
    ang = p[:, None] * inv[None, :]
    return torch.cos(ang).to(dtype), torch.sin(ang).to(dtype)


def apply_rope(x, cos, sin):
    """x [B, H, T, hd] (rotate-half form)."""
    h = x.shape[-1] // 2
    x1, x2 = x[..., :h], x[..., h:]
    return torch.cat([x1 * cos - x2 * sin, x2 * cos + x1 * sin], dim=-1)


def ln0(x, eps):
    return F.layer_norm(x, (x.shape[-1],), None, None, eps)


def gelu_tanh(x):
    return F.gelu(x, approximate="tanh")


def attention(q, k, v, causal=False, key_mask=None):
    """q [B, H, Tq, hd], k/v [B, H, Tk, hd]; key_mask [B, Tk] bool (True = attend)."""
    hd = q.shape[-1]
    s = torch.matmul(q, k.transpose(-1, -2)) * (1.0 / math.sqrt(hd))
    if causal:
        Tq, Tk = q.shape[-2], k.shape[-2]
        m = torch.ones(Tq, Tk, dtype=torch.bool, device=q.device).tril(Tk - Tq)
        s = s.masked_fill(~m, float("-inf"))
    if key_mask is not None:
        s = s.masked_fill(~key_mask[:, None, None, :], float("-inf"))
    return torch.matmul(torch.softmax(s, dim=-1), v)


def split_heads(x, heads):
    B, T, D = x.shape
    return x.view(B, T, heads, D // heads).transpose(1, 2)


def repeat_kv(x, rep):
    """[B, Hkv, T, hd] -> [B, Hkv * rep, T, hd]: query head h uses kv head h // rep. Written as
    expand + reshape (the values of repeat_interleave) because torch 1.13's ONNX export of
    repeat_interleave is wrong (tools/python/peers.py exports this graph)."""
    if rep == 1:
        return x
    B, H, T, hd = x.shape
    return x[:, :, None].expand(B, H, rep, T, hd).reshape(B, H * rep, T, hd)


def merge_heads(x):
    B, H, T, hd = x.shape
    return x.transpose(1, 2).reshape(B, T, H * hd)


def ddim_schedule(cfg):
    """(abar float64 numpy [N], taus list[int]) of docs/MODEL.md."""
    h = cfg["head"]
    N, M = h["train_timesteps"], h["steps"]
    i = np.arange(N, dtype=np.float64)
    betas = h["beta_start"] + (h["beta_end"] - h["beta_start"]) * i / (N - 1)
    abar = np.cumprod(1.0 - betas)
    taus = [(M - 1 - m) * (N // M) for m in range(M)]
    return abar, taus


# ----------------------------------------------------------------------------------------------
# Modules (attribute names = tensor names)

class RMSNorm(nn.Module):
    def __init__(self, dim, eps):
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x):
        return x * torch.rsqrt(x.pow(2).mean(-1, keepdim=True) + self.eps) * self.weight


class GeluMLP(nn.Module):
    def __init__(self, dim, hidden):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(gelu_tanh(self.fc1(x)))


class SiluMLP(nn.Module):
    """fc2(silu(fc1(x))) -- state_enc, time_mlp, action_dec."""
    def __init__(self, din, dh, dout):
        super().__init__()
        self.fc1 = nn.Linear(din, dh)
        self.fc2 = nn.Linear(dh, dout)

    def forward(self, x):
        return self.fc2(F.silu(self.fc1(x)))


class VisionAttention(nn.Module):
    def __init__(self, dim, heads):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, x):
        q, k, v = self.qkv(x).chunk(3, dim=-1)
        o = attention(split_heads(q, self.heads), split_heads(k, self.heads),
                      split_heads(v, self.heads))
        return self.out(merge_heads(o))


class VisionBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        D, e = c["width"], c["eps"]
        self.ln1 = nn.LayerNorm(D, eps=e)
        self.attn = VisionAttention(D, c["heads"])
        self.ln2 = nn.LayerNorm(D, eps=e)
        self.mlp = GeluMLP(D, c["mlp"])

    def forward(self, x):
        x = x + self.attn(self.ln1(x))
        return x + self.mlp(self.ln2(x))


class Vision(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        im, c = cfg["image"], cfg["vision"]
        P, D = c["patch"], c["width"]
        self.P = P
        self.np_ = (im["height"] // P) * (im["width"] // P)
        self.patch_embed = nn.Linear(P * P * 3, D)
        self.pos_embed = nn.Parameter(torch.zeros(self.np_, D))
        self.blocks = nn.ModuleList([VisionBlock(c) for _ in range(c["layers"])])
        self.ln_post = nn.LayerNorm(D, eps=c["eps"])
        self.proj = nn.Linear(D, cfg["llm"]["width"])

    def forward(self, images):
        """images [B, C, H, W, 3], raw pixel values 0..255 (any dtype) -> [B, C*Np, Dl]."""
        B, C, H, W, _ = images.shape
        P = self.P
        x = images.to(self.pos_embed.dtype) / 127.5 - 1.0
        x = x.reshape(B * C, H // P, P, W // P, P, 3).permute(0, 1, 3, 2, 4, 5)
        x = x.reshape(B * C, (H // P) * (W // P), P * P * 3)
        x = self.patch_embed(x) + self.pos_embed
        for blk in self.blocks:
            x = blk(x)
        x = self.proj(self.ln_post(x))
        return x.reshape(B, C * self.np_, -1)


class LlmAttention(nn.Module):
    def __init__(self, c):
        super().__init__()
        D, hd = c["width"], c["head_dim"]
        self.heads, self.kv_heads, self.hd = c["heads"], c["kv_heads"], hd
        self.q = nn.Linear(D, c["heads"] * hd, bias=False)
        self.k = nn.Linear(D, c["kv_heads"] * hd, bias=False)
        self.v = nn.Linear(D, c["kv_heads"] * hd, bias=False)
        self.o = nn.Linear(c["heads"] * hd, D, bias=False)

    def forward(self, x, cos, sin):
        q = apply_rope(split_heads(self.q(x), self.heads), cos, sin)
        k = apply_rope(split_heads(self.k(x), self.kv_heads), cos, sin)
        v = split_heads(self.v(x), self.kv_heads)
        rep = self.heads // self.kv_heads
        return self.o(merge_heads(attention(q, repeat_kv(k, rep), repeat_kv(v, rep), causal=True)))


class SwiGLU(nn.Module):
    def __init__(self, D, hidden):
        super().__init__()
        self.gate = nn.Linear(D, hidden, bias=False)
        self.up = nn.Linear(D, hidden, bias=False)
        self.down = nn.Linear(hidden, D, bias=False)

    def forward(self, x):
        return self.down(F.silu(self.gate(x)) * self.up(x))


class LlmLayer(nn.Module):
    def __init__(self, c):
        super().__init__()
        self.attn_norm = RMSNorm(c["width"], c["eps"])
        self.attn = LlmAttention(c)
        self.mlp_norm = RMSNorm(c["width"], c["eps"])
        self.mlp = SwiGLU(c["width"], c["mlp"])

    def forward(self, x, cos, sin):
        h = x + self.attn(self.attn_norm(x), cos, sin)
        return h + self.mlp(self.mlp_norm(h))


class LLM(nn.Module):
    def __init__(self, cfg, vocab_size):
        super().__init__()
        c = cfg["llm"]
        self.c = c
        self.embed = nn.Embedding(vocab_size, c["width"])
        self.layers = nn.ModuleList([LlmLayer(c) for _ in range(c["layers"])])
        self.norm = RMSNorm(c["width"], c["eps"])


class HeadAttention(nn.Module):
    """q, k, v, o all with bias; k/v input width `kv_dim` (Dl for cross-attention)."""
    def __init__(self, D, heads, kv_dim=None):
        super().__init__()
        self.heads = heads
        kv_dim = kv_dim or D
        self.q = nn.Linear(D, D)
        self.k = nn.Linear(kv_dim, D)
        self.v = nn.Linear(kv_dim, D)
        self.o = nn.Linear(D, D)

    def kv(self, src):
        """src [B, T, kv_dim] -> (K, V) each [B, T, D]."""
        return self.k(src), self.v(src)

    def forward(self, x, K=None, V=None, key_mask=None):
        if K is None:
            K, V = self.kv(x)
        o = attention(split_heads(self.q(x), self.heads), split_heads(K, self.heads),
                      split_heads(V, self.heads), key_mask=key_mask)
        return self.o(merge_heads(o))


class FlowBlock(nn.Module):
    def __init__(self, b, c, Dl):
        super().__init__()
        D = c["width"]
        self.eps = c["eps"]
        self.is_cross = (b % 2 == 1)
        self.ada = nn.Linear(D, 6 * D)
        if self.is_cross:
            self.cross_attn = HeadAttention(D, c["heads"], kv_dim=Dl)
        else:
            self.attn = HeadAttention(D, c["heads"])
        self.mlp = GeluMLP(D, c["mlp"])

    def forward(self, X, silu_c, kv=None, key_mask=None):
        sh1, sc1, g1, sh2, sc2, g2 = [t[:, None, :] for t in self.ada(silu_c).chunk(6, dim=-1)]
        h = ln0(X, self.eps) * (1 + sc1) + sh1
        if self.is_cross:
            a = self.cross_attn(h, kv[0], kv[1], key_mask=key_mask)
        else:
            a = self.attn(h)
        X = X + g1 * a
        return X + g2 * self.mlp(ln0(X, self.eps) * (1 + sc2) + sh2)


class ActionEncoderFlow(nn.Module):
    def __init__(self, A, D):
        super().__init__()
        self.w1 = nn.Linear(A, D)
        self.w2 = nn.Linear(2 * D, D)
        self.w3 = nn.Linear(D, D)

    def forward(self, x, te):
        """x [B, K, A], te [B, D]."""
        h = self.w1(x)
        h = torch.cat([h, te[:, None, :].expand_as(h)], dim=-1)
        return self.w3(F.silu(self.w2(h)))


def state_input_dim(c):
    """Width of the head's state input: the state, and with head.state_since_vision its change
    since the camera frames the backbone encoded (docs/MODEL.md, "State since vision")."""
    return 2 * c["state_dim"] if c["state_since_vision"] else c["state_dim"]


def state_input(c, state_n, since_vision_n=None):
    """The head's state input from the normalised state [.., S]; with head.state_since_vision
    the second half is since_vision_n (state now minus state at the frames' time, normalised),
    zero when not given (the frames are the current ones). An input already 2 S wide is kept."""
    if not c["state_since_vision"] or state_n.shape[-1] == 2 * c["state_dim"]:
        return state_n
    if since_vision_n is None:
        since_vision_n = torch.zeros_like(state_n)
    return torch.cat([state_n, since_vision_n], dim=-1)


class FlowHead(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        c, Dl = cfg["head"], cfg["llm"]["width"]
        D, A, S, K = c["width"], c["action_dim"], c["state_dim"], c["horizon"]
        self.c = c
        self.state_enc = SiluMLP(state_input_dim(c), D, D)
        self.time_mlp = SiluMLP(D, D, D)
        self.action_enc = ActionEncoderFlow(A, D)
        self.pos_embed = nn.Parameter(torch.zeros(1 + K, D))
        self.blocks = nn.ModuleList([FlowBlock(b, c, Dl) for b in range(c["layers"])])
        self.final_ada = nn.Linear(D, 2 * D)
        self.action_dec = SiluMLP(D, D, A)

    def prepare(self, z, state_n, key_mask=None):
        kv = {b: blk.cross_attn.kv(z) for b, blk in enumerate(self.blocks) if blk.is_cross}
        return {"s_tok": self.state_enc(state_input(self.c, state_n)), "kv": kv, "key_mask": key_mask}

    def velocity(self, x, tau, prep):
        """x [B, K, A], tau tensor [B] (= 1000 t) -> v [B, K, A]."""
        D = self.c["width"]
        te = temb(tau, D, dtype=x.dtype, device=x.device)
        c = self.time_mlp(te)
        a_tok = self.action_enc(x, te)
        X = torch.cat([prep["s_tok"][:, None, :], a_tok], dim=1) + self.pos_embed
        sc_ = F.silu(c)
        for b, blk in enumerate(self.blocks):
            X = blk(X, sc_, prep["kv"].get(b), prep["key_mask"])
        shf, scf = [t[:, None, :] for t in self.final_ada(sc_).chunk(2, dim=-1)]
        Y = ln0(X, self.c["eps"]) * (1 + scf) + shf
        return self.action_dec(Y[:, 1:])


class DdimBlock(nn.Module):
    def __init__(self, c):
        super().__init__()
        D, e = c["width"], c["eps"]
        self.ln1 = nn.LayerNorm(D, eps=e)
        self.attn = HeadAttention(D, c["heads"])
        self.ln2 = nn.LayerNorm(D, eps=e)
        self.mlp = GeluMLP(D, c["mlp"])

    def forward(self, X):
        X = X + self.attn(self.ln1(X))
        return X + self.mlp(self.ln2(X))


class DdimHead(nn.Module):
    def __init__(self, cfg):
        super().__init__()
        c, Dl = cfg["head"], cfg["llm"]["width"]
        D, A, S, K = c["width"], c["action_dim"], c["state_dim"], c["horizon"]
        self.c = c
        self.cond_proj = nn.Linear(Dl, D)
        self.state_enc = SiluMLP(state_input_dim(c), D, D)
        # Always present in files written by these tools (required by the runtime only when
        # cfg_scale != 1).
        self.null_cond = nn.Parameter(torch.zeros(D))
        self.time_mlp = SiluMLP(D, D, D)
        self.action_enc = nn.Linear(A, D)
        self.pos_embed = nn.Parameter(torch.zeros(1 + K, D))
        self.blocks = nn.ModuleList([DdimBlock(c) for _ in range(c["layers"])])
        self.ln_out = nn.LayerNorm(D, eps=c["eps"])
        self.out = nn.Linear(D, A)

    def prepare(self, z, state_n, key_mask=None):
        if self.c["pool"] == "last":
            # The last (valid) token's z: in the causal LLM it attends to every token (CogACT's
            # cognition feature). Padding follows the valid tokens.
            if key_mask is None:
                pooled = z[:, -1]
            else:
                last = key_mask.long().sum(1) - 1
                pooled = z[torch.arange(z.shape[0], device=z.device), last]
        elif key_mask is None:
            pooled = z.mean(dim=1)
        else:
            w = key_mask.to(z.dtype)[:, :, None]
            pooled = (z * w).sum(1) / w.sum(1)
        cbase = self.cond_proj(pooled) + self.state_enc(state_input(self.c, state_n))
        return {"cbase": cbase, "cnull": self.null_cond}

    def eps(self, x, tau, cond_base):
        """x [B, K, A], tau tensor [B], cond_base [B, D] (cbase or null_cond) -> eps [B, K, A]."""
        D = self.c["width"]
        cond = cond_base + self.time_mlp(temb(tau, D, dtype=x.dtype, device=x.device))
        X = torch.cat([cond[:, None, :], self.action_enc(x)], dim=1) + self.pos_embed
        for blk in self.blocks:
            X = blk(X)
        return self.out(self.ln_out(X[:, 1:]))


# ----------------------------------------------------------------------------------------------
# The whole model

class VLA(nn.Module):
    def __init__(self, cfg, vocab_size):
        super().__init__()
        raw_cfg = json.loads(json.dumps(cfg))
        cfg = validate_config(cfg)
        self.cfg = cfg
        self.vocab_size = vocab_size
        self.vision = Vision(cfg)
        self.llm = LLM(cfg, vocab_size)
        self.head = FlowHead(cfg) if cfg["head"]["type"] == "flow_dit" else DdimHead(cfg)
        self.raw_cfg = raw_cfg
        # Constants kept as float64 numpy (not buffers, so model.float() leaves them alone).
        self.norm_stats = {k: np.asarray(v, dtype=np.float64)
                           for k, v in cfg["normalization"].items()}
        self.abar, self.taus = ddim_schedule(cfg)

    # -- helpers
    @property
    def dtype(self):
        return self.vision.pos_embed.dtype

    @property
    def device(self):
        return self.vision.pos_embed.device

    @property
    def head_type(self):
        return self.cfg["head"]["type"]

    def _stat(self, k, dtype):
        return torch.tensor(self.norm_stats[k], dtype=dtype, device=self.device)

    def normalize_state(self, s):
        """(s - state_mean) / state_std in the compute dtype; s [S] or [B, S]."""
        s = torch.as_tensor(s, device=self.device)
        if not torch.isfinite(s).all():
            raise ValueError("state: NaN or Inf")
        dt = self.dtype
        return (s.to(dt) - self._stat("state_mean", dt)) / self._stat("state_std", dt)

    def unnormalize_actions(self, x):
        dt = x.dtype
        return x * self._stat("action_std", dt) + self._stat("action_mean", dt)

    def normalize_actions(self, a):
        dt = self.dtype
        a = torch.as_tensor(a, device=self.device).to(dt)
        return (a - self._stat("action_mean", dt)) / self._stat("action_std", dt)

    # -- batched building blocks (trainer)
    def embed(self, images, ids):
        """images [B, C, H, W, 3] (0..255), ids [B, n] long -> LLM input [B, Nv + n, Dl]."""
        im = self.cfg["image"]
        if tuple(images.shape[1:]) != (im["cameras"], im["height"], im["width"], 3):
            raise ValueError(f"image: shape {tuple(images.shape[1:])}, expected "
                             f"{(im['cameras'], im['height'], im['width'], 3)}")
        xv = self.vision(images.to(self.device))
        xt = self.llm.embed(torch.as_tensor(ids, dtype=torch.long, device=self.device))
        return torch.cat([xv, xt], dim=1)

    def _rope(self, T):
        c = self.cfg["llm"]
        return rope_tables(T, c["head_dim"], c["rope_theta"], self.dtype, self.device)

    def llm_layer_batched(self, i, x, rope=None):
        cos, sin = rope if rope is not None else self._rope(x.shape[1])
        y = self.llm.layers[i](x, cos, sin)
        if i == len(self.llm.layers) - 1:
            y = self.llm.norm(y)
        return y

    def backbone(self, images, ids, text_mask=None):
        """-> (z [B, T, Dl], token_mask [B, T] or None)."""
        x = self.embed(images, ids)
        rope = self._rope(x.shape[1])
        for i in range(len(self.llm.layers)):
            x = self.llm_layer_batched(i, x, rope)
        token_mask = None
        if text_mask is not None:
            B = x.shape[0]
            nv = x.shape[1] - text_mask.shape[1]
            token_mask = torch.cat([torch.ones(B, nv, dtype=torch.bool, device=x.device),
                                    text_mask.to(device=x.device, dtype=torch.bool)], dim=1)
        return x, token_mask

    def prepare_batch(self, z, state_n, token_mask=None):
        return self.head.prepare(z, state_n, token_mask)

    def flow_velocity(self, x, tau, prep):
        return self.head.velocity(x, tau, prep)

    def ddim_eps(self, x, tau, cond_base):
        return self.head.eps(x, tau, cond_base)

    def head_step_batched(self, m, x, prep):
        h = self.cfg["head"]
        M = h["steps"]
        B = x.shape[0]
        if self.head_type == "flow_dit":
            tau = torch.full((B,), 1000.0 * m / M, dtype=torch.float64, device=x.device)
            return x + self.head.velocity(x, tau, prep) * (1.0 / M)
        tau_m = self.taus[m]
        tau = torch.full((B,), float(tau_m), dtype=torch.float64, device=x.device)
        cfg_scale = h["cfg_scale"]
        if cfg_scale != 1.0:
            cnull = prep["cnull"][None, :].expand_as(prep["cbase"])
            e = self.head.eps(torch.cat([x, x]), torch.cat([tau, tau]),
                              torch.cat([prep["cbase"], cnull]))
            e_cond, e_null = e[:B], e[B:]
            e = e_null + cfg_scale * (e_cond - e_null)
        else:
            e = self.head.eps(x, tau, prep["cbase"])
        abar = self.abar
        a = float(abar[tau_m])
        a_prev = float(abar[self.taus[m + 1]]) if m + 1 < M else 1.0
        x0 = (x - math.sqrt(1.0 - a) * e) * (1.0 / math.sqrt(a))
        if h["clip_sample"] > 0:
            x0 = x0.clamp(-h["clip_sample"], h["clip_sample"])
        return math.sqrt(a_prev) * x0 + math.sqrt(1.0 - a_prev) * e

    def sample(self, prep, noise):
        x = noise.to(self.dtype)
        for m in range(self.cfg["head"]["steps"]):
            x = self.head_step_batched(m, x, prep)
        return x

    def forward(self, images, ids, state, noise, text_mask=None):
        """Batched full step: -> (x_norm [B, K, A], actions [B, K, A])."""
        z, tm = self.backbone(images, ids, text_mask)
        prep = self.prepare_batch(z, self.normalize_state(state), tm)
        x = self.sample(prep, noise)
        return x, self.unnormalize_actions(x)

    # -- segment API (batch 1, unbatched tensors), the plan of the C++ runtime
    def vision_segment(self, images, text_ids):
        """images: [C, H, W, 3] or a list of C [H, W, 3] arrays (uint8 or 0..255 floats);
        text_ids: list/tensor of n ids -> LLM input [T, Dl]."""
        if isinstance(images, (list, tuple)):
            images = torch.stack([torch.as_tensor(np.asarray(i)) for i in images])
        images = torch.as_tensor(images)
        ids = torch.as_tensor(text_ids, dtype=torch.long).reshape(1, -1)
        n = ids.shape[1]
        if not 1 <= n <= self.cfg["llm"]["max_text_tokens"]:
            raise ValueError(f"instruction: {n} tokens, need 1..max_text_tokens")
        return self.embed(images[None], ids)[0]

    def llm_layer(self, i, x):
        return self.llm_layer_batched(i, x[None])[0]

    def head_prepare(self, z, state_n):
        return self.head.prepare(z[None], torch.as_tensor(state_n).to(self.dtype)[None])

    def head_step(self, m, x, prepared):
        return self.head_step_batched(m, x.to(self.dtype)[None], prepared)[0]

    def step(self, images, text_ids, state, noise, trace=None):
        """One control step through the segment plan. -> (x_norm [K, A], actions [K, A]).
        If `trace` is a dict it receives every segment output (names of io.safetensors)."""
        x = self.vision_segment(images, text_ids)
        if trace is not None:
            trace["out.vision"] = x
        for i in range(len(self.llm.layers)):
            x = self.llm_layer(i, x)
            if trace is not None:
                trace[f"out.llm_layer.{i}"] = x
        s_n = self.normalize_state(state)
        prep = self.head_prepare(x, s_n)
        if trace is not None:
            trace["state_n"] = s_n
            trace["prepared"] = prep
        xm = torch.as_tensor(noise).to(self.dtype)
        for m in range(self.cfg["head"]["steps"]):
            xm = self.head_step(m, xm, prep)
            if trace is not None:
                trace[f"out.head_step.{m}"] = xm
        a = self.unnormalize_actions(xm)
        if trace is not None:
            trace["out.actions"] = a
        return xm, a


# ----------------------------------------------------------------------------------------------
# Training losses (train_policy.py uses these)

def sample_flow_t(B, device, alpha=1.5, beta=1.0, noise_s=0.999):
    """GR00T N1.5: s ~ Beta(alpha, beta), t = (noise_s - s) / noise_s, t in (0, 1]
    (biased towards small t, i.e. the noisy end)."""
    d = torch.distributions.Beta(torch.tensor(float(alpha), device=device),
                                 torch.tensor(float(beta), device=device))
    s = d.sample((B,))
    return (noise_s - s) / noise_s


def flow_matching_loss(model, prep, actions_n, t=None, noise=None, action_mask=None):
    """GR00T recipe. actions_n [B, K, A] normalised actions; x_t = (1-t) eps + t a,
    target v = a - eps, the model is queried at tau = 1000 t (continuous, as at inference).
    Returns the mean squared error (masked mean if action_mask [B, K] or [B, K, A] given)."""
    B = actions_n.shape[0]
    dev, dt = actions_n.device, actions_n.dtype
    if t is None:
        t = sample_flow_t(B, dev)
    if noise is None:
        noise = torch.randn_like(actions_n)
    tt = t.to(dt)[:, None, None]
    x_t = (1 - tt) * noise + tt * actions_n
    target = actions_n - noise
    v = model.flow_velocity(x_t, 1000.0 * t.to(torch.float64), prep)
    err = (v - target) ** 2
    return _masked_mean(err, action_mask)


def ddim_train_timesteps(N, taus, B, sampler_fraction=0.0, device="cpu", generator=None):
    """B training timesteps: uniform in 0..N-1 (the CogACT recipe), except that each is drawn
    instead from `taus`, the M timesteps the runtime's DDIM visits (`ddim_schedule`), with
    probability `sampler_fraction` (a few-step sampler only ever evaluates the model there)."""
    i = torch.randint(0, N, (B,), generator=generator)
    if sampler_fraction > 0:
        taus = torch.tensor(taus)
        pick = torch.randint(0, len(taus), (B,), generator=generator)
        use = torch.rand(B, generator=generator) < sampler_fraction
        i = torch.where(use, taus[pick], i)
    return i.to(device)


def ddim_loss(model, prep, actions_n, cfg_drop_prob=None, i=None, noise=None, action_mask=None,
              snr_weight_cap=0.0, sampler_fraction=0.0):
    """CogACT recipe: i ~ U{0..N-1}, x_i = sqrt(abar_i) a + sqrt(1-abar_i) eps, MSE on eps.
    The condition cbase is replaced by head.null_cond with probability `cfg_drop_prob`
    (default: 0.1 if the config's cfg_scale != 1, else 0).
    snr_weight_cap C > 0 weights each sample's eps MSE by clamp(1/SNR_i, 1, C), SNR_i =
    abar_i / (1 - abar_i): up to C, an x0 MSE where the noise dominates (there a plain eps MSE
    barely rewards getting the action right, yet DDIM's first steps amplify eps errors by
    1/sqrt(SNR)); the model still predicts eps, so the runtime is unchanged.
    sampler_fraction: see `ddim_train_timesteps` (used only when `i` is not given)."""
    h = model.cfg["head"]
    B = actions_n.shape[0]
    dev, dt = actions_n.device, actions_n.dtype
    if cfg_drop_prob is None:
        cfg_drop_prob = 0.1 if h["cfg_scale"] != 1.0 else 0.0
    if i is None:
        i = ddim_train_timesteps(h["train_timesteps"], model.taus, B, sampler_fraction, device=dev)
    if noise is None:
        noise = torch.randn_like(actions_n)
    ab = torch.tensor(model.abar, dtype=torch.float64, device=dev)[i].to(dt)[:, None, None]
    x_i = ab.sqrt() * actions_n + (1 - ab).sqrt() * noise
    cond = prep["cbase"]
    if cfg_drop_prob > 0:
        drop = torch.rand(B, device=dev) < cfg_drop_prob
        cond = torch.where(drop[:, None], prep["cnull"][None, :].expand_as(cond), cond)
    e = model.ddim_eps(x_i, i.to(torch.float64), cond)
    err = (e - noise) ** 2
    if snr_weight_cap > 0:
        w = ((1 - ab) / ab).clamp(1.0, snr_weight_cap)
        err = err * w
    return _masked_mean(err, action_mask)


def _masked_mean(err, mask):
    if mask is None:
        return err.mean()
    m = mask.to(err.dtype)
    if m.dim() == 2:
        m = m[:, :, None].expand_as(err)
    return (err * m).sum() / m.sum().clamp_min(1)


def training_loss(model, images, ids, state_n, actions_n, text_mask=None, **kw):
    """Full forward + the loss of the model's head type. images [B,C,H,W,3] 0..255."""
    z, tm = model.backbone(images, ids, text_mask)
    prep = model.prepare_batch(z, state_n.to(model.dtype), tm)
    if model.head_type == "flow_dit":
        return flow_matching_loss(model, prep, actions_n, **kw)
    return ddim_loss(model, prep, actions_n, **kw)


# ----------------------------------------------------------------------------------------------
# I/O

def tensor_names(cfg, vocab_size=None):
    """The tensor names docs/MODEL.md defines for `cfg`, in state_dict order."""
    return list(VLA(cfg, vocab_size or 2).state_dict().keys())


def param_counts(model):
    """{'vision': n, 'llm': n, 'head': n, 'total': n}."""
    out = {}
    for k in ("vision", "llm", "head"):
        out[k] = sum(p.numel() for p in getattr(model, k).parameters())
    out["total"] = sum(out.values())
    return out


def save_model_dir(model, tokenizer, d, dtype="F32", metadata=None):
    from safetensors_io import save_file
    os.makedirs(d, exist_ok=True)
    cfg = model.raw_cfg
    with open(os.path.join(d, "config.json"), "w") as f:
        json.dump(cfg, f, indent=2)
        f.write("\n")
    save_file({k: v for k, v in model.state_dict().items()}, os.path.join(d, "model.safetensors"),
              metadata=metadata, dtype=dtype)
    tokenizer.save(os.path.join(d, "vocab.txt"))


def load_model_dir(d, dtype=torch.float32):
    """-> (model, tokenizer). Checks every tensor name and shape."""
    from safetensors_io import load_file
    cfg = load_config(os.path.join(d, "config.json"))
    tok = Tokenizer.load(os.path.join(d, "vocab.txt"))
    tensors, _ = load_file(os.path.join(d, "model.safetensors"))
    model = VLA(cfg, len(tok))
    sd = model.state_dict()
    missing = [k for k in sd if k not in tensors]
    unexpected = [k for k in tensors if k not in sd]
    if missing or unexpected:
        raise ValueError(f"{d}/model.safetensors: missing {missing}, unexpected {unexpected}")
    for k, v in sd.items():
        if tuple(tensors[k].shape) != tuple(v.shape):
            raise ValueError(f"{d}/model.safetensors: {k}: shape {tensors[k].shape}, expected "
                             f"{tuple(v.shape)}")
        v.copy_(torch.from_numpy(tensors[k]))
    return model.to(dtype).eval(), tok
