"""Car meshes from extruded silhouettes (kpn_core.profile_cars) and mesh files with landmarks in kpn render."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from kpn_core.data import read_mask
from kpn_core.dataset import load_dataset
from kpn_core.geometry import project, transform_points
from kpn_core.profile_cars import BODY_TYPES, clip_below, extrude, profile_car, triangulate, write_profile_cars
from kpn_core.render import render_dataset
from kpn_core.shapes import LANDMARK_NAMES


def test_extruded_outlines_are_closed_solids():
    for body in BODY_TYPES:
        poly = np.array(body.outline)
        tri = triangulate(poly)
        e1, e2 = poly[tri[:, 1]] - poly[tri[:, 0]], poly[tri[:, 2]] - poly[tri[:, 0]]
        area = 0.5 * np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0]).sum()
        shoelace = 0.5 * abs(np.dot(poly[:, 0], np.roll(poly[:, 1], -1)) - np.dot(poly[:, 1], np.roll(poly[:, 0], -1)))
        assert area == pytest.approx(shoelace)  # the triangles tile the outline
        for part in (clip_below(poly, body.belt, True), clip_below(poly, body.belt, False)):
            v, f = extrude(part, -0.5, 0.5)
            m = trimesh.Trimesh(v, f, process=True)
            assert m.is_watertight and m.volume > 0  # closed, faces wound outward


def test_landmarks_sit_on_their_parts():
    for body in BODY_TYPES:
        mesh, lm = profile_car(body, (200, 30, 30))
        named = dict(zip(LANDMARK_NAMES["car"], lm, strict=True))
        pts, _ = trimesh.sample.sample_surface(mesh, 60_000, seed=0)
        dist = np.sqrt(((lm[:, None] - pts[None]) ** 2).sum(-1)).min(1)
        assert dist.max() < 0.05  # on the surface (to the sampling's resolution), metres
        for side, sgn in (("left", 1), ("right", -1)):  # +y is the car's left
            assert sgn * named[f"front_{side}_wheel"][1] > body.width / 2
            assert named[f"front_{side}_wheel"][0] > named[f"rear_{side}_wheel"][0]
            assert named[f"{side}_headlight"][0] > named[f"front_{side}_wheel"][0] + body.wheel_radius  # ahead
            assert named[f"{side}_taillight"][0] < named[f"rear_{side}_wheel"][0] - body.wheel_radius  # behind
            assert named[f"roof_front_{side}"][2] == pytest.approx(max(z for _, z in body.outline), abs=0.07)


def test_mesh_files_with_landmark_files_render_with_landmarks(tmp_path):
    files = write_profile_cars(tmp_path / "meshes", colours_per_type=1)
    assert len(files) == len(BODY_TYPES) and all(f.with_suffix(".landmarks.json").is_file() for f in files)
    data = load_dataset(
        render_dataset(
            tmp_path / "ds",
            category="car",
            meshes=str(tmp_path / "meshes"),
            pairs_per_model=2,
            size=48,
            backgrounds="none",
            progress=False,
        )
    )
    assert data.landmark_names == list(LANDMARK_NAMES["car"])
    n_checked = 0
    for view in data.views.values():
        assert view.landmarks.shape == (12, 3) and np.abs(view.landmarks).max() <= 1.0 + 1e-6  # normalized frame
        assert view.landmarks[0, 0] > 0 and view.landmarks[0, 1] > 0  # front left wheel: +x front, +y left
        mask = cv2.dilate(read_mask(view.mask).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        uv = project(transform_points(view.cam_from_world, view.landmarks), view.K)
        for (u, v), vis in zip(uv, view.extra["landmarks_visible"], strict=True):
            if vis:
                assert mask[round(v), round(u)], (view.id, u, v)
                n_checked += 1
    assert n_checked > 0.25 * 12 * len(data.views)


def test_mesh_landmarks_must_agree_across_files(tmp_path, caplog):
    files = write_profile_cars(tmp_path / "meshes", colours_per_type=1)
    side = files[1].with_suffix(".landmarks.json")
    data = json.loads(side.read_text())
    data["names"][0] = "something_else"
    side.write_text(json.dumps(data))
    with pytest.raises(ValueError, match="other landmarks"):
        render_dataset(
            tmp_path / "ds",
            category="car",
            meshes=str(tmp_path / "meshes"),
            models=2,
            pairs_per_model=1,
            size=32,
            backgrounds="none",
            progress=False,
        )
    side.write_text('{"names": ["a"], "points": [[0, 0]]}')
    with caplog.at_level("WARNING"):
        ds = render_dataset(
            tmp_path / "ds2",
            category="car",
            meshes=str(tmp_path / "meshes"),
            models=2,
            pairs_per_model=1,
            size=32,
            backgrounds="none",
            progress=False,
        )
    assert load_dataset(ds).meta["generator"]["skipped_meshes"] == 1  # a bad file is skipped, like a bad mesh
    assert any("landmarks.json" in r.getMessage() for r in caplog.records)
    assert not (tmp_path / "ds").exists()
