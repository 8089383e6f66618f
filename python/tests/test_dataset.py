"""`mdqn.open_dataset` on a dataset that `mdqn train` recorded."""

import sqlite3

import numpy as np
import pandas as pd
import pytest
from PIL import Image

import mdqn


@pytest.fixture(scope="module")
def run(tmp_path_factory, run_mdqn):
    run = tmp_path_factory.mktemp("run") / "r"
    run_mdqn(
        "train", "--episodes", 2, "--steps", 5, "--seed", 6, "--eval-seeds", 0,
        "--set", "training.minibuffer=5", "--set", "training.minibatch=4",
        "--set", "training.experience_replays=1", "--run", run,
    )
    return run


def test_tables_are_the_dataset_s_rows(run):
    ds = mdqn.open_dataset(run / "dataset.sqlite")
    db = sqlite3.connect(run / "dataset.sqlite")
    steps = pd.read_sql("select * from steps order by episode, step", db)
    assert len(ds.steps) == len(steps) == 10
    for col in ("episode", "step", "action", "raw_reward", "reward", "terminal"):
        assert ds.steps[col].tolist() == steps[col].tolist(), col
    assert ds.steps["action_name"].tolist() == [mdqn.ACTIONS[a] for a in steps["action"]]
    assert ds.steps["epsilon"].tolist() == pytest.approx(steps["epsilon"].tolist())
    q = ds.steps["q_fused"].dropna()
    assert all(len(v) == 4 for v in q)
    eps = pd.read_sql("select * from episodes order by id", db)
    assert ds.episodes["episode"].tolist() == eps["id"].tolist() == [1, 2]
    assert ds.episodes["reward_rule"].tolist() == eps["reward_rule"].tolist()
    assert ds.episodes["steps"].tolist() == [5, 5]
    judged = pd.read_sql("select * from judgements order by episode, step, judge", db)
    assert len(judged) == len(ds.judgements) > 0
    assert ds.judgements["appropriate_mask"].tolist() == judged["appropriate"].tolist()
    assert set(ds.judgements["judge"]) == {"simulator"}


def test_frames_decode_to_what_dataset_export_writes(run, run_mdqn, tmp_path):
    run_mdqn("dataset", "export", run / "dataset.sqlite", "--layout", "deephri", "--out", tmp_path / "x")
    ds = mdqn.open_dataset(run / "dataset.sqlite")
    for episode, step in [(1, 1), (2, 5)]:
        f = ds.frames(episode, step)
        assert f["gray"].shape == (8, 240, 320) and f["gray"].dtype == np.uint8
        assert f["depth"].shape == (8, 240, 320) and f["depth"].dtype == np.uint16
        for cam, sub, prefix in (("gray", "RGB", "image"), ("depth", "Depth", "depth")):
            for i in range(8):
                im = Image.open(tmp_path / "x" / "dataset" / sub / f"ep{episode}" / f"{prefix}_{step}_{i + 1}.png")
                assert np.array_equal(np.array(im).astype(f[cam].dtype), f[cam][i]), (episode, step, cam, i)
    with pytest.raises(IndexError, match="no step 6 in episode 1"):
        ds.frames(1, 6)
    with pytest.raises(ValueError, match='camera "rgb"'):
        ds._data.frames(1, 1, "rgb")
