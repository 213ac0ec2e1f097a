"""A minimal msgpack encoder (standard library only) for the serve fuzz inputs: the subset
openpi's Python client writes (maps, str, bin, arrays, ints, floats, booleans, nil), plus raw()
for hand-made bytes. Arrays as msgpack-numpy maps with bytes keys, as openpi_client does."""
import struct


class Raw(bytes):
    """Bytes written as they are (a hand-made or broken value)."""


def pack(v):
    if isinstance(v, Raw):
        return bytes(v)
    if v is None:
        return b"\xc0"
    if v is True:
        return b"\xc3"
    if v is False:
        return b"\xc2"
    if isinstance(v, int):
        if 0 <= v < 128:
            return bytes([v])
        if -32 <= v < 0:
            return struct.pack("b", v)
        if v >= 0:
            return b"\xcf" + struct.pack(">Q", v)
        return b"\xd3" + struct.pack(">q", v)
    if isinstance(v, float):
        return b"\xcb" + struct.pack(">d", v)
    if isinstance(v, str):
        b = v.encode()
        if len(b) < 32:
            return bytes([0xA0 | len(b)]) + b
        return b"\xdb" + struct.pack(">I", len(b)) + b
    if isinstance(v, bytes):
        return b"\xc6" + struct.pack(">I", len(v)) + v
    if isinstance(v, (list, tuple)):
        return b"\xdd" + struct.pack(">I", len(v)) + b"".join(pack(x) for x in v)
    if isinstance(v, dict):
        return b"\xdf" + struct.pack(">I", len(v)) + b"".join(pack(k) + pack(x) for k, x in v.items())
    raise TypeError(type(v))


def ndarray(dtype, shape, data):
    return {b"__ndarray__": True, b"data": data, b"dtype": dtype, b"shape": list(shape)}


def f32(*v):
    return struct.pack("<%df" % len(v), *v)


def f64(*v):
    return struct.pack("<%dd" % len(v), *v)


# The fuzz harness's model (tests/fuzz/harness.h serve): two cameras of 4 x 6 pixels, state 8.
H, W = 4, 6
STATE = (0.45, 0.0, 0.2, 0.0, 0.0, 0.0, 1.0, 1.0)


def observation(**over):
    obs = {"observation/image": ndarray("|u1", (H, W, 3), bytes(range(H * W * 3))),
           "observation/wrist_image": ndarray("|u1", (H, W, 3), bytes(H * W * 3)),
           "observation/state": ndarray("<f4", (8,), f32(*STATE)),
           "prompt": "put the red cube on the plate"}
    for k, v in over.items():
        k = k.replace("__", "/")
        if v is None:
            obs.pop(k, None)
        else:
            obs[k] = v
    return obs


# GR00T requests (evla serve --protocol gr00t; tests/fuzz/harness.h serve_gr00t): arrays as
# {"__ndarray_class__": True, "as_npy": <a .npy file>}, with str keys as GR00T's MsgSerializer writes them.
def npy(descr, shape, data, fortran=False):
    dims = ", ".join(str(d) for d in shape) + ("," if len(shape) == 1 else "")
    h = "{'descr': '%s', 'fortran_order': %s, 'shape': (%s), }" % (descr, "True" if fortran else "False", dims)
    h += " " * ((64 - (10 + len(h) + 1) % 64) % 64) + "\n"
    return b"\x93NUMPY\x01\x00" + struct.pack("<H", len(h)) + h.encode() + data


def gr00t_array(descr, shape, data, fortran=False):
    return {"__ndarray_class__": True, "as_npy": npy(descr, shape, data, fortran)}


def gr00t_observation(frames=1, **over):
    obs = {"video": {"front": gr00t_array("|u1", (1, frames, H, W, 3), bytes(range(H * W * 3)) * frames),
                     "wrist": gr00t_array("|u1", (1, frames, H, W, 3), bytes(frames * H * W * 3))},
           "state": {"eef": gr00t_array("<f4", (1, frames, 6), f32(*STATE[:6]) * frames),
                     "gripper": gr00t_array("<f4", (1, frames, 2), f32(*STATE[6:]) * frames)},
           "language": {"annotation.human.task_description": [["put the red cube on the plate"]]}}
    for k, v in over.items():
        modality, key = k.split("__", 1)
        if v is None:
            obs[modality].pop(key, None)
        else:
            obs[modality][key] = v
    return obs


def gr00t_request(endpoint="get_action", observation=None, **extra):
    r = {"endpoint": endpoint}
    if endpoint == "get_action":
        r["data"] = {"observation": observation if observation is not None else gr00t_observation(), "options": None}
    r.update(extra)
    return r
