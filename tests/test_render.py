"""Renderer and procedural shapes, checked against independent geometry.

Oracles: OpenCV's projectPoints and fillPoly for silhouettes, a numpy
Moller-Trumbore ray caster for depth and landmark visibility, SciPy's Rotation
for relative poses; the render under test is pyrender/EGL.
"""
from __future__ import annotations

import json
import os
import signal
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import trimesh
from helpers import render_tiny
from scipy.spatial.transform import Rotation

from kpn_core import cameras as Cam
from kpn_core import instances as Inst
from kpn_core import render as R
from kpn_core import render_pool, renderer
from kpn_core.cli import build_parser
from kpn_core.cli import main as kpn_main
from kpn_core.cli.render import config_from_args
from kpn_core.data import PairDataset, read_mask, read_rgb
from kpn_core.dataset import load_dataset
from kpn_core.geometry import relative_pose
from kpn_core.shapes import (
    CATEGORIES,
    LANDMARK_NAMES,
    SHAPENET_TO_CANONICAL,
    Instance,
    discover_mesh_files,
    load_mesh_file,
    make_instance,
)

# ----------------------------------------------------------------------------- oracles


def project_cv(points: np.ndarray, T: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N, 2) pixels of world points through cv2.projectPoints (OpenCV's own model)."""
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), rvec, T[:3, 3], K, None)
    return uv.reshape(-1, 2)


def rasterize(mesh: trimesh.Trimesh, T: np.ndarray, K: np.ndarray, size: int) -> np.ndarray:
    """(size, size) bool silhouette: pixel centres inside any triangle projected by cv2.projectPoints.

    Point sampling at pixel centres, as OpenGL rasterizes; the triangles' corners all
    lie in front of the camera here (the object is far from the near plane).
    """
    uv = project_cv(mesh.vertices, T, K)[mesh.faces]  # (F, 3, 2)
    img = np.zeros((size, size), bool)
    for tri in uv:
        lo = np.clip(np.floor(tri.min(0)).astype(int), 0, size - 1)
        hi = np.clip(np.ceil(tri.max(0)).astype(int), 0, size - 1)
        us, vs = np.meshgrid(np.arange(lo[0], hi[0] + 1), np.arange(lo[1], hi[1] + 1))
        p = np.stack([us, vs], -1).astype(np.float64)
        a, b, c = tri
        # signed areas of the three sub-triangles; inside when all share the sign of the whole
        def cross(o, d, q):
            return (d[0] - o[0]) * (q[..., 1] - o[1]) - (d[1] - o[1]) * (q[..., 0] - o[0])
        area = cross(a, b, c[None, None])
        if abs(area) < 1e-12:
            continue
        w = np.stack([cross(b, c, p), cross(c, a, p), cross(a, b, p)], -1) * np.sign(area)
        img[vs, us] |= (w >= 0).all(-1)
    return img


def ray_cast(origins: np.ndarray, dirs: np.ndarray, triangles: np.ndarray) -> np.ndarray:
    """Nearest hit parameter t (origin + t * dir) of each ray, inf when it misses (Moller-Trumbore).

    Args:
        origins, dirs: (N, 3).
        triangles: (F, 3, 3).
    Returns:
        (N,) t >= 1e-9.
    """
    v0, e1, e2 = triangles[:, 0], triangles[:, 1] - triangles[:, 0], triangles[:, 2] - triangles[:, 0]
    p = np.cross(dirs[:, None, :], e2[None])  # (N, F, 3)
    det = np.einsum("nfk,fk->nf", p, e1)
    ok = np.abs(det) > 1e-12
    inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
    s = origins[:, None, :] - v0[None]
    u = np.einsum("nfk,nfk->nf", s, p) * inv
    q = np.cross(s, e1[None])
    v = np.einsum("nk,nfk->nf", dirs, q) * inv
    t = np.einsum("fk,nfk->nf", e2, q) * inv
    hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
    return np.where(hit, t, np.inf).min(axis=1)


def camera_centre(T: np.ndarray) -> np.ndarray:
    return -T[:3, :3].T @ T[:3, 3]


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module", params=CATEGORIES)
def category_dataset(request, tmp_path_factory):
    """(category, loaded dataset) rendered at 128 px with builtin backgrounds."""
    root = render_tiny(tmp_path_factory.mktemp("cat") / request.param, category=request.param, models=2,
                       pairs_per_model=2, size=128, seed=3)
    return request.param, load_dataset(root)


def _views_with_instances(category: str, data):
    """Each view with the mesh it shows, rebuilt from the dataset's seed and the object's index."""
    index = {obj: i for i, obj in enumerate(data.objects())}
    seed = data.meta["seed"]
    cache = {}
    for view in data.views.values():
        i = index[view.object]
        if i not in cache:
            cache[i] = Inst.procedural_instance(category, seed, i)
        yield view, cache[i]


