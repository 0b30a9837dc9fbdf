#!/usr/bin/env python3
"""Runs one gymnasium environment for a Rust parent (crate expo-gym).

The parent starts `python expo_gym_bridge.py` and talks over this process's
stdin/stdout; docs/gym-bridge.md has the protocol. Each message, either way:

    u32 little-endian length of the JSON header | JSON header | blobs

The header's "blobs" list names each blob with its dtype ("uint8" or
"float32", little-endian) and shape; the blobs follow in that order, raw. So
images cross as HxWx3 bytes and float arrays as raw f32, never as JSON
numbers (a 128x128 image as JSON is ten times larger and slow to parse).

Requests: make, reset, step, bench, close. Every request gets exactly one
reply, with the request's "id": spec, observation, step, bench, closed, or
error {message, traceback}. A bad request or an exception in the env is an
error reply, never a crash: the parent decides what to do.

stdout belongs to the protocol alone. Before anything else is imported the
protocol takes private copies of fds 0 and 1, and fd 1 is pointed at stderr,
so a print() in env code, or a C library writing to stdout, lands in the
parent's stderr log instead of corrupting a frame.

Only the standard library is imported at start-up; numpy and gymnasium are
imported by "make", so a missing install comes back as an error reply that
says so instead of as a dead child.
"""

import importlib
import json
import logging
import math
import os
import struct
import sys
import time
import traceback

PROTOCOL_VERSION = 1
# A header larger than this is a broken stream, not a message.
MAX_HEADER_BYTES = 1 << 20
MAX_BLOB_BYTES = 1 << 30
DTYPES = {"uint8": 1, "float32": 4}

log = logging.getLogger("expo_gym_bridge")


class RequestError(Exception):
    """A request the bridge cannot serve; the message goes back as is."""


class StreamError(Exception):
    """The byte stream from the parent is no longer framed; nothing can follow."""


# ---------------------------------------------------------------- framing


def take_stdio():
    """Returns private (input, output) protocol streams and sends fd 1 to stderr."""
    proto_in = os.fdopen(os.dup(0), "rb", buffering=0)
    proto_out = os.fdopen(os.dup(1), "wb", buffering=1 << 16)
    devnull = os.open(os.devnull, os.O_RDONLY)
    os.dup2(devnull, 0)
    os.close(devnull)
    os.dup2(2, 1)
    sys.stdin = open(os.devnull)
    sys.stdout = sys.stderr
    return proto_in, proto_out


def read_exact(stream, n):
    chunks = []
    while n > 0:
        chunk = stream.read(n)
        if not chunk:
            return None
        chunks.append(chunk)
        n -= len(chunk)
    return b"".join(chunks)


def blob_nbytes(meta):
    dtype = meta.get("dtype")
    shape = meta.get("shape")
    if dtype not in DTYPES:
        raise StreamError(f"blob {meta.get('name')!r}: dtype {dtype!r}, expected one of {sorted(DTYPES)}")
    if not isinstance(shape, list) or not all(isinstance(s, int) and s >= 0 for s in shape):
        raise StreamError(f"blob {meta.get('name')!r}: shape {shape!r}, expected a list of sizes")
    return math.prod(shape) * DTYPES[dtype]


def read_message(stream):
    """One (header, {name: (meta, bytes)}) message, or None at a clean end of input."""
    prefix = read_exact(stream, 4)
    if prefix is None:
        return None
    (length,) = struct.unpack("<I", prefix)
    if length > MAX_HEADER_BYTES:
        raise StreamError(f"header of {length} bytes, expected at most {MAX_HEADER_BYTES}")
    raw = read_exact(stream, length)
    if raw is None:
        raise StreamError("input ended inside a header")
    try:
        header = json.loads(raw)
    except ValueError as e:
        raise StreamError(f"header is not JSON: {e}") from None
    if not isinstance(header, dict):
        raise StreamError(f"header is {type(header).__name__}, expected a JSON object")
    metas = header.get("blobs", [])
    if not isinstance(metas, list) or not all(isinstance(m, dict) for m in metas):
        raise StreamError("header 'blobs' must be a list of objects")
    sizes = [blob_nbytes(m) for m in metas]
    if sum(sizes) > MAX_BLOB_BYTES:
        raise StreamError(f"blobs of {sum(sizes)} bytes, expected at most {MAX_BLOB_BYTES}")
    blobs = {}
    for meta, size in zip(metas, sizes):
        data = read_exact(stream, size)
        if data is None:
            raise StreamError("input ended inside a blob")
        blobs[str(meta.get("name"))] = (meta, data)
    return header, blobs


