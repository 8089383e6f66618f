"""Bad arguments raise Python exceptions that say what is wrong; none of them
takes the interpreter down."""

import subprocess
import sys

import numpy as np
import pytest

import mdqn


@pytest.mark.parametrize(
    "kwargs, exc, words",
    [
        ({"scenario": "nowhere"}, ValueError, "unknown scenario \"nowhere\"; the catalogue has: standing-in-front"),
        ({"scenario": 3}, TypeError, "scenario must be a string"),
        ({"seed": -1}, ValueError, "seed = -1"),
        ({"seed": 1.5}, TypeError, "seed must be an integer"),
        ({"steps": 0}, ValueError, "steps = 0"),
        ({"behaviour": "/nonexistent/behaviour.toml"}, FileNotFoundError, "/nonexistent/behaviour.toml"),
        ({"experiment": "/nonexistent/paper.toml"}, FileNotFoundError, "/nonexistent/paper.toml"),
        ({"render_mode": "human"}, ValueError, "render_mode 'human'"),
    ],
)
def test_bad_environment_arguments(kwargs, exc, words):
    with pytest.raises(exc, match=None) as e:
        mdqn.SocialEnv(**kwargs)
    assert words in str(e.value)


def test_bad_settings_files_are_named_with_what_is_wrong(tmp_path):
    b = tmp_path / "behaviour.toml"
    b.write_text("[arrivals]\nrate_per_minute = 2\n")
    with pytest.raises(ValueError) as e:
        mdqn.SocialEnv(behaviour=b)
    assert str(b) in str(e.value) and "rate_per_minute" in str(e.value)
    x = tmp_path / "experiment.toml"
    x.write_text("[reward]\ncost_look = -1\n")
    with pytest.raises(ValueError) as e:
        mdqn.SocialEnv(experiment=x)
    assert str(x) in str(e.value) and "reward.cost_look = -1" in str(e.value)


def test_bad_actions_and_calls_out_of_order():
    env = mdqn.SocialEnv(steps=2)
    with pytest.raises(RuntimeError, match=r"step\(\) before reset\(\)"):
        env._sim.step(0)
    env.reset()
    for a in (4, -1, "wave", 1.5, None):
        with pytest.raises(ValueError, match="use 0 \\(wait\\), 1 \\(look\\), 2 \\(wave\\) or 3 \\(handshake\\)"):
            env.step(a)
    with pytest.raises(ValueError, match="action 9"):
        env._sim.step(9)
    with pytest.raises(ValueError, match="options\\['episode'\\]"):
        env.reset(options={"episode": -2})


def test_bad_preprocess_inputs():
    gray = np.zeros((8, 240, 320), np.uint8)
    with pytest.raises(ValueError, match="needs gray frames, depth frames or both"):
        mdqn.preprocess()
    with pytest.raises(TypeError, match="gray frames are float64: use uint8"):
        mdqn.preprocess(gray.astype(float))
    with pytest.raises(ValueError, match=r"shape \(240, 320\): use \(8, height, width\)"):
        mdqn.preprocess(gray[0])
    with pytest.raises(ValueError, match="7 frames: a state is 8 frames"):
        mdqn.preprocess(gray[:7])
    with pytest.raises(ValueError, match="frames of 0×320"):
        mdqn.preprocess(gray[:, :0])
    with pytest.raises(ValueError, match="near and far must be finite"):
        mdqn.preprocess(depth=gray.astype(np.uint16), depth_near_mm=3000, depth_far_mm=1000)
    with pytest.raises(TypeError, match="dtype float64"):
        mdqn.preprocess(gray, dtype=np.float64)


def test_bad_checkpoints_and_datasets(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        mdqn.load_checkpoint(tmp_path / "missing.safetensors")
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a checkpoint at all")
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        mdqn.load_checkpoint(junk)
    with pytest.raises(TypeError, match="path must be a file path"):
        mdqn.load_checkpoint(3)
    # One that cannot be read (a directory) is the system's failure.
    with pytest.raises(OSError, match="Is a directory") as e:
        mdqn.load_checkpoint(tmp_path)
    assert not isinstance(e.value, ValueError)
    with pytest.raises(FileNotFoundError, match="no such dataset"):
        mdqn.open_dataset(tmp_path / "missing.sqlite")
    with pytest.raises(ValueError, match="is a directory, not a dataset"):
        mdqn.open_dataset(tmp_path)
    with pytest.raises(ValueError):
        mdqn.open_dataset(junk)


def test_the_interpreter_survives_every_bad_call():
    # The same calls in a fresh interpreter, which must end normally.
    code = (
        "import mdqn, numpy as np\n"
        "for f in (lambda: mdqn.SocialEnv(scenario='x'), lambda: mdqn.SocialEnv(steps=0),\n"
        "          lambda: mdqn.SocialEnv()._sim.step(0), lambda: mdqn.preprocess(np.zeros((8, 1, 1), np.uint8)[:, :0]),\n"
        "          lambda: mdqn.load_checkpoint('/'), lambda: mdqn.open_dataset('/')):\n"
        "    try:\n"
        "        f()\n"
        "    except Exception as e:\n"
        "        print(type(e).__name__)\n"
        "print('alive')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ValueError", "ValueError", "RuntimeError", "ValueError", "OSError", "ValueError", "alive"]