# ----------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("category", CATEGORIES)
def test_instances_are_canonical_and_vary(category):
    a = make_instance(category, np.random.default_rng(0))
    b = make_instance(category, np.random.default_rng(1))
    for inst in (a, b):
        lo, hi = inst.mesh.bounds
        assert np.isclose((hi - lo).max(), 2.0) and np.allclose((lo + hi) / 2, 0, atol=1e-9)
        assert np.isclose(np.abs(inst.mesh.vertices).max(), 1.0)
        assert inst.landmarks.shape == (len(LANDMARK_NAMES[category]), 3) == (len(inst.landmark_names), 3)
        assert np.all(np.abs(inst.landmarks) <= 1.0 + 1e-6)
    assert len(LANDMARK_NAMES[category]) == {"car": 12, "chair": 10, "plane": 8}[category]
    # real variation: proportions differ, not just a scale or colour
    ext_a, ext_b = np.ptp(a.mesh.vertices, 0), np.ptp(b.mesh.vertices, 0)
    assert np.abs(ext_a / ext_a.max() - ext_b / ext_b.max()).max() > 0.02
    assert np.abs(a.landmarks - b.landmarks).max() > 0.02


def _named(inst):
    return dict(zip(inst.landmark_names, inst.landmarks, strict=True))


@pytest.mark.parametrize("seed", range(5))
def test_landmarks_sit_where_their_names_say(seed):
    """+x front, +y left, +z up, in every category."""
    car = _named(make_instance("car", np.random.default_rng(seed)))
    for side, sign in (("left", 1), ("right", -1)):
        assert sign * car[f"front_{side}_wheel"][1] > 0 and sign * car[f"{side}_headlight"][1] > 0
        assert car[f"front_{side}_wheel"][0] > 0 > car[f"rear_{side}_wheel"][0]
        assert car[f"{side}_headlight"][0] > 0.8 and car[f"{side}_taillight"][0] < -0.8
        assert car[f"roof_front_{side}"][2] > car[f"{side}_headlight"][2] > car[f"front_{side}_wheel"][2]
    chair_inst = make_instance("chair", np.random.default_rng(seed))
    chair = _named(chair_inst)
    for foot in ("front_left_foot", "front_right_foot", "rear_left_foot", "rear_right_foot"):
        assert np.isclose(chair[foot][2], chair_inst.mesh.bounds[0, 2])  # on the floor: the lowest points
    assert chair["front_left_foot"][0] > 0 > chair["rear_left_foot"][0] and chair["front_left_foot"][1] > 0
    assert chair["seat_front_left"][0] > 0 > chair["seat_rear_left"][0]
    assert chair["back_top_left"][2] > chair["seat_rear_left"][2] > chair["rear_left_foot"][2]
    assert chair["back_top_left"][1] > 0 > chair["back_top_right"][1]
    plane_inst = make_instance("plane", np.random.default_rng(seed))
    plane = _named(plane_inst)
    assert np.isclose(plane["nose"][0], plane_inst.mesh.bounds[1, 0], atol=1e-6)  # the frontmost point
    assert plane["fin_top"][0] < 0 and plane["fin_top"][2] > max(plane["nose"][2], plane["left_tailplane_tip"][2])
    assert plane["left_wing_tip"][1] > 0.5 and plane["right_wing_tip"][1] < -0.5
    assert plane["left_tailplane_tip"][0] < plane["left_wing_root"][0]