def encode_header(header, blobs):
    """The framed header for `header` plus the list of (name, dtype, shape, bytes) blobs."""
    header = dict(header)
    header["blobs"] = [{"name": n, "dtype": d, "shape": list(s)} for n, d, s, _ in blobs]
    raw = json.dumps(header, allow_nan=False).encode()
    return struct.pack("<I", len(raw)) + raw


def write_frame(stream, framed_header, blobs):
    stream.write(framed_header)
    for _, _, _, data in blobs:
        stream.write(data)
    stream.flush()


# ---------------------------------------------------------------- spaces and values


def flatten_space(space, path=()):
    """[(key, path, wire dtype, shape)] for every array leaf of an observation space.

    The key is the path joined with "/" (`pixels/front`); a space that is not a
    Dict or Tuple is one leaf named `observation`.
    """
    from gymnasium import spaces

    if isinstance(space, spaces.Dict):
        return [leaf for k, sub in space.spaces.items() for leaf in flatten_space(sub, path + (k,))]
    if isinstance(space, spaces.Tuple):
        return [leaf for i, sub in enumerate(space.spaces) for leaf in flatten_space(sub, path + (i,))]
    key = "/".join(str(p) for p in path) or "observation"
    if isinstance(space, (spaces.Box, spaces.Discrete, spaces.MultiBinary, spaces.MultiDiscrete)):
        dtype = "uint8" if space.dtype == "uint8" else "float32"
        return [(key, path, dtype, tuple(int(s) for s in space.shape))]
    raise RequestError(f"observation {key!r} is a {type(space).__name__} space; the bridge carries Box, "
                       "Discrete, MultiBinary and MultiDiscrete leaves inside Dict and Tuple spaces")


def encode_observation(obs, leaves):
    import numpy as np

    blobs = []
    for key, path, dtype, shape in leaves:
        value = obs
        try:
            for part in path:
                value = value[part]
        except (KeyError, IndexError, TypeError):
            raise RequestError(f"observation has no {key!r}, which its space declares") from None
        array = np.ascontiguousarray(value, dtype="<f4" if dtype == "float32" else np.uint8)
        if array.shape != shape:
            raise RequestError(f"observation {key!r} has shape {array.shape}, its space says {shape}")
        blobs.append((key, dtype, shape, array.tobytes()))
    return blobs


def scalar_info(info):
    """The info entries a JSON header can carry: bools, finite numbers (NaN/Inf -> null), strings."""
    import numpy as np

    out = {}
    for key, value in info.items():
        if isinstance(value, np.ndarray) and value.size == 1:
            value = value.reshape(()).item()
        elif isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, bool) or isinstance(value, str):
            out[str(key)] = value
        elif isinstance(value, (int, float)):
            out[str(key)] = value if math.isfinite(value) else None
    return out


def resolve_targets(value):
    """Builds `{"_target_": "module:attr", ...kwargs}` values (Hydra's convention) into objects.

    gymnasium kwargs are sometimes Python objects (gym-hil's render_spec is a
    dataclass); JSON cannot carry them, so a table names the callable instead.
    """
    if isinstance(value, list):
        return [resolve_targets(v) for v in value]
    if not isinstance(value, dict):
        return value
    args = {k: resolve_targets(v) for k, v in value.items() if k != "_target_"}
    if "_target_" not in value:
        return args
    return load_callable(value["_target_"], "_target_")(**args)


def is_count(value):
    """A non-negative int that is not a bool (JSON true would pass isinstance(int))."""
    return isinstance(value, int) and not isinstance(value, bool) and value >= 0


