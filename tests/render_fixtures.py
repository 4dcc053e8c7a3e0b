"""Small rendered datasets for tests of any module (training, eval, SfM, ROS).

Import what you need in a test module::

    from render_fixtures import render_tiny, tiny_car_dataset  # noqa: F401  (the fixture)

    def test_something(tiny_car_dataset):          # a session-wide dataset directory
        data = load_dataset(tiny_car_dataset)

    def test_other(tmp_path):
        root = render_tiny(tmp_path / "ds", category="chair", size=32)

A tiny dataset (2 models x 2 pairs at 64 px) renders in about a second after the
first EGL context of the process.
"""
from __future__ import annotations

from pathlib import Path

import pytest

from kpn_core.render import render_dataset


def render_tiny(out: str | Path, category: str = "car", models: int = 2, pairs_per_model: int = 2, size: int = 64,
                seed: int = 0, backgrounds: str = "builtin", **fields) -> Path:
    """Render a small dataset into ``out`` (no progress bar); returns ``out``."""
    return render_dataset(out, category=category, models=models, pairs_per_model=pairs_per_model, size=size,
                          seed=seed, backgrounds=backgrounds, progress=False, **fields)


@pytest.fixture(scope="session")
def tiny_car_dataset(tmp_path_factory) -> Path:
    """A session-wide car dataset: 3 models x 2 pairs, 64 px, builtin backgrounds, landmarks, preview."""
    return render_tiny(tmp_path_factory.mktemp("render") / "cars", models=3, preview=True)
