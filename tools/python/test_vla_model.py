"""Self-tests of tools/python (no pytest needed):

    OPENBLAS_NUM_THREADS=1 /usr/bin/python3 tools/python/test_vla_model.py [--data tests/data]

1. An independent, naive numpy float64 implementation of docs/MODEL.md (explicit loops over
   heads, written from the spec, not from vla_model.py) reproduces the committed golden files.
2. state_dict() keys equal a hand-written list of the docs/MODEL.md tensor names.
3. The batched path (trainer) equals the segment path; padded text in a batch equals each
   sample alone; float32 agrees with float64.
4. Losses are finite and backpropagate into every parameter that should get a gradient.
5. safetensors F32/F16/BF16 round trip; tokenizer rules; the trainer's per-camera shift.
"""
import argparse
import json
import math
import os
import sys
import tempfile

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import vla_model as vm  # noqa: E402
from safetensors_io import load_file, save_file  # noqa: E402

FAIL = []


def check(cond, msg):
    print(("ok   " if cond else "FAIL ") + msg)
    if not cond:
        FAIL.append(msg)


def rel(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.abs(a - b).max() / max(np.abs(b).max(), 1e-30))


# ---------------------------------------------------------------------------- naive reference

class Naive:
    def __init__(self, cfg, W):
        self.c = vm.validate_config(cfg)
        self.W = {k: v.astype(np.float64) for k, v in W.items()}

    def lin(self, x, name, bias=True):
        y = x @ self.W[name + ".weight"].T
        if bias:
            y = y + self.W[name + ".bias"]
        return y

    @staticmethod
    def ln(x, w, b, eps):
        mu = x.mean(-1, keepdims=True)
        var = ((x - mu) ** 2).mean(-1, keepdims=True)
        y = (x - mu) / np.sqrt(var + eps)
        return y * w + b if w is not None else y

    @staticmethod
    def gelu(x):
        return 0.5 * x * (1 + np.tanh(math.sqrt(2 / math.pi) * (x + 0.044715 * x ** 3)))

    @staticmethod
    def silu(x):
        return x / (1 + np.exp(-x))

    @staticmethod
    def softmax(s):
        s = s - s.max(-1, keepdims=True)
        e = np.exp(s)
        return e / e.sum(-1, keepdims=True)

    def mha(self, q, k, v, heads, kv_heads=None, causal=False):
        kv_heads = kv_heads or heads
        hd = q.shape[1] // heads
        out = np.zeros((q.shape[0], heads * hd))
        for h in range(heads):
            g = h // (heads // kv_heads)
            qh, kh, vh = q[:, h * hd:(h + 1) * hd], k[:, g * hd:(g + 1) * hd], v[:, g * hd:(g + 1) * hd]
            s = qh @ kh.T / math.sqrt(hd)
            if causal:
                for i in range(s.shape[0]):
                    s[i, i + 1:] = -np.inf
            out[:, h * hd:(h + 1) * hd] = self.softmax(s) @ vh
        return out

    def temb(self, t, D):
        half = D // 2
        f = np.array([math.exp(-math.log(10000) * j / half) for j in range(half)])
        return np.concatenate([np.cos(t * f), np.sin(t * f)])

    def vision(self, images, ids):
        c, W = self.c, self.W
        P, Dv = c["vision"]["patch"], c["vision"]["width"]
        toks = []
        for img in images:
            H, Wd, _ = img.shape
            x = img.astype(np.float64) / 127.5 - 1
            rows = []
            for py in range(H // P):
                for px in range(Wd // P):
                    v = []
                    for dy in range(P):
                        for dx in range(P):
                            v.extend(x[py * P + dy, px * P + dx, :])
                    rows.append(v)
            x = self.lin(np.array(rows), "vision.patch_embed") + W["vision.pos_embed"]
            e = c["vision"]["eps"]
            for b in range(c["vision"]["layers"]):
                p = f"vision.blocks.{b}."
                n = self.ln(x, W[p + "ln1.weight"], W[p + "ln1.bias"], e)
                qkv = self.lin(n, p + "attn.qkv")
                q, k, v = qkv[:, :Dv], qkv[:, Dv:2 * Dv], qkv[:, 2 * Dv:]
                x = x + self.lin(self.mha(q, k, v, c["vision"]["heads"]), p + "attn.out")
                n = self.ln(x, W[p + "ln2.weight"], W[p + "ln2.bias"], e)
                x = x + self.lin(self.gelu(self.lin(n, p + "mlp.fc1")), p + "mlp.fc2")
            x = self.ln(x, W["vision.ln_post.weight"], W["vision.ln_post.bias"], e)
            toks.append(self.lin(x, "vision.proj"))
        toks.append(W["llm.embed.weight"][np.array(ids)])
        return np.concatenate(toks, 0)

    def rms(self, x, w):
        return x / np.sqrt((x ** 2).mean(-1, keepdims=True) + self.c["llm"]["eps"]) * w

    def rope(self, x, heads, hd):
        th = self.c["llm"]["rope_theta"]
        y = x.copy()
        for p in range(x.shape[0]):
            for h in range(heads):
                for j in range(hd // 2):
                    a = p * th ** (-2 * j / hd)
                    i0, i1 = h * hd + j, h * hd + j + hd // 2
                    y[p, i0] = x[p, i0] * math.cos(a) - x[p, i1] * math.sin(a)
                    y[p, i1] = x[p, i1] * math.cos(a) + x[p, i0] * math.sin(a)
        return y

    def llm_layer(self, i, x):
        c, W = self.c["llm"], self.W
        p = f"llm.layers.{i}."
        n1 = self.rms(x, W[p + "attn_norm.weight"])
        q = self.rope(self.lin(n1, p + "attn.q", False), c["heads"], c["head_dim"])
        k = self.rope(self.lin(n1, p + "attn.k", False), c["kv_heads"], c["head_dim"])
        v = self.lin(n1, p + "attn.v", False)
        h = x + self.lin(self.mha(q, k, v, c["heads"], c["kv_heads"], causal=True), p + "attn.o",
                         False)
        n2 = self.rms(h, W[p + "mlp_norm.weight"])
        y = h + self.lin(self.silu(self.lin(n2, p + "mlp.gate", False)) *
                         self.lin(n2, p + "mlp.up", False), p + "mlp.down", False)
        if i == c["layers"] - 1:
            y = self.rms(y, W["llm.norm.weight"])
        return y

    def state_n(self, s):
        n = self.c["normalization"]
        return (s - np.array(n["state_mean"])) / np.array(n["state_std"])

    def flow_step(self, m, x, z, s_n):
        h, W = self.c["head"], self.W
        M, D, e = h["steps"], h["width"], h["eps"]
        s_tok = self.lin(self.silu(self.lin(s_n[None], "head.state_enc.fc1")), "head.state_enc.fc2")
        tau = 1000.0 * m / M
        te = self.temb(tau, D)[None]
        cvec = self.lin(self.silu(self.lin(te, "head.time_mlp.fc1")), "head.time_mlp.fc2")
        w1 = self.lin(x, "head.action_enc.w1")
        a = self.lin(np.concatenate([w1, np.repeat(te, x.shape[0], 0)], 1), "head.action_enc.w2")
        a_tok = self.lin(self.silu(a), "head.action_enc.w3")
        X = np.concatenate([s_tok, a_tok], 0) + W["head.pos_embed"]
        sc = self.silu(cvec)
        for b in range(h["layers"]):
            p = f"head.blocks.{b}."
            mod = self.lin(sc, p + "ada")[0]
            sh1, sc1, g1, sh2, sc2, g2 = [mod[i * D:(i + 1) * D] for i in range(6)]
            hh = self.ln(X, None, None, e) * (1 + sc1) + sh1
            if b % 2 == 0:
                att = self.lin(self.mha(self.lin(hh, p + "attn.q"), self.lin(hh, p + "attn.k"),
                                        self.lin(hh, p + "attn.v"), h["heads"]), p + "attn.o")
            else:
                att = self.lin(self.mha(self.lin(hh, p + "cross_attn.q"),
                                        self.lin(z, p + "cross_attn.k"),
                                        self.lin(z, p + "cross_attn.v"), h["heads"]),
                               p + "cross_attn.o")
            X = X + g1 * att
            hh = self.ln(X, None, None, e) * (1 + sc2) + sh2
            X = X + g2 * self.lin(self.gelu(self.lin(hh, p + "mlp.fc1")), p + "mlp.fc2")
        mod = self.lin(sc, "head.final_ada")[0]
        Y = self.ln(X, None, None, e) * (1 + mod[D:]) + mod[:D]
        v = self.lin(self.silu(self.lin(Y[1:], "head.action_dec.fc1")), "head.action_dec.fc2")
        return x + v / M

    def ddim_eps(self, x, tau, cb):
        h, W = self.c["head"], self.W
        D = h["width"]
        cond = cb + self.lin(self.silu(self.lin(self.temb(tau, D)[None], "head.time_mlp.fc1")),
                             "head.time_mlp.fc2")
        X = np.concatenate([cond, self.lin(x, "head.action_enc")], 0) + W["head.pos_embed"]
        for b in range(h["layers"]):
            p = f"head.blocks.{b}."
            n = self.ln(X, W[p + "ln1.weight"], W[p + "ln1.bias"], h["eps"])
            X = X + self.lin(self.mha(self.lin(n, p + "attn.q"), self.lin(n, p + "attn.k"),
                                      self.lin(n, p + "attn.v"), h["heads"]), p + "attn.o")
            n = self.ln(X, W[p + "ln2.weight"], W[p + "ln2.bias"], h["eps"])
            X = X + self.lin(self.gelu(self.lin(n, p + "mlp.fc1")), p + "mlp.fc2")
        return self.lin(self.ln(X[1:], W["head.ln_out.weight"], W["head.ln_out.bias"], h["eps"]),
                        "head.out")

    def ddim_step(self, m, x, z, s_n):
        h = self.c["head"]
        N, M = h["train_timesteps"], h["steps"]
        betas = [h["beta_start"] + (h["beta_end"] - h["beta_start"]) * i / (N - 1) for i in range(N)]
        abar = np.cumprod([1 - b for b in betas])
        taus = [(M - 1 - k) * (N // M) for k in range(M)]
        cb = self.lin(z.mean(0, keepdims=True), "head.cond_proj") + self.lin(
            self.silu(self.lin(s_n[None], "head.state_enc.fc1")), "head.state_enc.fc2")
        e = self.ddim_eps(x, taus[m], cb)
        if h["cfg_scale"] != 1:
            en = self.ddim_eps(x, taus[m], self.W["head.null_cond"][None])
            e = en + h["cfg_scale"] * (e - en)
        a = abar[taus[m]]
        ap = abar[taus[m + 1]] if m + 1 < M else 1.0
        x0 = (x - math.sqrt(1 - a) * e) / math.sqrt(a)
        if h["clip_sample"] > 0:
            x0 = np.clip(x0, -h["clip_sample"], h["clip_sample"])
        return math.sqrt(ap) * x0 + math.sqrt(1 - ap) * e


def test_golden(data):
    for case in ("golden_flow", "golden_ddim"):
        d = os.path.join(data, case)
        if not os.path.isdir(d):
            check(False, f"{d} missing")
            continue
        cfg = json.load(open(os.path.join(d, "config.json")))
        W, _ = load_file(os.path.join(d, "model.safetensors"))
        io, meta = load_file(os.path.join(d, "io.safetensors"))
        tok = vm.Tokenizer.load(os.path.join(d, "vocab.txt"))
        ids = tok.encode(meta["instruction"], cfg["llm"]["max_text_tokens"], warn=False)
        check(ids == json.loads(meta["token_ids"]), f"{case}: tokenizer reproduces token_ids {ids}")
        nv = Naive(cfg, W)
        cams = cfg["image"]["cameras"]
        x = nv.vision([io[f"input.image.{c}"] for c in range(cams)], ids)
        errs = {"out.vision": rel(x, io["out.vision"])}
        for i in range(cfg["llm"]["layers"]):
            x = nv.llm_layer(i, io["out.vision"] if i == 0 else io[f"out.llm_layer.{i - 1}"])
            errs[f"out.llm_layer.{i}"] = rel(x, io[f"out.llm_layer.{i}"])
        z = io[f"out.llm_layer.{cfg['llm']['layers'] - 1}"].astype(np.float64)
        s_n = nv.state_n(io["input.state"].astype(np.float64))
        step = nv.flow_step if cfg["head"]["type"] == "flow_dit" else nv.ddim_step
        xm = io["input.noise"].astype(np.float64)
        for m in range(cfg["head"]["steps"]):
            xm = step(m, xm, z, s_n)   # chained from golden z, in float64
            errs[f"out.head_step.{m}"] = rel(xm, io[f"out.head_step.{m}"])
        n = nv.c["normalization"]
        a = xm * np.array(n["action_std"]) + np.array(n["action_mean"])
        errs["out.actions"] = rel(a, io["out.actions"])
        worst = max(errs.values())
        check(worst < 2e-6, f"{case}: naive numpy float64 reference vs golden, worst rel err "
                            f"{worst:.2e} ({max(errs, key=errs.get)})")


# ---------------------------------------------------------------------------- names

def expected_names(cfg, ):
    c = vm.validate_config(cfg)
    n = ["vision.patch_embed.weight", "vision.patch_embed.bias", "vision.pos_embed"]
    for b in range(c["vision"]["layers"]):
        p = f"vision.blocks.{b}."
        n += [p + s for s in ("ln1.weight", "ln1.bias", "attn.qkv.weight", "attn.qkv.bias",
                              "attn.out.weight", "attn.out.bias", "ln2.weight", "ln2.bias",
                              "mlp.fc1.weight", "mlp.fc1.bias", "mlp.fc2.weight", "mlp.fc2.bias")]
    n += ["vision.ln_post.weight", "vision.ln_post.bias", "vision.proj.weight", "vision.proj.bias",
          "llm.embed.weight", "llm.norm.weight"]
    for i in range(c["llm"]["layers"]):
        p = f"llm.layers.{i}."
        n += [p + s for s in ("attn_norm.weight", "attn.q.weight", "attn.k.weight",
                              "attn.v.weight", "attn.o.weight", "mlp_norm.weight",
                              "mlp.gate.weight", "mlp.up.weight", "mlp.down.weight")]
    lin = lambda p: [p + ".weight", p + ".bias"]  # noqa: E731
    n += ["head.pos_embed"] + lin("head.state_enc.fc1") + lin("head.state_enc.fc2") + \
        lin("head.time_mlp.fc1") + lin("head.time_mlp.fc2")
    if c["head"]["type"] == "flow_dit":
        n += lin("head.action_enc.w1") + lin("head.action_enc.w2") + lin("head.action_enc.w3")
        for b in range(c["head"]["layers"]):
            p = f"head.blocks.{b}."
            a = "cross_attn" if b % 2 else "attn"
            n += lin(p + "ada") + lin(p + "mlp.fc1") + lin(p + "mlp.fc2")
            for s in "qkvo":
                n += lin(p + a + "." + s)
        n += lin("head.final_ada") + lin("head.action_dec.fc1") + lin("head.action_dec.fc2")
    else:
        n += lin("head.cond_proj") + ["head.null_cond"] + lin("head.action_enc") + \
            lin("head.ln_out") + lin("head.out")
        for b in range(c["head"]["layers"]):
            p = f"head.blocks.{b}."
            n += lin(p + "ln1") + lin(p + "ln2") + lin(p + "mlp.fc1") + lin(p + "mlp.fc2")
            for s in "qkvo":
                n += lin(p + "attn." + s)
    return set(n)


def test_names_and_consistency(data):
    import reference
    torch.manual_seed(0)
    for name, cfg, instr, seed in reference.case_configs():
        tok = vm.Tokenizer(reference.VOCAB)
        model = vm.VLA(cfg, len(tok)).double().eval()
        reference.init_random(model, seed)
        keys = set(model.state_dict().keys())
        exp = expected_names(cfg)
        check(keys == exp, f"{name}: state_dict keys == docs/MODEL.md names "
                           f"(extra {sorted(keys - exp)}, missing {sorted(exp - keys)})")
        h, im = model.cfg["head"], model.cfg["image"]
        B = 3
        g = torch.Generator().manual_seed(5)
        images = torch.randint(0, 256, (B, im["cameras"], im["height"], im["width"], 3),
                               generator=g).double()
        maxn = cfg["llm"]["max_text_tokens"]
        lens = [maxn, 1, 3]
        ids = torch.randint(0, len(tok), (B, maxn), generator=g)
        mask = torch.zeros(B, maxn, dtype=torch.bool)
        for b, L in enumerate(lens):
            mask[b, :L] = True
            ids[b, L:] = 1
        state = torch.randn(B, h["state_dim"], generator=g, dtype=torch.float64)
        noise = torch.randn(B, h["horizon"], h["action_dim"], generator=g, dtype=torch.float64)
        with torch.no_grad():
            xb, ab = model(images, ids, state, noise, text_mask=mask)
            worst = 0.0
            for b, L in enumerate(lens):
                xs, as_ = model.step(images[b], ids[b, :L].tolist(), state[b], noise[b])
                worst = max(worst, rel(xb[b], xs), rel(ab[b], as_))
        check(worst < 1e-12, f"{name}: batched+padded forward == segment path per sample "
                             f"(rel {worst:.1e})")
        m32 = model.float()
        with torch.no_grad():
            x32, _ = m32(images.float(), ids, state.float(), noise.float(), text_mask=mask)
        e = rel(x32, xb)
        check(e < 2e-5, f"{name}: float32 vs float64 full step rel err {e:.2e}")
        # losses + backward
        m32.train()
        m32.zero_grad()
        an = torch.randn(B, h["horizon"], h["action_dim"])
        loss = vm.training_loss(m32, images.float(), ids, m32.normalize_state(state.float()), an,
                                text_mask=mask)
        loss.backward()
        nograd = [k for k, p in m32.named_parameters()
                  if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
        allowed = set()
        if h["type"] == "ddim_dit" and h["cfg_scale"] == 1.0:
            allowed.add("head.null_cond")
        # null_cond only gets a gradient when some sample is dropped (prob 0.1): force one.
        if h["type"] == "ddim_dit":
            m32.zero_grad()
            z, tm = m32.backbone(images.float(), ids, mask)
            prep = m32.prepare_batch(z, m32.normalize_state(state.float()), tm)
            l2 = vm.ddim_loss(m32, prep, an, cfg_drop_prob=1.0) + vm.ddim_loss(m32, prep, an,
                                                                               cfg_drop_prob=0.0)
            l2.backward()
            nograd = [k for k, p in m32.named_parameters()
                      if p.grad is None or p.grad.abs().sum() == 0]
        check(math.isfinite(float(loss)) and not [k for k in nograd if k not in allowed],
              f"{name}: {h['type']} loss {float(loss):.4f} finite, gradients reach every "
              f"parameter (missing: {nograd})")
        if h["type"] == "ddim_dit":
            check_snr_weight(m32, images.float(), ids, mask, state.float(), an)
            check_sampler_timesteps(h)


def check_snr_weight(model, images, ids, mask, state, an):
    """ddim_loss(snr_weight_cap=C) == mean over samples of clamp(1/SNR_i, 1, C) * eps MSE_i,
    recomputed here per sample from the unweighted loss (one timestep per call)."""
    model.eval()
    with torch.no_grad():
        z, tm = model.backbone(images, ids, mask)
        prep = model.prepare_batch(z, model.normalize_state(state), tm)
        N = model.cfg["head"]["train_timesteps"]
        i = torch.tensor([0, N // 2, N - 1])
        noise = torch.randn(an.shape, generator=torch.Generator().manual_seed(9))
        cap = 25.0
        got = float(vm.ddim_loss(model, prep, an, cfg_drop_prob=0.0, i=i, noise=noise,
                                 snr_weight_cap=cap))
        want, ws = 0.0, []
        for b in range(len(i)):
            one = {k: (v[b:b + 1] if v.dim() > 1 else v) for k, v in prep.items()}
            lb = float(vm.ddim_loss(model, one, an[b:b + 1], cfg_drop_prob=0.0, i=i[b:b + 1],
                                    noise=noise[b:b + 1]))
            ab = float(model.abar[int(i[b])])
            ws.append(min(max((1 - ab) / ab, 1.0), cap))
            want += ws[-1] * lb / len(i)
    check(abs(got - want) <= 1e-5 * max(1.0, abs(want)) and ws[0] == 1.0 and ws[2] == cap,
          f"ddim_loss snr_weight_cap: {got:.6f} == per-sample weighted {want:.6f} "
          f"(weights {[round(w, 3) for w in ws]})")


def check_sampler_timesteps(h):
    """ddim_train_timesteps: P = 1 draws only the runtime's DDIM timesteps (docs/MODEL.md's
    tau_m, from ddim_schedule), P = 0 is uniform over 0..N-1, P = 0.5 about half from that set."""
    N, M = h["train_timesteps"], h["steps"]
    taus = vm.ddim_schedule({"head": h})[1]
    check(taus == [(M - 1 - m) * (N // M) for m in range(M)] and taus[-1] == 0 and len(set(taus)) == M,
          f"ddim_schedule taus: {taus}")
    _, taus10 = vm.ddim_schedule({"head": dict(h, train_timesteps=1000, steps=10)})
    check(taus10 == list(range(900, -1, -100)), f"ddim_schedule taus (N 1000, M 10): {taus10}")
    g = torch.Generator().manual_seed(3)
    B = 4000
    frac = {}
    for p in (0.0, 0.5, 1.0):
        i = vm.ddim_train_timesteps(N, taus, B, p, generator=g)
        check(int(i.min()) >= 0 and int(i.max()) < N, f"ddim_train_timesteps P {p}: range")
        frac[p] = float(torch.isin(i, torch.tensor(taus)).float().mean())
    chance = M / N
    check(frac[1.0] == 1.0 and frac[0.0] < chance + 0.02 and abs(frac[0.5] - (0.5 + 0.5 * chance)) < 0.03,
          f"ddim_train_timesteps: fraction on the sampler's timesteps {frac} (chance {chance:.3f})")


def test_io():
    with tempfile.TemporaryDirectory() as td:
        rng = np.random.default_rng(1)
        a = {"x": rng.normal(size=(3, 5)).astype(np.float32), "s": np.array(2.5, np.float32),
             "big": np.array([65504.0, 1e-3, -3.14159, 0.0], np.float32)}
        for dt, tol in (("F32", 0), ("F16", 1e-3), ("BF16", 8e-3)):
            p = os.path.join(td, f"t_{dt}.safetensors")
            save_file(a, p, metadata={"k": "v"}, dtype=dt)
            b, meta = load_file(p)
            ok = meta == {"k": "v"} and all(b[k].shape == a[k].shape for k in a) and all(
                np.allclose(b[k], a[k], rtol=tol, atol=0) for k in a)
            with open(p, "rb") as f:
                n = int.from_bytes(f.read(8), "little")
            check(ok and n % 8 == 0, f"safetensors {dt} round trip (header {n} bytes)")
        # BF16 rounding to nearest even: 1 + 2^-8 (tie) -> 1.0; 1 + 3*2^-8 -> 1 + 2^-6
        from safetensors_io import bf16_bits_to_f32, f32_to_bf16_bits
        v = np.array([1 + 2 ** -8, 1 + 3 * 2 ** -8], np.float32)
        r = bf16_bits_to_f32(f32_to_bf16_bits(v))
        check(list(r) == [1.0, 1 + 2 ** -6], f"bf16 round-to-nearest-even {list(r)}")


def test_model_dir():
    import reference
    name, cfg, instr, seed = reference.case_configs()[0]
    tok = vm.Tokenizer(reference.VOCAB)
    model = vm.VLA(cfg, len(tok)).double()
    reference.init_random(model, seed)
    with tempfile.TemporaryDirectory() as td:
        for dt in ("F32", "BF16"):
            vm.save_model_dir(model, tok, td, dtype=dt)
            m2, t2 = vm.load_model_dir(td, dtype=torch.float64)
            e = max(rel(m2.state_dict()[k], v) for k, v in model.state_dict().items())
            ok = t2.words == tok.words and json.load(open(os.path.join(td, "config.json"))) == cfg
            check(ok and e <= (0 if dt == "F32" else 4e-3),
                  f"save_model_dir/load_model_dir {dt} round trip (max rel {e:.1e})")


def test_tokenizer():
    t = vm.Tokenizer(["<unk>", "<pad>", "pick", "up", "a1", "cup"])
    check(t.encode("PICK-up  a1,cup!", 8, warn=False) == [2, 3, 4, 5], "tokenizer: case, punct")
    check(t.encode("pick über cup", 8, warn=False) == [2, 0, 5],
          "tokenizer: non-ASCII bytes are separators ('über' -> 'ber' unknown)")
    for bad, n in (("", 8), ("  ,;! ", 8), ("pick up cup", 2)):
        try:
            t.encode(bad, n, warn=False)
            check(False, f"tokenizer rejects {bad!r} (max {n})")
        except ValueError:
            check(True, f"tokenizer rejects {bad!r} (max {n})")


def test_augment_per_camera_shift():
    """train_policy.augment with one shift per camera: a camera with shift 0 keeps its pixels
    where they are (photometric jitter off here), the other one moves."""
    import train_policy as tp
    g = torch.Generator().manual_seed(0)
    img = torch.randint(0, 256, (16, 2, 12, 12, 3), generator=g, dtype=torch.uint8)
    out = tp.augment(img, g, shift=[3, 0], brightness=0, contrast=0, gain=0)
    check(torch.equal(out[:, 1], img[:, 1].float()), "augment: shift [3, 0] leaves the wrist images unshifted")
    check(not torch.equal(out[:, 0], img[:, 0].float()), "augment: shift [3, 0] still shifts the front images")
    same = tp.augment(img, torch.Generator().manual_seed(5), shift=[2, 2])
    ref = tp.augment(img, torch.Generator().manual_seed(5), shift=2)
    check(torch.equal(same, ref), "augment: equal per-camera shifts draw as one shared shift")


def test_split_modes():
    """dataset.Demos.split: "last" holds out the highest seeds of each (task, variant), "stride"
    the same count spread over the seed range; every sample of an episode goes to one side."""
    import numpy as np
    import dataset as ds
    d = ds.Demos.__new__(ds.Demos)
    d.episodes = ([{"task": "stack", "variant": "visual_matching", "seed": 1000 + i} for i in range(100)] +
                  [{"task": "open_drawer", "variant": "visual_matching", "seed": 5 * i} for i in range(25)])
    d.episode = np.repeat(np.arange(len(d.episodes)), 3)
    for mode in ("last", "stride"):
        tr, va = d.split(0.04, 0, mode)
        val_eps = sorted(set(d.episode[va].tolist()))
        check(len(tr) + len(va) == len(d.episode) and not set(tr) & set(va), f"split {mode}: a partition")
        check(not set(d.episode[tr].tolist()) & set(val_eps), f"split {mode}: whole episodes")
        stack = [d.episodes[i]["seed"] for i in val_eps if d.episodes[i]["task"] == "stack"]
        drawer = [i for i in val_eps if d.episodes[i]["task"] == "open_drawer"]
        check(len(stack) == 4 and len(drawer) == 1, f"split {mode}: 4% per group, at least one ({len(stack)}, {len(drawer)})")
        if mode == "last":
            check(stack == [1096, 1097, 1098, 1099], f"split last: the highest seeds ({stack})")
        else:
            check(min(stack) < 1050 and max(stack) >= 1090, f"split stride: spread over the seeds ({stack})")
    try:
        d.split(0.04, 0, "random")
        check(False, "split rejects an unknown mode")
    except ValueError:
        check(True, "split rejects an unknown mode")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.path.join(os.path.dirname(__file__), "..", "..",
                                                   "tests", "data"))
    args = ap.parse_args()
    torch.set_num_threads(1)
    test_tokenizer()
    test_augment_per_camera_shift()
    test_split_modes()
    test_io()
    test_model_dir()
    test_golden(args.data)
    test_names_and_consistency(args.data)
    print("FAILED: %d" % len(FAIL) if FAIL else "all passed")
    sys.exit(1 if FAIL else 0)


if __name__ == "__main__":
    main()
