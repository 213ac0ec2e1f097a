"""Train a small VLA (docs/MODEL.md) on expert demonstrations recorded by `evla sim --record`.

    env -u OPENBLAS_CORETYPE -u OPENBLAS_L2_SIZE OPENBLAS_NUM_THREADS=1 nice -n 10 \
      /usr/bin/python3 tools/python/train_policy.py --data /work/data/demos --head flow_dit \
        --name tiny-gr00t --out models/tiny-gr00t --minutes 45 --threads 2
    ... --head ddim_dit --name tiny-cogact --out models/tiny-cogact
    ... --smoke --data /work/data/demos --out /tmp/smoke-model      # about a minute
    ... --device cuda --batch 256 ...                                # CUDA PyTorch 2.x
    ... --wrist-camera --data /work/data/demos3w ...   # two cameras (front, wrist): image.cameras 2

Samples: one per recorded agent call: camera image(s), state, instruction -> the expert's chunk
(horizon x 7). With --wrist-camera the recordings must hold wrist.npy (`dataset.py collect
--wrist-camera`) and the model sees (front, wrist), the order `evla eval` renders them in. Heads: `flow_dit` (GR00T N1.5 recipe: Beta-distributed t, velocity target) or
`ddim_dit` (CogACT recipe: uniform timestep, epsilon MSE), both from vla_model.py. Image
augmentation (random shift of a few pixels, brightness / contrast / per-channel gain jitter),
AdamW with warmup + cosine decay (over iterations, or over wall-clock time with --minutes), EMA
of the weights (exported), periodic validation on held-out episodes (loss at fixed noise and
times, and the MSE of the fully sampled chunk), export of config.json, model.safetensors (F32),
vocab.txt, train_log.jsonl to --out every --export-minutes (atomically, file by file).
"""
import argparse
import copy
import json
import math
import os
import sys
import time

import numpy as np
import torch

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import dataset as ds  # noqa: E402
import vla_model as vm  # noqa: E402

# Model presets (the committed models). Sized for the 2-core shared CPU of this project: see
# models/<name>/README.md for the measured time per iteration.
PRESETS = {
    "tiny": {
        "image": {"height": 64, "width": 64, "cameras": 1},
        "vision": {"patch": 16, "width": 96, "layers": 4, "heads": 4, "mlp": 384, "eps": 1e-6},
        "llm": {"width": 128, "layers": 4, "heads": 4, "kv_heads": 2, "head_dim": 32, "mlp": 256,
                "rope_theta": 10000.0, "eps": 1e-6, "max_text_tokens": 16},
        "head": {"width": 64, "layers": 4, "heads": 4, "mlp": 256, "eps": 1e-6,
                 "horizon": 16, "action_dim": 7, "state_dim": 8},
    },
    # --smoke: a model that trains in seconds
    "smoke": {
        "image": {"height": 64, "width": 64, "cameras": 1},
        "vision": {"patch": 16, "width": 32, "layers": 1, "heads": 2, "mlp": 64, "eps": 1e-6},
        "llm": {"width": 32, "layers": 2, "heads": 2, "kv_heads": 1, "head_dim": 16, "mlp": 64,
                "rope_theta": 10000.0, "eps": 1e-6, "max_text_tokens": 16},
        "head": {"width": 32, "layers": 2, "heads": 2, "mlp": 64, "eps": 1e-6,
                 "horizon": 16, "action_dim": 7, "state_dim": 8},
    },
}
DEFAULT_STEPS = {"flow_dit": 4, "ddim_dit": 10}


def make_config(args, norm):
    p = copy.deepcopy(PRESETS["smoke" if args.smoke else args.preset])
    if args.head == "ddim_dit":  # the CogACT schedule; --config may override any of it
        p["head"].update({"train_timesteps": 1000, "beta_start": 1e-4, "beta_end": 0.02,
                          "cfg_scale": 1.0, "clip_sample": 4.0})
    if args.config:
        with open(args.config) as f:
            over = json.load(f)
        for sec, vals in over.items():
            if isinstance(vals, dict):
                p.setdefault(sec, {}).update(vals)
            else:
                p[sec] = vals
    if args.wrist_camera:
        p["image"]["cameras"] = 2
    p["head"]["type"] = args.head
    p["head"]["steps"] = args.steps or DEFAULT_STEPS[args.head]
    if args.state_since_vision:
        p["head"]["state_since_vision"] = True
    cfg = {"format": vm.FORMAT, "name": args.name}
    for k in ("image", "vision", "llm", "head"):
        cfg[k] = p[k]
    cfg["normalization"] = norm
    return cfg


