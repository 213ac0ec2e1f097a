"""Expert demonstrations recorded by `evla sim --record` -> training samples (numpy only).

Recording layout (sim/record.h): DIR/<task>/ep_<seed>/ with episode.json and
  images.npy [T, H, W, 3] u1 (front camera at each agent call), state.npy [T, 8] f4,
  chunks.npy [T, K, 7] f4 (the expert's action chunk returned at that call), actions.npy,
  time.npy, latency.npy.
  wrist.npy [T, H, W, 3] u1 when recorded with --wrist-camera.
DAgger recordings (`evla eval --model M --seed 1000000.. --record-expert DIR`) have the same layout:
the learner acted, chunks.npy holds the scripted expert's chunk for each visited state, and
episode.json says "labels": "expert"; they are used whether or not the learner succeeded.
One sample = one agent call: (camera images, state, instruction) -> the chunk (K x 7); with
cameras = 2 the images are (front, wrist), the order `evla eval` passes them in.

    /usr/bin/python3 tools/python/dataset.py collect --evla build/evla --out /work/data/demos \
        --episodes 400            # both variant sets, training seeds (see SEEDS below)
    ... collect ... --wrist-camera   # also record the wrist camera (two-camera models)
    /usr/bin/python3 tools/python/dataset.py stats /work/data/demos

Seeds: evaluation uses seeds 0..99999 (`evla eval` counts up from 0); training data uses
1000000+ (visual_matching from 1000000, variant_aggregation from 2000000), so the two never meet.
"""
import argparse
import glob
import json
import os
import subprocess
import sys

import numpy as np

TASKS = ["pick_place", "stack", "open_drawer", "close_drawer", "move_near", "conveyor_pick"]
VARIANTS = ["visual_matching", "variant_aggregation"]
SEEDS = {"visual_matching": 1000000, "variant_aggregation": 2000000}
EVAL_SEED_LIMIT = 100000  # evaluation seeds are 0..99999


def collect_commands(evla, out, episodes, execute_actions=1, image_size=64, wrist=False):
    """The exact `evla sim` commands that record the training demonstrations."""
    cmds = []
    for v in VARIANTS:
        cmds.append([evla, "sim", "--task", "all", "--policy", "expert", "--variant", v,
                     "--episodes", str(episodes), "--seed", str(SEEDS[v]),
                     "--execute-actions", str(execute_actions), "--image-size", str(image_size),
                     "--record", "--frame-episodes", "0", "--quiet"]
                    + (["--wrist-camera"] if wrist else [])
                    + ["--out", os.path.join(out, v), "--json", os.path.join(out, v + ".json")])
    return cmds


def find_episodes(root):
    """Every episode folder (one with episode.json) under root, sorted."""
    return sorted(os.path.dirname(p) for p in
                  glob.glob(os.path.join(root, "**", "episode.json"), recursive=True))



def npy_frames(path):
    """(shape, dtype, byte offset of the data) of an .npy file, from its header only."""
    with open(path, "rb") as f:
        version = np.lib.format.read_magic(f)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
        else:
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
        if fortran:
            raise ValueError(f"{path}: Fortran-ordered array, expected C order")
        return shape, dtype, f.tell()


class EpisodeImages:
    """The camera images of every sample, read from the recordings' .npy files when a batch asks
    for them instead of being held in memory: a DAgger dataset's images are 10+ GB (failed
    episodes run to the time limit), and two trainings on the same recordings then share one copy
    in the page cache. images[rows] -> uint8 [len(rows), cameras, H, W, 3]."""

    def __init__(self):
        self.files = []    # per episode: one (path, data offset) per camera
        self.first = []    # per episode: its first sample index
        self.n = 0
        self.frame_shape = None

    def add(self, paths):
        """Append an episode (one .npy per camera, [T, H, W, 3] uint8 each); returns T."""
        entry, T = [], None
        for p in paths:
            shape, dtype, off = npy_frames(p)
            if dtype != np.uint8 or len(shape) != 4:
                raise ValueError(f"{p}: {dtype} {shape}, expected uint8 [T, H, W, 3]")
            if T is not None and shape[0] != T:
                raise ValueError(f"{p}: {shape[0]} frames, {paths[0]} has {T}")
            if self.frame_shape is None:
                self.frame_shape = tuple(shape[1:])
            elif tuple(shape[1:]) != self.frame_shape:
                raise ValueError(f"{p}: frames {shape[1:]}, earlier episodes have {self.frame_shape}")
            T = shape[0]
            entry.append((p, off))
        self.files.append(entry)
        self.first.append(self.n)
        self.n += T
        return T

    @property
    def shape(self):
        return (self.n, len(self.files[0]) if self.files else 0) + (self.frame_shape or ())

    def __len__(self):
        return self.n

    def __getitem__(self, rows):
        rows = np.atleast_1d(np.asarray(rows))
        cams = len(self.files[0])
        fb = int(np.prod(self.frame_shape))
        out = np.empty((len(rows), cams) + self.frame_shape, np.uint8)
        eps = np.searchsorted(self.first, rows, side="right") - 1
        for i, (r, e) in enumerate(zip(rows, eps)):
            t = int(r) - self.first[e]
            for c, (p, off) in enumerate(self.files[e]):
                fd = os.open(p, os.O_RDONLY)
                try:
                    buf = os.pread(fd, fb, off + t * fb)
                finally:
                    os.close(fd)
                if len(buf) != fb:
                    raise ValueError(f"{p}: truncated at frame {t}")
                out[i, c] = np.frombuffer(buf, np.uint8).reshape(self.frame_shape)
        return out

