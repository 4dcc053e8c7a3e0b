"""make demo (python -m kpn_core.demo): render, evaluate the shipped model, predict; every output exists."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from kpn_core import demo
from kpn_core.render import RenderConfig


@pytest.mark.slow
def test_demo_writes_its_pictures_and_numbers(tmp_path, monkeypatch, capsys):
    small = RenderConfig(
        category="car", models=2, pairs_per_model=2, size=64, seed=7, backgrounds="builtin-heldout", preview=True
    )
    monkeypatch.setattr(demo, "DEMO_RENDER", small)
    assert demo.SHIPPED_MODEL.is_file()
    assert demo.main(["--out", str(tmp_path / "demo")]) == 0
    out = tmp_path / "demo"
    summary = json.loads((out / "summary.json").read_text())
    assert summary["render"]["views"] == 8 and summary["render"]["pairs"] == 4
    assert summary["eval"]["pairs"] == 4 and math.isfinite(summary["eval"]["median_deg"])
    for path in (summary["render"]["preview"], summary["eval"]["metrics"], summary["eval"]["grid"],
                 summary["predict"]["json"], *summary["predict"]["overlays"]):  # fmt: skip
        assert Path(path).is_file(), path
    metrics = json.loads((out / "report" / "metrics.json").read_text())
    assert metrics["rotation_error_deg"]["median"] == pytest.approx(summary["eval"]["median_deg"], abs=0.01)
    printed = capsys.readouterr().out
    assert "rendered 8 views (4 pairs) of 2 procedural cars" in printed and "median rotation error" in printed