def init_weights(model):
    """Small-normal init for the learned position embeddings (vla_model leaves them at zero)
    and the token embedding; the rest keeps PyTorch's defaults."""
    with torch.no_grad():
        model.vision.pos_embed.normal_(0.0, 0.02)
        model.head.pos_embed.normal_(0.0, 0.02)
        model.llm.embed.weight.normal_(0.0, 0.02)


# ----------------------------------------------------------------------------------------------
# Augmentation (device-agnostic torch ops)

def augment(images, gen, shift=3, brightness=0.12, contrast=0.15, gain=0.05):
    """images [B, C, H, W, 3] uint8 on the device -> float, same shape, in 0..255.
    Each camera image is jittered on its own: random translation by up to `shift` pixels (edge
    pixels replicated), then x' = (x - mean) * c + mean + 255 b with per-channel gains.
    `shift` may be a list with one maximum per camera (e.g. [3, 0]: the wrist camera is rigid
    on the hand, so where things sit in its image is exact information, not camera jitter)."""
    if images.dim() == 5:
        B5, C5 = images.shape[:2]
        if isinstance(shift, (list, tuple)):
            if len(shift) != C5:
                raise ValueError(f"augment: {len(shift)} shifts for {C5} cameras")
            shift = shift[0] if len(set(shift)) == 1 else torch.tensor(shift).repeat(B5)
        return augment(images.reshape(B5 * C5, *images.shape[2:]), gen, shift, brightness,
                       contrast, gain).reshape(images.shape)
    B, H, W, _ = images.shape
    dev = images.device
    x = images.float()
    if torch.is_tensor(shift):  # one maximum per image
        m = shift.to(torch.float32)
        dy = (torch.floor(torch.rand(B, generator=gen) * (2 * m + 1)) - m).long().to(dev)
        dx = (torch.floor(torch.rand(B, generator=gen) * (2 * m + 1)) - m).long().to(dev)
    elif shift > 0:
        dy = torch.randint(-shift, shift + 1, (B,), generator=gen, device="cpu").to(dev)
        dx = torch.randint(-shift, shift + 1, (B,), generator=gen, device="cpu").to(dev)
    if torch.is_tensor(shift) or shift > 0:
        ys = (torch.arange(H, device=dev)[None, :] + dy[:, None]).clamp(0, H - 1)
        xs = (torch.arange(W, device=dev)[None, :] + dx[:, None]).clamp(0, W - 1)
        bi = torch.arange(B, device=dev)[:, None, None]
        x = x[bi, ys[:, :, None], xs[:, None, :]]
    r = torch.rand(B, 5, generator=gen, device="cpu").to(dev) * 2 - 1
    c = 1 + contrast * r[:, 0]
    b = brightness * r[:, 1] * 255
    g = 1 + gain * r[:, 2:5]
    mean = x.mean(dim=(1, 2, 3), keepdim=True)
    x = (x - mean) * c[:, None, None, None] + mean + b[:, None, None, None]
    x = x * g[:, None, None, :]
    return x.clamp(0, 255)


# ----------------------------------------------------------------------------------------------

