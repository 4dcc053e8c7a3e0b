"""make demo (python -m kpn_core.demo): render, evaluate the shipped model, predict on renders and
on the real car photos; every output exists."""

from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import pytest

from kpn_core import demo
from kpn_core.render import RenderConfig


@pytest.mark.slow
def test_demo_writes_its_pictures_and_numbers(tmp_path, monkeypatch, capsys):
    """The real car photos' folder holds a scikit-image photo under each name, with the manifest
    fetch_car_photos writes (the real packages are 150 MB; tests/test_car_photos.py fetches from
    built ones): the step's path, not the photos, is under test here."""
    from skimage import data

    from kpn_core.car_photos import CAR_PHOTOS, manifest_entry

    small = RenderConfig(
        category="car", models=2, pairs_per_model=2, size=64, seed=7, backgrounds="builtin-heldout", preview=True
    )
    monkeypatch.setattr(demo, "DEMO_RENDER", small)
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in CAR_PHOTOS:
        cv2.imwrite(str(photos / p.name), data.coffee()[..., ::-1])
    (photos / "manifest.json").write_text(json.dumps([manifest_entry(p) for p in CAR_PHOTOS]))
    monkeypatch.setattr(demo, "PHOTO_CACHE", photos)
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
    on_car = real["on_car"]
    assert len(on_car["per_photo"]) == len(CAR_PHOTOS) and 0.0 <= on_car["in_box"] <= 1.0 and on_car["extent_u"] >= 0.0
    printed = capsys.readouterr().out
    assert "rendered 8 views (4 pairs) of 2 procedural cars" in printed and "median rotation error" in printed
    assert f"shipped model on {len(CAR_PHOTOS)} real photographs of cars" in printed
    assert "of the keypoints in its box, spread over" in printed
