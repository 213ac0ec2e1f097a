#!/usr/bin/python3
"""A Python client of `evla serve --protocol gr00t`, speaking Isaac-GR00T's ZeroMQ protocol as
its PolicyClient does (gr00t.policy.server_client, msgpack form of N1.6 and later).

    /usr/bin/python3 tools/python/gr00t_client.py --port 5555 [--requests 300] [--api-token T]
                                                  [--form npy|msgpack-numpy]

A REQ socket; each request is a msgpack map {"endpoint", "data", "api_token"}. --form npy (N1.6's
MsgSerializer): numpy arrays go as {"__ndarray_class__": True, "as_npy": <np.save bytes,
allow_pickle=False>}, and the replies' arrays are read back with np.load(allow_pickle=False), so
this also checks that numpy reads the server's .npy output. --form msgpack-numpy (later GR00T
clients): msgpack_numpy's packb / unpackb, as they call it. It pings, prints get_modality_config, sends --requests get_action calls
(random uint8 video (1, 1, H, W, 3) per camera, the state keys as float32 (1, 1, D), the
instruction as [[text]]), resets once, and prints the wire round trip (send to receive, measured
here) against the server's server_infer_ms and policy_infer_ms: p50 / p90 / p99 / max in ms.
Debian packages: python3-zmq python3-msgpack python3-numpy, python3-msgpack-numpy for
--form msgpack-numpy (tools/setup.sh --with-python).
Never needed to build or test.
"""
import argparse
import io
import time

import msgpack
import numpy as np
import zmq


def encode(obj):
    if isinstance(obj, np.ndarray):
        buf = io.BytesIO()
        np.save(buf, obj, allow_pickle=False)
        return {"__ndarray_class__": True, "as_npy": buf.getvalue()}
    return obj


def decode(obj):
    if "__ndarray_class__" in obj:
        return np.load(io.BytesIO(obj["as_npy"]), allow_pickle=False)
    if "__ModalityConfig_class__" in obj or "__ModalityConfig__" in obj:
        return obj["as_json"]  # GR00T's client builds a ModalityConfig from it
    return obj


def codec(form):
    """(pack, unpack) of a request / reply in the array form `form`."""
    if form == "npy":
        return (lambda r: msgpack.packb(r, default=encode, use_bin_type=True),
                lambda m: msgpack.unpackb(m, object_hook=decode, raw=False))
    import msgpack_numpy as mnp
    return (lambda r: mnp.packb(r), lambda m: mnp.unpackb(m, object_hook=decode, raw=False))


class Client:
    def __init__(self, host, port, api_token, timeout_ms, form="npy"):
        self.pack, self.unpack = codec(form)
        self.ctx = zmq.Context()
        self.sock = self.ctx.socket(zmq.REQ)
        self.sock.setsockopt(zmq.LINGER, 0)
        self.sock.setsockopt(zmq.RCVTIMEO, timeout_ms)
        self.sock.setsockopt(zmq.SNDTIMEO, timeout_ms)
        self.sock.connect("tcp://%s:%d" % (host, port))
        self.api_token = api_token

    def call(self, endpoint, data=None, timed=None):
        request = {"endpoint": endpoint}
        if data is not None:
            request["data"] = data
        if self.api_token:
            request["api_token"] = self.api_token
        payload = self.pack(request)
        t0 = time.perf_counter()
        self.sock.send(payload)
        message = self.sock.recv()
        if timed is not None:
            timed.append((time.perf_counter() - t0) * 1e3)
        reply = self.unpack(message)
        if isinstance(reply, dict) and "error" in reply:
            raise RuntimeError("Server error: %s" % reply["error"])
        return reply


def summary(name, xs):
    xs = np.sort(np.asarray(xs))
    q = lambda p: xs[min(len(xs) - 1, max(0, int(np.ceil(p / 100 * len(xs))) - 1))]
    return "%-22s p50 %7.3f  p90 %7.3f  p99 %7.3f  max %7.3f ms" % (name, q(50), q(90), q(99), xs[-1])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=5555)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=10, help="requests before the timed ones")
    ap.add_argument("--api-token", default="")
    ap.add_argument("--timeout-ms", type=int, default=15000)
    ap.add_argument("--prompt", default="put the red cube on the plate")
    ap.add_argument("--form", choices=("npy", "msgpack-numpy"), default="npy", help="the arrays' encoding")
    args = ap.parse_args()
    c = Client(args.host, args.port, args.api_token, args.timeout_ms, args.form)
    print("ping:", c.call("ping"))
    mc = c.call("get_modality_config")
    ev = mc["evla"]
    print("modality config:", {k: mc[k]["modality_keys"] for k in ("video", "state", "action", "language")})
    print("evla:", {k: ev[k] for k in ("model", "horizon", "action_dim", "control_hz", "image", "scheduler")})
    h, w = ev["image"]["height"], ev["image"]["width"]
    rng = np.random.default_rng(0)
    sim_start = [0.45, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0, 1.0]  # the simulator's start pose (docs/SIM.md)
    rtt, infer, policy = [], [], []
    for i in range(args.warmup + args.requests):
        video = {k: rng.integers(0, 256, size=(1, 1, h, w, 3), dtype=np.uint8) for k in mc["video"]["modality_keys"]}
        state, at = {}, 0
        for s in ev["state"]:
            v = np.zeros((1, 1, s["dim"]), dtype=np.float32)
            if ev["state_dim"] == 8:
                v[0, 0, :] = sim_start[at:at + s["dim"]]
            state[s["key"]] = v
            at += s["dim"]
        obs = {"video": video, "state": state, "language": {mc["language"]["modality_keys"][0]: [[args.prompt]]}}
        timed = rtt if i >= args.warmup else None
        action, info = c.call("get_action", {"observation": obs, "options": None}, timed)
        if i == 0:
            print("action:", {k: (v.dtype.str, v.shape) for k, v in action.items()}, "info:", sorted(info))
        if i >= args.warmup:
            infer.append(info["server_infer_ms"])
            policy.append(info["policy_infer_ms"])
    print("reset:", c.call("reset", {"options": None}))
    print("%d timed get_action requests" % args.requests)
    print(summary("wire round trip", rtt))
    print(summary("server_infer_ms", infer))
    print(summary("policy_infer_ms", policy))
    print(summary("round trip - server", np.asarray(rtt) - np.asarray(infer)))


if __name__ == "__main__":
    main()
