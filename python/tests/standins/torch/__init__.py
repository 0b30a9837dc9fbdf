"""Stand-in for torch (see ../README.md): tensors are numpy arrays."""

import numpy as np

float32 = np.float32


def tensor(x, dtype=None):
    return np.asarray(x, dtype=dtype or np.float32)
