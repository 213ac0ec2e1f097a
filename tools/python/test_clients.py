"""Real clients against `evla serve`: openpi's published client (`openpi-client` from
PyPI, `WebsocketClientPolicy(host, port).infer(obs)`) and a GR00T-protocol client written from
Isaac-GR00T's public PolicyClient definition (tools/python/gr00t_client.py), each against its own
server on a free port. Run by tools/test-clients.sh with the virtual environment that
`tools/setup.sh --with-clients` makes (pinned: tools/python/requirements-clients.txt).

Checks (each can fail):
  - openpi: the metadata names the model's horizon and action dim; `infer` returns `actions`
    float32 (horizon, action_dim), finite, with server_timing.infer_ms;
  - openpi: a second connection (its own session) answers the same observation with the same bits,
    and the reset key makes the next answer equal the first one again (no cache carried over);
  - openpi: a NaN state is refused with the error naming `observation/state`, and the connection's
    successor still gets an answer;
  - gr00t: ping, get_modality_config, get_action split into the mapping's action keys; their
    concatenation equals openpi's chunk for the same observation bit for bit (both protocols
    serve the same model from the same seed); a bad API token is refused.
Prints `N passed, N failed` and exits non-zero on a failure.
"""
import argparse
import json
import os
import re
import subprocess
import sys
import time

import numpy as np
from openpi_client import websocket_client_policy

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import gr00t_client  # noqa: E402

PROMPT = "put the red cube on the plate"
SIM_START = [0.45, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0, 1.0]  # the simulator's start pose (docs/SIM.md)

results = []


def check(name, ok, detail=""):
    results.append(bool(ok))
    print("%s  %s%s" % ("ok  " if ok else "FAIL", name, "" if ok else "  (" + detail + ")"))


class Server:
    """`evla serve` on port 0; the chosen port is read from its start line."""

    def __init__(self, evla, model, protocol, extra=()):
        cmd = [evla, "serve", "--model", model, "--protocol", protocol, "--port", "0", "--threads", "1", *extra]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.port = None
        deadline = time.time() + 120
        lines = []
        while time.time() < deadline:
            line = self.p.stdout.readline()
            if not line:
                break
            lines.append(line)
            m = re.search(r"listening on (?:ws|tcp)://[^:]+:(\d+)", line)
            if m:
                self.port = int(m.group(1))
                break
        if self.port is None:
            self.stop()
            raise RuntimeError("evla serve did not start:\n" + "".join(lines))

    def stop(self):
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()


def observation(h, w, seed):
    rng = np.random.default_rng(seed)
    return {
        "front": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        "wrist": rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8),
        "state": np.asarray(SIM_START, dtype=np.float32),
    }


def openpi_obs(o, reset=False):
    d = {"observation/image": o["front"], "observation/wrist_image": o["wrist"],
         "observation/state": o["state"], "prompt": PROMPT}
    if reset:
        d["reset"] = True
    return d


def ladder(model):
    """The main job's learned scheduler when the model has one: episode state that a reset must clear."""
    f = os.path.join(model, "scheduler.safetensors")
    if not os.path.exists(f):
        return []
    return ["--scheduler", "learned:" + f, "--head-reuse", "aligned", "--probe", "last-probe", "--execute-actions", "1"]


