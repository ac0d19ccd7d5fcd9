"""Box downsampling of the supersampled layout: the seed's "render too large, then shrink".

Each output pixel is the plain mean of its k×k block of subpixels. Better
reconstruction filters come later; this is the reference they are compared to.
A neutral module: workers filter tiles with it, ``render-still`` whole frames.
"""

import numpy as np


def box_downsample(rgba, k: int) -> np.ndarray:
    """Mean of each k×k block of an (H·k, W·k, C) image: float32 (H, W, C).

    The sum runs in float64 so the result is the correctly rounded block mean.
    """
    a = np.asarray(rgba)
    if k < 1 or int(k) != k:
        raise ValueError(f"supersampling factor must be a positive integer, got {k!r}")
    k = int(k)
    hk, wk = a.shape[:2]
    if hk % k or wk % k:
        raise ValueError(f"image {wk}x{hk} is not a whole number of {k}x{k} blocks")
    if k == 1:
        return np.array(a, dtype=np.float32)  # each block is one subpixel: its own mean
    blocks = a.reshape(hk // k, k, wk // k, k, *a.shape[2:])
    # sum's float64 accumulator converts as it goes: no float64 copy of the whole image
    return (blocks.sum(axis=(1, 3), dtype=np.float64) / (k * k)).astype(np.float32)
