"""Cameras for the real-robot envs: OpenCV devices (USB webcams, what
LeRobot's ``opencv`` cameras are) and Intel RealSense (``pyrealsense2``).
Each gives RGB uint8 frames resized to the policy's image size."""

import numpy as np


def _resize(frame, size):
    import cv2

    h, w = frame.shape[:2]
    side = min(h, w)
    top, left = (h - side) // 2, (w - side) // 2
    square = frame[top : top + side, left : left + side]
    return cv2.resize(square, (size, size), interpolation=cv2.INTER_AREA)


class OpenCVCamera:
    """``device``: an index (``0``) or a path (``/dev/video2``)."""

    def __init__(self, name, device, size, width=640, height=480, fps=30):
        import cv2

        self.name, self.size = name, int(size)
        self.cap = cv2.VideoCapture(device)
        if not self.cap.isOpened():
            raise RuntimeError(f"camera {name!r}: OpenCV could not open device {device!r}")
        self.cap.set(cv2.CAP_PROP_FRAME_WIDTH, width)
        self.cap.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        self.cap.set(cv2.CAP_PROP_FPS, fps)

    def read(self):
        import cv2

        ok, frame = self.cap.read()
        if not ok or frame is None:
            raise RuntimeError(f"camera {self.name!r}: no frame (unplugged or busy?)")
        rgb = cv2.cvtColor(frame, cv2.COLOR_BGR2RGB)
        return np.ascontiguousarray(_resize(rgb, self.size), dtype=np.uint8)

    def close(self):
        self.cap.release()


class RealSenseCamera:
    """``device``: the camera's serial number (a string)."""

    def __init__(self, name, device, size, width=640, height=480, fps=30):
        import pyrealsense2 as rs

        self.name, self.size = name, int(size)
        self.pipeline = rs.pipeline()
        config = rs.config()
        config.enable_device(str(device))
        config.enable_stream(rs.stream.color, width, height, rs.format.rgb8, fps)
        self.pipeline.start(config)

    def read(self):
        frames = self.pipeline.wait_for_frames(1000)
        color = frames.get_color_frame()
        if not color:
            raise RuntimeError(f"camera {self.name!r}: no colour frame")
        return np.ascontiguousarray(_resize(np.asanyarray(color.get_data()), self.size), dtype=np.uint8)

    def close(self):
        self.pipeline.stop()


KINDS = {"opencv": OpenCVCamera, "realsense": RealSenseCamera}


def open_cameras(specs, size):
    """``specs``: ``{name: {"kind": ..., "device": ..., ...}}`` -> cameras."""
    cams = []
    for name, spec in specs.items():
        spec = dict(spec)
        kind = spec.pop("kind", "opencv")
        if kind not in KINDS:
            raise ValueError(f"camera {name!r}: kind must be one of {sorted(KINDS)}, got {kind!r}")
        if "device" not in spec:
            raise ValueError(f"camera {name!r}: needs a device (an OpenCV index/path or a RealSense serial)")
        cams.append(KINDS[kind](name, spec.pop("device"), size, **spec))
    return cams