def load_callable(spec, what):
    module, _, attr = str(spec).partition(":")
    if not module or not attr:
        raise RequestError(f"{what} {spec!r}: expected 'module:callable'")
    target = importlib.import_module(module)
    for part in attr.split("."):
        target = getattr(target, part)
    if not callable(target):
        raise RequestError(f"{what} {spec!r} is not callable")
    return target


# ---------------------------------------------------------------- the env


class Bridge:
    def __init__(self):
        self.env = None
        self.leaves = []
        self.success_key = "is_success"

    def handle(self, header, blobs):
        kind = header.get("type")
        handler = getattr(self, f"on_{kind}", None) if isinstance(kind, str) else None
        if handler is None:
            raise RequestError(f"unknown request type {kind!r}, expected make, reset, step, bench or close")
        if kind not in ("make", "close") and self.env is None:
            raise RequestError(f"{kind} before make: send make first")
        return handler(header, blobs)

    def on_make(self, header, _blobs):
        if self.env is not None:
            raise RequestError("make sent twice: one bridge process runs one env")
        if header.get("protocol") != PROTOCOL_VERSION:
            raise RequestError(f"protocol {header.get('protocol')!r}, this bridge speaks {PROTOCOL_VERSION}")
        env_id = header.get("env_id")
        if not isinstance(env_id, str) or not env_id:
            raise RequestError("make needs a non-empty string env_id")
        try:
            import gymnasium as gym
            import numpy as np
        except ImportError as e:
            raise RequestError(f"cannot import gymnasium/numpy ({e}); sys.path = {sys.path}") from None
        imports = header.get("imports", [])
        wrappers = header.get("wrappers", [])
        kwargs = header.get("kwargs", {})
        if not all(isinstance(v, list) and all(isinstance(x, str) for x in v) for v in (imports, wrappers)):
            raise RequestError("make: imports and wrappers must be lists of strings")
        if not isinstance(kwargs, dict):
            raise RequestError(f"make: kwargs must be an object, got {type(kwargs).__name__}")
        for module in imports:
            importlib.import_module(module)
        try:
            env = gym.make(env_id, **resolve_targets(kwargs))
        except gym.error.Error as e:
            raise RequestError(f"gym.make({env_id!r}) failed: {type(e).__name__}: {e}") from None
        try:
            for wrapper in wrappers:
                env = load_callable(wrapper, "wrapper")(env)
            self.leaves = flatten_space(env.observation_space)
            if not isinstance(env.action_space, gym.spaces.Box):
                raise RequestError(f"action space is {env.action_space}, the bridge needs a Box")
        except BaseException:
            env.close()
            raise
        self.success_key = str(header.get("success_key", "is_success"))
        space = env.action_space
        self.env = env
        low = np.ascontiguousarray(space.low, dtype="<f4").reshape(-1)
        high = np.ascontiguousarray(space.high, dtype="<f4").reshape(-1)
        fps = env.metadata.get("render_fps")
        reply = {
            "type": "spec",
            "protocol": PROTOCOL_VERSION,
            "observation": [{"name": k, "dtype": d, "shape": list(s)} for k, _, d, s in self.leaves],
            "action_shape": list(space.shape),
            "render_fps": float(fps) if isinstance(fps, (int, float)) and math.isfinite(fps) else None,
            "max_episode_steps": getattr(env.spec, "max_episode_steps", None),
        }
        dim = (low.size,)
        return reply, [("action_low", "float32", dim, low.tobytes()), ("action_high", "float32", dim, high.tobytes())]

    def on_reset(self, header, _blobs):
        seed = header.get("seed")
        if not is_count(seed):
            raise RequestError(f"reset seed {seed!r}, expected a non-negative integer")
        obs, info = self.env.reset(seed=seed)
        return {"type": "observation", "info": scalar_info(info)}, encode_observation(obs, self.leaves)

    def on_step(self, header, blobs):
        import numpy as np

        if "action" not in blobs or blobs["action"][0].get("dtype") != "float32":
            raise RequestError("step needs a float32 blob named 'action'")
        space = self.env.action_space
        action = np.frombuffer(blobs["action"][1], dtype="<f4")
        if action.size != math.prod(space.shape):
            raise RequestError(f"action has {action.size} values, the action space {space.shape} needs "
                               f"{math.prod(space.shape)}")
        action = action.reshape(space.shape).astype(space.dtype)
        obs, reward, terminated, truncated, info = self.env.step(action)
        reward = float(reward)
        if not math.isfinite(reward):
            raise RequestError(f"the env returned reward {reward}, expected a finite number")
        reply = {
            "type": "step",
            "reward": reward,
            "terminated": bool(terminated),
            "truncated": bool(truncated),
            "success": self.success(info),
            "info": scalar_info(info),
        }
        return reply, encode_observation(obs, self.leaves)

    def success(self, info):
        value = info.get(self.success_key, False)
        try:
            return bool(value.item() if hasattr(value, "item") else value)
        except (TypeError, ValueError):
            raise RequestError(f"info[{self.success_key!r}] = {value!r}, expected a bool") from None

    def on_bench(self, header, _blobs):
        """Steps the env in this process with seeded random actions, timing only the loop."""
        steps, seed = header.get("steps"), header.get("seed", 0)
        if not is_count(steps) or steps == 0 or not is_count(seed):
            raise RequestError(f"bench steps {steps!r} and seed {seed!r}: expected positive and non-negative ints")
        env = self.env
        env.reset(seed=seed)
        env.action_space.seed(seed)
        resets = 0
        start = time.perf_counter()
        for _ in range(steps):
            _, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                env.reset()
                resets += 1
        seconds = time.perf_counter() - start
        return {"type": "bench", "steps": steps, "seconds": seconds, "resets": resets}, []

    def on_close(self, _header, _blobs):
        if self.env is not None:
            self.env.close()
            self.env = None
        return {"type": "closed"}, []


