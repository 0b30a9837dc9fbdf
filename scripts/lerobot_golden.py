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

`make-videos` writes OUT_DIR/videos-av1 and OUT_DIR/videos-h264 (cameras
as `video` features: MP4 files that LeRobot encodes with PyAV, libsvtav1 by
default and h264 on request) with 2 episodes of 6 and 5 frames at 10 fps,
two 64x64 cameras with smooth, frame-dependent content, and
OUT_DIR/videos-expect/: every frame given to the writer
(`given/ep{E}-t{T}-{camera}.png`, lossless), every frame as LeRobot's own
loader decodes it back (`av1/...`, `h264/...`), and `values.json` with
state, action, reward, done and task per frame.

`to-videos SRC OUT [VCODEC]` copies a dataset whose cameras are `image`
features (e.g. an `expo-ft export-lerobot`) into one whose cameras are
`video` features, through LeRobot's own writer (VCODEC: libsvtav1, its
default, or h264): the input of the video import's speed measurement
(docs/lerobot.md).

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


VIDEO_SIZE = 64


def video_frame(episode, t):
    """Smooth camera frames (chroma is subsampled and the codecs are lossy,
    so fine detail would not survive); every frame differs from its
    neighbours by far more than the codecs' error."""
    n = VIDEO_SIZE
    y, x = np.mgrid[0:n, 0:n].astype(np.float32)
    side = np.zeros((n, n, 3), dtype=np.uint8)
    side[..., 0] = np.uint8(30 + 25 * t + 60 * episode)
    side[..., 1] = np.uint8(40 + 2 * x)
    side[..., 2] = np.uint8(200 - 2 * y)
    wrist = np.full((n, n, 3), np.uint8(20 + 30 * t + 15 * episode), dtype=np.uint8)
    band = (y >= 8 * t) & (y < 8 * t + 16)
    wrist[band] = np.array([220, 220, 60], dtype=np.uint8)
    return side, wrist


def make_videos(out):
    from PIL import Image
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out = Path(out)
    n = VIDEO_SIZE
    features = {
        "observation.images.side": {"dtype": "video", "shape": (n, n, 3), "names": ["height", "width", "channels"]},
        "observation.images.wrist": {"dtype": "video", "shape": (n, n, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (3,), "names": ["x", "y", "z"]},
        "action": {"dtype": "float32", "shape": (2,), "names": ["vx", "grip"]},
        "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
        "next.done": {"dtype": "bool", "shape": (1,), "names": None},
    }
    expect = out / "videos-expect"
    (expect / "given").mkdir(parents=True, exist_ok=True)
    values = {"episodes": []}
    for codec, vcodec in [("av1", "libsvtav1"), ("h264", "h264")]:
        ds = LeRobotDataset.create(
            repo_id=f"expo-ft/golden-videos-{codec}",
            fps=10,
            features=features,
            root=out / f"videos-{codec}",
            robot_type="sim",
            use_videos=True,
            vcodec=vcodec,
        )
        values["episodes"] = []
        for episode, length in enumerate([6, 5]):
            frames = []
            for t in range(length):
                state, action, _, _ = frame_values(episode, t)
                side, wrist = video_frame(episode, t)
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
                for cam, img in [("side", side), ("wrist", wrist)]:
                    Image.fromarray(img).save(expect / "given" / f"ep{episode}-t{t}-{cam}.png")
                frames.append({"state": state.tolist(), "action": action.tolist(), "reward": reward, "done": last})
            ds.save_episode()
            values["episodes"].append(frames)
        ds.finalize()
        # What LeRobot's own loader decodes from the files it wrote.
        # (pyav: LeRobot's other backend; torchcodec needs FFmpeg libraries of its own build.)
        back = LeRobotDataset(repo_id=f"expo-ft/golden-videos-{codec}", root=out / f"videos-{codec}", video_backend="pyav")
        (expect / codec).mkdir(parents=True, exist_ok=True)
        for i in range(back.num_frames):
            item = back[i]
            e, t = int(item["episode_index"]), int(item["frame_index"])
            for cam in ["side", "wrist"]:
                img = (item[f"observation.images.{cam}"].numpy() * 255.0).round().clip(0, 255).astype(np.uint8)
                Image.fromarray(np.transpose(img, (1, 2, 0))).save(expect / codec / f"ep{e}-t{t}-{cam}.png")
        print(f"wrote {out / f'videos-{codec}'} ({back.num_frames} frames; LeRobot's video backend: {back.video_backend})")
    (expect / "values.json").write_text(json.dumps(values))


def to_videos(src, out, vcodec="libsvtav1"):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    ds = LeRobotDataset(repo_id="expo-ft/source", root=src)
    skip = {"timestamp", "frame_index", "episode_index", "index", "task_index"}
    features = {}
    for k, f in ds.meta.features.items():
        if k in skip:
            continue
        f = dict(f)
        if f["dtype"] == "image":
            f["dtype"] = "video"
        f.pop("info", None)
        features[k] = f
    new = LeRobotDataset.create(
        repo_id="expo-ft/videos", fps=int(round(ds.fps)), features=features, root=out,
        robot_type=ds.meta.robot_type, use_videos=True, vcodec=vcodec,
    )
    for e in range(ds.num_episodes):
        lo = int(ds.meta.episodes["dataset_from_index"][e])
        hi = int(ds.meta.episodes["dataset_to_index"][e])
        for i in range(lo, hi):
            item = ds[i]
            frame = {"task": item["task"]}
            for k, f in features.items():
                v = item[k].numpy()
                if f["dtype"] == "video":
                    v = (np.transpose(v, (1, 2, 0)) * 255.0).round().astype(np.uint8)
                frame[k] = v.reshape(f["shape"]) if f["dtype"] != "video" else v
            new.add_frame(frame)
        new.save_episode()
    new.finalize()
    print(f"wrote {out}: {new.num_episodes} episodes, {new.num_frames} frames, {vcodec}")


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
    elif len(sys.argv) >= 3 and sys.argv[1] == "make-videos":
        make_videos(sys.argv[2])
    elif len(sys.argv) >= 4 and sys.argv[1] == "to-videos":
        to_videos(*sys.argv[2:5])
    elif len(sys.argv) >= 4 and sys.argv[1] == "check":
        check(sys.argv[2], sys.argv[3])
    else:
        sys.exit(__doc__)