class Batcher:
    """Task-balanced random batches from a Demos subset, tensors on the device."""

    def __init__(self, demos, idx, model, tok, device, seed, task_weights=None, stale_prob=0.0, stale_max=0):
        self.d, self.idx, self.model, self.device = demos, np.asarray(idx), model, device
        self.rng = np.random.default_rng(seed)
        # Stale frames (the ladder's reused z, --stale-prob): a sample's images may come from up to
        # stale_max records earlier in its own episode, its state and target staying current.
        self.stale_prob, self.stale_max = stale_prob, stale_max
        first = np.zeros(len(demos.episodes), np.int64)
        first[1:] = np.cumsum([e["records"] for e in demos.episodes])[:-1]
        self.episode_first = first
        tasks = demos.task[self.idx]
        w = np.zeros(len(self.idx))
        for t in np.unique(tasks):
            m = tasks == t
            name = ds.TASKS[t] if t < len(ds.TASKS) else ""
            w[m] = (task_weights or {}).get(name, 1.0) / m.sum()
        self.p = w / w.sum()
        n_max = model.cfg["llm"]["max_text_tokens"]
        enc = [tok.encode(s, n_max) for s in demos.instructions]
        L = max(len(e) for e in enc)
        self.ids = torch.ones(len(enc), L, dtype=torch.long)  # <pad> = 1
        self.mask = torch.zeros(len(enc), L, dtype=torch.bool)
        for i, e in enumerate(enc):
            self.ids[i, :len(e)] = torch.tensor(e)
            self.mask[i, :len(e)] = True
        self.ids, self.mask = self.ids.to(device), self.mask.to(device)

    def get(self, rows, stale=False):
        d = self.d
        image_rows = rows
        if stale and self.stale_prob > 0 and self.stale_max > 0:
            back = self.rng.integers(1, self.stale_max + 1, size=len(rows))
            back[self.rng.random(len(rows)) >= self.stale_prob] = 0
            image_rows = np.maximum(rows - back, self.episode_first[d.episode[rows]])
        images = torch.from_numpy(d.images[image_rows]).to(self.device)
        state_n = self.model.normalize_state(torch.from_numpy(d.state[rows]).to(self.device))
        if self.model.cfg["head"]["state_since_vision"]:
            # What the runtime feeds the head: the state now and its change since the frames.
            then_n = self.model.normalize_state(torch.from_numpy(d.state[image_rows]).to(self.device))
            state_n = vm.state_input(self.model.cfg["head"], state_n, state_n - then_n)
        act_n = self.model.normalize_actions(torch.from_numpy(d.chunks[rows]).to(self.device))
        t = torch.from_numpy(d.text[rows]).to(self.device)
        return images, self.ids[t], self.mask[t], state_n, act_n

    def sample(self, B):
        return self.get(self.idx[self.rng.choice(len(self.idx), size=B, p=self.p)], stale=True)


def head_loss(model, prep, act_n, repeats, gen_seed=None, snr_weight_cap=0.0, sampler_fraction=0.0):
    losses = []
    for r in range(repeats):
        if gen_seed is None:
            if model.head_type == "flow_dit":
                losses.append(vm.flow_matching_loss(model, prep, act_n))
            else:
                losses.append(vm.ddim_loss(model, prep, act_n, snr_weight_cap=snr_weight_cap,
                                           sampler_fraction=sampler_fraction))
        else:
            g = torch.Generator(device="cpu").manual_seed(gen_seed + r)
            B = act_n.shape[0]
            noise = torch.randn(act_n.shape, generator=g).to(act_n.device, act_n.dtype)
            if model.head_type == "flow_dit":
                s = np.random.default_rng(gen_seed + 1000 + r).beta(1.5, 1.0, B)
                t = torch.from_numpy((0.999 - s) / 0.999).float().to(act_n.device)
                losses.append(vm.flow_matching_loss(model, prep, act_n, t=t, noise=noise))
            else:
                i = torch.randint(0, model.cfg["head"]["train_timesteps"], (B,), generator=g)
                losses.append(vm.ddim_loss(model, prep, act_n, i=i.to(act_n.device), noise=noise))
    return sum(losses) / len(losses)


