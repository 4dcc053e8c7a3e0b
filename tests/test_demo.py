"""make demo (python -m kpn_core.demo): render, evaluate the shipped model, predict on renders and
on the real car photos; every output exists."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import cv2
import pytest
from helpers import build_deb

from kpn_core import demo
from kpn_core.render import RenderConfig


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("dpkg-deb") is None, reason="needs dpkg-deb")
def test_demo_writes_its_pictures_and_numbers(tmp_path, monkeypatch, capsys):
    """The real car photos come from locally built packages holding scikit-image photos at their
    paths (the real packages are 150 MB): the step's path, not the photos, is under test here."""
    from skimage import data

    from kpn_core.car_photos import CAR_PHOTOS, fetch_car_photos

    small = RenderConfig(
        category="car", models=2, pairs_per_model=2, size=64, seed=7, backgrounds="builtin-heldout", preview=True
    )
    monkeypatch.setattr(demo, "DEMO_RENDER", small)
    content = cv2.imencode(".jpg", data.coffee()[..., ::-1])[1].tobytes()
    for package in {p.package for p in CAR_PHOTOS}:
        build_deb(tmp_path / "debs", package, {p.path: content for p in CAR_PHOTOS if p.package == package})
    fetch_car_photos(tmp_path / "photos", debs=tmp_path / "debs")
    monkeypatch.setattr(demo, "PHOTO_CACHE", tmp_path / "photos")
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
    real = summary["real_photos"]
    assert real["photos"] == len(CAR_PHOTOS) and Path(real["picture"]).is_file()
    assert len(json.loads(Path(real["json"]).read_text())) == len(CAR_PHOTOS)
    assert all(0.0 <= c <= 1.0 for c in real["confidence"])
    printed = capsys.readouterr().out
    assert "rendered 8 views (4 pairs) of 2 procedural cars" in printed and "median rotation error" in printed
    assert f"shipped model on {len(CAR_PHOTOS)} real photographs of cars" in printed
