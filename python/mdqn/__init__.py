"""mdqn from Python.

- ``mdqn.SocialEnv`` (``gymnasium.make("mdqn/Social-v0")``): the social
  simulator as a Gymnasium environment.
- ``mdqn.preprocess``: the 8×198×198 state mdqn's networks see.
- ``mdqn.load_checkpoint``: a checkpoint's tensors by their PyTorch names,
  and the PyTorch stream network loaded from them.
- ``mdqn.open_dataset``: a dataset's episodes, steps and judgements as
  pandas DataFrames, frames decoded on demand.

Everything is computed by mdqn's Rust crates (the extension ``mdqn._mdqn``).
"""

import gymnasium as _gym

from ._mdqn import VERSION as __version__
from .checkpoint import Checkpoint, load_checkpoint
from .dataset import Dataset, open_dataset
from .env import ACTIONS, SocialEnv
from .preprocess import preprocess

__all__ = ["ACTIONS", "Checkpoint", "Dataset", "SocialEnv", "load_checkpoint", "open_dataset", "preprocess"]

if "mdqn/Social-v0" not in _gym.registry:
    _gym.register(id="mdqn/Social-v0", entry_point="mdqn.env:SocialEnv", nondeterministic=False)