class Demos:
    """All samples of the successful episodes under one or more roots, in memory.

    images [N, C, H, W, 3] u1 (C = cameras: front, then wrist), state [N, S] f4, chunks [N, K, A] f4, task [N] int (index into
    TASKS), episode [N] int (index into self.episodes), text [N] int (index into
    self.instructions)."""

    def __init__(self, roots, max_episodes_per_task=None, success_only=True, verbose=True, cameras=1):
        if cameras not in (1, 2):
            raise ValueError(f"cameras must be 1 (front) or 2 (front, wrist), not {cameras}")
        if isinstance(roots, str):
            roots = [roots]
        dirs = []
        for r in roots:
            dirs += find_episodes(r)
        if not dirs:
            raise FileNotFoundError(f"no episode.json under {roots}")
        per_task = {}
        self.episodes = []
        images = EpisodeImages()
        sts, chs, tk, ep, tx = [], [], [], [], []
        self.instructions = []
        self.skipped_failed = 0
        for d in dirs:
            with open(os.path.join(d, "episode.json")) as f:
                meta = json.load(f)
            # DAgger recordings (`evla eval --record-expert`, labels "expert") are kept whether the
            # learner succeeded or not: every visited state has the expert's label.
            if success_only and not meta.get("success", False) and meta.get("labels") != "expert":
                self.skipped_failed += 1
                continue
            if int(meta.get("seed", EVAL_SEED_LIMIT)) < EVAL_SEED_LIMIT:
                raise ValueError(f"{d}: seed {meta.get('seed')} is in the evaluation range "
                                 f"0..{EVAL_SEED_LIMIT - 1}")
            task = meta["task"]
            key = (task, meta.get("variant", ""))
            if max_episodes_per_task is not None and per_task.get(key, 0) >= max_episodes_per_task:
                continue
            if not os.path.exists(os.path.join(d, "images.npy")):
                continue
            paths = [os.path.join(d, "images.npy")]
            if cameras == 2:
                wp = os.path.join(d, "wrist.npy")
                if not os.path.exists(wp):
                    raise FileNotFoundError(f"{wp}: missing; two-camera training needs recordings "
                                            f"made with `evla sim --record --wrist-camera`")
                paths.append(wp)
            T_img = npy_frames(paths[0])[0][0]
            st = np.load(os.path.join(d, "state.npy")).astype(np.float32)
            ch = np.load(os.path.join(d, "chunks.npy")).astype(np.float32)
            T = T_img
            if T == 0 or st.shape[0] != T or ch.shape[0] != T:
                if verbose:
                    print(f"demos: {d}: skipped (T {T}, state {st.shape[0]}, chunks {ch.shape[0]})",
                          flush=True)
                continue
            per_task[key] = per_task.get(key, 0) + 1
            ins = meta["instruction"]
            if ins not in self.instructions:
                self.instructions.append(ins)
            idx = len(self.episodes)
            self.episodes.append({"dir": d, "task": task, "variant": meta.get("variant", ""),
                                  "seed": int(meta["seed"]), "records": T,
                                  "instruction": ins})
            images.add(paths)
            sts.append(st)
            chs.append(ch)
            tk.append(np.full(T, TASKS.index(task) if task in TASKS else len(TASKS), np.int64))
            ep.append(np.full(T, idx, np.int64))
            tx.append(np.full(T, self.instructions.index(ins), np.int64))
        self.images = images
        self.state = np.concatenate(sts)
        self.chunks = np.concatenate(chs)
        self.task = np.concatenate(tk)
        self.episode = np.concatenate(ep)
        self.text = np.concatenate(tx)
        if verbose:
            print(f"demos: {len(self.episodes)} episodes, {len(self)} samples, images "
                  f"{self.images.shape[1:]}, chunks {self.chunks.shape[1:]}, "
                  f"{self.skipped_failed} failed episodes skipped", flush=True)

    def __len__(self):
        return len(self.images)

    def split(self, val_fraction=0.05, seed=0, mode="last"):
        """Held-out episodes, per (task, variant) in seed order: mode "last" takes the last
        val_fraction of them (the newest recordings, e.g. the latest DAgger round), "stride" the same
        count evenly spaced over the seed order (every recording set contributes its share, so a new
        round is not mostly held out); at least one when a group has >= 2. -> (train_idx, val_idx) sample
        indices."""
        if mode not in ("last", "stride"):
            raise ValueError(f"split mode '{mode}': expected last or stride")
        groups = {}
        for i, e in enumerate(self.episodes):
            groups.setdefault((e["task"], e["variant"]), []).append(i)
        val_eps = set()
        for g in groups.values():
            g = sorted(g, key=lambda i: self.episodes[i]["seed"])
            n = int(round(len(g) * val_fraction))
            if len(g) >= 2:
                n = max(1, n)
            if not n:
                continue
            if mode == "last":
                val_eps.update(g[len(g) - n:])
            else:
                step = max(1, len(g) // n)
                val_eps.update(g[step - 1::step][:n])
        is_val = np.array([i in val_eps for i in range(len(self.episodes))])[self.episode]
        return np.nonzero(~is_val)[0], np.nonzero(is_val)[0]

    def norm_stats(self, idx=None, std_floor=1e-3):
        """state/action mean and std (population, float64) over the given samples; every action
        of every chunk counts. std is floored at std_floor (the gripper and rotation dims can be
        near-constant)."""
        st = self.state if idx is None else self.state[idx]
        ch = self.chunks if idx is None else self.chunks[idx]
        a = ch.reshape(-1, ch.shape[-1]).astype(np.float64)
        s = st.astype(np.float64)
        return {"state_mean": s.mean(0).tolist(),
                "state_std": np.maximum(s.std(0), std_floor).tolist(),
                "action_mean": a.mean(0).tolist(),
                "action_std": np.maximum(a.std(0), std_floor).tolist()}

    def summary(self):
        out = {}
        for e in self.episodes:
            k = e["task"]
            o = out.setdefault(k, {"episodes": 0, "samples": 0})
            o["episodes"] += 1
            o["samples"] += e["records"]
        return out


def build_vocab(instructions):
    """Word vocabulary: line 0 <unk>, line 1 <pad>, then every word of the instructions in
    first-seen order (the tokenizer of docs/MODEL.md)."""
    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import vla_model as vm
    words = ["<unk>", "<pad>"]
    for ins in instructions:
        for w in vm.Tokenizer.split(ins):
            if w not in words:
                words.append(w)
    return words


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("collect", help="record expert demonstrations with evla sim")
    c.add_argument("--evla", default="build/evla")
    c.add_argument("--out", required=True)
    c.add_argument("--episodes", type=int, default=400, help="per task and variant set")
    c.add_argument("--execute-actions", type=int, default=1,
                   help="expert replans every this many ticks: one sample per call (default 1)")
    c.add_argument("--wrist-camera", action="store_true", help="also record the wrist camera")
    c.add_argument("--dry-run", action="store_true")
    s = sub.add_parser("stats", help="print episodes, samples and normalization stats")
    s.add_argument("roots", nargs="+")
    a = ap.parse_args()
    if a.cmd == "collect":
        for cmd in collect_commands(a.evla, a.out, a.episodes, a.execute_actions,
                                    wrist=a.wrist_camera):
            print(" ".join(cmd), flush=True)
            if not a.dry_run:
                subprocess.run(cmd, check=True)
    else:
        d = Demos(a.roots)
        print(json.dumps(d.summary(), indent=1))
        np.set_printoptions(precision=4, suppress=True, linewidth=150)
        for k, v in d.norm_stats().items():
            print(k, np.array(v))
        print("instructions:", d.instructions)
        print("vocab:", build_vocab(d.instructions))


if __name__ == "__main__":
    sys.exit(main())
