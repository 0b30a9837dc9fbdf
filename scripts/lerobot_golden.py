"""LeRobotDataset v3.0 test data made by LeRobot's own writer, and the check
that LeRobot itself loads what `expo-ft export-lerobot` writes.

Run in a throwaway environment (not CI; see crates/lerobot/tests/data/README.md):

    python3 -m venv /tmp/lrenv && /tmp/lrenv/bin/pip install "lerobot==0.4.4"
    /tmp/lrenv/bin/python scripts/lerobot_golden.py make OUT_DIR
    /tmp/lrenv/bin/python scripts/lerobot_golden.py check EXPORTED_DIR EXPECT.json

`make` writes OUT_DIR/images (cameras as `image` features, PNG inside the
parquet files) with 2 episodes of 5 and 4 frames at 10 fps, two 16x16 cameras (expo-ft's smallest),
a 3-d state, a 2-d action, reward and done, and OUT_DIR/images.json with
every value it wrote, so the Rust test can compare what it reads.

`check` loads EXPORTED_DIR with `LeRobotDataset` and compares every frame
with EXPECT.json (written by the Rust test): exits 0 when every state,
action and image agrees, else names the first difference.
"""
import json
import sys
from pathlib import Path

import numpy as np


def frame_values(episode, t):
    """Deterministic values for frame t of an episode."""
    state = np.array([episode + 0.25 * t, -0.5 * t, 1.0 / (t + 1)], dtype=np.float32)
    action = np.array([0.1 * t - episode, 0.75], dtype=np.float32)
    side = np.zeros((16, 16, 3), dtype=np.uint8)
    side[..., 0] = 10 * t
    side[..., 1] = np.arange(16, dtype=np.uint8)[None, :] * 16
    side[..., 2] = 200 - 50 * episode
    wrist = np.full((16, 16, 3), 17 * (t + 3 * episode), dtype=np.uint8)
    wrist[t % 16, :, 1] = 255
    return state, action, side, wrist


def make(out):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    features = {
        "observation.images.side": {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "image", "shape": (16, 16, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "grip"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    ds = LeRobotDataset.create(
        repo_id="expo-ft/golden-images",
        fps=10,
        features=features,
        root=out / "images",
        robot_type="sim",
        use_videos=False,
    )
    written = {"episodes": []}
    for episode, length in enumerate([5, 4]):
        frames = []
        for t in range(length):
            state, action, side, wrist = frame_values(episode, t)
            last = t == length - 1
            reward = 1.0 if (last and episode == 0) else 0.0
            ds.add_frame(
                {
                    "observation.images.side": side,
                    "observation.images.wrist": wrist,
                    "observation.state": state,
                    "action": action,
                    "next.reward": np.array([reward], dtype=np.float32),
                    "next.done": np.array([last], dtype=bool),
                    "task": "pick the cube" if episode == 0 else "lift the cube",
                }
            )
            frames.append(
                {
                    "state": state.tolist(),
                    "action": action.tolist(),
                    "side": side.flatten().tolist(),
                    "wrist": wrist.flatten().tolist(),
                    "reward": reward,
                    "done": last,
                }
            )
        ds.save_episode()
        written["episodes"].append(frames)
    ds.finalize()
    (out / "images.json").write_text(json.dumps(written))
    print(f"wrote {out / 'images'}")


def check(root, expect_path):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    expect = json.loads(Path(expect_path).read_text())
    ds = LeRobotDataset(repo_id="expo-ft/exported", root=root)
    frames = [f for ep in expect["episodes"] for f in ep["frames"]]
    if ds.num_frames != len(frames) or ds.num_episodes != len(expect["episodes"]):
        sys.exit(f"frames/episodes: LeRobot sees {ds.num_frames}/{ds.num_episodes}, expected {len(frames)}/{len(expect['episodes'])}")
    i = 0
    for e, ep in enumerate(expect["episodes"]):
        for t, f in enumerate(ep["frames"]):
            item = ds[i]
            if int(item["episode_index"]) != e or int(item["frame_index"]) != t:
                sys.exit(f"index {i}: episode {int(item['episode_index'])} frame {int(item['frame_index'])}, expected {e} {t}")
            for key, want in [("observation.state", f["state"]), ("action", f["action"])]:
                got = item[key].numpy().astype(np.float32)
                if not np.array_equal(got, np.array(want, dtype=np.float32)):
                    sys.exit(f"index {i} {key}: {got.tolist()} != {want}")
            for cam, want in f["images"].items():
                # LeRobot hands images out as float CHW in [0, 1].
                got = (item[f"observation.images.{cam}"].numpy() * 255.0).round().astype(np.uint8)
                got = np.transpose(got, (1, 2, 0)).flatten()
                if not np.array_equal(got, np.array(want, dtype=np.uint8)):
                    sys.exit(f"index {i} camera {cam}: pixels differ")
            if item["task"] != ep["task"]:
                sys.exit(f"index {i} task: {item['task']!r} != {ep['task']!r}")
            i += 1
    print(json.dumps({"frames": ds.num_frames, "episodes": ds.num_episodes, "fps": ds.fps, "features": sorted(ds.features)}))


if __name__ == "__main__":
    if len(sys.argv) >= 3 and sys.argv[1] == "make":
        make(sys.argv[2])
    elif len(sys.argv) >= 4 and sys.argv[1] == "check":
        check(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
