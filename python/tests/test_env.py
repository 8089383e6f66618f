"""`mdqn.SocialEnv` against Gymnasium's checker and the real `mdqn` binary."""

import json
import pathlib
import tomllib
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from PIL import Image

import mdqn

ROOT = pathlib.Path(__file__).resolve().parents[2]


def paper_reward(raw, action):
    """The experiment's rule, read here from paper.toml itself."""
    r = tomllib.loads((ROOT / "crates/learn/config/paper.toml").read_text())["reward"]
    signal = r["success"] if raw > r["threshold"] else r["penalty"] if raw < 0 else 0.0
    cost = [0.0, r["cost_look"], r["cost_wave"], r["cost_handshake"]][action]
    return (signal - cost) * r.get("scale", 1.0)


def read_png(path):
    im = Image.open(path)
    a = np.array(im)
    return a.astype(np.uint16) if im.mode.startswith("I") else a


def rendered_state(out, step):
    gray = np.stack([read_png(out / f"image_{step}_{i}.png") for i in range(1, 9)])
    depth = np.stack([read_png(out / f"depth_{step}_{i}.png") for i in range(1, 9)])
    return gray, depth


def test_gymnasium_env_checker_passes_without_warnings():
    env = gym.make("mdqn/Social-v0", steps=12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)
    env.close()


def test_spaces_and_a_step_are_what_the_docs_say():
    env = mdqn.SocialEnv(seed=3, steps=3)
    assert env.action_space == gym.spaces.Discrete(4)
    assert mdqn.ACTIONS == ("wait", "look", "wave", "handshake")
    obs, info = env.reset()
    assert obs["gray"].shape == (8, 240, 320) and obs["gray"].dtype == np.uint8
    assert obs["depth"].shape == (8, 240, 320) and obs["depth"].dtype == np.uint16
    assert obs in env.observation_space
    assert (obs["depth"] == 0).any() and (obs["depth"] > 400).any()
    assert info["place"] in ("cafeteria", "reception", "common-room")
    ends = []
    for a in (0, 1, 2):
        obs, reward, terminated, truncated, info = env.step(a)
        assert set(info["appropriate"]) <= set(mdqn.ACTIONS) and info["appropriate"]
        assert info["letters"] == "".join("WLHS"[i] for i in range(4) if info["appropriate_mask"][i])
        assert isinstance(info["reason"], str) and info["reason"]
        assert reward == paper_reward(info["raw_reward"], a)
        ends.append((terminated, truncated))
    # The day ends after `steps`, terminal as the experiment says.
    assert ends == [(False, False), (False, False), (True, False)]
    # reset() without a seed is the next day; with one, the first again.
    first = env.reset(seed=3)[0]["gray"]
    assert not np.array_equal(env.reset()[0]["gray"], first)
    assert np.array_equal(env.reset(seed=3)[0]["gray"], first)


@pytest.mark.parametrize("scenario, seed, steps", [("day", 5, 4), ("standing-in-front", 2, None)])
def test_same_seed_and_actions_give_the_frames_and_rewards_of_sim_render(tmp_path, run_mdqn, scenario, seed, steps):
    out = tmp_path / "render"
    args = ["sim", "render", "--scenario", scenario, "--seed", seed, "--out", out]
    if steps:
        args += ["--steps", steps]
    run_mdqn(*args)
    truth = json.loads((out / "truth.json").read_text())
    env = mdqn.SocialEnv(scenario=scenario, seed=seed, steps=steps or 2000)
    obs, info = env.reset()
    assert info["place"] == truth["place"]
    rewarded = 0
    for rec in truth["steps"]:
        if rec["action_before"] is not None:
            a = mdqn.ACTIONS.index(rec["action_before"])
            if scenario != "day":
                assert info["scripted_action"] == a
            obs, reward, terminated, truncated, info = env.step(a)
            assert info["raw_reward"] == rec["raw_reward"]
            assert reward == paper_reward(rec["raw_reward"], a)
            rewarded += reward != 0
        gray, depth = rendered_state(out, rec["step"])
        assert np.array_equal(obs["gray"], gray), f"grey frames of step {rec['step']}"
        assert np.array_equal(obs["depth"], depth), f"depth frames of step {rec['step']}"
        assert list(info["appropriate"]) == rec["appropriate"]
        assert info["reason"] == rec["reason"]
    assert len(truth["steps"]) >= 4
    if scenario == "standing-in-front":
        # Its script offers a handshake: a reward other than 0 was compared.
        assert rewarded >= 1


def test_render_is_the_last_grey_frame_beside_false_coloured_depth():
    env = gym.make("mdqn/Social-v0", render_mode="rgb_array", scenario="photo", seed=1)
    obs, _ = env.reset()
    img = env.render()
    assert img.shape == (240, 640, 3) and img.dtype == np.uint8
    g = obs["gray"][-1]
    assert all(np.array_equal(img[:, :320, c], g) for c in range(3))
    none = obs["depth"][-1] == 0
    assert none.any() and (img[:, 320:][none] == 0).all()
    assert (img[:, 320:][~none].sum(axis=1) > 0).all()


def test_q_values_through_the_pytorch_helper_equal_mdqn_infer(tmp_path, run_mdqn, torch):
    ckpt = tmp_path / "m.safetensors"
    run_mdqn("init", "--seed", 11, "--out", ckpt)
    out = tmp_path / "render"
    run_mdqn("sim", "render", "--scenario", "day", "--seed", 4, "--steps", 2, "--out", out)
    theirs = json.loads(run_mdqn("infer", "--untrained", "--json", "--checkpoint", ckpt, "--state", out, "--step", 2))

    c = mdqn.load_checkpoint(ckpt)
    assert c["gray.conv1.weight"].shape == (16, 8, 9, 9) and c["depth.fc2.bias"].shape == (4,)
    assert c.preprocessing["depth_near_mm"] == 400 and c.preprocessing["depth_far_mm"] == 4500
    env = mdqn.SocialEnv(seed=4, steps=2)
    env.reset()
    env.step(0)
    obs, *_ = env.step(1)
    x = c.preprocess(**obs)
    assert x["gray"].shape == (8, 198, 198) and x["gray"].dtype == np.float32
    with torch.no_grad():
        for stream in ("gray", "depth"):
            ours = c.module(stream)(torch.from_numpy(x[stream].copy())[None])[0].numpy()
            np.testing.assert_allclose(ours, theirs[stream], rtol=0, atol=1e-4, err_msg=stream)


def test_preprocess_bytes_are_the_inputs_divided_by_255():
    env = mdqn.SocialEnv(seed=8, steps=2)
    obs, _ = env.reset()
    b = mdqn.preprocess(**obs, dtype=np.uint8)
    f = mdqn.preprocess(**obs)
    for cam in ("gray", "depth"):
        assert b[cam].dtype == np.uint8 and b[cam].shape == (8, 198, 198)
        assert np.array_equal(f[cam], b[cam].astype(np.float32) / np.float32(255))
    # Depth over another range is another state; 0 (no reading) stays 0.
    near = mdqn.preprocess(depth=obs["depth"], depth_near_mm=1000, depth_far_mm=2000, dtype=np.uint8)["depth"]
    assert not np.array_equal(near, b["depth"])
    assert set(mdqn.preprocess(gray=obs["gray"])) == {"gray"}
