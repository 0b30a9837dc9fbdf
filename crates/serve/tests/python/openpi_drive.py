"""Drives `expo-ft serve` with openpi-client, exactly as an openpi robot does.

Usage: python openpi_drive.py PORT; prints one JSON line with what it saw.
"""
import json
import sys

import numpy as np
from openpi_client import websocket_client_policy

port = int(sys.argv[1])
client = websocket_client_policy.WebsocketClientPolicy(host="127.0.0.1", port=port)
meta = client.get_server_metadata()
rng = np.random.default_rng(0)
obs = {
    "observation/image": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
    "observation/wrist_image": rng.integers(0, 255, (16, 16, 3), dtype=np.uint8),
    "observation/state": np.array([0.0, 0.0, 0.1, 0.0, 0.04], dtype=np.float32),
    "prompt": "pick up the cube",
}
out = client.infer(obs)
actions = out["actions"]
bad = dict(obs)
bad["observation/image"] = np.zeros((3, 16, 16), dtype=np.uint8)
try:
    client.infer(bad)
    error = None
except RuntimeError as e:
    error = str(e)
again = client.infer(obs)["actions"]
print(json.dumps({
    "metadata_action_dim": meta["action_dim"],
    "shape": list(actions.shape),
    "dtype": str(actions.dtype),
    "finite": bool(np.isfinite(actions).all()),
    "infer_ms": out["server_timing"]["infer_ms"],
    "error": error,
    "again_shape": list(again.shape),
}))
