import os
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ["WANDB_MODE"] = "offline"
# one thread per test process: the runs here are tiny, and two OpenMP threads on a busy 2-core machine
# spin against each other (measured here: a 250x300x256 matmul went from 0.5 ms to 15 ms)
os.environ["OMP_NUM_THREADS"] = "1"

import torch  # noqa: E402

torch.set_num_threads(1)


def read_scalars(run_dir) -> dict:
    """{tag: [(step, value), ...]} of every scalar in a tensorboard run folder."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run in a fresh folder so `runs/`, `videos/` and `wandb/` land there."""
    monkeypatch.chdir(tmp_path)
    yield tmp_path
    if "wandb" in sys.modules:  # wandb's process-wide state keeps the first run's folder: drop it between tests
        sys.modules["wandb"].teardown()
