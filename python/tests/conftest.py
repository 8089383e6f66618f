"""What the Python tests share: the `mdqn` binary they compare against.

`cargo test --workspace` runs these tests (crates/cli/tests/python.rs) with
MDQN_BIN set to the binary it built. Run alone (`pytest python/tests`), they
look for target/release/mdqn or target/debug/mdqn, and skip the comparisons
without one, unless MDQN_REQUIRE_PYTHON_PKG is set (as CI sets it).
"""

import os
import pathlib
import subprocess

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]


def _binary():
    if os.environ.get("MDQN_BIN"):
        return os.environ["MDQN_BIN"]
    for profile in ("release", "debug"):
        p = ROOT / "target" / profile / "mdqn"
        if p.exists():
            return str(p)
    return None


@pytest.fixture(scope="session")
def mdqn_bin():
    b = _binary()
    if b is None:
        if os.environ.get("MDQN_REQUIRE_PYTHON_PKG"):
            pytest.fail("MDQN_REQUIRE_PYTHON_PKG is set but no mdqn binary was found (set MDQN_BIN)")
        pytest.skip("no mdqn binary: set MDQN_BIN or `cargo build --release`")
    return b


@pytest.fixture(scope="session")
def run_mdqn(mdqn_bin):
    def run(*args, cwd=None):
        out = subprocess.run([mdqn_bin, *map(str, args)], capture_output=True, text=True, cwd=cwd)
        assert out.returncode == 0, f"mdqn {' '.join(map(str, args))} failed:\n{out.stdout}{out.stderr}"
        return out.stdout
    return run


@pytest.fixture(scope="session")
def torch():
    """PyTorch, for the tests of the PyTorch helper and the DQN example."""
    try:
        import torch
    except ImportError:
        if os.environ.get("MDQN_REQUIRE_PYTHON_PKG"):
            pytest.fail("MDQN_REQUIRE_PYTHON_PKG is set but torch does not import")
        pytest.skip("torch does not import (pip install torch)")
    return torch
