"""The CleanRL-style DQN example runs 300 steps of mdqn/Social-v0."""

import pathlib
import subprocess
import sys

EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "dqn.py"


def test_dqn_example_runs_300_steps(torch):
    out = subprocess.run([sys.executable, str(EXAMPLE), "--total-timesteps", "300"], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("steps 300, return "), line
    loss = float(line.split("last loss ")[1].split(",")[0])
    # It trained: 67 minibatches gave a finite loss.
    assert loss == loss and loss >= 0, line
