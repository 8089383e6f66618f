"""The network's view of camera frames: mdqn_frames' Preprocessor, the
function the learner, `mdqn infer` and evaluation use."""

from __future__ import annotations

import numpy as np

from . import _mdqn


def _camera(frames, name: str, allowed) -> tuple[bytes, int, int, int, int]:
    a = np.asarray(frames)
    if a.dtype not in allowed:
        kinds = " or ".join(np.dtype(t).name for t in allowed)
        raise TypeError(f"{name} frames are {a.dtype}: use {kinds}")
    if a.ndim != 3:
        raise ValueError(f"{name} frames have shape {a.shape}: use (8, height, width)")
    n, h, w = a.shape
    bits = 16 if a.dtype == np.uint16 else 8
    return np.ascontiguousarray(a).tobytes(), n, h, w, bits


def preprocess(gray=None, depth=None, *, depth_near_mm: float | None = None,
               depth_far_mm: float | None = None, dtype=np.float32) -> dict[str, np.ndarray]:
    """The exact 8×198×198 state mdqn's networks see, for each camera given.

    ``gray``: eight uint8 frames (8×H×W); ``depth``: eight uint16 frames in
    millimetres (0 = no reading) or the original's uint8 depth. Each frame is
    scaled to 198×198 as Torch7's ``image.scale(…, 'bilinear')``, depth mapped
    over ``depth_near_mm``…``depth_far_mm`` (default: the experiment's
    ``memory`` section, 400…4500) onto 1…255, and quantised to 8 bits.
    ``dtype=np.float32`` gives the network's input (the bytes / 255);
    ``np.uint8`` the bytes the replay memory holds.
    """
    if gray is None and depth is None:
        raise ValueError("preprocess() needs gray frames, depth frames or both")
    dtype = np.dtype(dtype)
    if dtype not in (np.float32, np.uint8):
        raise TypeError(f"dtype {dtype}: use np.float32 (the network's input) or np.uint8 (the stored state)")
    out = {}
    for name, frames, allowed in (("gray", gray, (np.uint8,)), ("depth", depth, (np.uint16, np.uint8))):
        if frames is None:
            continue
        data, n, h, w, bits = _camera(frames, name, allowed)
        raw, frames_n, side = _mdqn.preprocess(data, n, h, w, bits, depth_near_mm, depth_far_mm, dtype == np.float32)
        out[name] = np.frombuffer(raw, dtype=dtype).reshape(frames_n, side, side)
    return out