def test_landmarks_lie_on_the_surface():
    """Rays aimed at each landmark from outside hit the mesh at the landmark (within 1% of the size)."""
    for category in CATEGORIES:
        inst = make_instance(category, np.random.default_rng(7))
        dirs = np.random.default_rng(0).normal(size=(64, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        for lm in inst.landmarks:
            origins = lm + 3.0 * dirs
            t = ray_cast(origins, -dirs, inst.mesh.triangles)
            # the best-placed ray reaches the landmark (it is not buried inside a part)
            assert np.nanmin(np.abs(t - 3.0)) < 0.02, (category, lm)


def test_mesh_files_are_normalized_and_shapenet_rotated(tmp_path):
    # An asymmetric box: long along -z/+z, a bump at -z (ShapeNet's front) and +y up.
    body = trimesh.creation.box([1.0, 0.5, 3.0])
    bump = trimesh.creation.box([0.2, 0.2, 0.4])
    bump.apply_translation([0.0, 0.5, -1.5])  # front (-z) and up (+y)
    mesh = trimesh.util.concatenate([body, bump])
    sn = tmp_path / "02958343" / "abc123" / "models"
    sn.mkdir(parents=True)
    mesh.export(sn / "model_normalized.obj")
    inst = load_mesh_file(sn / "model_normalized.obj")
    lo, hi = inst.mesh.bounds
    assert np.isclose((hi - lo).max(), 2.0) and np.allclose((hi + lo) / 2, 0, atol=1e-9)
    top_front = inst.mesh.vertices[np.argmax(inst.mesh.vertices @ [1.0, 0.0, 1.0])]
    assert top_front[0] > 0.8 and top_front[2] > 0.2  # the bump went to +x (front) and +z (up)
    assert np.isclose(np.linalg.det(SHAPENET_TO_CANONICAL), 1.0)
    assert discover_mesh_files(tmp_path) == [sn / "model_normalized.obj"]


# ----------------------------------------------------------------------------- cameras


def test_viewpoints_follow_the_paper_model():
    cfg = R.RenderConfig()
    T = Cam.sample_cameras(np.random.default_rng(0), 4000, cfg)
    C = np.stack([camera_centre(t) for t in T])
    s = Cam.jitter_scale(cfg)
    assert 0.15 < s < 0.2  # the paper's 0.2 at its framing, rescaled to ours
    dist = np.linalg.norm(C, axis=1)
    assert np.all(np.abs(dist - cfg.distance) <= np.sqrt(3) * s + 1e-9)
    assert C[:, 2].min() >= -s - 1e-9  # upper hemisphere (up to the jitter)
    # uniform by area: sin(elevation) ~ U(0, 1)
    aim = -T[:, 2, :3]  # direction from the aim point back to the camera = -optical axis
    sin_el = aim[:, 2]
    assert abs(np.mean(sin_el < 0.5) - 0.5) < 0.03 and abs(sin_el.mean() - 0.5) < 0.02
    az = np.arctan2(aim[:, 1], aim[:, 0])
    assert abs(np.mean(np.exp(1j * az))) < 0.05  # no preferred azimuth
    # aimed at the origin before the shift: the optical axis misses it by at most the shift
    z_axis = T[:, 2, :3]
    miss = np.linalg.norm(np.cross(z_axis, -C), axis=1)
    assert miss.max() <= np.sqrt(3) * s + 1e-9 and miss.max() > 0.5 * s
    # no roll: the image's up direction (-y) has a positive world z component
    assert np.all(-T[:, 1, 2] >= 0)


def test_gl_pose_inverts_the_opencv_extrinsics():
    T = Cam.sample_cameras(np.random.default_rng(1), 5, R.RenderConfig())
    for t in T:
        pose = renderer.gl_camera_pose(t)
        np.testing.assert_allclose(pose @ np.diag([1.0, -1, -1, 1]) @ t, np.eye(4), atol=1e-12)


# ----------------------------------------------------------------------------- renders vs geometry


def coverage(mesh: trimesh.Trimesh, T: np.ndarray, K: np.ndarray, size: int, s: int = 4) -> np.ndarray:
    """(size, size) fraction of each pixel covered by the projected mesh (s x s point samples)."""
    S = np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1]])  # pixel centres of the s-times image
    return rasterize(mesh, T, S @ K, size * s).reshape(size, s, size, s).mean((1, 3))


def test_mask_matches_projected_mesh(category_dataset):
    """Stored mask = pixels at least half covered by the mesh projected through the stored K and pose."""
    category, data = category_dataset
    ious = []
    for view, inst in _views_with_instances(category, data):
        mask = read_mask(view.mask)
        oracle = coverage(inst.mesh, view.cam_from_world, view.K, mask.shape[0]) >= 0.5
        assert mask.sum() > 300
        ious.append(iou(mask, oracle))
    # The renderer estimates coverage from 4 samples per pixel, the oracle from 16: they
    # differ on parts under a pixel wide (a wing seen edge-on), never by a shift or a scale.
    assert np.mean(ious) > 0.98 and min(ious) > 0.96, ious