def error_reply(request_id, kind, message, tb):
    return {"type": "error", "id": request_id, "request": kind, "message": message, "traceback": tb}


def serve(proto_in, proto_out, bridge):
    """Answers requests until close or the end of input; returns the exit code."""
    while True:
        try:
            message = read_message(proto_in)
        except StreamError as e:
            # The stream cannot be re-synchronised: say why, then stop.
            write_frame(proto_out, encode_header(error_reply(None, None, f"broken request stream: {e}", ""), []), [])
            return 2
        if message is None:
            return 0
        header, blobs = message
        request_id, kind = header.get("id"), header.get("type")
        try:
            reply, reply_blobs = bridge.handle(header, blobs)
            reply["id"] = request_id
            framed = encode_header(reply, reply_blobs)
        except RequestError as e:
            reply, reply_blobs = error_reply(request_id, kind, str(e), ""), []
        except Exception as e:  # noqa: BLE001 - env code can raise anything; the parent decides
            text = f"{type(e).__name__}: {e}"
            reply, reply_blobs = error_reply(request_id, kind, text, traceback.format_exc()), []
            log.error("%s failed: %s", kind, text)
        if reply["type"] == "error":
            framed = encode_header(reply, [])
        write_frame(proto_out, framed, reply_blobs)
        if reply["type"] == "closed":
            return 0


def main():
    proto_in, proto_out = take_stdio()
    # Env libraries' own INFO logs (gym-hil logs every reset) stay quiet; the bridge's do not.
    logging.basicConfig(stream=sys.stderr, level=logging.WARNING, format="%(name)s: %(message)s")
    log.setLevel(logging.INFO)
    bridge = Bridge()
    try:
        return serve(proto_in, proto_out, bridge)
    except BrokenPipeError:
        return 0  # the parent went away; nobody is left to answer
    finally:
        if bridge.env is not None:
            try:
                bridge.env.close()
            except Exception:  # noqa: BLE001 - closing on the way out is best effort
                pass


if __name__ == "__main__":
    code = main()
    # Skip interpreter teardown: the env is closed already, and finalisers
    # that run after their library is torn down (MuJoCo's EGL contexts) only
    # print tracebacks into the parent's log.
    logging.shutdown()
    sys.stderr.flush()
    os._exit(code)
