"""Stand-in for opencv-python (see ../README.md)."""

import numpy as np

CAP_PROP_FRAME_WIDTH, CAP_PROP_FRAME_HEIGHT, CAP_PROP_FPS = 3, 4, 5
COLOR_BGR2RGB = 4
INTER_AREA = 3


class VideoCapture:
    def __init__(self, device):
        self.device = device
        self.props = {}

    def isOpened(self):
        return isinstance(self.device, int) and self.device >= 0

    def set(self, prop, value):
        self.props[prop] = value
        return True

    def read(self):
        h = int(self.props.get(CAP_PROP_FRAME_HEIGHT, 48))
        w = int(self.props.get(CAP_PROP_FRAME_WIDTH, 64))
        frame = np.zeros((h, w, 3), np.uint8)
        frame[..., 0] = 10 * self.device  # blue in BGR
        frame[..., 2] = 200  # red in BGR
        return True, frame

    def release(self):
        pass


def cvtColor(img, code):
    assert code == COLOR_BGR2RGB
    return img[..., ::-1].copy()


def resize(img, dsize, interpolation=None):
    w, h = dsize
    rows = (np.arange(h) * img.shape[0]) // h
    cols = (np.arange(w) * img.shape[1]) // w
    return img[rows][:, cols].copy()