def test_silhouette_and_depth_pixel_convention():
    """A camera-facing square with fractional edges: rows/columns whose centres are inside are covered.

    Also measures where depth is sampled, against DEPTH_SAMPLE_OFFSET.
    """
    K = np.array([[300.0, 0, 63.5], [0, 300.0, 63.5], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 7.0  # camera 7 units from the world origin, looking along +z
    for (u0, u1, v0, v1) in [(40.3, 80.7, 30.6, 90.2), (20.6, 100.2, 50.4, 70.55)]:
        corners = [(u0, v0), (u1, v0), (u1, v1), (u0, v1)]
        pts = np.array([np.linalg.solve(K, [u, v, 1.0]) * 7.0 - [0, 0, 7.0] for u, v in corners])
        quad = trimesh.Trimesh(pts, [[0, 2, 1], [0, 3, 2]], process=False)
        view = renderer.render_views(Instance(quad, None, (), "quad"), T[None], K, 128)
        rows, cols = np.nonzero(view.mask[0].any(1))[0], np.nonzero(view.mask[0].any(0))[0]
        assert (rows.min(), rows.max()) == (int(np.ceil(v0)), int(np.floor(v1)))
        assert (cols.min(), cols.max()) == (int(np.ceil(u0)), int(np.floor(u1)))
        np.testing.assert_allclose(view.depth[0][view.depth[0] > 0], 7.0, atol=1e-3)
        du, dv = renderer.DEPTH_SAMPLE_OFFSET
        drows = np.nonzero((view.depth[0] > 0).any(1))[0]
        dcols = np.nonzero((view.depth[0] > 0).any(0))[0]
        assert (drows.min(), drows.max()) == (int(np.ceil(v0 - dv)), int(np.floor(v1 - dv)))
        assert (dcols.min(), dcols.max()) == (int(np.ceil(u0 - du)), int(np.floor(u1 - du)))


def test_non_square_images_keep_the_camera_model():
    """A 640x480 render with an off-centre principal point: silhouette bounds = projected mesh bounds."""
    K = np.array([[520.0, 0, 300.2], [0, 520.0, 250.7], [0, 0, 1]])
    inst = Inst.procedural_instance("car", 0, 0)
    cams = Cam.sample_cameras(np.random.default_rng(0), 3, R.RenderConfig())
    view = renderer.render_views(inst, cams, K, (480, 640))
    assert view.rgb.shape == (3, 480, 640, 3)
    for mask, T in zip(view.mask, cams, strict=True):
        uv = project_cv(inst.mesh.vertices, T, K)
        vs, us = np.nonzero(mask)
        np.testing.assert_allclose([us.min(), us.max(), vs.min(), vs.max()],
                                   [uv[:, 0].min(), uv[:, 0].max(), uv[:, 1].min(), uv[:, 1].max()], atol=1.0)


@pytest.mark.slow
def test_depth_matches_ray_cast(category_dataset):
    category, data = category_dataset
    rng = np.random.default_rng(0)
    errs = []
    du, dv = renderer.DEPTH_SAMPLE_OFFSET
    for view, inst in list(_views_with_instances(category, data))[::3]:
        rendering = renderer.render_views(inst, view.cam_from_world[None], view.K, 128)
        depth = rendering.depth[0]
        np.testing.assert_array_equal(rendering.mask[0], read_mask(view.mask))  # the stored mask is this silhouette
        # interior pixels (3x3 neighbourhood on the object) to stay off silhouette edges
        inner = cv2.erode((depth > 0).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        vs, us = np.nonzero(inner)
        pick = rng.choice(len(us), size=min(100, len(us)), replace=False)
        uv = np.stack([us[pick] + du, vs[pick] + dv], -1)  # where each depth value was sampled
        rays_cam = np.concatenate([uv, np.ones((len(uv), 1))], 1) @ np.linalg.inv(view.K).T  # z = 1
        C = camera_centre(view.cam_from_world)
        t = ray_cast(np.repeat(C[None], len(uv), 0), rays_cam @ view.cam_from_world[:3, :3], inst.mesh.triangles)
        assert np.isfinite(t).mean() > 0.98  # t is the z of the hit, rays having unit z
        errs.append(np.abs(t - depth[vs[pick], us[pick]])[np.isfinite(t)])
    errs = np.concatenate(errs)
    assert np.median(errs) < 1e-3 and np.quantile(errs, 0.95) < 0.01, (np.median(errs), np.quantile(errs, 0.95))


def test_visible_landmarks_project_inside_the_silhouette(category_dataset):
    category, data = category_dataset
    agree, total, n_visible = 0, 0, 0
    for view, inst in _views_with_instances(category, data):
        np.testing.assert_allclose(view.landmarks, inst.landmarks)
        C = camera_centre(view.cam_from_world)
        d = view.landmarks - C
        t = ray_cast(np.repeat(C[None], len(d), 0), d, inst.mesh.triangles)
        uv = project_cv(view.landmarks, view.cam_from_world, view.K)
        size = data.image_size[0]
        inside = (uv >= -0.5).all(1) & (uv <= size - 0.5).all(1)  # views may cut the object (scale, shift)
        visible = (t > 1 - 0.01) & inside  # nothing between the camera and the landmark (t = 1 at the landmark)
        mask = cv2.dilate(read_mask(view.mask).astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
        for (u, v), vis in zip(uv, visible, strict=True):
            if vis and 0 <= round(u) < mask.shape[1] and 0 <= round(v) < mask.shape[0]:
                assert mask[round(v), round(u)], (view.id, u, v)
        stored = np.array(view.extra["landmarks_visible"])
        agree += int((stored == visible).sum())
        total += len(visible)
        n_visible += int(visible.sum())
    assert n_visible > 0.2 * total
    assert agree / total > 0.9  # the depth-buffer flags agree with ray casting


def test_relative_pose_of_pairs(category_dataset):
    """T_b_a from the stored cameras moves view a's rendered surface onto view b's."""
    category, data = category_dataset
    pairs = PairDataset(data)
    instances = {view.id: inst for view, inst in _views_with_instances(category, data)}
    for i, (a, b) in enumerate(data.pairs[:2]):
        va, vb = data.views[a], data.views[b]
        Ta, Tb = va.cam_from_world, vb.cam_from_world
        T_b_a = relative_pose(torch.from_numpy(Ta), torch.from_numpy(Tb)).numpy()
        # independent recomputation with SciPy rotations
        ra, rb = Rotation.from_matrix(Ta[:3, :3]), Rotation.from_matrix(Tb[:3, :3])
        np.testing.assert_allclose(T_b_a[:3, :3], (rb * ra.inv()).as_matrix(), atol=1e-9)
        np.testing.assert_allclose(T_b_a[:3, 3], Tb[:3, 3] - (rb * ra.inv()).apply(Ta[:3, 3]), atol=1e-9)
        np.testing.assert_allclose(pairs[i]["T_b_a"].numpy(), T_b_a, atol=1e-5)
        # from the two rendered views: unproject a's depth, move with T_b_a, compare with b's depth
        inst = instances[a]
        depth = renderer.render_views(inst, np.stack([Ta, Tb]), va.K, 128).depth
        du, dv = renderer.DEPTH_SAMPLE_OFFSET  # where depth values are sampled
        vs, us = np.nonzero(cv2.erode((depth[0] > 0).astype(np.uint8), np.ones((3, 3), np.uint8)))
        uva = np.stack([us + du, vs + dv, np.ones_like(us, dtype=np.float64)], -1)
        pa = uva @ np.linalg.inv(va.K).T * depth[0][vs, us, None]
        pb = pa @ T_b_a[:3, :3].T + T_b_a[:3, 3]
        uvb = pb @ vb.K.T
        uvb = uvb[:, :2] / uvb[:, 2:]
        ub, vb_ = np.round(uvb - [du, dv]).astype(int).T
        inside = (ub >= 0) & (ub < 128) & (vb_ >= 0) & (vb_ < 128)
        vb_, ub = np.clip(vb_, 0, 127), np.clip(ub, 0, 127)
        db = np.where(inside, depth[1][vb_, ub], 0)
        seen = inside & (db > 0) & (np.abs(db - pb[:, 2]) < 0.03)  # visible in b too, at the predicted depth
        assert seen.mean() > 0.1, seen.mean()  # independent views still share part of the surface
        # never in front of b's surface; the nearest depth of a 3x3 window forgives rounding at occlusion edges
        d1 = np.where(depth[1] > 0, depth[1], np.inf).astype(np.float32)
        near = cv2.erode(d1, np.ones((3, 3), np.uint8))[vb_, ub]
        in_front = inside & (db > 0) & (pb[:, 2] < near - 0.03)
        assert in_front.mean() < 0.01, in_front.mean()


# ----------------------------------------------------------------------------- datasets


def test_dataset_layout_and_meta(tiny_car_dataset):
    data = load_dataset(tiny_car_dataset)
    meta = data.meta
    assert meta["source"] == "render" and meta["category"] == "car" and meta["canonical_frame"] is True
    assert meta["landmark_names"] == list(LANDMARK_NAMES["car"]) and meta["seed"] == 0
    assert meta["generator"]["fov_deg"] == 20.0 and meta["generator"]["distance"] == 7.0
    assert len(data.objects()) == 3 and len(data.pairs) == 6 and len(data.views) == 12
    for a, b in data.pairs:
        assert data.views[a].object == data.views[b].object
        assert not np.allclose(data.views[a].cam_from_world, data.views[b].cam_from_world)
    K = next(iter(data.views.values())).K
    f = 32 / np.tan(np.radians(10))
    np.testing.assert_allclose(K, [[f, 0, 31.5], [0, f, 31.5], [0, 0, 1]])
    preview = read_rgb(tiny_car_dataset / "preview.png")
    assert preview.shape[0] >= 128 and preview.shape[1] >= 6 * 128
    assert not list(tiny_car_dataset.parent.glob(".kpn-tmp-*"))


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


@pytest.mark.slow
def test_same_seed_same_files_any_worker_count(tmp_path):
    kw = dict(models=3, pairs_per_model=1, size=32, seed=5)
    a = _files(render_tiny(tmp_path / "a", **kw))
    a2 = _files(render_tiny(tmp_path / "a2", **kw))
    b = _files(render_tiny(tmp_path / "b", workers=2, **kw))
    assert len(a) == 2 * 6 + 3 and a == a2
    meta_a, meta_b = json.loads(a.pop("meta.json")), json.loads(b.pop("meta.json"))
    assert meta_b["generator"].pop("workers") == 2 and meta_a["generator"].pop("workers") == 1
    assert a == b and meta_a == meta_b  # every image, mask and record byte for byte


def test_another_seed_gives_disjoint_instances(tmp_path):
    d0 = load_dataset(render_tiny(tmp_path / "s0", models=2, pairs_per_model=1, size=32, seed=0, backgrounds="none"))
    d1 = load_dataset(render_tiny(tmp_path / "s1", models=2, pairs_per_model=1, size=32, seed=1, backgrounds="none"))
    assert not set(d0.objects()) & set(d1.objects())
    for i in range(2):
        m0, m1 = Inst.procedural_instance("car", 0, i).mesh, Inst.procedural_instance("car", 1, i).mesh
        assert m0.vertices.shape != m1.vertices.shape or np.abs(m0.vertices - m1.vertices).max() > 0.01
    pairs = ((a, b) for a in d0.views.values() for b in d1.views.values())
    assert not any(np.allclose(a.cam_from_world, b.cam_from_world) for a, b in pairs)


def test_interrupted_run_leaves_nothing(tmp_path, monkeypatch):
    calls = []
    real = render_pool._render_job

    def failing(job):
        calls.append(job.index)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what Ctrl-C raises in the main process
        return real(job)

    monkeypatch.setattr(render_pool, "_render_job", failing)
    with pytest.raises(KeyboardInterrupt):
        render_tiny(tmp_path / "out", models=4, pairs_per_model=1, size=32)
    assert calls == [0, 1]
    assert list(tmp_path.iterdir()) == []  # neither OUT nor the hidden temporary directory


def test_killed_worker_leaves_nothing(tmp_path):
    """SIGKILL one render worker mid-run: render_dataset fails and OUT never appears."""
    import concurrent.futures
    import threading

    out = tmp_path / "out"
    caught: list[BaseException] = []

    def run():
        try:
            render_tiny(out, models=60, pairs_per_model=20, size=32, backgrounds="none", workers=2)
        except BaseException as e:  # noqa: BLE001 - the test inspects it
            caught.append(e)

    thread = threading.Thread(target=run)
    thread.start()
    victim, deadline = None, time.time() + 60
    while victim is None and time.time() < deadline and thread.is_alive():
        time.sleep(0.1)
        if list(tmp_path.glob(".kpn-tmp-out.*/images/*/v001.png")):  # workers are writing
            victim = _grandchild(os.getpid())
    assert victim is not None, "no render worker found"
    os.kill(victim, signal.SIGKILL)
    thread.join(60)
    assert not thread.is_alive()
    assert len(caught) == 1 and isinstance(caught[0], concurrent.futures.process.BrokenProcessPool)
    assert not out.exists() and not list(tmp_path.glob(".kpn-tmp-*"))


def _grandchild(pid: int) -> int | None:
    """A process two levels below ``pid``: render workers are children of the fork server."""

    def children(p):
        try:
            return [int(c) for c in Path(f"/proc/{p}/task/{p}/children").read_text().split()]
        except OSError:
            return []

    for c in children(pid):
        for g in children(c):
            return g
    return None


def test_meshes_dir_renders_good_files_and_names_bad_ones(tmp_path, caplog):
    meshes = tmp_path / "meshes"
    meshes.mkdir()
    trimesh.creation.annulus(0.3, 1.0, 0.5).export(meshes / "good.ply")
    (meshes / "bad.obj").write_text("this is not a mesh\n")
    (meshes / "empty.off").write_text("OFF\n0 0 0\n")
    caplog.set_level("WARNING", logger="kpn_core")
    data = load_dataset(
        render_tiny(
            tmp_path / "out",
            category="chair",
            models=None,
            pairs_per_model=1,
            size=32,
            meshes=str(meshes),
            backgrounds="none",
        )
    )
    assert data.objects() == ["good"] and data.meta["landmark_names"] == []
    assert all(v.landmarks is None for v in data.views.values())
    assert data.meta["generator"]["skipped_meshes"] == 2
    text = caplog.text
    assert "bad.obj" in text and "empty.off" in text and "skipped 2 of 3" in text
    # nothing loadable: one clear error, no OUT
    (meshes / "good.ply").unlink()
    with pytest.raises(ValueError, match="no loadable mesh"):
        render_tiny(tmp_path / "none", meshes=str(meshes), models=None, pairs_per_model=1, size=32)
    assert not (tmp_path / "none").exists()


def test_shapenet_tree_ids_and_split(tmp_path):
    root = tmp_path / "ShapeNetCore.v2" / "02958343"
    for k in range(12):
        d = root / f"model{k:02d}" / "models"
        d.mkdir(parents=True)
        trimesh.creation.box([1.0 + 0.1 * k, 0.5, 2.0]).export(d / "model_normalized.obj")
        (d / "model_normalized.mtl").write_text("")  # ShapeNet's other files are not meshes to render
    files = discover_mesh_files(root)
    assert len(files) == 12
    rel = [f.relative_to(root).as_posix() for f in files]
    test = {r for r in rel if Inst.split_of(r, 0.25) == "test"}
    train = {r for r in rel if Inst.split_of(r, 0.25) == "train"}
    assert test and train and not test & train and test | train == set(rel)
    data = load_dataset(
        render_tiny(
            tmp_path / "out",
            category="car",
            models=None,
            pairs_per_model=1,
            size=32,
            meshes=str(root),
            split="test",
            test_fraction=0.25,
            backgrounds="none",
        )
    )
    assert sorted(data.objects()) == sorted(r.split("/")[0] for r in test)  # ids are ShapeNet model ids


def test_backgrounds_fill_only_outside_the_mask(tmp_path):
    photo_dir = tmp_path / "photos"
    photo_dir.mkdir()
    colour = (10, 200, 30)
    cv2.imwrite(str(photo_dir / "green.jpg"), np.full((80, 120, 3), colour[::-1], np.uint8))  # BGR on disk
    kw = dict(models=1, pairs_per_model=2, size=64, seed=2)
    runs = {
        bg: load_dataset(render_tiny(tmp_path / bg.replace("/", "_"), backgrounds=bg, **kw))
        for bg in ("none", "builtin", str(photo_dir))
    }
    ids = list(runs["none"].views)
    kernel = np.ones((3, 3), np.uint8)
    for vid in ids:
        imgs = {bg: read_rgb(d.views[vid].image).astype(int) for bg, d in runs.items()}
        mask = read_mask(runs["none"].views[vid].mask)
        # anti-aliased edge pixels blend object and photo; keep one pixel off the silhouette
        inner = cv2.erode(mask.astype(np.uint8), kernel) > 0
        outer = cv2.dilate(mask.astype(np.uint8), kernel) == 0
        for d in runs.values():
            np.testing.assert_array_equal(read_mask(d.views[vid].mask), mask)
            # the same object; a gap between parts narrower than a pixel (coverage < 1 inside the mask)
            # rightly lets a little photo through, so allow a few such pixels
            same = (read_rgb(d.views[vid].image)[inner] == imgs["none"][inner]).all(-1)
            assert same.mean() > 0.995, same.mean()
        assert (imgs["none"][outer] == 0).all()
        assert np.abs(imgs[str(photo_dir)][outer] - colour).max() <= 3  # the photo (JPEG rounding), nothing else
        outside = imgs["builtin"][outer]
        assert outside.std() > 10 and (outside.sum(-1) > 30).mean() > 0.3  # a real photo, not black


def test_bad_settings_fail_with_one_clear_error(tmp_path):
    with pytest.raises(ValueError, match="category 'boat'"):
        R.render_dataset(tmp_path / "x", category="boat")
    with pytest.raises(FileNotFoundError, match="--backgrounds"):
        R.render_dataset(tmp_path / "x", backgrounds=str(tmp_path / "nope"))
    with pytest.raises(ValueError, match="pairs_per_model"):
        R.render_dataset(tmp_path / "x", pairs_per_model=0)
    assert not (tmp_path / "x").exists()


# ----------------------------------------------------------------------------- CLI


def test_cli_end_to_end(tmp_path, capsys):
    assert "render" in build_parser().format_help()
    out = tmp_path / "cli"
    args = [
        "render",
        "--category",
        "plane",
        "--out",
        str(out),
        "--models",
        "2",
        "--pairs-per-model",
        "1",
        "--size",
        "32",
        "--seed",
        "4",
        "--backgrounds",
        "none",
        "--preview",
        "--no-progress",
    ]
    assert kpn_main(args) == 0
    data = load_dataset(out)
    assert data.meta["category"] == "plane" and len(data.views) == 4 and (out / "preview.png").is_file()
    assert json.loads((out / "meta.json").read_text())["generator"]["seed"] == 4
    capsys.readouterr()
    assert kpn_main(args) == 2  # OUT exists, no --force
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "already exists" in err and "--force" in err
    assert kpn_main(args + ["--force"]) == 0


def test_cli_defaults_are_the_config_defaults():
    args = build_parser().parse_args(["render", "--category", "car", "--out", "x"])
    cfg = config_from_args(args)
    assert cfg == R.RenderConfig(category="car")


# ----------------------------------------------------------------------------- domain randomisation


def test_framing_distance_keeps_the_objects_size_in_the_frame():
    from kpn_core.cameras import framing_distance

    assert framing_distance(7.0, 20.0) == pytest.approx(7.0)  # the default lens: unchanged
    for fov in (15.0, 40.0, 60.0):  # half-width of the frame at the object: d tan(fov / 2), as at 20 degrees
        d = framing_distance(7.0, fov)
        assert d * np.tan(np.radians(fov / 2)) == pytest.approx(7.0 * np.tan(np.radians(10.0)))


DR = dict(fov_deg=(15.0, 60.0), roll_deg=(-30.0, 30.0), scale=0.15, shift=0.1)


def test_randomised_views_draw_lens_size_roll_and_offset():
    """sample_views: each K and pose follows its draw (jitter off, so the aim point is the origin)."""
    cfg = R.RenderConfig(jitter=0.0, **DR)
    T, Ks = Cam.sample_views(np.random.default_rng(0), np.random.default_rng(1), 2000, cfg)
    fov = np.degrees(2 * np.arctan((cfg.size / 2) / Ks[:, 0, 0]))
    assert fov.min() >= 15 - 1e-9 and fov.max() <= 60 + 1e-9 and fov.min() < 17 and fov.max() > 58
    np.testing.assert_allclose(Ks[:, 0, 2], (cfg.size - 1) / 2)  # principal point stays centred
    for t in T:
        np.testing.assert_allclose(t[:3, :3] @ t[:3, :3].T, np.eye(3), atol=1e-12)
    # framing: distance x tan(fov / 2) is the 20-degree framing divided by the size draw
    dist = np.linalg.norm(T[:, :3, 3], axis=1)
    framing = dist * np.tan(np.radians(fov) / 2) / (cfg.distance * np.tan(np.radians(10.0)))
    assert framing.min() >= 1 / 1.15 - 1e-9 and framing.max() <= 1 / 0.85 + 1e-9
    assert framing.min() < 0.9 and framing.max() > 1.15
    # the object centre projects within +-shift of the image centre, and uses the range
    uv = np.stack([project_cv(np.zeros((1, 3)), t, k)[0] for t, k in zip(T, Ks, strict=True)])
    off = (uv - (cfg.size - 1) / 2) / cfg.size
    assert np.abs(off).max() <= 0.1 + 1e-9 and np.abs(off).max() > 0.09
    # roll: the camera x axis tilts out of the horizontal by the roll angle (shift 0 to read it alone)
    T0, _ = Cam.sample_views(np.random.default_rng(0), np.random.default_rng(1), 2000, R.RenderConfig(
        jitter=0.0, fov_deg=(15.0, 60.0), roll_deg=(-30.0, 30.0), scale=0.15, shift=0.0))
    roll = np.degrees(np.arctan2(T0[:, 0, 2], -T0[:, 1, 2]))
    assert roll.min() >= -30 - 1e-6 and roll.max() <= 30 + 1e-6 and roll.min() < -28 and roll.max() > 28
    # neutral settings are the paper's camera, exactly
    neutral = R.RenderConfig(scale=0.0, shift=0.0)
    Tn, Kn = Cam.sample_views(np.random.default_rng(5), np.random.default_rng(6), 10, neutral)
    np.testing.assert_allclose(Tn, Cam.sample_cameras(np.random.default_rng(5), 10, neutral), atol=1e-12)
    np.testing.assert_allclose(Kn, np.broadcast_to(Cam.intrinsics(neutral), (10, 3, 3)))


@pytest.fixture(scope="module")
def randomised_dataset(tmp_path_factory):
    root = render_tiny(tmp_path_factory.mktemp("dr") / "cars", models=2, pairs_per_model=3, size=64, seed=2, **DR)
    return load_dataset(root)


def test_randomised_renders_keep_K_and_pose_exact(randomised_dataset):
    """Masks = the mesh projected through each view's own stored K and pose; landmarks follow."""
    data = randomised_dataset
    ious, fxs = [], set()
    for view, inst in _views_with_instances("car", data):
        mask = read_mask(view.mask)
        oracle = coverage(inst.mesh, view.cam_from_world, view.K, mask.shape[0]) >= 0.5
        ious.append(iou(mask, oracle))
        fxs.add(round(float(view.K[0, 0]), 6))
        uv = project_cv(view.landmarks, view.cam_from_world, view.K)
        grown = cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        for (u, v), vis in zip(uv, view.extra["landmarks_visible"], strict=True):
            if vis:
                assert grown[round(v), round(u)], (view.id, u, v)
    assert np.mean(ious) > 0.97 and min(ious) > 0.93, ious
    assert len(fxs) == len(data.views)  # every view has its own lens
    gen = data.meta["generator"]
    assert gen["fov_deg"] == [15.0, 60.0] and gen["roll_deg"] == [-30.0, 30.0] and gen["scale"] == 0.15
    for key in ("light_elevation_deg", "light_intensity", "light_colour", "ambient", "material_tint", "roughness"):
        assert key in gen


def test_light_and_material_draws_stay_in_their_ranges():
    rng = np.random.default_rng(0)
    for _ in range(200):
        L = renderer.draw_lights(rng, (20.0, 80.0), (0.6, 1.4), 0.2, (0.15, 0.45))
        el = np.degrees(np.arcsin(-L.key_direction[2]))
        assert 20 - 1e-6 <= el <= 80 + 1e-6
        assert 2.5 * 0.6 - 1e-9 <= L.key_intensity <= 3.5 * 1.4 + 1e-9
        for c in (L.key_colour, L.top_colour):
            assert max(c) == pytest.approx(1.0) and min(c) >= 0.8 / 1.0 - 1e-9
        assert min(L.ambient) >= 0.15 * 0.8 - 1e-9 and max(L.ambient) <= 0.45 + 1e-9
        m = Inst.draw_material(rng, R.RenderConfig())
        assert 0.3 <= m.roughness <= 1.0 and 0.0 <= m.metallic <= 0.3 and min(m.tint) >= 0.8
    # the default light draw is the original model (ambient, key at 35-75 degrees, white)
    L = renderer.draw_lights(np.random.default_rng(1))
    assert L.key_colour == (1.0, 1.0, 1.0) and 0.25 <= L.ambient[0] <= 0.4


def test_randomisation_flags_reach_the_config(tmp_path):
    args = build_parser().parse_args(
        ["render", "--category", "car", "--out", "x", "--fov-deg", "15-60", "--roll-deg", "-20", "20", "--shift", "0"]
    )
    cfg = config_from_args(args)
    assert cfg.fov_deg == (15.0, 60.0) and cfg.roll_deg == (-20.0, 20.0) and cfg.shift == 0.0
    with pytest.raises(ValueError, match="farther than 1.8"):
        R.render_dataset(tmp_path / "x", fov_deg=(15.0, 100.0), scale=0.3)
    with pytest.raises(ValueError, match="roll_deg"):
        R.render_dataset(tmp_path / "x", roll_deg=(30.0, -30.0))