@torch.no_grad()
def validate(model, batcher, rows, bs, seed=1234):
    """(loss at fixed noise/times, sampled-chunk MSE in normalised units, per-dim sampled MSE,
    first-8-actions MSE) over the given sample rows."""
    model.eval()
    tot, tot_s, n = 0.0, 0.0, 0
    per_dim = None
    first8 = 0.0
    K, A = model.cfg["head"]["horizon"], model.cfg["head"]["action_dim"]
    for j in range(0, len(rows), bs):
        r = rows[j:j + bs]
        images, ids, mask, state_n, act_n = batcher.get(r)
        z, tm = model.backbone(images, ids, mask)
        prep = model.prepare_batch(z, state_n, tm)
        loss = head_loss(model, prep, act_n, 1, gen_seed=seed + j)
        g = torch.Generator(device="cpu").manual_seed(seed + 7 + j)
        noise = torch.randn((len(r), K, A), generator=g).to(act_n.device)
        x = model.sample(prep, noise)
        err = (x - act_n) ** 2
        tot += float(loss) * len(r)
        tot_s += float(err.mean()) * len(r)
        first8 += float(err[:, :8].mean()) * len(r)
        pdm = err.mean(dim=(0, 1)).cpu().numpy() * len(r)
        per_dim = pdm if per_dim is None else per_dim + pdm
        n += len(r)
    model.train()
    return tot / n, tot_s / n, (per_dim / n).tolist(), first8 / n


class EMA:
    def __init__(self, model, decay):
        self.decay = decay
        self.shadow = copy.deepcopy(model).eval()
        for p in self.shadow.parameters():
            p.requires_grad_(False)
        self.n = 0

    @torch.no_grad()
    def update(self, model):
        self.n += 1
        d = min(self.decay, (1 + self.n) / (10 + self.n))
        for ps, pm in zip(self.shadow.parameters(), model.parameters()):
            ps.mul_(d).add_(pm.detach(), alpha=1 - d)


BACKBONE_PREFIXES = ("vision.", "llm.")


def init_backbone(model, words, src):
    """--init-backbone: copies the vision and llm tensors of the model folder `src` into `model`
    (a transfer of a trained backbone to another head); refuses a different vocabulary or shape."""
    from safetensors_io import load_file
    with open(os.path.join(src, "vocab.txt")) as f:
        src_words = [w.rstrip("\n") for w in f]
    if src_words != list(words):
        raise SystemExit(f"--init-backbone {src}: vocab.txt differs from this data's vocabulary "
                         f"({len(src_words)} vs {len(words)} words)")
    tensors, _ = load_file(os.path.join(src, "model.safetensors"))
    sd = model.state_dict()
    names = [k for k in sd if k.startswith(BACKBONE_PREFIXES)]
    bad = [k for k in names if k not in tensors or tuple(tensors[k].shape) != tuple(sd[k].shape)]
    if bad:
        raise SystemExit(f"--init-backbone {src}: backbone differs ({bad[:5]})")
    with torch.no_grad():
        for k in names:
            sd[k].copy_(torch.from_numpy(tensors[k]))
    print(f"backbone ({len(names)} tensors) initialised from {src}; the head starts fresh", flush=True)


def atomic_export(model, tok, out, log_path, meta):
    """Writes the model dir into out/.tmp-export then renames file by file."""
    tmp = os.path.join(out, ".tmp-export")
    m = copy.deepcopy(model).to("cpu").float()
    vm.save_model_dir(m, tok, tmp, metadata={k: str(v) for k, v in meta.items()})
    for f in ("config.json", "model.safetensors", "vocab.txt"):
        os.replace(os.path.join(tmp, f), os.path.join(out, f))
    os.rmdir(tmp)


