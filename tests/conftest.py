"""Fixtures shared by the test modules (builders in helpers.py)."""

from __future__ import annotations

import os
import signal
from pathlib import Path

import pytest
import torch
from helpers import render_tiny, write_tiny_dataset

# The modules that take longest (a learning test, a fresh-venv install, real SfM), measured on
# the 2-core machine. `make test` runs two pytest-xdist workers, one module each at a time
# (--dist loadfile --no-loadscope-reorder), each worker holding two modules ahead: in this order
# the first takes test_train.py (about 400 s) and test_finetune.py, the second the next two, and
# no long module starts last.
LONGEST_FIRST = ("test_train.py", "test_packaging.py", "test_finetune.py", "test_sfm_real.py", "test_ros_node.py")


def pytest_configure(config):
    """Under `make test` the two xdist workers share the 2 cores: one compute thread each.

    torch's default (a thread per core in each worker) would put four compute threads on two
    cores, and OpenMP threads that wait on each other at every op lose the most from that
    (without OMP_WAIT_POLICY=PASSIVE, the fine-tuning learning test took 64 s alone and 279 s
    next to the training test). Subprocesses (CLIs, nodes) inherit the setting through
    OMP_NUM_THREADS; a test that asks for a thread count itself still gets it.
    """
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ["OMP_NUM_THREADS"] = "1"
        torch.set_num_threads(1)
    # A suite started in the background by a shell without job control (`nohup make test &`)
    # inherits SIGINT ignored, and so would every CLI it starts: the Ctrl-C tests (a training
    # run, sfm-labels during COLMAP) would then see their signal dropped. Deliver it as usual.
    if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def pytest_collection_modifyitems(config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: the rest keep their order


@pytest.fixture(scope="session")
def tiny(tmp_path_factory) -> Path:
    """A session-wide 16 px noise dataset with landmarks (3 objects x 4 views, all ordered pairs)."""
    return write_tiny_dataset(tmp_path_factory.mktemp("data") / "tiny")


@pytest.fixture(scope="session")
def tiny_car_dataset(tmp_path_factory) -> Path:
    """A session-wide car render: 3 models x 2 pairs, 64 px, builtin backgrounds, landmarks, preview."""
    return render_tiny(tmp_path_factory.mktemp("render") / "cars", models=3, preview=True)


@pytest.fixture(scope="session")
def black_car_dataset(tmp_path_factory) -> Path:
    """A session-wide car render on black (the load-time compositing input): 2 models x 2 pairs, 64 px."""
    return render_tiny(tmp_path_factory.mktemp("render") / "black-cars", models=2, backgrounds="none")
