"""mdqn datasets (SQLite) as pandas DataFrames, frames decoded on demand."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd

from . import _mdqn


class Dataset:
    """A dataset opened read-only through mdqn's own reader (its checksums,
    codecs and schema versions): ``episodes``, ``steps`` and ``judgements``
    as DataFrames, and each step's frames with :meth:`frames`."""

    def __init__(self, path: str):
        self.path = path
        self._data = _mdqn.Data(path)
        self._cache: dict[str, pd.DataFrame] = {}

    def __repr__(self) -> str:
        return f"Dataset({self.path!r})"

    @property
    def episodes(self) -> pd.DataFrame:
        """One row per episode (day): where, what, the reward rule, counts."""
        if "episodes" not in self._cache:
            self._cache["episodes"] = pd.DataFrame(self._data.episodes()).set_index("episode", drop=False)
        return self._cache["episodes"]

    @property
    def steps(self) -> pd.DataFrame:
        """One row per step: action (0…3 and its name), raw and learning
        reward, terminal, times, ε, greedy and the Q-values where recorded."""
        if "steps" not in self._cache:
            self._cache["steps"] = pd.DataFrame(self._data.steps())
        return self._cache["steps"]

    @property
    def judgements(self) -> pd.DataFrame:
        """One row per judge and judged step: the appropriate actions as a
        bit mask (bit i for action i) and letters (W, L, H, S), the note."""
        if "judgements" not in self._cache:
            self._cache["judgements"] = pd.DataFrame(self._data.judgements())
        return self._cache["judgements"]

    def frames(self, episode: int, step: int) -> dict[str, np.ndarray]:
        """A step's frames, decoded: ``gray`` (8×H×W uint8) and ``depth``
        (8×H×W uint16 mm, or uint8 for the original's 8-bit depth), each
        present where recorded."""
        out = {}
        for camera in ("gray", "depth"):
            raw, n, h, w, bits = self._data.frames(int(episode), int(step), camera)
            if n:
                out[camera] = np.frombuffer(raw, dtype=np.uint16 if bits == 16 else np.uint8).reshape(n, h, w)
        return out


def open_dataset(path: str | os.PathLike) -> Dataset:
    """Opens an mdqn dataset (a run's ``dataset.sqlite``) read-only."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a file path, not {type(path).__name__}")
    return Dataset(os.fspath(path))
