#!/usr/bin/python3
"""A Python client of `evla serve --protocol openpi`, encoding as openpi_client does.

    /usr/bin/python3 tools/python/serve_client.py --port 8000 [--requests 300] [--model-dir DIR]

Connects, prints the server's metadata, sends --requests observations (synthetic images at the
metadata's size, a state, a prompt; the sim's image and state when --model-dir points at a
model with a recorded io.safetensors is not needed), and prints the wire round trip (send to
receive, measured here) against the server's server_timing.infer_ms and policy_timing.infer_ms:
p50 / p90 / p99 / max in ms. Arrays go as msgpack-numpy maps with bytes keys, as openpi's
msgpack_numpy does; the response's arrays are decoded the same way, so this also checks that
openpi's own decoder can read them. Debian packages: python3-websockets python3-msgpack
python3-numpy (tools/setup.sh --with-python). Never needed to build or test.
"""
import argparse
import asyncio
import time

import msgpack
import numpy as np
import websockets


def encode(obj):
    if isinstance(obj, np.ndarray):
        return {b"__ndarray__": True, b"data": obj.tobytes(), b"dtype": obj.dtype.str, b"shape": obj.shape}
    if isinstance(obj, np.generic):
        return {b"__npgeneric__": True, b"data": obj.item(), b"dtype": obj.dtype.str}
    return obj


def decode(obj):
    if b"__ndarray__" in obj:
        return np.ndarray(buffer=obj[b"data"], dtype=np.dtype(obj[b"dtype"]), shape=obj[b"shape"])
    if b"__npgeneric__" in obj:
        return np.dtype(obj[b"dtype"]).type(obj[b"data"])
    return obj


def pack(obj):
    return msgpack.packb(obj, default=encode, use_bin_type=True)


def unpack(data):
    return msgpack.unpackb(data, object_hook=decode)


def summary(name, xs):
    xs = np.sort(np.asarray(xs))
    q = lambda p: xs[min(len(xs) - 1, max(0, int(np.ceil(p / 100 * len(xs))) - 1))]
    return "%-22s p50 %7.3f  p90 %7.3f  p99 %7.3f  max %7.3f ms" % (name, q(50), q(90), q(99), xs[-1])


async def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, default=8000)
    ap.add_argument("--requests", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=10, help="requests before the timed ones")
    ap.add_argument("--api-key", default="")
    ap.add_argument("--prompt", default="put the red cube on the plate")
    args = ap.parse_args()
    headers = {"Authorization": "Api-Key " + args.api_key} if args.api_key else None
    async with websockets.connect("ws://%s:%d" % (args.host, args.port), compression=None, max_size=None,
                                  extra_headers=headers) as ws:
        meta = unpack(await ws.recv())
        print("metadata:", {k: meta[k] for k in ("model", "horizon", "action_dim", "image", "scheduler")})
        h, w, cams = meta["image"]["height"], meta["image"]["width"], meta["image"]["cameras"]
        keys = meta["mapping"]["cameras"]
        rng = np.random.default_rng(0)
        rtt, infer, policy = [], [], []
        for i in range(args.warmup + args.requests):
            obs = {k: rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8) for k in keys[:cams]}
            state = np.zeros(meta["state_dim"], dtype=np.float32)
            state[:3] = [0.45, 0.0, 0.2]
            state[6] = 1.0
            obs[meta["mapping"]["state"][0]] = state
            obs[meta["mapping"]["prompt"]] = args.prompt
            data = pack(obs)
            t0 = time.perf_counter()
            await ws.send(data)
            reply = await ws.recv()
            t1 = time.perf_counter()
            if isinstance(reply, str):
                raise SystemExit("server error: " + reply)
            r = unpack(reply)
            actions = r[meta["mapping"]["actions"]]
            assert actions.shape == (meta["horizon"], meta["action_dim"]) and actions.dtype == np.float32
            if i >= args.warmup:
                rtt.append((t1 - t0) * 1e3)
                infer.append(r["server_timing"]["infer_ms"])
                policy.append(r["policy_timing"]["infer_ms"])
        print("%d requests, %d bytes each, one client" % (args.requests, len(data)))
        print(summary("wire round trip", rtt))
        print(summary("server infer_ms", infer))
        print(summary("policy infer_ms", policy))
        print(summary("round trip - server", np.asarray(rtt) - np.asarray(infer)))


if __name__ == "__main__":
    asyncio.run(main())
