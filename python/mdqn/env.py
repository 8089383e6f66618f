"""mdqn's social simulator as a Gymnasium environment."""

from __future__ import annotations

import os
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from . import _mdqn

ACTIONS = tuple(_mdqn.ACTIONS)
"""The robot's actions in the paper's order: wait, look, wave, handshake."""

FRAMES, HEIGHT, WIDTH = _mdqn.FRAMES_PER_STEP, _mdqn.HEIGHT, _mdqn.WIDTH


def _frames(raw: bytearray, dtype, shape) -> np.ndarray:
    # A view of the bytes the simulator drew: no copy, writable.
    return np.frombuffer(raw, dtype=dtype).reshape(shape)


def _path(value, what: str) -> str | None:
    if value is None:
        return None
    if not isinstance(value, (str, os.PathLike)):
        raise TypeError(f"{what} must be a path to a TOML file or None, not {type(value).__name__}")
    path = os.fspath(value)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"{what} file {path!r} does not exist")
    return path


class SocialEnv(gym.Env):
    """The robot among people: mdqn's simulator, one step a decision.

    Actions are ``Discrete(4)`` in the paper's order (0 wait, 1 look, 2 wave,
    3 handshake). An observation is the eight frames the robot's cameras took
    while the action ran: ``gray`` (8×240×320 uint8) and ``depth``
    (8×240×320 uint16, millimetres, 0 = no reading). The reward is the
    experiment's reward rule (``crates/learn/config/paper.toml``, or the file
    ``experiment``) applied to the hand's touch reading. ``info`` holds the
    simulator's ground truth of the new state (``appropriate`` actions,
    ``reason``), the raw touch reading and the simulated time.

    ``scenario`` is ``"day"`` for ordinary days or a name of ``mdqn sim
    list``; ``seed`` chooses the world (``reset(seed=…)`` replaces it), and
    each ``reset()`` without a seed starts the seed's next episode, as
    training's days do. A day ends after ``steps`` steps (a scenario after its
    own length); that end is ``terminated`` where the experiment's
    ``memory.day_end_terminal`` says so (the default), else ``truncated``.
    ``behaviour`` is a behaviour file overriding
    ``crates/sim/config/behaviour.toml``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(
        self,
        scenario: str = "day",
        seed: int = 0,
        steps: int = 2000,
        behaviour: str | os.PathLike | None = None,
        experiment: str | os.PathLike | None = None,
        render_mode: str | None = None,
    ):
        if not isinstance(scenario, str):
            raise TypeError(f"scenario must be a string (a name of `mdqn sim list`, or \"day\"), not {type(scenario).__name__}")
        for name, v in (("seed", seed), ("steps", steps)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
                raise TypeError(f"{name} must be an integer, not {type(v).__name__}")
        if seed < 0 or seed >= 2**64:
            raise ValueError(f"seed = {seed}: use an integer in [0, 2**64)")
        if steps < 1:
            raise ValueError(f"steps = {steps}: an episode needs at least one step")
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode {render_mode!r}: use None or 'rgb_array'")
        self.render_mode = render_mode
        self._args = (scenario, int(seed), int(steps), _path(behaviour, "behaviour"), _path(experiment, "experiment"))
        self._sim = _mdqn.Sim(*self._args)
        self._seed = int(seed)
        self._episode = -1
        self.action_space = spaces.Discrete(len(ACTIONS))
        self.observation_space = spaces.Dict(
            {
                "gray": spaces.Box(0, 255, (FRAMES, HEIGHT, WIDTH), np.uint8),
                "depth": spaces.Box(0, 65535, (FRAMES, HEIGHT, WIDTH), np.uint16),
            }
        )

    @property
    def reward_rule(self) -> str:
        """The reward rule, as a dataset records it."""
        return self._sim.reward_rule()

    def _observation(self, s: dict) -> dict[str, np.ndarray]:
        shape = s["shape"]
        return {"gray": _frames(s["gray"], np.uint8, shape), "depth": _frames(s["depth"], np.uint16, shape)}

    def _info(self, s: dict) -> dict[str, Any]:
        info = {
            "appropriate": tuple(s["appropriate"]),
            "appropriate_mask": np.array([bool(s["appropriate_mask"] >> i & 1) for i in range(len(ACTIONS))]),
            "letters": s["letters"],
            "reason": s["reason"],
            "raw_reward": s.get("raw_reward", 0.0),
            "time": s["time"],
            "episode": self._episode,
        }
        if s["scripted_action"] is not None:
            info["scripted_action"] = s["scripted_action"]
        return info

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            if seed < 0 or seed >= 2**64:
                raise ValueError(f"seed = {seed}: use an integer in [0, 2**64)")
            scenario, _, steps, behaviour, experiment = self._args
            self._sim = _mdqn.Sim(scenario, int(seed), steps, behaviour, experiment)
            self._seed, self._episode = int(seed), -1
        episode = (options or {}).get("episode")
        if episode is not None:
            if isinstance(episode, bool) or not isinstance(episode, (int, np.integer)) or episode < 0:
                raise ValueError(f"options['episode'] = {episode!r}: use an integer >= 0")
            self._episode = int(episode)
        else:
            self._episode += 1
        s = self._sim.reset(self._episode)
        info = self._info(s)
        info.update(self._sim.info())
        return self._observation(s), info

    def step(self, action):
        if not self.action_space.contains(action):
            raise ValueError(f"action {action!r}: use 0 (wait), 1 (look), 2 (wave) or 3 (handshake)")
        s = self._sim.step(int(action))
        end, terminal = s["episode_end"], s["terminal"]
        return self._observation(s), float(s["reward"]), bool(terminal), bool(end and not terminal), self._info(s)

    def render(self):
        """The last frame of the last state: grey beside false-coloured
        depth (near red, far blue, black for no reading), an RGB array of
        240×640×3, or None where ``render_mode`` is None."""
        if self.render_mode is None:
            gym.logger.warn("render() without a render_mode: make the environment with render_mode='rgb_array'")
            return None
        raw, h, w = self._sim.render()
        return _frames(raw, np.uint8, (h, w, 3))
