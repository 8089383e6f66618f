"""mdqn checkpoints (safetensors with PyTorch's names) as numpy arrays, and
the PyTorch stream network of bench/pytorch_reference.py loaded from them."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping

import numpy as np

from . import _mdqn

STREAMS = ("gray", "depth")


class Checkpoint(Mapping):
    """A checkpoint read and checked by mdqn itself (its checksum, every
    tensor's presence and shape): a mapping of PyTorch names
    (``gray.conv1.weight`` [16, 8, 9, 9] … ``depth.fc2.bias`` [4],
    ``target.gray.*``, ``optim.*``) to float32 arrays."""

    def __init__(self, path: str, loaded: dict):
        self.path = path
        self._tensors = {
            name: np.frombuffer(raw, dtype="<f4").reshape(shape)
            for name, (shape, raw) in loaded["tensors"].items()
        }
        self.metadata: dict[str, str] = dict(loaded["metadata"])
        """Every metadata entry of the file."""
        self.preprocessing: dict = json.loads(loaded["preprocessing"])
        """How its states were made (``depth_near_mm``, ``depth_far_mm``, …)."""
        self.streams: dict[str, str] = dict(zip(STREAMS, loaded["streams"]))
        """Where each stream comes from (trained, initialised, imported)."""
        self.assumed: list[str] = list(loaded["assumed"])
        """What was assumed because the file does not record it."""

    def __getitem__(self, name: str) -> np.ndarray:
        return self._tensors[name]

    def __iter__(self):
        return iter(self._tensors)

    def __len__(self) -> int:
        return len(self._tensors)

    def __repr__(self) -> str:
        return f"Checkpoint({self.path!r}, {len(self)} tensors, streams {self.streams})"

    def state_dict(self, stream: str = "gray", target: bool = False) -> dict:
        """One stream's weights for ``Stream.load_state_dict`` (torch tensors)."""
        import torch

        prefix = self._prefix(stream, target)
        return {k[len(prefix):]: torch.from_numpy(v.copy()) for k, v in self._tensors.items() if k.startswith(prefix)}

    def module(self, stream: str = "gray", target: bool = False):
        """The PyTorch stream network (bench/pytorch_reference.py's
        ``Stream``) with this checkpoint's weights, in eval mode."""
        from .pytorch_reference import Stream

        net = Stream()
        net.load_state_dict(self.state_dict(stream, target))
        return net.eval()

    def preprocess(self, gray=None, depth=None, dtype=np.float32):
        """``mdqn.preprocess`` with the depth range this checkpoint records."""
        from .preprocess import preprocess

        return preprocess(gray, depth, depth_near_mm=self.preprocessing["depth_near_mm"],
                          depth_far_mm=self.preprocessing["depth_far_mm"], dtype=dtype)

    @staticmethod
    def _prefix(stream: str, target: bool) -> str:
        if stream not in STREAMS:
            raise ValueError(f"stream {stream!r}: use 'gray' or 'depth'")
        return ("target." if target else "") + stream + "."


def load_checkpoint(path: str | os.PathLike) -> Checkpoint:
    """Reads an mdqn checkpoint (or a plain PyTorch state dict of its names,
    as weights only) as mdqn does: a :class:`Checkpoint`."""
    if not isinstance(path, (str, os.PathLike)):
        raise TypeError(f"path must be a file path, not {type(path).__name__}")
    path = os.fspath(path)
    return Checkpoint(path, _mdqn.load_checkpoint(path))