def test_openpi(evla, model, cfg):
    # Three sessions: a, b and, after b is refused (its session comes back asynchronously), c.
    srv = Server(evla, model, "openpi", ["--max-clients", "3", *ladder(model)])
    try:
        a = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        md = a.get_server_metadata()
        horizon, adim = cfg["head"]["horizon"], cfg["head"]["action_dim"]
        check("openpi metadata: horizon and action_dim", md.get("horizon") == horizon and md.get("action_dim") == adim,
              "metadata %s" % {k: md.get(k) for k in ("horizon", "action_dim")})
        o = observation(cfg["image"]["height"], cfg["image"]["width"], 1)
        r1 = a.infer(openpi_obs(o))
        act = r1.get("actions")
        check("openpi infer: actions float32 (horizon, action_dim), finite",
              isinstance(act, np.ndarray) and act.dtype == np.float32 and act.shape == (horizon, adim)
              and bool(np.isfinite(act).all()), "got %r" % (type(act),))
        check("openpi infer: server_timing.infer_ms", r1.get("server_timing", {}).get("infer_ms", -1) > 0,
              "response keys %s" % sorted(r1))
        r2 = a.infer(openpi_obs(o))  # the same episode's second call
        b = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        rb = b.infer(openpi_obs(o))
        check("openpi: a second connection's first answer equals the first connection's, bit for bit",
              np.array_equal(rb["actions"], act))
        r3 = a.infer(openpi_obs(o, reset=True))
        if ladder(model):
            check("openpi: the episode's second call differs from its first (episode state: caches, progress)",
                  not np.array_equal(r2["actions"], act))
        check("openpi: after the reset key the answer equals the episode's first again", np.array_equal(r3["actions"], act))
        bad = openpi_obs(o)
        bad["observation/state"] = np.full(cfg["head"]["state_dim"], np.nan, dtype=np.float32)
        try:
            b.infer(bad)
            check("openpi: a NaN state is refused", False, "no error")
        except Exception as e:  # the client raises on the server's text frame
            check("openpi: a NaN state is refused, naming observation/state", "observation/state" in str(e), str(e)[:200])
        c = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=srv.port)
        rc = c.infer(openpi_obs(o, reset=True))
        check("openpi: the server still answers after the refusal", np.array_equal(rc["actions"], act))
        return act, o
    finally:
        srv.stop()


def test_gr00t(evla, model, cfg, openpi_chunk, o):
    srv = Server(evla, model, "gr00t", ["--api-key", "secret-token", *ladder(model)])
    try:
        cl = gr00t_client.Client("127.0.0.1", srv.port, "secret-token", 30000)
        check("gr00t ping", isinstance(cl.call("ping"), dict))
        mc = cl.call("get_modality_config")
        ev = mc["evla"]
        check("gr00t modality config: horizon", ev["horizon"] == cfg["head"]["horizon"], str(ev.get("horizon")))
        video = {k: o[k][None, None] for k in mc["video"]["modality_keys"]}
        state, at = {}, 0
        for s in ev["state"]:
            state[s["key"]] = o["state"][at:at + s["dim"]].reshape(1, 1, s["dim"])
            at += s["dim"]
        obs = {"video": video, "state": state, "language": {mc["language"]["modality_keys"][0]: [[PROMPT]]}}
        action, info = cl.call("get_action", {"observation": obs, "options": None})
        keys = mc["action"]["modality_keys"]
        parts = [np.asarray(action[k])[0] for k in keys]
        chunk = np.concatenate(parts, axis=-1)
        check("gr00t get_action: (1, horizon, dim) float32 per action key",
              all(np.asarray(action[k]).dtype == np.float32 and np.asarray(action[k]).shape[:2] == (1, cfg["head"]["horizon"])
                  for k in keys), str({k: np.asarray(action[k]).shape for k in keys}))
        check("gr00t and openpi give the same chunk for the same observation, bit for bit",
              chunk.shape == openpi_chunk.shape and np.array_equal(chunk, openpi_chunk))
        bad = gr00t_client.Client("127.0.0.1", srv.port, "wrong", 30000)
        try:
            bad.call("ping")
            check("gr00t: a wrong API token is refused", False, "no error")
        except RuntimeError as e:
            check("gr00t: a wrong API token is refused", "nauthori" in str(e), str(e)[:200])
    finally:
        srv.stop()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--evla", default="build/evla")
    ap.add_argument("--model", default="models/tiny-gr00t-wrist")
    args = ap.parse_args()
    with open(os.path.join(args.model, "config.json")) as f:
        cfg = json.load(f)
    chunk, o = test_openpi(args.evla, args.model, cfg)
    test_gr00t(args.evla, args.model, cfg, chunk, o)
    failed = results.count(False)
    print("%d passed, %d failed" % (results.count(True), failed))
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