def fmt_time(s):
    s = int(max(0, s))
    return f"{s // 3600}:{s % 3600 // 60:02d}:{s % 60:02d}"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--data", nargs="+", required=True, help="recording folder(s) of evla sim --record")
    ap.add_argument("--head", choices=vm.HEAD_TYPES, default="flow_dit")
    ap.add_argument("--name", default=None, help="config name (default: basename of --out)")
    ap.add_argument("--out", required=True, help="model folder to export to")
    ap.add_argument("--preset", default="tiny", choices=[k for k in PRESETS if k != "smoke"])
    ap.add_argument("--config", help="JSON with sections overriding the preset (image/vision/llm/head)")
    ap.add_argument("--wrist-camera", action="store_true",
                    help="two cameras (front, wrist): image.cameras = 2, needs wrist.npy recordings")
    ap.add_argument("--steps", type=int, default=0, help="denoising steps M (default flow 4, ddim 10)")
    ap.add_argument("--iters", type=int, default=100000, help="iteration limit")
    ap.add_argument("--minutes", type=float, default=0,
                    help="wall-clock budget; the LR schedule follows max(iter/iters, time/minutes)")
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--head-repeats", type=int, default=4,
                    help="(t, noise) draws per backbone pass (GR00T-style amortisation)")
    ap.add_argument("--lr", type=float, default=7e-4)
    ap.add_argument("--min-lr-ratio", type=float, default=0.05)
    ap.add_argument("--warmup", type=int, default=100)
    ap.add_argument("--wd", type=float, default=0.01)
    ap.add_argument("--grad-clip", type=float, default=1.0)
    ap.add_argument("--ema", type=float, default=0.998, help="EMA decay (0: off; exported weights)")
    ap.add_argument("--state-dropout", type=float, default=0.0,
                    help="probability that a training sample's whole state input is replaced by the "
                         "training mean (0 after normalisation): forces the image pathway to "
                         "localise instead of extrapolating the arm's own displacement (the copycat "
                         "shortcut; models/tiny-gr00t/README.md)")
    ap.add_argument("--task-weight", action="append", default=[], metavar="TASK=W",
                    help="sample TASK's batches W times as often as a task of weight 1 (default: "
                         "every task equally often); repeatable, e.g. --task-weight stack=2")
    ap.add_argument("--snr-weight-cap", type=float, default=0.0, metavar="C",
                    help="ddim_dit: weight each eps MSE by clamp(1/SNR, 1, C) (0: plain eps MSE, "
                         "the CogACT recipe); emphasises the action at high noise")
    ap.add_argument("--sampler-timesteps", type=float, default=0.0, metavar="P",
                    help="ddim_dit: draw each training timestep from the M timesteps the runtime's "
                         "DDIM visits with probability P (0: uniform over all N, the CogACT recipe)")
    ap.add_argument("--shift", type=int, default=3, help="augmentation: max shift in pixels")
    ap.add_argument("--wrist-shift", type=int, default=None,
                    help="max shift of the wrist camera's image (default: --shift); the wrist camera "
                         "is rigid on the hand, so 0 keeps its image geometry exact")
    ap.add_argument("--no-augment", action="store_true")
    ap.add_argument("--val-fraction", type=float, default=0.04)
    ap.add_argument("--val-split", choices=["last", "stride"], default="last",
                    help="held-out episodes per (task, variant) in seed order: the last --val-fraction "
                         "(the newest recordings) or every 1/fraction-th (each recording set its share)")
    ap.add_argument("--val-samples", type=int, default=256)
    ap.add_argument("--val-every", type=int, default=200)
    ap.add_argument("--export-minutes", type=float, default=5.0)
    ap.add_argument("--max-episodes-per-task", type=int, default=None)
    ap.add_argument("--std-floor", type=float, default=1e-3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N")
    ap.add_argument("--resume", action="store_true", help="continue from --ckpt")
    ap.add_argument("--init", default=None,
                    help="start from the weights of an exported model folder (same architecture); "
                         "normalisation, schedule and optimiser start fresh")
    ap.add_argument("--init-backbone", default=None,
                    help="copy only the vision and llm tensors from an exported model folder (same "
                         "backbone shapes and vocabulary, any head); the head starts fresh")
    ap.add_argument("--backbone-lr-scale", type=float, default=1.0,
                    help="learning rate of the vision and llm tensors relative to --lr (e.g. 0.25 to "
                         "keep a transferred backbone)")
    ap.add_argument("--stale-prob", type=float, default=0.0, metavar="P",
                    help="ladder-tolerant training: with probability P a sample's camera images come "
                         "from 1..--stale-max records earlier in its episode (state and target stay "
                         "current), as the head sees them when the scheduler reuses z_bar; "
                         "recordings must hold one record per control tick (--execute-actions 1)")
    ap.add_argument("--stale-max", type=int, default=3, metavar="S",
                    help="largest image staleness in records for --stale-prob (default 3: backbone "
                         "level 4's window at one call per tick)")
    ap.add_argument("--state-since-vision", action="store_true",
                    help="head.state_since_vision: the head also sees the state's change since the "
                         "camera frames (the scheduler's reused z_bar; docs/MODEL.md). Meant with "
                         "--stale-prob; from an --init model without it, the new input starts at zero")
    ap.add_argument("--init-keep-norm", action="store_true",
                    help="with --init: keep the init model's state/action normalisation instead of "
                         "recomputing it from --data (a fine-tune then starts from the same outputs)")
    ap.add_argument("--ckpt", default=None, help="checkpoint file (default /tmp/evla-train-<name>.pt)")
    ap.add_argument("--smoke", action="store_true",
                    help="tiny model, 2 episodes per task and variant, 40 iterations: about a minute")
    args = ap.parse_args()

    if args.smoke:
        args.iters = min(args.iters, 40)
        args.max_episodes_per_task = args.max_episodes_per_task or 2
        args.val_every, args.val_samples, args.warmup = 20, 64, 5
        args.batch, args.export_minutes = min(args.batch, 16), 1e9
        args.val_fraction = 0.5
    task_weights = {}
    for tw in args.task_weight:
        name, _, val = tw.partition("=")
        if name not in ds.TASKS:
            raise SystemExit(f"--task-weight {tw}: unknown task '{name}' (tasks: {', '.join(ds.TASKS)})")
        try:
            task_weights[name] = float(val)
        except ValueError:
            raise SystemExit(f"--task-weight {tw}: weight '{val}' is not a number")
        if not task_weights[name] > 0:
            raise SystemExit(f"--task-weight {tw}: the weight must be > 0")
    if args.snr_weight_cap and (args.head != "ddim_dit" or not args.snr_weight_cap >= 1):
        raise SystemExit(f"--snr-weight-cap {args.snr_weight_cap}: needs --head ddim_dit and C >= 1")
    if args.sampler_timesteps and (args.head != "ddim_dit" or not 0 < args.sampler_timesteps <= 1):
        raise SystemExit(f"--sampler-timesteps {args.sampler_timesteps}: needs --head ddim_dit and "
                         "0 < P <= 1")
    args.name = args.name or os.path.basename(os.path.normpath(args.out))
    ckpt_path = args.ckpt or f"/tmp/evla-train-{args.name}.pt"
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    dev = torch.device(args.device)
    t_start = time.time()

    demos = ds.Demos(args.data, max_episodes_per_task=args.max_episodes_per_task,
                     cameras=2 if args.wrist_camera else 1)
    tr_idx, va_idx = demos.split(args.val_fraction, args.seed, args.val_split)
    if len(va_idx) == 0 or len(tr_idx) == 0:
        raise SystemExit(f"--data: {len(demos.episodes)} episodes give {len(tr_idx)} training and "
                         f"{len(va_idx)} validation samples; record more episodes or change "
                         f"--val-fraction ({args.val_fraction})")
    if not 0 <= args.stale_prob <= 1 or args.stale_max < 0:
        raise SystemExit(f"--stale-prob {args.stale_prob} / --stale-max {args.stale_max}: need 0 <= P <= 1, S >= 0")
    if args.init_keep_norm and not args.init:
        raise SystemExit("--init-keep-norm needs --init")
    norm = demos.norm_stats(tr_idx, args.std_floor)
    words = ds.build_vocab(demos.instructions)
    if args.init:
        # The init model's embedding rows keep their words: take its vocabulary (first-seen order
        # would depend on which recording folder is read first).
        with open(os.path.join(args.init, "vocab.txt")) as f:
            init_words = [w.rstrip("\n") for w in f if w.strip()]
        missing = [w for w in words if w not in init_words]
        if missing:
            raise SystemExit(f"--init {args.init}: the data's words {missing[:5]} are not in its vocab.txt")
        words = init_words
    if args.init_keep_norm:
        with open(os.path.join(args.init, "config.json")) as f:
            norm = json.load(f)["normalization"]
    tok = vm.Tokenizer(words)
    cfg = make_config(args, norm)
    model = vm.VLA(cfg, len(tok))
    init_weights(model)
    if args.init:
        from safetensors_io import load_file
        tensors, _ = load_file(os.path.join(args.init, "model.safetensors"))
        sd = model.state_dict()
        widened = "head.state_enc.fc1.weight"  # --state-since-vision from a model without it
        S = cfg["head"]["state_dim"]
        widen = (args.state_since_vision and widened in tensors and
                 tuple(tensors[widened].shape) == (sd[widened].shape[0], S))
        bad = [k for k in sd if k not in tensors or
               (tuple(tensors[k].shape) != tuple(sd[k].shape) and not (widen and k == widened))]
        if bad or len(tensors) != len(sd):
            raise SystemExit(f"--init {args.init}: architecture differs ({bad[:5]})")
        with torch.no_grad():
            for k, v in sd.items():
                if widen and k == widened:
                    # New columns zero: the widened model computes what the init model did.
                    v.zero_()
                    v[:, :S].copy_(torch.from_numpy(tensors[k]))
                else:
                    v.copy_(torch.from_numpy(tensors[k]))
        print(f"initialised from {args.init}", flush=True)
    if args.init_backbone:
        init_backbone(model, words, args.init_backbone)
    model.to(dev).train()
    pc = vm.param_counts(model)
    print(f"model {args.name}: {args.head}, params {pc}, train {len(tr_idx)} samples, "
          f"val {len(va_idx)} samples ({len(set(demos.episode[va_idx].tolist()))} episodes)",
          flush=True)

    groups = {}  # (backbone?, decay?) -> parameters
    for n, p in model.named_parameters():
        key = (n.startswith(BACKBONE_PREFIXES), p.dim() >= 2 and "embed" not in n)
        groups.setdefault(key, []).append(p)
    opt = torch.optim.AdamW([{"params": ps, "weight_decay": args.wd if dec else 0.0,
                              "lr_scale": args.backbone_lr_scale if bb else 1.0}
                             for (bb, dec), ps in sorted(groups.items())],
                            lr=args.lr, betas=(0.9, 0.95))
    ema = EMA(model, args.ema) if args.ema > 0 else None
    it, elapsed_before = 0, 0.0
    os.makedirs(args.out, exist_ok=True)
    log_path = os.path.join(args.out, "train_log.jsonl")
    if args.resume and os.path.exists(ckpt_path):
        ck = torch.load(ckpt_path, map_location=dev)
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["opt"])
        if ema is not None and "ema" in ck:
            ema.shadow.load_state_dict(ck["ema"])
            ema.n = ck["ema_n"]
        it, elapsed_before = ck["iter"], ck["elapsed"]
        print(f"resumed from {ckpt_path} at iteration {it}", flush=True)
    elif not args.resume:
        open(log_path, "w").close()

    def log(rec):
        with open(log_path, "a") as f:
            f.write(json.dumps(rec) + "\n")

    if it == 0:
        log({"event": "start", "name": args.name, "head": args.head, "params": pc,
             "train_samples": int(len(tr_idx)), "val_samples": int(len(va_idx)),
             "episodes": len(demos.episodes), "args": vars(args), "device": str(dev),
             "torch": torch.__version__, "threads": args.threads})

    batcher = Batcher(demos, tr_idx, model, tok, dev, args.seed + it, task_weights, args.stale_prob, args.stale_max)
    vrng = np.random.default_rng(12345)
    val_rows = va_idx if len(va_idx) <= args.val_samples else np.sort(
        vrng.choice(va_idx, args.val_samples, replace=False))
    aug_gen = torch.Generator(device="cpu").manual_seed(args.seed + 17 + it)
    n_cams = model.cfg["image"]["cameras"]
    wrist_shift = args.shift if args.wrist_shift is None else args.wrist_shift
    shifts = [args.shift] + [wrist_shift] * (n_cams - 1)  # camera 0 is the front one
    t0 = time.time()
    last_export = time.time()
    run_loss, run_n, best_val = 0.0, 0, float("inf")
    it_start = it

    def progress():
        p_it = it / args.iters
        p_t = (elapsed_before + time.time() - t0) / (60 * args.minutes) if args.minutes > 0 else 0
        return min(1.0, max(p_it, p_t))

    def lr_at(p):
        if it < args.warmup:
            return args.lr * (it + 1) / args.warmup
        return args.lr * (args.min_lr_ratio + (1 - args.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * p)))

    def export(tag):
        src = ema.shadow if ema is not None else model
        v = validate(src, batcher, val_rows, 128)
        meta = {"name": args.name, "iter": it, "val_loss": v[0], "val_sample_mse": v[1],
                "generator": "tools/python/train_policy.py"}
        atomic_export(src, tok, args.out, log_path, meta)
        torch.save({"model": model.state_dict(), "opt": opt.state_dict(),
                    "ema": ema.shadow.state_dict() if ema is not None else None,
                    "ema_n": ema.n if ema is not None else 0, "iter": it,
                    "elapsed": elapsed_before + time.time() - t0}, ckpt_path + ".tmp")
        os.replace(ckpt_path + ".tmp", ckpt_path)
        rec = {"event": "export", "tag": tag, "iter": it, "wall_s": round(elapsed_before + time.time() - t0, 1),
               "val_loss": v[0], "val_sample_mse": v[1], "val_sample_mse_per_dim": v[2],
               "val_sample_mse_first8": v[3], "ema": ema is not None}
        log(rec)
        print(f"\nexport [{tag}] iter {it}: val loss {v[0]:.4f}, sampled-chunk mse {v[1]:.4f} "
              f"(first 8 {v[3]:.4f}) -> {args.out}", flush=True)
        return v

    while True:
        p = progress()
        if it >= args.iters or p >= 1.0:
            break
        lr = lr_at(p)
        for g in opt.param_groups:
            g["lr"] = lr * g["lr_scale"]
        images, ids, mask, state_n, act_n = batcher.sample(args.batch)
        if not args.no_augment:
            images = augment(images, aug_gen, shift=shifts)
        if args.state_dropout > 0:
            # The state only; its change since the frames (--state-since-vision) is kept.
            keep = torch.rand(state_n.shape[0], 1, generator=aug_gen) >= args.state_dropout
            S = model.cfg["head"]["state_dim"]
            state_n = torch.cat([state_n[:, :S] * keep.to(state_n.device, state_n.dtype), state_n[:, S:]], dim=1)
        z, tm = model.backbone(images, ids, mask)
        prep = model.prepare_batch(z, state_n, tm)
        loss = head_loss(model, prep, act_n, args.head_repeats, snr_weight_cap=args.snr_weight_cap,
                         sampler_fraction=args.sampler_timesteps)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gn = torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        if ema is not None:
            ema.update(model)
        it += 1
        run_loss += float(loss)
        run_n += 1
        if it % 10 == 0 or it == 1:
            el = elapsed_before + time.time() - t0
            sec_it = (time.time() - t0) / max(1, it - it_start)
            rem_it = (args.iters - it) * sec_it
            rem_t = args.minutes * 60 - el if args.minutes > 0 else rem_it
            eta = min(rem_it, rem_t)
            sys.stdout.write(f"\r[{args.name}] iter {it} ({100 * progress():.1f}%)  loss {run_loss / run_n:.4f}  "
                             f"lr {lr:.2e}  |g| {float(gn):.2f}  {sec_it:.2f} s/it  elapsed {fmt_time(el)}  "
                             f"ETA {fmt_time(eta)}   ")
            sys.stdout.flush()
            log({"event": "train", "iter": it, "loss": run_loss / run_n, "lr": lr,
                 "grad_norm": float(gn), "wall_s": round(el, 1)})
            run_loss, run_n = 0.0, 0
        if it % args.val_every == 0:
            src = ema.shadow if ema is not None else model
            v = validate(src, batcher, val_rows, 128)
            log({"event": "val", "iter": it, "val_loss": v[0], "val_sample_mse": v[1],
                 "val_sample_mse_first8": v[3], "wall_s": round(elapsed_before + time.time() - t0, 1)})
            print(f"\n  val iter {it}: loss {v[0]:.4f}  sampled-chunk mse {v[1]:.4f} (first 8 {v[3]:.4f})",
                  flush=True)
        if time.time() - last_export > 60 * args.export_minutes:
            export("periodic")
            last_export = time.time()
    v = export("final")
    total = elapsed_before + time.time() - t0
    log({"event": "done", "iter": it, "wall_s": round(total, 1),
         "total_with_loading_s": round(time.time() - t_start, 1), "val_loss": v[0],
         "val_sample_mse": v[1]})
    print(f"done: {it} iterations, {fmt_time(total)} training, val loss {v[0]:.4f}, "
          f"sampled-chunk mse {v[1]:.4f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
