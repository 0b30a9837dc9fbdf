"""Writes the golden msgpack frames of crates/wire/tests/codec.rs.

Run once, in a throwaway environment with `pip install openpi-client==0.1.2`
(it brings msgpack 1.2.4 and numpy 1.26.4):

    python make_golden.py

The frames are what openpi-client itself packs, so matching them byte for
byte is matching openpi's convention.
"""

import numpy as np
from openpi_client import msgpack_numpy

def image(h, w, k):
    y, x, c = np.meshgrid(np.arange(h), np.arange(w), np.arange(3), indexing="ij")
    return ((y * 7 + x * 3 + c * 50 + k) % 256).astype(np.uint8)

obs = {
    "observation/image": image(16, 16, 0),
    "observation/wrist_image": image(16, 16, 1),
    "observation/state": np.array([0.1, -0.2, 0.3, 1.5, 0.04], dtype=np.float32),
    "prompt": "pick up the cube",
}
with open("openpi_observation.msgpack", "wb") as f:
    f.write(msgpack_numpy.packb(obs))

reply = {
    "actions": np.arange(10, dtype=np.float32).reshape(2, 5) / 8.0,
    "server_timing": {"infer_ms": 1.5},
}
with open("openpi_actions.msgpack", "wb") as f:
    f.write(msgpack_numpy.packb(reply))
